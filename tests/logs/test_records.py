"""Records round-trip exactly through JSON: what replay needs to reproduce ticks bit for bit."""
import json

import numpy as np

from relsvc.core.relative import ObjectMotion
from relsvc.core.samples import PoseSample
from relsvc.core.so3 import exp_so3
from relsvc.core.step import StepInputs, StepParams, VehicleState, initial_state, step
from relsvc.logs.encode import decode_record as decode
from relsvc.logs.encode import encode_record as encode
from sim.ocean import DriftingObject


def test_step_inputs_round_trip_bit_for_bit_through_json():
    rng = np.random.default_rng(5)
    obj = DriftingObject().motion(3.217)
    veh = VehicleState(rng.normal(size=3), exp_so3(rng.normal(size=3)), rng.normal(size=6) / 3)
    inp = StepInputs(1.0 / 3.0, veh, obj)
    back = decode(json.loads(json.dumps(encode(inp))))
    assert isinstance(back, StepInputs) and isinstance(back.obj, ObjectMotion)
    for a, b in [(inp.vehicle.p_WB, back.vehicle.p_WB), (inp.vehicle.R_WB, back.vehicle.R_WB),
                 (inp.obj.dw_WC, back.obj.dw_WC)]:
        assert a.tobytes() == b.tobytes()
    # stepping the decoded inputs gives identical outputs
    p = StepParams()
    _, o1 = step(p, initial_state(p), inp)
    _, o2 = step(p, initial_state(p), back)
    assert o1.tau_req.tobytes() == o2.tau_req.tobytes()


def test_tuples_of_samples_and_unknown_types():
    s = PoseSample(1.5, 1.6, "body", np.array([1.0, 2.0, 3.0]), np.array([1.0, 0, 0, 0]))
    back = decode(json.loads(json.dumps(encode({"poses": (s, s)}))))
    assert isinstance(back["poses"], tuple) and back["poses"][1].frame == "body"
    assert back["poses"][0].p.dtype == float
    try:
        decode({"_type": "NoSuchThing"})
    except ValueError as e:
        assert "NoSuchThing" in str(e)
    else:
        raise AssertionError("unknown type accepted")

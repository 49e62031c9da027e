"""relsvc.logs.encode.encode: the fast (orjson) path writes what the json module writes, value
for value and bit for bit, and says the same about non-finite numbers."""
import json
import math
import struct

import numpy as np
import pytest

from relsvc.core.samples import AttitudeSample, PoseSample
from relsvc.logs import encode as rec

pytestmark = pytest.mark.skipif(rec.orjson is None, reason="orjson not installed")


def same(a, b) -> bool:
    if type(a) is not type(b):
        return False
    if isinstance(a, float):
        return struct.pack("<d", a) == struct.pack("<d", b)
    if isinstance(a, dict):
        return list(a) == list(b) and all(same(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    return a == b


def json_only(data):
    saved = rec.orjson
    rec.orjson = None
    try:
        return rec.encode(data)
    finally:
        rec.orjson = saved


rng = np.random.default_rng(5)
att = AttitudeSample(12.25, 12.2501, np.array([0.9, 0.1, -0.3, 0.2]) / np.linalg.norm([0.9, 0.1, -0.3, 0.2]),
                     rng.normal(size=3))
pose = PoseSample(1.5, 1.6, "body", rng.normal(size=3), np.array([1.0, 0, 0, 0]))
CASES = [
    {"a": 1.0, "b": [0.1, 1e-7, 1e300, -0.0, 5e-324, 2.0 ** 60], "c": "text"},
    {"seq": 3, "t_ns": 1_765_000_000_123_456_789, "inputs": {"attitude": (att,), "obj": None},
     "timing": {"to_send_us": None, "lateness_us": 12.5}, "x": rng.normal(size=(3, 3))},
    {"pose": pose, "none": None, "nested": {"deep": {"deeper": None}}},      # a None too deep to count
    {"reason": "null", "v": None},                                           # "null" in a string
    {"a": [1.0, float("nan")], "b": np.array([np.inf, 2.0]), "c": np.float64(-np.inf)},
    {"pose": PoseSample(1.5, 1.6, "body", np.array([np.nan, 2.0, 3.0]), np.array([1.0, 0, 0, 0]))},
    {"nan_where_a_none_was": [None, float("nan")], "n": None},
    {"big": 2 ** 70, "np": [np.int64(3), np.float32(0.1), np.bool_(True)], "k": {1: "int key"}},
    [1.0, None, {"a": None}],
    {"t": (1, 2.5, None)},
]


@pytest.mark.parametrize("data", CASES)
def test_fast_path_writes_what_json_writes(data):
    fast, ref = rec.encode(data), json_only(data)
    assert fast[1] == ref[1]
    assert same(json.loads(fast[0]), json.loads(ref[0]))


def test_fast_path_taken_for_daemon_like_records_and_not_for_nan():
    tick = {"seq": 1, "state": "engaged", "inputs": {"_": None}, "est": {"p": rng.normal(size=3), "age": None},
            "pose": pose, "attitude": (att,)}
    assert rec.encode_fast(tick) is not None
    assert rec.encode_fast({"x": math.nan}) is None
    assert rec.encode_fast({"pose": CASES[5]["pose"]}) is None


def test_dataclasses_encode_as_records_encode_walks_them():
    """The recorder's one-level dataclass encoding gives encode_record's tree (which the
    replay decodes), with orjson and with the json module."""
    from relsvc.core.step import StepInputs
    from relsvc.logs.encode import encode_record
    inputs = StepInputs(t_ref=1.25, t=10.5, attitude=(att,), position=(), poses=(pose, pose),
                        pilot_gain=None)
    data = {"inputs": inputs, "x": [att, {"k": pose}], "g": np.float64(0.5)}
    want = {"inputs": encode_record(inputs), "x": [encode_record(att), {"k": encode_record(pose)}], "g": 0.5}
    assert same(json.loads(rec.encode(data)[0]), json.loads(json.dumps(want)))
    assert same(json.loads(json_only(data)[0]), json.loads(json.dumps(want)))

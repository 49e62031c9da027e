"""The paper's scenario on the BlueROV2 Heavy through the whole ArduSub chain (issue 3's
numbers), the chain with every part switched off equal to ideal actuation, and why tau(t-L)
must be the applied wrench."""
import dataclasses

import numpy as np

from relsvc.core.step import StepParams
from sim.runner import Scenario, run
from sim.thrusters import ChainSpec, build_allocation
from tools.actuation_ablation import Commanded

AXES = ("x_mm", "y_mm", "z_mm", "roll_deg", "pitch_deg", "yaw_deg")


def rmse(spec, duration, moving=True, actuation=None):
    log = run(Scenario(duration_s=duration, actuators=spec),
              StepParams(moving_object=moving, actuation=actuation or build_allocation(spec)))
    return log.metrics(0.01)["rmse"], log


def test_table1_through_the_chain():
    r, log = rmse(ChainSpec(), 120.0)
    for a in ("x_mm", "y_mm", "z_mm"):
        assert r[a] <= 16.0, r
    for a in ("roll_deg", "pitch_deg", "yaw_deg"):
        assert r[a] <= 1.0, r
    assert 0.0 < log.saturated.mean() < 0.05          # the initial approach only
    assert np.all(np.isfinite(log.tau_body))
    c, _ = rmse(ChainSpec(), 30.0, moving=False)
    for a in ("x_mm", "y_mm", "z_mm"):
        assert c[a] > 10.0 * r[a], (c, r)


def test_chain_with_every_part_off_is_ideal_actuation():
    off = ChainSpec(lag_s=0.0, read_50hz=False, quantize=False, dead_band=False, limits=False)
    r, log = rmse(off, 10.0)
    ideal = run(Scenario(duration_s=10.0), StepParams()).metrics(0.01)["rmse"]
    for a in AXES:
        assert abs(r[a] - ideal[a]) <= 1e-3 * ideal[a] + 1e-9, (a, r, ideal)
    assert not log.saturated.any()


def test_tau_applied_must_be_what_the_chain_produced():
    """Fed the commanded wrench, or a model blind to the 0.08 s lag, the TDE winds up."""
    spec = ChainSpec()
    good, _ = rmse(spec, 15.0)
    commanded, _ = rmse(spec, 15.0, actuation=Commanded(build_allocation(spec)))
    lag_blind, _ = rmse(spec, 15.0, actuation=dataclasses.replace(build_allocation(spec), lag_s=0.0))
    ori = lambda r: max(r[a] for a in AXES[3:])  # noqa: E731
    assert ori(commanded) > 5.0 * ori(good), (good, commanded)
    assert ori(lag_blind) > 3.0 * ori(good), (good, lag_blind)

#!/usr/bin/env python3
"""The stability guard on the offline runner: per axis, the detector's largest score and when
it acted, on the nominal vehicle or one with more rotational authority (its rotational inertia
and added mass divided by --authority, the same M_eff as thrusters that many times stronger).
The figures of docs/guard.md."""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from relsvc.core.guard import GuardParams  # noqa: E402
from relsvc.core.step import StepParams  # noqa: E402
from sim import runner  # noqa: E402
from sim.vehicle import VehicleParams  # noqa: E402
from relsvc.core.allocation import AXES  # noqa: E402
from tools.table1 import SENSED_CHAINS, actuation_for, actuator_spec, estimator_for, rmse_from  # noqa: E402

STARTUP_S = 5.0     # the approach from rest: reported apart


def vehicle_with_authority(k: float) -> VehicleParams:
    """The Heavy with its rotational inertia and added mass divided by k (M_eff / k on K, M, N)."""
    v = VehicleParams()
    return replace(v, inertia=tuple(x / k for x in v.inertia),
                   added_mass=v.added_mass[:3] + tuple(x / k for x in v.added_mass[3:]))


def guarded_log(chain: str, duration_s: float, authority: float = 1.0, mode: str = "scale",
                plant_lag_s: float | None = None):
    """One offline run with the daemon's guard (relsvc.params.guard of the default
    configuration, in `mode`): (StepParams, Scenario, RunLog, the guard's verdict per tick).
    `plant_lag_s`: the simulated thrusters' lag when it differs from the controller's model
    (0.08 s); 0 is a vehicle whose thrusters have no measurable lag."""
    from relsvc import config as config_mod
    from relsvc.params import guard as guard_params
    spec = actuator_spec(chain)
    plant_spec = spec if spec is None or plant_lag_s is None else replace(spec, lag_s=plant_lag_s)
    sensing = None
    if chain in SENSED_CHAINS:
        from sim.sensors import SensingConfig
        sensing = SensingConfig()
    sc = runner.Scenario(duration_s=duration_s, actuators=plant_spec, sensing=sensing,
                         vehicle=vehicle_with_authority(authority))
    alloc = actuation_for(spec)
    g = GuardParams(mode=mode) if alloc is None else replace(guard_params(config_mod.load(None), alloc), mode=mode)
    params = StepParams(actuation=alloc, estimator=estimator_for(chain, "wave"), guard=g)
    if mode == "off":       # the detector alone: scores, no action
        params = replace(params, guard=replace(g, mode="scale", threshold=1e9))
    seen: list = []
    inner = runner.step

    def spy(p, s, i):
        s, o = inner(p, s, i)
        seen.append(o.guard)
        return s, o
    runner.step = spy
    try:
        log = runner.run(sc, params)
    finally:
        runner.step = inner
    return params, sc, log, seen


def guarded_run(chain: str, duration_s: float, authority: float = 1.0, mode: str = "scale",
                plant_lag_s: float | None = None) -> dict:
    """guarded_log's run in figures: the guard's scores, actions and the tracking after them."""
    params, sc, log, seen = guarded_log(chain, duration_s, authority, mode, plant_lag_s)
    dt = sc.control_dt_s
    t = np.arange(len(seen)) * dt
    score = np.array([(0.0,) * 6 if v is None else v.score for v in seen])
    if mode == "off":
        score *= params.guard.threshold / GuardParams().threshold     # in the default's units
    acts = [{"t_s": round(float(t[k]), 2), "action": v.action, "message": v.message}
            for k, v in enumerate(seen) if v is not None and v.action is not None]
    late = t >= STARTUP_S
    res = {"chain": chain, "authority": authority, "mode": mode, "duration_s": duration_s,
           "max_score": dict(zip(AXES, np.round(score.max(axis=0), 3).tolist())),
           "max_score_after_5s": dict(zip(AXES, np.round(score[late].max(axis=0), 3).tolist())) if late.any() else None,
           "actions": acts, "final_scale": list(seen[-1].scale), "neutral": bool(seen[-1].neutral),
           "diverged_s": log.diverged_s}
    settled = (acts[-1]["t_s"] + 5.0) if acts else STARTUP_S
    if duration_s > settled:
        res["rmse_after_s"] = settled
        res["rmse"] = {k: round(v, 3) for k, v in rmse_from(log, settled).items()}
    if log.saturated is not None:
        res["saturated_fraction"] = float(log.saturated.mean())
        res["saturated_fraction_after_settle"] = float(log.saturated[log.t >= settled].mean()) \
            if duration_s > settled else None
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--chain", default="full", choices=("ideal", "actuators", "sensing", "full"))
    ap.add_argument("--duration", type=float, default=120.0)
    ap.add_argument("--authority", type=float, default=1.0, help="rotational authority factor (3: 3x the model's)")
    ap.add_argument("--mode", default="scale", choices=("scale", "neutral", "off"),
                    help="off: the detector alone, no action")
    ap.add_argument("--plant-lag", type=float, help="the simulated thrusters' lag [s] (default: the model's)")
    a = ap.parse_args(argv)
    print(json.dumps(guarded_run(a.chain, a.duration, a.authority, a.mode, a.plant_lag)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

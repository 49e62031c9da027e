#!/usr/bin/env python3
"""Reproduce the paper's Table 1: the Section 4 scenario with the proposed and the compared
controller, printed beside the paper's numbers (or as one JSON object with --json)."""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from relsvc.core.step import StepParams  # noqa: E402
from relsvc.core.tdc import TdcGains  # noqa: E402
from sim.runner import Scenario, run  # noqa: E402

PAPER = {
    "proposed": {"x_mm": 10.9, "y_mm": 13.6, "z_mm": 16.0, "roll_deg": 0.286, "pitch_deg": 3.873,
                 "yaw_deg": 0.709},
    "compared": {"x_mm": 219.3, "y_mm": 220.4, "z_mm": 220.0, "roll_deg": 3.898, "pitch_deg": 4.911,
                 "yaw_deg": 3.729},
}
CHAINS = ("ideal", "actuators", "sensing", "full")
SENSED_CHAINS = ("sensing", "full")       # chains that see samples (sim/sensors.py) through the estimator
ESTIMATORS = ("kf", "wave", "poly", "raw")     # wave: the daemon's; the others sim/object_models.py


def estimator_for(chain: str, kind: str):
    """The estimator for a sensed chain (None: the controller sees the truth). The twist
    filter predicts with the nominal vehicle's rigid-body + added-mass diagonal (what a
    config's vehicle model gives the daemon: the controller is never told the plant's); "raw"
    is the newest samples, differenced by the TDC (docs/control.md)."""
    if chain not in SENSED_CHAINS:
        return None
    from relsvc.core.estimator import EstimatorParams
    from sim.object_models import BY_NAME, raw_estimator
    from sim.vehicle import VehicleParams
    if kind == "raw":
        return raw_estimator()
    return EstimatorParams(object_model=None if kind == "wave" else BY_NAME[kind],
                           model_inertia=tuple(float(v) for v in np.diag(VehicleParams().M())))
ACTUATED_CHAINS = ("actuators", "full")   # chains that run the ArduSub actuator chain


def actuator_spec(chain: str):
    """The BlueROV2 Heavy's ArduSub chain (sim/thrusters.ChainSpec defaults: MANUAL_CONTROL at
    PilotGain 0.5, 50 Hz RC read, AP_Motors6DOF, T200 at 16 V, 0.08 s lag) or None (ideal)."""
    if chain not in ACTUATED_CHAINS:
        return None
    from sim.thrusters import ChainSpec
    return ChainSpec()


def actuation_for(spec):
    """The controller's allocation for that chain (None: ideal actuation)."""
    if spec is None:
        return None
    from sim.thrusters import build_allocation
    return build_allocation(spec)
AXES = ("x_mm", "y_mm", "z_mm", "roll_deg", "pitch_deg", "yaw_deg")
STEADY_FROM_S = 10.0    # the approach from rest (and its saturation) is over by then


def rmse_from(log, t0: float) -> dict:
    """Table 1's RMSE over the ticks at or after t0 only: whether the 120 s figure is the
    mission's or its start's (on --chain actuators the first 2 s hold most of x's error)."""
    from relsvc.core.metrics import orientation_errors
    k = log.t >= t0
    eul, _ = orientation_errors(log.R_CB[k], log.R_d[k])
    p = np.sqrt(np.mean(log.pos_err_m[k] ** 2, axis=0)) * 1e3
    o = np.degrees(np.sqrt(np.mean(eul ** 2, axis=0)))
    return dict(zip(AXES, (float(v) for v in np.concatenate((p, o)))))


def controller_params(chain: str, estimator: str | None, cfg=None) -> tuple[StepParams, float]:
    """(StepParams of the proposed controller, control period) for `chain`. With a relsvc
    Config: exactly the daemon's (relsvc.params.step_params), less what the chain does not
    simulate (no allocation on the ideal chain, no estimator without sensing). Without: the
    built-in defaults as this tool has always built them."""
    if cfg is None:
        spec = actuator_spec(chain)
        est = estimator_for(chain, estimator or "wave")
        alloc = actuation_for(spec)
        if alloc is None:
            return StepParams(moving_object=True, estimator=est), 0.01
        # the guard's unit per axis is the allocation's reach at each pilot gain, as the daemon's
        from relsvc import config as config_mod
        from relsvc.params import guard
        return StepParams(moving_object=True, actuation=alloc, estimator=est,
                          guard=guard(config_mod.load(None), alloc)), 0.01
    if estimator is not None:
        raise SystemExit("table1: --estimator applies without --config (with one, the estimator is the daemon's)")
    from relsvc.params import step_params
    p = step_params(cfg)
    p = replace(p, moving_object=True,
                actuation=p.actuation if chain in ACTUATED_CHAINS else None,
                estimator=p.estimator if chain in SENSED_CHAINS else None)
    return p, 1.0 / cfg.controller.rate_hz


def tune_on_plant(sc, params: StepParams, cfg=None):
    """`relsvc tune`'s procedure offline, on the scenario's vehicle: an identification flight
    (TuneSettings.identify_s keeping station with the `excite` reference at the tuner's starting Mbar, 10 %
    of the configured), then relsvc.identify on its log gives M_eff per axis. The estimator's
    twist filter then predicts with M_eff instead of the configured [model] M, and the
    configured Mbar is scaled by M_eff / M before Remark 5 raises it from 10 %: both were
    chosen for the model vehicle, and a vehicle whose thrusters move it 3x harder or weaker
    needs them 3x smaller or larger (docs/tune.md). An axis identify cannot tell keeps the
    configured values. Returns (the done Tuner, StepParams with the identified model, the
    identification's JSON or its error, with the model inertia flown)."""
    import tempfile
    from relsvc import config as config_mod
    from relsvc.identify import IdentifyError, identify
    from relsvc.tune import TuneSettings, identified_start
    from sim.runner import start_pose_in_C, tune as tune_offline
    from tools.logrun import recorded_run
    cfg = config_mod.load(None) if cfg is None else cfg
    settings = TuneSettings()
    g = params.gains
    Mbar = np.array(g.floats[0], float)
    P0, R0 = start_pose_in_C(sc)
    ref = cfg.reference.build("excite", {"P_m": [float(v) for v in P0], "R_d": [[float(v) for v in r] for r in R0]})
    flight = replace(params, reference=ref, gains=TdcGains(Mbar * settings.start_fraction, g.KD, g.KP, g.L))
    M_eff = (None,) * 6
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "identify.mcap"
        recorded_run(cfg, path, scenario=replace(sc, duration_s=settings.identify_s), params=flight)
        try:
            found = identify(path)
            ident, M_eff = found.to_json(), found.M_eff
        except IdentifyError as e:
            ident = {"error": str(e)}
    start, model = identified_start(Mbar, cfg.model.M, M_eff)
    est = params.estimator
    if est is not None:
        est = replace(est, model_inertia=model)
    scaled = replace(params, estimator=est, gains=TdcGains(np.array(start, float), g.KD, g.KP, g.L))
    tuner = tune_offline(sc, scaled, settings.remark5(), reference_config=cfg.reference,
                         identified=tuple(m is not None for m in M_eff))
    ident["model_inertia"] = list(model)
    return tuner, scaled, ident


def run_table(chain: str = "ideal", duration_s: float = 120.0, estimator: str | None = None, *,
              plant=None, cfg=None, obj=None, sensing_seed: int | None = None,
              controllers: tuple = ("proposed", "compared"), tune: bool = False) -> dict:
    """Both controllers (or those named in `controllers`) on `plant` (sim.plant.PlantSpec;
    None: the default Heavy), the controller's side from `cfg` (a relsvc Config; None: the
    built-in defaults). `obj` (sim.ocean.DriftingObject) and `sensing_seed` replace the paper's
    object and the sensors' seed (a campaign's draws, relsvc/campaign.py). With `tune`,
    Remark 5's procedure (relsvc/tune.py) first finds Mbar on that plant, keeping station
    where the mission starts, and the controllers fly the mission with it."""
    if chain not in CHAINS:
        raise SystemExit(f"unknown chain {chain!r}; choose from {', '.join(CHAINS)}")
    if estimator is not None and estimator not in ESTIMATORS:
        raise SystemExit(f"unknown estimator {estimator!r}; choose from {', '.join(ESTIMATORS)}")
    from sim.plant import PlantSpec, require_frame
    world = PlantSpec() if plant is None else plant
    require_frame(world, "vectored_6dof" if cfg is None else cfg.vehicle.frame)
    params, dt = controller_params(chain, estimator, cfg)
    sensing = None
    if chain in SENSED_CHAINS:
        from sim.sensors import SensingConfig
        sensing = SensingConfig() if sensing_seed is None else SensingConfig(seed=int(sensing_seed))
    command = "manual_control" if cfg is None else cfg.mavlink.command
    sc = Scenario.of_plant(world, actuated=chain in ACTUATED_CHAINS, command_mode=command,
                           duration_s=duration_s, control_dt_s=dt, sensing=sensing,
                           pilot_gain_read=cfg is None or cfg.vehicle.pilot_gain_policy == "read",
                           **({} if obj is None else {"obj": obj}))
    result = {"duration_s": duration_s, "chain": chain, "controllers": {}}
    if tune:
        tuner, params, ident = tune_on_plant(sc, params, cfg)
        result["tune"] = tuner.result()     # aborted (the plant diverged): flown with where it stood
        result["tune"]["identify"] = ident
        g = params.gains
        params = replace(params, gains=TdcGains(np.array(tuner.Mbar, float), g.KD, g.KP, g.L))
    if params.estimator is not None:
        result["estimator_mode"] = estimator or ("wave" if cfg is None else "config")
    if plant is not None:
        result["plant"] = plant.to_dict()
    for name, moving in (("proposed", True), ("compared", False)):
        if name not in controllers:
            continue
        # the compared controller gets the same sensing and estimator (it ignores the motion)
        log = run(sc, replace(params, moving_object=moving))
        result["controllers"][name] = log.metrics(sc.control_dt_s)
        if duration_s > STEADY_FROM_S:
            result["controllers"][name]["rmse_after_10s"] = rmse_from(log, STEADY_FROM_S)
        if getattr(log, "diverged_s", None) is not None:
            # metrics above cover only the ticks before the plant's state blew up
            result["controllers"][name]["diverged_s"] = log.diverged_s
        if log.estimator is not None:
            result["controllers"][name]["estimator"] = log.estimator
            if name == "proposed":
                result["estimator"] = log.estimator
        if log.saturated is not None:
            # share of ticks in which the allocation reduced any axis' request
            frac = float(log.saturated.mean())
            result["controllers"][name]["saturated_fraction"] = frac
            after = log.saturated[log.t[:len(log.saturated)] >= STEADY_FROM_S]
            result["controllers"][name]["saturated_after_10s"] = float(after.mean()) if len(after) else None
            if name == "proposed":
                result["saturated_fraction"] = frac
        if name == controllers[0]:
            result["realtime_factor"] = duration_s / log.wall_s
    return result


def format_table(res: dict) -> str:
    lines = [f"Table 1 (RMSE in {{C}}), chain '{res['chain']}'"
             + (f", estimator '{res['estimator_mode']}'" if "estimator_mode" in res else "")
             + f", {res['duration_s']:.0f} s, {res['realtime_factor']:.0f}x real time",
             f"{'controller':<18}" + "".join(f"{a:>11}" for a in AXES)]
    for name in ("proposed", "compared"):
        r = res["controllers"][name]["rmse"]
        lines.append(f"{name + ' (ours)':<18}" + "".join(f"{r[a]:>11.3f}" for a in AXES)
                     + (f"   DIVERGED at {res['controllers'][name]['diverged_s']:.2f} s"
                        if res["controllers"][name].get("diverged_s") is not None else ""))
        lines.append(f"{name + ' (paper)':<18}" + "".join(f"{PAPER[name][a]:>11.3f}" for a in AXES))
    p, c = res["controllers"]["proposed"]["rmse"], res["controllers"]["compared"]["rmse"]
    lines.append(f"{'ours 1/2 x 100 %':<18}" + "".join(f"{100 * p[a] / c[a]:>11.2f}" for a in AXES))
    if "rmse_after_10s" in res["controllers"]["proposed"]:
        q = res["controllers"]["proposed"]["rmse_after_10s"]
        lines.append(f"{'ours from 10 s':<18}" + "".join(f"{q[a]:>11.3f}" for a in AXES))
    lines.append("")
    lines.append(f"{'metric':<18}{'proposed':>12}{'compared':>12}")
    for k in ("mae_pos_m", "mae_ori_deg", "mai_pos_N", "mai_ori_Nm", "mti_pos_N_per_s", "mti_ori_Nm_per_s"):
        lines.append(f"{k:<18}{res['controllers']['proposed'][k]:>12.4f}{res['controllers']['compared'][k]:>12.4f}")
    if "estimator" in res:
        e = res["estimator"]
        lines.append("")
        lines.append("estimator (proposed run, errors against the truth): " + ", ".join(
            f"{k} {e[k]:.4g}" for k in ("vel_rmse_m_s", "angvel_rmse_rad_s", "acc_rmse_m_s2", "pose_age_p99_ms",
                                        "rel_vel_rmse_m_s", "rel_pos_rmse_m") if e.get(k) is not None))
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--chain", default="ideal", choices=CHAINS, help="actuation/sensing chain")
    ap.add_argument("--duration", type=float, default=120.0, help="mission length [s]")
    ap.add_argument("--estimator", default=None, choices=ESTIMATORS,
                    help="object estimator on the sensed chains without --config (default wave; raw: "
                         "newest samples, differences)")
    ap.add_argument("--plant", metavar="FILE", help="the simulated vehicle: a [plant] file (config/plants/, "
                    "docs/plants.md); default the BlueROV2 Heavy")
    ap.add_argument("--plant-draw", metavar="SEED:INDEX", help="with a family file as --plant: fly its plant INDEX "
                    "drawn with SEED")
    ap.add_argument("--config", metavar="FILE", help="the controller's side, as `relsvc run --config` builds it "
                    "(default: the built-in defaults)")
    ap.add_argument("--tune", action="store_true", help="find Mbar on the plant first (Remark 5, relsvc tune's "
                    "procedure offline), then fly the mission with it")
    a = ap.parse_args(argv)
    from relsvc import config as config_mod
    from sim.plant import resolve_plant
    try:
        cfg = None if a.config is None else config_mod.load(a.config)
        plant = None if a.plant is None and a.plant_draw is None else resolve_plant(a.plant, a.plant_draw)
        res = run_table(a.chain, a.duration, a.estimator, plant=plant, cfg=cfg, tune=a.tune)
    except config_mod.ConfigError as e:
        print(f"table1: {e}", file=sys.stderr)
        return 2
    print(json.dumps(res) if a.json else format_table(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

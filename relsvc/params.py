"""StepParams from a Config: the one place the daemon, the dry run and the replay turn a
configuration into the controller they run (so a log's configuration rebuilds it exactly)."""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from relsvc import thrusters
from relsvc.core.estimator import EstimatorParams
from relsvc.core.guard import GuardParams
from relsvc.core.step import StepParams
from relsvc.core.tdc import TdcGains


def gains(cfg) -> TdcGains:
    c = cfg.controller
    return TdcGains(np.array(c.Mbar, float), np.array(c.KD, float), np.array(c.KP, float), float(c.L_s))


def actuation(cfg):
    """The ArduSub MANUAL-mode allocation for the configured vehicle."""
    v = cfg.vehicle
    return thrusters.allocation(thrusters.FRAMES[v.frame], v.battery_voltage_v, lag_s=v.thrust_lag_s,
                                pilot_gain=v.pilot_gain, command_mode=cfg.mavlink.command,
                                period_s=1.0 / cfg.controller.rate_hz, lag_lead=v.thrust_lag_lead)


def estimator(cfg) -> EstimatorParams:
    """The daemon's estimator: the wave object model, the twist filter predicting with the
    configured vehicle's inertia ([model] M: rigid body plus added mass, the diagonal)."""
    return EstimatorParams(L=float(cfg.controller.L_s), model_inertia=tuple(float(v) for v in cfg.model.M))


def wrench_limits(alloc) -> tuple:
    """The largest wrench the allocation can aim at on each axis alone, the smaller of the
    two directions [N, N m] (0 on an unactuated axis): the guard's unit per axis."""
    state = alloc.initial_state()
    out = []
    for i in range(6):
        reach = []
        for sign in (1.0, -1.0):
            tau = [0.0] * 6
            tau[i] = sign * 1e6          # far beyond any thruster: saturation keeps the reachable part
            reach.append(abs(alloc.allocate(state, tau)[1].tau_target[i]))
        out.append(float(min(reach)))
    return tuple(out)


GUARD_GAINS = (0.25, 0.5, 0.75, 1.0)     # ArduSub's JS_GAIN_MIN .. JS_GAIN_MAX in JS_GAIN_STEPS


def guard(cfg, alloc) -> GuardParams:
    c = cfg.controller
    gains = sorted(set(GUARD_GAINS) | {float(alloc.pilot_gain)})
    by_gain = tuple((g, wrench_limits(alloc if g == alloc.pilot_gain else replace(alloc, pilot_gain=g)))
                    for g in gains)
    return GuardParams(mode=c.guard, wrench_scale=dict(by_gain)[float(alloc.pilot_gain)], gain_scales=by_gain,
                       threshold=c.guard_threshold,
                       min_frequency_hz=c.guard_min_frequency_hz, window_s=c.guard_window_s,
                       scale_step=c.guard_step, floor=c.guard_floor, settle_s=c.guard_settle_s,
                       period_s=1.0 / c.rate_hz)


def step_params(cfg) -> StepParams:
    alloc = actuation(cfg)
    return StepParams(gains=gains(cfg), moving_object=cfg.controller.variant == "proposed",
                      reference=cfg.reference.build(), actuation=alloc,
                      estimator=estimator(cfg), guard=guard(cfg, alloc))

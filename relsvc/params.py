"""StepParams from a Config: the one place the daemon, the dry run and the replay turn a
configuration into the controller they run (so a log's configuration rebuilds it exactly)."""
from __future__ import annotations

import numpy as np

from relsvc import thrusters
from relsvc.core.estimator import EstimatorParams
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
    return EstimatorParams(L=float(cfg.controller.L_s))


def step_params(cfg) -> StepParams:
    return StepParams(gains=gains(cfg), moving_object=cfg.controller.variant == "proposed",
                      reference=cfg.reference.build(), actuation=actuation(cfg),
                      estimator=estimator(cfg))

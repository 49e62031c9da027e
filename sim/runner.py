"""Offline closed loop: the plant, the drifting object and the same core.step the daemon
calls, at 100 Hz with a zero-order hold, no sockets and no clock. Seeded and reproducible."""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from relsvc.core.metrics import orientation_errors, table1_metrics
from relsvc.core.step import StepInputs, StepParams, VehicleState, initial_state, step
from relsvc.core.so3 import euler_to_R

from .ocean import DriftingObject, current_toward
from .vehicle import Plant, VehicleParams


@dataclass(frozen=True)
class Scenario:
    """The paper's Section 4 scenario (see README for which choices are ours)."""
    duration_s: float = 120.0
    control_dt_s: float = 0.01
    plant_dt_s: float = 0.0025
    vehicle_p0_m: tuple = (5.0, 0.0, 1.0)
    vehicle_euler0_rad: tuple = (0.0, 0.0, math.pi / 2)
    current_W_m_s: tuple = current_toward(0.2, 45.0)
    obj: DriftingObject = field(default_factory=DriftingObject)
    vehicle: VehicleParams = field(default_factory=VehicleParams)


@dataclass
class RunLog:
    """Per-tick samples of one run (arrays of length N)."""
    t: np.ndarray
    pos_err_m: np.ndarray       # P - P_d in C, against the true object
    R_CB: np.ndarray            # true relative attitude (N, 3, 3)
    R_d: np.ndarray
    tau_req: np.ndarray         # (N, 6) wrench requested by the controller
    tau_body: np.ndarray        # (N, 6) wrench that acted on the body over the tick
    p_WB: np.ndarray
    p_WC: np.ndarray
    P_d: np.ndarray
    wall_s: float

    def metrics(self, dt: float) -> dict:
        eul, ang = orientation_errors(self.R_CB, self.R_d)
        return table1_metrics(self.pos_err_m, eul, ang, self.tau_req, dt)


def run(scenario: Scenario, params: StepParams) -> RunLog:
    sc = scenario
    plant = Plant(sc.vehicle, current_W=sc.current_W_m_s, dt_max=sc.plant_dt_s)
    plant.set_state(sc.vehicle_p0_m, euler_to_R(*sc.vehicle_euler0_rad), np.zeros(6))
    n = int(round(sc.duration_s / sc.control_dt_s))
    dt = sc.control_dt_s
    state = initial_state(params)
    out = {k: [] for k in ("pos_err", "R_CB", "R_d", "tau_req", "tau_body", "p_WB", "p_WC", "P_d")}
    t0 = time.perf_counter()
    for k in range(n):
        t = k * dt
        obj = sc.obj.motion(t)
        veh = VehicleState(plant.p_WB, plant.R_WB, plant.nu)
        state, o = step(params, state, StepInputs(t, veh, obj))
        # errors always against the true object (here the controller sees the truth too)
        out["pos_err"].append(o.rel.P - o.ref.P_d)
        out["R_CB"].append(o.rel.R_CB)
        out["R_d"].append(o.ref.R_d)
        out["tau_req"].append(o.tau_req)
        out["tau_body"].append(o.tau_applied)
        out["p_WB"].append(veh.p_WB)
        out["p_WC"].append(obj.p_WC)
        out["P_d"].append(o.ref.P_d)
        plant.advance(o.tau_applied, dt)
    wall = time.perf_counter() - t0
    a = {k: np.array(v) for k, v in out.items()}
    return RunLog(np.arange(n) * dt, a["pos_err"], a["R_CB"], a["R_d"], a["tau_req"], a["tau_body"],
                  a["p_WB"], a["p_WC"], a["P_d"], wall)

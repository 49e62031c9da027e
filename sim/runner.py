"""Offline closed loop: the plant, the drifting object and the same core.step the daemon
calls, at 100 Hz with a zero-order hold, no sockets and no clock. Seeded and reproducible."""
from __future__ import annotations

import math
import operator
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from relsvc.core.metrics import orientation_errors, table1_metrics
from relsvc.core.estimator import rejections
from relsvc.core.relative import relative_f
from relsvc.core.step import StepInputs, StepParams, VehicleState, initial_state, step
from relsvc.core.so3 import euler_to_R, r9, vec

from .ocean import DriftingObject, current_toward
from .plant import PlantSpec
from .sensors import Sensors
from .vehicle import Plant, VehicleParams


@dataclass(frozen=True)
class Scenario:
    """The paper's Section 4 scenario (docs/control.md says which choices are ours)."""
    duration_s: float = 120.0
    control_dt_s: float = 0.01
    plant_dt_s: float = 0.0025
    vehicle_p0_m: tuple = (5.0, 0.0, 1.0)
    vehicle_euler0_rad: tuple = (0.0, 0.0, math.pi / 2)
    current_W_m_s: tuple = current_toward(0.2, 45.0)
    obj: DriftingObject = field(default_factory=DriftingObject)
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    sensing: Any = None     # None: the controller sees the truth; sensors.SensingConfig: it sees samples
    actuators: Any = None   # None: ideal actuation; thrusters.ChainSpec: pilot input -> mixing -> T200s
    # the body wrench acting on the plant is authority * the actuation's (per axis X Y Z K M N)
    authority: tuple = (1.0,) * 6
    # the controller is told the pilot gain in force (ArduSub's PilotGain, as the daemon's
    # vehicle.pilot_gain_policy "read" passes it on); False: it assumes its configured one
    pilot_gain_read: bool = True

    @staticmethod
    def of_plant(plant: PlantSpec, *, actuated: bool, command_mode: str = "manual_control",
                 **kw) -> "Scenario":
        """The scenario flown by `plant` (sim/plant.py): its body, current and authority, and
        (`actuated`) its actuator chain, commanded with the controller's `command_mode`."""
        return Scenario(vehicle=plant.vehicle_params(), current_W_m_s=plant.current_W_mps,
                        actuators=plant.chain_spec(command_mode) if actuated else None,
                        authority=plant.authority, **kw)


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
    estimator: dict | None = None   # estimator error statistics (sensing chain), see _est_stats
    saturated: np.ndarray | None = None     # (N,) actuator chain: any axis saturated this tick
    diverged_s: float | None = None  # set when the plant's state blew up: the run stopped there

    def metrics(self, dt: float) -> dict:
        eul, ang = orientation_errors(self.R_CB, self.R_d)
        return table1_metrics(self.pos_err_m, eul, ang, self.tau_req, dt)


def run(scenario: Scenario, params: StepParams, tuner=None) -> RunLog:
    """The closed loop for the scenario's duration. With a `tuner` (relsvc.tune.Tuner) each
    tick flies the tuner's Mbar and the tuner sees its outcome, as in the daemon; the run
    stops once the tuner is done."""
    sc = scenario
    plant = Plant(sc.vehicle, current_W=sc.current_W_m_s, dt_max=sc.plant_dt_s)
    plant.set_state(sc.vehicle_p0_m, euler_to_R(*sc.vehicle_euler0_rad), np.zeros(6))
    n = int(round(sc.duration_s / sc.control_dt_s))
    dt = sc.control_dt_s
    auth = tuple(float(a) for a in sc.authority)
    state = initial_state(params)
    out = {k: [] for k in ("pos_err", "R_CB", "R_d", "tau_req", "tau_body", "p_WB", "p_WC", "P_d")}
    sensors = None if sc.sensing is None else Sensors(sc.sensing)
    if sensors is not None and params.estimator is None:
        raise ValueError("a sensing scenario needs StepParams.estimator")
    est_rows = []
    nu_last = None
    chain = None
    gain = None
    if sc.actuators is not None:
        from .thrusters import build_chain
        if params.actuation is None:
            raise ValueError("an actuator-chain scenario needs StepParams.actuation (an Allocation)")
        chain = build_chain(sc.actuators, sc.plant_dt_s)
        gain = float(sc.actuators.pilot_gain) if sc.pilot_gain_read else None
        n_sub = max(1, int(round(dt / sc.plant_dt_s)))
        h_sub = dt / n_sub
        sat = []
    t0 = time.perf_counter()
    diverged = None
    for k in range(n):
        t = k * dt
        if not all(map(math.isfinite, plant.x)) or max(map(abs, plant.x)) > 1e4:
            # the loop went unstable (e.g. the raw estimator): stop, say when; 10 km or 10 km/s
            # (rad/s) is no vehicle, and stopping there keeps the plant's floats from overflowing
            diverged = t
            break
        obj = sc.obj.motion(t)
        veh = VehicleState(plant.p_WB, plant.R_WB, plant.nu)
        Mbar = None if tuner is None else tuple(tuner.Mbar)
        if sensors is None:
            state, o = step(params, state, StepInputs(t, veh, obj, Mbar=Mbar, pilot_gain=gain))
            P, R_CB = o.rel.P, o.rel.R_CB
        else:
            att, pos, poses = sensors.step(t, veh.p_WB, veh.R_WB, veh.nu, obj.p_WC, obj.R_WC)
            state, o = step(params, state, StepInputs(t, t=t, attitude=att, position=pos, poses=poses, Mbar=Mbar,
                                                      pilot_gain=gain))
            # errors always against the TRUE object and vehicle, never the estimate
            R_CW = obj.R_WC.T
            P, R_CB = R_CW @ (veh.p_WB - obj.p_WC), R_CW @ veh.R_WB
            e = o.estimate
            if e.ready:
                est_rows.append(_est_row(t, e, veh, obj, nu_last, dt))
            nu_last = vec(veh.nu)
        out["pos_err"].append(P - o.ref.P_d)
        out["R_CB"].append(R_CB)
        out["R_d"].append(o.ref.R_d)
        out["tau_req"].append(o.tau_req)
        out["p_WB"].append(veh.p_WB)
        out["p_WC"].append(obj.p_WC)
        out["P_d"].append(o.ref.P_d)
        if chain is None:
            w = [a * x for a, x in zip(auth, o.tau_applied)]
            out["tau_body"].append(np.array(w))
            plant.advance(w, dt)
        else:
            # commands -> sim.pilot -> 50 Hz read -> mixing -> T200 + lag, at the plant's sub-step
            cm = o.commands
            if sc.actuators.command_mode == "rc_override":
                chain.send_rc_override(t, cm.rc_pwm)
            else:
                chain.send_manual_control(t, *cm.manual)
            acc = [0.0] * 6
            for j in range(n_sub):
                w = [a * x for a, x in zip(auth, chain.advance(t + j * h_sub, h_sub))]
                plant.advance(w, h_sub)
                acc = [a + b for a, b in zip(acc, w)]
            out["tau_body"].append(np.array(acc) / n_sub)
            sat.append(any(cm.saturated))
        if tuner is not None:
            tuner.observe(t, None if o.terms is None else o.terms.Cx_e, None if o.guard is None else o.guard.score)
            if tuner.done:
                break
    if tuner is not None and diverged is not None:
        tuner.abort(f"the plant diverged at {diverged:.2f} s")
    wall = time.perf_counter() - t0
    a = {k: np.array(v) for k, v in out.items()}
    stats = None
    if sensors is not None:
        stats = _est_stats(est_rows)
        stats["pose_dropped"] = sensors.pose.dropped
        stats["rejections"] = {k: v for k, v in rejections(state.estimator).items() if v}
    n = len(a["pos_err"])
    log = RunLog(np.arange(n) * dt, a["pos_err"], a["R_CB"], a["R_d"], a["tau_req"], a["tau_body"],
                  a["p_WB"], a["p_WC"], a["P_d"], wall, stats,
                  None if chain is None else np.array(sat, dtype=bool))
    log.diverged_s = diverged
    return log


def start_pose_in_C(sc: Scenario) -> tuple:
    """The vehicle's pose relative to the object at the scenario's start: (P in C, R_CB)."""
    obj = sc.obj.motion(0.0)
    R_WB = euler_to_R(*sc.vehicle_euler0_rad)
    return obj.R_WC.T @ (np.asarray(sc.vehicle_p0_m, float) - obj.p_WC), obj.R_WC.T @ R_WB


def tune(scenario: Scenario, params: StepParams, settings=None, reference_config=None, identified=(False,) * 6):
    """Remark 5 offline, as `relsvc tune` does it on a vehicle (relsvc/tune.py): the scenario's
    vehicle keeps station where it starts relative to the object, with the `excite`
    reference's excitation, while the tuner raises Mbar. Returns the done Tuner."""
    from dataclasses import replace
    from relsvc import config as config_mod
    from relsvc.tune import TuneSettings, Tuner
    settings = TuneSettings() if settings is None else settings
    refs = config_mod.load(None).reference if reference_config is None else reference_config
    P0, R0 = start_pose_in_C(scenario)
    ref = refs.build("excite", {"P_m": [float(v) for v in P0], "R_d": [[float(v) for v in r] for r in R0]})
    tuner = Tuner(params.gains.floats[0], settings, identified)
    sc = replace(scenario, duration_s=settings.max_s + settings.approach_s + settings.settle_s + settings.measure_s)
    run(sc, replace(params, reference=ref), tuner)
    return tuner


def _angle_between(A, B) -> float:
    """The rotation angle of A B^T for row-major 9-sequences: tr(A B^T) is sum(A * B)."""
    c = 0.5 * (sum(map(operator.mul, A, B)) - 1.0)
    return math.acos(max(-1.0, min(1.0, c)))


def _est_row(t, e, veh, obj, nu_last, dt):
    """One tick's estimation errors, all against the truth: the object's v, w, a in W, the
    relative velocity dP/dt in C (what the law's KD term sees, eq. 5), the vehicle's twist and
    its acceleration over the last period, the pose age. On plain floats (e.floats, the
    estimate the law used): statistics only, and numpy on 3-vectors would cost a fifth of an
    offline mission."""
    p_hat, R_hat, nu_hat, nd, o = e.floats
    p_true, R_true, nu_true = vec(veh.p_WB), r9(veh.R_WB), vec(veh.nu)
    tru = obj.floats
    rel_hat = relative_f(p_hat, R_hat, nu_hat, o)
    rel_true = relative_f(p_true, R_true, nu_true, tru)
    acc_true = None if nu_last is None else [(a - b) / dt for a, b in zip(nu_true[:3], nu_last[:3])]
    return (math.dist(o.v_WC, tru.v_WC), math.dist(o.w_WC, tru.w_WC), math.dist(o.a_WC, tru.a_WC), e.pose_age_s,
            math.dist(rel_hat.Cnu[:3], rel_true.Cnu[:3]), math.dist(rel_hat.P, rel_true.P),
            math.dist(nu_hat[:3], nu_true[:3]), math.dist(nu_hat[3:], nu_true[3:]),
            math.nan if nd is None or acc_true is None else math.dist(nd[:3], acc_true),
            _angle_between(o.R_WC, tru.R_WC), _angle_between(rel_hat.R_CB, rel_true.R_CB),
            _angle_between(R_hat, R_true))


def _est_stats(rows) -> dict:
    """RMS of the per-tick error norms over the ticks with an estimate; p99 of the pose age."""
    if not rows:
        return {"ticks": 0}
    A = np.array(rows, dtype=float)

    def rms(col):
        x = A[:, col]
        x = x[np.isfinite(x)]
        return float(np.sqrt(np.mean(x ** 2))) if len(x) else None

    return {"vel_rmse_m_s": rms(0), "angvel_rmse_rad_s": rms(1), "acc_rmse_m_s2": rms(2),
            "pose_age_p99_ms": float(np.percentile(A[:, 3], 99) * 1e3),
            "rel_vel_rmse_m_s": rms(4), "rel_pos_rmse_m": rms(5), "vehicle_vel_rmse_m_s": rms(6),
            "vehicle_rate_rmse_rad_s": rms(7), "vehicle_acc_rmse_m_s2": rms(8),
            "obj_att_rmse_rad": rms(9), "rel_att_rmse_rad": rms(10), "vehicle_att_rmse_rad": rms(11),
            "ticks": len(rows)}

"""Estimation for the relative TDC: what the law needs, from what a vehicle measures.

    update(params, state, t, attitude, position, poses, tau_prev, Mbar) -> (state, Estimate)

Pure (no clock, no I/O): the state is an immutable tuple tree, so the daemon, the offline
runner and the replay give the same answer for the same samples. Every sample that is
malformed, non-finite, not a rotation, from the future, too old, or not newer than the newest
accepted one of its stream is refused and counted (`rejections(state)`), never raised.
All numbers below: the paper's 120 s mission, tools/table1.py --chain sensing, default
sensing of sim/sensors.py, seed 1, x/y/z RMSE in mm and MTI_pos in N/s.

Vehicle (eq. 1-4, 12, 25). The law needs the body twist nu and, for the time-delay estimate,
the acceleration nu_dot(t-L) over the last period. 0.02 m/s of telemetry noise differenced
over L = 10 ms is ~3 m/s^2 (the issue measured MTI_pos ~1700 N/s for it), and a low-pass in the
loop adds lag that the TDE turns into instability. So each axis runs a two-state Kalman filter
on the law's own model M_e nu_dot = tau(t-L) - H, H a random walk: the twist is predicted every
tick with the wrench that really acted (a step in tau moves the estimate in the same tick) and
corrected by the telemetry, compared with the estimate at the sample's own stamp. The TDE gets
the model's acceleration (tau(t-L) - H_hat)/M_e, so eq. (25) becomes a disturbance observer and
telemetry noise reaches the wrench only through the slow H channel. The filter's error obeys
s^2 + k1 s + (M_e/M) k2 = 0: stable for any M_e > 0, but H must absorb (M - M_e) nu_dot, which
is as fast as the wrench, so M_e should be the vehicle's inertia, not Mbar:
    M_e = Mbar (10, 10, 10, 0.3 ...):          236 / 434 / 417 mm, MTI 1467 (almost unstable)
    M_e = BlueROV2 M diagonal (the default):  19.3 / 20.5 / 27.7 mm, MTI 519
    M_e = 0.8 M / 1.25 M:                      20.1 / 22.6 / 29.7, MTI 437 / 18.9 / 19.5 / 26.6, MTI 634
The H bandwidth (twist_bandwidth_rad_s, from which the random-walk intensity follows) hardly
moves the RMSE; it sets the force noise: 5 / 10 / 20 rad/s gave MTI 416 / 446 / 581 (40 s).
The rotational axes (rot_bandwidth_rad_s) want a fast H: the attitude dynamics are coupled to
the translational acceleration through m r_g and, with the ArduSub chain, to the thrust lag;
10 / 30 / 60 / 120 rad/s gave 3.2 / 1.6 / 1.45 / 1.35 deg pitch on --chain full (60 s).
Attitude: a complementary filter on SO(3) (propagated with the filtered body rates, pulled to
each ATTITUDE sample with time constant attitude_tau_s) with a Mahony integral that removes the
rate bias. Position: the body velocity integrated in W (odometry: smooth) plus an offset that
follows LOCAL_POSITION_NED with time constant position_tau_s.

Object. With the pose measured in {B} (the default) the object is tracked in the vehicle's
odometry frame, p_WC = p_odo(t_m) + R_WB(t_m) p_BC and R_WC = R_WB(t_m) R_BC, with the
vehicle's state at the instant the pose was measured (from a short tick history). A slowly
wrong vehicle velocity, position or attitude (the telemetry's biases) then moves the object's
estimate the same way and cancels in the relative pose and twist the law uses (eq. 5-7).
Feeding the true object in W with the estimated vehicle instead gave 62 / 62 / 100 mm. With the
pose in {W} the vehicle's position error enters P directly.
Object models (`object_model`); all predict from the measurement instant to the control instant
(latency compensation) and report the newest pose's age and a 1-sigma uncertainty:
- "wave" (chosen): per axis the value, a drift rate (random walk) and a lightly damped
  oscillator at the dominant wave period on the rate: the marine wave-frequency model of DP
  wave filters (_wave_F), the attitude on the same left SO(3) error state as "kf". The period
  of each group is found from the poses (_track), wave_period_s is only its prior:
  16.0 / 16.1 / 20.7 mm, 0.30 / 0.38 / 0.35 deg, MTI 209 (seeds 2 / 3: 16.3 / 16.9 / 23.2,
  19.8 / 16.6 / 24.1); --chain full 25.7 / 17.9 / 23.9 mm, 0.43 / 1.11 / 0.86 deg, MTI 157.
  Other object motions, same defaults (wave / kf, x / y / z mm): a 14 s wave 14.7 / 14.1 /
  17.8 vs 16.7 / 18.6 / 22.0; 7 s 22.6 / 19.2 / 30.4 vs 30.3 / 31.8 / 49.3; 5 s 38.4 / 37.0 /
  56.8 vs 79.6 / 73.0 / 125.6; no wave at all (drift and sink only) 13.2 / 13.4 / 16.2 vs
  15.9 / 18.2 / 21.6; poses at 10 / 30 Hz 21.4 / 17.8 / 25.9 vs 21.5 / 23.2 / 31.9 and
  17.3 / 12.8 / 17.9 vs 17.2 / 16.6 / 21.9; 1 deg pose noise 23.8 / 24.5 / 32.4 vs 31.5 /
  35.2 / 45.2; 0.3-1 s loss bursts every 30 s 18.3 / 18.5 / 22.4 vs 22.9 / 29.3 / 31.4. With
  the period held at its prior instead, a 7 s wave gave 50 / 50 /
  88 mm and a 5 s one 197 / 200 / 375: a fixed period is worse than "kf" once it is 30 %
  off, hence the tracker. Tuning (seed 1, z mm): wave_rate_m_s 0.01 / 0.03 / 0.1 / 0.2
  gave 34.6 / 25.2 / 21.5 / 20.8 (seed 2: 58.2 / 34.8 / 26.0 / 23.9); at wave_rate_m_s 0.03,
  damping 0.05 / 0.1 / 0.2 gave 24.6 / 25.2 / 29.0 (0.1 kept: a real sea is broader than
  the simulator's single sine) and wave_ang_rate_rad_s 0.015 / 0.03 / 0.05 gave 28.2 / 25.2
  / 24.6 with MTI 149 / 179 / 214. Its start is slower: over the first 5 / 5-10 s of the
  mission 45 / 22 / 40 and 26 / 19 / 34 mm against kf's 42 / 18 / 31 and 26 / 12 / 29 (the
  oscillator's long memory; a 4x smaller or larger prior on the wave states changed it by
  < 3 mm), better from 10 s on. Still over issue 4's bound on --chain full: pitch 1.11 deg.
  The actuator chain alone (truth in) gives 0.77, noise-free sensing 1.01, and neither the
  vehicle filter's rot_bandwidth_rad_s (30 / 120 / 300 / 1000: 1.43 / 1.11 / 1.09 / 1.09) nor
  attitude_tau_s (0.05 / 0.15 / 0.3 / 0.8: 1.08 / 1.09 / 1.11 / 1.17) moves it; a larger
  rotational model inertia does (0.4 / 0.6 / 1.0 / 2.0: 1.07 / 1.04 / 1.01 / 0.98) but makes
  the ideal-actuation loop unstable from 0.6 (49 deg roll; 2.0 diverges at 1 s).
- "kf": constant-acceleration Kalman filter per axis (continuous white jerk), the
  attitude with the same model on a left SO(3) error state R = exp(dtheta) R_hat, w and dw in
  W: 19.7 / 20.7 / 27.9 mm, 0.41 / 0.42 / 0.46 deg, MTI 468 (seeds 2-4: z 28.7 / 29.6 / 28.0);
  --chain full 28.5 / 24.6 / 34.0 mm, 0.52 / 1.25 / 1.05 deg, MTI 332. No tuning breaks its
  plateau: ang_jerk_rad_s3 0.03 / 0.07 / 0.15 / 0.3 times output_tau_s 0 / 0.2 / 0.45 / 1.0
  gave at best 19.3 / 20.1 / 27.2 mm (MTI 684) and at most ~1 mm better on any axis than the
  default.
- "poly": least squares, order 2, over a sliding window (1 s), rotation vectors about the
  newest sample: 43.4 / 27.5 / 31.0 mm, 0.49 / 0.65 / 0.80 deg, MTI 894.
- "kf4": constant jerk (white snap), same structure: 23.7 / 23.6 / 29.7 mm, 0.47 / 0.43 /
  0.47 deg, MTI 407.
- "raw": newest sample, finite differences, no latency compensation (with the raw vehicle
  model): the loop goes unstable.
What limits them is the object's attitude and angular velocity at frequencies the loop passes:
the law's position error is P = R_CW (p_WB - p_WC) with |P| 3.5-5 m, so an attitude error d
moves the vehicle by |P| d, and its relative velocity contains wC x P. With the CA model the
rotation error was 9.9 mrad (noise 15 mrad at the sample), 1.3 mrad of it lag: polynomial
models trade the 0.5 deg / 15 Hz noise against lag on the 0.1 Hz rocking, and lowering the
noise intensity (CA or constant jerk, any order up to 5) lets the lag grow faster than the
noise falls. A model of the motion itself (the oscillator) escapes that trade: w error 0.048
-> 0.023 rad/s, relative velocity 0.141 -> 0.078 m/s. Not the limit: the vehicle's telemetry
(all its noise and biases off: 19.7 / 20.8 / 27.9 -> 19.3 / 20.5 / 27.9 mm with "kf"), which is
why the object is not tracked relative to the body; the 50 ms latency (noise-free poses:
12.0 / 9.9 / 17.0 mm with it, 12.0 / 8.5 / 14.5 without). Substituting the true w alone took
40 s of the mission from 21 / 23 / 34 mm to 15 / 11 / 16; the true R_WC alone only to
21 / 19 / 32. A filter's w is also not the
derivative of its own attitude (it is corrected in jumps), and with KP = 9, KD = 12 a slow
velocity error e_v leaves 1.33 s * e_v of position error: so the law is handed an output stage
whose attitude is integrated from the rate it is also handed (_follow; noise-free poses:
17.9 / 12.1 / 22.6 -> 11.2 / 6.2 / 11.5 mm; with "wave" at wave_rate_m_s 0.03, output_tau_s
0 / 0.25 / 0.45 / 1.0 gave 18.7 / 17.7 / 24.8, 18.2 / 16.0 / 24.4, 17.8 / 16.0 / 22.6,
18.2 / 17.1 / 24.2 mm). Gaps: the accelerations are let go after
coast_accel_after_s (Singer-like coasting), the prediction stops advancing after max_coast_s
(`pose_lost`), `pose_stale` after stale_after_s.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from operator import add
from typing import NamedTuple

import numpy as np

from .views import Estimate, ObjectF  # noqa: F401 (Estimate re-exported)
from .so3 import exp9, log9, mm, mmt, mtv, mv, ortho9, quat9

STREAMS = ("attitude", "position", "pose")
REASONS = ("malformed", "nonfinite", "not_rotation", "future", "stale", "out_of_order")
_NR = len(REASONS)
_DEG = math.pi / 180.0
_I9 = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
_Z3 = (0.0, 0.0, 0.0)

@dataclass(frozen=True)
class EstimatorParams:
    vehicle_model: str = "kf"           # "kf" | "raw" (newest telemetry, TDC differences it)
    object_model: str = "wave"          # "wave" | "kf" | "kf4" | "poly" | "raw"
    L: float = 0.01                     # control period (= TdcGains.L) [s]
    # the inertia the twist filter predicts with (diagonal, 6: rigid body + added mass). The
    # default is the BlueROV2 Heavy of Wu 2018 (shared/reference/bluerov2.md 1a: m 11.5 kg,
    # I 0.16 kg m^2, added mass 5.5/12.7/14.57 kg, 0.12 kg m^2); None: the law's Mbar, which
    # the module docstring shows to be far too small for this filter.
    model_inertia: tuple | None = (17.0, 24.2, 26.07, 0.28, 0.28, 0.28)
    # vehicle telemetry, as the filter assumes it (sim/sensors.py defaults)
    telemetry_rate_hz: float = 50.0
    velocity_noise_m_s: float = 0.02
    rate_noise_deg_s: float = 0.5
    twist_bandwidth_rad_s: float = 5.0     # observer bandwidth for H (sets the random walk)
    rot_bandwidth_rad_s: float = 120.0
    attitude_tau_s: float = 0.3
    position_tau_s: float = 2.0
    # object pose, as the filter assumes it
    pose_position_noise_m: float = 0.01
    pose_angle_noise_deg: float = 0.5
    jerk_m_s3: float = 0.1             # white-jerk intensity [m/s^3/sqrt(Hz)] of the CA model
    ang_jerk_rad_s3: float = 0.07
    snap_m_s4: float = 0.05             # white-snap intensity of the constant-jerk model ("kf4")
    ang_snap_rad_s4: float = 0.05
    poly_window_s: float = 1.0
    # wave model ("wave", see _wave_F and the module docstring for the numbers): the prior of
    # the dominant period (the tracker replaces it), the oscillator's relative damping, the
    # RMS wave velocities it expects (the 0.2 m heave at 0.1 Hz is 0.09 m/s, the 0.1 rad
    # rocking 0.044 rad/s per axis) and the drift's random walk
    wave_period_s: float = 10.0
    wave_damping: float = 0.1
    wave_rate_m_s: float = 0.2          # RMS of the wave velocity the model expects
    wave_ang_rate_rad_s: float = 0.03   # and of the wave angular velocity
    drift_acc_m_s2: float = 0.001
    drift_ang_rad_s2: float = 0.001
    wave_adapt_tau_s: float = 20.0      # memory of the period estimate; 0: keep wave_period_s
    wave_track_tau_s: float = 4.0       # the slow mean the period tracker measures deviations from
    wave_period_range_s: tuple = (3.0, 30.0)
    # output stage: the pose handed to the law follows the filter's with this time constant
    # while its velocity is the pose's own derivative (see _follow); 0 disables it
    output_tau_s: float = 0.45
    output_tau_pos_s: float | None = 0.0    # the same for the position; None: output_tau_s
    poly_order: int = 2
    # validity
    max_pose_age_s: float = 0.5         # older poses are refused as stale
    max_telemetry_age_s: float = 0.25
    future_tolerance_s: float = 0.002   # clock jitter allowed between stamps and the tick
    quat_norm_tolerance: float = 0.01
    stale_after_s: float = 0.25         # pose_stale when the newest pose is older
    max_coast_s: float = 2.0            # the prediction stops advancing (pose_lost) after this
    coast_accel_after_s: float = 0.15   # beyond this without a pose the acceleration decays
    coast_accel_tau_s: float = 0.3
    history_s: float = 0.6

    def __post_init__(self):
        if self.vehicle_model not in ("kf", "raw"):
            raise ValueError(f"estimator.vehicle_model {self.vehicle_model!r}: 'kf' or 'raw'")
        if self.object_model not in ("kf", "kf4", "wave", "poly", "raw"):
            raise ValueError(f"estimator.object_model {self.object_model!r}: 'kf', 'kf4', 'wave', 'poly' or 'raw'")
        if not (isinstance(self.wave_damping, (int, float)) and 0.0 < self.wave_damping < 1.0):
            raise ValueError(f"estimator.wave_damping must be in (0, 1), got {self.wave_damping!r}")
        for k in ("L", "telemetry_rate_hz", "velocity_noise_m_s", "rate_noise_deg_s",
                  "twist_bandwidth_rad_s", "rot_bandwidth_rad_s", "attitude_tau_s",
                  "position_tau_s", "pose_position_noise_m", "pose_angle_noise_deg", "jerk_m_s3",
                  "ang_jerk_rad_s3", "snap_m_s4", "wave_period_s", "wave_rate_m_s", "wave_ang_rate_rad_s",
                  "drift_acc_m_s2", "drift_ang_rad_s2", "wave_track_tau_s", "ang_snap_rad_s4", "poly_window_s", "max_pose_age_s", "max_telemetry_age_s",
                  "stale_after_s", "max_coast_s", "history_s", "quat_norm_tolerance",
                  "coast_accel_after_s", "coast_accel_tau_s"):
            if k == "output_tau_s":
                continue
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0.0):
                raise ValueError(f"estimator.{k} must be a finite number > 0, got {v!r}")
        if not (isinstance(self.output_tau_s, (int, float)) and math.isfinite(self.output_tau_s)
                and self.output_tau_s >= 0.0):
            raise ValueError(f"estimator.output_tau_s must be a finite number >= 0, got {self.output_tau_s!r}")
        if self.model_inertia is not None:
            mi = tuple(self.model_inertia)
            if len(mi) != 6 or not all(isinstance(v, (int, float)) and math.isfinite(v) and v > 0 for v in mi):
                raise ValueError(f"estimator.model_inertia must be 6 finite numbers > 0, got {mi!r}")
        if self.poly_order not in (1, 2):
            raise ValueError(f"estimator.poly_order must be 1 or 2, got {self.poly_order!r}")
        if self.history_s < self.max_pose_age_s:
            # a pose is placed in W with the vehicle's state at its own stamp: keep that long
            raise ValueError(f"estimator.history_s ({self.history_s}) must be >= max_pose_age_s "
                             f"({self.max_pose_age_s})")

    @cached_property
    def history_len(self) -> int:
        """Ticks kept in the vehicle's history (for placing late poses in W)."""
        return max(2, int(round(self.history_s / self.L)) + 1)

    @cached_property
    def model(self) -> tuple:
        """(inertia, H random-walk intensity) of the twist filter when model_inertia is set."""
        return _model(self, self.model_inertia)

    @staticmethod
    def raw() -> "EstimatorParams":
        return EstimatorParams(vehicle_model="raw", object_model="raw")


# ------------------------------------------------------------------------------------------
# state

class VehicleFilter(NamedTuple):
    t: float                 # time of the state (last tick)
    nu: tuple                # body twist estimate, 6
    H: tuple                 # eq. (12) lumped term per axis, 6 [N, N m]
    P: tuple                 # per-axis covariance (P_nn, P_nH, P_HH), 6 triples
    R: tuple                 # R_WB, 9
    bg: tuple                # rate bias estimate, 3 [rad/s]
    p_odo: tuple             # integral of R v: the frame the object is tracked in (body mode)
    off: tuple               # LOCAL_POSITION_NED - p_odo, followed slowly
    t_att: float             # newest accepted attitude stamp
    t_pos: float
    have_att: bool
    have_vel: bool
    nu_dot: tuple            # model acceleration over the last period, 6


class ObjectKF(NamedTuple):
    t: float                 # time of the state = newest accepted measurement
    p: tuple
    v: tuple
    a: tuple
    Pp: tuple                # shared per-axis 3x3 covariance (00, 01, 02, 11, 12, 22)
    R: tuple                 # R_WC
    w: tuple                 # in W
    dw: tuple
    PR: tuple


class ObjectPoly(NamedTuple):
    t: float                 # newest sample time (the fit's origin)
    buf: tuple               # ((t, p, R), ...) within the window
    c: tuple                 # (p0, v, a) at t, 3-tuples
    Rref: tuple
    cr: tuple                # (phi0, w, dw)
    sig: tuple               # (x^T (X^T X)^-1 x evaluated needs the inverse) -> the 3x3 inverse, 9


class ObjectRaw(NamedTuple):
    t: float
    buf: tuple               # last three ((t, p_W, R_WC))
    p: tuple
    v: tuple
    a: tuple
    R: tuple
    w: tuple
    dw: tuple


class EstimatorState(NamedTuple):
    t: float                 # last update instant
    veh: object              # VehicleFilter | None
    hist: tuple              # ((t, p_odo, R_WB), ...) newest last
    obj: object              # ObjectKF | ObjectPoly | ObjectRaw | None
    t_pose: float            # newest accepted pose stamp
    counts: tuple            # rejections, len(STREAMS) * len(REASONS)
    accepted: tuple          # accepted samples per stream
    raw_att: object          # newest accepted samples (raw vehicle model)
    raw_pos: object
    out: object = None       # (t, p, v, R, w): the output stage's pose and its rates


def initial_state(params: EstimatorParams | None = None) -> EstimatorState:
    return EstimatorState(-math.inf, None, (), None, -math.inf, (0,) * (len(STREAMS) * _NR),
                          (0,) * len(STREAMS), None, None)


def rejections(state: EstimatorState) -> dict:
    """{'pose.stale': n, ...} for every stream and reason (zeros included)."""
    return {f"{s}.{r}": state.counts[i * _NR + j]
            for i, s in enumerate(STREAMS) for j, r in enumerate(REASONS)}


def accepted(state: EstimatorState) -> dict:
    return dict(zip(STREAMS, state.accepted))


# ------------------------------------------------------------------------------------------
# sample checks: each returns a reason index or -1 and the converted fields

def _fin(*xs) -> bool:
    for x in xs:
        if not math.isfinite(x):
            return False
    return True


_F64 = np.dtype(np.float64)


def _vec(a, n):
    if type(a) is np.ndarray and a.dtype is _F64 and a.shape == (n,):
        return tuple(a.tolist())         # the decoders' and sensors' own form: no copy
    v = np.asarray(a, dtype=float).reshape(-1)
    if v.shape != (n,):
        raise ValueError("shape")
    return tuple(v.tolist())


def _check_time(t, t_rx, t_now, t_last, max_age, tol):
    if not isinstance(t, (int, float)) or not isinstance(t_rx, (int, float)):
        return 0
    if not _fin(t, t_rx):
        return 1
    if t > t_now + tol or t > t_rx + tol:
        return 3
    if t_now - t > max_age:
        return 4
    if t <= t_last:
        return 5
    return -1


def _check_quat(q, tol):
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return abs(n - 1.0) <= tol


def _parse_att(s, t_now, t_last, prm):
    try:
        t, t_rx = s.t, s.t_rx
        q, w = _vec(s.q_WB, 4), _vec(s.w_B, 3)
    except (AttributeError, TypeError, ValueError):
        return 0, None
    if not _fin(*q, *w):
        return 1, None
    r = _check_time(t, t_rx, t_now, t_last, prm.max_telemetry_age_s, prm.future_tolerance_s)
    if r == 1 or r == 0:
        return r, None
    if not _check_quat(q, prm.quat_norm_tolerance):
        return 2, None
    return r, (float(t), quat9(q), w)


def _parse_pos(s, t_now, t_last, prm):
    try:
        t, t_rx = s.t, s.t_rx
        p, v = _vec(s.p_W, 3), _vec(s.v_W, 3)
    except (AttributeError, TypeError, ValueError):
        return 0, None
    if not _fin(*p, *v):
        return 1, None
    r = _check_time(t, t_rx, t_now, t_last, prm.max_telemetry_age_s, prm.future_tolerance_s)
    return r, (float(t), p, v)


def _parse_pose(s, t_now, t_last, prm):
    try:
        t, t_rx, frame = s.t, s.t_rx, s.frame
        p, q = _vec(s.p, 3), _vec(s.q, 4)
    except (AttributeError, TypeError, ValueError):
        return 0, None
    if frame not in ("body", "world"):
        return 0, None
    if not _fin(*p, *q):
        return 1, None
    r = _check_time(t, t_rx, t_now, t_last, prm.max_pose_age_s, prm.future_tolerance_s)
    if r == 1 or r == 0:
        return r, None
    if not _check_quat(q, prm.quat_norm_tolerance):
        return 2, None
    return r, (float(t), frame, p, quat9(q))


# ------------------------------------------------------------------------------------------
# vehicle

def _model(prm: EstimatorParams, Mbar):
    """The twist filter's inertia (6 floats) and its H random-walk intensity q_H."""
    Mb = tuple(map(float, Mbar))
    return Mb, _veh_noise(prm, Mb)[1]


def _veh_noise(prm: EstimatorParams, Mbar):
    """Per-axis measurement variance r and H random-walk intensity q_H.
    For a random-walk disturbance seen through a velocity measurement the steady-state filter's
    bandwidth is omega = (q_H / (Mbar^2 r Ts))^(1/4): q_H is set from the bandwidth asked for."""
    Ts = 1.0 / prm.telemetry_rate_hz
    rv = prm.velocity_noise_m_s ** 2
    rw = (prm.rate_noise_deg_s * _DEG) ** 2
    kv = prm.twist_bandwidth_rad_s ** 4 * rv * Ts
    kw = prm.rot_bandwidth_rad_s ** 4 * rw * Ts
    return (rv, rv, rv, rw, rw, rw), (kv * Mbar[0] * Mbar[0], kv * Mbar[1] * Mbar[1], kv * Mbar[2] * Mbar[2],
                                      kw * Mbar[3] * Mbar[3], kw * Mbar[4] * Mbar[4], kw * Mbar[5] * Mbar[5])


def _veh_predict(vf: VehicleFilter, t: float, tau, Mbar, qH) -> VehicleFilter:
    dt = t - vf.t
    if not dt > 0.0:
        return vf
    dt = min(dt, 0.5)   # a stalled loop must not integrate a stale wrench for long
    nu, H, P = vf.nu, vf.H, vf.P
    acc = ((tau[0] - H[0]) / Mbar[0], (tau[1] - H[1]) / Mbar[1], (tau[2] - H[2]) / Mbar[2],
           (tau[3] - H[3]) / Mbar[3], (tau[4] - H[4]) / Mbar[4], (tau[5] - H[5]) / Mbar[5])
    nu_n = (nu[0] + acc[0] * dt, nu[1] + acc[1] * dt, nu[2] + acc[2] * dt,
            nu[3] + acc[3] * dt, nu[4] + acc[4] * dt, nu[5] + acc[5] * dt)
    Pn = []
    for i in range(6):
        pnn, pnh, phh = P[i]
        g = dt / Mbar[i]
        Pn.append((pnn - 2.0 * g * pnh + g * g * phh, pnh - g * phh, phh + qH[i] * dt))
    R = vf.R
    # p_odo: integral of R v over the period (midpoint velocity, start attitude)
    vm = (0.5 * (nu[0] + nu_n[0]), 0.5 * (nu[1] + nu_n[1]), 0.5 * (nu[2] + nu_n[2]))
    dp = mv(R, vm)
    po = vf.p_odo
    R = mm(R, exp9(0.5 * (nu[3] + nu_n[3]) * dt, 0.5 * (nu[4] + nu_n[4]) * dt, 0.5 * (nu[5] + nu_n[5]) * dt))
    return VehicleFilter(t, nu_n, H, tuple(Pn), R, vf.bg,
                         (po[0] + dp[0] * dt, po[1] + dp[1] * dt, po[2] + dp[2] * dt), vf.off,
                         vf.t_att, vf.t_pos, vf.have_att, vf.have_vel, acc)


def _hist_at(hist, t, now):
    """(p_odo, R_WB, nu) at t from the tick history plus `now` = (t, p, R, nu), linear between
    ticks (R: the nearer tick; ticks are 10 ms apart, the vehicle turns < 0.01 rad in that);
    clamped to the ends."""
    if t >= now[0] or not hist:
        return now[1], now[2], now[3]
    b = now
    for k in range(len(hist) - 1, -1, -1):      # newest first; b: the entry after a
        a = hist[k]
        if t >= a[0]:
            t0, t1 = a[0], b[0]
            if t == t0:                 # a sample on a tick (the usual case offline)
                return a[1], a[2], a[3]
            s = (t - t0) / (t1 - t0) if t1 > t0 else 1.0
            p = (a[1][0] + s * (b[1][0] - a[1][0]), a[1][1] + s * (b[1][1] - a[1][1]),
                 a[1][2] + s * (b[1][2] - a[1][2]))
            na, nb = a[3], b[3]
            nu = tuple([na[i] + s * (nb[i] - na[i]) for i in range(6)])
            return p, (b[2] if s >= 0.5 else a[2]), nu
        b = a
    h = hist[0]
    return h[1], h[2], h[3]


def _veh_att_update(vf, prm, t_s, R_m, w_m, hist, Ts, Mbar):
    if not vf.have_att:
        P = list(vf.P)
        rw = (prm.rate_noise_deg_s * _DEG) ** 2
        for i in range(3, 6):
            P[i] = (rw, 0.0, Mbar[i] ** 2)      # H unknown at start: 1 rad/s^2 through Mbar
        nu = vf.nu[:3] + tuple(w_m)
        return vf._replace(R=R_m, nu=nu, P=tuple(P), t_att=t_s, have_att=True), hist
    _, R_h, nu_h = _hist_at(hist, t_s, (vf.t, vf.p_odo, vf.R, vf.nu))
    # attitude: pull toward the measurement (world-frame error), Mahony integral on the bias
    d = log9(mmt(R_m, R_h))
    kp = 1.0 / prm.attitude_tau_s
    ka = min(1.0, kp * Ts)
    ki = 0.25 * kp * kp * Ts
    R = ortho9(mm(exp9(ka * d[0], ka * d[1], ka * d[2]), vf.R))
    dB = mtv(R, d)
    bg = (vf.bg[0] - ki * dB[0], vf.bg[1] - ki * dB[1], vf.bg[2] - ki * dB[2])
    z = (w_m[0] - bg[0], w_m[1] - bg[1], w_m[2] - bg[2])
    nu, H, P = list(vf.nu), list(vf.H), list(vf.P)
    rw = (prm.rate_noise_deg_s * _DEG) ** 2
    age = max(0.0, vf.t - t_s)
    corr = []
    for j in range(3):
        i = 3 + j
        corr.append((i,) + _kf_scalar(nu, H, P, i, z[j] - nu_h[i], rw, age / Mbar[i]))
    return (vf._replace(R=R, bg=bg, nu=tuple(nu), H=tuple(H), P=tuple(P), t_att=t_s),
            _carry_back(hist, t_s, corr, Mbar))


def _kf_scalar(nu, H, P, i, innov, r, g=0.0):
    """One axis's update with a sample `age` seconds old (g = age / M_e), its innovation
    formed against the estimate at the sample's stamp; returns (dnu, dH), the correction at the
    stamp. The correction of H has acted on nu since then (nu_dot = (tau - H) / M_e), so nu also
    moves by -g dH: without that term the correction of a late sample feeds back like a delayed
    loop, and the rotational axes' fast H (rot_bandwidth_rad_s 120) made the loop diverge once
    samples were 20 ms old (--chain full, telemetry latency_s 0.01 / 0.02 s: pitch 0.59 deg /
    diverged; with it 0.65 / 0.61 deg, x/y/z within 0.2 mm). The same correction is carried into
    the stored history (_carry_back)."""
    pnn, pnh, phh = P[i]
    S = pnn + r
    k1, k2 = pnn / S, pnh / S
    dnu, dH = k1 * innov, k2 * innov
    nu[i] += dnu - g * dH
    H[i] += dH
    P[i] = ((1.0 - k1) * pnn, (1.0 - k1) * pnh, phh - k2 * pnh)
    return dnu, dH


def _carry_back(hist, t_s, corr, Mbar):
    """The stored estimates from t_s on, corrected as if the sample of stamp t_s had been taken
    in at its stamp: nu_i moves by dnu_i - (t - t_s) dH_i / M_e,i (`corr`: (i, dnu_i, dH_i)).
    A later sample's innovation is then formed against an estimate that already holds this
    correction. Without it, with more than one sample in flight (telemetry 30 ms or more late at
    50 Hz), each was corrected for again and the filter diverged (a known motion with samples
    40 ms late: errors ~1e20 within 20 s; with it, exact)."""
    k = len(hist)
    while k > 0 and hist[k - 1][0] >= t_s:
        k -= 1
    if k == len(hist):
        return hist
    fixed = []
    for t, p, R, nu in hist[k:]:
        dt = t - t_s
        nu = list(nu)
        for i, dnu, dH in corr:
            nu[i] += dnu - dt * dH / Mbar[i]
        fixed.append((t, p, R, tuple(nu)))
    return hist[:k] + tuple(fixed)


def _veh_pos_update(vf, prm, t_s, p_m, v_m, hist, Ts, Mbar):
    if not vf.have_att:
        return vf, hist      # cannot rotate v_W into B yet: wait for the first attitude
    if not vf.have_vel:
        vB = mtv(vf.R, v_m)
        P = list(vf.P)
        rv = prm.velocity_noise_m_s ** 2
        for i in range(3):
            # H unknown at start: 1 m/s^2 through Mbar as its 1-sigma
            P[i] = (rv, 0.0, Mbar[i] ** 2)
        return (vf._replace(nu=vB + vf.nu[3:], P=tuple(P), p_odo=p_m, off=_Z3, t_pos=t_s, have_vel=True),
                hist)
    p_h, R_h, nu_h = _hist_at(hist, t_s, (vf.t, vf.p_odo, vf.R, vf.nu))
    z = mtv(R_h, v_m)
    nu, H, P = list(vf.nu), list(vf.H), list(vf.P)
    rv = prm.velocity_noise_m_s ** 2
    age = max(0.0, vf.t - t_s)
    corr = []
    for i in range(3):
        corr.append((i,) + _kf_scalar(nu, H, P, i, z[i] - nu_h[i], rv, age / Mbar[i]))
    kp = min(1.0, Ts / prm.position_tau_s)
    o = vf.off
    off = tuple(o[i] + kp * (p_m[i] - p_h[i] - o[i]) for i in range(3))
    return (vf._replace(nu=tuple(nu), H=tuple(H), P=tuple(P), off=off, t_pos=t_s),
            _carry_back(hist, t_s, corr, Mbar))


def _new_vehicle(t):
    # covariances are set by the first attitude / velocity sample (_veh_att_update, _veh_pos_update)
    return VehicleFilter(t, (0.0,) * 6, (0.0,) * 6, (_Z3,) * 6, _I9, _Z3, _Z3, _Z3,
                         -math.inf, -math.inf, False, False, (0.0,) * 6)


# ------------------------------------------------------------------------------------------
# object models

def _ca_Q(q, dt):
    """Continuous white-jerk process noise of the constant-acceleration model over dt."""
    d2 = dt * dt
    d3 = d2 * dt
    return (q * d3 * d2 / 20.0, q * d2 * d2 / 8.0, q * d3 / 6.0, q * d3 / 3.0, q * d2 / 2.0, q * dt)


def _ca_predict_P(P, dt, dt_q, q):
    p00, p01, p02, p11, p12, p22 = P
    h = 0.5 * dt * dt
    # F = [[1, dt, h], [0, 1, dt], [0, 0, 1]]; F P F^T
    a00 = p00 + 2 * dt * p01 + 2 * h * p02 + dt * dt * p11 + 2 * dt * h * p12 + h * h * p22
    a01 = p01 + dt * p11 + h * p12 + dt * (p02 + dt * p12 + h * p22)
    a02 = p02 + dt * p12 + h * p22
    a11 = p11 + 2 * dt * p12 + dt * dt * p22
    a12 = p12 + dt * p22
    Q = _ca_Q(q, dt_q)
    return (a00 + Q[0], a01 + Q[1], a02 + Q[2], a11 + Q[3], a12 + Q[4], p22 + Q[5])


def _ca_var0(P, dt, dt_q, q):
    """The (0, 0) element of _ca_predict_P: the predicted variance of the value itself."""
    p00, p01, p02, p11, p12, p22 = P
    h = 0.5 * dt * dt
    d5 = dt_q ** 5
    return (p00 + 2 * dt * p01 + 2 * h * p02 + dt * dt * p11 + 2 * dt * h * p12 + h * h * p22
            + q * d5 / 20.0)


def _ca_gain(P, r):
    S = P[0] + r
    k = (P[0] / S, P[1] / S, P[2] / S)
    p00, p01, p02, p11, p12, p22 = P
    Pn = (p00 - k[0] * p00, p01 - k[0] * p01, p02 - k[0] * p02,
          p11 - k[1] * p01, p12 - k[1] * p02, p22 - k[2] * p02)
    return k, Pn


def _kf_new(t, p, R, prm):
    rp = prm.pose_position_noise_m ** 2
    ra = (prm.pose_angle_noise_deg * _DEG) ** 2
    # unknown motion at the first sample: 0.5 m/s, 0.3 m/s^2, 0.3 rad/s, 0.3 rad/s^2 (1 sigma)
    return ObjectKF(t, p, _Z3, _Z3, (rp, 0.0, 0.0, 0.25, 0.0, 0.09), R, _Z3, _Z3,
                    (ra, 0.0, 0.0, 0.09, 0.0, 0.09))


def _coast(dt, prm):
    """Gains (g0, g1, g2) of the acceleration in the predicted (a, v, p) over dt. Constant
    acceleration for up to coast_accel_after_s (the normal sample spacing), then the
    acceleration decays with coast_accel_tau_s (the mean of a Singer model): a noisy
    acceleration estimate extrapolated quadratically through a 1 s gap put the angle off by
    ~0.02 rad, i.e. 7 cm at the petal's 3.5 m, in the first runs."""
    T0 = prm.coast_accel_after_s
    if dt <= T0:
        return 1.0, dt, 0.5 * dt * dt
    tau = prm.coast_accel_tau_s
    s_ = dt - T0
    e = math.exp(-s_ / tau)
    return e, T0 + tau * (1.0 - e), 0.5 * T0 * T0 + T0 * s_ + tau * s_ - tau * tau * (1.0 - e)


def _kf_update(o: ObjectKF, t, p_m, R_m, prm) -> ObjectKF:
    dt_q = min(t - o.t, 60.0)
    dt = min(dt_q, prm.max_coast_s)
    g0, g1, h = _coast(dt, prm)
    qp, qr = prm.jerk_m_s3 ** 2, prm.ang_jerk_rad_s3 ** 2
    # position (per axis, unrolled: this runs at the pose rate inside the tick)
    op, ov, oa = o.p, o.v, o.a
    (k0, k1, k2), Pp = _ca_gain(_ca_predict_P(o.Pp, dt, dt_q, qp), prm.pose_position_noise_m ** 2)
    e0 = p_m[0] - (op[0] + ov[0] * dt + oa[0] * h)
    e1 = p_m[1] - (op[1] + ov[1] * dt + oa[1] * h)
    e2 = p_m[2] - (op[2] + ov[2] * dt + oa[2] * h)
    p = (op[0] + ov[0] * dt + oa[0] * h + k0 * e0, op[1] + ov[1] * dt + oa[1] * h + k0 * e1,
         op[2] + ov[2] * dt + oa[2] * h + k0 * e2)
    v = (ov[0] + oa[0] * g1 + k1 * e0, ov[1] + oa[1] * g1 + k1 * e1, ov[2] + oa[2] * g1 + k1 * e2)
    a = (oa[0] * g0 + k2 * e0, oa[1] * g0 + k2 * e1, oa[2] * g0 + k2 * e2)
    # attitude, left error R = exp(d) R_hat (eq. 5's wC_W lives in W too)
    ow, odw = o.w, o.dw
    R = mm(exp9(ow[0] * dt + odw[0] * h, ow[1] * dt + odw[1] * h, ow[2] * dt + odw[2] * h), o.R)
    (k0, k1, k2), PR = _ca_gain(_ca_predict_P(o.PR, dt, dt_q, qr), (prm.pose_angle_noise_deg * _DEG) ** 2)
    d0, d1, d2 = log9(mmt(R_m, R))
    R = ortho9(mm(exp9(k0 * d0, k0 * d1, k0 * d2), R))
    w = (ow[0] + odw[0] * g1 + k1 * d0, ow[1] + odw[1] * g1 + k1 * d1, ow[2] + odw[2] * g1 + k1 * d2)
    dw = (odw[0] * g0 + k2 * d0, odw[1] * g0 + k2 * d1, odw[2] * g0 + k2 * d2)
    return ObjectKF(t, p, v, a, Pp, R, w, dw, PR)


def _kf_predict(o: ObjectKF, t, prm):
    dt_q = max(0.0, t - o.t)
    dt = min(dt_q, prm.max_coast_s)
    g0, g1, h = _coast(dt, prm)
    op, ov, oa, ow, odw = o.p, o.v, o.a, o.w, o.dw
    p = (op[0] + ov[0] * dt + oa[0] * h, op[1] + ov[1] * dt + oa[1] * h, op[2] + ov[2] * dt + oa[2] * h)
    v = (ov[0] + oa[0] * g1, ov[1] + oa[1] * g1, ov[2] + oa[2] * g1)
    R = mm(exp9(ow[0] * dt + odw[0] * h, ow[1] * dt + odw[1] * h, ow[2] * dt + odw[2] * h), o.R)
    w = (ow[0] + odw[0] * g1, ow[1] + odw[1] * g1, ow[2] + odw[2] * g1)
    sp = _ca_var0(o.Pp, dt, dt_q, prm.jerk_m_s3 ** 2)
    sr = _ca_var0(o.PR, dt, dt_q, prm.ang_jerk_rad_s3 ** 2)
    if g0 != 1.0:
        oa = (oa[0] * g0, oa[1] * g0, oa[2] * g0)
        odw = (odw[0] * g0, odw[1] * g0, odw[2] * g0)
    return p, v, oa, R, w, odw, math.sqrt(sp), math.sqrt(sr)


class ObjectKFn(NamedTuple):
    """Order-n polynomial Kalman filter (n = 4: constant jerk, white snap): per axis the state is
    the value and its first n-1 derivatives, with one n x n covariance shared by the three axes
    (same model, same noise)."""
    t: float
    X: tuple                 # n 3-tuples: position and its derivatives
    P: tuple                 # n x n, tuple of row tuples
    R: tuple
    XR: tuple                # n 3-tuples: (0, w, dw, ddw); the first is the error angle, reset to 0
    PR: tuple


def _Fn(n, dt):
    return tuple(tuple(dt ** (j - i) / math.factorial(j - i) if j >= i else 0.0 for j in range(n))
                 for i in range(n))


def _Qn(n, dt, q):
    """Continuous white noise of intensity q on the n-th derivative, integrated over dt."""
    Q = []
    for i in range(n):
        a = n - 1 - i
        Q.append(tuple(q * dt ** (a + (n - 1 - j) + 1) / ((a + (n - 1 - j) + 1) * math.factorial(a)
                                                         * math.factorial(n - 1 - j)) for j in range(n)))
    return tuple(Q)


def _Pn_predict(P, dt, dt_q, q):
    n = len(P)
    F = _Fn(n, dt)
    Q = _Qn(n, dt_q, q)
    FP = [[sum(F[i][k] * P[k][j] for k in range(i, n)) for j in range(n)] for i in range(n)]
    return tuple(tuple(sum(FP[i][k] * F[j][k] for k in range(j, n)) + Q[i][j] for j in range(n))
                 for i in range(n))


def _Xn_predict(X, dt):
    n = len(X)
    F = _Fn(n, dt)
    return tuple(tuple(sum(F[i][k] * X[k][ax] for k in range(i, n)) for ax in range(3)) for i in range(n))


def _Kn_update(P, r):
    n = len(P)
    S = P[0][0] + r
    K = tuple(P[i][0] / S for i in range(n))
    return K, tuple(tuple(P[i][j] - K[i] * P[0][j] for j in range(n)) for i in range(n))


def _kfn_new(t, p, R, prm, n=4):
    rp = prm.pose_position_noise_m ** 2
    ra = (prm.pose_angle_noise_deg * _DEG) ** 2
    # first sample: unknown motion, 1-sigma 0.5 m/s, 0.3 m/s^2, 0.3 m/s^3 (angles 0.3 rad/s, ...)
    d = [rp, 0.25, 0.09, 0.09]
    dr = [ra, 0.09, 0.09, 0.09]
    P = tuple(tuple(d[i] if i == j else 0.0 for j in range(n)) for i in range(n))
    PR = tuple(tuple(dr[i] if i == j else 0.0 for j in range(n)) for i in range(n))
    Z = (_Z3,) * (n - 1)
    return ObjectKFn(t, (p,) + Z, P, R, (_Z3,) + Z, PR)


def _kfn_update(o: ObjectKFn, t, p_m, R_m, prm) -> ObjectKFn:
    dt_q = min(t - o.t, 60.0)
    dt = min(dt_q, prm.max_coast_s)
    n = len(o.X)
    X = _Xn_predict(o.X, dt)
    K, P = _Kn_update(_Pn_predict(o.P, dt, dt_q, prm.snap_m_s4 ** 2), prm.pose_position_noise_m ** 2)
    e = tuple(p_m[ax] - X[0][ax] for ax in range(3))
    X = tuple(tuple(X[i][ax] + K[i] * e[ax] for ax in range(3)) for i in range(n))
    XR = _Xn_predict(o.XR, dt)
    R = mm(exp9(*XR[0]), o.R)
    K, PR = _Kn_update(_Pn_predict(o.PR, dt, dt_q, prm.ang_snap_rad_s4 ** 2),
                       (prm.pose_angle_noise_deg * _DEG) ** 2)
    d = log9(mmt(R_m, R))
    R = ortho9(mm(exp9(K[0] * d[0], K[0] * d[1], K[0] * d[2]), R))
    XR = (_Z3,) + tuple(tuple(XR[i][ax] + K[i] * d[ax] for ax in range(3)) for i in range(1, n))
    return ObjectKFn(t, X, P, R, XR, PR)


def _kfn_predict(o: ObjectKFn, t, prm):
    dt_q = max(0.0, t - o.t)
    dt = min(dt_q, prm.max_coast_s)
    X = _Xn_predict(o.X, dt)
    XR = _Xn_predict(o.XR, dt)
    R = mm(exp9(*XR[0]), o.R)
    sp = _Pn_predict(o.P, dt, dt_q, prm.snap_m_s4 ** 2)[0][0]
    sr = _Pn_predict(o.PR, dt, dt_q, prm.ang_snap_rad_s4 ** 2)[0][0]
    return X[0], X[1], X[2], R, XR[1], XR[2], math.sqrt(sp), math.sqrt(sr)



# ---- wave model ---------------------------------------------------------------------------
# Per axis (position in W; attitude as the left error angle in W, like "kf") the state is
#   x = [value, drift rate b, wave rate u, wave acceleration u']
#   value' = b + u,   b' = n_b (random walk),   u'' = -w0^2 u - 2 zeta w0 u' + n_u
# i.e. the marine wave-frequency model (a lightly damped second-order oscillator at the
# dominant wave frequency, as in DP wave filters) on top of a slowly wandering drift.
# One 4 x 4 covariance per group (the three axes share model and noise). The wave frequency
# of each group is adapted (see _wave_adapt).

class ObjectWave(NamedTuple):
    t: float
    X: tuple                 # 4 3-tuples: p, v_drift, v_wave, a_wave
    P: tuple                 # 4 x 4 symmetric: (00, 01, 02, 03, 11, 12, 13, 22, 23, 33)
    R: tuple
    XR: tuple                # (0, w_drift, w_wave, dw_wave); the first is the error angle, reset to 0
    PR: tuple
    w0: float                # wave frequency of the position group [rad/s]
    w0r: float               # and of the attitude group
    trp: object              # WaveTrack of the position, None when not adapting
    trr: object              # and of the attitude (rotation vector about the first sample)
    R0: tuple                # that reference


_GL5 = ((0.0469100770306680, 0.1184634425280945), (0.2307653449471585, 0.2393143352496832),
        (0.5, 0.2844444444444444), (0.7692346550528415, 0.2393143352496832),
        (0.9530899229693320, 0.1184634425280945))     # Gauss-Legendre nodes, weights on [0, 1]


def _wave_F(dt, w0, z):
    """Closed-form transition over dt: the oscillator block Phi = exp(A2 dt), A2 = [[0, 1],
    [-w0^2, -2 z w0]] (underdamped), and the value's row [1, dt, i0, i1] with
    [i0, i1] = row 0 of A2^-1 (Phi - I) (the integral of u over dt)."""
    wd = w0 * math.sqrt(1.0 - z * z)
    e = math.exp(-z * w0 * dt)
    c, s = math.cos(wd * dt), math.sin(wd * dt) / wd
    f00, f01 = e * (c + z * w0 * s), e * s
    f10, f11 = -e * w0 * w0 * s, e * (c - z * w0 * s)
    k = 1.0 / (w0 * w0)
    i0 = k * (-2.0 * z * w0 * (f00 - 1.0) - f10)
    i1 = k * (-2.0 * z * w0 * f01 - (f11 - 1.0))
    return ((1.0, dt, i0, i1), (0.0, 1.0, 0.0, 0.0), (0.0, 0.0, f00, f01), (0.0, 0.0, f10, f11))


def _wave_Q1(h, w0, z, qu, qb):
    """Process noise over h <= 0.5 s as the 10 distinct entries (00, 01, 02, 03, 11, 12, 13,
    22, 23, 33): the drift's random walk exactly, the oscillator's by 5-point Gauss-Legendre of
    int F(s) g g^T F(s)^T ds, g = e_3 (the column F(s) g = (i1, 0, f01, f11)), smooth over
    1 / w0 >= 0.5 s: within 1e-14 of the matrix exponential (Van Loan, scipy) for h = 0.07 and
    0.5 s when this was written; tests/test_estimator.py checks it against a fine quadrature."""
    wd = w0 * math.sqrt(1.0 - z * z)
    zw = z * w0
    k = 1.0 / (w0 * w0)
    q00 = q02 = q03 = q22 = q23 = q33 = 0.0
    for xi, wi in _GL5:
        t = h * xi
        e = math.exp(-zw * t)
        c, sn = math.cos(wd * t), math.sin(wd * t) / wd
        f01, f11 = e * sn, e * (c - zw * sn)
        g0 = k * (-2.0 * zw * f01 - (f11 - 1.0))
        w = qu * wi * h
        q00 += w * g0 * g0
        q02 += w * g0 * f01
        q03 += w * g0 * f11
        q22 += w * f01 * f01
        q23 += w * f01 * f11
        q33 += w * f11 * f11
    h2 = h * h
    return (q00 + qb * h2 * h / 3.0, qb * h2 / 2.0, q02, q03, qb * h, 0.0, 0.0, q22, q23, q33)


def _fpf(F, P):
    """F P F^T for the wave transition's structure, P and the result as 10 distinct entries."""
    (_, a1, a2, a3), _, (_, _, b2, b3), (_, _, c2, c3) = F
    p00, p01, p02, p03, p11, p12, p13, p22, p23, p33 = P
    r01 = p01 + a1 * p11 + a2 * p12 + a3 * p13       # rows of F P: (F P)[0][1..3] ...
    r02 = p02 + a1 * p12 + a2 * p22 + a3 * p23
    r03 = p03 + a1 * p13 + a2 * p23 + a3 * p33
    r00 = p00 + a1 * p01 + a2 * p02 + a3 * p03
    r22, r23 = b2 * p22 + b3 * p23, b2 * p23 + b3 * p33     # (F P)[2][2..3]
    r32, r33 = c2 * p22 + c3 * p23, c2 * p23 + c3 * p33     # (F P)[3][2..3]
    return (r00 + a1 * r01 + a2 * r02 + a3 * r03, r01, b2 * r02 + b3 * r03, c2 * r02 + c3 * r03,
            p11, b2 * p12 + b3 * p13, c2 * p12 + c3 * p13,
            b2 * r22 + b3 * r23, c2 * r22 + c3 * r23, c2 * r32 + c3 * r33)


def _wave_Q(dt, w0, z, qu, qb):
    """Process noise over any dt (10 distinct entries): chained in <= 0.5 s steps,
    Q(a + h) = F(h) Q(a) F(h)^T + Q(h)."""
    n = max(1, int(math.ceil(dt / 0.5)))
    h = dt / n
    Qh = _wave_Q1(h, w0, z, qu, qb)
    Q = Qh
    if n > 1:
        F = _wave_F(h, w0, z)
        for _ in range(n - 1):
            Q = tuple(map(add, _fpf(F, Q), Qh))
    return Q


def _wave_q(rms, w0, z):
    """White-noise intensity on u' that keeps u at the given RMS: the stationary variance of
    the oscillator is q / (4 zeta w0^3), so q scales with the frequency cubed."""
    return 4.0 * z * w0 ** 3 * rms * rms


def _wave_X(X, F):
    (a0, a1, a2, a3), _, (_, _, b2, b3), (_, _, c2, c3) = F
    x, b, u, du = X
    return ((x[0] + a1 * b[0] + a2 * u[0] + a3 * du[0], x[1] + a1 * b[1] + a2 * u[1] + a3 * du[1],
             x[2] + a1 * b[2] + a2 * u[2] + a3 * du[2]), b,
            (b2 * u[0] + b3 * du[0], b2 * u[1] + b3 * du[1], b2 * u[2] + b3 * du[2]),
            (c2 * u[0] + c3 * du[0], c2 * u[1] + c3 * du[1], c2 * u[2] + c3 * du[2]))


def _wave_new(t, p, R, prm):
    rp = prm.pose_position_noise_m ** 2
    ra = (prm.pose_angle_noise_deg * _DEG) ** 2
    # unknown motion at the first sample, 1 sigma: drift 0.5 m/s (0.3 rad/s), wave 0.3 m/s
    # and 0.3 m/s^2 (rad/s, rad/s^2)
    P = (rp, 0.0, 0.0, 0.0, 0.25, 0.0, 0.0, 0.09, 0.0, 0.09)
    PR = (ra, 0.0, 0.0, 0.0, 0.09, 0.0, 0.0, 0.09, 0.0, 0.09)
    w0 = 2.0 * math.pi / prm.wave_period_s
    ad = prm.wave_adapt_tau_s > 0.0
    return ObjectWave(t, (p, _Z3, _Z3, _Z3), P, R, (_Z3, _Z3, _Z3, _Z3), PR, w0, w0,
                      _track_new(p, prm) if ad else None, _track_new(_Z3, prm) if ad else None, R)


def _wave_gain(P, F, dt_q, w0, z, qu, qb, r):
    Pp = _fpf(F, P)
    if dt_q > 0.0:
        Pp = tuple(map(add, Pp, _wave_Q(dt_q, w0, z, qu, qb)))
    p00, p01, p02, p03, p11, p12, p13, p22, p23, p33 = Pp
    S = p00 + r
    k0, k1, k2, k3 = p00 / S, p01 / S, p02 / S, p03 / S
    return (k0, k1, k2, k3), (p00 - k0 * p00, p01 - k0 * p01, p02 - k0 * p02, p03 - k0 * p03,
                              p11 - k1 * p01, p12 - k1 * p02, p13 - k1 * p03,
                              p22 - k2 * p02, p23 - k2 * p03, p33 - k3 * p03)


class WaveTrack(NamedTuple):
    """The dominant wave period of one group (position or attitude), from the measurements
    alone (not from the oscillator it tunes, see _track)."""
    m: tuple                 # slow mean of the measured value per axis
    r: tuple                 # its rate (a drifting object moves)
    var: tuple               # mean square of the deviation per axis
    s: tuple                 # Schmitt-trigger side per axis (+1 / -1 / 0 unknown)
    tc: tuple                # time of the last crossing per axis
    T: float                 # period estimate [s]


def _track_new(y, prm):
    return WaveTrack(tuple(y), _Z3, _Z3, (0, 0, 0), (-math.inf,) * 3, prm.wave_period_s)


def _track(tr: WaveTrack, t, dt, y, sigma, prm) -> WaveTrack:
    """Half-periods between hysteresis crossings of the measured value's deviation from a slow
    mean (critically damped second order, time constant wave_track_tau_s: it follows a drift
    without lag and passes a wave longer than 2 pi tau / 3). Decoupled from the oscillator it
    tunes on purpose: a frequency read off the oscillator's own states (E[u'^2] / E[u^2])
    followed the model's w0 rather than the data (w0 = 0.31 / 0.63 / 1.26 rad/s reported 0.51
    / 0.57 / 2.0 for a 0.63 rad/s wave) and, fed back, ran to the end of the range; a mean
    carried by the filter's drift rate let the drift soak up a mis-tuned wave and never saw it.
    The hysteresis is half the deviation's RMS, and at least 4 sigma of the sample noise, so
    noise makes no crossings."""
    tau = prm.wave_track_tau_s
    k1, k2 = 2.0 / tau, 1.0 / (tau * tau)
    a = min(1.0, dt / prm.wave_adapt_tau_s)
    lo, hi = prm.wave_period_range_s
    m, r, var, s, tc, T = list(tr.m), list(tr.r), list(tr.var), list(tr.s), list(tr.tc), tr.T
    h3 = 4.0 * sigma
    for i in range(3):
        mi = m[i] + r[i] * dt
        e = y[i] - mi
        m[i] = mi + k1 * dt * e
        r[i] += k2 * dt * e
        var[i] += a * (e * e - var[i])
        h = 0.5 * math.sqrt(var[i])
        if h < h3:
            h = h3
        side = 1 if e > h else (-1 if e < -h else 0)
        if side != 0 and side != s[i]:
            if s[i] != 0:
                half = t - tc[i]
                if 0.5 * lo <= half <= 0.5 * hi:
                    T += min(1.0, 2.0 * half / prm.wave_adapt_tau_s) * (2.0 * half - T)
            s[i], tc[i] = side, t
    return WaveTrack(tuple(m), tuple(r), tuple(var), tuple(s), tuple(tc), T)


def _axpy(x, k, e):
    """x + k e for 3-vectors"""
    return (x[0] + k * e[0], x[1] + k * e[1], x[2] + k * e[2])


def _wave_update(o: ObjectWave, t, p_m, R_m, prm) -> ObjectWave:
    dt_q = min(t - o.t, 60.0)
    dt = min(dt_q, prm.max_coast_s)
    z = prm.wave_damping
    F = _wave_F(dt, o.w0, z)
    X = _wave_X(o.X, F)
    K, P = _wave_gain(o.P, F, dt_q, o.w0, z, _wave_q(prm.wave_rate_m_s, o.w0, z), prm.drift_acc_m_s2 ** 2,
                      prm.pose_position_noise_m ** 2)
    e = (p_m[0] - X[0][0], p_m[1] - X[0][1], p_m[2] - X[0][2])
    X = tuple([_axpy(x, k, e) for x, k in zip(X, K)])
    F = _wave_F(dt, o.w0r, z)
    XR = _wave_X(o.XR, F)
    R = mm(exp9(*XR[0]), o.R)
    K, PR = _wave_gain(o.PR, F, dt_q, o.w0r, z, _wave_q(prm.wave_ang_rate_rad_s, o.w0r, z), prm.drift_ang_rad_s2 ** 2,
                       (prm.pose_angle_noise_deg * _DEG) ** 2)
    d = log9(mmt(R_m, R))
    R = ortho9(mm(exp9(K[0] * d[0], K[0] * d[1], K[0] * d[2]), R))
    XR = (_Z3, _axpy(XR[1], K[1], d), _axpy(XR[2], K[2], d), _axpy(XR[3], K[3], d))
    trp, trr, w0, w0r = o.trp, o.trr, o.w0, o.w0r
    if trp is not None and dt > 0.0:
        trp = _track(trp, t, dt, p_m, prm.pose_position_noise_m, prm)
        trr = _track(trr, t, dt, log9(mmt(R_m, o.R0)), prm.pose_angle_noise_deg * _DEG, prm)
        w0, w0r = 2.0 * math.pi / trp.T, 2.0 * math.pi / trr.T
    return ObjectWave(t, X, P, R, XR, PR, w0, w0r, trp, trr, o.R0)


def _wave_var0(P, F, dt_q, w0, z, qu, qb):
    """The predicted variance of the value itself (the (0, 0) entry of F P F^T + Q)."""
    a, b, c, d = F[0]
    p00, p01, p02, p03, p11, p12, p13, p22, p23, p33 = P
    v = (a * a * p00 + b * b * p11 + c * c * p22 + d * d * p33
         + 2.0 * (a * b * p01 + a * c * p02 + a * d * p03 + b * c * p12 + b * d * p13 + c * d * p23))
    if not dt_q > 0.0:
        return v
    if w0 * dt_q < 0.3:
        # the control instant is 50-120 ms past the newest pose: the leading terms (the
        # oscillator's column is ~ s^2 / 2 for w0 s << 1) are within 1 % there and save the
        # quadrature on every tick
        return v + qu * dt_q ** 5 / 20.0 + qb * dt_q ** 3 / 3.0
    return v + _wave_Q(dt_q, w0, z, qu, qb)[0]


def _wave_predict(o: ObjectWave, t, prm):
    dt_q = max(0.0, t - o.t)
    dt = min(dt_q, prm.max_coast_s)
    z = prm.wave_damping
    F = _wave_F(dt, o.w0, z)
    Fr = _wave_F(dt, o.w0r, z)
    p, vb, vu, au = _wave_X(o.X, F)
    th, wb, wu, dwu = _wave_X(o.XR, Fr)
    R = mm(exp9(*th), o.R)
    v = (vb[0] + vu[0], vb[1] + vu[1], vb[2] + vu[2])
    w = (wb[0] + wu[0], wb[1] + wu[1], wb[2] + wu[2])
    sp = _wave_var0(o.P, F, dt_q, o.w0, z, _wave_q(prm.wave_rate_m_s, o.w0, z), prm.drift_acc_m_s2 ** 2)
    sr = _wave_var0(o.PR, Fr, dt_q, o.w0r, z, _wave_q(prm.wave_ang_rate_rad_s, o.w0r, z), prm.drift_ang_rad_s2 ** 2)
    return p, v, au, R, w, dwu, math.sqrt(max(sp, 0.0)), math.sqrt(max(sr, 0.0))


def _poly_fit(buf, prm):
    """Least squares over the window: p(tau) = c0 + c1 tau + c2 tau^2 / 2, tau = t_i - t_newest;
    the orientation as rotation vectors phi_i = log(R_i R_newest^T), fitted the same way."""
    t_n, _, R_n = buf[-1]
    n = len(buf)
    order = min(prm.poly_order, n - 1)
    m = order + 1
    X = np.empty((n, m))
    Y = np.empty((n, 6))
    for i, (ti, pi, Ri) in enumerate(buf):
        tau = ti - t_n
        X[i, 0] = 1.0
        if m > 1:
            X[i, 1] = tau
        if m > 2:
            X[i, 2] = 0.5 * tau * tau
        Y[i, :3] = pi
        Y[i, 3:] = log9(mmt(Ri, R_n))
    XtX_inv = np.linalg.inv(X.T @ X)
    C = XtX_inv @ (X.T @ Y)
    Cf = np.zeros((3, 6))
    Cf[:m] = C
    Xi = np.zeros((3, 3))
    Xi[:m, :m] = XtX_inv
    c = tuple(tuple(float(x) for x in Cf[j, :3]) for j in range(3))
    cr = tuple(tuple(float(x) for x in Cf[j, 3:]) for j in range(3))
    return c, cr, tuple(float(x) for x in Xi.reshape(-1))


def _poly_update(o: ObjectPoly | None, t, p_m, R_m, prm) -> ObjectPoly:
    buf = ((o.buf if o is not None else ()) + ((t, p_m, R_m),))
    buf = tuple(b for b in buf if b[0] >= t - prm.poly_window_s)
    c, cr, sig = _poly_fit(buf, prm)
    return ObjectPoly(t, buf, c, R_m, cr, sig)


def _poly_predict(o: ObjectPoly, t, prm):
    dt = min(max(0.0, t - o.t), prm.max_coast_s)
    h = 0.5 * dt * dt
    c0, c1, c2 = o.c
    p = tuple(c0[i] + c1[i] * dt + c2[i] * h for i in range(3))
    v = tuple(c1[i] + c2[i] * dt for i in range(3))
    r0, r1, r2 = o.cr
    R = mm(exp9(*(r0[i] + r1[i] * dt + r2[i] * h for i in range(3))), o.Rref)
    w = tuple(r1[i] + r2[i] * dt for i in range(3))
    x = (1.0, dt, h)
    S = o.sig
    var = sum(x[i] * S[3 * i + j] * x[j] for i in range(3) for j in range(3))
    sp = prm.pose_position_noise_m * math.sqrt(max(var, 0.0))
    sr = prm.pose_angle_noise_deg * _DEG * math.sqrt(max(var, 0.0))
    return p, v, c2, R, w, r2, sp, sr


def _raw_update(o: ObjectRaw | None, t, p_m, R_m) -> ObjectRaw:
    buf = ((o.buf if o is not None else ()) + ((t, p_m, R_m),))[-3:]
    v = a = w = dw = _Z3
    if len(buf) >= 2:
        (t1, p1, R1), (t2, p2, R2) = buf[-2], buf[-1]
        v = tuple((p2[i] - p1[i]) / (t2 - t1) for i in range(3))
        w = tuple(x / (t2 - t1) for x in log9(mmt(R2, R1)))
        if len(buf) == 3:
            t0, p0, R0 = buf[0]
            v0 = tuple((p1[i] - p0[i]) / (t1 - t0) for i in range(3))
            w0 = tuple(x / (t1 - t0) for x in log9(mmt(R1, R0)))
            m = 0.5 * (t2 - t0)
            a = tuple((v[i] - v0[i]) / m for i in range(3))
            dw = tuple((w[i] - w0[i]) / m for i in range(3))
    return ObjectRaw(t, buf, p_m, v, a, R_m, w, dw)


# ------------------------------------------------------------------------------------------

def update(params: EstimatorParams, state: EstimatorState, t: float, attitude=(), position=(),
           poses=(), tau_prev=(0.0,) * 6, Mbar=(10.0, 10.0, 10.0, 0.3, 0.3, 0.3)
           ) -> tuple[EstimatorState, Estimate]:
    """One tick at controller time t with the samples that arrived since the last tick.

    tau_prev is the wrench that acted over the last period (tau(t-L) of eq. 25: after
    allocation and saturation), Mbar the law's diagonal inertia (eq. 12)."""
    prm = params
    counts, acc = state.counts, state.accepted      # copied on the first change only
    t = float(t)
    tau = tuple(map(float, tau_prev))
    Mb, qH = prm.model if prm.model_inertia is not None else _model(prm, Mbar)
    veh, hist, obj, t_pose = state.veh, state.hist, state.obj, state.t_pose
    raw_att, raw_pos = state.raw_att, state.raw_pos
    Ts = 1.0 / prm.telemetry_rate_hz

    # ---- vehicle --------------------------------------------------------------------------
    if prm.vehicle_model == "kf":
        if veh is None:
            veh = _new_vehicle(t)
        veh = _veh_predict(veh, t, tau, Mb, qH)
        if veh.t != t:
            veh = veh._replace(t=t)
    veh, raw_att, hist, counts, acc = _vehicle_stream(
        0, attitude, _parse_att, _veh_att_update, veh, raw_att, hist, counts, acc, t, prm, Ts, Mb)
    veh, raw_pos, hist, counts, acc = _vehicle_stream(
        1, position, _parse_pos, _veh_pos_update, veh, raw_pos, hist, counts, acc, t, prm, Ts, Mb)

    if veh is not None:
        v_ready = veh.have_att and veh.have_vel
        if v_ready:
            # eq. (25)'s acceleration: the model's, with the H that includes this tick's data
            Hv = veh.H
            nd = ((tau[0] - Hv[0]) / Mb[0], (tau[1] - Hv[1]) / Mb[1], (tau[2] - Hv[2]) / Mb[2],
                  (tau[3] - Hv[3]) / Mb[3], (tau[4] - Hv[4]) / Mb[4], (tau[5] - Hv[5]) / Mb[5])
            if nd != veh.nu_dot:
                veh = veh._replace(nu_dot=nd)
            pW, RW, nu = veh.p_odo, veh.R, veh.nu
            n = prm.history_len
            hist = (hist if len(hist) < n else hist[len(hist) + 1 - n:]) + ((t, pW, RW, nu),)
            off = veh.off
    else:
        v_ready = raw_att is not None and raw_pos is not None
        if v_ready:
            RW = raw_att[1]
            pW = raw_pos[1]
            nu = mtv(RW, raw_pos[2]) + tuple(raw_att[2])
            off = _Z3

    # ---- object ---------------------------------------------------------------------------
    for s in (sorted(poses, key=_stamp) if len(poses) > 1 else poses):
        r, f = _parse_pose(s, t, t_pose, prm)
        if r >= 0:
            counts = _bump(counts, 2 * _NR + r)
            continue
        if not v_ready and f[1] == "body":
            continue                  # no vehicle pose yet to place it in W: not a bad sample
        acc = _bump(acc, 2)
        t_m, frame, p_m, R_m = f
        if frame == "body":
            if prm.object_model == "raw" or veh is None:
                pv, Rv = pW, RW       # raw: as if the late sample were measured now
            else:
                pv, Rv, _ = _hist_at(hist, t_m, (t, pW, RW, nu))
            Rp = mv(Rv, p_m)
            pw = (pv[0] + Rp[0], pv[1] + Rp[1], pv[2] + Rp[2])
            Rw = mm(Rv, R_m)
        else:
            # tracked in the odometry frame like everything else: W minus the offset
            o_ = off if v_ready else _Z3
            pw = (p_m[0] - o_[0], p_m[1] - o_[1], p_m[2] - o_[2])
            Rw = R_m
        if prm.object_model == "kf":
            obj = _kf_new(t_m, pw, Rw, prm) if obj is None else _kf_update(obj, t_m, pw, Rw, prm)
        elif prm.object_model == "kf4":
            obj = _kfn_new(t_m, pw, Rw, prm) if obj is None else _kfn_update(obj, t_m, pw, Rw, prm)
        elif prm.object_model == "wave":
            obj = _wave_new(t_m, pw, Rw, prm) if obj is None else _wave_update(obj, t_m, pw, Rw, prm)
        elif prm.object_model == "poly":
            obj = _poly_update(obj, t_m, pw, Rw, prm)
        else:
            obj = _raw_update(obj, t_m, pw, Rw)
        t_pose = t_m

    age = t - t_pose
    if not (v_ready and obj is not None):
        new_state = EstimatorState(t, veh, hist, obj, t_pose, counts, acc, raw_att, raw_pos, state.out)
        # the vehicle alone may be ready (no pose yet): say what is known
        if v_ready:
            vp = ((pW[0] + off[0], pW[1] + off[1], pW[2] + off[2]), RW, nu,
                  None if veh is None else veh.nu_dot)
        else:
            vp = (None, None, None, None)
        return new_state, Estimate(False, *vp, None, age, True, age > prm.max_coast_s,
                                   math.inf, math.inf, None if veh is None or not v_ready else veh.H)
    if prm.object_model == "kf":
        p, v, a, R, w, dw, sp, sr = _kf_predict(obj, t, prm)
    elif prm.object_model == "kf4":
        p, v, a, R, w, dw, sp, sr = _kfn_predict(obj, t, prm)
    elif prm.object_model == "wave":
        p, v, a, R, w, dw, sp, sr = _wave_predict(obj, t, prm)
    elif prm.object_model == "poly":
        p, v, a, R, w, dw, sp, sr = _poly_predict(obj, t, prm)
    else:
        p, v, a, R, w, dw = obj.p, obj.v, obj.a, obj.R, obj.w, obj.dw
        sp = prm.pose_position_noise_m
        sr = prm.pose_angle_noise_deg * _DEG
    out = state.out
    if prm.object_model != "raw" and (prm.output_tau_s > 0.0 or (prm.output_tau_pos_s or 0.0) > 0.0):
        tp = prm.output_tau_s if prm.output_tau_pos_s is None else prm.output_tau_pos_s
        out = _follow(state.out, t, p, v, R, w, prm.output_tau_s, tp)
        _, p, v, R, w = out
    new_state = EstimatorState(t, veh, hist, obj, t_pose, counts, acc, raw_att, raw_pos, out)
    pC, pB = (p[0] + off[0], p[1] + off[1], p[2] + off[2]), (pW[0] + off[0], pW[1] + off[1], pW[2] + off[2])
    of = ObjectF(pC, R, v, a, w, dw)
    nd = veh.nu_dot if veh is not None else None
    return new_state, Estimate(True, pB, RW, nu, nd, of.motion(), age, age > prm.stale_after_s,
                               age > prm.max_coast_s, sp, sr, veh.H if veh is not None else None,
                               (pB, RW, nu, nd, of))


def _follow(out, t, p_f, v_f, R_f, w_f, tau, tau_p):
    """The output stage. A filter corrects its pose in jumps at each measurement, and its
    velocity is not the derivative of the pose it reports; the law (eq. 27) then sees a
    velocity error that is not the rate of its position error, and with KP = 9, KD = 12 a slow
    velocity error e_v leaves KD/KP e_v = 1.33 s * e_v of position error. With noise-free 15 Hz
    poses the CA filter's angular-velocity lag alone gave 17/12/23 mm (x/y/z) this way while
    its pose was within 3 mm. So the law gets a pose that is integrated from the velocity it
    also gets (forward Euler at the tick, as the law's own discretisation), steered to the
    filter's pose with time constant tau:
        p_o(t) = p_o(t-dt) + dt v_o(t-dt),   v_o(t) = v_f(t) + (p_f(t) - p_o(t)) / tau
        R_o(t) = exp(dt w_o(t-dt)) R_o(t-dt), w_o(t) = w_f(t) + log(R_f(t) R_o(t)^T) / tau
    """
    if out is None or not t > out[0]:
        if out is not None and t == out[0]:
            return out
        return (t, p_f, v_f, R_f, w_f)
    t0, p0, v0, R0, w0 = out
    dt = t - t0
    if dt > 4.0 * max(tau, tau_p):       # a long stall of the loop: restart on the filter
        return (t, p_f, v_f, R_f, w_f)
    if tau_p > 0.0:
        po = (p0[0] + dt * v0[0], p0[1] + dt * v0[1], p0[2] + dt * v0[2])
        k = 1.0 / tau_p
        vo = (v_f[0] + k * (p_f[0] - po[0]), v_f[1] + k * (p_f[1] - po[1]), v_f[2] + k * (p_f[2] - po[2]))
    else:
        po, vo = p_f, v_f
    if not tau > 0.0:
        return (t, po, vo, R_f, w_f)
    Ro = mm(exp9(dt * w0[0], dt * w0[1], dt * w0[2]), R0)
    k = 1.0 / tau
    d = log9(mmt(R_f, Ro))
    wo = (w_f[0] + k * d[0], w_f[1] + k * d[1], w_f[2] + k * d[2])
    return (t, po, vo, ortho9(Ro), wo)


_VEHICLE_STREAM_FIELDS = (("t_att", "have_att"), ("t_pos", "have_vel"))


def _vehicle_stream(k, samples, parse, apply, veh, raw, hist, counts, acc, t, prm, Ts, Mb):
    """Stream k's samples (0 attitude, 1 position) in stamp order: refused ones counted,
    accepted ones applied to the vehicle filter (or kept as the raw newest without one).
    Returns (veh, raw, hist, counts, acc)."""
    stamp, have = _VEHICLE_STREAM_FIELDS[k]
    t_last = getattr(veh, stamp) if veh is not None else (raw[0] if raw else -math.inf)
    for s in (sorted(samples, key=_stamp) if len(samples) > 1 else samples):
        r, f = parse(s, t, t_last, prm)
        if r >= 0:
            counts = _bump(counts, k * _NR + r)
            continue
        acc = _bump(acc, k)
        t_s = f[0]
        if veh is not None:
            dt_s = min(max(t_s - getattr(veh, stamp), 0.0), 0.2) if getattr(veh, have) else Ts
            veh, hist = apply(veh, prm, t_s, f[1], f[2], hist, dt_s, Mb)
        else:
            raw = f
        t_last = t_s
    return veh, raw, hist, counts, acc


def _bump(counts: tuple, i: int) -> tuple:
    return counts[:i] + (counts[i] + 1,) + counts[i + 1:]


def _stamp(s):
    """Sort key that never raises: malformed samples sort first and are refused one by one."""
    try:
        t = float(s.t)
        return t if math.isfinite(t) else -math.inf
    except (AttributeError, TypeError, ValueError):
        return -math.inf

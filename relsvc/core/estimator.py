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
follows LOCAL_POSITION_NED with time constant position_tau_s. A telemetry sample farther from
the prediction than the vehicle can move since the last one (jump_* parameters: an EKF reset
or glitch of the autopilot) is a jump, counted (`vehicle_jumps`): the offset, or the attitude
and its history, take the new value at once, where following it decayed for seconds (a 1 km
step for 1 s: 383 m off 1 s after the step back, 19 m after 6 s); after an attitude jump the
object restarts from its next pose (docs/safety.md).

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

Poses that lie (docs/pose_gate.md): every pose is tested against the object model's prediction
with the model's own uncertainty (_gate); one it cannot explain is an outlier, counted and not
fused, so the model stays with the stream it started on. Outliers beside that stream for
pose_conflict_s, or instead of it for pose_lock_lost_s, are `Estimate.pose_fault`; a new track
that is consistent with itself and alone for pose_reacquire_s is re-acquired.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any, Final, NamedTuple, Optional, Tuple, Union, cast

import numpy as np

from .views import Estimate, ObjectF  # noqa: F401 (Estimate re-exported)
from .so3 import M9, V3, V6, exp9, log9, mm, mmt, mtv, mv, ortho9, quat9

# plain-float shapes (V3, V6 and the row-major 3x3 M9 from so3.py)
V4 = Tuple[float, float, float, float]
P3 = Tuple[float, float, float]              # a vehicle axis's covariance (P_nn, P_nH, P_HH)
P6x3 = Tuple[P3, P3, P3, P3, P3, P3]
S6 = Tuple[float, float, float, float, float, float]           # symmetric 3x3, 6 distinct
S10 = Tuple[float, float, float, float, float, float, float, float, float, float]   # 4x4, 10
F4 = Tuple[V4, V4, V4, V4]                    # the wave transition, rows
X4 = Tuple[V3, V3, V3, V3]                    # four 3-vectors (value and its rates)
HistEntry = Tuple[float, V3, M9, V6]          # (t, p_odo, R_WB, nu)
Hist = Tuple[HistEntry, ...]
Counts = Tuple[int, ...]
Corr = Tuple[int, float, float]               # (axis, dnu, dH)
PoseSample = Tuple[float, V3, M9]             # (t, p_W, R_WC)
AttSample = Tuple[float, M9, V3]              # (t, R_WB, w_B)
PosSample = Tuple[float, V3, V3]              # (t, p_W, v_W)
Pred = Tuple[V3, V3, V3, M9, V3, V3, float, float]   # p, v, a, R, w, dw, sigma_p, sigma_theta
Out = Tuple[float, V3, V3, M9, V3]            # the output stage: (t, p, v, R, w)

STREAMS = ("attitude", "position", "pose")
REASONS = ("malformed", "nonfinite", "not_rotation", "future", "stale", "out_of_order", "outlier")
_NR: Final = len(REASONS)
_DEG: Final = math.pi / 180.0
# (not Final: mypyc leaves a Final fixed-length tuple of floats unset, "value for final name
# ... was not set" at its first use)
_I9: M9 = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
_Z3: V3 = (0.0, 0.0, 0.0)
_Z6: V6 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

@dataclass(frozen=True)
class EstimatorParams:
    vehicle_model: str = "kf"           # "kf" | "raw" (newest telemetry, TDC differences it)
    object_model: str = "wave"          # "wave" | "kf" | "kf4" | "poly" | "raw"
    L: float = 0.01                     # control period (= TdcGains.L) [s]
    # the inertia the twist filter predicts with (diagonal, 6: rigid body + added mass). The
    # default is the BlueROV2 Heavy of Wu 2018 (docs/bluerov2.md section 1a: m 11.5 kg,
    # I 0.16 kg m^2, added mass 5.5/12.7/14.57 kg, 0.12 kg m^2); None: the law's Mbar, which
    # the module docstring shows to be far too small for this filter.
    model_inertia: Sequence[float] | None = (17.0, 24.2, 26.07, 0.28, 0.28, 0.28)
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
    wave_period_range_s: Sequence[float] = (3.0, 30.0)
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
    # the pose gate (_gate): a pose whose innovation against the object model's prediction has
    # d2 = |e_p|^2 / S_p + |e_R|^2 / S_R beyond pose_gate (chi-square, 6 degrees of freedom:
    # 1e-6 of consistent poses lie beyond 36) is an outlier, counted and not fused. S adds to
    # the model's predicted variance and the pose noise what neither models: the vehicle's
    # attitude error times the range and the latency's residue (pose_gate_floor_m /
    # pose_gate_floor_deg, 1 sigma). 0: no gate.
    pose_gate: float = 36.0
    pose_gate_floor_m: float = 0.05
    pose_gate_floor_deg: float = 2.0
    # and a body-frame pose's stamp against the vehicle's time base (ArduSub's boot clock, the
    # recognition module's wall clock): placed with the vehicle's state at a wrong instant, a
    # pose moves by the vehicle's motion over the error, (|v| + |w| range, |w|) x this, 1 sigma
    pose_gate_timing_s: float = 0.1
    # outliers spanning pose_conflict_s while the locked stream still arrives (gaps shorter
    # than pose_conflict_gap_s): a conflict (`pose_fault`); outliers and no inlier for
    # pose_lock_lost_s: the lock is lost (`pose_fault`)
    pose_conflict_s: float = 1.0
    pose_conflict_gap_s: float = 0.5
    pose_lock_lost_s: float = 0.5
    # re-acquisition after a real jump of the object: pose_reacquire_n consecutive outliers,
    # each within pose_reacquire_step_m of the previous one (one object, not two streams),
    # and no inlier for pose_reacquire_s: the model restarts on the newest of them
    pose_reacquire_n: int = 10
    pose_reacquire_step_m: float = 0.3
    pose_reacquire_s: float = 1.0
    # a jump of the vehicle's telemetry (an EKF reset or glitch): a LOCAL_POSITION_NED farther
    # from the filter's prediction than jump_speed_m_s times the time since the last one plus
    # jump_position_m, or an attitude farther than jump_rate_rad_s times that time plus
    # jump_angle_rad, is taken as the autopilot's estimate having moved, not the vehicle: the
    # filter restarts on the new value (counted) instead of following it with position_tau_s /
    # attitude_tau_s. Twice a BlueROV2's top speed (~1.5 m/s) and yaw rate (~1.5 rad/s): the
    # prediction already holds the measured velocity and rates, so its error grows slower still.
    jump_speed_m_s: float = 3.0
    jump_position_m: float = 1.0
    jump_rate_rad_s: float = 3.0
    jump_angle_rad: float = 0.2

    def __post_init__(self) -> None:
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
                  "coast_accel_after_s", "coast_accel_tau_s", "pose_gate_floor_m", "pose_gate_floor_deg", "pose_gate_timing_s",
                  "pose_conflict_s", "pose_conflict_gap_s", "pose_lock_lost_s", "pose_reacquire_step_m",
                  "pose_reacquire_s", "jump_speed_m_s", "jump_position_m", "jump_rate_rad_s", "jump_angle_rad"):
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
        if not (isinstance(self.pose_gate, (int, float)) and math.isfinite(self.pose_gate) and self.pose_gate >= 0.0):
            raise ValueError(f"estimator.pose_gate must be a finite number >= 0 (0: no gate), got {self.pose_gate!r}")
        if not (isinstance(self.pose_reacquire_n, int) and self.pose_reacquire_n >= 1):
            raise ValueError(f"estimator.pose_reacquire_n must be an integer >= 1, got {self.pose_reacquire_n!r}")
        if self.pose_reacquire_s <= self.pose_lock_lost_s:
            # the lost lock must be reported (a failsafe) before the model jumps to a new track
            raise ValueError(f"estimator.pose_reacquire_s ({self.pose_reacquire_s}) must be > "
                             f"pose_lock_lost_s ({self.pose_lock_lost_s})")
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
    def model(self) -> tuple[V6, V6]:
        """(inertia, H random-walk intensity) of the twist filter when model_inertia is set."""
        assert self.model_inertia is not None
        return _model(self, self.model_inertia)

    @cached_property
    def period_range(self) -> tuple[float, float]:
        """wave_period_range_s as two floats (config may give a list)."""
        lo, hi = self.wave_period_range_s
        return float(lo), float(hi)

    @staticmethod
    def raw() -> "EstimatorParams":
        return EstimatorParams(vehicle_model="raw", object_model="raw")


# ------------------------------------------------------------------------------------------
# state

class VehicleFilter(NamedTuple):
    t: float                 # time of the state (last tick)
    nu: V6                   # body twist estimate, 6
    H: V6                    # eq. (12) lumped term per axis, 6 [N, N m]
    P: P6x3                  # per-axis covariance (P_nn, P_nH, P_HH), 6 triples
    R: M9                    # R_WB, 9
    bg: V3                   # rate bias estimate, 3 [rad/s]
    p_odo: V3                # integral of R v: the frame the object is tracked in (body mode)
    off: V3                  # LOCAL_POSITION_NED - p_odo, followed slowly
    t_att: float             # newest accepted attitude stamp
    t_pos: float
    have_att: bool
    have_vel: bool
    nu_dot: V6               # model acceleration over the last period, 6


class ObjectKF(NamedTuple):
    t: float                 # time of the state = newest accepted measurement
    p: V3
    v: V3
    a: V3
    Pp: S6                   # shared per-axis 3x3 covariance (00, 01, 02, 11, 12, 22)
    R: M9                    # R_WC
    w: V3                    # in W
    dw: V3
    PR: S6


class ObjectPoly(NamedTuple):
    t: float                 # newest sample time (the fit's origin)
    buf: Tuple[PoseSample, ...]   # ((t, p, R), ...) within the window
    c: Tuple[V3, V3, V3]     # (p0, v, a) at t, 3-tuples
    Rref: M9
    cr: Tuple[V3, V3, V3]    # (phi0, w, dw)
    sig: M9                  # (x^T (X^T X)^-1 x evaluated needs the inverse) -> the 3x3 inverse, 9


class ObjectRaw(NamedTuple):
    t: float
    buf: Tuple[PoseSample, ...]   # last three ((t, p_W, R_WC))
    p: V3
    v: V3
    a: V3
    R: M9
    w: V3
    dw: V3


class PoseLock(NamedTuple):
    """What the pose gate remembers about the poses it refused (the lock is the object model
    itself: it follows the stream it was initialised on)."""
    outliers: int            # refused by the gate, in all
    reacquired: int          # times the model restarted on a new track
    run: int                 # consecutive mutually consistent outliers since the last inlier
    t_out: float             # stamp of the newest outlier
    p_out: V3                # and its position in the tracking frame
    t_c0: float              # first outlier of the current episode (gaps < pose_conflict_gap_s)


_NO_LOCK: PoseLock = PoseLock(0, 0, 0, -math.inf, (0.0, 0.0, 0.0), -math.inf)


class EstimatorState(NamedTuple):
    t: float                 # last update instant
    veh: Optional[VehicleFilter]
    hist: Hist               # ((t, p_odo, R_WB, nu), ...) newest last
    obj: Optional[ObjectModel]   # ObjectKF | ObjectKFn | ObjectWave | ObjectPoly | ObjectRaw
    t_pose: float            # newest accepted pose stamp
    counts: Counts           # rejections, len(STREAMS) * len(REASONS)
    accepted: Counts         # accepted samples per stream
    raw_att: Optional[AttSample]   # newest accepted samples (raw vehicle model)
    raw_pos: Optional[PosSample]
    out: Optional[Out] = None      # (t, p, v, R, w): the output stage's pose and its rates
    lock: PoseLock = _NO_LOCK      # the pose gate's memory
    jumps: Counts = (0, 0)         # the vehicle's telemetry jumps the filter restarted on (position, attitude)
    last_jump: Tuple[float, float] = (0.0, 0.0)   # the newest one's size: [m], [rad] (0: not that kind)


def initial_state(params: EstimatorParams | None = None) -> EstimatorState:
    return EstimatorState(-math.inf, None, (), None, -math.inf, (0,) * (len(STREAMS) * _NR),
                          (0,) * len(STREAMS), None, None)


def rejections(state: EstimatorState) -> dict[str, int]:
    """{'pose.stale': n, ...} for every stream and reason (zeros included)."""
    return {f"{s}.{r}": state.counts[i * _NR + j]
            for i, s in enumerate(STREAMS) for j, r in enumerate(REASONS)}


def accepted(state: EstimatorState) -> dict[str, int]:
    return dict(zip(STREAMS, state.accepted))


def pose_gate_counts(state: EstimatorState) -> dict[str, int]:
    """The pose gate's counters: outliers refused, re-acquisitions."""
    return {"outliers": state.lock.outliers, "reacquired": state.lock.reacquired}


def vehicle_jumps(state: EstimatorState) -> tuple[int, int]:
    """How many times the vehicle filter restarted on a jump of its telemetry: (position, attitude)."""
    j = state.jumps
    return (j[0], j[1])


# ------------------------------------------------------------------------------------------
# sample checks: each returns a reason index or -1 and the converted fields

def _fin3(v: V3) -> bool:
    return math.isfinite(v[0]) and math.isfinite(v[1]) and math.isfinite(v[2])


def _fin4(v: V4) -> bool:
    return math.isfinite(v[0]) and math.isfinite(v[1]) and math.isfinite(v[2]) and math.isfinite(v[3])


_F64: Final[Any] = np.dtype(np.float64)


def _vec(a: Any, n: int) -> tuple[float, ...]:
    if type(a) is tuple and len(a) == n:
        return tuple([float(x) for x in a])     # the daemon's decoders' form: no numpy call
    if type(a) is np.ndarray and a.dtype is _F64 and a.shape == (n,):
        return tuple(a.tolist())         # the sensor models' form: no copy
    v = np.asarray(a, dtype=float).reshape(-1)
    if v.shape != (n,):
        raise ValueError("shape")
    return tuple(v.tolist())


def _vec3(a: Any) -> V3:
    x, y, z = _vec(a, 3)
    return (x, y, z)


def _vec4(a: Any) -> V4:
    w, x, y, z = _vec(a, 4)
    return (w, x, y, z)


def _check_time(t: object, t_rx: object, t_now: float, t_last: float, max_age: float, tol: float) -> int:
    if not isinstance(t, (int, float)) or not isinstance(t_rx, (int, float)):
        return 0
    ts, trx = float(t), float(t_rx)     # exact for stamps; the comparisons below are unchanged
    if not (math.isfinite(ts) and math.isfinite(trx)):
        return 1
    if ts > t_now + tol or ts > trx + tol:
        return 3
    if t_now - ts > max_age:
        return 4
    if ts <= t_last:
        return 5
    return -1


def _check_quat(q: V4, tol: float) -> bool:
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return abs(n - 1.0) <= tol


def _parse_att(s: Any, t_now: float, t_last: float, prm: EstimatorParams) -> tuple[int, AttSample | None]:
    try:
        t, t_rx = s.t, s.t_rx
        q, w = _vec4(s.q_WB), _vec3(s.w_B)
    except (AttributeError, TypeError, ValueError):
        return 0, None
    if not (_fin4(q) and _fin3(w)):
        return 1, None
    r = _check_time(t, t_rx, t_now, t_last, prm.max_telemetry_age_s, prm.future_tolerance_s)
    if r == 1 or r == 0:
        return r, None
    if not _check_quat(q, prm.quat_norm_tolerance):
        return 2, None
    return r, (float(t), quat9(q), w)


def _parse_pos(s: Any, t_now: float, t_last: float, prm: EstimatorParams) -> tuple[int, PosSample | None]:
    try:
        t, t_rx = s.t, s.t_rx
        p, v = _vec3(s.p_W), _vec3(s.v_W)
    except (AttributeError, TypeError, ValueError):
        return 0, None
    if not (_fin3(p) and _fin3(v)):
        return 1, None
    r = _check_time(t, t_rx, t_now, t_last, prm.max_telemetry_age_s, prm.future_tolerance_s)
    return r, (float(t), p, v)


def _parse_pose(s: Any, t_now: float, t_last: float, prm: EstimatorParams
                ) -> tuple[int, tuple[float, str, V3, M9] | None]:
    try:
        t, t_rx, frame = s.t, s.t_rx, s.frame
        p, q = _vec3(s.p), _vec4(s.q)
    except (AttributeError, TypeError, ValueError):
        return 0, None
    if frame not in ("body", "world"):
        return 0, None
    if not (_fin3(p) and _fin4(q)):
        return 1, None
    r = _check_time(t, t_rx, t_now, t_last, prm.max_pose_age_s, prm.future_tolerance_s)
    if r == 1 or r == 0:
        return r, None
    if not _check_quat(q, prm.quat_norm_tolerance):
        return 2, None
    return r, (float(t), "body" if frame == "body" else "world", p, quat9(q))


# ------------------------------------------------------------------------------------------
# vehicle

def _model(prm: EstimatorParams, Mbar: Sequence[float]) -> tuple[V6, V6]:
    """The twist filter's inertia (6 floats) and its H random-walk intensity q_H."""
    Mb = _v6(Mbar)
    return Mb, _veh_noise(prm, Mb)[1]


def _v6(x: Sequence[float]) -> V6:
    """Six floats of any 6-sequence (numbers, numpy scalars or an array)."""
    a, b, c, d, e, f = map(float, x)
    return (a, b, c, d, e, f)


def _veh_noise(prm: EstimatorParams, Mbar: V6) -> tuple[V6, V6]:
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


def _p_predict(p: P3, dt: float, M: float, q: float) -> P3:
    """One axis's covariance over dt (g = dt / M_e)."""
    pnn, pnh, phh = p
    g = dt / M
    return (pnn - 2.0 * g * pnh + g * g * phh, pnh - g * phh, phh + q * dt)


def _veh_predict(vf: VehicleFilter, t: float, tau: V6, Mbar: V6, qH: V6) -> VehicleFilter:
    dt = t - vf.t
    if not dt > 0.0:
        return vf
    dt = min(dt, 0.5)   # a stalled loop must not integrate a stale wrench for long
    nu, H, P = vf.nu, vf.H, vf.P
    acc = ((tau[0] - H[0]) / Mbar[0], (tau[1] - H[1]) / Mbar[1], (tau[2] - H[2]) / Mbar[2],
           (tau[3] - H[3]) / Mbar[3], (tau[4] - H[4]) / Mbar[4], (tau[5] - H[5]) / Mbar[5])
    nu_n = (nu[0] + acc[0] * dt, nu[1] + acc[1] * dt, nu[2] + acc[2] * dt,
            nu[3] + acc[3] * dt, nu[4] + acc[4] * dt, nu[5] + acc[5] * dt)
    Pn = (_p_predict(P[0], dt, Mbar[0], qH[0]), _p_predict(P[1], dt, Mbar[1], qH[1]),
          _p_predict(P[2], dt, Mbar[2], qH[2]), _p_predict(P[3], dt, Mbar[3], qH[3]),
          _p_predict(P[4], dt, Mbar[4], qH[4]), _p_predict(P[5], dt, Mbar[5], qH[5]))
    R = vf.R
    # p_odo: integral of R v over the period (midpoint velocity, start attitude)
    vm = (0.5 * (nu[0] + nu_n[0]), 0.5 * (nu[1] + nu_n[1]), 0.5 * (nu[2] + nu_n[2]))
    dp = mv(R, vm)
    po = vf.p_odo
    R = mm(R, exp9(0.5 * (nu[3] + nu_n[3]) * dt, 0.5 * (nu[4] + nu_n[4]) * dt, 0.5 * (nu[5] + nu_n[5]) * dt))
    return VehicleFilter(t, nu_n, H, Pn, R, vf.bg,
                         (po[0] + dp[0] * dt, po[1] + dp[1] * dt, po[2] + dp[2] * dt), vf.off,
                         vf.t_att, vf.t_pos, vf.have_att, vf.have_vel, acc)


def _hist_at(hist: Hist, t: float, now: HistEntry) -> tuple[V3, M9, V6]:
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
            nu = (na[0] + s * (nb[0] - na[0]), na[1] + s * (nb[1] - na[1]), na[2] + s * (nb[2] - na[2]),
                  na[3] + s * (nb[3] - na[3]), na[4] + s * (nb[4] - na[4]), na[5] + s * (nb[5] - na[5]))
            return p, (b[2] if s >= 0.5 else a[2]), nu
        b = a
    h = hist[0]
    return h[1], h[2], h[3]


def _veh_att_update(vf: VehicleFilter, prm: EstimatorParams, t_s: float, R_m: M9, w_m: V3, hist: Hist,
                    Ts: float, Mbar: V6) -> tuple[VehicleFilter, Hist, float]:
    """The filter after an ATTITUDE sample, its history, and the size of the jump it restarted
    on [rad] (0.0: none, the sample was fused)."""
    if not vf.have_att:
        P0 = vf.P
        rw = (prm.rate_noise_deg_s * _DEG) ** 2
        # H unknown at start: 1 rad/s^2 through Mbar
        P0 = (P0[0], P0[1], P0[2], (rw, 0.0, Mbar[3] ** 2), (rw, 0.0, Mbar[4] ** 2), (rw, 0.0, Mbar[5] ** 2))
        n0 = vf.nu
        return VehicleFilter(vf.t, (n0[0], n0[1], n0[2], w_m[0], w_m[1], w_m[2]), vf.H, P0, R_m, vf.bg, vf.p_odo, vf.off, t_s, vf.t_pos, True,
                             vf.have_vel, vf.nu_dot), hist, 0.0
    _, R_h, nu_h = _hist_at(hist, t_s, (vf.t, vf.p_odo, vf.R, vf.nu))
    # attitude: pull toward the measurement (world-frame error), Mahony integral on the bias
    d = log9(mmt(R_m, R_h))
    angle = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
    if angle > prm.jump_angle_rad + prm.jump_rate_rad_s * max(0.0, t_s - vf.t_att):
        # the autopilot's attitude moved, not the vehicle: turn the estimate and its history
        # by the same rotation, at once (rates and bias are unchanged)
        dR = exp9(d[0], d[1], d[2])
        turned = tuple((h[0], h[1], ortho9(mm(dR, h[2])), h[3]) for h in hist)
        return (VehicleFilter(vf.t, vf.nu, vf.H, vf.P, ortho9(mm(dR, vf.R)), vf.bg, vf.p_odo, vf.off, t_s,
                              vf.t_pos, vf.have_att, vf.have_vel, vf.nu_dot), turned, angle)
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
    corr: list[Corr] = []
    for j in range(3):
        i = 3 + j
        dnu, dH = _kf_scalar(nu, H, P, i, z[j] - nu_h[i], rw, age / Mbar[i])
        corr.append((i, dnu, dH))
    return (VehicleFilter(vf.t, _l6(nu), _l6(H), _p6(P), R, bg, vf.p_odo, vf.off, t_s, vf.t_pos,
                          vf.have_att, vf.have_vel, vf.nu_dot),
            _carry_back(hist, t_s, corr, Mbar), 0.0)


def _l6(x: list[float]) -> V6:
    return (x[0], x[1], x[2], x[3], x[4], x[5])


def _p6(x: list[P3]) -> P6x3:
    return (x[0], x[1], x[2], x[3], x[4], x[5])


def _kf_scalar(nu: list[float], H: list[float], P: list[P3], i: int, innov: float, r: float,
               g: float = 0.0) -> tuple[float, float]:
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


def _carry_back(hist: Hist, t_s: float, corr: list[Corr], Mbar: V6) -> Hist:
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
    fixed: list[HistEntry] = []
    for j in range(k, len(hist)):
        t, p, R, nu0 = hist[j]
        dt = t - t_s
        nu = list(nu0)
        for i, dnu, dH in corr:
            nu[i] += dnu - dt * dH / Mbar[i]
        fixed.append((t, p, R, _l6(nu)))
    return hist[:k] + tuple(fixed)


def _veh_pos_update(vf: VehicleFilter, prm: EstimatorParams, t_s: float, p_m: V3, v_m: V3, hist: Hist,
                    Ts: float, Mbar: V6) -> tuple[VehicleFilter, Hist, float]:
    """The filter after a LOCAL_POSITION_NED sample, its history, and the size of the jump it
    restarted on [m] (0.0: none, the sample was fused)."""
    if not vf.have_att:
        return vf, hist, 0.0      # cannot rotate v_W into B yet: wait for the first attitude
    if not vf.have_vel:
        vB = mtv(vf.R, v_m)
        P0 = vf.P
        rv = prm.velocity_noise_m_s ** 2
        # H unknown at start: 1 m/s^2 through Mbar as its 1-sigma
        P0 = ((rv, 0.0, Mbar[0] ** 2), (rv, 0.0, Mbar[1] ** 2), (rv, 0.0, Mbar[2] ** 2), P0[3], P0[4], P0[5])
        n0 = vf.nu
        return (VehicleFilter(vf.t, (vB[0], vB[1], vB[2], n0[3], n0[4], n0[5]), vf.H, P0, vf.R, vf.bg, p_m, _Z3,
                              vf.t_att, t_s, vf.have_att, True, vf.nu_dot),
                hist, 0.0)
    p_h, R_h, nu_h = _hist_at(hist, t_s, (vf.t, vf.p_odo, vf.R, vf.nu))
    o = vf.off
    e = (p_m[0] - p_h[0] - o[0], p_m[1] - p_h[1] - o[1], p_m[2] - p_h[2] - o[2])
    jump = math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
    if jump > prm.jump_position_m + prm.jump_speed_m_s * max(0.0, t_s - vf.t_pos):
        # the autopilot's position moved, not the vehicle: the offset takes the new value at
        # once (the odometry, and the object tracked in it, are the vehicle's own motion)
        return (VehicleFilter(vf.t, vf.nu, vf.H, vf.P, vf.R, vf.bg, vf.p_odo,
                              (p_m[0] - p_h[0], p_m[1] - p_h[1], p_m[2] - p_h[2]), vf.t_att, t_s,
                              vf.have_att, vf.have_vel, vf.nu_dot), hist, jump)
    z = mtv(R_h, v_m)
    nu, H, P = list(vf.nu), list(vf.H), list(vf.P)
    rv = prm.velocity_noise_m_s ** 2
    age = max(0.0, vf.t - t_s)
    corr: list[Corr] = []
    for i in range(3):
        dnu, dH = _kf_scalar(nu, H, P, i, z[i] - nu_h[i], rv, age / Mbar[i])
        corr.append((i, dnu, dH))
    kp = min(1.0, Ts / prm.position_tau_s)
    off = (o[0] + kp * (p_m[0] - p_h[0] - o[0]), o[1] + kp * (p_m[1] - p_h[1] - o[1]),
           o[2] + kp * (p_m[2] - p_h[2] - o[2]))
    return (VehicleFilter(vf.t, _l6(nu), _l6(H), _p6(P), vf.R, vf.bg, vf.p_odo, off, vf.t_att, t_s,
                          vf.have_att, vf.have_vel, vf.nu_dot),
            _carry_back(hist, t_s, corr, Mbar), 0.0)


def _new_vehicle(t: float) -> VehicleFilter:
    # covariances are set by the first attitude / velocity sample (_veh_att_update, _veh_pos_update)
    return VehicleFilter(t, _Z6, _Z6, (_Z3, _Z3, _Z3, _Z3, _Z3, _Z3), _I9, _Z3, _Z3, _Z3,
                         -math.inf, -math.inf, False, False, _Z6)


# ------------------------------------------------------------------------------------------
# object models

def _ca_Q(q: float, dt: float) -> S6:
    """Continuous white-jerk process noise of the constant-acceleration model over dt."""
    d2 = dt * dt
    d3 = d2 * dt
    return (q * d3 * d2 / 20.0, q * d2 * d2 / 8.0, q * d3 / 6.0, q * d3 / 3.0, q * d2 / 2.0, q * dt)


def _ca_predict_P(P: S6, dt: float, dt_q: float, q: float) -> S6:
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


def _ca_var0(P: S6, dt: float, dt_q: float, q: float) -> float:
    """The (0, 0) element of _ca_predict_P: the predicted variance of the value itself."""
    p00, p01, p02, p11, p12, p22 = P
    h = 0.5 * dt * dt
    d5 = dt_q ** 5
    return (p00 + 2 * dt * p01 + 2 * h * p02 + dt * dt * p11 + 2 * dt * h * p12 + h * h * p22
            + q * d5 / 20.0)


def _ca_gain(P: S6, r: float) -> tuple[V3, S6]:
    S = P[0] + r
    k = (P[0] / S, P[1] / S, P[2] / S)
    p00, p01, p02, p11, p12, p22 = P
    Pn = (p00 - k[0] * p00, p01 - k[0] * p01, p02 - k[0] * p02,
          p11 - k[1] * p01, p12 - k[1] * p02, p22 - k[2] * p02)
    return k, Pn


def _kf_new(t: float, p: V3, R: M9, prm: EstimatorParams) -> ObjectKF:
    rp = prm.pose_position_noise_m ** 2
    ra = (prm.pose_angle_noise_deg * _DEG) ** 2
    # unknown motion at the first sample: 0.5 m/s, 0.3 m/s^2, 0.3 rad/s, 0.3 rad/s^2 (1 sigma)
    return ObjectKF(t, p, _Z3, _Z3, (rp, 0.0, 0.0, 0.25, 0.0, 0.09), R, _Z3, _Z3,
                    (ra, 0.0, 0.0, 0.09, 0.0, 0.09))


def _coast(dt: float, prm: EstimatorParams) -> V3:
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


def _kf_update(o: ObjectKF, t: float, p_m: V3, R_m: M9, prm: EstimatorParams) -> ObjectKF:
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


def _kf_predict(o: ObjectKF, t: float, prm: EstimatorParams) -> Pred:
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
    X: Tuple[V3, ...]        # n 3-tuples: position and its derivatives
    P: Tuple[Tuple[float, ...], ...]    # n x n, tuple of row tuples
    R: M9
    XR: Tuple[V3, ...]       # n 3-tuples: (0, w, dw, ddw); the first is the error angle, reset to 0
    PR: Tuple[Tuple[float, ...], ...]


def _Fn(n: int, dt: float) -> tuple[tuple[float, ...], ...]:
    return tuple(tuple(dt ** (j - i) / math.factorial(j - i) if j >= i else 0.0 for j in range(n))
                 for i in range(n))


def _Qn(n: int, dt: float, q: float) -> tuple[tuple[float, ...], ...]:
    """Continuous white noise of intensity q on the n-th derivative, integrated over dt."""
    Q = []
    for i in range(n):
        a = n - 1 - i
        Q.append(tuple(q * dt ** (a + (n - 1 - j) + 1) / ((a + (n - 1 - j) + 1) * math.factorial(a)
                                                         * math.factorial(n - 1 - j)) for j in range(n)))
    return tuple(Q)


def _Pn_predict(P: tuple[tuple[float, ...], ...], dt: float, dt_q: float, q: float
                ) -> tuple[tuple[float, ...], ...]:
    n = len(P)
    F = _Fn(n, dt)
    Q = _Qn(n, dt_q, q)
    FP = [[_dot(F[i], P, j, i, n) for j in range(n)] for i in range(n)]
    return tuple(tuple(_dot_rows(FP[i], F[j], j, n) + Q[i][j] for j in range(n))
                 for i in range(n))


def _dot(a: tuple[float, ...], B: tuple[tuple[float, ...], ...], j: int, k0: int, n: int) -> float:
    """sum(a[k] * B[k][j] for k in range(k0, n)), the same left fold from 0"""
    s = 0.0
    for k in range(k0, n):
        s += a[k] * B[k][j]
    return s


def _dot_rows(a: list[float], b: tuple[float, ...], k0: int, n: int) -> float:
    """sum(a[k] * b[k] for k in range(k0, n)), the same left fold from 0"""
    s = 0.0
    for k in range(k0, n):
        s += a[k] * b[k]
    return s


def _Xn_predict(X: tuple[V3, ...], dt: float) -> tuple[V3, ...]:
    n = len(X)
    F = _Fn(n, dt)
    out: list[V3] = []
    for i in range(n):
        Fi = F[i]
        x0 = x1 = x2 = 0.0            # sum(F[i][k] * X[k][ax] for k in range(i, n)): same fold
        for k in range(i, n):
            f, xk = Fi[k], X[k]
            x0 += f * xk[0]
            x1 += f * xk[1]
            x2 += f * xk[2]
        out.append((x0, x1, x2))
    return tuple(out)


def _Kn_update(P: tuple[tuple[float, ...], ...], r: float
               ) -> tuple[tuple[float, ...], tuple[tuple[float, ...], ...]]:
    n = len(P)
    S = P[0][0] + r
    K = tuple(P[i][0] / S for i in range(n))
    return K, tuple(tuple(P[i][j] - K[i] * P[0][j] for j in range(n)) for i in range(n))


def _kfn_new(t: float, p: V3, R: M9, prm: EstimatorParams, n: int = 4) -> ObjectKFn:
    rp = prm.pose_position_noise_m ** 2
    ra = (prm.pose_angle_noise_deg * _DEG) ** 2
    # first sample: unknown motion, 1-sigma 0.5 m/s, 0.3 m/s^2, 0.3 m/s^3 (angles 0.3 rad/s, ...)
    d = [rp, 0.25, 0.09, 0.09]
    dr = [ra, 0.09, 0.09, 0.09]
    P = tuple(tuple(d[i] if i == j else 0.0 for j in range(n)) for i in range(n))
    PR = tuple(tuple(dr[i] if i == j else 0.0 for j in range(n)) for i in range(n))
    Z = (_Z3,) * (n - 1)
    return ObjectKFn(t, (p,) + Z, P, R, (_Z3,) + Z, PR)


def _kfn_update(o: ObjectKFn, t: float, p_m: V3, R_m: M9, prm: EstimatorParams) -> ObjectKFn:
    dt_q = min(t - o.t, 60.0)
    dt = min(dt_q, prm.max_coast_s)
    n = len(o.X)
    X = _Xn_predict(o.X, dt)
    K, P = _Kn_update(_Pn_predict(o.P, dt, dt_q, prm.snap_m_s4 ** 2), prm.pose_position_noise_m ** 2)
    e = (p_m[0] - X[0][0], p_m[1] - X[0][1], p_m[2] - X[0][2])
    X = tuple([_axpy(X[i], K[i], e) for i in range(n)])
    XR = _Xn_predict(o.XR, dt)
    R = mm(exp9(XR[0][0], XR[0][1], XR[0][2]), o.R)
    K, PR = _Kn_update(_Pn_predict(o.PR, dt, dt_q, prm.ang_snap_rad_s4 ** 2),
                       (prm.pose_angle_noise_deg * _DEG) ** 2)
    d = log9(mmt(R_m, R))
    R = ortho9(mm(exp9(K[0] * d[0], K[0] * d[1], K[0] * d[2]), R))
    XR = (_Z3,) + tuple([_axpy(XR[i], K[i], d) for i in range(1, n)])
    return ObjectKFn(t, X, P, R, XR, PR)


def _kfn_predict(o: ObjectKFn, t: float, prm: EstimatorParams) -> Pred:
    dt_q = max(0.0, t - o.t)
    dt = min(dt_q, prm.max_coast_s)
    X = _Xn_predict(o.X, dt)
    XR = _Xn_predict(o.XR, dt)
    R = mm(exp9(XR[0][0], XR[0][1], XR[0][2]), o.R)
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
    X: X4                    # 4 3-tuples: p, v_drift, v_wave, a_wave
    P: S10                   # 4 x 4 symmetric: (00, 01, 02, 03, 11, 12, 13, 22, 23, 33)
    R: M9
    XR: X4                   # (0, w_drift, w_wave, dw_wave); the first is the error angle, reset to 0
    PR: S10
    w0: float                # wave frequency of the position group [rad/s]
    w0r: float               # and of the attitude group
    trp: Optional[WaveTrack]   # WaveTrack of the position, None when not adapting
    trr: Optional[WaveTrack]   # and of the attitude (rotation vector about the first sample)
    R0: M9                   # that reference


_GL5: Final[tuple[tuple[float, float], ...]] = ((0.0469100770306680, 0.1184634425280945), (0.2307653449471585, 0.2393143352496832),
        (0.5, 0.2844444444444444), (0.7692346550528415, 0.2393143352496832),
        (0.9530899229693320, 0.1184634425280945))     # Gauss-Legendre nodes, weights on [0, 1]


def _wave_F(dt: float, w0: float, z: float) -> F4:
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


def _wave_Q1(h: float, w0: float, z: float, qu: float, qb: float) -> S10:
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


def _fpf(F: F4, P: S10) -> S10:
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


def _wave_Q(dt: float, w0: float, z: float, qu: float, qb: float) -> S10:
    """Process noise over any dt (10 distinct entries): chained in <= 0.5 s steps,
    Q(a + h) = F(h) Q(a) F(h)^T + Q(h)."""
    n = max(1, int(math.ceil(dt / 0.5)))
    h = dt / n
    Qh = _wave_Q1(h, w0, z, qu, qb)
    Q = Qh
    if n > 1:
        F = _wave_F(h, w0, z)
        for _ in range(n - 1):
            Q = _add10(_fpf(F, Q), Qh)
    return Q


def _add10(a: S10, b: S10) -> S10:
    """a + b entrywise (as map(operator.add, a, b))"""
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2], a[3] + b[3], a[4] + b[4], a[5] + b[5], a[6] + b[6],
            a[7] + b[7], a[8] + b[8], a[9] + b[9])


def _wave_q(rms: float, w0: float, z: float) -> float:
    """White-noise intensity on u' that keeps u at the given RMS: the stationary variance of
    the oscillator is q / (4 zeta w0^3), so q scales with the frequency cubed."""
    return 4.0 * z * w0 ** 3 * rms * rms


def _wave_X(X: X4, F: F4) -> X4:
    (a0, a1, a2, a3), _, (_, _, b2, b3), (_, _, c2, c3) = F
    x, b, u, du = X
    return ((x[0] + a1 * b[0] + a2 * u[0] + a3 * du[0], x[1] + a1 * b[1] + a2 * u[1] + a3 * du[1],
             x[2] + a1 * b[2] + a2 * u[2] + a3 * du[2]), b,
            (b2 * u[0] + b3 * du[0], b2 * u[1] + b3 * du[1], b2 * u[2] + b3 * du[2]),
            (c2 * u[0] + c3 * du[0], c2 * u[1] + c3 * du[1], c2 * u[2] + c3 * du[2]))


def _wave_new(t: float, p: V3, R: M9, prm: EstimatorParams) -> ObjectWave:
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


def _wave_gain(P: S10, F: F4, dt_q: float, w0: float, z: float, qu: float, qb: float, r: float
               ) -> tuple[V4, S10]:
    Pp = _fpf(F, P)
    if dt_q > 0.0:
        Pp = _add10(Pp, _wave_Q(dt_q, w0, z, qu, qb))
    p00, p01, p02, p03, p11, p12, p13, p22, p23, p33 = Pp
    S = p00 + r
    k0, k1, k2, k3 = p00 / S, p01 / S, p02 / S, p03 / S
    return (k0, k1, k2, k3), (p00 - k0 * p00, p01 - k0 * p01, p02 - k0 * p02, p03 - k0 * p03,
                              p11 - k1 * p01, p12 - k1 * p02, p13 - k1 * p03,
                              p22 - k2 * p02, p23 - k2 * p03, p33 - k3 * p03)


class WaveTrack(NamedTuple):
    """The dominant wave period of one group (position or attitude), from the measurements
    alone (not from the oscillator it tunes, see _track)."""
    m: V3                    # slow mean of the measured value per axis
    r: V3                    # its rate (a drifting object moves)
    var: V3                  # mean square of the deviation per axis
    s: Tuple[int, int, int]  # Schmitt-trigger side per axis (+1 / -1 / 0 unknown)
    tc: V3                   # time of the last crossing per axis
    T: float                 # period estimate [s]


def _track_new(y: V3, prm: EstimatorParams) -> WaveTrack:
    return WaveTrack(y, _Z3, _Z3, (0, 0, 0), (-math.inf, -math.inf, -math.inf), prm.wave_period_s)


def _track(tr: WaveTrack, t: float, dt: float, y: V3, sigma: float, prm: EstimatorParams) -> WaveTrack:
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
    lo, hi = prm.period_range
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
    return WaveTrack((m[0], m[1], m[2]), (r[0], r[1], r[2]), (var[0], var[1], var[2]), (s[0], s[1], s[2]),
                     (tc[0], tc[1], tc[2]), T)


def _axpy(x: V3, k: float, e: V3) -> V3:
    """x + k e for 3-vectors"""
    return (x[0] + k * e[0], x[1] + k * e[1], x[2] + k * e[2])


def _wave_update(o: ObjectWave, t: float, p_m: V3, R_m: M9, prm: EstimatorParams) -> ObjectWave:
    dt_q = min(t - o.t, 60.0)
    dt = min(dt_q, prm.max_coast_s)
    z = prm.wave_damping
    F = _wave_F(dt, o.w0, z)
    X = _wave_X(o.X, F)
    K, P = _wave_gain(o.P, F, dt_q, o.w0, z, _wave_q(prm.wave_rate_m_s, o.w0, z), prm.drift_acc_m_s2 ** 2,
                      prm.pose_position_noise_m ** 2)
    e = (p_m[0] - X[0][0], p_m[1] - X[0][1], p_m[2] - X[0][2])
    X = (_axpy(X[0], K[0], e), _axpy(X[1], K[1], e), _axpy(X[2], K[2], e), _axpy(X[3], K[3], e))
    F = _wave_F(dt, o.w0r, z)
    XR = _wave_X(o.XR, F)
    R = mm(exp9(XR[0][0], XR[0][1], XR[0][2]), o.R)
    K, PR = _wave_gain(o.PR, F, dt_q, o.w0r, z, _wave_q(prm.wave_ang_rate_rad_s, o.w0r, z), prm.drift_ang_rad_s2 ** 2,
                       (prm.pose_angle_noise_deg * _DEG) ** 2)
    d = log9(mmt(R_m, R))
    R = ortho9(mm(exp9(K[0] * d[0], K[0] * d[1], K[0] * d[2]), R))
    XR = (_Z3, _axpy(XR[1], K[1], d), _axpy(XR[2], K[2], d), _axpy(XR[3], K[3], d))
    trp, trr, w0, w0r = o.trp, o.trr, o.w0, o.w0r
    if trp is not None and trr is not None and dt > 0.0:
        trp = _track(trp, t, dt, p_m, prm.pose_position_noise_m, prm)
        trr = _track(trr, t, dt, log9(mmt(R_m, o.R0)), prm.pose_angle_noise_deg * _DEG, prm)
        w0, w0r = 2.0 * math.pi / trp.T, 2.0 * math.pi / trr.T
    return ObjectWave(t, X, P, R, XR, PR, w0, w0r, trp, trr, o.R0)


def _wave_var0(P: S10, F: F4, dt_q: float, w0: float, z: float, qu: float, qb: float) -> float:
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


def _wave_predict(o: ObjectWave, t: float, prm: EstimatorParams) -> Pred:
    dt_q = max(0.0, t - o.t)
    dt = min(dt_q, prm.max_coast_s)
    z = prm.wave_damping
    F = _wave_F(dt, o.w0, z)
    Fr = _wave_F(dt, o.w0r, z)
    p, vb, vu, au = _wave_X(o.X, F)
    th, wb, wu, dwu = _wave_X(o.XR, Fr)
    R = mm(exp9(th[0], th[1], th[2]), o.R)
    v = (vb[0] + vu[0], vb[1] + vu[1], vb[2] + vu[2])
    w = (wb[0] + wu[0], wb[1] + wu[1], wb[2] + wu[2])
    sp = _wave_var0(o.P, F, dt_q, o.w0, z, _wave_q(prm.wave_rate_m_s, o.w0, z), prm.drift_acc_m_s2 ** 2)
    sr = _wave_var0(o.PR, Fr, dt_q, o.w0r, z, _wave_q(prm.wave_ang_rate_rad_s, o.w0r, z), prm.drift_ang_rad_s2 ** 2)
    return p, v, au, R, w, dwu, math.sqrt(max(sp, 0.0)), math.sqrt(max(sr, 0.0))


def _poly_fit(buf: tuple[PoseSample, ...], prm: EstimatorParams) -> tuple[tuple[V3, V3, V3], tuple[V3, V3, V3], M9]:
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
    c = Cf.tolist()                     # the same floats as float(x) of each entry
    c0, c1, c2 = c[0], c[1], c[2]
    s0, s1, s2, s3, s4, s5, s6, s7, s8 = Xi.reshape(-1).tolist()
    return (((c0[0], c0[1], c0[2]), (c1[0], c1[1], c1[2]), (c2[0], c2[1], c2[2])),
            ((c0[3], c0[4], c0[5]), (c1[3], c1[4], c1[5]), (c2[3], c2[4], c2[5])),
            (s0, s1, s2, s3, s4, s5, s6, s7, s8))


def _poly_update(o: ObjectPoly | None, t: float, p_m: V3, R_m: M9, prm: EstimatorParams) -> ObjectPoly:
    buf = ((o.buf if o is not None else ()) + ((t, p_m, R_m),))
    buf = tuple([b for b in buf if b[0] >= t - prm.poly_window_s])
    c, cr, sig = _poly_fit(buf, prm)
    return ObjectPoly(t, buf, c, R_m, cr, sig)


def _poly_predict(o: ObjectPoly, t: float, prm: EstimatorParams) -> Pred:
    dt = min(max(0.0, t - o.t), prm.max_coast_s)
    h = 0.5 * dt * dt
    c0, c1, c2 = o.c
    p = (c0[0] + c1[0] * dt + c2[0] * h, c0[1] + c1[1] * dt + c2[1] * h, c0[2] + c1[2] * dt + c2[2] * h)
    v = (c1[0] + c2[0] * dt, c1[1] + c2[1] * dt, c1[2] + c2[2] * dt)
    r0, r1, r2 = o.cr
    R = mm(exp9(r0[0] + r1[0] * dt + r2[0] * h, r0[1] + r1[1] * dt + r2[1] * h, r0[2] + r1[2] * dt + r2[2] * h),
           o.Rref)
    w = (r1[0] + r2[0] * dt, r1[1] + r2[1] * dt, r1[2] + r2[2] * dt)
    x0, x1, x2 = 1.0, dt, h
    S = o.sig
    # sum(x[i] S[3 i + j] x[j]) over i, then j: the same left fold from 0
    var = (0.0 + x0 * S[0] * x0 + x0 * S[1] * x1 + x0 * S[2] * x2 + x1 * S[3] * x0 + x1 * S[4] * x1
           + x1 * S[5] * x2 + x2 * S[6] * x0 + x2 * S[7] * x1 + x2 * S[8] * x2)
    sp = prm.pose_position_noise_m * math.sqrt(max(var, 0.0))
    sr = prm.pose_angle_noise_deg * _DEG * math.sqrt(max(var, 0.0))
    return p, v, c2, R, w, r2, sp, sr


def _raw_update(o: ObjectRaw | None, t: float, p_m: V3, R_m: M9) -> ObjectRaw:
    buf = ((o.buf if o is not None else ()) + ((t, p_m, R_m),))[-3:]
    v = a = w = dw = _Z3
    if len(buf) >= 2:
        (t1, p1, R1), (t2, p2, R2) = buf[-2], buf[-1]
        v = ((p2[0] - p1[0]) / (t2 - t1), (p2[1] - p1[1]) / (t2 - t1), (p2[2] - p1[2]) / (t2 - t1))
        l0, l1, l2 = log9(mmt(R2, R1))
        w = (l0 / (t2 - t1), l1 / (t2 - t1), l2 / (t2 - t1))
        if len(buf) == 3:
            t0, p0, R0 = buf[0]
            v0 = ((p1[0] - p0[0]) / (t1 - t0), (p1[1] - p0[1]) / (t1 - t0), (p1[2] - p0[2]) / (t1 - t0))
            l0, l1, l2 = log9(mmt(R1, R0))
            w0 = (l0 / (t1 - t0), l1 / (t1 - t0), l2 / (t1 - t0))
            m = 0.5 * (t2 - t0)
            a = ((v[0] - v0[0]) / m, (v[1] - v0[1]) / m, (v[2] - v0[2]) / m)
            dw = ((w[0] - w0[0]) / m, (w[1] - w0[1]) / m, (w[2] - w0[2]) / m)
    return ObjectRaw(t, buf, p_m, v, a, R_m, w, dw)


# ------------------------------------------------------------------------------------------

ObjectModel = Union[ObjectKF, ObjectKFn, ObjectWave, ObjectPoly, ObjectRaw]


def update(params: EstimatorParams, state: EstimatorState, t: float, attitude: Sequence[Any] = (),
           position: Sequence[Any] = (), poses: Sequence[Any] = (), tau_prev: Sequence[float] = _Z6,
           Mbar: Sequence[float] = (10.0, 10.0, 10.0, 0.3, 0.3, 0.3)) -> tuple[EstimatorState, Estimate]:
    """One tick at controller time t with the samples that arrived since the last tick.

    tau_prev is the wrench that acted over the last period (tau(t-L) of eq. 25: after
    allocation and saturation), Mbar the law's diagonal inertia (eq. 12)."""
    prm = params
    counts, acc = state.counts, state.accepted      # copied on the first change only
    t = float(t)
    tau = _v6(tau_prev)
    Mb, qH = prm.model if prm.model_inertia is not None else _model(prm, Mbar)
    veh, hist, obj, t_pose = state.veh, state.hist, state.obj, state.t_pose
    raw_att, raw_pos = state.raw_att, state.raw_pos
    Ts = 1.0 / prm.telemetry_rate_hz
    pW, RW, nu, off = _Z3, _I9, _Z6, _Z3      # the vehicle's pose and twist once v_ready

    # ---- vehicle --------------------------------------------------------------------------
    if prm.vehicle_model == "kf":
        if veh is None:
            veh = _new_vehicle(t)
        veh = _veh_predict(veh, t, tau, Mb, qH)
        if veh.t != t:
            veh = VehicleFilter(t, veh.nu, veh.H, veh.P, veh.R, veh.bg, veh.p_odo, veh.off, veh.t_att,
                                veh.t_pos, veh.have_att, veh.have_vel, veh.nu_dot)
    jumps, last_jump = state.jumps, state.last_jump
    veh, raw_att, _, hist, counts, acc, turn = _vehicle_stream(
        0, attitude, veh, raw_att, None, hist, counts, acc, t, prm, Ts, Mb)
    veh, _, raw_pos, hist, counts, acc, shift = _vehicle_stream(
        1, position, veh, None, raw_pos, hist, counts, acc, t, prm, Ts, Mb)
    out_prev = state.out
    if shift > 0.0 or turn > 0.0:
        jumps = (jumps[0] + (1 if shift > 0.0 else 0), jumps[1] + (1 if turn > 0.0 else 0))
        last_jump = (shift, turn)
        if turn > 0.0:
            # the object was placed in W with the old attitude: it restarts from its next pose
            obj, out_prev = None, None

    if veh is not None:
        v_ready = veh.have_att and veh.have_vel
        if v_ready:
            # eq. (25)'s acceleration: the model's, with the H that includes this tick's data
            Hv = veh.H
            nd = ((tau[0] - Hv[0]) / Mb[0], (tau[1] - Hv[1]) / Mb[1], (tau[2] - Hv[2]) / Mb[2],
                  (tau[3] - Hv[3]) / Mb[3], (tau[4] - Hv[4]) / Mb[4], (tau[5] - Hv[5]) / Mb[5])
            if nd != veh.nu_dot:
                veh = VehicleFilter(veh.t, veh.nu, veh.H, veh.P, veh.R, veh.bg, veh.p_odo, veh.off, veh.t_att,
                                    veh.t_pos, veh.have_att, veh.have_vel, nd)
            pW, RW, nu = veh.p_odo, veh.R, veh.nu
            n = prm.history_len
            hist = (hist if len(hist) < n else hist[len(hist) + 1 - n:]) + ((t, pW, RW, nu),)
            off = veh.off
    else:
        v_ready = raw_att is not None and raw_pos is not None
        if v_ready:
            assert raw_att is not None and raw_pos is not None
            RW = raw_att[1]
            pW = raw_pos[1]
            vB, wB = mtv(RW, raw_pos[2]), raw_att[2]
            nu = (vB[0], vB[1], vB[2], wB[0], wB[1], wB[2])
            off = _Z3

    # ---- object ---------------------------------------------------------------------------
    lock = state.lock
    for s in (sorted(poses, key=_stamp) if len(poses) > 1 else poses):
        r, f = _parse_pose(s, t, t_pose, prm)
        if r >= 0 or f is None:
            counts = _bump(counts, 2 * _NR + r)
            continue
        if not v_ready and f[1] == "body":
            continue                  # no vehicle pose yet to place it in W: not a bad sample
        acc = _bump(acc, 2)
        t_m, frame, p_m, R_m = f
        slack_p, slack_r = 0.0, 0.0       # the gate's allowance for the stamp's timing
        if frame == "body":
            if prm.object_model == "raw" or veh is None:
                pv, Rv = pW, RW       # raw: as if the late sample were measured now
            else:
                pv, Rv, nv = _hist_at(hist, t_m, (t, pW, RW, nu))
                w_ = math.sqrt(nv[3] * nv[3] + nv[4] * nv[4] + nv[5] * nv[5])
                v_ = (math.sqrt(nv[0] * nv[0] + nv[1] * nv[1] + nv[2] * nv[2])
                      + w_ * math.sqrt(p_m[0] * p_m[0] + p_m[1] * p_m[1] + p_m[2] * p_m[2]))
                slack_p, slack_r = (v_ * prm.pose_gate_timing_s) ** 2, (w_ * prm.pose_gate_timing_s) ** 2
            Rp = mv(Rv, p_m)
            pw = (pv[0] + Rp[0], pv[1] + Rp[1], pv[2] + Rp[2])
            Rw = mm(Rv, R_m)
        else:
            # tracked in the odometry frame like everything else: W minus the offset
            o_ = off if v_ready else _Z3
            pw = (p_m[0] - o_[0], p_m[1] - o_[1], p_m[2] - o_[2])
            Rw = R_m
        if obj is not None and prm.pose_gate > 0.0 and prm.object_model != "raw" \
                and not _gate(prm, obj, t_m, pw, Rw, slack_p, slack_r):
            lock = _outlier(lock, t_m, pw, prm)
            counts = _bump(counts, 2 * _NR + _NR - 1)
            if not (lock.run >= prm.pose_reacquire_n and t_m - t_pose >= prm.pose_reacquire_s):
                continue
            # a new track, consistent with itself, and none of the old one for that long: the
            # object really moved (or the locked stream is gone): start over on it
            obj = None
            lock = PoseLock(lock.outliers, lock.reacquired + 1, 0, -math.inf, _Z3, -math.inf)
        elif lock.run:
            lock = PoseLock(lock.outliers, lock.reacquired, 0, lock.t_out, lock.p_out, lock.t_c0)
        if prm.object_model == "kf":
            # (the state's object is the model's own NamedTuple: the casts are what it is)
            obj = _kf_new(t_m, pw, Rw, prm) if obj is None else _kf_update(cast(ObjectKF, obj), t_m, pw, Rw, prm)
        elif prm.object_model == "kf4":
            obj = (_kfn_new(t_m, pw, Rw, prm) if obj is None
                   else _kfn_update(cast(ObjectKFn, obj), t_m, pw, Rw, prm))
        elif prm.object_model == "wave":
            obj = (_wave_new(t_m, pw, Rw, prm) if obj is None
                   else _wave_update(cast(ObjectWave, obj), t_m, pw, Rw, prm))
        elif prm.object_model == "poly":
            obj = _poly_update(cast(Optional[ObjectPoly], obj), t_m, pw, Rw, prm)
        else:
            obj = _raw_update(cast(Optional[ObjectRaw], obj), t_m, pw, Rw)
        t_pose = t_m

    age = t - t_pose
    if not (v_ready and obj is not None):
        new_state = EstimatorState(t, veh, hist, obj, t_pose, counts, acc, raw_att, raw_pos, out_prev, lock,
                                   jumps, last_jump)
        # the vehicle alone may be ready (no pose yet): say what is known
        if v_ready:
            return new_state, Estimate(False, (pW[0] + off[0], pW[1] + off[1], pW[2] + off[2]), RW, nu,
                                        None if veh is None else veh.nu_dot, None, age, True,
                                        age > prm.max_coast_s, math.inf, math.inf,
                                        None if veh is None else veh.H)
        return new_state, Estimate(False, None, None, None, None, None, age, True, age > prm.max_coast_s,
                                    math.inf, math.inf, None)
    p, v, a, R, w, dw, sp, sr = _predict(prm, obj, t)
    out = out_prev
    if prm.object_model != "raw" and (prm.output_tau_s > 0.0 or (prm.output_tau_pos_s or 0.0) > 0.0):
        tp = prm.output_tau_s if prm.output_tau_pos_s is None else prm.output_tau_pos_s
        out = _follow(out_prev, t, p, v, R, w, prm.output_tau_s, tp)
        _, p, v, R, w = out
    new_state = EstimatorState(t, veh, hist, obj, t_pose, counts, acc, raw_att, raw_pos, out, lock, jumps, last_jump)
    pC, pB = (p[0] + off[0], p[1] + off[1], p[2] + off[2]), (pW[0] + off[0], pW[1] + off[1], pW[2] + off[2])
    of = ObjectF(pC, R, v, a, w, dw)
    ndo = veh.nu_dot if veh is not None else None
    return new_state, Estimate(True, pB, RW, nu, ndo, of.motion(), age, age > prm.stale_after_s,
                                age > prm.max_coast_s, sp, sr, veh.H if veh is not None else None,
                                (pB, RW, nu, ndo, of), _pose_fault(prm, lock, t, t_pose))


def _predict(prm: EstimatorParams, obj: ObjectModel, t: float) -> Pred:
    """The object model's prediction at t with its 1-sigma uncertainties."""
    if prm.object_model == "kf":
        return _kf_predict(cast(ObjectKF, obj), t, prm)
    if prm.object_model == "kf4":
        return _kfn_predict(cast(ObjectKFn, obj), t, prm)
    if prm.object_model == "wave":
        return _wave_predict(cast(ObjectWave, obj), t, prm)
    if prm.object_model == "poly":
        return _poly_predict(cast(ObjectPoly, obj), t, prm)
    ro = cast(ObjectRaw, obj)
    return ro.p, ro.v, ro.a, ro.R, ro.w, ro.dw, prm.pose_position_noise_m, prm.pose_angle_noise_deg * _DEG


def _gate(prm: EstimatorParams, obj: ObjectModel, t_m: float, p_m: V3, R_m: M9,
          slack_p: float = 0.0, slack_r: float = 0.0) -> bool:
    """The innovation test: can the object model explain this pose (in the tracking frame)?
    slack_p, slack_r: variances the placement adds (the stamp's timing)."""
    p, _, _, R, _, _, sp, sr = _predict(prm, obj, t_m)
    fp, fr = prm.pose_gate_floor_m, prm.pose_gate_floor_deg * _DEG
    Sp = sp * sp + prm.pose_position_noise_m ** 2 + fp * fp + slack_p
    Sr = sr * sr + (prm.pose_angle_noise_deg * _DEG) ** 2 + fr * fr + slack_r
    ex, ey, ez = p_m[0] - p[0], p_m[1] - p[1], p_m[2] - p[2]
    d = log9(mmt(R_m, R))
    d2 = (ex * ex + ey * ey + ez * ez) / Sp + (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]) / Sr
    return d2 <= prm.pose_gate         # (a NaN fails it)


def _outlier(lock: PoseLock, t_m: float, p: V3, prm: EstimatorParams) -> PoseLock:
    """The lock's memory after an outlier at t_m (position p in the tracking frame)."""
    q = lock.p_out
    step = math.sqrt((p[0] - q[0]) ** 2 + (p[1] - q[1]) ** 2 + (p[2] - q[2]) ** 2)
    run = lock.run + 1 if lock.run > 0 and step <= prm.pose_reacquire_step_m else 1
    t_c0 = lock.t_c0 if t_m - lock.t_out <= prm.pose_conflict_gap_s else t_m
    return PoseLock(lock.outliers + 1, lock.reacquired, run, t_m, p, t_c0)


def _pose_fault(prm: EstimatorParams, lock: PoseLock, t: float, t_pose: float) -> str:
    """Why the object estimate cannot be trusted although it is fresh ("" when it can): poses
    the model cannot explain keep coming beside the locked stream, or instead of it."""
    if lock.t_out > t_pose and t - t_pose > prm.pose_lock_lost_s:
        return (f"object lock lost: {t - t_pose:.2f} s without a pose consistent with the track, "
                f"{lock.run} outliers in a row")
    if (t - lock.t_out <= prm.pose_conflict_gap_s and lock.t_out - lock.t_c0 >= prm.pose_conflict_s
            and t_pose > lock.t_c0):
        return (f"object pose conflict: poses beside the locked stream that the object model cannot "
                f"explain for {lock.t_out - lock.t_c0:.2f} s ({lock.outliers} outliers): another "
                "publisher, frame id or key?")
    return ""


def _follow(out: Out | None, t: float, p_f: V3, v_f: V3, R_f: M9, w_f: V3, tau: float, tau_p: float) -> Out:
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


def _vehicle_stream(k: int, samples: Sequence[Any], veh: VehicleFilter | None, raw_att: AttSample | None,
                    raw_pos: PosSample | None, hist: Hist, counts: Counts, acc: Counts, t: float,
                    prm: EstimatorParams, Ts: float, Mb: V6
                    ) -> tuple[VehicleFilter | None, AttSample | None, PosSample | None, Hist, Counts, Counts,
                               float]:
    """Stream k's samples (0 attitude, 1 position) in stamp order: refused ones counted,
    accepted ones applied to the vehicle filter (or kept as the raw newest without one).
    Returns (veh, raw_att, raw_pos, hist, counts, acc, jump): jump is the largest jump of the
    telemetry the filter restarted on (0.0: none)."""
    jump = 0.0
    if veh is not None:
        t_last = veh.t_att if k == 0 else veh.t_pos
    else:
        raw_t = (raw_att[0] if raw_att else -math.inf) if k == 0 else (raw_pos[0] if raw_pos else -math.inf)
        t_last = raw_t
    for s in (sorted(samples, key=_stamp) if len(samples) > 1 else samples):
        fa: AttSample | None = None
        fp: PosSample | None = None
        if k == 0:
            r, fa = _parse_att(s, t, t_last, prm)
        else:
            r, fp = _parse_pos(s, t, t_last, prm)
        if r >= 0:
            counts = _bump(counts, k * _NR + r)
            continue
        acc = _bump(acc, k)
        if fa is not None:
            t_s = fa[0]
            if veh is not None:
                dt_s = min(max(t_s - veh.t_att, 0.0), 0.2) if veh.have_att else Ts
                veh, hist, j = _veh_att_update(veh, prm, t_s, fa[1], fa[2], hist, dt_s, Mb)
                jump = max(jump, j)
            else:
                raw_att = fa
        elif fp is not None:
            t_s = fp[0]
            if veh is not None:
                dt_s = min(max(t_s - veh.t_pos, 0.0), 0.2) if veh.have_vel else Ts
                veh, hist, j = _veh_pos_update(veh, prm, t_s, fp[1], fp[2], hist, dt_s, Mb)
                jump = max(jump, j)
            else:
                raw_pos = fp
        else:
            continue                # (an accepted sample always has its fields)
        t_last = t_s
    return veh, raw_att, raw_pos, hist, counts, acc, jump


def _bump(counts: Counts, i: int) -> Counts:
    return counts[:i] + (counts[i] + 1,) + counts[i + 1:]


def _stamp(s: Any) -> float:
    """Sort key that never raises: malformed samples sort first and are refused one by one."""
    try:
        t = float(s.t)
        return t if math.isfinite(t) else -math.inf
    except (AttributeError, TypeError, ValueError):
        return -math.inf

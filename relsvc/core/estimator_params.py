"""The estimator's parameters and the shapes its modules share (estimator.py ties them
together; docs/estimator.md has the design and its measurements).

EstimatorParams is one frozen record for the whole estimator: the vehicle filter
(vehicle_filter.py), the sample checks (sample_checks.py), the wave object model
(wave_model.py), the pose gate and the output stage (estimator.py). An offline object model
(sim/object_models.py) comes in as an ObjectModel: three pure functions on its own state.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any, Final, NamedTuple, Tuple

from .so3 import M9, V3, V6

# plain-float shapes (V3, V6 and the row-major 3x3 M9 from so3.py)
V4 = Tuple[float, float, float, float]
Pred = Tuple[V3, V3, V3, M9, V3, V3, float, float]   # p, v, a, R, w, dw, sigma_p, sigma_theta
AttSample = Tuple[float, M9, V3]              # (t, R_WB, w_B): an accepted ATTITUDE(_QUATERNION)
PosSample = Tuple[float, V3, V3]              # (t, p_W, v_W): an accepted LOCAL_POSITION_NED

DEG: Final = math.pi / 180.0
# (not Final: mypyc leaves a Final fixed-length tuple of floats unset, "value for final name
# ... was not set" at its first use)
I9: M9 = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
Z3: V3 = (0.0, 0.0, 0.0)
Z6: V6 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


class ObjectModel(NamedTuple):
    """An object model other than the wave model, as three pure functions of its own state (any
    immutable value). Poses come in the tracking frame (W, or the vehicle's odometry frame),
    stamped when measured; the prediction is at any later instant (latency compensation) with
    the model's 1-sigma position and angle uncertainty, which the pose gate tests poses with."""
    new: Callable[[float, V3, M9, EstimatorParams], Any]         # (t, p, R_WC, params) -> state
    update: Callable[[Any, float, V3, M9, EstimatorParams], Any]  # (state, t, p, R_WC, params) -> state
    predict: Callable[[Any, float, EstimatorParams], Pred]        # (state, t, params) -> prediction
    # True: the newest pose as it is (the "raw" mode): placed with the vehicle's state
    # of the tick rather than at its stamp, never gated, handed to the law without output stage
    raw: bool


def v6(x: Sequence[float]) -> V6:
    """Six floats of any 6-sequence (numbers, numpy scalars or an array)."""
    a, b, c, d, e, f = map(float, x)
    return (a, b, c, d, e, f)


def twist_model(prm: EstimatorParams, Mbar: Sequence[float]) -> tuple[V6, V6]:
    """The twist filter's inertia (6 floats) and its H random-walk intensity q_H."""
    Mb = v6(Mbar)
    return Mb, _veh_noise(prm, Mb)[1]


def _veh_noise(prm: EstimatorParams, Mbar: V6) -> tuple[V6, V6]:
    """Per-axis measurement variance r and H random-walk intensity q_H.
    For a random-walk disturbance seen through a velocity measurement the steady-state filter's
    bandwidth is omega = (q_H / (Mbar^2 r Ts))^(1/4): q_H is set from the bandwidth asked for."""
    Ts = 1.0 / prm.telemetry_rate_hz
    rv = prm.velocity_noise_m_s ** 2
    rw = (prm.rate_noise_deg_s * DEG) ** 2
    kv = prm.twist_bandwidth_rad_s ** 4 * rv * Ts
    kw = prm.rot_bandwidth_rad_s ** 4 * rw * Ts
    return (rv, rv, rv, rw, rw, rw), (kv * Mbar[0] * Mbar[0], kv * Mbar[1] * Mbar[1], kv * Mbar[2] * Mbar[2],
                                      kw * Mbar[3] * Mbar[3], kw * Mbar[4] * Mbar[4], kw * Mbar[5] * Mbar[5])


@dataclass(frozen=True)
class EstimatorParams:
    vehicle_model: str = "kf"           # "kf" | "raw" (newest telemetry, TDC differences it)
    # None: the wave model (wave_model.py), the one the daemon flies; an ObjectModel: an
    # offline variant (sim/object_models.py, for tools/table1.py --estimator)
    object_model: ObjectModel | None = None
    L: float = 0.01                     # control period (= TdcGains.L) [s]
    # the inertia the twist filter predicts with (diagonal, 6: rigid body + added mass). The
    # daemon passes the configuration's [model] M (relsvc/params.py); this default is the same
    # vehicle, the BlueROV2 Heavy of Wu 2018 (m 11.5 kg, I 0.16 kg m^2, added mass
    # 5.5/12.7/14.57 kg, 0.12 kg m^2); None: the law's Mbar, which docs/estimator.md shows to be
    # far too small for this filter.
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
    # wave model (wave_model.py; docs/estimator.md for the numbers): the prior of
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
    # while its velocity is the pose's own derivative (estimator._follow); 0 disables it
    output_tau_s: float = 0.45
    output_tau_pos_s: float | None = 0.0    # the same for the position; None: output_tau_s
    # validity
    max_pose_age_s: float = 0.5         # older poses are refused as stale
    max_telemetry_age_s: float = 0.25
    future_tolerance_s: float = 0.002   # clock jitter allowed between stamps and the tick
    quat_norm_tolerance: float = 0.01
    stale_after_s: float = 0.25         # pose_stale when the newest pose is older
    max_coast_s: float = 2.0            # the prediction stops advancing (pose_lost) after this
    history_s: float = 0.6
    # the pose gate (estimator._gate): a pose whose innovation against the object model's
    # prediction has d2 = |e_p|^2 / S_p + |e_R|^2 / S_R beyond pose_gate (chi-square, 6 degrees
    # of freedom: 1e-6 of consistent poses lie beyond 36) is an outlier, counted and not fused. S adds to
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
        if self.object_model is not None and not isinstance(self.object_model, ObjectModel):
            raise ValueError(f"estimator.object_model {self.object_model!r}: None (the wave model) or an ObjectModel")
        if not (isinstance(self.wave_damping, (int, float)) and 0.0 < self.wave_damping < 1.0):
            raise ValueError(f"estimator.wave_damping must be in (0, 1), got {self.wave_damping!r}")
        for k in ("L", "telemetry_rate_hz", "velocity_noise_m_s", "rate_noise_deg_s",
                  "twist_bandwidth_rad_s", "rot_bandwidth_rad_s", "attitude_tau_s",
                  "position_tau_s", "pose_position_noise_m", "pose_angle_noise_deg", "wave_period_s",
                  "wave_rate_m_s", "wave_ang_rate_rad_s", "drift_acc_m_s2", "drift_ang_rad_s2",
                  "wave_track_tau_s", "max_pose_age_s", "max_telemetry_age_s", "stale_after_s",
                  "max_coast_s", "history_s", "quat_norm_tolerance", "pose_gate_floor_m",
                  "pose_gate_floor_deg", "pose_gate_timing_s",
                  "pose_conflict_s", "pose_conflict_gap_s", "pose_lock_lost_s", "pose_reacquire_step_m",
                  "pose_reacquire_s", "jump_speed_m_s", "jump_position_m", "jump_rate_rad_s", "jump_angle_rad"):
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
        return twist_model(self, self.model_inertia)

    @cached_property
    def period_range(self) -> tuple[float, float]:
        """wave_period_range_s as two floats (config may give a list)."""
        lo, hi = self.wave_period_range_s
        return float(lo), float(hi)

"""What a real vehicle measures: ArduSub telemetry and a recognition module's object pose.

Seeded and pure (no clock, no I/O): each model owns a numpy Generator, is fed the truth at the
instants the simulator chooses, and answers with relsvc.core.samples types, exactly what the
daemon's MAVLink and zenoh decoders produce. So the estimator cannot tell the simulator from
the vehicle.

Vehicle telemetry (ArduSub, docs/ardusub.md sections 5 and 8):
- ATTITUDE (Euler angles + body rates) or ATTITUDE_QUATERNION (quaternion + body rates), and
  LOCAL_POSITION_NED (position and velocity in W), stamped with time_boot_ms (integer
  milliseconds, truncated as the autopilot's counter is) and carried as float32 fields.
- Each channel = truth + slow bias + white noise. The bias is a first-order Gauss-Markov
  process (stationary std `*_bias_*`, correlation time `bias_tau_s`), the white noise is drawn
  per sample. The defaults (attitude 0.2 deg, rates 0.5 deg/s, velocity 0.02 m/s, position
  0.05 m; docs/control.md, "Sensing and estimation") serve for both the white part and the
  bias's stationary std: one figure per channel, and the larger reading is the harder test.
- Samples are due every 1 / rate_hz s and are taken at the first simulator instant at or after
  the due time (the offline loop runs at 100 Hz, so 50 Hz is exact).

Object pose (a camera or sonar recognition module):
- pose of {C} in {B} (default: the camera is fixed to the body) or in {W}, 15 Hz, measured at
  `t`, delivered `latency_s` later (t_rx), position noise 0.01 m per axis, attitude noise
  0.5 deg per axis (a small rotation applied on the left), 2 % of samples dropped at random
  and loss bursts (Poisson starts, `burst_rate_per_s`, uniform length in `burst_len_s`). Bursts
  are meant to be occasional: the default is one every 45 s on average, 0.2-0.6 s long
  (a brief occlusion). Longer ones are a setting away; 1 s gaps are in the estimator's tests,
  and with one every 30 s of 0.3-1.0 s the sensing-chain RMSE rose from ~20 / 21 / 28 mm to
  ~24 / 32 / 33 mm: coasting at 5 m from the object's centre with a 0.04 rad/s rate error.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from relsvc.core.samples import AttitudeSample, PoseSample, PositionSample, attitude_from_euler
from relsvc.core.so3 import R_to_euler, R_to_quat, exp_so3

_DEG = math.pi / 180.0


def _f32(x) -> np.ndarray:
    """A MAVLink float field: the value as the wire carries it (float32), back in float64."""
    return np.asarray(x, dtype=np.float32).astype(np.float64)


def _stamp_ms(t: float) -> int:
    """time_boot_ms: the autopilot's millisecond counter at t (truncated; 1e-9 absorbs the
    float error of k * 0.01 so that a tick on a whole millisecond keeps its millisecond)."""
    return int(math.floor(t * 1000.0 + 1e-6))


class _GaussMarkov:
    """x_{k+1} = phi x_k + sqrt(1 - phi^2) sigma n_k: stationary std sigma, correlation tau."""

    def __init__(self, rng: np.random.Generator, sigma: float, tau_s: float, n: int = 3):
        self.rng, self.sigma, self.tau = rng, float(sigma), float(tau_s)
        self.x = rng.standard_normal(n) * self.sigma
        self.t = None

    def at(self, t: float) -> np.ndarray:
        if self.t is not None and self.sigma > 0.0:
            phi = math.exp(-max(t - self.t, 0.0) / self.tau)
            self.x = phi * self.x + math.sqrt(1.0 - phi * phi) * self.sigma * self.rng.standard_normal(len(self.x))
        self.t = t
        return self.x


@dataclass(frozen=True)
class TelemetryConfig:
    rate_hz: float = 50.0
    latency_s: float = 0.01             # ArduSub -> router -> daemon; assumed, not measured
    attitude_message: str = "quaternion"  # "quaternion" (ATTITUDE_QUATERNION) | "euler" (ATTITUDE)
    attitude_noise_deg: float = 0.2
    rate_noise_deg_s: float = 0.5
    velocity_noise_m_s: float = 0.02
    position_noise_m: float = 0.05
    attitude_bias_deg: float = 0.2
    rate_bias_deg_s: float = 0.5
    velocity_bias_m_s: float = 0.02
    position_bias_m: float = 0.05
    bias_tau_s: float = 60.0

    def __post_init__(self):
        if not self.rate_hz > 0.0 or not self.latency_s >= 0.0 or not self.bias_tau_s > 0.0:
            raise ValueError(f"telemetry: rate_hz > 0, latency_s >= 0, bias_tau_s > 0 needed: {self}")
        if self.attitude_message not in ("quaternion", "euler"):
            raise ValueError(f"telemetry.attitude_message {self.attitude_message!r}: 'quaternion' or 'euler'")
        for k in ("attitude_noise_deg", "rate_noise_deg_s", "velocity_noise_m_s", "position_noise_m",
                  "attitude_bias_deg", "rate_bias_deg_s", "velocity_bias_m_s", "position_bias_m"):
            if not getattr(self, k) >= 0.0:
                raise ValueError(f"telemetry.{k} must be >= 0, got {getattr(self, k)!r}")


class VehicleTelemetry:
    """ATTITUDE[_QUATERNION] + LOCAL_POSITION_NED of the true vehicle, as ArduSub sends them."""

    def __init__(self, cfg: TelemetryConfig = TelemetryConfig(), seed: int = 1):
        self.cfg = cfg
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x7e1e]))
        self.rng = rng
        tau = cfg.bias_tau_s
        self._b_att = _GaussMarkov(rng, cfg.attitude_bias_deg * _DEG, tau)
        self._b_rate = _GaussMarkov(rng, cfg.rate_bias_deg_s * _DEG, tau)
        self._b_vel = _GaussMarkov(rng, cfg.velocity_bias_m_s, tau)
        self._b_pos = _GaussMarkov(rng, cfg.position_bias_m, tau)
        self._next = None

    def observe(self, t: float, p_WB, R_WB, v_W, w_B) -> list:
        """Samples measured at t (empty when none is due): [AttitudeSample, PositionSample]."""
        c = self.cfg
        period = 1.0 / c.rate_hz
        if self._next is not None and t < self._next - 1e-9:
            return []
        # keep the phase; after a long pause in the calls resume at t
        self._next = t + period if self._next is None or t - self._next > period else self._next + period
        ms = _stamp_ms(t)
        ts = ms * 1e-3
        t_rx = ts + c.latency_s
        n = self.rng.standard_normal(12)
        dth = self._b_att.at(t) + c.attitude_noise_deg * _DEG * n[0:3]
        R_m = exp_so3(dth) @ np.asarray(R_WB, float)
        w_m = _f32(np.asarray(w_B, float) + self._b_rate.at(t) + c.rate_noise_deg_s * _DEG * n[3:6])
        v_m = _f32(np.asarray(v_W, float) + self._b_vel.at(t) + c.velocity_noise_m_s * n[6:9])
        p_m = _f32(np.asarray(p_WB, float) + self._b_pos.at(t) + c.position_noise_m * n[9:12])
        if c.attitude_message == "euler":
            rpy = _f32(R_to_euler(R_m))
            att = attitude_from_euler(ts, t_rx, rpy[0], rpy[1], rpy[2], w_m[0], w_m[1], w_m[2])
        else:
            att = AttitudeSample(ts, t_rx, _f32(R_to_quat(R_m)), w_m)
        return [att, PositionSample(ts, t_rx, p_m, v_m)]


@dataclass(frozen=True)
class PoseSensorConfig:
    frame: str = "body"                 # "body": C in B (camera on the vehicle) | "world": C in W
    rate_hz: float = 15.0
    latency_s: float = 0.05
    position_noise_m: float = 0.01
    angle_noise_deg: float = 0.5
    drop_prob: float = 0.02
    burst_rate_per_s: float = 1.0 / 45.0   # loss bursts start as a Poisson process
    burst_len_s: tuple = (0.2, 0.6)        # uniform length of a burst (occlusion, turbidity)

    def __post_init__(self):
        if self.frame not in ("body", "world"):
            raise ValueError(f"pose.frame {self.frame!r}: 'body' or 'world'")
        if not self.rate_hz > 0.0 or not self.latency_s >= 0.0:
            raise ValueError(f"pose: rate_hz > 0 and latency_s >= 0 needed: {self}")
        if not 0.0 <= self.drop_prob < 1.0 or not self.burst_rate_per_s >= 0.0:
            raise ValueError(f"pose: drop_prob in [0, 1) and burst_rate_per_s >= 0 needed: {self}")
        if not 0.0 <= self.burst_len_s[0] <= self.burst_len_s[1]:
            raise ValueError(f"pose.burst_len_s must be (lo, hi) with 0 <= lo <= hi: {self.burst_len_s}")
        if not self.position_noise_m >= 0.0 or not self.angle_noise_deg >= 0.0:
            raise ValueError(f"pose noise must be >= 0: {self}")


class PoseSensor:
    """The object's pose as a recognition module reports it (late, noisy, with gaps)."""

    def __init__(self, cfg: PoseSensorConfig = PoseSensorConfig(), seed: int = 2):
        self.cfg = cfg
        self.rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x905e]))
        self._next = None
        self._burst_until = -math.inf
        self.dropped = 0          # samples lost (random drops and bursts), for the run's record

    def observe(self, t: float, p_WB, R_WB, p_WC, R_WC) -> list:
        """[PoseSample] measured at t when one is due and not lost, else []."""
        c = self.cfg
        period = 1.0 / c.rate_hz
        if self._next is not None and t < self._next - 1e-9:
            return []
        if self._next is None:
            self._next = t
        self._next = t + period if t - self._next > period else self._next + period
        # the draws happen for every due sample so the stream's randomness does not depend on
        # which samples are lost
        u_drop, u_burst, u_len = self.rng.random(3)
        n = self.rng.standard_normal(6)
        if t >= self._burst_until and u_burst < c.burst_rate_per_s * period:
            lo, hi = c.burst_len_s
            self._burst_until = t + lo + (hi - lo) * u_len
        if t < self._burst_until or u_drop < c.drop_prob:
            self.dropped += 1
            return []
        R_WB = np.asarray(R_WB, float)
        R_WC = np.asarray(R_WC, float)
        if c.frame == "body":
            p = R_WB.T @ (np.asarray(p_WC, float) - np.asarray(p_WB, float))
            R = R_WB.T @ R_WC
        else:
            p, R = np.asarray(p_WC, float), R_WC
        p_m = p + c.position_noise_m * n[0:3]
        R_m = exp_so3(c.angle_noise_deg * _DEG * n[3:6]) @ R
        return [PoseSample(t, t + c.latency_s, c.frame, p_m, R_to_quat(R_m))]


@dataclass(frozen=True)
class SensingConfig:
    """The whole sensing chain of the offline loop: telemetry, recognition, one seed."""
    telemetry: TelemetryConfig = TelemetryConfig()
    pose: PoseSensorConfig = PoseSensorConfig()
    seed: int = 1


class Sensors:
    """Both models plus the transport: samples are held until their t_rx, then handed over in
    the order they arrive, as the daemon's decoders hand them to the loop."""

    def __init__(self, cfg: SensingConfig = SensingConfig()):
        self.cfg = cfg
        self.telemetry = VehicleTelemetry(cfg.telemetry, seed=cfg.seed)
        self.pose = PoseSensor(cfg.pose, seed=cfg.seed)
        self._pending: list = []

    def step(self, t: float, p_WB, R_WB, nu, p_WC, R_WC) -> tuple[tuple, tuple, tuple]:
        """Measure the truth at t (vehicle pose and body twist, object pose) and return the
        samples that have arrived by t: (attitude, position, poses)."""
        R_WB = np.asarray(R_WB, float)
        nu = np.asarray(nu, float)
        self._pending += self.telemetry.observe(t, p_WB, R_WB, R_WB @ nu[:3], nu[3:])
        self._pending += self.pose.observe(t, p_WB, R_WB, p_WC, R_WC)
        due = [s for s in self._pending if s.t_rx <= t + 1e-9]
        if not due:
            return (), (), ()
        self._pending = [s for s in self._pending if s.t_rx > t + 1e-9]
        due.sort(key=lambda s: s.t_rx)
        return (tuple(s for s in due if isinstance(s, AttitudeSample)),
                tuple(s for s in due if isinstance(s, PositionSample)),
                tuple(s for s in due if isinstance(s, PoseSample)))

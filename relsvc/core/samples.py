"""Measurement samples as the controller consumes them, whoever produced them (the daemon's
MAVLink and zenoh decoders, or the simulator's sensor models).

Every time is float seconds on the controller's clock (the daemon's monotonic clock; the
simulated time offline). Decoders convert the sender's stamps (ArduSub's time_boot_ms, a pose
message's t_ns) to that clock; `t` is when the quantity was measured, `t_rx` when it arrived.
Vectors are numpy arrays or tuples of floats (the daemon's decoders give tuples: no numpy call
per message); the estimator takes either.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .so3 import euler9, quat_of9
from .views import fast_init


@fast_init
@dataclass(frozen=True)
class AttitudeSample:
    """ATTITUDE_QUATERNION (or ATTITUDE converted): attitude of B in W and body rates."""
    t: float
    t_rx: float
    q_WB: np.ndarray        # (w, x, y, z)
    w_B: np.ndarray         # body rates p, q, r [rad/s]


@fast_init
@dataclass(frozen=True)
class PositionSample:
    """LOCAL_POSITION_NED: position and velocity of B in W."""
    t: float
    t_rx: float
    p_W: np.ndarray         # [m]
    v_W: np.ndarray         # [m/s]


@fast_init
@dataclass(frozen=True)
class PoseSample:
    """The object's pose from the recognition module: C in B (frame 'body') or C in W ('world')."""
    t: float
    t_rx: float
    frame: str              # "body" | "world"
    p: np.ndarray           # position of C's origin in that frame [m]
    q: np.ndarray           # (w, x, y, z), rotation of C into that frame


def attitude_from_euler(t: float, t_rx: float, roll: float, pitch: float, yaw: float,
                        rollspeed: float, pitchspeed: float, yawspeed: float) -> AttitudeSample:
    """ATTITUDE (msg 30: ZYX Euler angles of B in W, body rates) in the quaternion form the
    estimator consumes. The angles follow Fossen's R = Rz(yaw) Ry(pitch) Rx(roll), which is
    ArduPilot's convention for NED/FRD."""
    q = quat_of9(euler9(float(roll), float(pitch), float(yaw)))
    return AttitudeSample(t, t_rx, q, (float(rollspeed), float(pitchspeed), float(yawspeed)))

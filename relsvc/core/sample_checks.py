"""The estimator's sample checks: every sample that is malformed, non-finite, not a rotation,
from the future, too old, or not newer than the newest accepted one of its stream is refused
with a reason (estimator.REASONS) and counted by the estimator, never raised.

Each parse_* returns (reason, fields): reason -1 for an accepted sample, else the index of
the reason in REASONS (0 malformed, 1 nonfinite, 2 not_rotation, 3 future, 4 stale,
5 out_of_order); fields are the sample converted to plain floats (None when it is not even
that). A sample both stale and not a rotation is "not_rotation".
"""
from __future__ import annotations

import math
from typing import Any, Final

import numpy as np

from .estimator_params import AttSample, EstimatorParams, PosSample, V4
from .so3 import M9, V3, quat9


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


def parse_attitude(s: Any, t_now: float, t_last: float, prm: EstimatorParams) -> tuple[int, AttSample | None]:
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


def parse_position(s: Any, t_now: float, t_last: float, prm: EstimatorParams) -> tuple[int, PosSample | None]:
    try:
        t, t_rx = s.t, s.t_rx
        p, v = _vec3(s.p_W), _vec3(s.v_W)
    except (AttributeError, TypeError, ValueError):
        return 0, None
    if not (_fin3(p) and _fin3(v)):
        return 1, None
    r = _check_time(t, t_rx, t_now, t_last, prm.max_telemetry_age_s, prm.future_tolerance_s)
    return r, (float(t), p, v)


def parse_pose(s: Any, t_now: float, t_last: float, prm: EstimatorParams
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


def stamp(s: Any) -> float:
    """Sort key that never raises: malformed samples sort first and are refused one by one."""
    try:
        t = float(s.t)
        return t if math.isfinite(t) else -math.inf
    except (AttributeError, TypeError, ValueError):
        return -math.inf

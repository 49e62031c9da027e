"""Rotations on SO(3): skew/vee, quaternions (w, x, y, z), ZYX Euler angles, exp/log.

`R_AB` maps coordinates in B into A. Quaternions are stored (w, x, y, z) and are Hamilton
quaternions with the same meaning as R: q_AB rotates B into A.

Two forms. The numpy functions (skew, quat_to_R, exp_so3, ...) for code that is not per tick.
The per-tick code (estimator, relative kinematics, TDC) works on plain floats: 3-vectors as
3-tuples, 3x3 matrices as row-major 9-tuples (`R9`), with the helpers below (mm, mv, cross3,
exp9, ...). At this size a numpy call costs more than the arithmetic, and a tick that runs
after a 10 ms sleep pays numpy's large dispatch machinery again with cold caches.
"""
from __future__ import annotations

import math
from typing import Any, Tuple

import numpy as np


def skew(a) -> np.ndarray:
    """[a]x with [a]x b = a x b."""
    x, y, z = float(a[0]), float(a[1]), float(a[2])
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def cross(a, b) -> np.ndarray:
    """a x b for 3-vectors, as an array; np.cross costs ~15 us on 3-vectors, this ~0.5 us."""
    return np.array(cross3(vec(a), vec(b)))


def vee(S) -> np.ndarray:
    """Inverse of skew; for a matrix that is not exactly skew, the skew part's vector."""
    return 0.5 * np.array([S[2, 1] - S[1, 2], S[0, 2] - S[2, 0], S[1, 0] - S[0, 1]])


def quat_to_R(q) -> np.ndarray:
    """Rotation matrix of a (w, x, y, z) quaternion; the quaternion is normalised first."""
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not n > 0.0 or not math.isfinite(n):
        raise ValueError(f"quaternion {q!r} has no direction")
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def R_to_quat(R) -> np.ndarray:
    """(w, x, y, z) with w >= 0 (Shepperd's method, stable for every rotation: quat_of9)."""
    return np.array(quat_of9(r9(np.asarray(R, dtype=float))))


def euler_to_R(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Fossen's Rzyx: R = Rz(yaw) Ry(pitch) Rx(roll), body (FRD) to world (NED)."""
    return np33(euler9(roll, pitch, yaw))


def R_to_euler(R) -> np.ndarray:
    """(roll, pitch, yaw) of R = Rz Ry Rx; pitch in [-pi/2, pi/2] (gimbal lock at the ends)."""
    pitch = -math.asin(max(-1.0, min(1.0, float(R[2, 0]))))
    roll = math.atan2(R[2, 1], R[2, 2])
    yaw = math.atan2(R[1, 0], R[0, 0])
    return np.array([roll, pitch, yaw])


def exp_so3(phi) -> np.ndarray:
    """Rodrigues: the rotation by |phi| about phi/|phi|."""
    phi = np.asarray(phi, dtype=float)
    th = math.sqrt(float(phi @ phi))
    K = skew(phi)
    if th < 1e-8:
        return np.eye(3) + K + 0.5 * K @ K
    return np.eye(3) + (math.sin(th) / th) * K + ((1.0 - math.cos(th)) / (th * th)) * K @ K


def log_so3(R) -> np.ndarray:
    """Rotation vector phi with exp_so3(phi) = R, |phi| in [0, pi]."""
    R = np.asarray(R, dtype=float)
    c = max(-1.0, min(1.0, 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)))
    th = math.acos(c)
    if th < 1e-6:
        return vee(R - R.T)  # first order: R ~ I + [phi]x
    if th > math.pi - 1e-6:
        # Near pi the skew part vanishes: take the axis from the symmetric part.
        B = 0.5 * (R + np.eye(3))
        k = int(np.argmax(np.diag(B)))
        axis = B[:, k] / math.sqrt(max(B[k, k], 1e-300))
        return th * axis / np.linalg.norm(axis)
    return (th / (2.0 * math.sin(th))) * np.array(
        [R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])


def rotation_angle(R) -> float:
    """theta = acos((tr R - 1) / 2), in [0, pi]."""
    c = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    return math.acos(max(-1.0, min(1.0, float(c))))


def is_rotation(R, tol: float = 1e-6) -> bool:
    R = np.asarray(R, dtype=float)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        return False
    return bool(np.abs(R.T @ R - np.eye(3)).max() < tol and abs(np.linalg.det(R) - 1.0) < tol)


# ------------------------------------------------------------------------------------------
# plain-float forms: 3-vectors as 3-tuples, 3x3 as row-major 9-tuples (R9). The fixed-length
# tuple types are what mypyc compiles to unboxed C structs (setup.py): the per-tick code
# returns them; inputs are any float tuple (Floats), so a vec() result is accepted.

V3 = Tuple[float, float, float]
V6 = Tuple[float, float, float, float, float, float]
M9 = Tuple[float, float, float, float, float, float, float, float, float]
Floats = Tuple[float, ...]

def vec(a: Any) -> Floats:
    """The floats of a numpy vector as a tuple; a tuple as it is."""
    return tuple(a.tolist()) if isinstance(a, np.ndarray) else tuple(a)


def r9(R: Any) -> Floats:
    """The row-major 9 floats of a 3x3 array (or nested rows); a 9-sequence as a tuple."""
    return tuple(np.ravel(R).tolist()) if isinstance(R, np.ndarray) or len(R) != 9 else tuple(R)


def np33(A: Any) -> np.ndarray:
    """The 3x3 array of a row-major 9-sequence."""
    return np.array(A, dtype=float).reshape(3, 3)


def cross3(a: Floats, b: Floats) -> V3:
    """a x b"""
    a0, a1, a2 = a
    b0, b1, b2 = b
    return (a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0)


def transpose9(A: Floats) -> M9:
    """A^T"""
    return (A[0], A[3], A[6], A[1], A[4], A[7], A[2], A[5], A[8])


def mm(A: Floats, B: Floats) -> M9:
    """A B"""
    a0, a1, a2, a3, a4, a5, a6, a7, a8 = A
    b0, b1, b2, b3, b4, b5, b6, b7, b8 = B
    return (a0 * b0 + a1 * b3 + a2 * b6, a0 * b1 + a1 * b4 + a2 * b7, a0 * b2 + a1 * b5 + a2 * b8,
            a3 * b0 + a4 * b3 + a5 * b6, a3 * b1 + a4 * b4 + a5 * b7, a3 * b2 + a4 * b5 + a5 * b8,
            a6 * b0 + a7 * b3 + a8 * b6, a6 * b1 + a7 * b4 + a8 * b7, a6 * b2 + a7 * b5 + a8 * b8)


def mmt(A: Floats, B: Floats) -> M9:
    """A B^T"""
    a0, a1, a2, a3, a4, a5, a6, a7, a8 = A
    b0, b1, b2, b3, b4, b5, b6, b7, b8 = B
    return (a0 * b0 + a1 * b1 + a2 * b2, a0 * b3 + a1 * b4 + a2 * b5, a0 * b6 + a1 * b7 + a2 * b8,
            a3 * b0 + a4 * b1 + a5 * b2, a3 * b3 + a4 * b4 + a5 * b5, a3 * b6 + a4 * b7 + a5 * b8,
            a6 * b0 + a7 * b1 + a8 * b2, a6 * b3 + a7 * b4 + a8 * b5, a6 * b6 + a7 * b7 + a8 * b8)


def mv(A: Floats, v: Floats) -> V3:
    """A v"""
    v0, v1, v2 = v
    return (A[0] * v0 + A[1] * v1 + A[2] * v2, A[3] * v0 + A[4] * v1 + A[5] * v2,
            A[6] * v0 + A[7] * v1 + A[8] * v2)


def mtv(A: Floats, v: Floats) -> V3:
    """A^T v"""
    v0, v1, v2 = v
    return (A[0] * v0 + A[3] * v1 + A[6] * v2, A[1] * v0 + A[4] * v1 + A[7] * v2,
            A[2] * v0 + A[5] * v1 + A[8] * v2)


def exp9(x: float, y: float, z: float) -> M9:
    """Rodrigues, R = I + a [v]x + b [v]x^2 with [v]x^2 = v v^T - |v|^2 I."""
    t2 = x * x + y * y + z * z
    if t2 < 1e-5:       # series: the dropped terms are below t2^2/120 = 1e-12
        a, b = 1.0 - t2 / 6.0, 0.5 - t2 / 24.0
    else:
        th = math.sqrt(t2)
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / t2
    return (1.0 + b * (x * x - t2), -a * z + b * x * y, a * y + b * x * z,
            a * z + b * x * y, 1.0 + b * (y * y - t2), -a * x + b * y * z,
            -a * y + b * x * z, a * x + b * y * z, 1.0 + b * (z * z - t2))


def log9(R: Floats) -> V3:
    """Rotation vector of an R9, |phi| in [0, pi]."""
    c = 0.5 * (R[0] + R[4] + R[8] - 1.0)
    c = -1.0 if c < -1.0 else (1.0 if c > 1.0 else c)
    th = math.acos(c)
    if th > math.pi - 1e-3:           # the skew part vanishes near pi: numpy's careful path
        v = log_so3(np33(R))
        return (float(v[0]), float(v[1]), float(v[2]))
    k = 0.5 if th < 1e-6 else th / (2.0 * math.sin(th))
    return (k * (R[7] - R[5]), k * (R[2] - R[6]), k * (R[3] - R[1]))


def ortho9(R: Floats) -> M9:
    """Nearest-rotation repair (one Gram-Schmidt pass) against float drift of long products."""
    x0, x1, x2 = R[0], R[3], R[6]
    n = 1.0 / math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
    x0, x1, x2 = x0 * n, x1 * n, x2 * n
    y0, y1, y2 = R[1], R[4], R[7]
    d = x0 * y0 + x1 * y1 + x2 * y2
    y0, y1, y2 = y0 - d * x0, y1 - d * x1, y2 - d * x2
    n = 1.0 / math.sqrt(y0 * y0 + y1 * y1 + y2 * y2)
    y0, y1, y2 = y0 * n, y1 * n, y2 * n
    z0, z1, z2 = x1 * y2 - x2 * y1, x2 * y0 - x0 * y2, x0 * y1 - x1 * y0
    return (x0, y0, z0, x1, y1, z1, x2, y2, z2)


def quat9(q: Floats) -> M9:
    """The R9 of a (w, x, y, z) quaternion of nonzero norm (normalised first)."""
    w, x, y, z = q
    n = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w * n, x * n, y * n, z * n
    return (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))


def quat_of9(R: Floats) -> Tuple[float, float, float, float]:
    """(w, x, y, z) with w >= 0 of an R9, by Shepperd's method (stable for every rotation)."""
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = R
    tr = r00 + r11 + r22
    if tr > 0.0:
        s = 2.0 * math.sqrt(1.0 + tr)
        w, x, y, z = 0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s
    elif r00 > r11 and r00 > r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        w, x, y, z = (r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s
    elif r11 > r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        w, x, y, z = (r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s
    else:
        s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
        w, x, y, z = (r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0.0:
        n = -n
    return (w / n, x / n, y / n, z / n)


def euler9(roll: float, pitch: float, yaw: float) -> M9:
    """euler_to_R as an R9: Fossen's Rzyx, R = Rz(yaw) Ry(pitch) Rx(roll), FRD to NED."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return (cy * cp, -sy * cr + cy * sp * sr, sy * sr + cy * cr * sp,
            sy * cp, cy * cr + sr * sp * sy, -cy * sr + sp * sy * cr,
            -sp, cp * sr, cp * cr)

"""relsvc.core.so3's formulas (quat_to_R, R_to_euler, rotation_angle) on stacks of N
rotations at once: the analysis, the plots and the identification work on whole columns,
never per tick."""
from __future__ import annotations

import numpy as np


def quats_to_R(q: np.ndarray) -> np.ndarray:
    """(N, 4) (w, x, y, z) -> (N, 3, 3), normalised first (as so3.quat_to_R)."""
    q = np.asarray(q, float)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    R = np.empty((len(q), 3, 3))
    R[:, 0, 0] = 1 - 2 * (y * y + z * z)
    R[:, 0, 1] = 2 * (x * y - w * z)
    R[:, 0, 2] = 2 * (x * z + w * y)
    R[:, 1, 0] = 2 * (x * y + w * z)
    R[:, 1, 1] = 1 - 2 * (x * x + z * z)
    R[:, 1, 2] = 2 * (y * z - w * x)
    R[:, 2, 0] = 2 * (x * z - w * y)
    R[:, 2, 1] = 2 * (y * z + w * x)
    R[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def euler_of(R: np.ndarray) -> np.ndarray:
    """(N, 3, 3) -> (N, 3) roll, pitch, yaw of R = Rz Ry Rx (so3.R_to_euler)."""
    pitch = -np.arcsin(np.clip(R[:, 2, 0], -1.0, 1.0))
    roll = np.arctan2(R[:, 2, 1], R[:, 2, 2])
    yaw = np.arctan2(R[:, 1, 0], R[:, 0, 0])
    return np.stack((roll, pitch, yaw), axis=1)


def angle_of(R: np.ndarray) -> np.ndarray:
    """(N, 3, 3) -> (N,) rotation angle acos((tr R - 1) / 2) (so3.rotation_angle)."""
    c = 0.5 * (R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2] - 1.0)
    return np.arccos(np.clip(c, -1.0, 1.0))


def mT_m(A, B):
    """A^T B per row."""
    return np.einsum("nji,njk->nik", A, B)


def mT_v(A, v):
    return np.einsum("nji,nj->ni", A, v)

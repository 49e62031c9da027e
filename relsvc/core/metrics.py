"""The paper's metrics (Section 4, Table 1 and Figure 9), from a run's samples.

RMSE per axis of the error in {C} (x, y, z in mm; roll, pitch, yaw of R_d^T R in degrees);
MAE_pos = mean ||e_pos||, MAE_ori = mean theta_e; MAI = mean ||F||, ||F_R||; MTI = mean ||dF/dt||,
||dF_R/dt||. The means are time averages over uniformly spaced ticks; dF/dt is the backward
difference between consecutive ticks.
"""
from __future__ import annotations

import math

import numpy as np

from .so3 import R_to_euler, rotation_angle


def orientation_errors(R_CB: np.ndarray, R_d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per sample: (roll, pitch, yaw) of R_d^T R [rad], (N, 3), and the angle theta_e [rad], (N,)."""
    eul = np.empty((len(R_CB), 3))
    ang = np.empty(len(R_CB))
    for i, (R, Rd) in enumerate(zip(R_CB, R_d)):
        E = Rd.T @ R
        eul[i] = R_to_euler(E)
        ang[i] = rotation_angle(E)
    return eul, ang


def table1_metrics(pos_err_m: np.ndarray, ori_err_rad: np.ndarray, theta_e_rad: np.ndarray,
                   tau: np.ndarray, dt: float) -> dict:
    """pos_err_m (N, 3) in C; ori_err_rad (N, 3) roll/pitch/yaw of R_d^T R; theta_e_rad (N,);
    tau (N, 6) the control wrench in B. Returns Table 1's record M."""
    pos_err_m = np.asarray(pos_err_m, float)
    ori = np.asarray(ori_err_rad, float)
    tau = np.asarray(tau, float)
    rmse_p = np.sqrt(np.mean(pos_err_m ** 2, axis=0)) * 1e3
    rmse_o = np.degrees(np.sqrt(np.mean(ori ** 2, axis=0)))
    dtau = np.diff(tau, axis=0) / dt if len(tau) > 1 else np.zeros((1, 6))
    return {
        "rmse": {"x_mm": float(rmse_p[0]), "y_mm": float(rmse_p[1]), "z_mm": float(rmse_p[2]),
                 "roll_deg": float(rmse_o[0]), "pitch_deg": float(rmse_o[1]),
                 "yaw_deg": float(rmse_o[2])},
        "mae_pos_m": float(np.mean(np.linalg.norm(pos_err_m, axis=1))),
        "mae_ori_deg": float(np.degrees(np.mean(theta_e_rad))),
        "mai_pos_N": float(np.mean(np.linalg.norm(tau[:, :3], axis=1))),
        "mai_ori_Nm": float(np.mean(np.linalg.norm(tau[:, 3:], axis=1))),
        "mti_pos_N_per_s": float(np.mean(np.linalg.norm(dtau[:, :3], axis=1))),
        "mti_ori_Nm_per_s": float(np.mean(np.linalg.norm(dtau[:, 3:], axis=1))),
    }


def is_finite_record(m: dict) -> bool:
    vals = list(m["rmse"].values()) + [v for k, v in m.items() if k != "rmse"]
    return all(isinstance(v, float) and math.isfinite(v) for v in vals)

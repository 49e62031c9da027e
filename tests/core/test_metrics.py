"""The paper's metrics on synthetic samples with known answers."""
import math

import numpy as np
import pytest

from relsvc.core.metrics import orientation_errors, table1_metrics
from relsvc.core.so3 import euler_to_R


def test_known_answers():
    n, dt = 1000, 0.01
    pos = np.tile([0.003, -0.004, 0.0], (n, 1))          # |e| = 5 mm everywhere
    R = np.array([euler_to_R(0.0, 0.0, math.radians(2.0))] * n)
    Rd = np.array([np.eye(3)] * n)
    eul, ang = orientation_errors(R, Rd)
    t = np.arange(n) * dt
    tau = np.zeros((n, 6))
    tau[:, 0] = 3.0 * t          # dF/dt = 3 N/s
    tau[:, 1] = 4.0
    tau[:, 5] = 0.5 * t          # torque rate 0.5 N m/s
    m = table1_metrics(pos, eul, ang, tau, dt)
    assert m["rmse"]["x_mm"] == pytest.approx(3.0) and m["rmse"]["y_mm"] == pytest.approx(4.0)
    assert m["rmse"]["z_mm"] == 0.0
    assert m["rmse"]["yaw_deg"] == pytest.approx(2.0) and m["rmse"]["roll_deg"] == pytest.approx(0, abs=1e-12)
    assert m["mae_pos_m"] == pytest.approx(0.005)
    assert m["mae_ori_deg"] == pytest.approx(2.0)
    assert m["mti_pos_N_per_s"] == pytest.approx(3.0)
    assert m["mti_ori_Nm_per_s"] == pytest.approx(0.5)
    assert m["mai_pos_N"] == pytest.approx(np.mean(np.hypot(3.0 * t, 4.0)))
    assert m["mai_ori_Nm"] == pytest.approx(np.mean(0.5 * t))


def test_rmse_of_a_sine_is_amplitude_over_root_two():
    n, dt = 10000, 0.01
    t = np.arange(n) * dt
    pos = np.zeros((n, 3))
    pos[:, 2] = 0.01 * np.sin(2 * math.pi * 0.5 * t)
    Rs = np.array([np.eye(3)] * n)
    eul, ang = orientation_errors(Rs, Rs)
    m = table1_metrics(pos, eul, ang, np.zeros((n, 6)), dt)
    assert m["rmse"]["z_mm"] == pytest.approx(10 / math.sqrt(2), rel=1e-3)

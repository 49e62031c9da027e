import math

import numpy as np
import pytest

from relsvc.core.so3 import (R_to_euler, R_to_quat, cross, euler_to_R, exp_so3, is_rotation,
                             log_so3, quat_to_R, rotation_angle, skew, vee)
from relsvc.core.tdc import rotation_error

rng = np.random.default_rng(1)


def random_R():
    return exp_so3(rng.uniform(-1, 1, 3) * rng.uniform(0, math.pi))


def test_skew_vee_and_cross():
    for _ in range(50):
        a, b = rng.normal(size=3), rng.normal(size=3)
        np.testing.assert_allclose(skew(a) @ b, np.cross(a, b), atol=1e-14)
        np.testing.assert_allclose(cross(a, b), np.cross(a, b), atol=1e-14)
        np.testing.assert_allclose(vee(skew(a)), a)


def test_quaternion_round_trip_and_known_value():
    for _ in range(200):
        R = random_R()
        q = R_to_quat(R)
        assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
        np.testing.assert_allclose(quat_to_R(q), R, atol=1e-12)
    # 90 deg about z: (cos 45, 0, 0, sin 45) maps x to y
    Rz = quat_to_R([math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)])
    np.testing.assert_allclose(Rz @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    # Shepperd branches near 180 deg
    for axis in np.eye(3):
        R = exp_so3(axis * (math.pi - 1e-9))
        np.testing.assert_allclose(quat_to_R(R_to_quat(R)), R, atol=1e-9)
    with pytest.raises(ValueError):
        quat_to_R([0, 0, 0, 0])


def test_euler_zyx_round_trip_and_fossen_order():
    for _ in range(200):
        e = rng.uniform([-math.pi, -1.5, -math.pi], [math.pi, 1.5, math.pi])
        np.testing.assert_allclose(R_to_euler(euler_to_R(*e)), e, atol=1e-12)
    r, p, y = 0.3, -0.2, 1.1
    Rx = exp_so3([r, 0, 0]); Ry = exp_so3([0, p, 0]); Rz = exp_so3([0, 0, y])
    np.testing.assert_allclose(euler_to_R(r, p, y), Rz @ Ry @ Rx, atol=1e-14)


def test_exp_log_round_trip_including_near_pi():
    for _ in range(200):
        phi = rng.normal(size=3)
        phi *= rng.uniform(0, math.pi - 1e-3) / np.linalg.norm(phi)
        np.testing.assert_allclose(log_so3(exp_so3(phi)), phi, atol=1e-9)
    phi = np.array([0.0, 0.0, math.pi])
    R = exp_so3(phi)
    assert is_rotation(R)
    np.testing.assert_allclose(exp_so3(log_so3(R)), R, atol=1e-9)
    np.testing.assert_allclose(log_so3(np.eye(3)), 0, atol=1e-15)
    assert not is_rotation(np.diag([1.0, 1.0, -1.0]))


def test_rotation_error_properties():
    """Eq. (28): zero only at R = R_d, ~ -phi/2 for small errors, finite at 180 deg."""
    for _ in range(100):
        Rd = random_R()
        np.testing.assert_allclose(rotation_error(Rd, Rd), 0, atol=1e-12)
        phi = rng.normal(size=3) * 1e-3
        R = exp_so3(phi) @ Rd        # a small rotation in the frame R and R_d map into
        np.testing.assert_allclose(rotation_error(R, Rd), -phi / 2, atol=1e-8)
        big = random_R()
        e = rotation_error(big, Rd)
        ang = rotation_angle(Rd.T @ big)
        if ang > 1e-6:
            assert np.linalg.norm(e) > 0
    # 180 deg: finite (the denominator is floored)
    e = rotation_error(exp_so3([math.pi, 0, 0]), np.eye(3))
    assert np.all(np.isfinite(e))
    # magnitude: 2 sin(theta) / (2 sqrt(2 + 2 cos theta)) = sin(theta/2), monotone up to 1 at 180 deg
    for th in (0.1, 1.0, 2.0, 3.0):
        e = rotation_error(exp_so3([0, 0, th]), np.eye(3))
        assert abs(np.linalg.norm(e) - math.sin(th / 2)) < 1e-12

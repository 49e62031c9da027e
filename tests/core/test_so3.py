import math

import numpy as np
import pytest

from relsvc.core.so3 import (R_to_euler, R_to_quat, cross, cross3, euler_to_R, exp9, exp_so3,
                             is_rotation, log9, log_so3, mm, mmt, mtv, mv, np33, ortho9, quat9,
                             quat_to_R, r9, rotation_angle, skew, transpose9, vec, vee)
from relsvc.core.tdc import rotation_error, rotation_error_f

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


def test_float_helpers_against_numpy():
    """The plain-float forms (3-tuples, row-major 9-tuples) the per-tick code uses."""
    for _ in range(100):
        A, B = rng.normal(size=(3, 3)), rng.normal(size=(3, 3))
        a, b = rng.normal(size=3), rng.normal(size=3)
        A9, B9 = r9(A), r9(B)
        assert isinstance(A9, tuple) and len(A9) == 9 and vec(a) == tuple(a.tolist())
        np.testing.assert_array_equal(np33(A9), A)
        np.testing.assert_allclose(np33(mm(A9, B9)), A @ B, atol=1e-14)
        np.testing.assert_allclose(np33(mmt(A9, B9)), A @ B.T, atol=1e-14)
        np.testing.assert_array_equal(np33(transpose9(A9)), A.T)
        np.testing.assert_allclose(mv(A9, vec(a)), A @ a, atol=1e-14)
        np.testing.assert_allclose(mtv(A9, vec(a)), A.T @ a, atol=1e-14)
        np.testing.assert_allclose(cross3(vec(a), vec(b)), np.cross(a, b), atol=1e-14)
        np.testing.assert_array_equal(cross(a, b), cross3(vec(a), vec(b)))
        # rotations: exp / log against the numpy forms, the quaternion, the repair
        phi = a * (rng.uniform(0, math.pi - 2e-3) / np.linalg.norm(a))
        R = exp_so3(phi)
        np.testing.assert_allclose(np33(exp9(*phi)), R, atol=1e-14)
        np.testing.assert_allclose(log9(r9(R)), phi, atol=1e-9)
        np.testing.assert_allclose(log9(r9(R)), log_so3(R), atol=1e-12)
        q = R_to_quat(R) * rng.uniform(0.5, 2.0)         # not unit: normalised first
        np.testing.assert_allclose(np33(quat9(tuple(q))), R, atol=1e-12)
        np.testing.assert_allclose(np33(ortho9(r9(R + 1e-9 * A))), R, atol=1e-8)
        assert is_rotation(np33(ortho9(r9(R + 1e-3 * A))))
    for phi in ([1e-4, -2e-4, 3e-4], [0.0, 0.0, 0.0]):    # the series branch of exp9
        np.testing.assert_allclose(np33(exp9(*phi)), exp_so3(phi), atol=1e-15)
    for axis in np.eye(3):                                 # log9 near pi: numpy's careful path
        R = exp_so3(axis * (math.pi - 1e-7))
        np.testing.assert_allclose(log9(r9(R)), log_so3(R), atol=1e-15)
        np.testing.assert_allclose(np33(exp9(*log9(r9(R)))), R, atol=1e-8)


def test_rotation_error_float_form_is_eq28():
    for _ in range(100):
        R, Rd = random_R(), random_R()
        S = Rd @ R.T - R @ Rd.T
        ref = 0.5 * vee(S) * 2 / (2.0 * math.sqrt(max(1.0 + np.trace(Rd.T @ R), 1e-12)))
        np.testing.assert_allclose(rotation_error_f(r9(R), r9(Rd)), ref, atol=1e-12)
        np.testing.assert_array_equal(rotation_error(R, Rd), rotation_error_f(r9(R), r9(Rd)))


def test_float_array_field_reads_as_an_array_made_once():
    from dataclasses import dataclass

    from relsvc.core.views import FloatArray, raw

    @dataclass(frozen=True)
    class T:
        v: np.ndarray = FloatArray()
        R: np.ndarray = FloatArray((3, 3))
        n: np.ndarray | None = FloatArray()

    t = T((1.0, 2.0, 3.0), tuple(range(9)), None)
    assert raw(t, "v") == (1.0, 2.0, 3.0)                  # floats until read
    assert isinstance(t.v, np.ndarray) and t.v.dtype == float and t.v is t.v
    np.testing.assert_array_equal(t.R, np.arange(9.0).reshape(3, 3))
    assert t.n is None
    a = np.ones(3)
    assert T(a, np.eye(3), None).v is a                    # arrays given are kept
    with pytest.raises(Exception):
        t.v = np.zeros(3)                                  # still frozen

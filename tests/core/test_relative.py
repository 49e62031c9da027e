"""Lemma 1 and eq. (9)-(16) against central finite differences on random smooth motions."""

import numpy as np
import pytest

from relsvc.core.relative import (J_of, Jdot_of, ObjectMotion, coupling, relative, zeta_dot)
from relsvc.core.so3 import exp_so3
from tests.helpers_fd import angvel_body, angvel_world, fd


def smooth_motion(rng):
    """A random smooth pose trajectory t -> (p, R)."""
    a, b, c = rng.normal(size=3), rng.normal(size=3), rng.normal(size=3)
    om = rng.uniform(0.3, 2.0, 3)
    R0 = exp_so3(rng.normal(size=3))
    k1, k2 = rng.normal(size=3), rng.normal(size=3)

    def p(t):
        return a + b * t + c * np.sin(om * t)

    def R(t):
        return R0 @ exp_so3(k1 * t + 0.5 * k2 * np.sin(om * t))
    return p, R


def object_motion(pC, RC, t):
    h = 1e-4
    v = fd(pC, t)
    a = (pC(t + h) - 2 * pC(t) + pC(t - h)) / h ** 2
    w = angvel_world(RC, t)
    dw = (angvel_world(RC, t + h) - angvel_world(RC, t - h)) / (2 * h)
    return ObjectMotion(pC(t), RC(t), v, a, w, dw)


def vehicle_twist(pB, RB, t):
    R = RB(t)
    return np.concatenate((R.T @ fd(pB, t), angvel_body(RB, t)))


@pytest.mark.parametrize("seed", range(8))
def test_lemma1_twist_against_finite_differences(seed):
    rng = np.random.default_rng(seed)
    pB, RB = smooth_motion(rng)
    pC, RC = smooth_motion(rng)
    t = rng.uniform(0, 3)

    def P(t):
        return RC(t).T @ (pB(t) - pC(t))

    def R_CB(t):
        return RC(t).T @ RB(t)

    rel = relative(pB(t), RB(t), vehicle_twist(pB, RB, t), object_motion(pC, RC, t))
    np.testing.assert_allclose(rel.P, P(t), atol=1e-12)
    np.testing.assert_allclose(rel.R_CB, R_CB(t), atol=1e-12)
    # eq. (5): Cnu = [dP/dt; w] with dR_CB/dt = [w]x R_CB
    np.testing.assert_allclose(rel.Cnu[:3], fd(P, t), atol=1e-6)
    np.testing.assert_allclose(rel.Cnu[3:], angvel_world(R_CB, t), atol=1e-6)


@pytest.mark.parametrize("seed", range(8))
def test_relative_acceleration_eq9_to_16(seed):
    rng = np.random.default_rng(100 + seed)
    pB, RB = smooth_motion(rng)
    pC, RC = smooth_motion(rng)
    t = rng.uniform(0, 3)
    h = 1e-4

    def Cnu(t):
        return relative(pB(t), RB(t), vehicle_twist(pB, RB, t), object_motion(pC, RC, t)).Cnu

    nu = vehicle_twist(pB, RB, t)
    nu_dot = (vehicle_twist(pB, RB, t + h) - vehicle_twist(pB, RB, t - h)) / (2 * h)
    obj = object_motion(pC, RC, t)
    rel = relative(pB(t), RB(t), nu, obj)
    Cnu_dot_fd = (Cnu(t + h) - Cnu(t - h)) / (2 * h)
    # eq. (9): Cnu_dot = J nu_dot + Jdot nu + zeta_dot
    R_BC = rel.R_CB.T
    Jd = Jdot_of(rel.R_CB, nu[3:], R_BC @ rel.wC)
    zd = zeta_dot(obj, rel, nu[:3])
    lhs = J_of(rel.R_CB) @ nu_dot + Jd @ nu + zd
    np.testing.assert_allclose(lhs, Cnu_dot_fd, atol=2e-4, rtol=1e-5)
    # eq. (10) itself: Jdot = d/dt J
    def J(t):
        return J_of(RC(t).T @ RB(t))
    np.testing.assert_allclose(Jd, (J(t + 1e-5) - J(t - 1e-5)) / 2e-5, atol=1e-6)
    # eq. (15)-(16): J^-1 Cnu_dot = nu_dot + coupling
    np.testing.assert_allclose(nu_dot + coupling(rel, nu, obj),
                               J_of(rel.R_CB).T @ Cnu_dot_fd, atol=2e-4, rtol=1e-5)


def test_stationary_object_forms_eq17_to_22():
    rng = np.random.default_rng(7)
    pB, RB = smooth_motion(rng)
    t, h = 0.7, 1e-4
    still = ObjectMotion.still(np.array([1.0, 2.0, 3.0]), exp_so3([0.1, 0.2, 0.3]))
    nu = vehicle_twist(pB, RB, t)
    rel = relative(pB(t), RB(t), nu, still)
    np.testing.assert_allclose(rel.zeta, 0)                      # eq. (17)
    np.testing.assert_allclose(rel.Cnu, J_of(rel.R_CB) @ nu)
    nu_dot = (vehicle_twist(pB, RB, t + h) - vehicle_twist(pB, RB, t - h)) / (2 * h)

    def Cnu(t):
        return relative(pB(t), RB(t), vehicle_twist(pB, RB, t), still).Cnu
    Cnu_dot = (Cnu(t + h) - Cnu(t - h)) / (2 * h)
    # eq. (18)-(22): J0^-1 Cnu_dot = nu_dot + [w x v; 0]; both coupling forms agree here
    np.testing.assert_allclose(nu_dot + coupling(rel, nu, still, moving=False),
                               J_of(rel.R_CB).T @ Cnu_dot, atol=2e-4, rtol=1e-5)
    np.testing.assert_allclose(coupling(rel, nu, still, moving=False),
                               coupling(rel, nu, still, moving=True), atol=1e-12)
    # the compared controller ignores the motion of C: zeta = 0 although C moves
    moving = ObjectMotion(still.p_WC, still.R_WC, np.ones(3), np.zeros(3), np.ones(3), np.zeros(3))
    np.testing.assert_allclose(relative(pB(t), RB(t), nu, moving, moving=False).zeta, 0)

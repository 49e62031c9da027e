"""Lemma 1 of the paper: the vehicle's motion expressed in the moving object frame {C}.

Equation numbers are the paper's, with the signs of ../shared/design/equations.md.
Symbols: P = C_P_B/C (B's origin in C), R_CB, J = blkdiag(R_CB, R_CB), zeta, Cnu.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .so3 import cross, skew


@dataclass(frozen=True)
class ObjectMotion:
    """Pose and motion of the object frame {C}, all expressed in {W}."""
    p_WC: np.ndarray            # position of C in W [m]
    R_WC: np.ndarray            # maps C into W
    v_WC: np.ndarray            # vC_W, linear velocity of C's origin [m/s]
    a_WC: np.ndarray            # aC_W, linear acceleration [m/s^2]
    w_WC: np.ndarray            # wC_W, angular velocity of C [rad/s]
    dw_WC: np.ndarray           # dwC_W, angular acceleration [rad/s^2]

    @staticmethod
    def still(p_WC, R_WC) -> "ObjectMotion":
        z = np.zeros(3)
        return ObjectMotion(np.asarray(p_WC, float), np.asarray(R_WC, float), z, z, z, z)


@dataclass(frozen=True)
class Relative:
    """The relative pose and twist of B in C at one instant (eq. 5-7)."""
    P: np.ndarray               # eq. (7): R_CW (p_WB - p_WC)
    R_CB: np.ndarray            # R_CW R_WB
    R_CW: np.ndarray
    wC: np.ndarray              # object's angular velocity in C: R_CW wC_W
    zeta: np.ndarray            # eq. (6b), 6-vector
    Cnu: np.ndarray             # eq. (5): J nu + zeta = [dP/dt; angular velocity of B rel. C, in C]


def relative(p_WB, R_WB, nu, obj: ObjectMotion, moving: bool = True) -> Relative:
    """Eq. (5)-(7); with moving=False the stationary-object forms of eq. (17) (zeta = 0)."""
    R_CW = obj.R_WC.T
    P = R_CW @ (p_WB - obj.p_WC)
    R_CB = R_CW @ R_WB
    v, w = nu[:3], nu[3:]
    if moving:
        wC = R_CW @ obj.w_WC
        zeta = np.concatenate((-R_CW @ obj.v_WC - cross(wC, P), -wC))
    else:
        wC = np.zeros(3)
        zeta = np.zeros(6)
    Cnu = np.concatenate((R_CB @ v, R_CB @ w)) + zeta
    return Relative(P, R_CB, R_CW, wC, zeta, Cnu)


def J_of(R_CB) -> np.ndarray:
    """J = blkdiag(R_CB, R_CB) (eq. 6a)."""
    J = np.zeros((6, 6))
    J[:3, :3] = R_CB
    J[3:, 3:] = R_CB
    return J


def Jdot_of(R_CB, w, wC_B) -> np.ndarray:
    """Eq. (10): Jdot = blkdiag(R_CB([w]x - [wC_B]x), same), wC_B = R_BC wC."""
    A = R_CB @ (skew(w) - skew(wC_B))
    Jd = np.zeros((6, 6))
    Jd[:3, :3] = A
    Jd[3:, 3:] = A
    return Jd


def Jinv_Jdot_nu(nu, wC_B) -> np.ndarray:
    """Eq. (15) applied to nu: [ (w - wC_B) x v ; (w - wC_B) x w ].

    For the stationary-object form, eq. (22), pass wC_B = 0: [w x v; 0].
    """
    v, w = nu[:3], nu[3:]
    d = w - wC_B
    return np.concatenate((cross(d, v), cross(d, w)))


def zeta_dot(obj: ObjectMotion, rel: Relative, v_B) -> np.ndarray:
    """Eq. (11), in C:
    [ 2 wC x (R_CW vC_W) - R_CW aC_W - dwC x P + wC x (wC x P) - wC x (R_CB v) ; -dwC ]."""
    R_CW, P, wC = rel.R_CW, rel.P, rel.wC
    dwC = R_CW @ obj.dw_WC
    lin = (2.0 * cross(wC, R_CW @ obj.v_WC) - R_CW @ obj.a_WC - cross(dwC, P)
           + cross(wC, cross(wC, P)) - cross(wC, rel.R_CB @ v_B))
    return np.concatenate((lin, -dwC))


def coupling(rel: Relative, nu, obj: ObjectMotion, moving: bool = True) -> np.ndarray:
    """J^-1 Jdot nu + J^-1 zeta_dot (eq. 15-16): the part of J^-1 Cnu_dot that is not nu_dot.

    With moving=False, the stationary-object form J0^-1 Jdot0 nu of eq. (22).
    """
    if not moving:
        return Jinv_Jdot_nu(nu, np.zeros(3))
    R_BC = rel.R_CB.T
    wC_B = R_BC @ rel.wC
    zd = zeta_dot(obj, rel, nu[:3])
    return Jinv_Jdot_nu(nu, wC_B) + np.concatenate((R_BC @ zd[:3], R_BC @ zd[3:]))

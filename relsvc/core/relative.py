"""Lemma 1 of the paper: the vehicle's motion expressed in the moving object frame {C}.

Equation numbers are the paper's, with the signs of docs/equations.md (sections 2-4).
Symbols: P = C_P_B/C (B's origin in C), R_CB, J = blkdiag(R_CB, R_CB), zeta, Cnu.

The equations are written once, on plain floats (3-tuples, row-major 9-tuples: see so3.py),
because they run every tick: `relative_f` and `coupling_f`. `relative` and `coupling` are
their numpy forms (arrays in, arrays out) for everything else.
"""
from __future__ import annotations


import numpy as np

from .so3 import V3, V6, Floats, cross3, mm, mtv, mv, r9, skew, transpose9, vec
from .views import ObjectF, ObjectMotion, Relative, RelativeF  # noqa: F401 (re-exported)


_Z3: V3 = (0.0, 0.0, 0.0)
_Z6: V6 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def relative_f(p_WB: Floats, R_WB: Floats, nu: Floats, obj: ObjectF, moving: bool = True) -> RelativeF:
    """Eq. (5)-(7); with moving=False the stationary-object forms of eq. (17) (zeta = 0).
    Plain floats: p_WB 3, R_WB row-major 9, nu 6."""
    R_CW = transpose9(obj.R_WC)
    p, c = p_WB, obj.p_WC
    P = mv(R_CW, (p[0] - c[0], p[1] - c[1], p[2] - c[2]))         # eq. (7)
    R_CB = mm(R_CW, R_WB)
    v, w = mv(R_CB, nu[:3]), mv(R_CB, nu[3:])                      # J nu
    wC: V3
    zeta: V6
    Cnu: V6
    if moving:
        wC = mv(R_CW, obj.w_WC)
        vC, wxP = mv(R_CW, obj.v_WC), cross3(wC, P)
        zeta = (-vC[0] - wxP[0], -vC[1] - wxP[1], -vC[2] - wxP[2], -wC[0], -wC[1], -wC[2])  # (6b)
        Cnu = (v[0] + zeta[0], v[1] + zeta[1], v[2] + zeta[2],                           # (5)
               w[0] + zeta[3], w[1] + zeta[4], w[2] + zeta[5])
    else:
        wC, zeta = _Z3, _Z6
        Cnu = v + w
    return RelativeF(P, R_CB, R_CW, wC, zeta, Cnu)


def relative(p_WB, R_WB, nu, obj: ObjectMotion, moving: bool = True) -> Relative:
    """Eq. (5)-(7) on arrays (relative_f)."""
    return Relative.of(relative_f(vec(p_WB), r9(R_WB), vec(nu), obj.floats, moving))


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


def Jinv_Jdot_nu(nu: Floats, wC_B: Floats) -> V6:
    """Eq. (15) applied to nu: [ (w - wC_B) x v ; (w - wC_B) x w ].

    For the stationary-object form, eq. (22), pass wC_B = 0: [w x v; 0].
    """
    v, w = nu[:3], nu[3:]
    d = (w[0] - wC_B[0], w[1] - wC_B[1], w[2] - wC_B[2])
    return cross3(d, v) + cross3(d, w)


def zeta_dot_f(obj: ObjectF, rel: RelativeF, v_B: Floats) -> V6:
    """Eq. (11), in C:
    [ 2 wC x (R_CW vC_W) - R_CW aC_W - dwC x P + wC x (wC x P) - wC x (R_CB v) ; -dwC ]."""
    R_CW, P, wC = rel.R_CW, rel.P, rel.wC
    dwC = mv(R_CW, obj.dw_WC)
    a = cross3(wC, mv(R_CW, obj.v_WC))
    b = mv(R_CW, obj.a_WC)
    c = cross3(dwC, P)
    d = cross3(wC, cross3(wC, P))
    e = cross3(wC, mv(rel.R_CB, v_B))
    return (2.0 * a[0] - b[0] - c[0] + d[0] - e[0], 2.0 * a[1] - b[1] - c[1] + d[1] - e[1],
            2.0 * a[2] - b[2] - c[2] + d[2] - e[2], -dwC[0], -dwC[1], -dwC[2])


def zeta_dot(obj: ObjectMotion, rel: Relative, v_B) -> np.ndarray:
    """Eq. (11) on arrays (zeta_dot_f)."""
    return np.array(zeta_dot_f(obj.floats, rel.floats, vec(v_B)))


def coupling_f(rel: RelativeF, nu: Floats, obj: ObjectF, moving: bool = True) -> V6:
    """J^-1 Jdot nu + J^-1 zeta_dot (eq. 15-16): the part of J^-1 Cnu_dot that is not nu_dot.

    With moving=False, the stationary-object form J0^-1 Jdot0 nu of eq. (22). Plain floats.
    """
    if not moving:
        return Jinv_Jdot_nu(nu, _Z3)
    R_CB = rel.R_CB
    wC_B = mtv(R_CB, rel.wC)                        # R_BC wC
    zd = zeta_dot_f(obj, rel, nu[:3])
    a = Jinv_Jdot_nu(nu, wC_B)
    b = mtv(R_CB, zd[:3]) + mtv(R_CB, zd[3:])       # J^-1 zeta_dot
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2], a[3] + b[3], a[4] + b[4], a[5] + b[5])


def coupling(rel: Relative, nu, obj: ObjectMotion, moving: bool = True) -> np.ndarray:
    """Eq. (15)-(16) / (22) on arrays (coupling_f)."""
    return np.array(coupling_f(rel.floats, vec(nu), obj.floats, moving))

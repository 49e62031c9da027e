"""The relative-space Time Delay Controller, eq. (23)-(28), and the paper's comparison
controller (Remark 3: the same law with the stationary-object terms while {C} moves).

Discrete form at period L: the delayed acceleration is the backward difference over the
last period, the interval in which tau(t-L) acted: nu_dot(t-L) ~ (nu(t) - nu(t-L)) / L.
The delayed coupling term (J^-1 Jdot nu + J^-1 zeta_dot)(t-L) is the one computed on the
previous tick. Everything the law needs from the past lives in TdcState.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional, Tuple

import numpy as np

from .so3 import V3, V6, Floats, mmt, mtv, r9
from .views import RelativeF, TdcTerms  # noqa: F401 (re-exported)

_Z6: V6 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def _six(g: np.ndarray) -> V6:
    a = [float(x) for x in np.asarray(g, float).reshape(6)]
    return (a[0], a[1], a[2], a[3], a[4], a[5])


@dataclass(frozen=True)
class TdcGains:
    Mbar: np.ndarray    # diagonal of Mbar, 6
    KD: np.ndarray      # diagonal of KD, 6
    KP: np.ndarray      # diagonal of KP, 6
    L: float            # time delay = control period [s]
    # (Mbar, KD, KP) as 6-tuples of floats for the law, made once per gains
    floats: Tuple[V6, V6, V6] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "floats", (_six(self.Mbar), _six(self.KD), _six(self.KP)))

    @staticmethod
    def paper() -> "TdcGains":
        """Section 4: KD = 12 I, KP = 9 I, Mbar = diag(10, 10, 10, 0.3, 0.3, 0.3), L = 0.01 s."""
        return TdcGains(np.array([10.0, 10.0, 10.0, 0.3, 0.3, 0.3]), np.full(6, 12.0),
                        np.full(6, 9.0), 0.01)


@dataclass(frozen=True)
class TdcState:
    """The delayed values of eq. (25), as 6-tuples of floats."""
    tau_prev: Floats = _Z6          # tau(t-L): applied
    nu_prev: Floats = _Z6           # nu(t-L)
    coupling_prev: Floats = _Z6     # (J^-1 Jdot nu + J^-1 zeta_dot)(t-L)
    primed: bool = False            # False until one tick has run


def rotation_error_f(R: Floats, R_d: Floats) -> V3:
    """Eq. (28): vee(R_d R^T - R R_d^T) / (2 sqrt(1 + tr(R_d^T R))), R and R_d row-major 9.

    About half the rotation angle (with the sign of 'desired minus actual') for small errors,
    zero only at R = R_d, finite up to 180 degrees where the denominator is floored.
    """
    A = mmt(R_d, R)                 # R_d R^T; R R_d^T = A^T, so vee(A - A^T) = (A21 - A12, ...)
    tr = A[0] + A[4] + A[8]         # tr(R_d R^T) = tr(R_d^T R)
    den = 2.0 * math.sqrt(max(1.0 + tr, 1e-12))
    return ((A[7] - A[5]) / den, (A[2] - A[6]) / den, (A[3] - A[1]) / den)


def rotation_error(R, R_d) -> np.ndarray:
    """Eq. (28) on 3x3 arrays (rotation_error_f)."""
    return np.array(rotation_error_f(r9(R), r9(R_d)))


def tdc_law(gains: TdcGains, state: TdcState, rel: RelativeF, nu: Floats,
            ref: Tuple[Floats, Floats, Floats, Floats],
            coupling_now: Floats, Mbar_now: Optional[V6] = None) -> Tuple[V6, V6, V6, V6, V6]:
    """Eq. (26)-(27) on plain floats: (tau, H_hat, Cmu, Cx_e, Cxdot_e), 6 floats each (TdcTerms
    holds them). `rel` is relative_f's, `nu` the body twist (6), `ref` RefSample.floats,
    `coupling_now` J^-1 Jdot nu + J^-1 zeta_dot at t (moving object) or J0^-1 Jdot0 nu (the
    compared controller); `rel.Cnu` must be computed the same way. `Mbar_now` (6) replaces
    gains' Mbar in both of its places (the stability guard's lowered values)."""
    Mbar, KD, KP = gains.floats
    if Mbar_now is not None:
        Mbar = Mbar_now
    if state.primed:
        # eq. (25): H_C(t-L) = tau(t-L) - Mbar (nu_dot + J^-1 Jdot nu + J^-1 zeta_dot)(t-L),
        # nu_dot(t-L) = (nu - nu(t-L)) / L
        L, tp, npv, cp = gains.L, state.tau_prev, state.nu_prev, state.coupling_prev
        H_hat = [0.0] * 6
        for i in range(6):
            H_hat[i] = tp[i] - Mbar[i] * ((nu[i] - npv[i]) / L + cp[i])
    else:
        H_hat = [-Mbar[i] * coupling_now[i] for i in range(6)]     # no history yet: assume rest
    P_d, R_d, Cnu_d, Cx_dd_d = ref
    P, Cnu = rel.P, rel.Cnu
    Cx_e: V6 = (P_d[0] - P[0], P_d[1] - P[1], P_d[2] - P[2]) + rotation_error_f(rel.R_CB, R_d)
    Cxdot_e, Cmu = [0.0] * 6, [0.0] * 6
    for i in range(6):
        Cxdot_e[i] = e = Cnu_d[i] - Cnu[i]
        Cmu[i] = Cx_dd_d[i] + KD[i] * e + KP[i] * Cx_e[i]                # eq. (27)
    # J^-1 = blkdiag(R_BC, R_BC)
    Jinv_Cmu = mtv(rel.R_CB, (Cmu[0], Cmu[1], Cmu[2])) + mtv(rel.R_CB, (Cmu[3], Cmu[4], Cmu[5]))
    tau = [0.0] * 6
    for i in range(6):
        tau[i] = H_hat[i] + Mbar[i] * Jinv_Cmu[i]                     # eq. (23)/(26)
    return _t6(tau), _t6(H_hat), _t6(Cmu), Cx_e, _t6(Cxdot_e)


def _t6(a: list[float]) -> V6:
    return (a[0], a[1], a[2], a[3], a[4], a[5])


def theorem1_margin(M: np.ndarray, Mbar: np.ndarray) -> float:
    """||I - M^-1 Mbar||_2 (eq. 38); the condition holds when this is below 1."""
    M = np.asarray(M, float)
    Mbar = np.diag(Mbar) if np.ndim(Mbar) == 1 else np.asarray(Mbar, float)
    return float(np.linalg.norm(np.eye(M.shape[0]) - np.linalg.solve(M, Mbar), 2))

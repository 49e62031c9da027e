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

import numpy as np

from .relative import Relative
from .trajectory import RefSample

@dataclass(frozen=True)
class TdcGains:
    Mbar: np.ndarray    # diagonal of Mbar, 6
    KD: np.ndarray      # diagonal of KD, 6
    KP: np.ndarray      # diagonal of KP, 6
    L: float            # time delay = control period [s]

    @staticmethod
    def paper() -> "TdcGains":
        """Section 4: KD = 12 I, KP = 9 I, Mbar = diag(10, 10, 10, 0.3, 0.3, 0.3), L = 0.01 s."""
        return TdcGains(np.array([10.0, 10.0, 10.0, 0.3, 0.3, 0.3]), np.full(6, 12.0),
                        np.full(6, 9.0), 0.01)


@dataclass(frozen=True)
class TdcState:
    """The delayed values of eq. (25)."""
    tau_prev: np.ndarray = field(default_factory=lambda: np.zeros(6))       # tau(t-L): applied
    nu_prev: np.ndarray = field(default_factory=lambda: np.zeros(6))        # nu(t-L)
    coupling_prev: np.ndarray = field(default_factory=lambda: np.zeros(6))  # (J^-1 Jdot nu + J^-1 zeta_dot)(t-L)
    primed: bool = False             # False until one tick has run


@dataclass(frozen=True)
class TdcTerms:
    tau: np.ndarray         # the requested wrench in B, eq. (26)
    H_hat: np.ndarray       # eq. (25)
    Cmu: np.ndarray         # eq. (27)
    Cx_e: np.ndarray        # [P_d - P; R_e]
    Cxdot_e: np.ndarray     # Cnu_d - Cnu


def rotation_error(R, R_d) -> np.ndarray:
    """Eq. (28): vee(R_d R^T - R R_d^T) / (2 sqrt(1 + tr(R_d^T R))).

    About half the rotation angle (with the sign of 'desired minus actual') for small errors,
    zero only at R = R_d, finite up to 180 degrees where the denominator is floored.
    """
    S = R_d @ R.T - R @ R_d.T
    v = np.array([S[2, 1] - S[1, 2], S[0, 2] - S[2, 0], S[1, 0] - S[0, 1]]) * 0.5
    den = 2.0 * math.sqrt(max(1.0 + float(np.sum(R_d * R)), 1e-12))
    return v / den


def tdc_law(gains: TdcGains, state: TdcState, rel: Relative, nu: np.ndarray,
            ref: RefSample, coupling_now: np.ndarray) -> TdcTerms:
    """Eq. (26)-(27). `coupling_now` is J^-1 Jdot nu + J^-1 zeta_dot at t (moving object) or
    J0^-1 Jdot0 nu (the compared controller); `rel.Cnu` must be computed the same way."""
    Mbar = gains.Mbar
    if state.primed:
        nu_dot = (nu - state.nu_prev) / gains.L
        # eq. (25): H_C(t-L) = tau(t-L) - Mbar (nu_dot + J^-1 Jdot nu + J^-1 zeta_dot)(t-L)
        H_hat = state.tau_prev - Mbar * (nu_dot + state.coupling_prev)
    else:
        H_hat = -Mbar * coupling_now     # no history yet: assume rest
    Cx_e = np.concatenate((ref.P_d - rel.P, rotation_error(rel.R_CB, ref.R_d)))
    Cxdot_e = ref.Cnu_d - rel.Cnu
    Cmu = ref.Cx_dd_d + gains.KD * Cxdot_e + gains.KP * Cx_e          # eq. (27)
    R_BC = rel.R_CB.T
    Jinv_Cmu = np.concatenate((R_BC @ Cmu[:3], R_BC @ Cmu[3:]))
    tau = H_hat + Mbar * Jinv_Cmu                                     # eq. (23)/(26)
    return TdcTerms(tau, H_hat, Cmu, Cx_e, Cxdot_e)


def theorem1_margin(M: np.ndarray, Mbar: np.ndarray) -> float:
    """||I - M^-1 Mbar||_2 (eq. 38); the condition holds when this is below 1."""
    M = np.asarray(M, float)
    Mbar = np.diag(Mbar) if np.ndim(Mbar) == 1 else np.asarray(Mbar, float)
    return float(np.linalg.norm(np.eye(M.shape[0]) - np.linalg.solve(M, Mbar), 2))

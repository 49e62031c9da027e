"""Fossen 6-DOF model of the BlueROV2 with the Wu (2018) parameters
(docs/bluerov2.md, section 1a), integrated with RK4.

    M_RB nu_dot + C_RB(nu) nu + M_A nu_r_dot + C_A(nu_r) nu_r + D(nu_r) nu_r + g(eta) = tau

nu_r = nu - nu_c is the velocity relative to the water; the current is constant and
irrotational in {W}, so nu_c = [R_WB^T v_c; 0] and nu_c_dot = [v_cB x w; 0]. Rigid-body terms
use the absolute twist, hydrodynamic terms the relative one. State: p_WB (3), q_WB (w, x, y, z),
nu (6). The derivative is written in plain floats: at this size it is several times faster
than numpy, and the offline loop spends most of its time here.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from relsvc.core.so3 import V3, V6, cross, quat_to_R, R_to_quat, skew

GRAVITY = 9.81


@dataclass(frozen=True)
class VehicleParams:
    """Wu (2018) BlueROV2 Heavy as transcribed (OsloMet BlueRov_m_script.m)."""
    m: float = 11.5                     # kg
    W: float = 112.8                    # weight [N]
    B: float = 114.8                    # buoyancy [N]: +2 N net
    r_g: tuple = (0.0, 0.0, 0.02)       # CG rel. CO [m]
    r_b: tuple = (0.0, 0.0, 0.0)        # CB rel. CO [m]
    inertia: tuple = (0.16, 0.16, 0.16)  # about CO [kg m^2]; the source's M diagonal 0.28 = 0.16 + 0.12
    added_mass: tuple = (5.5, 12.7, 14.57, 0.12, 0.12, 0.12)       # -X_udot ... -N_rdot
    lin_damping: tuple = (4.03, 6.22, 5.18, 0.07, 0.07, 0.07)      # -X_u ... -N_r
    quad_damping: tuple = (18.18, 21.66, 36.99, 1.55, 1.55, 1.55)  # -X_u|u| ...

    def M_RB(self) -> np.ndarray:
        M = np.zeros((6, 6))
        S = skew(self.r_g)
        M[:3, :3] = self.m * np.eye(3)
        M[:3, 3:] = -self.m * S
        M[3:, :3] = self.m * S
        M[3:, 3:] = np.diag(self.inertia)
        return M

    def M_A(self) -> np.ndarray:
        return np.diag(self.added_mass)

    def M(self) -> np.ndarray:
        return self.M_RB() + self.M_A()


def coriolis(M: np.ndarray, nu) -> np.ndarray:
    """C(nu) nu for a mass matrix M (Fossen's m2c, velocity-dependent form):
    a = M_sym nu, C nu = [w x a1; w x a2 + v x a1]."""
    Ms = 0.5 * (M + M.T)
    a = Ms @ nu
    v, w = nu[:3], nu[3:]
    return np.concatenate((cross(w, a[:3]), cross(w, a[3:]) + cross(v, a[:3])))


def restoring(p: VehicleParams, R_WB) -> np.ndarray:
    """g(eta) = -[f_g + f_b; r_g x f_g + r_b x f_b], forces in B."""
    down_B = R_WB.T @ np.array([0.0, 0.0, 1.0])
    f_g, f_b = p.W * down_B, -p.B * down_B
    return -np.concatenate((f_g + f_b, cross(p.r_g, f_g) + cross(p.r_b, f_b)))


def damping(p: VehicleParams, nu_r) -> np.ndarray:
    """D(nu_r) nu_r with D = diag(lin + quad |nu_r|)."""
    nu_r = np.asarray(nu_r, float)
    return (np.array(p.lin_damping) + np.array(p.quad_damping) * np.abs(nu_r)) * nu_r


def _f3(v) -> V3:
    return (float(v[0]), float(v[1]), float(v[2]))


def _f6(v) -> V6:
    return (float(v[0]), float(v[1]), float(v[2]), float(v[3]), float(v[4]), float(v[5]))


def _dot6(row: V6, r0: float, r1: float, r2: float, r3: float, r4: float, r5: float) -> float:
    return row[0] * r0 + row[1] * r1 + row[2] * r2 + row[3] * r3 + row[4] * r4 + row[5] * r5


def _solver_rows(Minv: np.ndarray) -> list:
    """M^-1 as six rows of six floats, with the inversion's round-off (|x| <= 1e-15, where M
    has structural zeros: with r_g on the z axis only surge-pitch and sway-roll couple) set to
    exactly zero. Typed rows are what mypyc turns into native multiplies; a zero adds nothing."""
    return [_f6([float(Minv[i, j]) if abs(Minv[i, j]) > 1e-15 else 0.0 for j in range(6)]) for i in range(6)]


@dataclass
class Plant:
    """The vehicle's true state and its integrator. Mutable: the simulator owns it."""
    params: VehicleParams = field(default_factory=VehicleParams)
    current_W: tuple = (0.0, 0.0, 0.0)      # water velocity in W [m/s] (read at construction)
    dt_max: float = 0.0025                  # RK4 step bound [s]
    x: list = field(default_factory=lambda: [0.0] * 3 + [1.0, 0.0, 0.0, 0.0] + [0.0] * 6)

    def __post_init__(self) -> None:
        # typed copies of the parameters: mypyc computes with native floats on fixed tuples
        p = self.params
        self._Minv: list[V6] = _solver_rows(np.linalg.inv(p.M()))
        self._mWB: V3 = (float(p.m), float(p.W), float(p.B))
        self._rg: V3 = _f3(p.r_g)
        self._rb: V3 = _f3(p.r_b)
        self._inertia: V3 = _f3(p.inertia)
        self._ma: V6 = _f6(p.added_mass)
        self._dl: V6 = _f6(p.lin_damping)
        self._dq: V6 = _f6(p.quad_damping)
        self._cW: V3 = _f3(self.current_W)

    # -- state access -----------------------------------------------------------------------
    def set_state(self, p_WB, R_WB, nu):
        self.x = [float(v) for v in p_WB] + [float(v) for v in R_to_quat(R_WB)] + [float(v) for v in nu]

    @property
    def p_WB(self) -> np.ndarray:
        return np.array(self.x[0:3])

    @property
    def q_WB(self) -> np.ndarray:
        return np.array(self.x[3:7])

    @property
    def R_WB(self) -> np.ndarray:
        return quat_to_R(self.x[3:7])

    @property
    def nu(self) -> np.ndarray:
        return np.array(self.x[7:13])

    # -- dynamics ---------------------------------------------------------------------------
    def deriv(self, x: list[float], tau: list[float]) -> list[float]:
        m, Wt, Bt = self._mWB
        rg, rb, I, ma, dl, dq = self._rg, self._rb, self._inertia, self._ma, self._dl, self._dq
        qw: float = x[3]
        qx: float = x[4]
        qy: float = x[5]
        qz: float = x[6]
        u: float = x[7]
        v: float = x[8]
        w: float = x[9]
        p: float = x[10]
        q: float = x[11]
        r: float = x[12]
        n = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        qw, qx, qy, qz = qw * n, qx * n, qy * n, qz * n
        R00 = 1 - 2 * (qy * qy + qz * qz); R01 = 2 * (qx * qy - qw * qz); R02 = 2 * (qx * qz + qw * qy)
        R10 = 2 * (qx * qy + qw * qz); R11 = 1 - 2 * (qx * qx + qz * qz); R12 = 2 * (qy * qz - qw * qx)
        R20 = 2 * (qx * qz - qw * qy); R21 = 2 * (qy * qz + qw * qx); R22 = 1 - 2 * (qx * qx + qy * qy)
        dp = (R00 * u + R01 * v + R02 * w, R10 * u + R11 * v + R12 * w, R20 * u + R21 * v + R22 * w)
        dq_ = (0.5 * (-qx * p - qy * q - qz * r), 0.5 * (qw * p + qy * r - qz * q),
               0.5 * (qw * q + qz * p - qx * r), 0.5 * (qw * r + qx * q - qy * p))
        cxW, cyW, czW = self._cW
        # current in B and its body-frame derivative v_cB x w
        cu = R00 * cxW + R10 * cyW + R20 * czW
        cv = R01 * cxW + R11 * cyW + R21 * czW
        cw = R02 * cxW + R12 * cyW + R22 * czW
        dcu, dcv, dcw = cv * r - cw * q, cw * p - cu * r, cu * q - cv * p
        ur, vr, wr = u - cu, v - cv, w - cw
        # rigid body: a1 = m (v + w x r_g), a2 = m r_g x v + I w
        gx, gy, gz = rg
        a1x = m * (u + q * gz - r * gy); a1y = m * (v + r * gx - p * gz); a1z = m * (w + p * gy - q * gx)
        a2x = m * (gy * w - gz * v) + I[0] * p
        a2y = m * (gz * u - gx * w) + I[1] * q
        a2z = m * (gx * v - gy * u) + I[2] * r
        f0 = q * a1z - r * a1y; f1 = r * a1x - p * a1z; f2 = p * a1y - q * a1x
        f3 = q * a2z - r * a2y + v * a1z - w * a1y
        f4 = r * a2x - p * a2z + w * a1x - u * a1z
        f5 = p * a2y - q * a2x + u * a1y - v * a1x
        # added mass at nu_r (diagonal M_A): same structure
        b1x, b1y, b1z = ma[0] * ur, ma[1] * vr, ma[2] * wr
        b2x, b2y, b2z = ma[3] * p, ma[4] * q, ma[5] * r
        f0 += q * b1z - r * b1y; f1 += r * b1x - p * b1z; f2 += p * b1y - q * b1x
        f3 += q * b2z - r * b2y + vr * b1z - wr * b1y
        f4 += r * b2x - p * b2z + wr * b1x - ur * b1z
        f5 += p * b2y - q * b2x + ur * b1y - vr * b1x
        # damping
        f0 += (dl[0] + dq[0] * abs(ur)) * ur
        f1 += (dl[1] + dq[1] * abs(vr)) * vr
        f2 += (dl[2] + dq[2] * abs(wr)) * wr
        f3 += (dl[3] + dq[3] * abs(p)) * p
        f4 += (dl[4] + dq[4] * abs(q)) * q
        f5 += (dl[5] + dq[5] * abs(r)) * r
        # restoring: down_B = third row of R; g = -[(W - B) d; (W r_g - B r_b) x d]
        dx, dy, dz = R20, R21, R22
        net = Wt - Bt
        f0 -= net * dx; f1 -= net * dy; f2 -= net * dz
        hx = Wt * gx - Bt * rb[0]; hy = Wt * gy - Bt * rb[1]; hz = Wt * gz - Bt * rb[2]
        f3 -= hy * dz - hz * dy; f4 -= hz * dx - hx * dz; f5 -= hx * dy - hy * dx
        r0 = tau[0] - f0 + ma[0] * dcu
        r1 = tau[1] - f1 + ma[1] * dcv
        r2 = tau[2] - f2 + ma[2] * dcw
        r3 = tau[3] - f3
        r4 = tau[4] - f4
        r5 = tau[5] - f5
        out = [dp[0], dp[1], dp[2], dq_[0], dq_[1], dq_[2], dq_[3]]
        for row in self._Minv:
            out.append(_dot6(row, r0, r1, r2, r3, r4, r5))
        return out

    def advance(self, tau, duration: float) -> None:
        """Hold tau (in B) for `duration` seconds (zero-order hold), RK4 steps <= dt_max."""
        n = max(1, math.ceil(duration / self.dt_max - 1e-9))
        h = duration / n
        tau_f: list[float] = [float(t) for t in tau]
        x: list[float] = [float(v) for v in self.x]
        for _ in range(n):
            k1 = self.deriv(x, tau_f)
            k2 = self.deriv([a + 0.5 * h * b for a, b in zip(x, k1)], tau_f)
            k3 = self.deriv([a + 0.5 * h * b for a, b in zip(x, k2)], tau_f)
            k4 = self.deriv([a + h * b for a, b in zip(x, k3)], tau_f)
            x = [a + h / 6.0 * (b1 + 2.0 * b2 + 2.0 * b3 + b4) for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4)]
            nq = 1.0 / math.sqrt(x[3] ** 2 + x[4] ** 2 + x[5] ** 2 + x[6] ** 2)
            x[3] *= nq; x[4] *= nq; x[5] *= nq; x[6] *= nq
        self.x = x

    def accel(self, tau) -> np.ndarray:
        """nu_dot at the current state under tau."""
        return np.array(self.deriv([float(v) for v in self.x], [float(t) for t in tau])[7:13])

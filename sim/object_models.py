"""Object models the daemon cannot select, for offline comparison (tools/table1.py --estimator
kf | poly | raw and their tests): interpreted, outside the compiled core. Each is a
relsvc.core.estimator.ObjectModel in EstimatorParams(object_model=...); the wave model that
flies is the core's (relsvc/core/wave_model.py). docs/estimator.md has their measurements,
and those of the constant-jerk filter ("kf4") that was dropped.

- KF: constant-acceleration Kalman filter per axis (continuous white jerk), the attitude with
  the same model on a left SO(3) error state R = exp(dtheta) R_hat, w and dw in W.
- POLY: least squares, order 2, over a sliding window (1 s), rotation vectors about the newest
  sample.
- RAW: the newest pose, finite differences, no latency compensation (the issue's raw mode;
  with raw_estimator()'s raw vehicle model the loop goes unstable).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple, Optional, Tuple

import numpy as np

from relsvc.core.estimator import EstimatorParams, ObjectModel
from relsvc.core.estimator_params import DEG, Z3, Pred
from relsvc.core.so3 import M9, V3, exp9, log9, mm, mmt, ortho9

S6 = Tuple[float, float, float, float, float, float]           # symmetric 3x3, 6 distinct
PoseSample = Tuple[float, V3, M9]             # (t, p_W, R_WC)


@dataclass(frozen=True)
class KfParams:
    jerk_m_s3: float = 0.1              # white-jerk intensity [m/s^3/sqrt(Hz)]
    ang_jerk_rad_s3: float = 0.07
    coast_accel_after_s: float = 0.15   # beyond this without a pose the acceleration decays
    coast_accel_tau_s: float = 0.3

    def __post_init__(self) -> None:
        for k in ("jerk_m_s3", "ang_jerk_rad_s3", "coast_accel_after_s", "coast_accel_tau_s"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0.0):
                raise ValueError(f"kf.{k} must be a finite number > 0, got {v!r}")


@dataclass(frozen=True)
class PolyParams:
    window_s: float = 1.0
    order: int = 2

    def __post_init__(self) -> None:
        if not (isinstance(self.window_s, (int, float)) and math.isfinite(self.window_s) and self.window_s > 0.0):
            raise ValueError(f"poly.window_s must be a finite number > 0, got {self.window_s!r}")
        if self.order not in (1, 2):
            raise ValueError(f"poly.order must be 1 or 2, got {self.order!r}")


class ObjectKF(NamedTuple):
    t: float                 # time of the state = newest accepted measurement
    p: V3
    v: V3
    a: V3
    Pp: S6                   # shared per-axis 3x3 covariance (00, 01, 02, 11, 12, 22)
    R: M9                    # R_WC
    w: V3                    # in W
    dw: V3
    PR: S6


class ObjectPoly(NamedTuple):
    t: float                 # newest sample time (the fit's origin)
    buf: Tuple[PoseSample, ...]   # ((t, p, R), ...) within the window
    c: Tuple[V3, V3, V3]     # (p0, v, a) at t, 3-tuples
    Rref: M9
    cr: Tuple[V3, V3, V3]    # (phi0, w, dw)
    sig: M9                  # (x^T (X^T X)^-1 x evaluated needs the inverse) -> the 3x3 inverse, 9


class ObjectRaw(NamedTuple):
    t: float
    buf: Tuple[PoseSample, ...]   # last three ((t, p_W, R_WC))
    p: V3
    v: V3
    a: V3
    R: M9
    w: V3
    dw: V3


def _ca_Q(q: float, dt: float) -> S6:
    """Continuous white-jerk process noise of the constant-acceleration model over dt."""
    d2 = dt * dt
    d3 = d2 * dt
    return (q * d3 * d2 / 20.0, q * d2 * d2 / 8.0, q * d3 / 6.0, q * d3 / 3.0, q * d2 / 2.0, q * dt)


def _ca_predict_P(P: S6, dt: float, dt_q: float, q: float) -> S6:
    p00, p01, p02, p11, p12, p22 = P
    h = 0.5 * dt * dt
    # F = [[1, dt, h], [0, 1, dt], [0, 0, 1]]; F P F^T
    a00 = p00 + 2 * dt * p01 + 2 * h * p02 + dt * dt * p11 + 2 * dt * h * p12 + h * h * p22
    a01 = p01 + dt * p11 + h * p12 + dt * (p02 + dt * p12 + h * p22)
    a02 = p02 + dt * p12 + h * p22
    a11 = p11 + 2 * dt * p12 + dt * dt * p22
    a12 = p12 + dt * p22
    Q = _ca_Q(q, dt_q)
    return (a00 + Q[0], a01 + Q[1], a02 + Q[2], a11 + Q[3], a12 + Q[4], p22 + Q[5])


def _ca_var0(P: S6, dt: float, dt_q: float, q: float) -> float:
    """The (0, 0) element of _ca_predict_P: the predicted variance of the value itself."""
    p00, p01, p02, p11, p12, p22 = P
    h = 0.5 * dt * dt
    d5 = dt_q ** 5
    return (p00 + 2 * dt * p01 + 2 * h * p02 + dt * dt * p11 + 2 * dt * h * p12 + h * h * p22
            + q * d5 / 20.0)


def _ca_gain(P: S6, r: float) -> tuple[V3, S6]:
    S = P[0] + r
    k = (P[0] / S, P[1] / S, P[2] / S)
    p00, p01, p02, p11, p12, p22 = P
    Pn = (p00 - k[0] * p00, p01 - k[0] * p01, p02 - k[0] * p02,
          p11 - k[1] * p01, p12 - k[1] * p02, p22 - k[2] * p02)
    return k, Pn


def _kf_new(t: float, p: V3, R: M9, prm: EstimatorParams) -> ObjectKF:
    rp = prm.pose_position_noise_m ** 2
    ra = (prm.pose_angle_noise_deg * DEG) ** 2
    # unknown motion at the first sample: 0.5 m/s, 0.3 m/s^2, 0.3 rad/s, 0.3 rad/s^2 (1 sigma)
    return ObjectKF(t, p, Z3, Z3, (rp, 0.0, 0.0, 0.25, 0.0, 0.09), R, Z3, Z3,
                    (ra, 0.0, 0.0, 0.09, 0.0, 0.09))


def _coast(dt: float, kp: KfParams) -> V3:
    """Gains (g0, g1, g2) of the acceleration in the predicted (a, v, p) over dt. Constant
    acceleration for up to coast_accel_after_s (the normal sample spacing), then the
    acceleration decays with coast_accel_tau_s (the mean of a Singer model): a noisy
    acceleration estimate extrapolated quadratically through a 1 s gap put the angle off by
    ~0.02 rad, i.e. 7 cm at the petal's 3.5 m, in the first runs."""
    T0 = kp.coast_accel_after_s
    if dt <= T0:
        return 1.0, dt, 0.5 * dt * dt
    tau = kp.coast_accel_tau_s
    s_ = dt - T0
    e = math.exp(-s_ / tau)
    return e, T0 + tau * (1.0 - e), 0.5 * T0 * T0 + T0 * s_ + tau * s_ - tau * tau * (1.0 - e)


def _kf_update(o: ObjectKF, t: float, p_m: V3, R_m: M9, prm: EstimatorParams, kp: KfParams) -> ObjectKF:
    dt_q = min(t - o.t, 60.0)
    dt = min(dt_q, prm.max_coast_s)
    g0, g1, h = _coast(dt, kp)
    qp, qr = kp.jerk_m_s3 ** 2, kp.ang_jerk_rad_s3 ** 2
    # position (per axis, unrolled: this runs at the pose rate inside the tick)
    op, ov, oa = o.p, o.v, o.a
    (k0, k1, k2), Pp = _ca_gain(_ca_predict_P(o.Pp, dt, dt_q, qp), prm.pose_position_noise_m ** 2)
    e0 = p_m[0] - (op[0] + ov[0] * dt + oa[0] * h)
    e1 = p_m[1] - (op[1] + ov[1] * dt + oa[1] * h)
    e2 = p_m[2] - (op[2] + ov[2] * dt + oa[2] * h)
    p = (op[0] + ov[0] * dt + oa[0] * h + k0 * e0, op[1] + ov[1] * dt + oa[1] * h + k0 * e1,
         op[2] + ov[2] * dt + oa[2] * h + k0 * e2)
    v = (ov[0] + oa[0] * g1 + k1 * e0, ov[1] + oa[1] * g1 + k1 * e1, ov[2] + oa[2] * g1 + k1 * e2)
    a = (oa[0] * g0 + k2 * e0, oa[1] * g0 + k2 * e1, oa[2] * g0 + k2 * e2)
    # attitude, left error R = exp(d) R_hat (eq. 5's wC_W lives in W too)
    ow, odw = o.w, o.dw
    R = mm(exp9(ow[0] * dt + odw[0] * h, ow[1] * dt + odw[1] * h, ow[2] * dt + odw[2] * h), o.R)
    (k0, k1, k2), PR = _ca_gain(_ca_predict_P(o.PR, dt, dt_q, qr), (prm.pose_angle_noise_deg * DEG) ** 2)
    d0, d1, d2 = log9(mmt(R_m, R))
    R = ortho9(mm(exp9(k0 * d0, k0 * d1, k0 * d2), R))
    w = (ow[0] + odw[0] * g1 + k1 * d0, ow[1] + odw[1] * g1 + k1 * d1, ow[2] + odw[2] * g1 + k1 * d2)
    dw = (odw[0] * g0 + k2 * d0, odw[1] * g0 + k2 * d1, odw[2] * g0 + k2 * d2)
    return ObjectKF(t, p, v, a, Pp, R, w, dw, PR)


def _kf_predict(o: ObjectKF, t: float, prm: EstimatorParams, kp: KfParams) -> Pred:
    dt_q = max(0.0, t - o.t)
    dt = min(dt_q, prm.max_coast_s)
    g0, g1, h = _coast(dt, kp)
    op, ov, oa, ow, odw = o.p, o.v, o.a, o.w, o.dw
    p = (op[0] + ov[0] * dt + oa[0] * h, op[1] + ov[1] * dt + oa[1] * h, op[2] + ov[2] * dt + oa[2] * h)
    v = (ov[0] + oa[0] * g1, ov[1] + oa[1] * g1, ov[2] + oa[2] * g1)
    R = mm(exp9(ow[0] * dt + odw[0] * h, ow[1] * dt + odw[1] * h, ow[2] * dt + odw[2] * h), o.R)
    w = (ow[0] + odw[0] * g1, ow[1] + odw[1] * g1, ow[2] + odw[2] * g1)
    sp = _ca_var0(o.Pp, dt, dt_q, kp.jerk_m_s3 ** 2)
    sr = _ca_var0(o.PR, dt, dt_q, kp.ang_jerk_rad_s3 ** 2)
    if g0 != 1.0:
        oa = (oa[0] * g0, oa[1] * g0, oa[2] * g0)
        odw = (odw[0] * g0, odw[1] * g0, odw[2] * g0)
    return p, v, oa, R, w, odw, math.sqrt(sp), math.sqrt(sr)


def _poly_fit(buf: tuple[PoseSample, ...], pp: PolyParams) -> tuple[tuple[V3, V3, V3], tuple[V3, V3, V3], M9]:
    """Least squares over the window: p(tau) = c0 + c1 tau + c2 tau^2 / 2, tau = t_i - t_newest;
    the orientation as rotation vectors phi_i = log(R_i R_newest^T), fitted the same way."""
    t_n, _, R_n = buf[-1]
    n = len(buf)
    order = min(pp.order, n - 1)
    m = order + 1
    X = np.empty((n, m))
    Y = np.empty((n, 6))
    for i, (ti, pi, Ri) in enumerate(buf):
        tau = ti - t_n
        X[i, 0] = 1.0
        if m > 1:
            X[i, 1] = tau
        if m > 2:
            X[i, 2] = 0.5 * tau * tau
        Y[i, :3] = pi
        Y[i, 3:] = log9(mmt(Ri, R_n))
    XtX_inv = np.linalg.inv(X.T @ X)
    C = XtX_inv @ (X.T @ Y)
    Cf = np.zeros((3, 6))
    Cf[:m] = C
    Xi = np.zeros((3, 3))
    Xi[:m, :m] = XtX_inv
    c = Cf.tolist()                     # the same floats as float(x) of each entry
    c0, c1, c2 = c[0], c[1], c[2]
    s0, s1, s2, s3, s4, s5, s6, s7, s8 = Xi.reshape(-1).tolist()
    return (((c0[0], c0[1], c0[2]), (c1[0], c1[1], c1[2]), (c2[0], c2[1], c2[2])),
            ((c0[3], c0[4], c0[5]), (c1[3], c1[4], c1[5]), (c2[3], c2[4], c2[5])),
            (s0, s1, s2, s3, s4, s5, s6, s7, s8))


def _poly_update(o: ObjectPoly | None, t: float, p_m: V3, R_m: M9, pp: PolyParams) -> ObjectPoly:
    buf = ((o.buf if o is not None else ()) + ((t, p_m, R_m),))
    buf = tuple([b for b in buf if b[0] >= t - pp.window_s])
    c, cr, sig = _poly_fit(buf, pp)
    return ObjectPoly(t, buf, c, R_m, cr, sig)


def _poly_predict(o: ObjectPoly, t: float, prm: EstimatorParams) -> Pred:
    dt = min(max(0.0, t - o.t), prm.max_coast_s)
    h = 0.5 * dt * dt
    c0, c1, c2 = o.c
    p = (c0[0] + c1[0] * dt + c2[0] * h, c0[1] + c1[1] * dt + c2[1] * h, c0[2] + c1[2] * dt + c2[2] * h)
    v = (c1[0] + c2[0] * dt, c1[1] + c2[1] * dt, c1[2] + c2[2] * dt)
    r0, r1, r2 = o.cr
    R = mm(exp9(r0[0] + r1[0] * dt + r2[0] * h, r0[1] + r1[1] * dt + r2[1] * h, r0[2] + r1[2] * dt + r2[2] * h),
           o.Rref)
    w = (r1[0] + r2[0] * dt, r1[1] + r2[1] * dt, r1[2] + r2[2] * dt)
    x0, x1, x2 = 1.0, dt, h
    S = o.sig
    # sum(x[i] S[3 i + j] x[j]) over i, then j: the same left fold from 0
    var = (0.0 + x0 * S[0] * x0 + x0 * S[1] * x1 + x0 * S[2] * x2 + x1 * S[3] * x0 + x1 * S[4] * x1
           + x1 * S[5] * x2 + x2 * S[6] * x0 + x2 * S[7] * x1 + x2 * S[8] * x2)
    sp = prm.pose_position_noise_m * math.sqrt(max(var, 0.0))
    sr = prm.pose_angle_noise_deg * DEG * math.sqrt(max(var, 0.0))
    return p, v, c2, R, w, r2, sp, sr


def _raw_update(o: ObjectRaw | None, t: float, p_m: V3, R_m: M9) -> ObjectRaw:
    buf = ((o.buf if o is not None else ()) + ((t, p_m, R_m),))[-3:]
    v = a = w = dw = Z3
    if len(buf) >= 2:
        (t1, p1, R1), (t2, p2, R2) = buf[-2], buf[-1]
        v = ((p2[0] - p1[0]) / (t2 - t1), (p2[1] - p1[1]) / (t2 - t1), (p2[2] - p1[2]) / (t2 - t1))
        l0, l1, l2 = log9(mmt(R2, R1))
        w = (l0 / (t2 - t1), l1 / (t2 - t1), l2 / (t2 - t1))
        if len(buf) == 3:
            t0, p0, R0 = buf[0]
            v0 = ((p1[0] - p0[0]) / (t1 - t0), (p1[1] - p0[1]) / (t1 - t0), (p1[2] - p0[2]) / (t1 - t0))
            l0, l1, l2 = log9(mmt(R1, R0))
            w0 = (l0 / (t1 - t0), l1 / (t1 - t0), l2 / (t1 - t0))
            m = 0.5 * (t2 - t0)
            a = ((v[0] - v0[0]) / m, (v[1] - v0[1]) / m, (v[2] - v0[2]) / m)
            dw = ((w[0] - w0[0]) / m, (w[1] - w0[1]) / m, (w[2] - w0[2]) / m)
    return ObjectRaw(t, buf, p_m, v, a, R_m, w, dw)


def _raw_predict(o: ObjectRaw, t: float, prm: EstimatorParams) -> Pred:
    return o.p, o.v, o.a, o.R, o.w, o.dw, prm.pose_position_noise_m, prm.pose_angle_noise_deg * DEG


def kf(kp: KfParams = KfParams()) -> ObjectModel:
    """The constant-acceleration Kalman filter as an object model."""
    return ObjectModel(lambda t, p, R, prm: _kf_new(t, p, R, prm),
                       lambda o, t, p, R, prm: _kf_update(o, t, p, R, prm, kp),
                       lambda o, t, prm: _kf_predict(o, t, prm, kp), False)


def poly(pp: PolyParams = PolyParams()) -> ObjectModel:
    """The sliding-window polynomial fit as an object model."""
    return ObjectModel(lambda t, p, R, prm: _poly_update(None, t, p, R, pp),
                       lambda o, t, p, R, prm: _poly_update(o, t, p, R, pp),
                       lambda o, t, prm: _poly_predict(o, t, prm), False)


KF = kf()
POLY = poly()
RAW = ObjectModel(lambda t, p, R, prm: _raw_update(None, t, p, R),
                  lambda o, t, p, R, prm: _raw_update(o, t, p, R), _raw_predict, True)
BY_NAME = {"kf": KF, "poly": POLY, "raw": RAW}


def raw_estimator() -> EstimatorParams:
    """The issue's raw mode: the newest samples of the vehicle and the object, differenced."""
    return EstimatorParams(vehicle_model="raw", object_model=RAW)

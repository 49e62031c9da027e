"""The object model the daemon flies: the marine wave-frequency model of dynamic-positioning
wave filters, tracking the object from its poses (docs/estimator.md for the design, the
alternatives tried and the measurements).

Per axis (position in W or the odometry frame; attitude as the left error angle in W,
R = exp(dtheta) R_hat) the state is
    x = [value, drift rate b, wave rate u, wave acceleration u']
    value' = b + u,   b' = n_b (random walk),   u'' = -w0^2 u - 2 zeta w0 u' + n_u
i.e. a lightly damped second-order oscillator at the dominant wave frequency on top of a
slowly wandering drift. One 4 x 4 covariance per group (the three axes share model and
noise). The wave frequency of each group is found from the poses (_track); wave_period_s is
only its prior. The prediction runs from the newest pose's stamp to the control instant
(latency compensation) with its 1-sigma uncertainty (wave_predict).
"""
from __future__ import annotations

import math
from typing import Final, NamedTuple, Optional, Tuple

from .estimator_params import DEG, Z3, EstimatorParams, Pred, V4
from .so3 import M9, V3, exp9, log9, mm, mmt, ortho9

S10 = Tuple[float, float, float, float, float, float, float, float, float, float]   # 4x4, 10
F4 = Tuple[V4, V4, V4, V4]                    # the wave transition, rows
X4 = Tuple[V3, V3, V3, V3]                    # four 3-vectors (value and its rates)


class ObjectWave(NamedTuple):
    t: float
    X: X4                    # 4 3-tuples: p, v_drift, v_wave, a_wave
    P: S10                   # 4 x 4 symmetric: (00, 01, 02, 03, 11, 12, 13, 22, 23, 33)
    R: M9
    XR: X4                   # (0, w_drift, w_wave, dw_wave); the first is the error angle, reset to 0
    PR: S10
    w0: float                # wave frequency of the position group [rad/s]
    w0r: float               # and of the attitude group
    trp: Optional[WaveTrack]   # WaveTrack of the position, None when not adapting
    trr: Optional[WaveTrack]   # and of the attitude (rotation vector about the first sample)
    R0: M9                   # that reference


_GL5: Final[tuple[tuple[float, float], ...]] = ((0.0469100770306680, 0.1184634425280945), (0.2307653449471585, 0.2393143352496832),
        (0.5, 0.2844444444444444), (0.7692346550528415, 0.2393143352496832),
        (0.9530899229693320, 0.1184634425280945))     # Gauss-Legendre nodes, weights on [0, 1]


def wave_F(dt: float, w0: float, z: float) -> F4:
    """Closed-form transition over dt: the oscillator block Phi = exp(A2 dt), A2 = [[0, 1],
    [-w0^2, -2 z w0]] (underdamped), and the value's row [1, dt, i0, i1] with
    [i0, i1] = row 0 of A2^-1 (Phi - I) (the integral of u over dt)."""
    wd = w0 * math.sqrt(1.0 - z * z)
    e = math.exp(-z * w0 * dt)
    c, s = math.cos(wd * dt), math.sin(wd * dt) / wd
    f00, f01 = e * (c + z * w0 * s), e * s
    f10, f11 = -e * w0 * w0 * s, e * (c - z * w0 * s)
    k = 1.0 / (w0 * w0)
    i0 = k * (-2.0 * z * w0 * (f00 - 1.0) - f10)
    i1 = k * (-2.0 * z * w0 * f01 - (f11 - 1.0))
    return ((1.0, dt, i0, i1), (0.0, 1.0, 0.0, 0.0), (0.0, 0.0, f00, f01), (0.0, 0.0, f10, f11))


def _wave_Q1(h: float, w0: float, z: float, qu: float, qb: float) -> S10:
    """Process noise over h <= 0.5 s as the 10 distinct entries (00, 01, 02, 03, 11, 12, 13,
    22, 23, 33): the drift's random walk exactly, the oscillator's by 5-point Gauss-Legendre of
    int F(s) g g^T F(s)^T ds, g = e_3 (the column F(s) g = (i1, 0, f01, f11)), smooth over
    1 / w0 >= 0.5 s: within 1e-14 of the matrix exponential (Van Loan, scipy) for h = 0.07 and
    0.5 s when this was written; tests/core/test_estimator.py checks it against a fine quadrature."""
    wd = w0 * math.sqrt(1.0 - z * z)
    zw = z * w0
    k = 1.0 / (w0 * w0)
    q00 = q02 = q03 = q22 = q23 = q33 = 0.0
    for xi, wi in _GL5:
        t = h * xi
        e = math.exp(-zw * t)
        c, sn = math.cos(wd * t), math.sin(wd * t) / wd
        f01, f11 = e * sn, e * (c - zw * sn)
        g0 = k * (-2.0 * zw * f01 - (f11 - 1.0))
        w = qu * wi * h
        q00 += w * g0 * g0
        q02 += w * g0 * f01
        q03 += w * g0 * f11
        q22 += w * f01 * f01
        q23 += w * f01 * f11
        q33 += w * f11 * f11
    h2 = h * h
    return (q00 + qb * h2 * h / 3.0, qb * h2 / 2.0, q02, q03, qb * h, 0.0, 0.0, q22, q23, q33)


def fpf(F: F4, P: S10) -> S10:
    """F P F^T for the wave transition's structure, P and the result as 10 distinct entries."""
    (_, a1, a2, a3), _, (_, _, b2, b3), (_, _, c2, c3) = F
    p00, p01, p02, p03, p11, p12, p13, p22, p23, p33 = P
    r01 = p01 + a1 * p11 + a2 * p12 + a3 * p13       # rows of F P: (F P)[0][1..3] ...
    r02 = p02 + a1 * p12 + a2 * p22 + a3 * p23
    r03 = p03 + a1 * p13 + a2 * p23 + a3 * p33
    r00 = p00 + a1 * p01 + a2 * p02 + a3 * p03
    r22, r23 = b2 * p22 + b3 * p23, b2 * p23 + b3 * p33     # (F P)[2][2..3]
    r32, r33 = c2 * p22 + c3 * p23, c2 * p23 + c3 * p33     # (F P)[3][2..3]
    return (r00 + a1 * r01 + a2 * r02 + a3 * r03, r01, b2 * r02 + b3 * r03, c2 * r02 + c3 * r03,
            p11, b2 * p12 + b3 * p13, c2 * p12 + c3 * p13,
            b2 * r22 + b3 * r23, c2 * r22 + c3 * r23, c2 * r32 + c3 * r33)


def wave_Q(dt: float, w0: float, z: float, qu: float, qb: float) -> S10:
    """Process noise over any dt (10 distinct entries): chained in <= 0.5 s steps,
    Q(a + h) = F(h) Q(a) F(h)^T + Q(h)."""
    n = max(1, int(math.ceil(dt / 0.5)))
    h = dt / n
    Qh = _wave_Q1(h, w0, z, qu, qb)
    Q = Qh
    if n > 1:
        F = wave_F(h, w0, z)
        for _ in range(n - 1):
            Q = _add10(fpf(F, Q), Qh)
    return Q


def _add10(a: S10, b: S10) -> S10:
    """a + b entrywise (as map(operator.add, a, b))"""
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2], a[3] + b[3], a[4] + b[4], a[5] + b[5], a[6] + b[6],
            a[7] + b[7], a[8] + b[8], a[9] + b[9])


def _wave_q(rms: float, w0: float, z: float) -> float:
    """White-noise intensity on u' that keeps u at the given RMS: the stationary variance of
    the oscillator is q / (4 zeta w0^3), so q scales with the frequency cubed."""
    return 4.0 * z * w0 ** 3 * rms * rms


def _wave_X(X: X4, F: F4) -> X4:
    (a0, a1, a2, a3), _, (_, _, b2, b3), (_, _, c2, c3) = F
    x, b, u, du = X
    return ((x[0] + a1 * b[0] + a2 * u[0] + a3 * du[0], x[1] + a1 * b[1] + a2 * u[1] + a3 * du[1],
             x[2] + a1 * b[2] + a2 * u[2] + a3 * du[2]), b,
            (b2 * u[0] + b3 * du[0], b2 * u[1] + b3 * du[1], b2 * u[2] + b3 * du[2]),
            (c2 * u[0] + c3 * du[0], c2 * u[1] + c3 * du[1], c2 * u[2] + c3 * du[2]))


def wave_new(t: float, p: V3, R: M9, prm: EstimatorParams) -> ObjectWave:
    rp = prm.pose_position_noise_m ** 2
    ra = (prm.pose_angle_noise_deg * DEG) ** 2
    # unknown motion at the first sample, 1 sigma: drift 0.5 m/s (0.3 rad/s), wave 0.3 m/s
    # and 0.3 m/s^2 (rad/s, rad/s^2)
    P = (rp, 0.0, 0.0, 0.0, 0.25, 0.0, 0.0, 0.09, 0.0, 0.09)
    PR = (ra, 0.0, 0.0, 0.0, 0.09, 0.0, 0.0, 0.09, 0.0, 0.09)
    w0 = 2.0 * math.pi / prm.wave_period_s
    ad = prm.wave_adapt_tau_s > 0.0
    return ObjectWave(t, (p, Z3, Z3, Z3), P, R, (Z3, Z3, Z3, Z3), PR, w0, w0,
                      _track_new(p, prm) if ad else None, _track_new(Z3, prm) if ad else None, R)


def _wave_gain(P: S10, F: F4, dt_q: float, w0: float, z: float, qu: float, qb: float, r: float
               ) -> tuple[V4, S10]:
    Pp = fpf(F, P)
    if dt_q > 0.0:
        Pp = _add10(Pp, wave_Q(dt_q, w0, z, qu, qb))
    p00, p01, p02, p03, p11, p12, p13, p22, p23, p33 = Pp
    S = p00 + r
    k0, k1, k2, k3 = p00 / S, p01 / S, p02 / S, p03 / S
    return (k0, k1, k2, k3), (p00 - k0 * p00, p01 - k0 * p01, p02 - k0 * p02, p03 - k0 * p03,
                              p11 - k1 * p01, p12 - k1 * p02, p13 - k1 * p03,
                              p22 - k2 * p02, p23 - k2 * p03, p33 - k3 * p03)


class WaveTrack(NamedTuple):
    """The dominant wave period of one group (position or attitude), from the measurements
    alone (not from the oscillator it tunes, see _track)."""
    m: V3                    # slow mean of the measured value per axis
    r: V3                    # its rate (a drifting object moves)
    var: V3                  # mean square of the deviation per axis
    s: Tuple[int, int, int]  # Schmitt-trigger side per axis (+1 / -1 / 0 unknown)
    tc: V3                   # time of the last crossing per axis
    T: float                 # period estimate [s]


def _track_new(y: V3, prm: EstimatorParams) -> WaveTrack:
    return WaveTrack(y, Z3, Z3, (0, 0, 0), (-math.inf, -math.inf, -math.inf), prm.wave_period_s)


def _track(tr: WaveTrack, t: float, dt: float, y: V3, sigma: float, prm: EstimatorParams) -> WaveTrack:
    """Half-periods between hysteresis crossings of the measured value's deviation from a slow
    mean (critically damped second order, time constant wave_track_tau_s: it follows a drift
    without lag and passes a wave longer than 2 pi tau / 3). Decoupled from the oscillator it
    tunes on purpose: a frequency read off the oscillator's own states (E[u'^2] / E[u^2])
    followed the model's w0 rather than the data (w0 = 0.31 / 0.63 / 1.26 rad/s reported 0.51
    / 0.57 / 2.0 for a 0.63 rad/s wave) and, fed back, ran to the end of the range; a mean
    carried by the filter's drift rate let the drift soak up a mis-tuned wave and never saw it.
    The hysteresis is half the deviation's RMS, and at least 4 sigma of the sample noise, so
    noise makes no crossings."""
    tau = prm.wave_track_tau_s
    k1, k2 = 2.0 / tau, 1.0 / (tau * tau)
    a = min(1.0, dt / prm.wave_adapt_tau_s)
    lo, hi = prm.period_range
    m, r, var, s, tc, T = list(tr.m), list(tr.r), list(tr.var), list(tr.s), list(tr.tc), tr.T
    h3 = 4.0 * sigma
    for i in range(3):
        mi = m[i] + r[i] * dt
        e = y[i] - mi
        m[i] = mi + k1 * dt * e
        r[i] += k2 * dt * e
        var[i] += a * (e * e - var[i])
        h = 0.5 * math.sqrt(var[i])
        if h < h3:
            h = h3
        side = 1 if e > h else (-1 if e < -h else 0)
        if side != 0 and side != s[i]:
            if s[i] != 0:
                half = t - tc[i]
                if 0.5 * lo <= half <= 0.5 * hi:
                    T += min(1.0, 2.0 * half / prm.wave_adapt_tau_s) * (2.0 * half - T)
            s[i], tc[i] = side, t
    return WaveTrack((m[0], m[1], m[2]), (r[0], r[1], r[2]), (var[0], var[1], var[2]), (s[0], s[1], s[2]),
                     (tc[0], tc[1], tc[2]), T)


def _axpy(x: V3, k: float, e: V3) -> V3:
    """x + k e for 3-vectors"""
    return (x[0] + k * e[0], x[1] + k * e[1], x[2] + k * e[2])


def wave_update(o: ObjectWave, t: float, p_m: V3, R_m: M9, prm: EstimatorParams) -> ObjectWave:
    dt_q = min(t - o.t, 60.0)
    dt = min(dt_q, prm.max_coast_s)
    z = prm.wave_damping
    F = wave_F(dt, o.w0, z)
    X = _wave_X(o.X, F)
    K, P = _wave_gain(o.P, F, dt_q, o.w0, z, _wave_q(prm.wave_rate_m_s, o.w0, z), prm.drift_acc_m_s2 ** 2,
                      prm.pose_position_noise_m ** 2)
    e = (p_m[0] - X[0][0], p_m[1] - X[0][1], p_m[2] - X[0][2])
    X = (_axpy(X[0], K[0], e), _axpy(X[1], K[1], e), _axpy(X[2], K[2], e), _axpy(X[3], K[3], e))
    F = wave_F(dt, o.w0r, z)
    XR = _wave_X(o.XR, F)
    R = mm(exp9(XR[0][0], XR[0][1], XR[0][2]), o.R)
    K, PR = _wave_gain(o.PR, F, dt_q, o.w0r, z, _wave_q(prm.wave_ang_rate_rad_s, o.w0r, z), prm.drift_ang_rad_s2 ** 2,
                       (prm.pose_angle_noise_deg * DEG) ** 2)
    d = log9(mmt(R_m, R))
    R = ortho9(mm(exp9(K[0] * d[0], K[0] * d[1], K[0] * d[2]), R))
    XR = (Z3, _axpy(XR[1], K[1], d), _axpy(XR[2], K[2], d), _axpy(XR[3], K[3], d))
    trp, trr, w0, w0r = o.trp, o.trr, o.w0, o.w0r
    if trp is not None and trr is not None and dt > 0.0:
        trp = _track(trp, t, dt, p_m, prm.pose_position_noise_m, prm)
        trr = _track(trr, t, dt, log9(mmt(R_m, o.R0)), prm.pose_angle_noise_deg * DEG, prm)
        w0, w0r = 2.0 * math.pi / trp.T, 2.0 * math.pi / trr.T
    return ObjectWave(t, X, P, R, XR, PR, w0, w0r, trp, trr, o.R0)


def _wave_var0(P: S10, F: F4, dt_q: float, w0: float, z: float, qu: float, qb: float) -> float:
    """The predicted variance of the value itself (the (0, 0) entry of F P F^T + Q)."""
    a, b, c, d = F[0]
    p00, p01, p02, p03, p11, p12, p13, p22, p23, p33 = P
    v = (a * a * p00 + b * b * p11 + c * c * p22 + d * d * p33
         + 2.0 * (a * b * p01 + a * c * p02 + a * d * p03 + b * c * p12 + b * d * p13 + c * d * p23))
    if not dt_q > 0.0:
        return v
    if w0 * dt_q < 0.3:
        # the control instant is 50-120 ms past the newest pose: the leading terms (the
        # oscillator's column is ~ s^2 / 2 for w0 s << 1) are within 1 % there and save the
        # quadrature on every tick
        return v + qu * dt_q ** 5 / 20.0 + qb * dt_q ** 3 / 3.0
    return v + wave_Q(dt_q, w0, z, qu, qb)[0]


def wave_predict(o: ObjectWave, t: float, prm: EstimatorParams) -> Pred:
    dt_q = max(0.0, t - o.t)
    dt = min(dt_q, prm.max_coast_s)
    z = prm.wave_damping
    F = wave_F(dt, o.w0, z)
    Fr = wave_F(dt, o.w0r, z)
    p, vb, vu, au = _wave_X(o.X, F)
    th, wb, wu, dwu = _wave_X(o.XR, Fr)
    R = mm(exp9(th[0], th[1], th[2]), o.R)
    v = (vb[0] + vu[0], vb[1] + vu[1], vb[2] + vu[2])
    w = (wb[0] + wu[0], wb[1] + wu[1], wb[2] + wu[2])
    sp = _wave_var0(o.P, F, dt_q, o.w0, z, _wave_q(prm.wave_rate_m_s, o.w0, z), prm.drift_acc_m_s2 ** 2)
    sr = _wave_var0(o.PR, Fr, dt_q, o.w0r, z, _wave_q(prm.wave_ang_rate_rad_s, o.w0r, z), prm.drift_ang_rad_s2 ** 2)
    return p, v, au, R, w, dwu, math.sqrt(max(sp, 0.0)), math.sqrt(max(sr, 0.0))

"""The vehicle filter: the body twist nu, the acceleration nu_dot the time-delay estimate needs
(eq. 1-4, 12, 25), the attitude R_WB and the position, from ArduSub's telemetry and the
wrench that really acted (docs/estimator.md for the design and its measurements).

Each axis of nu runs a two-state Kalman filter on the law's own model M_e nu_dot = tau(t-L) - H,
H a random walk: the twist is predicted every tick with the applied wrench (vehicle_predict)
and corrected by the telemetry against the estimate at the sample's own stamp (hist_at, from
the tick history), the correction carried into that history (_carry_back). The attitude is a
complementary filter on SO(3) with a Mahony integral on the rate bias (attitude_update); the
position the body velocity integrated in W (the odometry p_odo) plus an offset that follows
LOCAL_POSITION_NED (position_update). A sample farther from the prediction than the vehicle
can move is a jump of the autopilot's estimate, taken at once (jump_* parameters).
"""
from __future__ import annotations

import math
from typing import NamedTuple, Tuple

from .estimator_params import DEG, I9, Z3, Z6, EstimatorParams
from .so3 import M9, V3, V6, exp9, log9, mm, mmt, mtv, mv, ortho9

P3 = Tuple[float, float, float]              # a vehicle axis's covariance (P_nn, P_nH, P_HH)
P6x3 = Tuple[P3, P3, P3, P3, P3, P3]
HistEntry = Tuple[float, V3, M9, V6]          # (t, p_odo, R_WB, nu)
Hist = Tuple[HistEntry, ...]
Corr = Tuple[int, float, float]               # (axis, dnu, dH)


class VehicleFilter(NamedTuple):
    t: float                 # time of the state (last tick)
    nu: V6                   # body twist estimate, 6
    H: V6                    # eq. (12) lumped term per axis, 6 [N, N m]
    P: P6x3                  # per-axis covariance (P_nn, P_nH, P_HH), 6 triples
    R: M9                    # R_WB, 9
    bg: V3                   # rate bias estimate, 3 [rad/s]
    p_odo: V3                # integral of R v: the frame the object is tracked in (body mode)
    off: V3                  # LOCAL_POSITION_NED - p_odo, followed slowly
    t_att: float             # newest accepted attitude stamp
    t_pos: float
    have_att: bool
    have_vel: bool
    nu_dot: V6               # model acceleration over the last period, 6


def _p_predict(p: P3, dt: float, M: float, q: float) -> P3:
    """One axis's covariance over dt (g = dt / M_e)."""
    pnn, pnh, phh = p
    g = dt / M
    return (pnn - 2.0 * g * pnh + g * g * phh, pnh - g * phh, phh + q * dt)


def vehicle_predict(vf: VehicleFilter, t: float, tau: V6, Mbar: V6, qH: V6) -> VehicleFilter:
    dt = t - vf.t
    if not dt > 0.0:
        return vf
    dt = min(dt, 0.5)   # a stalled loop must not integrate a stale wrench for long
    nu, H, P = vf.nu, vf.H, vf.P
    acc = ((tau[0] - H[0]) / Mbar[0], (tau[1] - H[1]) / Mbar[1], (tau[2] - H[2]) / Mbar[2],
           (tau[3] - H[3]) / Mbar[3], (tau[4] - H[4]) / Mbar[4], (tau[5] - H[5]) / Mbar[5])
    nu_n = (nu[0] + acc[0] * dt, nu[1] + acc[1] * dt, nu[2] + acc[2] * dt,
            nu[3] + acc[3] * dt, nu[4] + acc[4] * dt, nu[5] + acc[5] * dt)
    Pn = (_p_predict(P[0], dt, Mbar[0], qH[0]), _p_predict(P[1], dt, Mbar[1], qH[1]),
          _p_predict(P[2], dt, Mbar[2], qH[2]), _p_predict(P[3], dt, Mbar[3], qH[3]),
          _p_predict(P[4], dt, Mbar[4], qH[4]), _p_predict(P[5], dt, Mbar[5], qH[5]))
    R = vf.R
    # p_odo: integral of R v over the period (midpoint velocity, start attitude)
    vm = (0.5 * (nu[0] + nu_n[0]), 0.5 * (nu[1] + nu_n[1]), 0.5 * (nu[2] + nu_n[2]))
    dp = mv(R, vm)
    po = vf.p_odo
    R = mm(R, exp9(0.5 * (nu[3] + nu_n[3]) * dt, 0.5 * (nu[4] + nu_n[4]) * dt, 0.5 * (nu[5] + nu_n[5]) * dt))
    return VehicleFilter(t, nu_n, H, Pn, R, vf.bg,
                         (po[0] + dp[0] * dt, po[1] + dp[1] * dt, po[2] + dp[2] * dt), vf.off,
                         vf.t_att, vf.t_pos, vf.have_att, vf.have_vel, acc)


def hist_at(hist: Hist, t: float, now: HistEntry) -> tuple[V3, M9, V6]:
    """(p_odo, R_WB, nu) at t from the tick history plus `now` = (t, p, R, nu), linear between
    ticks (R: the nearer tick; ticks are 10 ms apart, the vehicle turns < 0.01 rad in that);
    clamped to the ends."""
    if t >= now[0] or not hist:
        return now[1], now[2], now[3]
    b = now
    for k in range(len(hist) - 1, -1, -1):      # newest first; b: the entry after a
        a = hist[k]
        if t >= a[0]:
            t0, t1 = a[0], b[0]
            if t == t0:                 # a sample on a tick (the usual case offline)
                return a[1], a[2], a[3]
            s = (t - t0) / (t1 - t0) if t1 > t0 else 1.0
            p = (a[1][0] + s * (b[1][0] - a[1][0]), a[1][1] + s * (b[1][1] - a[1][1]),
                 a[1][2] + s * (b[1][2] - a[1][2]))
            na, nb = a[3], b[3]
            nu = (na[0] + s * (nb[0] - na[0]), na[1] + s * (nb[1] - na[1]), na[2] + s * (nb[2] - na[2]),
                  na[3] + s * (nb[3] - na[3]), na[4] + s * (nb[4] - na[4]), na[5] + s * (nb[5] - na[5]))
            return p, (b[2] if s >= 0.5 else a[2]), nu
        b = a
    h = hist[0]
    return h[1], h[2], h[3]


def attitude_update(vf: VehicleFilter, prm: EstimatorParams, t_s: float, R_m: M9, w_m: V3, hist: Hist,
                    Ts: float, Mbar: V6) -> tuple[VehicleFilter, Hist, float]:
    """The filter after an ATTITUDE sample, its history, and the size of the jump it restarted
    on [rad] (0.0: none, the sample was fused)."""
    if not vf.have_att:
        P0 = vf.P
        rw = (prm.rate_noise_deg_s * DEG) ** 2
        # H unknown at start: 1 rad/s^2 through Mbar
        P0 = (P0[0], P0[1], P0[2], (rw, 0.0, Mbar[3] ** 2), (rw, 0.0, Mbar[4] ** 2), (rw, 0.0, Mbar[5] ** 2))
        n0 = vf.nu
        return VehicleFilter(vf.t, (n0[0], n0[1], n0[2], w_m[0], w_m[1], w_m[2]), vf.H, P0, R_m, vf.bg, vf.p_odo, vf.off, t_s, vf.t_pos, True,
                             vf.have_vel, vf.nu_dot), hist, 0.0
    _, R_h, nu_h = hist_at(hist, t_s, (vf.t, vf.p_odo, vf.R, vf.nu))
    # attitude: pull toward the measurement (world-frame error), Mahony integral on the bias
    d = log9(mmt(R_m, R_h))
    angle = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
    if angle > prm.jump_angle_rad + prm.jump_rate_rad_s * max(0.0, t_s - vf.t_att):
        # the autopilot's attitude moved, not the vehicle: turn the estimate and its history
        # by the same rotation, at once (rates and bias are unchanged)
        dR = exp9(d[0], d[1], d[2])
        turned = tuple((h[0], h[1], ortho9(mm(dR, h[2])), h[3]) for h in hist)
        return (VehicleFilter(vf.t, vf.nu, vf.H, vf.P, ortho9(mm(dR, vf.R)), vf.bg, vf.p_odo, vf.off, t_s,
                              vf.t_pos, vf.have_att, vf.have_vel, vf.nu_dot), turned, angle)
    kp = 1.0 / prm.attitude_tau_s
    ka = min(1.0, kp * Ts)
    ki = 0.25 * kp * kp * Ts
    R = ortho9(mm(exp9(ka * d[0], ka * d[1], ka * d[2]), vf.R))
    dB = mtv(R, d)
    bg = (vf.bg[0] - ki * dB[0], vf.bg[1] - ki * dB[1], vf.bg[2] - ki * dB[2])
    z = (w_m[0] - bg[0], w_m[1] - bg[1], w_m[2] - bg[2])
    nu, H, P = list(vf.nu), list(vf.H), list(vf.P)
    rw = (prm.rate_noise_deg_s * DEG) ** 2
    age = max(0.0, vf.t - t_s)
    corr: list[Corr] = []
    for j in range(3):
        i = 3 + j
        dnu, dH = _kf_scalar(nu, H, P, i, z[j] - nu_h[i], rw, age / Mbar[i])
        corr.append((i, dnu, dH))
    return (VehicleFilter(vf.t, _l6(nu), _l6(H), _p6(P), R, bg, vf.p_odo, vf.off, t_s, vf.t_pos,
                          vf.have_att, vf.have_vel, vf.nu_dot),
            _carry_back(hist, t_s, corr, Mbar), 0.0)


def _l6(x: list[float]) -> V6:
    return (x[0], x[1], x[2], x[3], x[4], x[5])


def _p6(x: list[P3]) -> P6x3:
    return (x[0], x[1], x[2], x[3], x[4], x[5])


def _kf_scalar(nu: list[float], H: list[float], P: list[P3], i: int, innov: float, r: float,
               g: float = 0.0) -> tuple[float, float]:
    """One axis's update with a sample `age` seconds old (g = age / M_e), its innovation
    formed against the estimate at the sample's stamp; returns (dnu, dH), the correction at the
    stamp. The correction of H has acted on nu since then (nu_dot = (tau - H) / M_e), so nu also
    moves by -g dH: without that term the correction of a late sample feeds back like a delayed
    loop, and the rotational axes' fast H (rot_bandwidth_rad_s 120) made the loop diverge once
    samples were 20 ms old (docs/estimator.md). The same correction is carried into the stored
    history (_carry_back)."""
    pnn, pnh, phh = P[i]
    S = pnn + r
    k1, k2 = pnn / S, pnh / S
    dnu, dH = k1 * innov, k2 * innov
    nu[i] += dnu - g * dH
    H[i] += dH
    P[i] = ((1.0 - k1) * pnn, (1.0 - k1) * pnh, phh - k2 * pnh)
    return dnu, dH


def _carry_back(hist: Hist, t_s: float, corr: list[Corr], Mbar: V6) -> Hist:
    """The stored estimates from t_s on, corrected as if the sample of stamp t_s had been taken
    in at its stamp: nu_i moves by dnu_i - (t - t_s) dH_i / M_e,i (`corr`: (i, dnu_i, dH_i)).
    A later sample's innovation is then formed against an estimate that already holds this
    correction. Without it, with more than one sample in flight (telemetry 30 ms or more late at
    50 Hz), each was corrected for again and the filter diverged (a known motion with samples
    40 ms late: errors ~1e20 within 20 s; with it, exact)."""
    k = len(hist)
    while k > 0 and hist[k - 1][0] >= t_s:
        k -= 1
    if k == len(hist):
        return hist
    fixed: list[HistEntry] = []
    for j in range(k, len(hist)):
        t, p, R, nu0 = hist[j]
        dt = t - t_s
        nu = list(nu0)
        for i, dnu, dH in corr:
            nu[i] += dnu - dt * dH / Mbar[i]
        fixed.append((t, p, R, _l6(nu)))
    return hist[:k] + tuple(fixed)


def position_update(vf: VehicleFilter, prm: EstimatorParams, t_s: float, p_m: V3, v_m: V3, hist: Hist,
                    Ts: float, Mbar: V6) -> tuple[VehicleFilter, Hist, float]:
    """The filter after a LOCAL_POSITION_NED sample, its history, and the size of the jump it
    restarted on [m] (0.0: none, the sample was fused)."""
    if not vf.have_att:
        return vf, hist, 0.0      # cannot rotate v_W into B yet: wait for the first attitude
    if not vf.have_vel:
        vB = mtv(vf.R, v_m)
        P0 = vf.P
        rv = prm.velocity_noise_m_s ** 2
        # H unknown at start: 1 m/s^2 through Mbar as its 1-sigma
        P0 = ((rv, 0.0, Mbar[0] ** 2), (rv, 0.0, Mbar[1] ** 2), (rv, 0.0, Mbar[2] ** 2), P0[3], P0[4], P0[5])
        n0 = vf.nu
        return (VehicleFilter(vf.t, (vB[0], vB[1], vB[2], n0[3], n0[4], n0[5]), vf.H, P0, vf.R, vf.bg, p_m, Z3,
                              vf.t_att, t_s, vf.have_att, True, vf.nu_dot),
                hist, 0.0)
    p_h, R_h, nu_h = hist_at(hist, t_s, (vf.t, vf.p_odo, vf.R, vf.nu))
    o = vf.off
    e = (p_m[0] - p_h[0] - o[0], p_m[1] - p_h[1] - o[1], p_m[2] - p_h[2] - o[2])
    jump = math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
    if jump > prm.jump_position_m + prm.jump_speed_m_s * max(0.0, t_s - vf.t_pos):
        # the autopilot's position moved, not the vehicle: the offset takes the new value at
        # once (the odometry, and the object tracked in it, are the vehicle's own motion)
        return (VehicleFilter(vf.t, vf.nu, vf.H, vf.P, vf.R, vf.bg, vf.p_odo,
                              (p_m[0] - p_h[0], p_m[1] - p_h[1], p_m[2] - p_h[2]), vf.t_att, t_s,
                              vf.have_att, vf.have_vel, vf.nu_dot), hist, jump)
    z = mtv(R_h, v_m)
    nu, H, P = list(vf.nu), list(vf.H), list(vf.P)
    rv = prm.velocity_noise_m_s ** 2
    age = max(0.0, vf.t - t_s)
    corr: list[Corr] = []
    for i in range(3):
        dnu, dH = _kf_scalar(nu, H, P, i, z[i] - nu_h[i], rv, age / Mbar[i])
        corr.append((i, dnu, dH))
    kp = min(1.0, Ts / prm.position_tau_s)
    off = (o[0] + kp * (p_m[0] - p_h[0] - o[0]), o[1] + kp * (p_m[1] - p_h[1] - o[1]),
           o[2] + kp * (p_m[2] - p_h[2] - o[2]))
    return (VehicleFilter(vf.t, _l6(nu), _l6(H), _p6(P), vf.R, vf.bg, vf.p_odo, off, vf.t_att, t_s,
                          vf.have_att, vf.have_vel, vf.nu_dot),
            _carry_back(hist, t_s, corr, Mbar), 0.0)


def new_vehicle(t: float) -> VehicleFilter:
    # covariances are set by the first attitude / velocity sample (attitude_update, position_update)
    return VehicleFilter(t, Z6, Z6, (Z3, Z3, Z3, Z3, Z3, Z3), I9, Z3, Z3, Z3,
                         -math.inf, -math.inf, False, False, Z6)

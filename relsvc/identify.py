"""The vehicle's effective input gain and thrust lag, identified from a log of an engaged run
(`relsvc identify LOG [--json]`), and the Mbar and thrust lag they recommend.

What is identified (docs/identify.md has the method, its assumptions and the measurements).
The TDE (eq. 25) sees the vehicle through M nu_dot = tau - H: per axis the acceleration with
which the body answers the wrench, 1/M_eff, and how late it answers. Per axis i the model is

    nu_dot_i = sum_j B_ij w_j(t; lag) + nuisance (damping, restoring) + slow disturbance,

w(t; lag) being the wrench the allocation says its commands produce (the static wrench of the
logged motor PWMs through the allocation's own 50 Hz read and latency, then a first-order lag
`lag`; a log without commands: tau_applied, with the lag on top), and M_eff_i = 1 / B_ii (for
the Heavy's diagonal-dominant M, B ~ M^-1). Both sides go through the same linear filter, so
the gain survives it: differences of the measured twist and means of the wrench over h_s, then
minus their moving average over highpass_s (slow disturbances, biases, currents). The lag is
the one of a grid over 0..max_lag_s whose fit leaves the least residual.

Measurements, never the estimator: the twist is the telemetry the ticks received (ATTITUDE
body rates, LOCAL_POSITION_NED velocity turned into {B}), or the vehicle state a truth-fed run
gave the law; the estimate nu is predicted from tau_applied with the configured model inertia,
so its acceleration would return that model. A dry run's truth log is never read here.

Confidence: a delete-one-block jackknife over blocks of block_s (the filtered samples are
correlated over a few seconds, so the blocks, not the samples, are the independent units):
the 95 % relative interval of M_eff and the lag's interval. An axis whose interval is wider
than max_rel_ci, or whose gain comes out non-positive, is reported as not identified.

Recommendation: Mbar_i = ratio * M_eff_i. With a diagonal M, Theorem 1's ||I - M^-1 Mbar|| is
max |1 - Mbar_i / M_i| = 1 - ratio; ratio 0.5 leaves 0.5, which still holds if the true M_eff
is 33 % smaller than identified, and keeps the TDE's loop gain at half of its limit, room for
the actuator lag that Theorem 1 does not model.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

AXES = ("X", "Y", "Z", "K", "M", "N")
UNITS = ("kg", "kg", "kg", "kg m^2", "kg m^2", "kg m^2")


class IdentifyError(ValueError):
    """A log that cannot be identified from; the message is one line saying why."""


@dataclass(frozen=True)
class AxisFit:
    axis: str
    M_eff: float | None             # None: not identified (see `reason`)
    rel_ci: float | None            # 95 % interval half-width / M_eff
    gain: float                     # B_ii as fitted [1/kg or 1/(kg m^2)]
    r2: float                       # share of the filtered acceleration's variance the fit explains
    input_rms: float                # RMS of the filtered wrench on this axis [N or N m]
    reason: str | None = None       # why it is not identified


@dataclass(frozen=True)
class Identification:
    M_eff: tuple                    # 6, None where not identified
    M_eff_rel_ci: tuple             # 6, None where not identified
    thrust_lag_s: float | None      # None: the best lag is at the end of the searched range
    thrust_lag_ci_s: float | None   # 95 % half-width of the lag (jackknife)
    Mbar: tuple                     # 6: ratio * M_eff, the configured value where not identified
    theorem1_margin: float          # ||I - M_eff^-1 Mbar|| over the identified axes
    theorem1_margin_ci: float       # the same at the unfavourable ends of the M_eff intervals
    ratio: float
    axes: tuple                     # AxisFit per axis
    not_identified: tuple           # axis names
    samples: int                    # filtered samples in the regression
    engaged_s: float                # engaged time the samples came from
    input_source: str               # "motor_pwm" (through the allocation's chain) | "tau_applied"
    motion_source: str              # "telemetry" | "vehicle_state"
    configured_Mbar: tuple
    configured_thrust_lag_s: float | None
    M_eff_tau_applied: tuple        # the gain against the logged tau_applied (the configured lag)
    lag_grid_s: tuple = field(repr=False, default=())
    lag_cost: tuple = field(repr=False, default=())   # mean unexplained share per grid lag

    def to_json(self) -> dict:
        """The keys a user pastes from first (M_eff, M_eff_rel_ci, thrust_lag_s, Mbar, theorem1_margin),
        then the figures behind them; JSON null where an axis was not identified."""
        return {"M_eff": _list(self.M_eff), "M_eff_rel_ci": _list(self.M_eff_rel_ci),
                "thrust_lag_s": self.thrust_lag_s, "Mbar": _list(self.Mbar),
                "theorem1_margin": self.theorem1_margin,
                "theorem1_margin_ci": self.theorem1_margin_ci, "ratio": self.ratio,
                "thrust_lag_ci_s": self.thrust_lag_ci_s, "not_identified": list(self.not_identified),
                "r2": [round(a.r2, 4) for a in self.axes],
                "input_rms": [a.input_rms for a in self.axes],
                "reasons": {a.axis: a.reason for a in self.axes if a.reason},
                "M_eff_tau_applied": _list(self.M_eff_tau_applied),
                "samples": self.samples, "engaged_s": self.engaged_s,
                "input_source": self.input_source, "motion_source": self.motion_source,
                "configured_Mbar": list(self.configured_Mbar),
                "configured_thrust_lag_s": self.configured_thrust_lag_s}

    def toml_fragment(self) -> str:
        """[controller] Mbar, [model] M and [vehicle] thrust_lag_s, to paste into a config."""
        M = self.M_eff
        lines = ["[controller]", f"Mbar = [{', '.join(_g(v) for v in self.Mbar)}]"]
        if self.not_identified:
            lines[-1] += f"    # {', '.join(self.not_identified)}: kept as configured (not identified)"
        known = [i for i in range(6) if M[i] is not None]
        if known:
            # the Theorem 1 check of `relsvc config check` against the identified inertia; the
            # axes not identified keep the Mbar / ratio that makes their check read the same
            Mm = [M[i] if M[i] is not None else self.Mbar[i] / self.ratio for i in range(6)]
            lines += ["", "[model]", f"M = [{', '.join(_g(v) for v in Mm)}]"]
        if self.thrust_lag_s is not None:
            lines += ["", "[vehicle]", f"thrust_lag_s = {round(self.thrust_lag_s, 3)!r}"]
        return "\n".join(lines) + "\n"

    def text(self) -> str:
        """The report as TOML comments followed by the fragment: the whole text parses as TOML."""
        src = {"motor_pwm": "the logged motor PWMs through the allocation's chain",
               "tau_applied": "the logged tau_applied"}[self.input_source]
        mot = {"telemetry": "telemetry (body rates, velocity)",
               "vehicle_state": "the vehicle state given to the law"}[self.motion_source]
        out = [f"# identified from {self.engaged_s:.1f} s engaged ({self.samples} samples): wrench from {src}, "
               f"motion from {mot}",
               "# axis  M_eff           95 % CI   fit R^2  Mbar"]
        for i, a in enumerate(self.axes):
            if a.M_eff is None:
                out.append(f"# {a.axis}     not identified: {a.reason}")
            else:
                out.append(f"# {a.axis}     {a.M_eff:8.4g} {UNITS[i]:7s}+-{100 * a.rel_ci:5.1f} %  {a.r2:6.2f}   "
                           f"{_g(self.Mbar[i])}")
        lag = ("beyond the searched range" if self.thrust_lag_s is None else
               f"{self.thrust_lag_s:.3f} s (+-{self.thrust_lag_ci_s:.3f} s)")
        cl = self.configured_thrust_lag_s
        out.append(f"# thrust lag {lag}; configured {'n/a' if cl is None else f'{cl:g} s'}")
        out.append(f"# Mbar = {self.ratio:g} x M_eff: Theorem 1 ||I - M^-1 Mbar|| = {self.theorem1_margin:.2f} "
                   f"(at the ends of the intervals {self.theorem1_margin_ci:.2f}; holds below 1)")
        return "\n".join(out) + "\n" + self.toml_fragment()


def _list(v) -> list:
    return [None if x is None else float(x) for x in v]


def _g(v: float) -> str:
    """3 significant digits, as TOML accepts it (a float literal)."""
    s = f"{float(v):.3g}"
    return s if any(c in s for c in ".e") else s + ".0"


# -- reading the log -----------------------------------------------------------------------------

def _vec(v: Any, n: int) -> np.ndarray | None:
    if not isinstance(v, (list, tuple)) or len(v) != n:
        return None
    try:
        a = np.array(v, float)
    except (TypeError, ValueError):
        return None
    return a if np.all(np.isfinite(a)) else None


def _num(v: Any) -> float | None:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else None


def _tick_time(r: dict) -> float:
    """The controller-clock time of a tick: what its samples' stamps are on."""
    inp = r.get("inputs")
    t = _num(inp.get("t")) if isinstance(inp, dict) else None
    return t if t is not None else r["t_ns"] * 1e-9


def _quat_R(q: np.ndarray) -> np.ndarray:
    from relsvc.analysis import quats_to_R
    return quats_to_R(q)


class _Motion:
    """The measured twist (and gravity direction in {B}) at any times, from the samples the
    ticks received: attitude samples (body rates, attitude), position samples (velocity in W)."""

    MAX_GAP_S = 0.1     # a longer telemetry gap leaves the times inside it unmeasured

    def __init__(self, ticks: list):
        att, pos, state = {}, {}, {}
        for r in ticks:
            inp = r.get("inputs")
            if not isinstance(inp, dict):
                continue
            for s in inp.get("attitude") or ():
                t, q, w = (s.get("t"), _vec(s.get("q_WB"), 4), _vec(s.get("w_B"), 3)) if isinstance(s, dict) else (None,) * 3
                if _num(t) is not None and q is not None and w is not None and np.linalg.norm(q) > 0.5:
                    att[float(t)] = (q, w)
            for s in inp.get("position") or ():
                t, v = (s.get("t"), _vec(s.get("v_W"), 3)) if isinstance(s, dict) else (None, None)
                if _num(t) is not None and v is not None:
                    pos[float(t)] = v
            veh = inp.get("vehicle")
            if isinstance(veh, dict):
                nu, R = _vec(veh.get("nu"), 6), _vec(np.ravel(veh.get("R_WB") or []).tolist(), 9)
                if nu is not None and R is not None:
                    state[_tick_time(r)] = (nu, R.reshape(3, 3))
        if att and pos:
            self.source = "telemetry"
            ta = np.array(sorted(att))
            q = np.array([att[t][0] for t in ta])
            w = np.array([att[t][1] for t in ta])
            Ra = _quat_R(q)
            tp = np.array(sorted(pos))
            vW = np.array([pos[t] for t in tp])
            # each velocity into {B} with the attitude sample nearest its stamp
            j = np.clip(np.searchsorted(ta, tp), 1, len(ta) - 1)
            j = np.where(np.abs(ta[j - 1] - tp) < np.abs(ta[j] - tp), j - 1, j)
            ok = np.abs(ta[j] - tp) <= 0.05
            vB = np.einsum("nji,nj->ni", Ra[j], vW)
            self._lin = (tp[ok], vB[ok])
            self._ang = (ta, w)
            self._down = (ta, Ra[:, 2, :])          # R_WB^T e3: the gravity direction in {B}
        elif state:
            self.source = "vehicle_state"
            ts = np.array(sorted(state))
            nu = np.array([state[t][0] for t in ts])
            R = np.array([state[t][1] for t in ts])
            self._lin, self._ang, self._down = (ts, nu[:, :3]), (ts, nu[:, 3:]), (ts, R[:, 2, :])
        else:
            raise IdentifyError("the log holds no measurement of the vehicle's motion (no telemetry "
                                "samples and no vehicle state in the tick inputs)")

    @classmethod
    def _at(cls, series, t: np.ndarray) -> np.ndarray:
        ts, x = series
        out = np.full((len(t), x.shape[1]), np.nan)
        if len(ts) < 2:
            return out
        i = np.clip(np.searchsorted(ts, t), 1, len(ts) - 1)
        span = ts[i] - ts[i - 1]
        ok = (t >= ts[0]) & (t <= ts[-1]) & (span <= cls.MAX_GAP_S) & (span > 0)
        a = np.where(ok, (t - ts[i - 1]) / np.where(span > 0, span, 1.0), 0.0)[:, None]
        out[ok] = (x[i - 1] + a * (x[i] - x[i - 1]))[ok]
        return out

    def at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(nu (n, 6), down_B (n, 3)) at the times t, NaN where unmeasured."""
        nu = np.hstack((self._at(self._lin, t), self._at(self._ang, t)))
        return nu, self._at(self._down, t)


# -- the wrench -------------------------------------------------------------------------------

_SUB = 10      # fine steps per control period for the chain model


class _Wrench:
    """Per segment of consecutive engaged ticks, the mean wrench over each tick for a candidate
    first-order lag: from the static wrench of the logged motor PWMs, taken up at the
    allocation's reads (its read period, phase on its own clock, latency), or from tau_applied
    held over its tick."""

    def __init__(self, seg: list, period: float, alloc, clock0_s: float = 0.0):
        """clock0_s: the segment's first tick on the allocation's clock (which restarts with
        its state at the last reset before the segment)."""
        n = len(seg)
        self.n, self.period = n, period
        self.logged = np.array([r["tau_applied"] for r in seg], float)
        if alloc is None:
            self.fine = np.repeat(self.logged, _SUB, axis=0)
            return
        s = np.array([alloc.static_wrench(r["commands"]["motor_pwm"]) for r in seg])
        tau = clock0_s + np.arange(n * _SUB) * (period / _SUB)
        arrival = clock0_s + np.arange(n) * period + alloc.latency_s
        rp = alloc.read_period_s
        if rp is None:
            taken = tau
        else:
            ph = alloc.read_phase_s
            taken = ph + np.floor((tau - ph) / rp + 1e-9) * rp
        idx = np.clip(np.searchsorted(arrival, taken + 1e-12, side="right") - 1, 0, n - 1)
        self.fine = s[idx]

    def mean_per_tick(self, lag: float) -> np.ndarray:
        from scipy.signal import lfilter
        u, d = self.fine, self.period / _SUB
        if lag <= 0.0:
            m = u
        else:
            e = math.exp(-d / lag)
            # y at the start of each fine step (exact for a setpoint held over the step), from rest at u[0]
            y, _ = lfilter([0.0, 1.0 - e], [1.0, -e], u, axis=0, zi=u[:1].copy())
            m = u + (y - u) * (lag * (1.0 - e) / d)     # the exact mean of the lagged value over each step
        return m.reshape(self.n, _SUB, 6).mean(axis=1)


# -- the filtered regression -------------------------------------------------------------------

_PAIRS = [(i, j) for i in range(6) for j in range(i, 6)]
_N_COMMON = 6 + len(_PAIRS) + 3


def _nuisance(nu: np.ndarray, down: np.ndarray) -> np.ndarray:
    """The terms of H that the wrench must not be credited with, as regressors: the twist
    (linear damping, and the current's share of the added-mass Coriolis terms), the products
    of its components (the Coriolis and centripetal terms C(nu) nu of any inertia), the gravity
    direction in {B} (restoring forces and moments), common to all axes; then |nu_i| nu_i per
    axis (quadratic damping)."""
    prod = np.stack([nu[:, i] * nu[:, j] for i, j in _PAIRS], axis=1)
    return np.hstack((nu, prod, down, np.abs(nu) * nu))


def _box(x: np.ndarray, m: int) -> np.ndarray:
    """Means over windows of m samples: out[k] = mean(x[k:k+m]), len(x) - m + 1 rows."""
    c = np.vstack((np.zeros((1, x.shape[1])), np.cumsum(x, axis=0)))
    return (c[m:] - c[:-m]) / m


def _highpass(x: np.ndarray, w: int) -> np.ndarray:
    """x minus its centred moving average over 2w + 1 samples (len(x) - 2w rows)."""
    return x[w:len(x) - w] - _box(x, 2 * w + 1)


@dataclass
class _Stats:
    """Per-block sufficient statistics of the per-axis regressions."""
    XtX: np.ndarray     # (blocks, 6, p, p)
    Xty: np.ndarray     # (blocks, 6, p)
    yty: np.ndarray     # (blocks, 6)
    n: int


def _solve(XtX, Xty):
    try:
        return np.linalg.solve(XtX, Xty)
    except np.linalg.LinAlgError:           # collinear regressors: the least-norm solution
        return np.linalg.lstsq(XtX, Xty, rcond=None)[0]


# -- the identification ------------------------------------------------------------------------

def identify(source, *, config: dict | None = None, ratio: float = 0.5, h_s: float = 0.15,
             highpass_s: float = 1.0, block_s: float = 3.0, max_lag_s: float = 0.2,
             lag_step_s: float = 0.01, max_rel_ci: float = 0.5, skip_s: float = 1.0) -> Identification:
    """Identify M_eff per axis and the thrust lag from `source`: a log's path, a
    relsvc.analysis.LogData, or a list of tick records (then `config`, the configuration dict
    the run used, tells the allocation's chain; without it the wrench is tau_applied).
    Raises IdentifyError (one line) when the log cannot support an identification."""
    if not 0.0 < ratio < 2.0:
        raise IdentifyError(f"ratio must be within (0, 2) for Theorem 1 to hold, got {ratio!r}")
    ticks, cfg = _ticks_and_config(source, config)
    period = _period(ticks, cfg)
    alloc = _allocation(cfg, ticks)
    segs = _segments(ticks, period, need_pwm=alloc is not None)
    n_eng = sum(len(s) for s, _ in segs)
    if n_eng == 0:
        raise IdentifyError("the log has no engaged tick with a controller output: nothing to identify from")
    m, w_hp, skip = max(1, round(h_s / period)), max(1, round(highpass_s / (2 * period))), round(skip_s / period)
    motion = _Motion(ticks)
    # per segment: the filtered acceleration, nuisance regressors and the chain for the wrench
    parts = []
    for seg, clock0 in segs:
        if len(seg) < skip + m + 2 * w_hp + 2:
            continue
        t = np.array([_tick_time(r) for r in seg])
        t = t[0] + np.arange(len(seg)) * period           # the uniform grid the wrench is on
        nu, down = motion.at(t)
        acc = (nu[m:] - nu[:-m]) / (m * period)           # over [t_k, t_k + h]
        nuis = _box(_nuisance(nu, down), m + 1)
        n = min(len(acc), len(nuis))
        y, Z = _highpass(acc[:n], w_hp), _highpass(nuis[:n], w_hp)
        ok = np.all(np.isfinite(y), axis=1) & np.all(np.isfinite(Z), axis=1)
        ok[:max(0, skip - w_hp)] = False                  # the chain's model and the vehicle start from rest
        parts.append((_Wrench(seg, period, alloc, clock0), y, Z, ok, n, len(seg)))
    used = sum(int(p[3].sum()) for p in parts)
    n_blocks = int(used * period // block_s)
    if n_blocks < 5:
        raise IdentifyError(f"too little engaged data with measurements: {used * period:.1f} s usable of "
                            f"{n_eng * period:.1f} s engaged (at least {5 * block_s + skip_s + highpass_s:.0f} s "
                            "of continuous engaged flight with telemetry is needed)")

    def wrench(lag: float, as_logged: bool = False):
        out = []
        for wr, y, Z, ok, n, _ in parts:
            w = wr.mean_per_tick(lag) if not as_logged else wr.logged
            out.append(_highpass(_box(w, m)[:n], w_hp))
        return out

    def stats(ws) -> _Stats:
        X = np.vstack([w[p[3]] for w, p in zip(ws, parts)])
        Y = np.vstack([p[1][p[3]] for p in parts])
        Zs = np.vstack([p[2][p[3]] for p in parts])
        A = np.hstack((X, Zs))                  # the inputs, the common nuisance, each axis' own
        edges = np.linspace(0, len(Y), n_blocks + 1).astype(int)
        G = np.stack([A[i:j].T @ A[i:j] for i, j in zip(edges[:-1], edges[1:])])
        GY = np.stack([A[i:j].T @ Y[i:j] for i, j in zip(edges[:-1], edges[1:])])
        YY = np.stack([np.sum(Y[i:j] ** 2, axis=0) for i, j in zip(edges[:-1], edges[1:])])
        c = 6 + _N_COMMON
        XtX = np.empty((n_blocks, 6, c + 1, c + 1))
        Xty = np.empty((n_blocks, 6, c + 1))
        for i in range(6):
            cols = list(range(c)) + [c + i]
            XtX[:, i] = G[:, cols][:, :, cols]
            Xty[:, i] = GY[:, cols, i]
        return _Stats(XtX, Xty, YY, len(Y))

    # the inputs the allocation never drives (an unactuated axis) cannot be regressed on
    w0 = wrench(0.0)
    rms = np.sqrt(np.mean(np.vstack([w[p[3]] for w, p in zip(w0, parts)]) ** 2, axis=0))
    driven = rms > np.array([1e-3] * 3 + [1e-4] * 3)
    # an axis no pilot input commands (the standard frame's pitch) takes what the others make:
    # its wrench is a fixed multiple of theirs, so as a regressor it would take their credit
    unactuated = set(alloc.unactuated_axes) if alloc is not None else set()
    driven &= np.array([a not in unactuated for a in AXES])
    if not driven.any():
        raise IdentifyError("no axis could be identified: the wrench never varied (no excitation; "
                            "fly a mission or the tune procedure's excitation)")

    def fit(st: _Stats, drop: int | None = None):
        """Per axis the coefficients, residual share and R^2 (without block `drop`)."""
        keep = [j for j in range(6) if driven[j]] + list(range(6, st.XtX.shape[2]))
        sl = np.ix_(keep, keep)
        coef = np.zeros((6, st.XtX.shape[2]))
        unexpl = np.ones(6)
        for i in range(6):
            XtX = st.XtX[:, i].sum(0) - (st.XtX[drop, i] if drop is not None else 0)
            Xty = st.Xty[:, i].sum(0) - (st.Xty[drop, i] if drop is not None else 0)
            yty = st.yty[:, i].sum() - (st.yty[drop, i] if drop is not None else 0)
            c = _solve(XtX[sl], Xty[keep])
            coef[i, keep] = c
            unexpl[i] = max(yty - c @ Xty[keep], 0.0) / yty if yty > 0 else 1.0
        return coef, unexpl

    # the lag: a grid, the least mean unexplained share over the driven axes, refined by a parabola
    grid = np.arange(0.0, max_lag_s + 1e-9, lag_step_s)
    all_stats = [stats(wrench(L)) for L in grid]
    axes_w = np.flatnonzero(driven)
    cost = np.array([fit(s)[1][axes_w].mean() for s in all_stats])
    lag, at_end = _parabola_min(grid, cost)
    lag_jk = []
    for b in range(n_blocks):
        cb = np.array([fit(s, b)[1][axes_w].mean() for s in all_stats])
        lag_jk.append(_parabola_min(grid, cb)[0])
    lag_ci = 1.96 * _jk_se(np.array(lag_jk))

    st = stats(wrench(lag))
    coef, unexpl = fit(st)
    jk = np.array([np.diag(fit(st, b)[0][:, :6]) for b in range(n_blocks)])
    gain = np.diag(coef[:, :6])
    se = _jk_se(jk)
    coef_app, _ = fit(stats(wrench(0.0, as_logged=True)))
    g_app = np.diag(coef_app[:, :6])

    cMbar = tuple(float(v) for v in (cfg.get("controller", {}).get("Mbar") or (10.0, 10.0, 10.0, 0.3, 0.3, 0.3)))
    fits, M_eff, ci, Mbar, not_id = [], [], [], [], []
    for i in range(6):
        rel = float(1.96 * se[i] / gain[i]) if gain[i] > 0 else math.inf
        reason = None
        if AXES[i] in unactuated:
            reason = "no thruster commands it on this frame"
        elif not driven[i]:
            reason = f"the allocation never drives it (filtered wrench RMS {rms[i]:.2g})"
        elif gain[i] <= 0:
            reason = f"the acceleration does not follow the wrench (gain {gain[i]:.3g})"
        elif rel > max_rel_ci:
            reason = f"not excited enough (95 % interval +-{100 * rel:.0f} % > {100 * max_rel_ci:.0f} %)"
        ok = reason is None
        Mi = 1.0 / gain[i] if ok else None
        fits.append(AxisFit(AXES[i], Mi, rel if ok else None, float(gain[i]), float(1.0 - unexpl[i]),
                            float(rms[i]), reason))
        M_eff.append(Mi)
        ci.append(rel if ok else None)
        Mbar.append(ratio * Mi if ok else cMbar[i])
        if not ok:
            not_id.append(AXES[i])
    if len(not_id) == 6:
        raise IdentifyError("no axis could be identified: " + "; ".join(f"{a.axis}: {a.reason}" for a in fits))
    from relsvc.core.tdc import theorem1_margin
    known = [i for i in range(6) if M_eff[i] is not None]
    Mk = np.array([M_eff[i] for i in known])
    Bk = np.array([Mbar[i] for i in known])
    cik = np.array([ci[i] for i in known])
    margin = theorem1_margin(np.diag(Mk), Bk)
    # the interval's ends: Mbar / M is largest at the low end of M, smallest at the high end
    margin_ci = max(theorem1_margin(np.diag(Mk * np.maximum(1 - cik, 1e-9)), Bk),
                    theorem1_margin(np.diag(Mk * (1 + cik)), Bk))
    cl = _num(cfg.get("vehicle", {}).get("thrust_lag_s")) if alloc is not None else None
    return Identification(
        M_eff=tuple(M_eff), M_eff_rel_ci=tuple(ci), thrust_lag_s=None if at_end else round(float(lag), 4),
        thrust_lag_ci_s=float(lag_ci), Mbar=tuple(float(v) for v in Mbar), theorem1_margin=float(margin),
        theorem1_margin_ci=float(margin_ci), ratio=float(ratio), axes=tuple(fits), not_identified=tuple(not_id),
        samples=st.n, engaged_s=n_eng * period, input_source="motor_pwm" if alloc is not None else "tau_applied",
        motion_source=motion.source, configured_Mbar=cMbar, configured_thrust_lag_s=cl,
        M_eff_tau_applied=tuple(float(1 / g) if g > 0 else None for g in g_app),
        lag_grid_s=tuple(float(v) for v in grid), lag_cost=tuple(float(v) for v in cost))


def _jk_se(est: np.ndarray) -> np.ndarray:
    """The delete-one jackknife's standard error of each column."""
    k = len(est)
    return np.sqrt((k - 1) / k * np.sum((est - est.mean(axis=0)) ** 2, axis=0))


def _parabola_min(x: np.ndarray, y: np.ndarray) -> tuple[float, bool]:
    """The minimum of y(x) on a uniform grid, refined by a parabola through its neighbours;
    (x, True) when it is the grid's last point (the true minimum may lie beyond it)."""
    i = int(np.argmin(y))
    if i == len(x) - 1:
        return float(x[i]), True
    if i == 0:
        return float(x[0]), False
    y0, y1, y2 = y[i - 1], y[i], y[i + 1]
    den = y0 - 2 * y1 + y2
    off = 0.5 * (y0 - y2) / den if den > 0 else 0.0
    return float(x[i] + np.clip(off, -0.5, 0.5) * (x[1] - x[0])), False


def _ticks_and_config(source, config):
    from relsvc.analysis import LogData, load
    if isinstance(source, (str, Path)):
        d = load(source)            # LogError if it is no readable relsvc log
        return d.ticks, (config if config is not None else d.config or {})
    if isinstance(source, LogData):
        return source.ticks, (config if config is not None else source.config or {})
    if isinstance(source, (list, tuple)):
        ticks = [r for r in source if isinstance(r, dict) and isinstance(r.get("t_ns"), int)
                 and "state" in r]
        return ticks, (config or {})
    raise IdentifyError(f"cannot identify from a {type(source).__name__}: give a log path, a LogData "
                        "or a list of tick records")


def _period(ticks: list, cfg: dict) -> float:
    rate = _num(cfg.get("controller", {}).get("rate_hz"))
    if rate and rate > 0:
        return 1.0 / rate
    dt = np.diff([r["t_ns"] for r in ticks]) * 1e-9
    dt = dt[dt > 0]
    if not len(dt):
        raise IdentifyError("the log has fewer than two ticks: nothing to identify from")
    return float(np.median(dt))


def _segments(ticks: list, period: float, need_pwm: bool) -> list:
    """[(ticks, clock0_s)]: runs of consecutive engaged ticks with a controller output and a
    finite 6-wrench (and motor PWMs when need_pwm), each with the time of its first tick since
    the controller's state was last reset (the allocation's clock). A gap in the sequence, a
    reset or a stall longer than 1.5 periods ends a run."""
    segs, cur, prev, origin = [], [], None, None

    def close():
        if cur:
            segs.append((list(cur), (cur[0]["t_ns"] - origin) * 1e-9))
            cur.clear()
    for r in ticks:
        if origin is None or (prev is not None and prev.get("reset")):
            origin = r["t_ns"]          # the state reset before `prev` restarted the allocation
        ok = (r.get("state") == "engaged" and "error_C" in r and not r.get("reset")
              and _vec(r.get("tau_applied"), 6) is not None and (not need_pwm or _pwms(r)))
        if ok and cur and prev is not None:
            gap = (r["t_ns"] - prev["t_ns"]) * 1e-9
            if not (0.5 * period < gap < 1.5 * period) or (isinstance(r.get("seq"), int) and
                                                          isinstance(prev.get("seq"), int) and
                                                          r["seq"] != prev["seq"] + 1):
                close()
        if ok:
            cur.append(r)
        else:
            close()
        prev = r
    close()
    return segs


def _pwms(r: dict) -> bool:
    c = r.get("commands")
    pw = c.get("motor_pwm") if isinstance(c, dict) else None
    return (isinstance(pw, list) and len(pw) in (6, 8) and
            all(isinstance(p, int) and 1100 <= p <= 1900 for p in pw))


def _allocation(cfg: dict, ticks: list):
    """The allocation the run used (from its configuration) when its ticks carry motor PWMs;
    None: the wrench comes from tau_applied."""
    eng = [r for r in ticks if r.get("state") == "engaged" and isinstance(r.get("commands"), dict)]
    if not eng or not cfg:
        return None
    pw = eng[len(eng) // 2]["commands"].get("motor_pwm")
    if not isinstance(pw, list) or not pw:
        return None
    from relsvc import config as config_mod
    from relsvc.params import actuation
    try:
        c = config_mod.from_dict(cfg)
    except config_mod.ConfigError as e:
        raise IdentifyError(f"the log's configuration does not load: {e}") from None
    return actuation(c)


# -- command line -------------------------------------------------------------------------------

def main(argv=None, prog: str = "identify") -> int:
    """`identify LOG [--json] [--ratio R]`: M_eff per axis, the thrust lag and the Mbar they
    recommend; exit status 2 (one line on stderr) when the log cannot support it."""
    import argparse
    import json
    import sys
    from relsvc.logs import LogError
    ap = argparse.ArgumentParser(prog=prog, description="Identify the vehicle's effective inertia M_eff "
                                 "per axis and its thrust lag from a log of an engaged run, and recommend "
                                 "Mbar and vehicle.thrust_lag_s (printed as a TOML fragment).")
    ap.add_argument("log", metavar="LOG")
    ap.add_argument("--json", action="store_true", help="one JSON object")
    ap.add_argument("--ratio", type=float, default=0.5,
                    help="Mbar = RATIO x M_eff (default 0.5: Theorem 1 norm 0.5)")
    a = ap.parse_args(argv)
    try:
        r = identify(a.log, ratio=a.ratio)
    except LogError as e:           # its message names the file
        print(f"{prog}: {e}", file=sys.stderr)
        return 2
    except IdentifyError as e:
        print(f"{prog}: {a.log}: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"{prog}: {a.log}: cannot read: {e.strerror or e}", file=sys.stderr)
        return 2
    except Exception as e:      # damaged content a reader let through: say so, no traceback
        print(f"{prog}: {a.log}: cannot identify from this log ({type(e).__name__}: {e})", file=sys.stderr)
        return 2
    print(json.dumps(r.to_json()) if a.json else r.text(), end="\n" if a.json else "", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

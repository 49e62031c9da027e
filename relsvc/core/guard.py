"""The stability guard: a per-axis detector of a TDE limit cycle or divergence, and its
reaction (lower that axis' Mbar step by step, or neutral).

Why it is needed. For an axis with effective inertia M_eff (the inertia over the authority of
the thrusters on it) the discrete TDE has a pole at 1 - Mbar / M_eff: Theorem 1's
|1 - Mbar / M_eff| < 1 fails beyond Mbar = 2 M_eff (earlier with actuator lag) and the loop
then oscillates, at the Nyquist rate for a pure inertia, at 10-15 Hz through the thrust lag
and the 50 Hz RC read (docs/guard.md).

What it watches: per axis, the TDE's lumped-dynamics estimate H_hat (eq. 25), its part above
`highpass_hz` (second-order high-pass), as an RMS over an exponential window of `window_s`,
relative to the axis' available wrench (`wrench_scale`), gated by how often that part changes
sign. Why this signal and not the others:
- an unstable TDE is an oscillation by construction (the pole above is negative): 7-50 Hz in
  the simulated chains, far above the trajectory (0.01-0.2 Hz) and the closed loop (~2 Hz);
- H_hat and not the request tau_req = H_hat + Mbar u: Theorem 1's loop runs through H_hat
  (tau(t-L) -> H_hat(t)), while the tracking term Mbar u carries the estimator's steps (at
  start-up each object pose moves the error: the nominal full chain's request has 15 Hz steps
  of 50-90 N in its first 2 s, score 4.4 on tau_req against 0.31 on H_hat), and at the cycle's
  frequency that term is only Mbar KD times a small velocity;
- against the axis' available wrench, one threshold means the same on every axis and vehicle
  ("the oscillation uses that share of the axis' authority");
- the sign-change rate (squared gate) keeps slow swings out: a transient changes sign a few
  times, a limit cycle tens of times a second;
- saturation is no sign by itself (the nominal approach from rest saturates for seconds), and
  a slowly growing H_hat is a real disturbance (current, buoyancy); the divergence Theorem 1
  predicts is oscillatory, so the high-pass sees it growing.
Measured margins and detection times: docs/guard.md.

Reaction (mode): "scale" multiplies the oscillating axis' Mbar by `scale_step`, no lower than
`floor` times the configured value, then waits `settle_s` with that axis' detector restarted
(so it judges the new Mbar, not the memory of the old one); still oscillating at the floor:
neutral. "neutral": neutral at the first detection. "off": no guard (step runs none). A
neutral verdict is latched: the step commands the zero wrench until `disengaged`.

Pure: plain floats, no clock, no I/O, no globals.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional, Tuple

from .so3 import V6

MODES = ("scale", "neutral", "off")
AXIS_NAMES = ("surge (X)", "sway (Y)", "heave (Z)", "roll (K)", "pitch (M)", "yaw (N)")
_Z6: V6 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
_ONES: V6 = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
# The BlueROV2 Heavy's available wrench per axis at 16 V and PilotGain 0.5, the smaller of the
# two directions [N, N m] (relsvc.params.wrench_limits of the default configuration): the
# default for a StepParams without a configuration (offline runs, ideal actuation)
HEAVY_WRENCH: V6 = (45.207, 45.207, 56.405, 34.777, 19.143, 12.035)


def _t6(a: list[float]) -> V6:
    return (a[0], a[1], a[2], a[3], a[4], a[5])


@dataclass(frozen=True)
class GuardParams:
    mode: str = "scale"                 # "scale" | "neutral" | "off"
    # available wrench per axis [N, N m]: the score's unit; 0 = an axis not watched (unactuated)
    wrench_scale: V6 = HEAVY_WRENCH
    threshold: float = 0.2              # high-frequency RMS / wrench_scale at which score = 1
    min_frequency_hz: float = 5.0       # below this many cycles per second the score is reduced
    highpass_hz: float = 5.0            # what counts as high frequency (second-order high-pass)
    window_s: float = 0.5               # time constant of the RMS and sign-change averages
    scale_step: float = 0.6             # Mbar factor per action ("scale")
    floor: float = 0.1                  # lowest Mbar factor; oscillating there: neutral
    settle_s: float = 1.0               # after an action, the axis waits this long
    period_s: float = 0.01              # control period
    # (pilot gain, wrench_scale at that gain) ascending: the available wrench follows the gain
    # in force (ArduSub's PilotGain scales MANUAL_CONTROL: at 1.0 surge has 2.9x what it has at
    # 0.5), interpolated between; empty: wrench_scale at every gain
    gain_scales: Tuple[Tuple[float, V6], ...] = ()
    # per-tick constants, made once: (high-pass alpha, window alpha, settle ticks)
    consts: Tuple[float, float, int] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"guard mode must be one of {MODES}, got {self.mode!r}")
        if len(self.wrench_scale) != 6 or not all(math.isfinite(w) and w >= 0.0 for w in self.wrench_scale):
            raise ValueError("wrench_scale must be 6 non-negative numbers")
        for name in ("threshold", "min_frequency_hz", "highpass_hz", "window_s", "settle_s", "period_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        if not 0.0 < self.scale_step < 1.0:
            raise ValueError(f"scale_step must be within (0, 1), got {self.scale_step!r}")
        if not 0.0 < self.floor <= 1.0:
            raise ValueError(f"floor must be within (0, 1], got {self.floor!r}")
        gains = [g for g, _ in self.gain_scales]
        if gains != sorted(set(gains)) or not all(0.0 < g <= 1.0 for g in gains) or not all(
                len(w) == 6 and all(math.isfinite(x) and x >= 0.0 for x in w) for _, w in self.gain_scales):
            raise ValueError("gain_scales must be (gain in (0, 1], 6 non-negative numbers), gains ascending")
        a_hp = 1.0 - math.exp(-2.0 * math.pi * self.highpass_hz * self.period_s)
        a_w = 1.0 - math.exp(-self.period_s / self.window_s)
        object.__setattr__(self, "consts", (a_hp, a_w, max(1, int(round(self.settle_s / self.period_s)))))


@dataclass(frozen=True)
class GuardState:
    scale: V6 = _ONES                   # Mbar factor per axis (1: as configured)
    lowpass: V6 = _Z6                   # low-pass of H_hat (the first high-pass is the rest)
    lowpass2: V6 = _Z6                  # low-pass of the first high-pass part
    hp_prev: V6 = _Z6                   # last tick's high-pass part (its sign)
    mean_sq: V6 = _Z6                   # windowed mean square of the high-pass part
    crossings: V6 = _Z6                 # windowed sign changes per second
    hold: Tuple[int, int, int, int, int, int] = (0, 0, 0, 0, 0, 0)   # ticks before the axis may act
    primed: bool = False                # False until the first request (the low-pass starts there)
    neutral: bool = False               # latched neutral verdict
    actions: int = 0                    # actions taken so far


@dataclass(frozen=True)
class GuardVerdict:
    """One tick's view. `score` per axis X..N is the public oscillation indicator: 1 at the
    threshold, 0 for a quiet axis (the tune procedure reads it as the first sign of oscillation)."""
    score: V6
    scale: V6                           # Mbar factor per axis in force from the next tick
    neutral: bool = False               # the guard asks for neutral (latched)
    action: Optional[str] = None        # "scale" or "neutral" on the tick it acted, else None
    axis: int = -1                      # the axis it acted on (0..5), else -1
    message: Optional[str] = None       # e.g. "oscillation on roll (K): Mbar at floor 0.03"


def disengaged(state: GuardState) -> GuardState:
    """For a tick in which our wrench does not act (not engaged, failsafe): the detector and a
    neutral latch restart, the Mbar factors are kept (a vehicle that oscillated with a larger
    Mbar does so again after a re-engage)."""
    return GuardState(state.scale, _Z6, _Z6, _Z6, _Z6, _Z6, (0, 0, 0, 0, 0, 0), False, False, state.actions)


def scale_at(p: GuardParams, gain: Optional[float]) -> V6:
    """The available wrench per axis at the pilot gain in force (None: the configured one)."""
    gs = p.gain_scales
    if gain is None or not gs:
        return p.wrench_scale
    if gain <= gs[0][0]:
        return gs[0][1]
    for k in range(1, len(gs)):
        g1, w1 = gs[k]
        if gain <= g1:
            if gain == g1:
                return w1
            g0, w0 = gs[k - 1]
            f = (gain - g0) / (g1 - g0)
            return _t6([w0[i] + f * (w1[i] - w0[i]) for i in range(6)])
    return gs[-1][1]


def update(p: GuardParams, s: GuardState, H_hat: V6, Mbar: V6,
           pilot_gain: Optional[float] = None) -> Tuple[GuardState, GuardVerdict]:
    """One tick: the TDE's H_hat just computed (6), the configured Mbar (for the messages) and
    the pilot gain in force (the score's unit follows it, scale_at) -> the next state and this
    tick's verdict."""
    a_hp, a_w, settle = p.consts
    if not s.primed:
        # the low-pass starts at the first value: the jump from rest is no oscillation
        st = GuardState(s.scale, H_hat, _Z6, _Z6, _Z6, _Z6, s.hold, True, s.neutral, s.actions)
        return st, GuardVerdict(_Z6, s.scale, s.neutral)
    inv_L = 1.0 / p.period_s
    f2 = 2.0 * p.min_frequency_hz      # sign changes per second of an oscillation at that rate
    lp, lp2, hp0, ms, cr, ws = s.lowpass, s.lowpass2, s.hp_prev, s.mean_sq, s.crossings, scale_at(p, pilot_gain)
    lp_n, lp2_n, hp_n = [0.0] * 6, [0.0] * 6, [0.0] * 6
    ms_n, cr_n, score = [0.0] * 6, [0.0] * 6, [0.0] * 6
    for i in range(6):
        # two first-order high-passes in a row (each: the input minus its low-pass)
        h1 = H_hat[i] - lp[i]
        lp_n[i] = lp[i] + a_hp * h1
        hp = h1 - lp2[i]
        lp2_n[i] = lp2[i] + a_hp * hp
        hp_n[i] = hp
        ms_n[i] = ms[i] + a_w * (hp * hp - ms[i])
        c = inv_L if hp * hp0[i] < 0.0 else 0.0
        cr_n[i] = cr[i] + a_w * (c - cr[i])
        if ws[i] > 0.0:
            # squared: a transient's few slow sign changes count for little
            gate = cr_n[i] / f2
            gate = gate * gate if gate < 1.0 else 1.0
            score[i] = math.sqrt(ms_n[i]) / (ws[i] * p.threshold) * gate
    hold = [s.hold[0], s.hold[1], s.hold[2], s.hold[3], s.hold[4], s.hold[5]]
    scale = [s.scale[0], s.scale[1], s.scale[2], s.scale[3], s.scale[4], s.scale[5]]
    neutral, actions = s.neutral, s.actions
    action: Optional[str] = None
    axis = -1
    msg: Optional[str] = None
    for i in range(6):
        if hold[i] > 0:
            hold[i] -= 1
            continue
        if p.mode == "off" or neutral or score[i] < 1.0:
            continue
        # the strongest oscillating axis acts first; one action per tick
        if axis >= 0 and score[i] <= score[axis]:
            continue
        axis = i
    if axis >= 0:
        i = axis
        actions += 1
        if p.mode == "scale" and scale[i] > p.floor:
            new = scale[i] * p.scale_step
            scale[i] = new if new > p.floor else p.floor
            action = "scale"
            msg = (f"oscillation on {AXIS_NAMES[i]} (score {score[i]:.1f}): Mbar "
                   f"{Mbar[i] * s.scale[i]:.3g} -> {Mbar[i] * scale[i]:.3g}")
            # a fresh look at the new Mbar after settle_s: the old oscillation's memory goes
            hold[i] = settle
            ms_n[i] = 0.0
            cr_n[i] = 0.0
        else:
            neutral = True
            action = "neutral"
            msg = (f"oscillation on {AXIS_NAMES[i]} (score {score[i]:.1f}): "
                   + (f"Mbar at floor {Mbar[i] * scale[i]:.3g}" if p.mode == "scale" else "guard neutral"))
    st = GuardState(_t6(scale), _t6(lp_n), _t6(lp2_n), _t6(hp_n), _t6(ms_n), _t6(cr_n),
                    (hold[0], hold[1], hold[2], hold[3], hold[4], hold[5]), True, neutral, actions)
    return st, GuardVerdict(_t6(score), st.scale, neutral, action, axis, msg)

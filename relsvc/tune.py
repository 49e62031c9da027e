"""Remark 5 of the paper as a procedure: find Mbar on the vehicle itself.

The paper (Remark 5): "the elements of Mbar can be tuned by gradually increasing them from
sufficiently small values until satisfactory tracking performance is achieved". A too large
Mbar breaks Theorem 1 (||I - M^-1 Mbar|| < 1, M the inertia the thrusters really move against)
and the loop limit-cycles; a too small one tracks sluggishly but stays stable. So, while the
vehicle keeps station relative to the object with a small excitation on every axis (the
`excite` reference):

0. first an identification flight (`identify_s`, at the starting Mbar below): relsvc.identify
   on its log gives the vehicle's M_eff per axis, the estimator's twist filter predicts with
   it from then on (StepInputs.model_inertia), and the configured Mbar is scaled by
   M_eff / [model] M (identified_start): the procedure below then works on the vehicle's
   scale, not the model's;
1. every axis starts at `start_fraction` (10 %) of the configured Mbar;
2. each stage flies `settle_s`, then measures each axis' tracking error (RMS of the
   controller's own error in {C}, eq. 27's Cx_e) over `measure_s`;
3. after a stage an axis is raised by `raise_factor` (up to `ceiling_factor` times the
   configured value) as long as its error is no worse than `worsen_max` above the best stage
   so far (a plateau of a noisy error is no reason to stop). Once an axis tracks well (its
   best error at most `satisfied` of its first stage's: Remark 5's "satisfactory tracking"),
   an error that grew more than that is measured once more at the same Mbar; still worse,
   the axis goes back to its best stage's value and is done. Before that, the errors of the
   first stages at a few percent of Mbar are dominated by the other axes' sluggishness
   (sway and roll, surge and pitch couple): a worse stage there is no reason to stop. The
   axes share thrusters (the Heavy's vertical four make heave, roll and pitch), so a stage
   in which any axis backed off judges none: it is flown again. An axis whose M_eff the
   identification measured has a floor, `identified_floor` of its configured value scaled
   to that M_eff: below it a worse error is the other axes' (they are being raised in the
   same stages and share the thrusters), so the axis rises on, and a worse error above it
   sets it back to its best stage's value or the floor, whichever is higher. The floor is
   the configured ratio Mbar / M on the vehicle's own inertia (10 / 26 on the Heavy's heave:
   Theorem 1's norm 0.62), which the identification measured within a few percent;
4. at the first sign of an oscillation on an axis (the stability guard's score reaching
   `sign_score` of its threshold, relsvc/core/guard.py), that axis drops at once to
   `backoff` times the Mbar that showed it (by default the stage before, which flew without a
   sign: a gain margin of 1.5 over the first sign) and is done;
5. done when every axis is, or after `max_s`.

Pure: no clock, no I/O. The daemon (relsvc tune, dry-run --tune) and the offline runner
(tools/table1.py --tune) call `observe` once per engaged tick with the tick's time and
outputs, and give the next tick `Mbar` as its input (StepInputs.Mbar), so the log holds
every tick's Mbar and the replay repeats the procedure bit for bit.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

AXES = ("x", "y", "z", "roll", "pitch", "yaw")


@dataclass(frozen=True)
class TuneSettings:
    start_fraction: float = 0.1     # Mbar starts at this fraction of the configured values
    raise_factor: float = 1.5       # an improving axis' Mbar is multiplied by this each stage
    ceiling_factor: float = 3.0     # ... never past this many times the configured value
    # first sign of oscillation: this times the Mbar that showed it; 1 / raise_factor is the
    # stage before, flown whole without a sign (a gain margin of 1.5 over the first sign, itself
    # at sign_score of the guard's threshold)
    backoff: float = 2.0 / 3.0
    worsen_max: float = 0.5         # an axis stops rising once its error is twice in a row this much above its best
    satisfied: float = 0.5          # ... and only once its best is at most this share of its first stage's
    sign_score: float = 0.5         # the guard's score (1 = its threshold) read as a first sign
    # an identified axis is not stopped by, nor set back below, a worse error under this share
    # of its scaled configured value (identified_start; an oscillation still backs it off)
    identified_floor: float = 1.0
    approach_s: float = 6.0         # the first stage's extra time: reach the reference
    settle_s: float = 2.0           # each stage: after a change of Mbar, before measuring
    measure_s: float = 6.0          # ... then the error is measured this long (whole excitation periods)
    max_s: float = 170.0            # the whole procedure (under 3 minutes with the approach)
    # first, an identification flight this long at the starting Mbar (relsvc.identify: M_eff,
    # identified_start); the Tuner itself then has max_s - identify_s. 0: none
    identify_s: float = 30.0
    # identify's tries (again while the flight was too broken up by telemetry gaps) may take
    # this long, the vehicle keeping station; then the configured values stay
    identify_wait_s: float = 60.0

    def remark5(self) -> "TuneSettings":
        """The settings of the Tuner that follows the identification flight."""
        if self.identify_s >= self.max_s:
            raise ValueError(f"tune.identify_s: {self.identify_s!r} leaves no time of max_s {self.max_s!r}")
        return replace(self, max_s=self.max_s - self.identify_s, identify_s=0.0)

    def __post_init__(self) -> None:
        checks = (("start_fraction", 0 < self.start_fraction <= 1), ("raise_factor", self.raise_factor > 1),
                  ("ceiling_factor", self.ceiling_factor >= 1), ("backoff", 0 < self.backoff < 1),
                  ("worsen_max", self.worsen_max >= 0), ("satisfied", 0 < self.satisfied <= 1),
                  ("sign_score", self.sign_score > 0), ("identified_floor", 0 <= self.identified_floor <= 1),
                  ("approach_s", self.approach_s >= 0), ("settle_s", self.settle_s >= 0),
                  ("measure_s", self.measure_s > 0), ("max_s", self.max_s > 0),
                  ("identify_s", self.identify_s >= 0), ("identify_wait_s", self.identify_wait_s > 0))
        for name, ok in checks:
            if not ok:
                raise ValueError(f"tune.{name}: out of range ({getattr(self, name)!r})")


class Tuner:
    """The procedure's state. `Mbar` is the diagonal for the next tick; `done` once every axis
    is decided; `result()` the outcome."""

    def __init__(self, configured_Mbar, settings: TuneSettings = TuneSettings(), identified=(False,) * 6):
        """`identified`: per axis, whether configured_Mbar was scaled to the vehicle's
        identified M_eff (identified_start): those axes get the floor."""
        if len(configured_Mbar) != 6 or not all(math.isfinite(v) and v > 0 for v in configured_Mbar):
            raise ValueError(f"configured Mbar must be 6 positive numbers, got {list(configured_Mbar)}")
        if len(identified) != 6:
            raise ValueError(f"identified must be 6 flags, got {list(identified)}")
        self.settings = s = settings
        self.configured = tuple(float(v) for v in configured_Mbar)
        self.floor = [v * s.identified_floor if bool(f) else 0.0 for v, f in zip(self.configured, identified)]
        self.Mbar = [v * s.start_fraction for v in self.configured]
        self.ceiling = [v * s.ceiling_factor for v in self.configured]
        self.rising = [True] * 6
        self.doubt = [False] * 6         # worse than the best at the last stage: measured again
        self.why = [""] * 6
        self.best_rmse = [math.inf] * 6
        self.first_rmse = [math.inf] * 6
        self.best_Mbar = list(self.Mbar)
        self.history: list = []          # per stage: (Mbar, rmse) of every axis
        self.stage = 0
        self.done = False
        self.aborted: str | None = None
        self._t0: float | None = None
        self._stage_t0 = 0.0
        self._sq = [0.0] * 6
        self._n = 0
        self._t = 0.0
        self._backed_off = False         # an axis backed off in this stage

    # -- per tick ---------------------------------------------------------------------------
    def observe(self, t: float, Cx_e, score) -> None:
        """One engaged tick: its time [s], the tracking error in {C} (6, eq. 27) and the
        guard's score per axis (6; None while it runs no detector)."""
        if self.done:
            return
        if self._t0 is None:
            self._t0 = self._stage_t0 = t
        self._t = t - self._t0
        s = self.settings
        if score is not None:
            for i in range(6):
                if self.rising[i] and score[i] >= s.sign_score:
                    self._back_off(i, float(score[i]))
        elapsed = t - self._stage_t0
        length = (s.approach_s if self.stage == 0 else 0.0) + s.settle_s + s.measure_s
        if Cx_e is not None and elapsed >= length - s.measure_s:
            for i in range(6):
                self._sq[i] += float(Cx_e[i]) ** 2
            self._n += 1
        if elapsed >= length:
            self._end_stage(t)
        if not self.done and self._t >= s.max_s:
            for i in range(6):
                if self.rising[i]:
                    back = max(self.best_Mbar[i], self.floor[i])
                    self._decide(i, back, f"time up ({s.max_s:g} s): kept " + (
                        f"the best {back:.4g}" if back == self.best_Mbar[i] else f"the identified floor {back:.4g}"))
            self.done = True

    def abort(self, reason: str) -> None:
        """A failsafe or a disengage ended the flight: no recommendation."""
        if not self.done:
            self.aborted = reason
            self.done = True

    # -- decisions --------------------------------------------------------------------------
    def _decide(self, i: int, value: float, why: str) -> None:
        self.Mbar[i] = value
        self.rising[i] = False
        self.why[i] = why

    def _back_off(self, i: int, score: float) -> None:
        at = self.Mbar[i]
        self._decide(i, self.settings.backoff * at,
                     f"oscillation at {at:.4g} (guard score {score:.2f}): backed off to "
                     f"{self.settings.backoff * at:.4g}")
        self.best_Mbar[i] = self.Mbar[i]
        self._backed_off = True

    def _end_stage(self, t: float) -> None:
        s = self.settings
        rmse = [math.sqrt(q / self._n) if self._n else math.nan for q in self._sq]
        self.history.append((tuple(self.Mbar), tuple(rmse)))
        for i in range(6):
            if not self.rising[i] or self._backed_off:
                continue
            if math.isinf(self.first_rmse[i]):     # the first stage judged
                self.first_rmse[i] = rmse[i]
            if rmse[i] < self.best_rmse[i]:
                self.best_rmse[i], self.best_Mbar[i] = rmse[i], self.Mbar[i]
            tracking = self.best_rmse[i] <= s.satisfied * self.first_rmse[i]
            if tracking and rmse[i] > (1.0 + s.worsen_max) * self.best_rmse[i] and self.Mbar[i] >= self.floor[i]:
                if self.doubt[i]:
                    back = max(self.best_Mbar[i], self.floor[i])
                    self._decide(i, back, f"tracking worse at {self.Mbar[i]:.4g}: back to the "
                                 + (f"best, {back:.4g}" if back == self.best_Mbar[i] else
                                    f"identified floor, {back:.4g} (the best stage: {self.best_Mbar[i]:.4g})"))
                self.doubt[i] = True
            elif self.Mbar[i] >= self.ceiling[i]:
                self._decide(i, self.Mbar[i], f"ceiling {self.ceiling[i]:.4g} reached")
            else:
                self.doubt[i] = False
                self.Mbar[i] = min(self.Mbar[i] * s.raise_factor, self.ceiling[i])
        self._backed_off = False
        self.stage += 1
        self._stage_t0 = t
        self._sq = [0.0] * 6
        self._n = 0
        self.done = not any(self.rising)

    # -- reports ----------------------------------------------------------------------------
    def progress(self) -> str:
        left = sum(self.rising)
        return (f"tune: {self._t:5.1f} s, stage {self.stage + 1}, Mbar "
                f"[{', '.join(f'{v:.3g}' for v in self.Mbar)}], {left} of 6 axes still rising")

    def result(self) -> dict:
        return {"Mbar": [float(v) for v in self.Mbar], "configured_Mbar": list(self.configured),
                "axes": {a: self.why[i] or "undecided" for i, a in enumerate(AXES)},
                "stages": [{"Mbar": list(m), "rmse": list(r)} for m, r in self.history],
                "elapsed_s": self._t, "aborted": self.aborted}


def identified_start(configured_Mbar, configured_M, M_eff) -> tuple[tuple, tuple]:
    """(the configured Mbar scaled to the vehicle, the twist filter's inertia) once its M_eff
    is identified (None on an axis identify could not tell: the configured values stay). Both
    configured values were chosen for the model vehicle [model] M; a vehicle whose thrusters
    move it three times harder needs both three times smaller, so Remark 5 starts from its
    start_fraction of Mbar * M_eff / M, and never past its ceiling of that."""
    M = tuple(float(c) if m is None else float(m) for m, c in zip(M_eff, configured_M))
    return tuple(float(b) * m / float(c) for b, m, c in zip(configured_Mbar, M, configured_M)), M


def toml_fragment(Mbar) -> str:
    """The chosen Mbar as lines to paste into a configuration."""
    return "[controller]\nMbar = [" + ", ".join(f"{v:.4g}" for v in Mbar) + "]\n"

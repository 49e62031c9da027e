"""When the control loop's ticks run, so that helper threads can keep off the GIL meanwhile.

Python runs one thread at a time. A helper (the MAVLink reader) woken by data while a tick runs
asks for the GIL, and after the switch interval the interpreter takes it from the loop: the
tick then waits for the helper's parsing before it can send. Measured in dry runs: messages
arrive at random phase, a tick holds the CPU 5-7 % of the time, so a few ticks a second paid
0.1-0.5 ms, which is what sets the loop's p99.

The loop announces its schedule (t0, period) and, after each tick, the index of the next one.
A helper asks `until_window(now)`: the time left before the next tick's window opens (the
window opens `margin_s` before the deadline, so that a helper's burst started just before it
ends before the tick starts), and during the window waits in `wait_tick()` (GIL released, no
wake-up) until the loop says the tick is done. Data that arrives during a tick could not have
been used by it anyway; what arrives in the margin waits for the next tick (margin / period of
the samples, 3 % at 0.3 ms and 100 Hz).
"""
from __future__ import annotations

import threading


class LoopPhase:
    def __init__(self, margin_s: float = 3e-4):
        if not margin_s >= 0.0:
            raise ValueError(f"margin_s must be >= 0, got {margin_s!r}")
        self.margin_s = float(margin_s)
        self._cond = threading.Condition()
        self._t0: float | None = None       # None: no loop running, helpers never wait
        self._period = 0.0
        self._next_k = 0

    # -- the loop's side -----------------------------------------------------------------------
    def start(self, t0: float, period_s: float) -> None:
        """The loop ticks at t0 + k * period_s from k = 0 on."""
        with self._cond:
            self._t0, self._period, self._next_k = float(t0), float(period_s), 0
            self._cond.notify_all()

    def done(self, next_k: int) -> None:
        """The tick just finished; the next one is number next_k (ticks may be skipped)."""
        with self._cond:
            self._next_k = next_k
            self._cond.notify_all()

    def stop(self) -> None:
        with self._cond:
            self._t0 = None
            self._cond.notify_all()

    # -- a helper's side -----------------------------------------------------------------------
    def until_window(self, now: float) -> float | None:
        """Seconds until the next tick's window opens (<= 0: it is open, the tick pending or
        running); None when no loop runs."""
        t0 = self._t0
        if t0 is None:
            return None
        return t0 + self._next_k * self._period - self.margin_s - now

    def wait_tick(self, timeout: float) -> bool:
        """Wait until the pending tick is done (or the loop stops); False on timeout (a stalled
        loop must not stall the helper for longer than `timeout`)."""
        with self._cond:
            k = self._next_k
            return self._cond.wait_for(lambda: self._next_k != k or self._t0 is None, timeout)

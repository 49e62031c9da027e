"""Phase-locking the loop's ticks to the autopilot's telemetry.

ArduSub sends the messages of one interval together (its deferred-message buckets), so the
attitude and position the estimator needs arrive once per telemetry period at a fixed phase of
ArduSub's clock, while the 100 Hz ticks run on ours (the service locks to LOCAL_POSITION_NED:
one message, in the attitude's bucket at the default rates). At a random phase a tick uses a sample that is on
average half a telemetry period old (10 ms at 50 Hz) plus transport. Started `lead_s` after
the sample arrives, every tick that follows one uses it fresh (about 1 ms plus transport), and
the others one tick period older: half the mean age, with nothing else changed.

`TelemetryAligner.update(lead_s)` takes, for a tick that got a new sample, how long before
the tick's deadline the sample arrived, and returns how far to move the following deadlines
(positive: later). It acts only while the arrivals keep one phase against the ticks: the
error's phasor is averaged (telemetry at a rate that is no multiple of the tick rate, or with
a jittery transport, averages to a short phasor and is left alone). Each move is at most
`max_step_s`, so a period changes by a few percent of a millisecond, and the controller's L
(eq. 25) by as little. Pure: no clock; the service owns the deadlines.
"""
from __future__ import annotations

import cmath
import math


class TelemetryAligner:
    def __init__(self, period_s: float, lead_s: float = 1e-3, *, max_step_s: float = 5e-5,
                 gain: float = 0.5, smoothing: float = 0.2, coherence: float = 0.7) -> None:
        if not 0.0 <= lead_s < period_s:
            raise ValueError(f"lead {lead_s} s must be in [0, period {period_s} s)")
        self.period_s = period_s
        self.lead_s = lead_s
        self.max_step_s = max_step_s
        self.gain = gain
        self.smoothing = smoothing
        self.coherence = coherence
        self._mean = 0j             # averaged phasor of the phase error
        self.locked = False

    def _wrap(self, x: float) -> float:
        """x into [-period/2, period/2)."""
        p = self.period_s
        return (x + 0.5 * p) % p - 0.5 * p

    def update(self, lead_s: float) -> float:
        """`lead_s`: deadline minus arrival time of the newest sample (it arrived this long
        before the tick). Returns the move of the next deadlines [s]."""
        if not math.isfinite(lead_s):
            return 0.0
        err = self._wrap(self.lead_s - lead_s)           # > 0: ticks should come later
        w = 2.0 * math.pi / self.period_s
        self._mean += self.smoothing * (cmath.exp(1j * w * err) - self._mean)
        self.locked = abs(self._mean) >= self.coherence
        if not self.locked:
            return 0.0
        step = max(-self.max_step_s, min(self.max_step_s, self.gain * cmath.phase(self._mean) / w))
        # the error the next samples will show is smaller by the move: so is its average
        self._mean *= cmath.exp(-1j * w * step)
        return step

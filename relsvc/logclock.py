"""The log's one clock: wall-clock Unix nanoseconds from the loop's monotonic clock.

Every message of a log carries its `log_time` (and `publish_time`) as wall-clock Unix ns, the
convention of Foxglove, ROS and `mcap info`; every record keeps its own `t_ns` on the
monotonic clock (CLOCK_MONOTONIC, what the loop, the links and a dry run's simulator stamp
with), which is what the analysis and the replay use. The two are tied by one offset taken when
the clock is made:

    log_time = t_ns + offset,   offset = wall - monotonic at the start

so the log's times advance exactly as the monotonic clock does and never run backwards. NTP's
gradual corrections slew both clocks alike (adjtime/adjtimex act on CLOCK_MONOTONIC too), so
the offset only drifts when the wall clock is *stepped* (settimeofday, a first NTP sync, the
operator's `date -s`). `step_ns()` measures that drift; the recorder writes an event when it
exceeds STEP_REPORT_NS and the mapping stays as it was: a log never jumps, it is off the new
wall clock by the step, and the event says by how much.
"""
from __future__ import annotations

import time

STEP_REPORT_NS = 10_000_000      # a wall-clock step above 10 ms is reported in the log
_READ_SLACK_NS = 200_000         # a reading pair spread over more than this was preempted: retry


def _pair() -> tuple[int, int] | None:
    """(monotonic, wall) read as close together as this machine allows, or None if the thread
    was preempted between the reads (on a busy 2-core VM: milliseconds)."""
    m0 = time.monotonic_ns()
    w = time.time_ns()
    m1 = time.monotonic_ns()
    if m1 - m0 > _READ_SLACK_NS:
        return None
    return (m0 + m1) // 2, w


class LogClock:
    """Maps monotonic ns (t_ns) to the log's wall-clock Unix ns. `offset_ns` given: that
    mapping (an offline run maps its simulated t = 0 to the time it was written)."""

    def __init__(self, offset_ns: int | None = None):
        if offset_ns is None:
            p = None
            for _ in range(10):
                p = _pair()
                if p is not None:
                    break
            m, w = p if p is not None else (time.monotonic_ns(), time.time_ns())
            offset_ns = w - m
        self.offset_ns = int(offset_ns)
        self._reported_ns = 0            # the step already reported

    def wall_ns(self, t_ns: int) -> int:
        """The log time of monotonic t_ns (call once per tick and give every message of the
        tick the result)."""
        return t_ns + self.offset_ns

    def now_ns(self) -> int:
        return time.monotonic_ns() + self.offset_ns

    def step_ns(self) -> int | None:
        """How far the wall clock now is from the mapping [ns] (positive: stepped forward), or
        None when no clean reading could be taken this time."""
        p = _pair()
        return None if p is None else p[1] - p[0] - self.offset_ns

    def new_step(self) -> int | None:
        """A wall-clock step not reported yet (its total size since the start, ns), else None."""
        s = self.step_ns()
        if s is None or abs(s - self._reported_ns) <= STEP_REPORT_NS:
            return None
        self._reported_ns = s
        return s

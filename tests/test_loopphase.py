"""relsvc.loopphase: the MAVLink reader keeps off the GIL while a tick runs.

The behaviour test runs a real MavlinkLink fed by a real pymavlink peer at 1 kHz beside a
stand-in loop that holds the GIL for 3 ms every 10 ms (a slow tick), with the switch interval
at the daemon's 0.5 ms so that an unruly reader would be let in. It checks where the reader
handled its messages: with the phase, never inside a running tick (and every message still
handled, right after the ticks); without it (the control run), inside ticks too.
"""
import os
import subprocess
import sys
import threading
import time

os.environ["MAVLINK20"] = "1"

import pytest

from relsvc.io.mavlink import LinkSettings, MavlinkLink
from relsvc.loopphase import LoopPhase
from tests.test_mavlink import free_port


SENDER = """
import os, sys, time
os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil
c = mavutil.mavlink_connection(f"udpout:127.0.0.1:{sys.argv[1]}", source_system=1, source_component=1)
while True:
    c.mav.heartbeat_send(12, 3, 81, 19, 3)
    time.sleep(0.001)
"""


def test_window_opens_margin_before_each_deadline_and_moves_on_with_done():
    ph = LoopPhase(margin_s=3e-4)
    assert ph.until_window(5.0) is None                 # no loop: helpers never wait
    ph.start(10.0, 0.01)
    assert ph.until_window(9.0) == pytest.approx(1.0 - 3e-4)
    assert ph.until_window(10.0) == pytest.approx(-3e-4)   # tick 0 pending
    ph.done(1)
    assert ph.until_window(10.001) == pytest.approx(0.009 - 3e-4)
    ph.done(5)                                          # ticks 1..4 skipped (missed deadlines)
    assert ph.until_window(10.0) == pytest.approx(0.05 - 3e-4)
    with pytest.raises(ValueError):
        LoopPhase(margin_s=-1.0)


def test_wait_tick_returns_on_done_on_stop_and_on_timeout():
    ph = LoopPhase()
    ph.start(time.monotonic(), 0.01)
    t0 = time.monotonic()
    assert ph.wait_tick(0.05) is False                  # nobody says done: the timeout
    assert time.monotonic() - t0 >= 0.045
    threading.Timer(0.02, ph.done, args=(1,)).start()
    t0 = time.monotonic()
    assert ph.wait_tick(2.0) is True
    assert time.monotonic() - t0 < 1.0
    threading.Timer(0.02, ph.stop).start()
    assert ph.wait_tick(2.0) is True                    # a stopped loop releases its helpers
    assert ph.until_window(time.monotonic()) is None


def _run_ticks_beside_a_reader(use_phase: bool, n_ticks: int = 60):
    """(handled message times, tick intervals [start, end]) of a stand-in loop beside a link."""
    port = free_port()
    link = MavlinkLink(LinkSettings(connection=f"udpin:127.0.0.1:{port}")).start()
    # the peer in its own process, as the autopilot is: no third thread of ours wants the GIL
    peer = subprocess.Popen([sys.executable, "-c", SENDER, str(port)])
    handled = []
    real_handle = link._handle

    def timed_handle(m, t_rx):
        handled.append(time.monotonic())
        return real_handle(m, t_rx)
    link._handle = timed_handle
    old_switch = sys.getswitchinterval()
    sys.setswitchinterval(0.0005)
    ticks = []
    try:
        time.sleep(0.5)                 # the peer's interpreter starting
        period = 0.01
        t0 = time.monotonic() + 0.02
        ph = LoopPhase()
        if use_phase:
            ph.start(t0, period)
            link.keep_off_ticks(ph)
        for k in range(n_ticks):
            deadline = t0 + k * period                  # the service's wait: sleep, then spin
            time.sleep(max(0.0, deadline - 2e-4 - time.monotonic()))
            while (start := time.monotonic()) < deadline:
                pass
            while time.monotonic() - start < 0.003:     # the tick: 3 ms of Python, GIL held
                pass
            ticks.append((start, time.monotonic()))
            ph.done(k + 1)
        link.keep_off_ticks(None)
        ph.stop()
        n_before = len(handled)
        time.sleep(0.1)
    finally:
        sys.setswitchinterval(old_switch)
        peer.kill()
        peer.wait()
        link.close()
    return handled[:n_before], ticks


def _inside_ticks(handled, ticks, grace_s=1e-3):
    """Messages handled while a tick ran (after the grace a burst begun before it may take)."""
    return sum(1 for h in handled for a, b in ticks if a + grace_s < h < b)


def test_reader_never_handles_a_message_inside_a_tick_with_the_phase():
    handled, ticks = _run_ticks_beside_a_reader(use_phase=True)
    span = [h for h in handled if ticks[0][0] < h < ticks[-1][1]]
    assert len(span) > 200                      # ~600 heartbeats in 0.6 s, all handled
    assert _inside_ticks(span, ticks) == 0, [(round((h - a) * 1e3, 2), i) for h in span
                                             for i, (a, b) in enumerate(ticks) if a < h < b]
    # and they were handled right after each tick: within 1 ms of every tick's end
    after = sum(1 for a, b in ticks[:-1] if any(b <= h < b + 1e-3 for h in span))
    assert after >= 0.8 * (len(ticks) - 1)


def test_control_without_the_phase_the_reader_cuts_into_ticks():
    handled, ticks = _run_ticks_beside_a_reader(use_phase=False)
    # ~180 of the heartbeats arrive during ticks; seen here: 70-75 of them handled inside
    assert _inside_ticks(handled, ticks) >= 5, (len(handled), _inside_ticks(handled, ticks))

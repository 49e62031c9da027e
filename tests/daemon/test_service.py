"""The daemon's loop and state machine against the simulated ArduSub and real zenoh peers on
loopback (no mocks: the real links, the real loop, the real simulator)."""
import json
from dataclasses import replace
import math
import time

import numpy as np
import pytest

from relsvc.logs import LogReader
from relsvc.io.zenoh import encode_pose_stamped
from relsvc.service import NEUTRAL_MANUAL, LoopFigures
from tests.rig import Rig, wait_for


@pytest.fixture
def rig(tmp_path):
    r = Rig(tmp_path)
    yield r
    r.close()


def test_engages_tracks_and_refuses_when_disarmed(rig):
    rig.ready()
    reply = rig.command({"cmd": "engage"})          # the queryable accepts: the loop decides
    assert reply["accepted"]
    wait_for(lambda: any("refused" in m for _, _, m in rig.svc.events), 30.0, "a refusal")
    assert rig.svc.mode == "ready"
    assert any("not armed" in m for _, _, m in rig.svc.events)
    rig.arm_and_engage()
    sent0 = rig.link.sent.get("MANUAL_CONTROL", 0)
    e0 = np.linalg.norm(rig.svc.last_out.terms.Cx_e[:3])
    # at least 2.5 s of commands (at 100 Hz), however long this machine takes to send them, and
    # the error then halved and under 0.1 m: a loaded machine's late ticks may take longer to get
    # there (the error at a fixed count of commands was 0.10-0.11 m on a busy machine)
    def err():
        return float(np.linalg.norm(rig.svc.last_out.terms.Cx_e[:3]))
    wait_for(lambda: rig.link.sent.get("MANUAL_CONTROL", 0) - sent0 > 250 and rig.sim.stats["pilot_accepted"] > 250
             and err() < 0.5 * e0 and err() < 0.1, 60.0, f"tracking: error below 0.1 m and half of {e0:.3f} m")
    assert rig.svc.mode == "engaged"


def test_vehicle_killed_means_failsafe_within_one_tick_of_the_timeout(rig):
    rig.arm_and_engage()
    time.sleep(0.5)
    rig.sim.close()                                 # the vehicle (its TCP end) goes away
    wait_for(lambda: rig.ticks_since("failsafe"), 30.0, "failsafe")
    timeout = rig.cfg.failsafe.telemetry_timeout_s
    period = 1.0 / rig.cfg.controller.rate_hz
    ticks = list(rig.ticks)
    i = next(k for k, (_, mode, _) in enumerate(ticks) if mode == "failsafe")
    # the first tick past the timeout fails safe (or, started over a period late, holds once
    # and the next one does): counted in ticks, not in this machine's milliseconds
    e = next(k for k, (_, mode, _) in enumerate(ticks) if mode == "engaged")
    j = next(k for k in range(e, len(ticks)) if ticks[k][2] is not None and ticks[k][0] - ticks[k][2] > timeout)
    assert i == j or (i == j + 1 and rig.svc._held_late >= 1), (i, j, ticks[j - 1:i + 1])
    now, _, last_rx = ticks[i]
    assert now - last_rx > timeout
    assert "telemetry" in rig.svc.reason


def test_a_late_tick_after_a_stall_of_the_daemon_holds_until_the_reader_has_the_backlog(tmp_path):
    """The loop driven by the test on a clock it sets (no loop thread): a tick that starts 340 ms
    late sees telemetry 350 ms old (the MAVLink reader has not caught up after a stall of the
    daemon) and holds instead of failing safe; the next on-time tick, with the backlog read,
    goes on engaged. A second stall holds while the MAVLink reader has not caught up since it
    began, but never longer than the telemetry timeout. No assertion depends on this machine's speed: the lateness and the
    ages are the ones the test gives the ticks."""
    r = Rig(tmp_path, record=False, loop=False)
    try:
        r.drive(lambda: r.svc.mode == "ready" and r.svc.last_out is not None
                and r.svc.last_out.estimate is not None and r.svc.last_out.estimate.ready,
                20.0, "ready with an object estimate")
        r.link.set_mode("MANUAL")
        r.link.arm()
        r.drive(lambda: r.link.status is not None and r.link.status.armed and r.link.status.mode == "MANUAL",
                10.0, "armed in MANUAL")
        assert r.command({"cmd": "engage"})["accepted"]
        r.drive(lambda: r.svc.mode == "engaged", 10.0, "engaged")
        fresh = lambda: time.monotonic() - min(r.link.attitude.t_rx, r.link.position.t_rx) < 0.05  # noqa: E731
        r.drive(fresh, 10.0, "fresh telemetry")
        t = time.monotonic()
        r.svc.tick(t + 0.35, t + 0.01)                 # 340 ms late, telemetry ~350 ms old
        assert r.svc.mode == "engaged" and r.svc._held_late == 1, r.svc.reason
        held_sent = r.link.sent.get("MANUAL_CONTROL", 0)
        # no tick before the clock reaches the late tick's: the loop's time never goes back
        # (the estimator's vehicle history would hold a tick from the future)
        while time.monotonic() <= t + 0.35:
            time.sleep(0.005)
        r.drive(lambda: time.monotonic() > t + 0.36 and fresh(), 10.0, "telemetry fresh after the stall")
        assert r.svc.mode == "engaged", r.svc.reason   # the next tick judged fresh inputs
        assert r.link.sent.get("MANUAL_CONTROL", 0) > held_sent
        t = time.monotonic()
        r.svc.tick(t + 0.35, t + 0.01)                 # late and old: holds
        # on this clock the reader last caught up before the hold began: still reading its backlog
        r.svc.tick(t + 0.36, t + 0.36)
        assert r.svc._held_late == 3 and r.svc.mode == "engaged", r.svc.reason
        r.svc.tick(t + 0.56, t + 0.56)                 # never longer than the telemetry timeout
        assert r.svc._held_late == 3
        assert r.svc.mode == "failsafe" and "telemetry" in r.svc.reason, r.svc.reason
    finally:
        r.close()


def test_stale_object_sends_neutral(rig):
    rig.arm_and_engage()
    time.sleep(0.5)
    t_off = time.monotonic()
    rig.poses_on = False
    wait_for(lambda: rig.svc.mode == "failsafe" and rig.ticks_since("failsafe"), 30.0, "failsafe")
    waited = time.monotonic() - t_off
    assert "object" in rig.svc.reason
    assert waited > 0.9                             # object_timeout_s = 1.0 (- the last pose's age)
    # the first tick whose object estimate is past the timeout fails safe (or holds once, if late)
    ticks, ages = list(rig.ticks), list(rig.pose_ages)
    i = next(k for k, (_, mode, _) in enumerate(ticks) if mode == "failsafe")
    e = next(k for k, (_, mode, _) in enumerate(ticks) if mode == "engaged")
    j = next(k for k in range(e, len(ages)) if ages[k] is not None and ages[k] > rig.cfg.failsafe.object_timeout_s)
    assert i == j or (i == j + 1 and rig.svc._held_late >= 1), (i, j, ages[j - 1:i + 1])
    wait_for(lambda: rig.svc._neutral_sent > 5, 30.0, "neutral commands")
    assert rig.link.last_command.values == NEUTRAL_MANUAL


def test_pilot_mode_change_disengages_and_nothing_re_engages(rig):
    rig.arm_and_engage()
    time.sleep(0.3)
    rig.link.set_mode("STABILIZE")                  # what the pilot's GCS would do
    wait_for(lambda: rig.svc.mode == "ready", 30.0, "disengaged")
    assert "mode changed" in rig.svc.reason
    time.sleep(0.1)
    n = rig.link.sent.get("MANUAL_CONTROL", 0)
    rig.link.set_mode("MANUAL")
    time.sleep(1.0)
    assert rig.svc.mode == "ready"
    assert rig.link.sent.get("MANUAL_CONTROL", 0) == n     # stopped sending, stays stopped


def _garbage_on_both_links(rig):
    """100 rounds of random bytes on the MAVLink link and malformed poses on zenoh, 20 ms apart:
    (seconds taken, ticks meanwhile, deadlines missed meanwhile)."""
    rig.arm_and_engage()
    rng = np.random.default_rng(0)
    bad = [b"", b"\xff\x00garbage", b'{"t_ns": "x", "frame": "body", "p": [0,0,0], "q": [1,0,0,0]}',
           json.dumps({"t_ns": time.time_ns(), "frame": "body", "p": [float("nan"), 0, 0],
                       "q": [1, 0, 0, 0]}).encode(),
           encode_pose_stamped(time.time_ns(), "base_link", [1, 2, 3], [1, 0, 0, 0])[:30],
           json.dumps({"t_ns": time.time_ns(), "frame": "body", "p": [1, 2], "q": [1, 0, 0, 0]}).encode(),
           json.dumps({"t_ns": time.time_ns(), "frame": "body", "p": [1, 2, 3], "q": [2, 0, 0, 0]}).encode()]
    seq0, misses0 = rig.svc.seq, rig.svc.figures.deadline_misses
    t0 = time.monotonic()
    for k in range(100):
        for cl in list(rig.sim.clients):
            cl.send_bytes(rng.bytes(40))
        rig.zs.put("relsvc/object/pose", bad[k % len(bad)])
        time.sleep(0.02)
    dt = time.monotonic() - t0
    return dt, rig.svc.seq - seq0, rig.svc.figures.deadline_misses - misses0


def test_garbage_on_both_links_is_counted_and_the_loop_goes_on(rig):
    _, ticks, _ = _garbage_on_both_links(rig)
    assert rig.svc.mode == "engaged"
    assert ticks > 20 and rig.svc.errors == 0
    assert rig.link.counters()["garbage_bytes"] > 1000
    rej = rig.zlink.counters()["pose"]
    rejected = rej["rejected"] if "rejected" in rej else rej
    total = sum(v for v in rejected.values() if isinstance(v, int))
    assert total >= 90, rej


@pytest.mark.realtime
def test_garbage_on_both_links_leaves_the_loop_its_rate(rig):
    """On a quiet machine: garbage handled on the loop's path would cost a share of every tick,
    and the rate with it. Misses are not the check: one pause of a VM (30-80 ms, about once a
    minute) alone skips 3-8 deadlines."""
    dt, ticks, misses = _garbage_on_both_links(rig)
    assert ticks >= 0.95 * dt * rig.cfg.controller.rate_hz - 2, (ticks, dt)
    assert misses <= 0.05 * dt * rig.cfg.controller.rate_hz + 2


def test_every_tick_is_logged_and_the_log_reads_back(tmp_path):
    r = Rig(tmp_path)
    try:
        r.arm_and_engage()
        seq0 = r.svc.seq
        wait_for(lambda: r.svc.seq - seq0 > 100, 60.0, "100 engaged ticks")
    finally:
        r.close()
    rd = LogReader(r.log_path)
    ticks = rd.read("/relsvc/tick")
    assert rd.complete
    assert len(ticks) == r.svc.seq
    assert [t["seq"] for t in ticks] == list(range(len(ticks)))
    eng = [t for t in ticks if t["state"] == "engaged"]
    assert len(eng) > 80
    assert all(math.isfinite(v) for t in eng for v in t["tau_req"])
    assert eng[-1]["commands"]["sent_ok"]


class _Exploding:
    """A reference whose sample raises: stands for any bug inside the controller."""
    def sample(self, t):
        raise RuntimeError("boom")


def test_a_controller_error_means_neutral_and_the_loop_goes_on(rig):
    from dataclasses import replace
    rig.arm_and_engage()
    rig.svc.params = replace(rig.svc.params, reference=_Exploding())
    wait_for(lambda: rig.svc.mode == "failsafe", 30.0, "failsafe")
    assert "controller error" in rig.svc.reason and "boom" in rig.svc.reason
    seq = rig.svc.seq
    wait_for(lambda: rig.svc.seq - seq > 20 and rig.svc.errors > 20, 60.0, "20 more ticks")   # still ticking
    assert rig.link.last_command.values == NEUTRAL_MANUAL
    assert rig.svc.errors > 20
    rig.close()
    failed = [t for t in LogReader(rig.log_path).read("/relsvc/tick") if "error" in t]
    assert len(failed) == rig.svc.errors and "boom" in failed[0]["error"]
    assert failed[0]["inputs"]["_type"] == "StepInputs"      # what made it fail, for the replay


def test_foreign_sysid_is_ignored_by_the_vehicle_and_the_daemon_says_which_parameter(tmp_path):
    from dataclasses import replace
    r = Rig(tmp_path, record=False,
            cfg_changes=lambda c: replace(c, mavlink=replace(c.mavlink, source_system=200)))
    try:
        r.arm_and_engage()
        wait_for(lambda: r.link.input_ignored, 30.0, "the link to notice ArduSub ignores us")
        assert r.sim.stats["pilot_accepted"] == 0 and r.sim.stats["pilot_ignored"] > 50
        text = r.svc.status(time.monotonic())["mavlink"]["input_ignored"]
        assert "200" in text and ("MAV_GCS_SYSID" in text or "SYSID_MYGCS" in text), text
        # a new engage is refused with the same words
        r.command({"cmd": "disengage"})
        wait_for(lambda: r.svc.mode == "ready", 30.0, "disengaged")
        r.command({"cmd": "engage"})
        wait_for(lambda: any("refused" in m and "200" in m for _, _, m in r.svc.events), 30.0, "a refusal")
    finally:
        r.close()


def test_loop_figures_percentiles_match_numpy_over_the_ring():
    """The loop's figures (array.array ring, pure-Python percentiles) against numpy's
    percentiles of the same ticks: whole run, a window, and after the ring has wrapped."""
    rng = np.random.default_rng(3)
    f = LoopFigures(capacity=1000)
    rows = rng.normal(size=(2500, 4)) * 1e-3
    rows[rng.random(2500) < 0.05, 2] = math.nan          # ticks that sent nothing
    for r in rows:
        f.add(*r)

    def ref(col, window, qs, scale, fn=lambda a: a):
        a = fn(rows[-window:, col])
        a = a[np.isfinite(a)]
        return [float(v) * scale for v in np.percentile(a, qs)]
    for window, span in ((None, 1000), (500, 500), (10, 10)):
        s = f.summary(window=window)
        assert s["ticks"] == 2500
        exp = {"period_jitter_p99_ms": ref(0, span, [99], 1e3, np.abs)[0],
               "period_jitter_max_ms": ref(0, span, [100], 1e3, np.abs)[0],
               "tick_p50_us": ref(1, span, [50], 1e6)[0], "tick_p99_us": ref(1, span, [99], 1e6)[0],
               "tick_to_send_p99_ms": ref(2, span, [99], 1e3)[0],
               "sample_age_p50_ms": ref(3, span, [50], 1e3)[0], "sample_age_p99_ms": ref(3, span, [99], 1e3)[0]}
        for k, v in exp.items():
            assert s[k] == pytest.approx(v, rel=1e-12, abs=1e-12), (window, k)
    empty = LoopFigures(capacity=8).summary()
    assert empty["ticks"] == 0 and empty["tick_p99_us"] is None


@pytest.mark.realtime
@pytest.mark.parametrize("lead_ms", [1.0, 4.5, None])
def test_ticks_lock_to_the_telemetry_bursts(tmp_path, lead_ms):
    """With align_telemetry the loop moves its deadlines until the simulated ArduSub's 50 Hz
    bucket arrives telemetry_lead_ms before a tick (two leads 3.5 ms apart: whatever the phase
    the start gave, at least one of them had to move); without it (None) nothing moves. The
    loop's period stays 10 ms either way."""
    def changes(cfg):
        c = replace(cfg.controller, align_telemetry=lead_ms is not None,
                    telemetry_lead_ms=1.0 if lead_ms is None else lead_ms)
        return replace(cfg, controller=c)
    r = Rig(tmp_path, record=False, cfg_changes=changes)
    try:
        wait_for(lambda: r.svc.mode == "ready", 30.0, "ready")
        r.link.wait_intervals(10.0)              # the 50 Hz bucket exists (its phase is set now)
        if lead_ms is not None:
            wait_for(lambda: r.svc.aligner.locked, 45.0, "a lock")
            status = r.svc.status(time.monotonic())
            time.sleep(3.0)                      # 50 us a tick at most: a 5 ms move takes ~2 s
        else:
            time.sleep(3.0)
        n0 = len(r.position_rx)
        time.sleep(1.5)
        rows = list(r.position_rx)[n0:]
        shift = None if r.svc.aligner is None else r.svc.phase_s
    finally:
        r.close()
    leads = [now - rx for (now, rx), (_, prev) in zip(rows[1:], rows) if rx is not None and rx != prev]
    periods = np.diff([now for now, _ in rows])
    print(f"\nlead {lead_ms} ms: newest position sample at the tick after it, median "
          f"{np.median(leads) * 1e3:.2f} ms (n {len(leads)}); deadlines moved "
          f"{None if shift is None else round(shift * 1e3, 2)} ms; period median {np.median(periods) * 1e3:.3f} ms")
    assert np.median(periods) == pytest.approx(0.01, abs=2e-4)
    if lead_ms is not None:
        # the lock is on the deadline; a tick starts late by the loop's wake-up, and a burst is
        # stamped late by the reader, here (normal scheduling, the simulator in this process
        # and holding the GIL) by up to ~1.5 ms: with a 1 ms lead some bursts then come just
        # after their tick. So the phase is measured as the aligner measures it, on the circle
        # (a burst 0.5 ms after a tick is a lead of -0.5 ms, not 9.5), by the mean phasor
        ph = np.exp(2j * np.pi * np.asarray(leads) / 0.01)
        lead_circ = (np.angle(ph.mean()) / (2 * np.pi) * 0.01) % 0.01
        print(f"lead on the circle {lead_circ * 1e3:.2f} ms, coherence {abs(ph.mean()):.2f}")
        assert lead_ms * 1e-3 - 1.0e-3 <= lead_circ <= lead_ms * 1e-3 + 1.5e-3
        assert status["telemetry_align"]["locked"] is True
    else:
        assert r.svc.aligner is None and r.svc.phase_s == 0.0

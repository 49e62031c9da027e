"""Commands that repeat or make no sense, against the daemon's real links and loop on
127.0.0.1 (the simulated ArduSub, real zenoh peers): a repeated engage is a no-op, commands
are rate-limited (and counted), a reference beyond the configured limits is refused, and every
hand-back (disengage, mode change, disarm) sends one neutral command before going quiet."""
import json
import math
import time
from dataclasses import replace

import pytest

from relsvc import config as C
from relsvc.dryrun import free_port
from relsvc.logs import LogReader
from relsvc.io.zenoh import CommandLimiter, ZenohLink, open_session
from relsvc.service import NEUTRAL_MANUAL
from tests.rig import Rig, wait_for


def flood(cfg, port: int, cmd: dict, n: int) -> list:
    """n queries from one peer as fast as the replies come: the replies."""
    s = open_session(replace(cfg.zenoh, listen=(), connect=(f"tcp/127.0.0.1:{port}",)))
    try:
        wait_for(lambda: any(r.ok is not None for r in s.get(cfg.zenoh.cmd_key, payload="{}", timeout=2.0)),
                 30.0, "the daemon's queryable")
        out = []
        for _ in range(n):
            for r in s.get(cfg.zenoh.cmd_key, payload=json.dumps(cmd), timeout=10.0):
                if r.ok is not None:
                    out.append(json.loads(r.ok.payload.to_string()))
        return out
    finally:
        s.close()


def test_engage_flood_while_engaged_resets_nothing_and_is_rate_limited(tmp_path):
    """The issue: 1,000 engages while engaged each reset the controller and the reference
    (t_ref back to 0 in 64 of 113 ticks). Now: the few the rate limit lets through are
    "already engaged", t_ref grows by one period every engaged tick, no engaged tick after the
    first is a reset, and the refusals are counted in the status."""
    r = Rig(tmp_path)
    try:
        r.arm_and_engage()
        t_engage = r.svc.t_engage
        seq = r.svc.seq
        wait_for(lambda: r.svc.seq - seq > 20, 30.0, "20 engaged ticks")
        t0 = time.monotonic()
        replies = flood(r.cfg, r.daemon_zenoh_port, {"cmd": "engage"}, 300)
        elapsed = time.monotonic() - t0
        seq = r.svc.seq
        wait_for(lambda: r.svc.seq - seq > 20, 30.0, "20 more ticks")
        assert r.svc.mode == "engaged", r.svc.reason
        assert r.svc.t_engage == t_engage
        z = r.cfg.zenoh
        accepted = [x for x in replies if x["accepted"]]
        limited = [x for x in replies if x.get("rate_limited")]
        print(f"\n300 engages in {elapsed:.2f} s: {len(accepted)} accepted (already engaged), {len(limited)} rate-limited")
        assert len(replies) == 300 and len(accepted) + len(limited) == 300
        assert 1 <= len(accepted) <= z.command_burst + z.command_rate_hz * elapsed + 1, (len(accepted), elapsed)
        assert all("too many commands" in x["error"] for x in limited)
        st = r.svc.status(time.monotonic())
        assert st["zenoh"]["commands"]["rate_limited"] == len(limited)
        already = [m for _, k, m in r.svc.events if "already engaged" in m]
        assert already, r.svc.events[-5:]
    finally:
        r.close()
    ticks = [t for t in LogReader(r.log_path).read("/relsvc/tick") if t["state"] == "engaged"]
    assert len(ticks) > 40
    assert sum(t["reset"] for t in ticks) == 1 and ticks[0]["reset"]
    t_ref = [t["reference"]["t_ref"] for t in ticks]
    assert all(b > a for a, b in zip(t_ref, t_ref[1:])), "t_ref went back"


def test_the_rate_limit_is_per_sender_and_command_with_a_shared_bound():
    """CommandLimiter on a clock the test sets: a burst, then the rate; another sender or
    another command has its own bucket; all of them together are bound by the shared one;
    senders that invent ids do not grow it beyond MAX_SENDERS buckets."""
    lim = CommandLimiter(rate_hz=2.0, burst=3)
    assert [lim.allow("a", "engage", 0.0) for _ in range(4)] == [True, True, True, False]
    assert lim.allow("a", "engage", 0.49) is False and lim.allow("a", "engage", 0.51) is True
    lim = CommandLimiter(rate_hz=2.0, burst=3)
    assert lim.allow("a", "engage", 0.0) and lim.allow("b", "engage", 0.0) and lim.allow("a", "reference", 0.0)
    assert not lim.allow("c", "engage", 0.0)            # the shared bucket: 3 in the burst, all senders
    n = sum(lim.allow(f"id{k}", "engage", 10.0 + k) for k in range(1000))
    assert n == 1000                                     # one a second: within the rate
    assert len(lim._buckets) <= CommandLimiter.MAX_SENDERS + 1


@pytest.mark.parametrize("params, why", [
    ({"kind": "hold", "params": {"P_m": [1e9, 0, -1]}}, "failsafe.max_relative_distance_m"),
    ({"kind": "circle", "params": {"radius_m": 1e9}}, "failsafe.max_relative_distance_m"),
    ({"kind": "hold", "params": {"P_m": [20, 0, -1]}}, "reaches 20 m"),
    ({"kind": "circle", "params": {"radius_m": 3.0, "period_s": 5.0}}, "reference.max_speed_m_s"),
    ({"kind": "circle", "params": {"radius_m": 1.0, "period_s": 7.0}}, "reference.max_acceleration_m_s2"),
    ({"kind": "petal", "params": {"amplitude_m": 5.0, "period_s": 20.0}}, "reference.max_speed_m_s"),
])
def test_a_reference_beyond_the_limits_is_refused_by_the_queryable(params, why):
    port = free_port()
    cfg = C.loads(f"[zenoh]\nlisten = ['tcp/127.0.0.1:{port}']")
    link = ZenohLink(cfg.zenoh, reference=cfg.reference, max_distance_m=cfg.failsafe.max_relative_distance_m).open()
    try:
        replies = flood(cfg, port, {"cmd": "reference", **params}, 1)
        assert replies[0]["accepted"] is False and why in replies[0]["error"], replies
        assert replies[0]["error"].startswith(f"reference.{params['kind']}: the path ")
        assert link.take_commands() == []
        # inside the limits (v 0.97 m/s, a 0.47 m/s^2, 2 m away): accepted
        ok = flood(cfg, port, {"cmd": "reference", "kind": "circle", "params": {"radius_m": 2.0, "period_s": 13.0}}, 1)
        assert ok[0]["accepted"] is True, ok
    finally:
        link.close()


def test_a_configured_reference_beyond_the_limits_is_refused_naming_the_key(tmp_path):
    """What run and config check ask (config.preflight); a file alone still parses, so a log
    whose reference is beyond today's limits still replays."""
    def refused(text):
        with pytest.raises(C.ConfigError) as e:
            C.preflight(C.loads(text + f"\n[log]\ndirectory = '{tmp_path}'"))
        return str(e.value)
    hold = "[reference]\nkind = 'hold'\n[reference.hold]\nP_m = [20.0, 0.0, -1.0]"
    assert refused(hold).startswith("reference.hold: the path reaches 20 m from the object, beyond "
                                    "failsafe.max_relative_distance_m = 15")
    assert C.loads(hold).reference.kind == "hold"
    fast = "[reference]\nkind = 'circle'\n[reference.circle]\nperiod_s = 10.0"
    assert refused(fast).startswith("reference.circle: the path needs a speed of 1.88 m/s")
    # a stricter limit refuses the default petal (0.52 m/s), looser ones admit the fast circle
    assert refused("[reference]\nmax_speed_m_s = 0.5").startswith("reference.petal: ")
    assert "reference.max_speed_m_s = 0.5" in refused("[reference]\nmax_speed_m_s = 0.5")
    C.preflight(C.loads(fast.replace("kind = 'circle'", "kind = 'circle'\nmax_speed_m_s = 2.0\n"
                                     "max_acceleration_m_s2 = 1.5") + f"\n[log]\ndirectory = '{tmp_path}'"))
    # only the flown reference at start: the others are checked when commanded
    C.preflight(C.loads(f"[reference.circle]\nradius_m = 100.0\n[log]\ndirectory = '{tmp_path}'"))


def test_the_reference_limits_are_the_analytic_maxima():
    """reference_excess against closed forms: a circle's speed r w and acceleration r w^2, a
    hold's distance |P_m|."""
    from relsvc.core import trajectory
    c = trajectory.Circle(radius_m=2.0, period_s=8.0)
    w = 2 * math.pi / 8.0
    assert C.reference_excess(c, 15.0, 2 * w * 0.999, 10.0) .startswith(f"the path needs a speed of {2 * w:.3g}")
    assert C.reference_excess(c, 15.0, 2 * w * 1.001, 4 * w * w * 1.001) is None
    assert C.reference_excess(c, 15.0, 10.0, 2 * w * w * 0.999).startswith(f"the path needs an acceleration of {2 * w * w:.3g}")
    h = trajectory.Hold(P_m=(3.0, 4.0, 12.0))
    assert C.reference_excess(h, 13.0 * 1.001, 0.1, 0.1) is None
    assert "reaches 13 m" in C.reference_excess(h, 12.9, 0.1, 0.1)


@pytest.mark.parametrize("how", ["mode", "disarm", "disengage"])
def test_every_hand_back_sends_one_neutral_then_nothing(tmp_path, how):
    """The issue: the pilot switched mode while engaged, and the daemon went quiet with
    (1000, 20, 433, 40, 104, -184) still acting. Now the last command of every hand-back is
    one neutral command, and nothing follows it."""
    r = Rig(tmp_path, record=False)
    try:
        r.arm_and_engage()
        wait_for(lambda: r.link.last_command is not None and r.link.last_command.values != NEUTRAL_MANUAL,
                 30.0, "a command that moves the vehicle")
        neutral0 = r.svc._neutral_sent
        if how == "mode":
            r.link.set_mode("STABILIZE")
        elif how == "disarm":
            r.link.disarm()
        else:
            assert r.command({"cmd": "disengage"})["accepted"]
        wait_for(lambda: r.svc.mode in ("ready", "waiting"), 30.0, "handed back")
        n = r.link.sent.get("MANUAL_CONTROL", 0)
        seq = r.svc.seq
        wait_for(lambda: r.svc.seq - seq > 50, 30.0, "50 ticks after")
        assert r.link.last_command.values == NEUTRAL_MANUAL
        assert r.svc._neutral_sent == neutral0 + 1
        assert r.link.sent.get("MANUAL_CONTROL", 0) == n
        if how == "disengage":      # still in MANUAL: the vehicle's thrusters stop on it
            wait_for(lambda: all(abs(p - 1500) <= 5 for p in r.sim.servo_pwm), 30.0,
                     f"neutral thrusters (servos {list(r.sim.servo_pwm)})")
    finally:
        r.close()

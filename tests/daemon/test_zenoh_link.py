"""relsvc.io.zenoh with real zenoh sessions, peer to peer on 127.0.0.1, multicast off."""
import json
import math
import threading
import time

import numpy as np
import pytest
import zenoh

from relsvc.config import ZenohConfig, loads
from relsvc.core import trajectory
from relsvc.io.zenoh import (PosePublisher, ZenohError, ZenohLink, encode_pose_json, open_session,
                             rmw_zenoh_key)

from test_zenoh_decode import ros_bytes
from relsvc.dryrun import free_port
from tests.waits import poll

TIMEOUT = 30.0


def wait_until(pred, timeout=TIMEOUT, step=0.01):
    return poll(pred, timeout, step)


@pytest.fixture
def pair():
    """The daemon's link listening on a fresh port, and a peer session connected to it."""
    port = free_port()
    cfg = ZenohConfig(listen=(f"tcp/127.0.0.1:{port}",),
                      pose_keys=("relsvc/object/pose", "diver/pose",
                                 rmw_zenoh_key("/diver/pose", "*", "*")))
    link = ZenohLink(cfg, reference=loads("").reference).open()
    peer = open_session(ZenohConfig(connect=(f"tcp/127.0.0.1:{port}",)))
    try:
        yield link, peer
    finally:
        peer.close()
        link.close()


def now_ns():
    return time.time_ns()


def wait_connected(link, peer):
    """Publish a valid pose until the link has it: subscriptions propagate asynchronously."""
    pub = peer.declare_publisher("relsvc/object/pose")
    n0 = link.poses.counters()["accepted"]
    ok = wait_until(lambda: pub.put(encode_pose_json(now_ns(), "body", [0, 0, 0], [1, 0, 0, 0]))
                    or link.poses.counters()["accepted"] > n0, step=0.02)
    assert ok, "the peer never reached the link"
    return pub


def test_json_and_ros2_poses_arrive(pair):
    link, peer = pair
    wait_connected(link, peer)
    # JSON from the README's publisher helper
    pp = PosePublisher(peer, "relsvc/object/pose", "json")
    time.sleep(0.25)                         # newer than the connection check's sample, even 0.2 s old
    t = now_ns() - 200_000_000
    pp.put(t, "body", [1.0, -2.0, 3.5], [1, 0, 0, 0])
    s = wait_until(lambda: (lambda x: x if x is not None and x.p[0] == 1.0 else None)(link.latest_pose()))
    assert s is not None, link.poses.counters()
    assert s.frame == "body" and list(s.p) == [1.0, -2.0, 3.5]
    assert 0.2 <= s.t_rx - s.t <= 5.0        # the 0.2 s age carried over from the wall clock
    # ROS 2 PoseStamped, bridge key, bytes from the independent serializer
    t = now_ns()
    c, sn = math.cos(0.3), math.sin(0.3)
    peer.put("diver/pose", ros_bytes(t // 10**9, t % 10**9, "map_ned", (7.0, 8.0, 9.0), (0, 0, sn, c)))
    s = wait_until(lambda: (lambda x: x if x is not None and x.p[0] == 7.0 else None)(link.latest_pose()))
    assert s.frame == "world"
    np.testing.assert_allclose(s.q, [c, 0, 0, sn])
    # rmw_zenoh key with its domain and type hash
    t = now_ns()
    peer.put(rmw_zenoh_key("/diver/pose", 0),
             ros_bytes(t // 10**9, t % 10**9, "base_link", (11.0, 0, 0), (0, 0, 0, 1)),
             encoding=zenoh.Encoding.APPLICATION_CDR)
    s = wait_until(lambda: (lambda x: x if x is not None and x.p[0] == 11.0 else None)(link.latest_pose()))
    assert s.frame == "body"
    # our CDR publisher helper
    pp = PosePublisher(peer, "diver/pose", "cdr")
    pp.put(now_ns(), "world", [12.0, 0, 0], [1, 0, 0, 0])
    s = wait_until(lambda: (lambda x: x if x is not None and x.p[0] == 12.0 else None)(link.latest_pose()))
    assert s.frame == "world"
    assert link.poses.counters()["by_format"]["cdr"] >= 3


def test_garbage_is_counted_and_rejected(pair):
    link, peer = pair
    pub = wait_connected(link, peer)
    before = link.poses.counters()
    bad = [b"", b"\x00\x01\x00\x00\x01", b"garbage\xff", b"{\"t_ns\": ", b'{"t_ns": "x", "frame": "body", "p": [0,0,0], "q": [1,0,0,0]}',
           json.dumps({"t_ns": now_ns(), "frame": "body", "p": [float("nan"), 0, 0], "q": [1, 0, 0, 0]}).encode(),
           json.dumps({"t_ns": now_ns(), "frame": "body", "p": [0, 0], "q": [1, 0, 0, 0]}).encode(),
           json.dumps({"t_ns": now_ns(), "frame": "body", "p": [0, 0, 0], "q": [3, 0, 0, 0]}).encode(),
           encode_pose_json(now_ns() - 60 * 10**9, "body", [0, 0, 0], [1, 0, 0, 0])]
    for b in bad:
        pub.put(b)
    # a last valid sample: the link handles one publisher's samples in order, so once it is in,
    # everything before it has been judged
    pub.put(encode_pose_json(now_ns(), "world", [42.0, 0, 0], [1, 0, 0, 0]))
    assert wait_until(lambda: link.latest_pose() is not None and link.latest_pose().p[0] == 42.0)
    after = link.poses.counters()
    assert after["rejected_total"] - before["rejected_total"] == len(bad)
    got = {k: after["rejected"].get(k, 0) - before["rejected"].get(k, 0) for k in after["rejected"]}
    assert got == {"empty": 1, "wrong_size": 2, "unknown_format": 1, "malformed": 1, "wrong_type": 1,
                   "non_finite": 1, "non_unit_quaternion": 1, "stale": 1}
    assert after["rejected"].get("internal", 0) == 0


def test_callbacks_keep_up_with_a_burst(pair):
    """1000 poses as fast as possible: the callback only decodes and stores; print its cost."""
    link, peer = pair
    pub = wait_connected(link, peer)
    time.sleep(0.3)                          # so that the burst is newer than the connection check
    n0 = link.poses.counters()["accepted"]
    r0 = link.poses.counters()["rejected_total"]
    t0 = time.perf_counter()
    base = now_ns() - 200_000_000            # 100 us apart, all in the past and fresh
    for i in range(1000):
        pub.put(encode_pose_json(base + i * 100_000, "body", [float(i), 0, 0], [1, 0, 0, 0]))
    assert wait_until(lambda: link.latest_pose().p[0] == 999.0), link.poses.counters()
    dt = time.perf_counter() - t0
    c = link.poses.counters()
    print(f"\n1000 poses in a burst: {c['accepted'] - n0} accepted, {c['rejected_total'] - r0} rejected, "
          f"{dt * 1e3:.0f} ms until the last was stored")
    # every sample judged once; the newest one is what the loop sees
    assert c["accepted"] - n0 + c["rejected_total"] - r0 <= 1000
    assert c["rejected_total"] - r0 == c["rejected"].get("out_of_order", 0)


def test_status_published(pair):
    link, peer = pair
    got = []
    sub = peer.declare_subscriber("relsvc/status", lambda s: got.append(json.loads(s.payload.to_bytes())))
    try:
        link.set_status({"state": "ready", "ages_s": {"object": 0.01}, "bad": float("nan")})
        assert wait_until(lambda: len(got) >= 1)
        t0 = time.monotonic()
        n0 = len(got)
        link.set_status({"state": "engaged", "seq": 2})
        assert wait_until(lambda: got and got[-1].get("state") == "engaged")
        assert wait_until(lambda: len(got) - n0 >= 2)        # published again and again, not once
        rate = (len(got) - n0) / (time.monotonic() - t0)
        print(f"\nstatus rate {rate:.1f} Hz (configured 10)")
        assert got[0]["state"] == "ready" and got[0]["bad"] is None     # NaN -> null: valid JSON
        assert got[-1] == {"state": "engaged", "seq": 2}
        link.set_status({"oops": object()})     # a service bug: counted, the thread goes on
        assert wait_until(lambda: link.counters()["status_errors"] > 0)
        link.set_status({"state": "ready"})
        assert wait_until(lambda: got[-1] == {"state": "ready"})
    finally:
        sub.undeclare()


def test_liveliness_token(pair):
    link, peer = pair
    events = []
    sub = peer.liveliness().declare_subscriber("relsvc/alive/**", lambda s: events.append((str(s.key_expr), s.kind)),
                                               history=True)
    try:
        assert wait_until(lambda: ("relsvc/alive/rov1", zenoh.SampleKind.PUT) in events)
        keys = [str(r.ok.key_expr) for r in peer.liveliness().get("relsvc/alive/**", timeout=2.0) if r.ok]
        assert keys == ["relsvc/alive/rov1"]
        link.close()            # the daemon goes away: peers see it at once
        assert wait_until(lambda: ("relsvc/alive/rov1", zenoh.SampleKind.DELETE) in events)
    finally:
        sub.undeclare()


def ask(peer, selector, payload=None):
    replies = list(peer.get(selector, payload=None if payload is None else json.dumps(payload), timeout=TIMEOUT))
    assert len(replies) == 1, replies
    r = replies[0]
    assert r.ok is not None
    return json.loads(r.ok.payload.to_bytes())


def test_commands_enqueue_and_reply(pair):
    link, peer = pair
    wait_connected(link, peer)
    assert wait_until(lambda: list(peer.get("relsvc/cmd", payload=json.dumps({"cmd": "nothing"}), timeout=1.0)))
    link.take_commands()
    r = ask(peer, "relsvc/cmd", {"cmd": "engage"})
    assert r["accepted"] is True and r["cmd"] == "engage"
    r2 = ask(peer, "relsvc/cmd?cmd=disengage")                        # selector form, no payload
    assert r2["accepted"] is True and r2["id"] == r["id"] + 1
    r3 = ask(peer, "relsvc/cmd", {"cmd": "reference", "kind": "circle", "params": {"radius_m": 4.0}})
    assert r3["accepted"] is True and r3["kind"] == "circle"
    cmds = link.take_commands()
    assert [c.cmd for c in cmds] == ["engage", "disengage", "reference"]
    assert cmds[2].reference == trajectory.Circle(radius_m=4.0)
    assert link.take_commands() == []
    # refusals say why, and enqueue nothing
    for payload, why in [({"cmd": "launch"}, "unknown command 'launch'"),
                         ({"cmd": "reference", "kind": "spiral"}, "reference.kind"),
                         ({"cmd": "reference", "kind": "hold", "params": {"P_m": [1, 2]}},
                          "reference.hold.P_m: expected 3 numbers"),
                         ({"cmd": "reference"}, "'kind' is required"),
                         ([1, 2], "must be a JSON object")]:
        r = ask(peer, "relsvc/cmd", payload)
        assert r["accepted"] is False and why in r["error"], r
    r = list(peer.get("relsvc/cmd", payload=b"{not json", timeout=TIMEOUT))[0]
    assert "not JSON" in json.loads(r.ok.payload.to_bytes())["error"]
    assert link.take_commands() == []
    assert link.counters()["commands"]["refused"] >= 6


def test_command_queue_full_refuses_and_concurrent_senders(pair):
    link, peer = pair
    wait_connected(link, peer)
    assert wait_until(lambda: list(peer.get("relsvc/cmd", payload=json.dumps({"cmd": "nothing"}), timeout=1.0)))
    results = []
    lock = threading.Lock()

    def sender():
        for _ in range(10):
            r = ask(peer, "relsvc/cmd", {"cmd": "disengage"})
            with lock:
                results.append(r)

    threads = [threading.Thread(target=sender) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    accepted = [r for r in results if r["accepted"]]
    refused = [r for r in results if not r["accepted"]]
    assert len(results) == 40 and len(accepted) == 32          # the queue holds 32
    assert all("busy" in r["error"] for r in refused)
    cmds = link.take_commands()
    assert sorted(c.id for c in cmds) == sorted(r["id"] for r in accepted)
    assert len({c.id for c in cmds}) == 32


def test_bad_endpoint_is_a_clear_error():
    with pytest.raises(ZenohError, match="cannot open a peer session"):
        ZenohLink(ZenohConfig(listen=("tcp/not-an-address:x",))).open()

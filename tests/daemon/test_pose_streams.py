"""Two pose streams that disagree, against the daemon on loopback (issue 19, "poses that
lie"): a second, well-formed stream 2.2 m from the true one never moves the estimate or a
command beyond what the true one alone gives; it is counted, and its persistence is a failsafe
naming the conflict."""
import math

import numpy as np

from relsvc.core import estimator as E
from relsvc.logs import LogReader
from relsvc.io.zenoh import PosePublisher
from relsvc.service import NEUTRAL_MANUAL
from tests.rig import Rig, wait_for

OFFSET_B = (1.6, -1.2, 1.0)          # in the body frame: 2.2 m


def _impostors(rig):
    """Another publisher on the same key (JSON, stamped 1 ms after each true pose) and one with
    another frame id (CDR, base_link_frd): both the true pose moved by OFFSET_B."""
    json_pub = PosePublisher(rig.zs)
    cdr_pub = PosePublisher(rig.zs, fmt="cdr")
    true_sink = rig.sim.pose_sink
    sent = {"n": 0, "on": False}

    def sink(t_ns, frame, p, q):
        true_sink(t_ns, frame, p, q)
        if sent["on"] and frame == "body":
            fake = [a + b for a, b in zip(p, OFFSET_B)]
            json_pub.put(t_ns + 1_000_000, frame, fake, q)
            cdr_pub.put(t_ns + 2_000_000, frame, fake, q)
            sent["n"] += 2
    rig.sim.pose_sink = sink
    return sent, (json_pub, cdr_pub)


def _dev(t):
    return max(abs(a - b) for a, b in zip(t["commands"]["sent"], NEUTRAL_MANUAL))


def test_a_second_stream_never_moves_a_command_and_its_persistence_is_a_failsafe(tmp_path):
    rig = Rig(tmp_path)
    try:
        sent, pubs = _impostors(rig)
        rig.arm_and_engage()
        seq0 = rig.svc.seq
        wait_for(lambda: rig.svc.seq - seq0 > 400, 60.0, "400 engaged ticks")
        seq_b = rig.svc.seq
        sent["on"] = True
        wait_for(lambda: rig.svc.mode == "failsafe", 60.0, f"failsafe (events {rig.svc.events[-3:]})")
        reason = rig.svc.reason
        wait_for(lambda: rig.svc._neutral_sent > 20, 30.0, "neutral commands")
        gate = E.pose_gate_counts(rig.svc.state.estimator)
        status = rig.svc.status(rig.svc.clock())
        zc = rig.zlink.counters()["pose"]
        assert rig.link.last_command.values == NEUTRAL_MANUAL
    finally:
        for p in pubs:
            p.close()
        rig.close()
    # (a machine stall that starves the true stream can make it a lost lock first: both are
    # the gate's failsafes; the pure tests pin which comes when)
    assert "object pose conflict" in reason or "object lock lost" in reason, reason
    assert sent["n"] > 20 and zc["streams"] == 2          # the daemon took both impostors' poses
    assert gate["outliers"] >= 20 and gate["reacquired"] == 0
    assert status["pose_gate"]["outliers"] >= gate["outliers"] and status["pose_gate"]["fault"]
    ticks = LogReader(rig.log_path).read("/relsvc/tick")
    a = [t for t in ticks if seq0 + 100 <= t["seq"] < seq_b and t["state"] == "engaged"]
    b = [t for t in ticks if t["seq"] >= seq_b and t["state"] == "engaged"]
    assert len(a) > 200 and len(b) > 50, (len(a), len(b))
    # with the impostors the issue saw surge 1000 on the first tick and x, y +-1000 (so did
    # this test without the gate): now no command goes beyond the true stream's alone
    dev_a, dev_b = max(map(_dev, a)), max(map(_dev, b))
    assert dev_b <= dev_a + 50 and dev_b < 1000, (dev_a, dev_b)
    # the object estimate never jumps (the issue: up to 0.8 m per tick)
    pw = np.array([t["estimate"]["p_WC"] for t in a + b])
    assert np.abs(np.diff(pw, axis=0)).max() < 0.02
    assert all(t["commands"]["sent"] == list(NEUTRAL_MANUAL) for t in ticks
               if t["seq"] > seq_b and t["state"] == "failsafe")
    assert math.isfinite(dev_b)

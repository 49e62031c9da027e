"""Oversized payloads on the pose keys (issue 19: 10 MB poses cost the loop deadlines): zenoh
drops what is over its reassembly limit before any callback runs, the callback drops what is
over a pose's size by its length, and the link stays usable. Real sessions on 127.0.0.1; the
hostile peer is a plain zenoh session with zenoh's defaults (shared memory on)."""
import json
import threading
import time

import zenoh

from relsvc.config import ZenohConfig
from relsvc.dryrun import free_port
from relsvc.io.zenoh import MAX_PAYLOAD, RX_MAX_MESSAGE, ZenohLink, encode_pose_json, session_config
from tests.waits import poll

TIMEOUT = 30.0


def test_session_config_sets_zenohs_size_limit():
    c = session_config(ZenohConfig())
    assert json.loads(c.get_json("transport/link/rx/max_message_size")) == RX_MAX_MESSAGE
    # shared memory would hand a whole buffer over without the limit
    assert json.loads(c.get_json("transport/shared_memory/enabled")) is False


class Sleeper(threading.Thread):
    """A loop-like thread: sleeps to 100 Hz deadlines and counts its ticks."""

    def __init__(self):
        super().__init__(daemon=True)
        self.ticks = 0
        self.stop = threading.Event()

    def run(self):
        t = time.monotonic()
        while not self.stop.is_set():
            t += 0.01
            time.sleep(max(0.0, t - time.monotonic()))
            self.ticks += 1


def test_ten_megabyte_poses_never_reach_the_callback():
    port = free_port()
    link = ZenohLink(ZenohConfig(listen=(f"tcp/127.0.0.1:{port}",))).open()
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    c.insert_json5("scouting/multicast/enabled", "false")
    peer = zenoh.open(c)
    sleeper = Sleeper()
    try:
        pub = peer.declare_publisher("relsvc/object/pose")
        n0 = link.poses.counters()["accepted"]
        assert poll(lambda: pub.put(encode_pose_json(time.time_ns(), "body", [0, 0, 0], [1, 0, 0, 0]))
                    or link.poses.counters()["accepted"] > n0, TIMEOUT, 0.02), "the peer never reached the link"
        before = link.poses.counters()
        sleeper.start()
        huge = b"{" + b" " * (10 * 1024 * 1024)         # starts like JSON, 10 MiB
        mid = b"{" + b" " * (2 * MAX_PAYLOAD)            # over a pose's size, under zenoh's limit
        assert MAX_PAYLOAD < len(mid) < RX_MAX_MESSAGE < len(huge)
        for _ in range(5):
            pub.put(huge)
            pub.put(mid)
        # a last valid pose: one publisher's samples are handled in order, so once it is in,
        # everything before it was judged (or dropped by zenoh)
        pub.put(encode_pose_json(time.time_ns(), "world", [42.0, 0, 0], [1, 0, 0, 0]))
        assert poll(lambda: link.latest_pose() is not None and link.latest_pose().p[0] == 42.0,
                    TIMEOUT, 0.01), link.poses.counters()
        after = link.poses.counters()
        sleeper.stop.set()
        sleeper.join(5.0)
        # the mid-size ones that arrived counted by length (zenoh's default congestion control
        # drops a put when the transport's queue is full, which the 10 MiB ones fill on a busy
        # machine: 4 of the 5 arrived there once), the 10 MiB ones never reached the callback
        too_large = after["rejected"].get("too_large", 0) - before["rejected"].get("too_large", 0)
        assert 1 <= too_large <= 5, after
        assert after["rejected_total"] - before["rejected_total"] == too_large
        assert after["rejected"].get("internal", 0) == 0
        assert after["accepted"] > before["accepted"]
        assert sleeper.ticks > 0 and not sleeper.is_alive()
        # still usable: another valid pose arrives
        pub.put(encode_pose_json(time.time_ns(), "world", [43.0, 0, 0], [1, 0, 0, 0]))
        assert poll(lambda: link.latest_pose().p[0] == 43.0, TIMEOUT, 0.01)
    finally:
        sleeper.stop.set()
        peer.close()
        link.close()

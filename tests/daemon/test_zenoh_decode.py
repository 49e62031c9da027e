"""Pose decoding without a network: CDR bytes against mcap_ros2's serializer, the time rule with
controlled clocks, and every kind of bad payload counted under its reason."""
import json
import math
import struct

import numpy as np
import pytest
from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic

from relsvc.config import ZenohConfig, loads
from relsvc.core.so3 import quat_to_R
from relsvc.io.zenoh import (POSE_STAMPED_HASH, REASONS, PoseDecoder, Reject, decode_pose,
                             decode_pose_stamped, encode_pose_json, encode_pose_stamped,
                             rmw_zenoh_key, ros2_bridge_key)

POSE_STAMPED_MSG = """std_msgs/Header header
geometry_msgs/Pose pose
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: geometry_msgs/Pose
Point position
Quaternion orientation
================================================================================
MSG: geometry_msgs/Point
float64 x
float64 y
float64 z
================================================================================
MSG: geometry_msgs/Quaternion
float64 x 0
float64 y 0
float64 z 0
float64 w 1
"""
_ser = serialize_dynamic("geometry_msgs/msg/PoseStamped", POSE_STAMPED_MSG)["geometry_msgs/msg/PoseStamped"]
_des = generate_dynamic("geometry_msgs/msg/PoseStamped", POSE_STAMPED_MSG)["geometry_msgs/msg/PoseStamped"]


def ros_bytes(sec, nanosec, frame_id, p, q_xyzw):
    """The reference encoder: mcap_ros2's dynamic CDR serializer from the .msg text."""
    return bytes(_ser({"header": {"stamp": {"sec": sec, "nanosec": nanosec}, "frame_id": frame_id},
                       "pose": {"position": dict(zip("xyz", p)),
                                "orientation": dict(zip("xyzw", q_xyzw))}}))


WALL0 = 1_765_000_000_000_000_000          # a wall-clock instant (ns)
MONO0 = 5000.0                              # the daemon's monotonic clock at that instant


class Clocks:
    def __init__(self):
        self.mono, self.wall = MONO0, WALL0

    def advance(self, s):
        self.mono += s
        self.wall += int(round(s * 1e9))


def decoder(**over):
    cfg = ZenohConfig(**over)
    clk = Clocks()
    return PoseDecoder(cfg, mono=lambda: clk.mono, wall_ns=lambda: clk.wall), clk


@pytest.mark.parametrize("frame_id", ["map", "base_link", "", "a" * 37, "kamera_ü"])
def test_cdr_encoder_matches_mcap_ros2(frame_id):
    p, q = (1.5, -2.25, 1e-300), (0.1, 0.2, 0.3, math.sqrt(1 - 0.14))   # xyzw
    t_ns = 1_765_000_123_456_789_012
    sec, ns = divmod(t_ns, 10**9)
    ours = encode_pose_stamped(t_ns, frame_id, p, (q[3], q[0], q[1], q[2]))
    assert ours == ros_bytes(sec, ns, frame_id, p, q)
    # and our decoder reads the reference encoder's bytes
    s2, ns2, fid, pos, quat = decode_pose_stamped(ros_bytes(sec, ns, frame_id, p, q))
    assert (s2, ns2, fid, pos, quat) == (sec, ns, frame_id, p, q)
    # and the reference decoder reads ours
    m = _des(ours)
    assert m.header.frame_id == frame_id and m.pose.orientation.w == q[3]


def test_cdr_known_sizes_and_big_endian():
    assert len(ros_bytes(1, 2, "map", (0, 0, 0), (0, 0, 0, 1))) == 76        # reference section 2
    assert len(ros_bytes(1, 2, "base_link", (0, 0, 0), (0, 0, 0, 1))) == 84
    # big-endian XCDR1 built by hand: header 00 00, then the same layout
    fid = b"map\0"
    body = struct.pack(">iII", 7, 8, len(fid)) + fid
    body += b"\0" * (-len(body) % 8)
    be = b"\x00\x00\x00\x00" + body + struct.pack(">7d", 1, 2, 3, 0, 0, 0, 1)
    assert decode_pose_stamped(be) == (7, 8, "map", (1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0))


def test_json_sample_and_time_rule():
    dec, clk = decoder()
    # measured 0.3 s before arrival on the sender's (synchronised) wall clock
    s = dec.on_payload(encode_pose_json(WALL0 - 300_000_000, "body", [1, 2, 3], [1, 0, 0, 0]))
    assert s is not None
    assert s.t_rx == MONO0 and s.t == pytest.approx(MONO0 - 0.3, abs=1e-9)
    assert s.frame == "body"
    np.testing.assert_array_equal(s.p, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(s.q, [1.0, 0.0, 0.0, 0.0])
    assert dec.latest() is s
    # slightly ahead (skew within max_future_s): taken as measured on arrival
    clk.advance(0.01)
    s = dec.on_payload(encode_pose_json(clk.wall + 20_000_000, "world", [0, 0, 1], [0, 1, 0, 0]))
    assert s.t == clk.mono and s.frame == "world"
    # receive-time rule: the stamp only has to be an integer
    dec2, clk2 = decoder(stamp="receive")
    s = dec2.on_payload(encode_pose_json(0, "body", [1, 2, 3], [1, 0, 0, 0]))
    assert s.t == s.t_rx == MONO0


def test_cdr_sample_frame_mapping_and_quaternion_order():
    dec, clk = decoder()
    c = math.cos(0.25)
    t = WALL0 - 100_000_000
    raw = ros_bytes(t // 10**9, t % 10**9, "map_ned", (4, 5, 6), (0, 0, math.sin(0.25), c))
    s = dec.on_payload(raw, "zenoh/bytes")
    assert s.frame == "world" and s.t == pytest.approx(MONO0 - 0.1, abs=1e-9)
    np.testing.assert_allclose(s.q, [c, 0, 0, math.sin(0.25)])      # (x, y, z, w) -> (w, x, y, z)
    clk.advance(0.02)
    raw = ros_bytes(clk.wall // 10**9, clk.wall % 10**9, "base_link_frd", (1, 0, 0), (0, 0, 0, 1))
    assert dec.on_payload(raw, "application/cdr;geometry_msgs/msg/PoseStamped").frame == "body"
    clk.advance(0.02)
    raw = ros_bytes(clk.wall // 10**9, clk.wall % 10**9, "sonar", (1, 0, 0), (0, 0, 0, 1))
    assert dec.on_payload(raw) is None
    assert dec.counters()["rejected"] == {"unknown_frame_id": 1}
    # a site's own mapping from the config file
    cfg = loads('[zenoh.frame_ids]\nsonar = "body"').zenoh
    assert decode_pose(raw, None, dict(cfg.frame_ids)).frame == "body"


def test_ros_axes_are_converted():
    """map (ENU) and base_link (FLU) poses come out in W (NED) and B (FRD); the expected values
    come from the rotation matrices between the conventions, not from the decoder's quaternions."""
    T_enu = np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, -1]])      # ENU -> NED
    T_flu = np.diag([1.0, -1, -1])                              # FLU -> FRD
    rng = np.random.default_rng(3)
    dec, clk = decoder()
    for frame_id, T, frame in (("map", T_enu, "world"), ("odom", T_enu, "world"), ("base_link", T_flu, "body")):
        for _ in range(5):
            clk.advance(0.01)
            p = rng.standard_normal(3)
            q = rng.standard_normal(4)
            q /= np.linalg.norm(q)                              # (x, y, z, w) on the wire
            raw = ros_bytes(clk.wall // 10**9, clk.wall % 10**9, frame_id, tuple(p), tuple(q))
            s = dec.on_payload(raw)
            assert s is not None and s.frame == frame
            np.testing.assert_allclose(s.p, T @ p, atol=1e-12)
            R_in = quat_to_R([q[3], q[0], q[1], q[2]])
            np.testing.assert_allclose(quat_to_R(s.q), T @ R_in, atol=1e-12)
    # an object 2 m north of the origin with the identity attitude in ENU (x_C east): NED x = 2, x_C east
    clk.advance(0.01)
    raw = ros_bytes(clk.wall // 10**9, clk.wall % 10**9, "map", (0.0, 2.0, 0.0), (0, 0, 0, 1))
    s = dec.on_payload(raw)
    np.testing.assert_allclose(s.p, [2, 0, 0], atol=1e-12)
    np.testing.assert_allclose(quat_to_R(s.q) @ [1, 0, 0], [0, 1, 0], atol=1e-12)   # C's x -> east


def test_small_quaternion_error_is_renormalised():
    dec, _ = decoder()
    s = dec.on_payload(encode_pose_json(WALL0, "body", [0, 0, 0], [1.005, 0, 0, 0]))
    assert s is not None and np.linalg.norm(s.q) == pytest.approx(1.0, abs=1e-15)


def good_cdr(**kw):
    a = dict(sec=WALL0 // 10**9, nanosec=WALL0 % 10**9, frame_id="map", p=(1, 2, 3), q=(0, 0, 0, 1))
    a.update(kw)
    return ros_bytes(a["sec"], a["nanosec"], a["frame_id"], a["p"], a["q"])


def j(**kw):
    d = {"t_ns": WALL0, "frame": "body", "p": [1.0, 2.0, 3.0], "q": [1.0, 0.0, 0.0, 0.0]}
    d.update(kw)
    return json.dumps({k: v for k, v in d.items() if v is not KeyError}).encode()


GOOD = good_cdr()
BAD = [
    (b"", "empty"),
    (b"{" + b" " * 5000 + b"}", "too_large"),
    (b"\xff\xfe\x01garbage", "unknown_format"),
    (b"hello world", "unknown_format"),
    (b"{", "malformed"),
    (b"{\"t_ns\": 1, ", "malformed"),
    (b"{\xff\xfe}", "malformed"),
    (b"[1, 2, 3]", "unknown_format"),
    (b" [1]", "unknown_format"),
    (j(t_ns=KeyError), "missing_field"),
    (j(q=KeyError), "missing_field"),
    (j(t_ns="123"), "wrong_type"),
    (j(t_ns=1.5e18), "wrong_type"),
    (j(t_ns=True), "wrong_type"),
    (j(frame=1), "wrong_type"),
    (j(frame="camera"), "bad_frame"),
    (j(p="1,2,3"), "wrong_type"),
    (j(p=[1, "2", 3]), "wrong_type"),
    (j(p=[1, True, 3]), "wrong_type"),
    (j(p=[1, 2]), "wrong_size"),
    (j(q=[1, 0, 0]), "wrong_size"),
    (j(q=[1, 0, 0, 0, 0]), "wrong_size"),
    (j(p=[1, float("nan"), 3]), "non_finite"),
    (j(p=[1, float("inf"), 3]), "non_finite"),
    (b'{"t_ns": 1765000000000000000, "frame": "body", "p": [1e400, 0, 0], "q": [1, 0, 0, 0]}', "non_finite"),
    (b'{"t_ns": 1765000000000000000, "frame": "body", "p": [' + b"9" * 400 + b', 0, 0], "q": [1, 0, 0, 0]}', "non_finite"),
    (j(p=[1e6, 0, 0]), "out_of_range"),
    (j(q=[2, 0, 0, 0]), "non_unit_quaternion"),
    (j(q=[0, 0, 0, 0]), "non_unit_quaternion"),
    (j(t_ns=WALL0 + 10**9), "future"),
    (j(t_ns=WALL0 - 5 * 10**9), "stale"),
    (j(t_ns=0), "stale"),
    (GOOD[:3], "wrong_size"),
    (GOOD[:10], "wrong_size"),
    (GOOD[:18], "wrong_size"),
    (GOOD[:40], "wrong_size"),
    (GOOD[:-1], "wrong_size"),
    (GOOD + b"\0" * 8, "wrong_size"),
    (b"\x00\x07\x00\x00" + GOOD[4:], "bad_encapsulation"),           # XCDR2
    (b"\x00\x01\x00\x00" + struct.pack("<iII", 1, 2, 10**6), "malformed"),
    (b"\x00\x01\x00\x00" + struct.pack("<iII", 1, 2, 0) + b"\0" * 64, "malformed"),
    (GOOD[:19] + b"X" + GOOD[20:], "malformed"),                     # frame_id without its NUL
    (GOOD[:16] + b"\xff\xfe" + GOOD[18:], "malformed"),               # frame_id not UTF-8
    (good_cdr(p=(float("nan"), 0, 0)), "non_finite"),
    (good_cdr(q=(0, 0, 0, float("inf"))), "non_finite"),
    (good_cdr(q=(0, 0, 0, 0.5)), "non_unit_quaternion"),
    (good_cdr(nanosec=1_500_000_000), "out_of_range"),
    (good_cdr(sec=WALL0 // 10**9 - 100), "stale"),
    (good_cdr(sec=WALL0 // 10**9 + 100), "future"),
    (good_cdr(frame_id="sonar"), "unknown_frame_id"),
]


@pytest.mark.parametrize("payload, reason", BAD)
def test_bad_payload_rejected_with_its_reason(payload, reason):
    dec, _ = decoder()
    assert dec.on_payload(payload) is None
    c = dec.counters()
    assert c["rejected"] == {reason: 1}, c
    assert c["accepted"] == 0 and dec.latest() is None
    assert reason in REASONS


def test_json_encoding_header_forces_json():
    with pytest.raises(Reject) as e:
        decode_pose(GOOD, "application/json", {"map": "world"})
    assert e.value.reason == "malformed"


def test_out_of_order_and_newest_kept():
    dec, clk = decoder()
    a = dec.on_payload(encode_pose_json(WALL0 - 50_000_000, "body", [1, 0, 0], [1, 0, 0, 0]))
    b = dec.on_payload(encode_pose_json(WALL0 - 100_000_000, "body", [2, 0, 0], [1, 0, 0, 0]))  # older
    c = dec.on_payload(encode_pose_json(WALL0 - 50_000_000, "body", [3, 0, 0], [1, 0, 0, 0]))   # duplicate
    assert a is not None and b is None and c is None
    assert dec.latest() is a and dec.counters()["rejected"] == {"out_of_order": 2}


def test_random_garbage_never_raises():
    rng = np.random.default_rng(5)
    dec, _ = decoder()
    n = 3000
    for i in range(n):
        k = int(rng.integers(0, 4))
        if k == 0:
            buf = rng.bytes(int(rng.integers(0, 200)))
        elif k == 1:        # a real message with random bytes changed
            b = bytearray(GOOD)
            for _ in range(int(rng.integers(1, 6))):
                b[int(rng.integers(0, len(b)))] = int(rng.integers(0, 256))
            buf = bytes(b)
        elif k == 2:        # truncated at a random length
            buf = GOOD[: int(rng.integers(0, len(GOOD)))]
        else:               # JSON with random bytes changed
            b = bytearray(j())
            b[int(rng.integers(0, len(b)))] = int(rng.integers(0, 256))
            buf = bytes(b)
        dec.on_payload(buf)
    c = dec.counters()
    assert c["accepted"] + c["rejected_total"] == n
    assert c["rejected"].get("internal", 0) == 0, c["last_reject"]


def test_key_expressions():
    assert ros2_bridge_key("/diver/pose") == "diver/pose"
    assert ros2_bridge_key("/diver/pose", "/rov1") == "rov1/diver/pose"
    assert rmw_zenoh_key("/diver/pose") == \
        "0/diver/pose/geometry_msgs::msg::dds_::PoseStamped_/" + POSE_STAMPED_HASH
    assert rmw_zenoh_key("/diver/pose", "*", "*") == "*/diver/pose/geometry_msgs::msg::dds_::PoseStamped_/*"


def test_streams_keep_their_own_order_and_the_loop_takes_every_pose():
    # another key or another frame id is another stream: a newer stamp on one does not make
    # the other's samples out of order (the estimator's gate decides whom to follow)
    from relsvc.io.zenoh import PENDING
    dec, clk = decoder()
    a = dec.on_payload(encode_pose_json(WALL0 - 50_000_000, "body", [1, 0, 0], [1, 0, 0, 0]), key="k1")
    clk.mono += 0.001
    b = dec.on_payload(encode_pose_json(WALL0 - 90_000_000, "body", [2, 0, 0], [1, 0, 0, 0]), key="k2")
    c = dec.on_payload(encode_pose_stamped(WALL0 - 80_000_000, "base_link_frd", [3, 0, 0], [1, 0, 0, 0]),
                       key="k1")
    d = dec.on_payload(encode_pose_json(WALL0 - 60_000_000, "body", [4, 0, 0], [1, 0, 0, 0]), key="k1")
    assert None not in (a, b, c) and d is None
    assert dec.counters()["rejected"] == {"out_of_order": 1} and dec.counters()["streams"] == 3
    assert dec.take() == (a, b, c) and dec.take() == ()
    assert dec.latest() is a                            # the newest measurement of any stream
    for k in range(PENDING + 3):                        # a loop that does not take: bounded, counted
        clk.mono += 0.001
        assert dec.on_payload(encode_pose_json(WALL0 + k, "body", [k, 0, 0], [1, 0, 0, 0]), key="k1")
    got = dec.take()
    assert len(got) == PENDING and got[-1].p[0] == PENDING + 2
    assert dec.counters()["pending_dropped"] == 3

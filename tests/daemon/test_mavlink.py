"""relsvc.io.mavlink against real pymavlink peers on 127.0.0.1 (no mocks).

The peer plays the autopilot's side by hand so each test can send exactly what it needs
(foreign ids, garbage, NaN, a reboot); the full ArduSub behaviour is tested in
test_sim_wire.py against sim/ardusub.py.
"""
import math
import os
import pty
import socket
import time

os.environ["MAVLINK20"] = "1"       # reference sec. 9: before pymavlink.mavutil is first imported

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav2
from pymavlink.generator.mavcrc import x25crc

from relsvc.io.mavlink import BootClock, LinkSettings, MavlinkLink, open_transport
from tests.waits import poll as wait_for

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":     # imported earlier without MAVLINK20
    mavutil.set_dialect("ardupilotmega")


def free_port(kind=socket.SOCK_DGRAM) -> int:
    s = socket.socket(socket.AF_INET, kind)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port




class Peer:
    """A pymavlink endpoint that speaks for (sysid, compid); `recv(type)` collects what the link sent."""

    def __init__(self, url, sysid=1, compid=1):
        self.conn = mavutil.mavlink_connection(url, source_system=sysid, source_component=compid)
        self.got = []

    def heartbeat(self, armed=False, mode=19, status=3, typ=12, autopilot=3):
        self.conn.mav.heartbeat_send(typ, autopilot, 81 | (128 if armed else 0), mode, status)

    def pump(self, dur=0.05):
        end = time.monotonic() + dur
        while time.monotonic() < end:
            m = self.conn.recv_match(blocking=True, timeout=0.01)
            if m is not None and m.get_type() != "BAD_DATA":
                self.got.append(m)

    def wait_msg(self, typ, pred=lambda m: True, timeout=30.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for m in self.got:
                if m.get_type() == typ and pred(m):
                    return m
            self.pump(0.02)
        return None

    def close(self):
        self.conn.close()


@pytest.fixture
def udp_pair():
    """The link listens (udpin, as on BlueOS's GCS Server Link); the peer sends to it."""
    port = free_port()
    link = MavlinkLink(LinkSettings(connection=f"udpin:127.0.0.1:{port}", source_system=200,
                                    heartbeat_period_s=0.2, ack_timeout_s=0.2)).start()
    peer = Peer(f"udpout:127.0.0.1:{port}")
    yield link, peer
    link.close()
    peer.close()


def found(link):
    return link.autopilot_found_t is not None


def test_heartbeat_out_and_autopilot_found(udp_pair):
    link, peer = udp_pair
    peer.heartbeat(armed=True, mode=19, status=4)
    assert wait_for(lambda: link.status is not None)
    st = link.status
    assert st.armed and st.mode == "MANUAL" and st.custom_mode == 19 and st.system_status == 4
    hb = peer.wait_msg("HEARTBEAT")
    assert hb is not None
    assert hb.get_srcSystem() == 200 and hb.get_srcComponent() == 191
    assert hb.type == mav2.MAV_TYPE_ONBOARD_CONTROLLER
    # 1 Hz in production; 5 Hz here (heartbeat_period_s=0.2): they keep coming (the rate is the
    # link's timer's, test_heartbeat_rate_on_a_quiet_machine)
    n0 = sum(1 for m in peer.got if m.get_type() == "HEARTBEAT")
    end = time.monotonic() + 30
    while time.monotonic() < end and sum(1 for m in peer.got if m.get_type() == "HEARTBEAT") - n0 < 3:
        peer.pump(0.05)
    assert sum(1 for m in peer.got if m.get_type() == "HEARTBEAT") - n0 >= 3


@pytest.mark.realtime
def test_heartbeat_rate_on_a_quiet_machine(udp_pair):
    link, peer = udp_pair
    peer.heartbeat(armed=True, mode=19, status=4)
    assert peer.wait_msg("HEARTBEAT") is not None
    n0 = sum(1 for m in peer.got if m.get_type() == "HEARTBEAT")
    peer.pump(0.7)
    n1 = sum(1 for m in peer.got if m.get_type() == "HEARTBEAT")
    assert 2 <= n1 - n0 <= 6


def test_non_ardusub_heartbeat_is_not_an_autopilot(udp_pair):
    link, peer = udp_pair
    peer.heartbeat(typ=2, autopilot=3)          # a quadrotor with our configured ids
    assert wait_for(lambda: link.rejected.get("not_ardusub", 0) >= 1)
    assert not found(link) and link.status is None
    assert any("not ArduSub" in t for _, t in link.diagnostics)
    # telemetry before an ArduSub heartbeat is not accepted either
    peer.conn.mav.attitude_quaternion_send(10, 1, 0, 0, 0, 0, 0, 0)
    assert wait_for(lambda: link.rejected.get("before_heartbeat", 0) >= 1)
    assert link.attitude is None


def test_intervals_requested_and_acks_checked(udp_pair):
    link, peer = udp_pair
    peer.heartbeat()
    seen = {}
    stream = None
    end = time.monotonic() + 30
    while time.monotonic() < end and len(seen) < 4:
        peer.pump(0.02)
        for m in peer.got:
            if m.get_type() == "REQUEST_DATA_STREAM":
                stream = m
            if m.get_type() == "COMMAND_LONG" and m.command == 511 and int(m.param1) not in seen:
                mid = int(m.param1)
                seen[mid] = m.param2
                # answer as ArduSub does for a fast enough interval; SERVO_OUTPUT_RAW denied here
                res = 2 if mid == mav2.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW else 0
                peer.conn.mav.command_ack_send(511, res, 0, 0, 200, 191)
        peer.got = [m for m in peer.got if m.get_type() != "COMMAND_LONG"]
    assert seen == {mav2.MAVLINK_MSG_ID_ATTITUDE: 10000.0, mav2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 10000.0,
                    mav2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 10000.0,
                    mav2.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: 20000.0}
    assert stream is not None and stream.req_stream_id == 2 and stream.req_message_rate == 10 and stream.start_stop == 1
    res = link.wait_intervals(30.0)
    assert res == {"ATTITUDE": "ACCEPTED", "ATTITUDE_QUATERNION": "ACCEPTED",
                   "LOCAL_POSITION_NED": "ACCEPTED", "SERVO_OUTPUT_RAW": "DENIED"}
    assert any("SERVO_OUTPUT_RAW" in t and "DENIED" in t for _, t in link.diagnostics)


def test_unanswered_interval_request_is_retried_then_reported(udp_pair):
    link, peer = udp_pair
    peer.heartbeat()
    res = link.wait_intervals(60.0)
    assert set(res.values()) == {"NO_ACK"}
    peer.pump(1.0)
    tries = [m for m in peer.got if m.get_type() == "COMMAND_LONG" and m.command == 511
             and int(m.param1) == mav2.MAVLINK_MSG_ID_ATTITUDE]
    assert len(tries) == link.settings.request_attempts
    assert len({m.confirmation for m in tries}) == len(tries)


def test_telemetry_only_from_the_configured_autopilot(udp_pair):
    link, peer = udp_pair
    port = int(link.settings.connection.rsplit(":", 1)[1])
    other = Peer(f"udpout:127.0.0.1:{port}", sysid=2, compid=1)
    camera = Peer(f"udpout:127.0.0.1:{port}", sysid=1, compid=100)
    try:
        peer.heartbeat()
        other.heartbeat()
        assert wait_for(lambda: found(link))
        s45 = math.sqrt(0.5)
        other.conn.mav.attitude_quaternion_send(1000, s45, s45, 0, 0, 0, 0, 0)
        camera.conn.mav.attitude_quaternion_send(1000, s45, 0, s45, 0, 0, 0, 0)
        other.conn.mav.local_position_ned_send(1000, 9, 9, 9, 0, 0, 0)
        assert wait_for(lambda: link.rejected.get("foreign_source", 0) >= 4)
        assert link.attitude is None and link.position is None
        assert link.counters()["foreign_sources"] == {"2/1": 3, "1/100": 1}   # 2/1: heartbeat too
        assert any("system 2 component 1" in t for _, t in link.diagnostics)
        peer.conn.mav.attitude_quaternion_send(1000, s45, 0, 0, s45, 0.1, 0.2, 0.3)
        peer.conn.mav.local_position_ned_send(1000, 1, 2, 3, 0.1, 0.2, 0.3)
        assert wait_for(lambda: link.attitude is not None and link.position is not None)
        a, p = link.attitude, link.position
        np.testing.assert_allclose(a.q_WB, [s45, 0, 0, s45], atol=1e-6)
        np.testing.assert_allclose(a.w_B, [0.1, 0.2, 0.3], atol=1e-6)
        np.testing.assert_allclose(p.p_W, [1, 2, 3], atol=1e-6)
        assert a.t <= a.t_rx and p.t <= p.t_rx
    finally:
        other.close()
        camera.close()


def test_bad_samples_are_counted_and_rejected(udp_pair):
    link, peer = udp_pair
    peer.heartbeat()
    assert wait_for(lambda: found(link))
    peer.conn.mav.attitude_quaternion_send(100, float("nan"), 0, 0, 0, 0, 0, 0)
    peer.conn.mav.attitude_quaternion_send(100, 0.5, 0, 0, 0, 0, 0, 0)          # not unit
    peer.conn.mav.attitude_send(100, 0.1, float("inf"), 0, 0, 0, 0)
    peer.conn.mav.local_position_ned_send(100, 0, 0, float("nan"), 0, 0, 0)
    peer.conn.mav.named_value_float_send(100, b"PilotGain", float("nan"))
    assert wait_for(lambda: link.rejected.get("non_finite", 0) >= 3 and link.rejected.get("bad_quaternion", 0) >= 1
                    and link.rejected.get("bad_pilot_gain", 0) >= 1)
    assert link.attitude is None and link.position is None and link.pilot_gain is None
    # in order: a later stamp is taken, an older one afterwards is refused
    peer.conn.mav.attitude_send(300, 0.1, 0.2, 0.3, 0, 0, 0)
    assert wait_for(lambda: link.attitude is not None)
    peer.conn.mav.attitude_send(200, 0.0, 0.0, 0.0, 0, 0, 0)
    assert wait_for(lambda: link.rejected.get("out_of_order", 0) >= 1)
    peer.conn.mav.named_value_float_send(310, b"PilotGain", 0.5)
    assert wait_for(lambda: link.pilot_gain is not None)
    assert link.pilot_gain.value == 0.5


def test_the_quaternion_stream_is_the_attitude_and_attitude_stands_in_when_it_stops(udp_pair):
    """ATTITUDE_QUATERNION feeds the estimator; ATTITUDE (the same estimate on its own schedule,
    here with a later stamp) only after the quaternions stopped for the fallback time."""
    link, peer = udp_pair
    peer.heartbeat()
    assert wait_for(lambda: found(link))
    s45 = math.sqrt(0.5)
    peer.conn.mav.attitude_quaternion_send(1000, s45, 0, 0, s45, 0, 0, 0.3)     # yaw 90 deg
    assert wait_for(lambda: link.attitude is not None)
    peer.conn.mav.attitude_send(1005, 0.0, 0.0, 0.0, 0, 0, 0.7)
    assert wait_for(lambda: link.received.get("ATTITUDE", 0) >= 1)
    assert link.attitude.w_B[2] == pytest.approx(0.3) and link.attitude.t_rx <= link.clock()
    time.sleep(link._att_fallback_s + 0.05)
    peer.conn.mav.attitude_send(1200, 0.0, 0.0, 0.0, 0, 0, 0.7)
    assert wait_for(lambda: abs(link.attitude.w_B[2] - 0.7) < 1e-6)
    np.testing.assert_allclose(link.attitude.q_WB, (1.0, 0.0, 0.0, 0.0), atol=1e-7)
    # the quaternions are back: they take over at once
    peer.conn.mav.attitude_quaternion_send(1300, s45, 0, 0, s45, 0, 0, 0.3)
    assert wait_for(lambda: abs(link.attitude.w_B[2] - 0.3) < 1e-6)


def test_garbage_bytes_are_counted_and_the_link_keeps_running(udp_pair):
    link, peer = udp_pair
    peer.heartbeat()
    assert wait_for(lambda: found(link))
    rng = np.random.default_rng(5)
    sock = peer.conn.port
    good = 0
    for k in range(50):
        junk = rng.integers(0, 256, size=int(rng.integers(1, 300)), dtype=np.uint8).tobytes()
        sock.sendto(junk, peer.conn.destination_addr)
        # a valid frame inside a datagram of junk, and one frame cut short
        buf = peer.conn.mav.attitude_quaternion_encode(1000 + k, 1, 0, 0, 0, 0, 0, k * 0.01).pack(peer.conn.mav)
        peer.conn.mav.seq = (peer.conn.mav.seq + 1) % 256
        sock.sendto(junk[:7] + buf[:-3], peer.conn.destination_addr)
        peer.conn.mav.attitude_quaternion_send(1000 + k, 1, 0, 0, 0, 0, 0, k * 0.01)
        good += 1
    assert wait_for(lambda: link.attitude is not None and abs(link.attitude.w_B[2] - 0.49) < 1e-6, timeout=30)
    assert link.received["ATTITUDE_QUATERNION"] >= good - 2     # UDP may lose a few under load
    c = link.counters()
    assert c["garbage_bytes"] > 1000 and c["rejected"].get("bad_data", 0) > 10
    assert link._thread.is_alive()
    peer.heartbeat(armed=True)
    assert wait_for(lambda: link.status.armed)


def test_manual_control_and_rc_override_on_the_wire(udp_pair):
    link, peer = udp_pair
    peer.heartbeat()
    assert wait_for(lambda: found(link))
    t0 = time.monotonic()
    t_sent = link.send_manual_control(100, -200, 700, 300, s=-50, t=60)
    assert t_sent is not None and t0 <= t_sent <= time.monotonic()
    m = peer.wait_msg("MANUAL_CONTROL")
    assert m is not None and m.get_srcSystem() == 200
    assert (m.target, m.x, m.y, m.z, m.r, m.s, m.t, m.buttons, m.buttons2) == (1, 100, -200, 700, 300, -50, 60, 0, 0)
    assert link.last_command.values == (100, -200, 700, 300, -50, 60)
    link.send_rc_override([1500, 1550, 1600, 1500, 1700, 1400, 0, 65535])
    m = peer.wait_msg("RC_CHANNELS_OVERRIDE")
    assert m is not None and (m.target_system, m.target_component) == (1, 1)
    assert [getattr(m, f"chan{i}_raw") for i in range(1, 9)] == [1500, 1550, 1600, 1500, 1700, 1400, 0, 65535]
    assert m.chan9_raw == 0          # ch9-18 "ignore"
    assert link.sent["MANUAL_CONTROL"] == 1 and link.sent["RC_CHANNELS_OVERRIDE"] == 1
    for bad in (dict(x=float("nan")), dict(x=1.5), dict(z=-1), dict(r=1001), dict(t=True)):
        args = dict(x=0, y=0, z=500, r=0)
        args.update(bad)
        with pytest.raises(ValueError):
            link.send_manual_control(**args)
    for chans in ([1000], [1500] * 19, [1500, float("nan")], [1500] * 8 + [65534, 1950]):
        with pytest.raises(ValueError):
            link.send_rc_override(chans)
    assert link.sent["MANUAL_CONTROL"] == 1        # nothing bad reached the wire


def test_udpin_before_any_peer_drops_and_counts():
    port = free_port()
    with MavlinkLink(LinkSettings(connection=f"udpin:127.0.0.1:{port}")) as link:
        assert link.send_manual_control(0, 0, 500, 0) is None
        assert link.drop_reasons["no_peer"] >= 1 and link.dropped["MANUAL_CONTROL"] == 1


def test_tcp_reconnects_and_never_blocks_on_a_stalled_peer():
    port = free_port(socket.SOCK_STREAM)
    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind(("127.0.0.1", port))
    srv.listen(1)
    srv.settimeout(3)
    link = MavlinkLink(LinkSettings(connection=f"tcp:127.0.0.1:{port}", tcp_retry_s=0.05)).start()
    try:
        c1, _ = srv.accept()
        c1.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        assert wait_for(lambda: link.connected)
        # a peer that never reads: the kernel buffers fill, then sends are dropped, not waited for
        dts = []
        for _ in range(200000):
            t0 = time.perf_counter()
            link.send_manual_control(0, 0, 500, 0)
            dts.append(time.perf_counter() - t0)
            if link.drop_reasons.get("would_block", 0) > 10:
                break
        dts = np.array(dts) * 1e6
        print(f"\nsend_manual_control into a stalled TCP peer: {len(dts)} calls, p50 {np.median(dts):.0f} us, "
              f"p99 {np.percentile(dts, 99):.0f} us, max {dts.max():.0f} us")
        assert link.drop_reasons.get("would_block", 0) > 10
        # the stream stays framed: everything the peer reads parses as whole messages
        dec = mav2.MAVLink(None)
        dec.robust_parsing = True
        c1.setblocking(False)
        got, bad = 0, 0
        end = time.monotonic() + 30
        while time.monotonic() < end:
            try:
                data = c1.recv(65536)
            except BlockingIOError:
                if got and not link._transport.tail:
                    break
                time.sleep(0.005)
                continue
            for m in dec.parse_buffer(data) or []:
                bad += m.get_type() == "BAD_DATA"
                got += m.get_type() == "MANUAL_CONTROL"
        assert bad == 0 and got > 10
        c1.close()                                  # the peer goes away: the link reconnects
        c2, _ = srv.accept()
        dec2 = mav2.MAVLink(None)
        c2.settimeout(3)
        assert wait_for(lambda: link.send_manual_control(0, 0, 500, 0) is not None, timeout=30)
        msgs = []
        end = time.monotonic() + 30
        while time.monotonic() < end and not any(m.get_type() == "MANUAL_CONTROL" for m in msgs):
            msgs += dec2.parse_buffer(c2.recv(4096)) or []
            link.send_manual_control(0, 0, 500, 0)
        assert any(m.get_type() == "MANUAL_CONTROL" for m in msgs)
        assert link.counters()["connects"] == 2
        c2.close()
    finally:
        link.close()
        srv.close()


def test_serial_device_through_a_pty():
    master, slave = pty.openpty()
    try:
        link = MavlinkLink(LinkSettings(connection=f"{os.ttyname(slave)},115200")).start()
        try:
            enc = mav2.MAVLink(None, 1, 1)
            os.write(master, enc.heartbeat_encode(12, 3, 209, 19, 4).pack(enc))
            assert wait_for(lambda: link.status is not None and link.status.armed)
            link.send_manual_control(10, 20, 530, 40)
            dec = mav2.MAVLink(None)
            os.set_blocking(master, False)
            got = []
            end = time.monotonic() + 30
            while time.monotonic() < end and not any(m.get_type() == "MANUAL_CONTROL" for m in got):
                try:
                    got += dec.parse_buffer(os.read(master, 4096)) or []
                except BlockingIOError:
                    time.sleep(0.01)
            mc = [m for m in got if m.get_type() == "MANUAL_CONTROL"]
            assert mc and (mc[0].x, mc[0].y, mc[0].z, mc[0].r) == (10, 20, 530, 40)
            # the device goes away (EIO, as an unplugged USB adapter): closed, counted, no spin
            os.close(master)
            master = None
            assert wait_for(lambda: not link.connected)
            t0 = time.process_time()
            time.sleep(0.3)
            assert time.process_time() - t0 < 0.15 and link._thread.is_alive()
            assert link.send_manual_control(0, 0, 500, 0) is None
            assert link.drop_reasons["not_connected"] >= 1
        finally:
            link.close()
    finally:
        if master is not None:
            os.close(master)
        os.close(slave)


@pytest.mark.parametrize("bad", ["", "tcp:localhost", "udpin:1.2.3.4:99999", "bogus:1:2", "ws://x",
                                 "/dev/ttyFAKE0,12x", "/dev/null,115200"])
def test_bad_connection_strings_are_clear_errors(bad):
    with pytest.raises((ValueError, OSError)) as e:
        open_transport(bad)
    assert str(e.value)


def test_boot_clock_rule():
    bc = BootClock(drift_ppm=200)
    # constant offset 100 s with transport delays 5, 1, 3 ms: the minimum wins
    assert bc.to_local(1000, 101.005) == pytest.approx(101.005)
    assert bc.to_local(1010, 101.011) == pytest.approx(101.011)
    assert bc.to_local(1020, 101.023) == pytest.approx(101.021)
    assert bc.offset == pytest.approx(100.001)
    # an autopilot clock 100 ppm slow: the upward creep follows it, stamps stay <= arrival
    off, t = 100.001, 101.0
    for k in range(1, 2001):
        t_rx = 101.021 + k * 1.0
        boot_ms = int((t_rx - 100.002 - k * 100e-6) * 1e3)
        tt = bc.to_local(boot_ms, t_rx)
        assert tt <= t_rx + 1e-9
    assert abs((t_rx - tt) - 0.001) < 0.003
    # a reboot restarts the estimate
    r = bc.reboots
    assert bc.to_local(5, 3000.0) == pytest.approx(3000.0)
    assert bc.reboots == r + 1


def test_autopilot_reboot_restarts_the_clock_and_the_requests(udp_pair):
    link, peer = udp_pair
    peer.heartbeat()
    assert wait_for(lambda: found(link))

    def answer_all(dur):
        end = time.monotonic() + dur
        n = 0
        while time.monotonic() < end:
            peer.pump(0.02)
            for m in peer.got:
                if m.get_type() == "COMMAND_LONG" and m.command == 511:
                    peer.conn.mav.command_ack_send(511, 0, 0, 0, 200, 191)
                    n += 1
            peer.got = [m for m in peer.got if m.get_type() != "COMMAND_LONG"]
            if n >= 4 and not link._requests and link._req_pending is None:
                break
        return n
    assert answer_all(30) == 4
    peer.conn.mav.attitude_quaternion_send(600_000, 1, 0, 0, 0, 0, 0, 0)
    assert wait_for(lambda: link.attitude is not None)
    t_before = link.attitude.t
    peer.conn.mav.attitude_quaternion_send(50, 1, 0, 0, 0, 0, 0, 0)      # 10 min -> 50 ms: rebooted
    assert wait_for(lambda: link.counters()["reboots"] == 1)
    assert wait_for(lambda: link.attitude.t > t_before - 1.0 and link.attitude.t <= link.attitude.t_rx)
    assert answer_all(30) == 4                                             # asked again
    assert any("rebooted" in t for _, t in link.diagnostics)


def test_sender_checked_against_the_46_parameter_names(udp_pair):
    """ArduSub up to 4.6 names them SYSID_MYGCS / SYSID_THISMAV; the 4.7 names get no answer."""
    link, peer = udp_pair
    peer.heartbeat()
    asked = set()
    vals = {"SYSID_MYGCS": 255.0, "SYSID_THISMAV": 1.0, "JS_GAIN_DEFAULT": 0.5}

    def serve_until(done, timeout):
        end = time.monotonic() + timeout
        while time.monotonic() < end and not done():
            peer.pump(0.02)
            for m in peer.got:
                if m.get_type() == "COMMAND_LONG":
                    peer.conn.mav.command_ack_send(m.command, 0, 0, 0, 200, 191)
                if m.get_type() == "PARAM_REQUEST_READ":
                    name = m.param_id
                    asked.add(name)
                    if name in vals:
                        peer.conn.mav.param_value_send(name.encode(), vals[name], 4, 3, 0)
            peer.got = []

    serve_until(lambda: link.sender_problem is not None, 30.0)
    assert link.sender_problem is not None
    assert "SYSID_MYGCS is 255" in link.sender_problem and "system 200" in link.sender_problem
    assert {"MAV_GCS_SYSID", "SYSID_MYGCS"} <= asked
    # the verdict needs only the sysid parameters: the gain's answer may still be on its way
    serve_until(lambda: len(link.params) >= 3, 30.0)
    assert link.params == vals
    assert link.report()["sender_problem"] == link.sender_problem


def test_fast_manual_control_frame_is_pymavlink_s():
    """pack_manual_control makes the bytes pymavlink makes, for any values and sequence number
    (trailing-zero trimming included), and the decoder reads them back."""
    import random
    from pymavlink.dialects.v20 import ardupilotmega as mav2
    from relsvc.io.mavlink import pack_manual_control
    rnd = random.Random(3)
    cases = [(0, 0, 500, 0, 0, 0), (0, 0, 0, 0, 0, 0), (1000, -1000, 1000, -1000, 1000, -1000)]
    cases += [tuple(rnd.randint(lo, 1000) for lo in (-1000, -1000, 0, -1000, -1000, -1000)) for _ in range(300)]
    cases += [(x, 0, 500, 0, 0, 0) for x in (1, -1, 255, 256, -256)] + [(0, 0, 500, 0, 0, t) for t in (1, -1, 256)]
    for i, (x, y, z, r, s, t) in enumerate(cases):
        enc = mav2.MAVLink(None, srcSystem=255 - i % 3, srcComponent=190 + i % 5)
        enc.seq = i % 256
        ref = mav2.MAVLink_manual_control_message(1 + i % 7, x, y, z, r, 0, 0, 0b11, s, t,
                                                  0, 0, 0, 0, 0, 0).pack(enc)
        got = pack_manual_control(i % 256, 255 - i % 3, 190 + i % 5, 1 + i % 7, x, y, z, r, s, t)
        assert got == ref, (x, y, z, r, s, t)
    dec = mav2.MAVLink(None)
    m = dec.parse_char(pack_manual_control(7, 255, 191, 1, 12, -34, 560, 78, -9, 10))
    assert (m.x, m.y, m.z, m.r, m.s, m.t, m.target, m.enabled_extensions) == (12, -34, 560, 78, -9, 10, 1, 3)


def _stream_of_frames(rng):
    """Frames as an autopilot and a noisy link produce them: the hot telemetry (with truncated
    zero payloads), other ids, unknown ids, MAVLink 1, unknown incompat flags, bad CRCs on hot
    and other frames, garbage between frames."""
    senders = [mav2.MAVLink(None, srcSystem=1, srcComponent=1), mav2.MAVLink(None, srcSystem=7, srcComponent=190)]
    v1 = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    v1.WIRE_PROTOCOL_VERSION = "1.0"
    out = []
    for k in range(600):
        enc = senders[int(rng.integers(0, 2))]
        kind = int(rng.integers(0, 12))
        if kind == 0:
            f = mav2.MAVLink_attitude_quaternion_message(k, *rng.normal(size=7), list(rng.normal(size=4))).pack(enc)
        elif kind == 1:
            f = mav2.MAVLink_local_position_ned_message(k, *rng.normal(size=6)).pack(enc)
        elif kind == 2:
            f = mav2.MAVLink_attitude_message(k, *rng.normal(size=3), 0.0, 0.0, 0.0).pack(enc)   # zeros trimmed
        elif kind == 3:
            f = mav2.MAVLink_servo_output_raw_message(k, int(rng.integers(0, 2)), *rng.integers(1100, 1900, 16)).pack(enc)
        elif kind == 4:
            f = mav2.MAVLink_heartbeat_message(12, 3, 81, 19, 4, 3).pack(enc)
        elif kind == 5:
            f = bytearray(mav2.MAVLink_vfr_hud_message(*rng.normal(size=2), 1, 2, 3.0, 4.0).pack(enc))
            f[-1] ^= 0xFF                               # bad CRC, other id
        elif kind == 6:
            f = bytearray(mav2.MAVLink_local_position_ned_message(k, *rng.normal(size=6)).pack(enc))
            f[-2] ^= 0x01                               # bad CRC, hot id
        elif kind == 7:
            f = rng.integers(0, 256, rng.integers(1, 30)).astype(np.uint8).tobytes()    # garbage
        elif kind == 8:
            f = bytearray(mav2.MAVLink_system_time_message(k, k).pack(enc))
            f[2] = 0x02                                 # an incompat flag nobody knows, CRC valid
            crc = x25crc(bytes(f[1:-2]) + bytes((mav2.MAVLink_system_time_message.crc_extra,)))
            f[-2:] = crc.crc.to_bytes(2, "little")
        elif kind == 9:
            f = bytearray(mav2.MAVLink_attitude_message(k, *rng.normal(size=6)).pack(enc))
            f[7:10] = (60000).to_bytes(3, "little")     # an id the dialect lacks
        elif kind == 10:
            f = mav2.MAVLink_attitude_message(k, *rng.normal(size=6)).pack(v1)                # MAVLink 1
        else:
            f = mav2.MAVLink_system_time_message(k, k).pack(enc)
        out.append(bytes(f))
    return out


def _msg_view(m):
    """What the link's handlers can see of a message."""
    typ = m.get_type()
    if typ == "BAD_DATA":
        return (typ, bytes(m.data))
    names = [n for n in getattr(mav2, f"MAVLink_{typ.lower()}_message", object).__dict__.get("fieldnames", [])]
    return (typ, m.get_srcSystem(), m.get_srcComponent(), tuple((n, getattr(m, n)) for n in names))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_frame_decoding_matches_pymavlinks_parser(seed):
    """parse_frames (the I/O thread's decoder) gives what parse_buffer gives, in the same order
    and with the same fields, over any cutting of a stream with garbage, bad CRCs, MAVLink 1,
    odd flags and unknown ids, and leaves the parser in the same state."""
    from relsvc.io.mavlink import Telemetry, parse_frames
    rng = np.random.default_rng(seed)
    frames = _stream_of_frames(rng)
    stream = b"".join(frames)
    cuts, pos = [], 0           # mostly whole frames per read (a sender writes frame by frame)
    for f in frames:
        pos += len(f)
        if rng.random() < 0.5:
            cuts.append(pos)
        if rng.random() < 0.1:
            cuts.append(pos - int(rng.integers(0, len(f))))
    cuts = sorted(set(cuts) | {len(stream)})
    ref_dec, new_dec = mav2.MAVLink(None), mav2.MAVLink(None)
    ref_dec.robust_parsing = new_dec.robust_parsing = True
    ref, new, i = [], [], 0
    for c in cuts:
        chunk, i = stream[i:c], c
        ref.extend(ref_dec.parse_buffer(chunk) or [])
        new.extend(parse_frames(new_dec, chunk))
        assert new_dec.buf_len() == ref_dec.buf_len()
    assert [_msg_view(m) for m in new] == [_msg_view(m) for m in ref]
    fast = [m for m in new if isinstance(m, Telemetry)]
    assert len(fast) > 0.3 * sum(m.get_type() in ("ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED",
                                                   "SERVO_OUTPUT_RAW") for m in ref)
    assert {"BAD_DATA", "SYSTEM_TIME", "UNKNOWN_60000"} <= {m.get_type() for m in ref}

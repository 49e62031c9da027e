"""sim/ardusub.py on the wire, against real pymavlink peers and relsvc.io.mavlink on 127.0.0.1.

Each test starts its own simulated vehicle on a free port (listen on port 0) and stops it.
What ArduSub does is in docs/ardusub.md (section 8 observed on SITL).
"""
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

os.environ["MAVLINK20"] = "1"       # reference sec. 9: before pymavlink.mavutil is first imported

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav2

from relsvc.core.so3 import quat_to_R
from relsvc.io.mavlink import LinkSettings, MavlinkLink
from sim.ardusub import SimArduSub, SimConfig
from sim.plant import PlantSpec
from tests.waits import poll as wait_for

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":
    mavutil.set_dialect("ardupilotmega")

ROOT = Path(__file__).resolve().parents[2]




@pytest.fixture
def make_sim():
    sims = []

    def make(**kw):
        kw.setdefault("listen", ("tcp:127.0.0.1:0",))
        s = SimArduSub(SimConfig(**kw)).start()
        sims.append(s)
        return s
    yield make
    for s in sims:
        s.close()


@pytest.fixture
def peers():
    conns = []

    def make(url, sysid=255, compid=190):
        c = mavutil.mavlink_connection(url, source_system=sysid, source_component=compid)
        conns.append(c)
        return c
    yield make
    for c in conns:
        c.close()


def recv(conn, typ, pred=lambda m: True, timeout=3.0, each=None):
    """The first message of type `typ` satisfying pred, from what arrived since the last call
    (kept in conn._hist, so a STATUSTEXT that came before an ACK is not lost) or within timeout.
    `each()` runs between reads (e.g. to keep pilot input flowing)."""
    hist = conn.__dict__.setdefault("_hist", [])
    for i, m in enumerate(hist):
        if m.get_type() == typ and pred(m):
            del hist[: i + 1]
            return m
    hist.clear()
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if each is not None:
            each()
        m = conn.recv_match(blocking=True, timeout=0.02)
        if m is None:
            continue
        if m.get_type() == typ and pred(m):
            return m
        if len(hist) < 5000:
            hist.append(m)
    return None


def stamp_ms(m) -> int:
    """A message's time on the vehicle's clock (ms since boot)."""
    return m.time_usec // 1000 if m.get_type() == "SERVO_OUTPUT_RAW" else m.time_boot_ms


def stamped(conn, types, dur, timeout=60.0) -> dict:
    """The stamps (ms) of the messages of `types` that the vehicle sent in `dur` seconds of its
    own clock, from the first one received on: counted by the vehicle's stamps, not by when
    this process got to read them (a loaded machine delays the reader, not the stamps)."""
    types = [types] if isinstance(types, str) else list(types)
    got: dict = {t: [] for t in types}
    first = None
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        m = conn.recv_match(type=types, blocking=True, timeout=0.05)
        if m is None:
            continue
        t = stamp_ms(m)
        first = t if first is None else first
        if t - first >= dur * 1000:
            return got
        got[m.get_type()].append(t)
    raise AssertionError(f"{types}: not {dur} s of the vehicle's clock in {timeout} s")


def count(conn, typ, dur, pred=lambda m: True):
    """How many `typ` messages (satisfying pred) the vehicle sent in `dur` s of its own clock."""
    n, first = 0, None
    end = time.monotonic() + 60.0
    while time.monotonic() < end:
        m = conn.recv_match(type=typ, blocking=True, timeout=0.05)
        if m is None or not pred(m):
            continue
        first = stamp_ms(m) if first is None else first
        if stamp_ms(m) - first >= dur * 1000:
            return n
        n += 1
    raise AssertionError(f"{typ}: not {dur} s of the vehicle's clock in 60 s")


def count_received(conn, typ, dur):
    """How many `typ` messages arrive within `dur` s of this process's time: for checks that
    none (or at most one) come, which a slow machine can only make fewer."""
    n, end = 0, time.monotonic() + dur
    while time.monotonic() < end:
        if conn.recv_match(type=typ, blocking=True, timeout=0.02) is not None:
            n += 1
    return n


def command(conn, cmd, *params, target=(1, 1)):
    p = list(params) + [0.0] * (7 - len(params))
    conn.mav.command_long_send(target[0], target[1], cmd, 0, *p)
    return recv(conn, "COMMAND_ACK", lambda m: m.command == cmd, timeout=2.0)


def test_heartbeat_arm_and_modes(make_sim, peers):
    sim = make_sim(heartbeat_hz=5.0)
    gcs = peers(f"tcp:127.0.0.1:{sim.ports[0]}")
    hb = recv(gcs, "HEARTBEAT")
    assert hb is not None
    assert (hb.type, hb.autopilot, hb.get_srcSystem(), hb.get_srcComponent()) == (12, 3, 1, 1)
    assert (hb.base_mode, hb.custom_mode) == (81, 19)              # boots disarmed in MANUAL
    # no pilot input since boot: the pilot-input failsafe holds (Sub.cpp sets it at boot)
    assert hb.system_status == 5
    gcs.mav.manual_control_send(1, 0, 0, 500, 0, 0)
    assert recv(gcs, "HEARTBEAT", lambda m: m.system_status == 3) is not None
    ack = command(gcs, mav2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack is not None and ack.result == 0 and ack.target_system == 255
    assert recv(gcs, "STATUSTEXT", lambda m: m.text == "Arming motors") is not None
    for _ in range(5):
        gcs.mav.manual_control_send(1, 0, 0, 500, 0, 0)
    assert recv(gcs, "HEARTBEAT", lambda m: m.base_mode == 209 and m.system_status == 4) is not None
    # DO_SET_MODE and SET_MODE (ACKed as command 11), an unknown mode fails
    ack = command(gcs, mav2.MAV_CMD_DO_SET_MODE, 1, 0)
    assert ack.result == 0
    assert recv(gcs, "HEARTBEAT", lambda m: m.custom_mode == 0 and m.base_mode == 209) is not None
    gcs.mav.set_mode_send(1, 1, 16)
    ack = recv(gcs, "COMMAND_ACK", lambda m: m.command == 11)
    assert ack is not None and ack.result == 0
    assert recv(gcs, "HEARTBEAT", lambda m: m.custom_mode == 16 and m.base_mode == 217) is not None
    assert command(gcs, mav2.MAV_CMD_DO_SET_MODE, 1, 5).result == mav2.MAV_RESULT_FAILED
    assert command(gcs, mav2.MAV_CMD_NAV_TAKEOFF).result == mav2.MAV_RESULT_UNSUPPORTED
    # a command for another system is not answered
    assert command(gcs, mav2.MAV_CMD_COMPONENT_ARM_DISARM, 0, target=(2, 1)) is None
    ack = command(gcs, mav2.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    assert ack.result == 0
    assert recv(gcs, "HEARTBEAT", lambda m: m.base_mode & 128 == 0) is not None


def test_message_intervals_as_ardusub(make_sim, peers):
    sim = make_sim()
    gcs = peers(f"tcp:127.0.0.1:{sim.ports[0]}")
    assert recv(gcs, "HEARTBEAT") is not None
    # defaults with nothing requested (sec. 8): ATTITUDE ~10 Hz, no ATTITUDE_QUATERNION
    n_att = count(gcs, "ATTITUDE", 0.6)
    assert 3 <= n_att <= 8
    assert count_received(gcs, "ATTITUDE_QUATERNION", 0.2) == 0
    qid, nvf = mav2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, mav2.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT
    ack = command(gcs, mav2.MAV_CMD_SET_MESSAGE_INTERVAL, qid, 1000)
    assert ack.result == mav2.MAV_RESULT_DENIED
    assert recv(gcs, "STATUSTEXT", lambda m: "too fast" in m.text) is not None
    assert command(gcs, mav2.MAV_CMD_SET_MESSAGE_INTERVAL, nvf, 100000).result == mav2.MAV_RESULT_DENIED
    assert command(gcs, mav2.MAV_CMD_SET_MESSAGE_INTERVAL, qid, 4000).result == 0
    assert command(gcs, mav2.MAV_CMD_SET_MESSAGE_INTERVAL, qid, 10000).result == 0
    n_q = count(gcs, "ATTITUDE_QUATERNION", 1.0)
    print(f"\nATTITUDE_QUATERNION at a 10000 us interval: {n_q} in 1 s")
    assert 50 <= n_q <= 105
    # PilotGain: 2 Hz by default, faster after REQUEST_DATA_STREAM(EXTENDED_STATUS, 10)
    is_gain = lambda m: m.name == "PilotGain"     # noqa: E731
    n2 = count(gcs, "NAMED_VALUE_FLOAT", 1.0, is_gain)
    gcs.mav.request_data_stream_send(1, 1, 2, 10, 1)
    time.sleep(0.2)
    while gcs.recv_match(blocking=False) is not None:     # what came before: not in the count
        pass
    n10 = count(gcs, "NAMED_VALUE_FLOAT", 1.0, is_gain)
    print(f"PilotGain per second: {n2} by default, {n10} after the stream request")
    assert 1 <= n2 <= 3 and 6 <= n10 <= 11
    g = recv(gcs, "NAMED_VALUE_FLOAT", is_gain)
    assert abs(g.value - 0.5) < 1e-6
    # -1 stops a message, 0 returns it to its stream's rate
    assert command(gcs, mav2.MAV_CMD_SET_MESSAGE_INTERVAL, qid, -1).result == 0
    time.sleep(0.05)
    gcs.recv_match(type="ATTITUDE_QUATERNION", blocking=False)
    assert count_received(gcs, "ATTITUDE_QUATERNION", 0.3) <= 1


def test_messages_of_one_interval_go_out_together(make_sim, peers):
    """ArduPilot's deferred-message buckets: messages given the same interval share one bucket
    and are sent in the same pass, whenever each interval was set; so they carry one timestamp
    (and reach the daemon in one write, one wake-up of its reader)."""
    sim = make_sim()
    gcs = peers(f"tcp:127.0.0.1:{sim.ports[0]}")
    assert recv(gcs, "HEARTBEAT") is not None
    ids = (mav2.MAVLINK_MSG_ID_ATTITUDE, mav2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
           mav2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mav2.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW)
    for mid in ids:             # set 7 ms apart: per-message schedules would keep 4 phases
        assert command(gcs, mav2.MAV_CMD_SET_MESSAGE_INTERVAL, mid, 20000).result == 0
        time.sleep(0.007)
    assert command(gcs, mav2.MAV_CMD_SET_MESSAGE_INTERVAL, mav2.MAVLINK_MSG_ID_RC_CHANNELS, 30000).result == 0
    time.sleep(0.1)
    while gcs.recv_match(blocking=False) is not None:     # from before the last interval was set
        pass
    stamps = stamped(gcs, ["ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "SERVO_OUTPUT_RAW",
                           "RC_CHANNELS"], 1.0)
    att = stamps["ATTITUDE"]
    assert 40 <= len(att) <= 55, len(att)
    for typ in ("ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "SERVO_OUTPUT_RAW"):
        near = sum(min(abs(t - a) for t in stamps[typ]) <= 1 for a in att)
        assert near >= len(att) - 2, (typ, near, len(att))     # first/last may fall outside
    # another interval is another bucket: RC_CHANNELS at 30 ms shares at most every third one
    rc = stamps["RC_CHANNELS"]
    assert 25 <= len(rc) <= 37
    assert sum(min(abs(t - a) for a in att) <= 1 for t in rc) <= len(rc) // 2 + 2


def test_an_interval_joins_the_stream_bucket_of_the_same_whole_ms(make_sim, peers):
    """ArduPilot keeps intervals in whole ms: LOCAL_POSITION_NED set to 333333 us lands in the
    bucket of the position stream's default 3 Hz (1000 / 3 = 333 ms), with GLOBAL_POSITION_INT."""
    sim = make_sim()
    gcs = peers(f"tcp:127.0.0.1:{sim.ports[0]}")
    assert recv(gcs, "HEARTBEAT") is not None
    time.sleep(0.05)
    assert command(gcs, mav2.MAV_CMD_SET_MESSAGE_INTERVAL, mav2.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                   333333).result == 0
    stamps = stamped(gcs, ["LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"], 2.2)
    lpn, gpi = stamps["LOCAL_POSITION_NED"], stamps["GLOBAL_POSITION_INT"]
    assert 5 <= len(lpn) <= 8
    assert sum(t in gpi for t in lpn) >= len(lpn) - 1      # the first may predate the move


def test_pilot_input_to_rc_channels_and_servos(make_sim, peers):
    sim = make_sim()
    gcs = peers(f"tcp:127.0.0.1:{sim.ports[0]}")
    assert recv(gcs, "HEARTBEAT") is not None
    for mid in (mav2.MAVLINK_MSG_ID_RC_CHANNELS, mav2.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW):
        assert command(gcs, mav2.MAV_CMD_SET_MESSAGE_INTERVAL, mid, 20000).result == 0
    assert command(gcs, mav2.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0
    # sec. 8: at gain 0.5, x=333 gives 1566 (truncated); Heavy forward: motors 1-2 reverse, 3-4 forward
    end = time.monotonic() + 60
    rc = servo = None
    while time.monotonic() < end and (rc is None or servo is None):
        gcs.mav.manual_control_send(1, 333, 0, 500, 0, 0)
        m = gcs.recv_match(type=["RC_CHANNELS", "SERVO_OUTPUT_RAW"], blocking=True, timeout=0.02)
        if m is not None and m.get_type() == "RC_CHANNELS" and m.chan5_raw == 1566:
            rc = m
        if m is not None and m.get_type() == "SERVO_OUTPUT_RAW" and m.servo3_raw > 1500:
            servo = m
    assert rc is not None and (rc.chan1_raw, rc.chan3_raw, rc.chan4_raw, rc.chan6_raw) == (1500, 1500, 1500, 1500)
    # forward norm (1566 - 1500) / 400 = 0.165 -> out 0.165 -> 1500 +- 66 (truncated)
    assert [getattr(servo, f"servo{i}_raw") for i in range(1, 9)] == [1434, 1434, 1566, 1566, 1500, 1500, 1500, 1500]
    # the vehicle moves forward (body x): in W its velocity turns toward the heading (90 deg)
    assert wait_for(lambda: sim.plant.nu[0] > 0.05, timeout=60)


def test_foreign_sysid_pilot_input_is_ignored_and_the_link_says_so(make_sim):
    sim = make_sim()
    port = sim.ports[0]
    st = dict(heartbeat_period_s=0.5, ignored_input_window_s=0.5, servo_output_raw_hz=50.0)
    bad = MavlinkLink(LinkSettings(connection=f"tcp:127.0.0.1:{port}", source_system=200, **st)).start()
    try:
        assert bad.wait_autopilot(30)
        bad.wait_intervals(30)
        # known before arming, from the parameters (4.7 names in the sim)
        assert wait_for(lambda: bad.sender_problem is not None)
        assert "MAV_GCS_SYSID is 255" in bad.sender_problem and "200" in bad.sender_problem
        assert wait_for(lambda: {"MAV_SYSID", "JS_GAIN_DEFAULT"} <= set(bad.params))
        assert bad.params["MAV_SYSID"] == 1 and bad.params["JS_GAIN_DEFAULT"] == 0.5
        bad.arm()
        end = time.monotonic() + 60
        while time.monotonic() < end and bad.input_ignored is None:
            bad.send_manual_control(0, 0, 800, 0)       # strong throttle: verticals would move
            time.sleep(0.01)
        assert bad.input_ignored is not None, bad.report()
        txt = bad.input_ignored
        assert "SYSID_MYGCS" in txt and "MAV_GCS_SYSID" in txt and "200" in txt
        assert sim.stats["pilot_ignored"] > 10 and sim.stats["pilot_accepted"] == 0
        assert all(p == 1500 for p in bad.servo.pwm_us[:8])
        assert bad.report()["input_ignored"] == txt
    finally:
        bad.close()
    # the same from the GCS sysid reaches the motors and nothing is reported
    good = MavlinkLink(LinkSettings(connection=f"tcp:127.0.0.1:{port}", source_system=255, **st)).start()
    try:
        assert good.wait_autopilot(30)
        good.wait_intervals(30)
        assert wait_for(lambda: "MAV_GCS_SYSID" in good.params) and good.sender_problem is None
        end = time.monotonic() + 60
        while time.monotonic() < end and not (good.servo is not None and good.servo.pwm_us[4] != 1500
                                              and sim.stats["pilot_accepted"] > 10):
            good.send_manual_control(0, 0, 800, 0)
            time.sleep(0.01)
        assert good.input_ignored is None
        assert good.servo is not None and good.servo.pwm_us[4] != 1500
        assert sim.stats["pilot_accepted"] > 10
    finally:
        good.close()


def test_pilot_input_failsafe_on_the_wire(make_sim, peers):
    timeout = 0.5
    sim = make_sim(fs_pilot_timeout_s=timeout, heartbeat_hz=5.0)
    gcs = peers(f"tcp:127.0.0.1:{sim.ports[0]}")
    assert recv(gcs, "HEARTBEAT") is not None
    assert command(gcs, mav2.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0
    for _ in range(20):
        gcs.mav.manual_control_send(1, 0, 0, 600, 0, 0)
        time.sleep(0.01)
    t_last = time.monotonic()
    gcs.mav.manual_control_send(1, 0, 0, 600, 0, 0)
    lost = recv(gcs, "STATUSTEXT", lambda m: m.text == "Lost manual control", timeout=30)
    t_lost = time.monotonic()
    assert lost is not None and lost.severity == 2
    dt = t_lost - t_last
    print(f"\n'Lost manual control' {dt * 1000:.0f} ms after the last input (FS_PILOT_TIMEOUT {timeout} s)")
    # never early; how late is this machine's (the timing to the tick: test_actuation_pilot.py)
    assert timeout - 0.03 <= dt <= timeout + 10.0
    assert recv(gcs, "STATUSTEXT", lambda m: m.text == "Disarming motors") is not None
    hb = recv(gcs, "HEARTBEAT", lambda m: m.base_mode & 128 == 0)
    assert hb is not None and hb.system_status == 5
    assert not sim.armed and all(p == 1500 for p in sim.servo_pwm)
    # input again: the failsafe clears (input keeps flowing, or it would trip again in 0.5 s)
    assert recv(gcs, "HEARTBEAT", lambda m: m.system_status == 3,
                each=lambda: gcs.mav.manual_control_send(1, 0, 0, 500, 0, 0)) is not None


def test_garbage_and_foreign_commands_do_not_stop_the_vehicle(make_sim, peers):
    sim = make_sim()
    gcs = peers(f"tcp:127.0.0.1:{sim.ports[0]}")
    assert recv(gcs, "HEARTBEAT") is not None
    rng = np.random.default_rng(3)
    for _ in range(30):
        gcs.port.send(rng.integers(0, 256, 200, dtype=np.uint8).tobytes())
    assert wait_for(lambda: sim.stats["rx_bad"] > 0)
    assert sim._thread.is_alive()
    ack = command(gcs, mav2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    # the garbage may have left the parser mid-frame: one retry resynchronises
    ack = ack or command(gcs, mav2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack is not None and ack.result == 0


def test_link_over_udp_and_telemetry_matches_the_truth():
    truth = []
    sim = SimArduSub(SimConfig(listen=("udp:127.0.0.1:0",)), truth_sink=truth.append).start()
    try:
        with MavlinkLink(LinkSettings(connection=f"udpout:127.0.0.1:{sim.ports[0]}")) as link:
            assert link.wait_autopilot(30)
            res = link.wait_intervals(30)
            assert res == dict.fromkeys(("ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED",
                                         "SERVO_OUTPUT_RAW"), "ACCEPTED")
            assert wait_for(lambda: link.position is not None and link.attitude is not None and
                            link.pilot_gain is not None)
            a, p = link.attitude, link.position
            n0 = link.received.get("ATTITUDE_QUATERNION", 0)
            assert wait_for(lambda: link.received.get("ATTITUDE_QUATERNION", 0) - n0 >= 50, timeout=60)
            # the rate on the vehicle's clock: samples over the span of their stamps
            a1, n1 = link.attitude, link.received.get("ATTITUDE_QUATERNION", 0)
            rate = (n1 - n0) / (a1.t - a.t)
    finally:
        sim.close()
    print(f"\nATTITUDE_QUATERNION over UDP: {rate:.0f} Hz (100 requested)")
    assert rate > 40
    # a stamp on the receiver's clock, a little before its arrival (a wrong clock rule would be
    # seconds or years off; how little is this machine's load)
    assert 0 <= a.t_rx - a.t < 1.0 and link.pilot_gain.value == 0.5
    # the sample against the true state at its own stamp (time_boot_ms through the link's clock
    # rule; truth on the monotonic clock at 100 Hz, so within 5 ms)
    ts = np.array([r["t_ns"] for r in truth]) * 1e-9
    g = truth[int(np.argmin(abs(ts - p.t)))]
    np.testing.assert_allclose(p.p_W, g["p_WB"], atol=0.005)
    g = truth[int(np.argmin(abs(ts - a.t)))]
    np.testing.assert_allclose(quat_to_R(a.q_WB), quat_to_R(g["q_WB"]), atol=0.005)
    np.testing.assert_allclose(a.w_B, g["nu"][3:], atol=0.02)


def test_noise_option_uses_the_sensor_models(make_sim):
    sim = make_sim(listen=("udp:127.0.0.1:0",), noise=True, seed=7)
    with MavlinkLink(LinkSettings(connection=f"udpout:127.0.0.1:{sim.ports[0]}")) as link:
        assert link.wait_autopilot(30)
        errs = []
        last = None
        end = time.monotonic() + 60
        while time.monotonic() < end and len(errs) < 40:
            p = link.position
            if p is not None and p is not last:
                errs.append(p.p_W - sim.plant.p_WB)
                last = p
            time.sleep(0.01)
        e = np.array(errs)
        assert len(e) > 20
        print(f"\nposition error with noise: std {e.std(axis=0)} m, mean {e.mean(axis=0)} m")
        # sim/sensors.py's defaults: 0.05 m white + 0.05 m bias per axis
        assert 0.01 < np.sqrt((e ** 2).mean()) < 0.3


def test_object_pose_goes_to_the_sink_at_15_hz(make_sim):
    got = []
    sim = SimArduSub(SimConfig(listen=("tcp:127.0.0.1:0",)),
                     pose_sink=lambda t_ns, frame, p, q: got.append((time.time_ns(), t_ns, frame, p, q))).start()
    try:
        # 2 s of the simulator's clock (the poses' stamps)
        assert wait_for(lambda: got and got[-1][1] - got[0][1] >= 2e9, timeout=60)
    finally:
        sim.close()
    stamps = np.array([g[1] for g in got])
    per_s = np.sum(stamps < stamps[0] + 1e9)        # in the first second of stamps
    assert 14 <= per_s <= 16, per_s
    wall, t_ns, frame, p, q = got[0]
    assert frame == "body" and len(p) == 3 and len(q) == 4
    assert abs(np.linalg.norm(q) - 1) < 1e-9
    # stamped at measurement, delivered at once (no noise; its latency model would be 50 ms):
    # the median, as a loaded machine may hold up a delivery now and then
    delay = np.median([w - t for w, t, *_ in got])
    assert 0 <= delay < 25e6, delay
    # the paper's start: object at (0, 0, 2) m, vehicle at (5, 0, 1) m facing east -> C in B
    np.testing.assert_allclose(p, [0.0, 5.0, 1.0], atol=0.02)


def test_main_serves_and_stops_on_sigterm():
    import socket
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    proc = subprocess.Popen([sys.executable, "-c", "import sys, sim.ardusub as a; sys.exit(a.main(sys.argv[1:]))",
                             "--listen", f"tcp:127.0.0.1:{port}"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        link = MavlinkLink(LinkSettings(connection=f"tcp:127.0.0.1:{port}", tcp_retry_s=0.1)).start()
        try:
            assert link.wait_autopilot(10), proc.stderr.read1().decode() if proc.poll() is not None else ""
        finally:
            link.close()
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=5)
        err = proc.stderr.read().decode()
        assert rc == 0, err
        assert "stopped after" in err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
        proc.stderr.close()


def test_bad_sim_config_is_a_clear_error():
    with pytest.raises(ValueError, match="plant.frame"):
        SimConfig(plant=PlantSpec(frame="quad"))
    with pytest.raises(ValueError, match="listen"):
        SimArduSub(SimConfig(listen=("serial:/dev/x",)))
    with pytest.raises(ValueError, match="FS_PILOT_TIMEOUT"):
        SimConfig(fs_pilot_timeout_s=5.0)


def test_object_pose_published_on_zenoh_through_the_cli_glue(make_sim):
    """The glue `relsvc sim` uses: sim.ardusub's pose_sink = relsvc.io.zenoh.PosePublisher.put;
    the daemon's ZenohLink receives the drifting object as from a recognition module."""
    import socket as so
    from relsvc.config import ZenohConfig
    from relsvc.io.zenoh import PosePublisher, ZenohLink, open_session
    with so.socket() as s:
        s.bind(("127.0.0.1", 0))
        zport = s.getsockname()[1]
    zl = ZenohLink(ZenohConfig(listen=(f"tcp/127.0.0.1:{zport}",))).open()
    sess = open_session(ZenohConfig(connect=(f"tcp/127.0.0.1:{zport}",)))
    pub = PosePublisher(sess, key="relsvc/object/pose")
    sim = SimArduSub(SimConfig(listen=("tcp:127.0.0.1:0",)), pose_sink=pub.put).start()
    try:
        assert wait_for(lambda: zl.latest_pose() is not None, timeout=60)
        ps = zl.latest_pose()
        assert ps.frame == "body"
        np.testing.assert_allclose(ps.p, [0.0, 5.0, 1.0], atol=0.1)
        assert 0 <= ps.t_rx - ps.t < 1.0          # the stamp on the receiver's clock: not seconds off
    finally:
        sim.close()
        pub.close()
        sess.close()
        zl.close()


def test_gcs_sysid_range_and_target_rule(make_sim, peers):
    """MAV_GCS_SYSID..MAV_GCS_SYSID_HI (4.7) are all GCS ids; MANUAL_CONTROL needs target = 1."""
    sim = make_sim(gcs_sysid=200, gcs_sysid_hi=210)
    url = f"tcp:127.0.0.1:{sim.ports[0]}"
    inside, outside = peers(url, sysid=205), peers(url, sysid=255)
    assert recv(inside, "HEARTBEAT") is not None and recv(outside, "HEARTBEAT") is not None
    for _ in range(5):
        outside.mav.manual_control_send(1, 0, 0, 500, 0, 0)      # not in 200..210
        inside.mav.manual_control_send(2, 0, 0, 500, 0, 0)       # wrong target
    assert wait_for(lambda: sim.stats["pilot_ignored"] == 10)
    assert sim.stats["pilot_accepted"] == 0
    for _ in range(5):
        inside.mav.manual_control_send(1, 0, 0, 500, 0, 0)
    assert wait_for(lambda: sim.stats["pilot_accepted"] == 5)


def test_truth_sink_at_100_hz_on_the_monotonic_clock():
    got = []
    sim = SimArduSub(SimConfig(listen=("tcp:127.0.0.1:0",)), truth_sink=got.append).start()
    try:
        assert wait_for(lambda: len(got) >= 50, timeout=60)
    finally:
        sim.close()
    r = got[-1]
    assert set(r) == {"t_ns", "p_WB", "q_WB", "nu", "p_WC", "q_WC", "lag_us"}
    assert 0 <= time.monotonic_ns() - r["t_ns"] < 10e9      # the monotonic clock, not the wall clock
    d = np.diff([g["t_ns"] for g in got]) * 1e-9
    np.testing.assert_allclose(np.median(d), 0.01, atol=1e-6)
    np.testing.assert_allclose(got[0]["p_WB"], [5.0, 0.0, 1.0], atol=1e-3)
    np.testing.assert_allclose(got[0]["p_WC"], [0.0, 0.0, 2.0], atol=1e-3)


def test_truth_says_how_late_the_simulator_ran_its_steps():
    """lag_us: wall time at which a step was computed minus its sim time. A 300 ms stall (here
    the sink itself) shows in the steps computed after it, and the lag is never more than the
    time at which the sink saw the record."""
    got, seen = [], []

    def sink(r):
        got.append(r)
        seen.append(time.monotonic_ns())
        if len(got) == 20:
            time.sleep(0.3)
    sim = SimArduSub(SimConfig(listen=("tcp:127.0.0.1:0",)), truth_sink=sink).start()
    try:
        assert wait_for(lambda: len(got) >= 60, timeout=60)
    finally:
        sim.close()
    lag = np.array([r["lag_us"] for r in got]) * 1e-6
    upper = (np.array(seen) - np.array([r["t_ns"] for r in got])) * 1e-9
    assert np.all(lag >= 0) and np.all(lag <= upper + 1e-6)
    assert np.median(lag[:19]) < 0.1                    # keeping up: far less than the stall
    # the steps after it were computed late (the first of them, or the first after the rest of
    # a catch-up batch that was already running), then caught up
    assert lag[20:40].max() >= 0.28, lag[20:40]
    assert np.median(lag[-10:]) < 0.1, lag[-10:]


def test_hold_until_thrust_carries_the_vehicle_with_the_object(make_sim, peers):
    from relsvc.core.so3 import quat_to_R
    truth = []
    sim = SimArduSub(SimConfig(listen=("tcp:127.0.0.1:0",), hold_until_thrust=True), truth_sink=truth.append).start()

    def rel(r):
        R_WC = quat_to_R(r["q_WC"])
        return R_WC.T @ (np.array(r["p_WB"]) - r["p_WC"]), R_WC.T @ quat_to_R(r["q_WB"])
    try:
        gcs = peers(f"tcp:127.0.0.1:{sim.ports[0]}")
        assert recv(gcs, "HEARTBEAT") is not None
        assert command(gcs, mav2.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0
        for _ in range(20):                      # armed, neutral input: still carried
            gcs.mav.manual_control_send(1, 0, 0, 500, 0, 0)
            time.sleep(0.01)
        assert wait_for(lambda: len(truth) > 20, timeout=60)
        held = list(truth)
        assert len(held) > 10 and held[-1]["p_WC"] != held[0]["p_WC"]     # the object moves
        P0, R0 = rel(held[0])
        for r in held:                                                   # the relative pose does not
            P, R = rel(r)
            np.testing.assert_allclose(P, P0, atol=1e-9)
            np.testing.assert_allclose(R, R0, atol=1e-9)
        np.testing.assert_allclose(P0, [0.0, -5.0, -1.0], atol=1e-9)   # the paper's start, in C
        def moved():                                                    # released: it flies on its own
            gcs.mav.manual_control_send(1, 0, 0, 800, 0, 0)
            return np.linalg.norm(rel(truth[-1])[0] - P0) > 0.01
        assert wait_for(moved, timeout=60, step=0.01)
    finally:
        sim.close()


def test_freeze_until_thrust_releases_at_the_first_thrust(make_sim, peers):
    truth = []
    sim = SimArduSub(SimConfig(listen=("tcp:127.0.0.1:0",), freeze_until_thrust=True), truth_sink=truth.append).start()
    try:
        gcs = peers(f"tcp:127.0.0.1:{sim.ports[0]}")
        assert recv(gcs, "HEARTBEAT") is not None
        assert wait_for(lambda: len(truth) > 20, timeout=60)
        held = list(truth)
        assert all(r["p_WB"] == [5.0, 0.0, 1.0] and r["p_WC"] == held[0]["p_WC"] for r in held)
        assert command(gcs, mav2.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0
        time.sleep(0.2)             # armed, no thrust yet: still held
        assert truth[-1]["p_WB"] == [5.0, 0.0, 1.0] and truth[-1]["p_WC"] == held[0]["p_WC"]
        def released():
            gcs.mav.manual_control_send(1, 300, 0, 500, 0, 0)
            return truth[-1]["p_WC"] != held[0]["p_WC"] and truth[-1]["p_WB"] != [5.0, 0.0, 1.0]
        assert wait_for(released, timeout=60, step=0.01)
    finally:
        sim.close()


def _mission_sensing(t_release: float, pre_steps: int):
    """A frozen, noisy simulated vehicle released at sim time t_release after `pre_steps`
    measurements during start-up: its telemetry and pose samples over the first 2 s after the
    release, on the mission's clock (the plant is never advanced, so only noise differs)."""
    poses = []
    sim = SimArduSub(SimConfig(listen=(), noise=True, seed=3, freeze_until_thrust=True),
                     pose_sink=lambda t_ns, frame, p, q: poses.append((t_ns, p, q)))
    try:
        sim.t_boot, sim._wall_minus_mono = 100.0, 0.0
        h = 1.0 / sim.cfg.loop_hz
        for k in range(pre_steps):              # start-up: telemetry drawn, poses published
            sim.stats["steps"] += 1
            sim._measure(sim.t_boot + k * h, True)
            sim._object(k * h, 0.0)
        sim._restart_sensing(t_release)         # what the first thrust does (_step)
        meas = []
        for k in range(round(2.0 / h)):
            t = t_release + k * h
            sim.stats["steps"] += 1
            if k % 8 == 0:                      # a 50 Hz telemetry bucket
                meas.append(sim._measure(sim.t_boot + t, True))
            sim._object(t, 0.0)
    finally:
        sim.close()
    t_ns0 = round((sim.t_boot + t_release) * 1e9)
    mission = [(t_ns - t_ns0, p, q) for t_ns, p, q in poses if t_ns >= t_ns0]
    pre_release = sum(1 for t_ns, _, _ in poses if t_ns < t_ns0)
    return meas, mission, pre_release


def test_mission_sensing_is_the_seeds_whatever_start_up_took():
    """The dry run's noise, drops and loss bursts start with the mission (the release), so two
    dry runs of one seed see the same sensing however long their start-ups took. Fails when the
    sensor models run on from boot: the start-up's draws shift the mission's realization."""
    m1, p1, pre1 = _mission_sensing(1.2375, 200)
    m2, p2, pre2 = _mission_sensing(3.0125, 900)
    assert pre1 != pre2 and len(m1) == len(m2) == 100
    assert m1 == m2
    assert len(p1) == len(p2) >= 20
    for (t1, a1, b1), (t2, a2, b2) in zip(p1, p2):
        assert abs(t1 - t2) <= 1_000 and a1 == a2 and b1 == b2     # stamps within 1 us
    # and it is noise: the samples differ from each other and from the truth
    assert len({m[2] for m in m1}) == len(m1)


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity") or len(os.sched_getaffinity(0)) < 2,
                    reason="needs two CPUs and CPU affinity")
def test_relsvc_sim_keeps_its_truth_log_writer_on_the_given_cpus(tmp_path):
    """`relsvc sim --truth-log-cpus` (what a dry run passes: every CPU but the loop's) pins the
    truth log's writer thread there, and only it; and a bad list is refused by name."""
    import socket
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    cpus = sorted(os.sched_getaffinity(0))
    proc = subprocess.Popen([sys.executable, "-m", "relsvc.cli", "sim", "--listen", f"tcp:127.0.0.1:{port}",
                             "--zenoh-listen", "tcp/127.0.0.1:0", "--truth-log", str(tmp_path / "t.mcap"),
                             "--truth-log-cpus", str(cpus[0])], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)

    def threads():
        out = {}
        for tid in os.listdir(f"/proc/{proc.pid}/task"):
            try:
                out[int(tid)] = Path(f"/proc/{proc.pid}/task/{tid}/comm").read_text().strip()
            except OSError:
                pass
        return out
    try:
        assert wait_for(lambda: "relsvc-recorder" in threads().values(), 15.0)
        named = threads()
        (writer,) = [t for t, n in named.items() if n == "relsvc-recorder"]
        # the thread is named when it starts, its CPUs are set just after the recorder returns
        assert wait_for(lambda: os.sched_getaffinity(writer) == {cpus[0]}, 5.0), os.sched_getaffinity(writer)
        assert named[proc.pid] == "relsvc-sim"
        assert os.sched_getaffinity(proc.pid) == set(cpus)        # the simulator itself: all CPUs
    finally:
        proc.terminate()
        proc.wait(10)
        proc.stderr.close()
    bad = subprocess.run([sys.executable, "-m", "relsvc.cli", "sim", "--truth-log-cpus", "x,1"], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--truth-log-cpus" in bad.stderr

"""Logs Foxglove reads right and the live view: a real dry run (the daemon and the simulated
vehicle in their processes) with its Foxglove WebSocket server, a client speaking the protocol
subscribed to it, and the log it wrote checked for one clock; the log clock, the hand-off and
the user's mistakes on their own."""
import json
import math
import struct
import subprocess
import sys
import time

import pytest
from mcap.reader import make_reader

from relsvc import analysis as A
from relsvc import config as C
from relsvc import replay as R
from relsvc.logs import TOPIC_EVENT, LogReader, Recorder
from relsvc.logs import foxglove as F
from relsvc.logclock import STEP_REPORT_NS, LogClock
from relsvc.dryrun import free_port

websockets_sync = pytest.importorskip("websockets.sync.client")
pytest.importorskip("foxglove")

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]    # the SDK's server speaks the first
WANT = ("/tf", "/relsvc/tick")


def _connect(port: int, deadline: float):
    """A connection to the server once it listens."""
    while True:
        try:
            return websockets_sync.connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, open_timeout=2.0)
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


def _advertised(ws) -> dict:
    """serverInfo, then the advertised channels by topic."""
    info = json.loads(ws.recv(timeout=10.0))
    assert info["op"] == "serverInfo"
    channels = {}
    while not all(t in channels for t in WANT):
        m = json.loads(ws.recv(timeout=10.0))
        if m["op"] == "advertise":
            channels.update({c["topic"]: c for c in m["channels"]})
    return channels


def _receive_until_closed(ws, channels) -> list:
    """Subscribe to WANT; every message data frame as (topic, log time, decoded JSON)."""
    from websockets.exceptions import ConnectionClosed
    subs = {i: t for i, t in enumerate(WANT)}
    ws.send(json.dumps({"op": "subscribe", "subscriptions": [
        {"id": i, "channelId": channels[t]["id"]} for i, t in subs.items()]}))
    got = []
    try:
        while True:
            m = ws.recv(timeout=60.0)
            if isinstance(m, bytes) and m[0] == 0x01:       # message data: sub id, log time, payload
                sid, t = struct.unpack_from("<IQ", m, 1)
                got.append((subs[sid], t, json.loads(m[13:])))
    except (ConnectionClosed, TimeoutError):
        pass
    return got


@pytest.fixture(scope="module")
def live_dry_run(tmp_path_factory):
    """A 4 s dry run with the live view on, one client subscribed to /tf and the ticks; the
    wall clock read before it started and after it ended."""
    d = tmp_path_factory.mktemp("live")
    port = free_port()
    wall0 = time.time_ns()
    proc = subprocess.Popen([sys.executable, "-m", "relsvc.cli", "dry-run", "--duration", "4", "--json",
                             "--log-dir", str(d), "--foxglove", f"127.0.0.1:{port}"],
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        with _connect(port, time.monotonic() + 60.0) as ws:
            got = _receive_until_closed(ws, _advertised(ws))
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    wall1 = time.time_ns()
    assert proc.returncode == 0, err
    assert f"live view on ws://127.0.0.1:{port}" in err
    m = json.loads(out)
    return m, got, wall0, wall1


def test_dry_run_log_has_one_clock(live_dry_run):
    m, _, wall0, wall1 = live_dry_run
    path = m["log"]
    recs = list(LogReader(path).messages())
    assert LogReader(path).schema_version == 2
    times = [r.log_time_ns for r in recs]
    # every log time within the run's wall-clock span; the file in log-time order (so per channel)
    assert wall0 <= min(times) and max(times) <= wall1
    assert all(a <= b for a, b in zip(times, times[1:]))
    # one mapping: a record's log time is its monotonic t_ns plus the same offset, every topic
    stamped = [r for r in recs if r.topic in ("/relsvc/tick", TOPIC_EVENT)]
    offsets = {r.log_time_ns - r.data["t_ns"] for r in stamped}
    assert len(offsets) == 1, sorted(offsets)[:3]
    ticks = [r for r in recs if r.topic == "/relsvc/tick"]
    assert ticks[-1].log_time_ns - ticks[0].log_time_ns == ticks[-1].data["t_ns"] - ticks[0].data["t_ns"]
    assert ticks[-1].log_time_ns - ticks[0].log_time_ns >= 4e9          # at least the engaged time
    # the Foxglove messages carry their log time as their own stamp
    for r in recs:
        ts = r.data.get("timestamp") if r.topic in F.TOPICS and r.topic != F.TOPIC_SCENE else None
        if r.topic in F.TOPICS and r.topic != F.TOPIC_SCENE:
            assert ts["sec"] * 1_000_000_000 + ts["nsec"] == r.log_time_ns, r
    # what `mcap info` shows: the summary's start and end are the first and last message's
    with open(path, "rb") as f:
        st = make_reader(f).get_summary().statistics
    assert (st.message_start_time, st.message_end_time) == (min(times), max(times))


def test_dry_run_log_shows_the_scene_and_replays(live_dry_run):
    m, _, _, _ = live_dry_run
    lr = LogReader(m["log"])
    topics = lr.topics()
    assert topics["/tf"] == "foxglove.FrameTransform"
    assert topics[F.TOPIC_POSE_VEHICLE] == topics[F.TOPIC_POSE_REFERENCE] == "foxglove.PoseInFrame"
    assert topics[F.TOPIC_SCENE] == "foxglove.SceneUpdate"
    by = lr.by_topic()
    frames = {(t["parent_frame_id"], t["child_frame_id"]) for t in by["/tf"]}
    assert frames == {("enu", "world"), ("world", "body"), ("world", "object"), ("object", "reference")}
    # the display frame all along, not once: no gap between enu transforms longer than 0.2 s
    enu = [t["timestamp"]["sec"] + t["timestamp"]["nsec"] * 1e-9 for t in by["/tf"] if t["parent_frame_id"] == "enu"]
    assert max(b - a for a, b in zip(enu, enu[1:])) < 0.2
    # the path is the configured petal's, in {C}, locked to the object
    path = by[F.TOPIC_SCENE][-1]["entities"][0]
    assert path["frame_id"] == "object" and path["frame_locked"] is True
    pts = path["lines"][0]["points"]
    ref = C.Config().reference.build()
    for k in (0, 60, 120):
        P = ref.sample(ref.period_s * k / F.PATH_POINTS).P_d
        assert [pts[k][a] for a in "xyz"] == pytest.approx(list(P), abs=1e-12)
    # and the log replays bit for bit
    assert R.replay(m["log"])["max_abs_diff"] == 0.0


def test_live_view_serves_the_logs_messages(live_dry_run):
    m, got, _, _ = live_dry_run
    assert m["live_view"]["dropped"] == 0
    by_seq = {r.data["seq"]: r for r in LogReader(m["log"]).messages("/relsvc/tick")}
    tf_log = {(r.log_time_ns, r.data["child_frame_id"]): r.data for r in LogReader(m["log"]).messages("/tf")}
    ticks = [(t, d) for topic, t, d in got if topic == "/relsvc/tick"]
    tfs = [(t, d) for topic, t, d in got if topic == "/tf"]
    assert len(ticks) >= 40 and len(tfs) >= 40         # 4 s at 20 Hz, the client in from the start
    for t, d in ticks:
        rec = by_seq[d["seq"]]
        assert d == rec.data and t == rec.log_time_ns   # the same record at the same time
    assert {d["seq"] % 5 for _, d in ticks} == {0}        # decimated to rate_hz, 20 of 100 Hz
    tick_at = {r.log_time_ns: r.data for r in LogReader(m["log"]).messages("/relsvc/tick")}
    refs = C.load(None).reference
    for t, d in tfs:
        if (t, d["child_frame_id"]) in tf_log:
            assert tf_log[(t, d["child_frame_id"])] == d
            continue
        # transforms go with the first tick 45 ms after the last ones: the log's ticks come
        # every 10 ms, the live view's every 50 ms, so where a tick was late the two pick
        # neighbouring ticks. Then the live one must be what the logged tick it was sent with
        # gives, derived afresh.
        derived = {msg["child_frame_id"]: msg for topic, msg in
                   F.FoxgloveView(refs, 100.0).messages("/relsvc/tick", t, tick_at[t]) if topic == "/tf"}
        assert derived[d["child_frame_id"]] == d


def test_log_clock_maps_and_reports_a_step(tmp_path, monkeypatch):
    c = LogClock(offset_ns=1_000)
    assert c.wall_ns(5) == 1_005
    c = LogClock()
    assert abs(c.now_ns() - time.time_ns()) < 50e6
    assert c.new_step() is None
    p = tmp_path / "s.mcap"
    rec = Recorder(p, flush_interval_s=0.05, clock=c)
    real = time.time_ns
    monkeypatch.setattr(time, "time_ns", lambda: real() + 3_600_000_000_000)     # date -s: +1 h
    t_before = c.wall_ns(time.monotonic_ns())
    deadline = time.monotonic() + 20
    while not any(e["kind"] == "clock" for e in rec_events(rec, p)) and time.monotonic() < deadline:
        time.sleep(0.05)
    rec.event("after", "the mapping did not move")
    rec.close()
    monkeypatch.undo()
    ev = LogReader(p).read(TOPIC_EVENT)
    clock = [e for e in ev if e["kind"] == "clock"]
    assert len(clock) == 1 and abs(clock[0]["detail"]["step_ns"] - 3.6e12) < STEP_REPORT_NS
    after = [r for r in LogReader(p).messages(TOPIC_EVENT) if r.data["kind"] == "after"][0]
    assert after.log_time_ns - t_before < 60e9          # an hour ahead it would be, were it re-mapped


def rec_events(rec, p):
    """The events written so far (the recorder flushes every 0.05 s here)."""
    try:
        return [r.data for r in LogReader(p).messages(TOPIC_EVENT)]
    except Exception:
        return []


class _Ch:
    def __init__(self):
        self.sinks, self.logged = True, []

    def has_sinks(self):
        return self.sinks

    def log(self, payload, log_time):
        self.logged.append((payload, log_time))


def test_live_hand_off_is_bounded_decimated_and_counted():
    """The loop's side of the live view, without a server: ticks only while someone listens,
    one in `every`, a full queue drops and counts; events always (the view needs them)."""
    from relsvc.io.live import LiveView
    lv = object.__new__(LiveView)
    lv._q, lv._maxsize, lv._every, lv._dropped, lv._wanted = __import__("collections").deque(), 4, 5, 0, False
    assert not lv.record("/relsvc/tick", {"seq": 0}, 1)            # no client
    lv._wanted = True
    taken = [lv.record("/relsvc/tick", {"seq": s}, s) for s in range(30)]
    assert taken == [s % 5 == 0 and s < 20 for s in range(30)]    # 0, 5, 10, 15; then full
    assert lv._dropped == 2 and not lv.record(TOPIC_EVENT, {"t_ns": 0, "kind": "x"}, 0)
    lv._wanted, lv._q = False, __import__("collections").deque()
    assert lv.record(TOPIC_EVENT, {"t_ns": 0, "kind": "x"}, 0)


def test_foxglove_view_messages_follow_the_records():
    v = F.FoxgloveView(C.Config().reference, 100.0)
    est = {"ready": True, "p_WB": (1.0, 2.0, 3.0), "q_WB": (1.0, 0.0, 0.0, 0.0), "p_WC": (0.0, 0.0, 5.0),
           "q_WC": (math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5))}
    ref = {"P_d": (0.0, 5.0, -1.0), "R_d": ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))}
    per_tick = [[t for t, _ in v.messages("/relsvc/tick", 10_000_000 * k, {"seq": k, "estimate": est, "reference": ref})]
                for k in range(101)]
    assert [k for k, ts in enumerate(per_tick) if "/tf" in ts] == list(range(0, 101, 5))      # 20 Hz
    assert [k for k, ts in enumerate(per_tick) if F.TOPIC_SCENE in ts] == [0, 100]           # 1 Hz
    out = dict((t, d) for t, d in v.messages("/relsvc/tick", 2_000_000_000, {"seq": 200, "estimate": est,
                                                                               "reference": ref}) if t != "/tf")
    assert out[F.TOPIC_POSE_REFERENCE]["frame_id"] == "object"
    assert out[F.TOPIC_POSE_REFERENCE]["pose"]["position"] == {"x": 0.0, "y": 5.0, "z": -1.0}
    # a reference command changes the path at once
    v.messages(TOPIC_EVENT, 2_005_000_000, {"kind": "command", "detail": {"kind": "circle", "params": None}})
    scene = dict(v.messages("/relsvc/tick", 2_010_000_000, {"seq": 201}))[F.TOPIC_SCENE]
    pts = scene["entities"][0]["lines"][0]["points"]
    assert all(math.hypot(p["x"], p["y"]) == pytest.approx(3.0) for p in pts)    # the circle's radius


@pytest.mark.parametrize("text, starts", [
    ('[foxglove]\nlisten = "localhost:99999"', "foxglove.listen: expected"),
    ('[foxglove]\nlisten = "8765x"', "foxglove.listen: expected"),
    ('[foxglove]\nrate_hz = 200.0', "foxglove.rate_hz: expected at most the control rate"),
])
def test_bad_live_settings_name_the_key(text, starts):
    with pytest.raises(C.ConfigError) as e:
        C.loads(text)
    assert str(e.value).startswith(starts)


def test_listen_forms():
    assert C.parse_listen("") is None
    assert C.parse_listen("8765") == ("127.0.0.1", 8765)
    assert C.parse_listen("0.0.0.0:8765") == ("0.0.0.0", 8765)
    assert C.parse_listen("[::1]:9000") == ("::1", 9000)


def test_live_view_asked_for_without_the_package_is_one_line(monkeypatch, tmp_path, capsys):
    from relsvc.io.live import LiveUnavailable, live_for_config
    monkeypatch.setitem(sys.modules, "foxglove", None)
    with pytest.raises(LiveUnavailable) as e:
        live_for_config(C.Config(), {}, "8765")
    assert "pip install 'relsvc[live]'" in str(e.value) and "\n" not in str(e.value)
    assert live_for_config(C.Config(), {}) is None               # off by default: nothing needed
    from relsvc.cli import main
    cfg = tmp_path / "c.toml"
    cfg.write_text('[mavlink]\nconnection = "tcp:127.0.0.1:1"\n')
    assert main(["run", "--config", str(cfg), "--foxglove", "nonsense"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("relsvc run: --foxglove: expected")


def test_non_loopback_listening_is_warned_about():
    from relsvc.io.live import describe, is_loopback
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0")

    class L:
        url, host = "ws://0.0.0.0:1", "0.0.0.0"
    lines = describe(L())
    assert len(lines) == 2 and lines[1].startswith("warning:")

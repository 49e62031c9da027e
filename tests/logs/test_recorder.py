"""relsvc.logs (writer and reader): MCAP files written on a thread, read back, torn, corrupted and recovered."""
import json
import math
import os
import signal
import struct
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from relsvc.core.so3 import quat_to_R
from relsvc.logs import writer as rec
from relsvc.logs import TICK_SCHEMA, TOPIC_RECORDER, LogError, LogReader, Recorder, recover
from relsvc.logs.foxglove import FRAME_B, FRAME_ENU, FRAME_W, Q_ENU_NED, TOPIC_TF, frame_transform


def validate(obj, schema, path="$"):
    """The subset of JSON Schema our schemas use (type, properties, required, items,
    minItems/maxItems, minimum/maximum), checked independently of the writer."""
    types = schema.get("type")
    if types is not None:
        types = [types] if isinstance(types, str) else types
        py = {"object": dict, "array": list, "string": str, "boolean": bool, "null": type(None)}
        ok = False
        for t in types:
            if t == "integer":
                ok |= isinstance(obj, int) and not isinstance(obj, bool)
            elif t == "number":
                ok |= isinstance(obj, (int, float)) and not isinstance(obj, bool)
            else:
                ok |= isinstance(obj, py[t])
        assert ok, f"{path}: {obj!r} is not {types}"
    if isinstance(obj, dict):
        for k in schema.get("required", []):
            assert k in obj, f"{path}: missing {k}"
        for k, sub in schema.get("properties", {}).items():
            if k in obj:
                validate(obj[k], sub, f"{path}.{k}")
    if isinstance(obj, list):
        if "minItems" in schema:
            assert len(obj) >= schema["minItems"], path
        if "maxItems" in schema:
            assert len(obj) <= schema["maxItems"], path
        for i, x in enumerate(obj):
            if "items" in schema:
                validate(x, schema["items"], f"{path}[{i}]")
    if isinstance(obj, (int, float)) and not isinstance(obj, bool):
        if "minimum" in schema:
            assert obj >= schema["minimum"], path
        if "maximum" in schema:
            assert obj <= schema["maximum"], path


def tick(i, **extra):
    d = {"seq": i, "t_ns": 1_000_000_000 + i * 10_000_000, "state": "engaged",
         "tau_req": [0.1 * i, -0.2, 0.3, 0.0, 1e-9, -5.0],
         "tau_applied": np.array([0.1 * i, -0.2, 0.3, 0.0, 1e-9, -5.0]),
         "inputs": {"pose": {"t_ns": 123, "p": [1.0, 2.0, 3.0]}}}
    d.update(extra)
    return d


def test_write_and_read_back(tmp_path):
    p = tmp_path / "run.mcap"
    cfg = {"controller": {"KD": [12.0] * 6}, "log": {"queue_size": 64}}
    with Recorder(p, {"/relsvc/tick": TICK_SCHEMA}, config=cfg, metadata={"vehicle": "rov1"}) as r:
        for i in range(500):
            assert r.record("/relsvc/tick", tick(i), log_time_ns=1_000_000_000 + i * 10_000_000)
        r.record_tf(1_000_000_000, FRAME_W, FRAME_B, [1, 2, 3], [1, 0, 0, 0])
        r.event("engaged", "by command", {"cmd_id": 1}, t_ns=1_000_000_001)
    st = r.stats()
    assert st["dropped"] == 0 and st["error"] is None
    lr = LogReader(p)
    assert lr.schema_version == rec.SCHEMA_VERSION
    assert lr.config == cfg
    assert lr.metadata["vehicle"] == "rov1"
    assert lr.software_version
    ticks = lr.read("/relsvc/tick")
    assert lr.complete is True and lr.error is None
    assert [t["seq"] for t in ticks] == list(range(500))
    assert ticks[7]["tau_applied"] == [0.1 * 7, -0.2, 0.3, 0.0, 1e-9, -5.0]   # ndarray -> list
    by = lr.by_topic()
    assert len(by["/relsvc/event"]) == 1 and by["/relsvc/event"][0]["detail"] == {"cmd_id": 1}
    assert by[TOPIC_RECORDER][-1]["final"] is True and by[TOPIC_RECORDER][-1]["written"] == 503
    # the file is complete and indexed for any MCAP reader
    with open(p, "rb") as f:
        summ = make_reader(f).get_summary()
    topics = {c.topic: c for c in summ.channels.values()}
    counts = {topics_id.topic: summ.statistics.channel_message_counts[i]
              for i, topics_id in summ.channels.items()}
    assert counts["/relsvc/tick"] == 500 and counts[TOPIC_TF] == 2     # ours + the enu frame
    for topic, ch in topics.items():
        s = summ.schemas[ch.schema_id]
        assert ch.message_encoding == "json" and s.encoding == "jsonschema"
        assert s.name == json.loads(s.data)["title"]
    assert summ.schemas[topics[TOPIC_TF].schema_id].name == "foxglove.FrameTransform"


def test_records_match_their_schemas(tmp_path):
    p = tmp_path / "s.mcap"
    with Recorder(p, {"/relsvc/tick": TICK_SCHEMA}) as r:
        r.record("/relsvc/tick", tick(1))
        r.record_tf(2_500_000_001, FRAME_W, FRAME_B, [1, 2, 3], [0.5, 0.5, 0.5, 0.5])
        r.event("failsafe", "object stale", {"age_s": 1.2})
    with open(p, "rb") as f:
        reader = make_reader(f)
        n = 0
        for schema, channel, message in reader.iter_messages():
            validate(json.loads(message.data), json.loads(schema.data))
            n += 1
    assert n == 5   # tick, the enu frame, our tf, event, the recorder's final stats
    tf = LogReader(p).read(TOPIC_TF)
    assert tf[1]["timestamp"] == {"sec": 2, "nsec": 500_000_001}


def qrot(q_xyzw, v):
    """Rotate v by a unit quaternion given as Foxglove's {x, y, z, w}: v' = v + 2w(u x v) + 2u x (u x v)."""
    x, y, z, w = q_xyzw
    u = np.array([x, y, z])
    v = np.asarray(v, float)
    return v + 2 * w * np.cross(u, v) + 2 * np.cross(u, np.cross(u, v))


def test_frame_transform_convention():
    # tf convention (ROS, Foxglove): a point x in the child frame is R x + t in the parent.
    # 90 deg about z, translation (1, 2, 0): child (1, 0, 0) -> parent (1, 3, 0)
    s = math.sqrt(0.5)
    ft = frame_transform(0, "parent", "child", [1, 2, 0], [s, 0, 0, s])
    r, t = ft["rotation"], ft["translation"]
    out = qrot((r["x"], r["y"], r["z"], r["w"]), [1, 0, 0]) + [t["x"], t["y"], t["z"]]
    np.testing.assert_allclose(out, [1, 3, 0], atol=1e-12)
    # W -> B with (p_WB, q_WB) maps B coordinates into W the way R_WB does
    q = np.array([0.3, -0.2, 0.9, 0.25])
    q /= np.linalg.norm(q)
    ft = frame_transform(0, FRAME_W, FRAME_B, [4, 5, 6], q)
    r = ft["rotation"]
    x_B = np.array([0.7, -1.1, 2.0])
    np.testing.assert_allclose(qrot((r["x"], r["y"], r["z"], r["w"]), x_B) + [4, 5, 6],
                               quat_to_R(q) @ x_B + [4, 5, 6], atol=1e-12)
    # the fixed enu -> world (NED) frame: north is ENU y, down is ENU -z
    qe = Q_ENU_NED
    e = (qe[1], qe[2], qe[3], qe[0])
    np.testing.assert_allclose(qrot(e, [1, 0, 0]), [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(qrot(e, [0, 1, 0]), [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(qrot(e, [0, 0, 1]), [0, 0, -1], atol=1e-12)


def test_enu_frame_is_in_the_log(tmp_path):
    p = tmp_path / "e.mcap"
    Recorder(p).close()
    tf = LogReader(p).read(TOPIC_TF)
    assert [(m["parent_frame_id"], m["child_frame_id"]) for m in tf] == [(FRAME_ENU, FRAME_W)]


def random_doubles(n, seed=1):
    """Finite doubles from random bit patterns (all exponents, subnormals, signed zeros)."""
    bits = np.random.default_rng(seed).integers(0, 2**64, size=4 * n, dtype=np.uint64)
    x = bits.view(np.float64)
    x = x[np.isfinite(x)][:n]
    return np.concatenate((x, [0.0, -0.0, 5e-324, -5e-324, 1.7976931348623157e308, 0.1, 1 / 3]))


def test_floats_round_trip_bit_for_bit(tmp_path):
    """Replay needs the logged inputs exactly: JSON writes floats with repr(), the shortest
    decimal that reads back as the same double."""
    x = random_doubles(3000)
    p = tmp_path / "f.mcap"
    with Recorder(p, {"/x": {"title": "test.X"}}) as r:
        for i in range(0, len(x), 100):
            r.record("/x", {"v": x[i:i + 100], "first": float(x[i])})
    back = np.concatenate([d["v"] for d in LogReader(p).read("/x")])
    assert back.dtype == np.float64 and len(back) == len(x)
    assert back.tobytes() == x.tobytes()     # identical bits, -0.0 and subnormals included
    assert struct.pack("<d", LogReader(p).read("/x")[0]["first"]) == struct.pack("<d", x[0])


def test_nonfinite_written_as_null_and_counted(tmp_path):
    p = tmp_path / "n.mcap"
    with Recorder(p, {"/x": {"title": "test.X"}}) as r:
        r.record("/x", {"a": [1.0, float("nan")], "b": np.array([np.inf, 2.0]), "c": np.float64(-np.inf)})
        r.record("/x", {"a": [1.0, 2.0]})
    assert r.stats()["nonfinite"] == 1
    d = LogReader(p).read("/x")
    assert d[0] == {"a": [1.0, None], "b": [None, 2.0], "c": None}
    assert d[1] == {"a": [1.0, 2.0]}


def test_unknown_topic_unencodable_and_closed(tmp_path):
    p = tmp_path / "u.mcap"
    r = Recorder(p, {"/x": {"title": "test.X"}})
    with pytest.raises(KeyError, match="/nope"):
        r.record("/nope", {})
    with pytest.raises(ValueError, match="title"):
        r.add_topic("/bad", {"type": "object"})
    r.add_topic("/y", {"title": "test.Y"})
    r.record("/x", {"obj": object()})        # a caller's bug: counted, the writer goes on
    r.record("/y", {"ok": 1})
    r.close()
    r.close()                                # twice is fine
    assert r.record("/x", {"late": 1}) is False
    st = r.stats()
    assert st["unencodable"] == 1 and st["dropped_by_topic"] == {"/x": 1}
    assert LogReader(p).read("/y") == [{"ok": 1}] and LogReader(p).read("/x") == []
    with pytest.raises(FileExistsError):     # never overwrites a log
        Recorder(p)


def stall_on_marked_records(monkeypatch, hold_s: float = 10.0):
    """The writer stops inside any record {"stall": True} until released (or hold_s):
    (entered, release) events."""
    entered, release = threading.Event(), threading.Event()
    real_encode = rec.encode

    def slow_encode(data):
        if isinstance(data, dict) and data.get("stall"):
            entered.set()
            release.wait(hold_s)
        return real_encode(data)

    monkeypatch.setattr(rec, "encode", slow_encode)
    return entered, release


def test_full_queue_drops_counts_and_never_blocks(tmp_path, monkeypatch):
    """A stalled writer (a disk that hangs) must not stall the producer."""
    entered, release = stall_on_marked_records(monkeypatch)
    p = tmp_path / "d.mcap"
    r = Recorder(p, {"/x": {"title": "test.X"}}, queue_size=16)
    r.record("/x", {"stall": True})
    assert entered.wait(5)                   # the writer is stuck inside the first record
    t0 = time.perf_counter()
    ok = [r.record("/x", {"i": i}) for i in range(100)]
    dt = time.perf_counter() - t0
    print(f"\n100 record() calls with a stalled writer: {dt * 1e6:.0f} us")
    assert sum(ok) == 16 and ok[:16] == [True] * 16
    assert r.stats()["dropped"] == 84 and r.stats()["dropped_by_topic"] == {"/x": 84}
    release.set()
    st = r.close()
    assert st["written"] == 1 + 16 + 2       # stall + queued + enu frame + final stats
    lr = LogReader(p)
    assert [d["i"] for d in lr.read("/x")[1:]] == list(range(16))
    final = lr.read(TOPIC_RECORDER)[-1]
    assert final["dropped"] == 84 and final["dropped_by_topic"] == {"/x": 84} and final["final"]


def test_close_without_a_timeout_waits_for_the_writer(tmp_path, monkeypatch):
    """An offline log is queued at once and closed right after (tools/logrun.py): close(None)
    waits for a writer held up however long, and loses nothing; the daemon's bounded close
    reports the writer it had to leave."""
    entered, release = stall_on_marked_records(monkeypatch, hold_s=30.0)
    for timeout in (None, 0.05):
        entered.clear()
        release.clear()
        p = tmp_path / f"w{timeout}.mcap"
        r = Recorder(p, {"/x": {"title": "test.X"}})
        r.record("/x", {"stall": True})
        for i in range(50):
            r.record("/x", {"i": i})
        assert entered.wait(5)
        result = {}
        closer = threading.Thread(target=lambda: result.update(r.close(timeout=timeout)))
        closer.start()
        if timeout is None:
            closer.join(0.3)
            assert closer.is_alive()         # still waiting for the held-up writer
        else:
            closer.join(10)
            assert not closer.is_alive() and "did not finish" in result["error"]
        release.set()
        closer.join(10)
        if timeout is None:
            assert result["error"] is None and result["written"] == 1 + 50 + 2
            assert [d["i"] for d in LogReader(p).read("/x")[1:]] == list(range(50))


def test_in_directory_names(tmp_path):
    a = Recorder.in_directory(tmp_path / "logs", prefix="dry")
    b = Recorder.in_directory(tmp_path / "logs", prefix="dry")
    a.close(), b.close()
    assert a.path != b.path and a.path.parent == b.path.parent == tmp_path / "logs"
    assert a.path.name.startswith("dry-") and a.path.suffix == ".mcap"


def make_chunked_log(path, n=600):
    with Recorder(path, {"/relsvc/tick": TICK_SCHEMA}, chunk_size=2048) as r:
        for i in range(n):
            r.record("/relsvc/tick", tick(i))
    return path


def test_truncated_log_reads_a_prefix_at_every_cut(tmp_path):
    full = make_chunked_log(tmp_path / "full.mcap")
    data = full.read_bytes()
    n_all = len(LogReader(full).read("/relsvc/tick"))
    cut_path = tmp_path / "cut.mcap"
    seen = set()
    for cut in list(range(0, 400, 7)) + list(range(400, len(data), max(1, len(data) // 150))):
        cut_path.write_bytes(data[:cut])
        try:
            lr = LogReader(cut_path)
        except LogError as e:               # cut before the metadata: a clear refusal
            assert "not readable as an MCAP log" in str(e) or "not a relsvc log" in str(e), str(e)
            continue
        seqs = [t["seq"] for t in lr.read("/relsvc/tick")]
        assert seqs == list(range(len(seqs)))        # a prefix, nothing invented
        assert lr.complete is False and "log ends early" in lr.error
        seen.add(len(seqs))
    assert len(seen) > 10 and max(seen) >= n_all - 50   # many chunk boundaries, up to the last one


def test_corrupted_chunk_stops_the_read_there(tmp_path):
    full = make_chunked_log(tmp_path / "full.mcap")
    data = bytearray(full.read_bytes())
    with open(full, "rb") as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    c = chunks[len(chunks) // 2]           # damage the compressed records of a middle chunk
    mid = c.chunk_start_offset + c.chunk_length - 40
    data[mid:mid + 16] = b"\xff" * 16
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    lr = LogReader(bad)
    seqs = [t["seq"] for t in lr.read("/relsvc/tick")]
    assert 0 < len(seqs) < 600 and seqs == list(range(len(seqs)))
    assert lr.complete is False and lr.error


def test_recover_makes_a_complete_indexed_file(tmp_path):
    full = make_chunked_log(tmp_path / "full.mcap")
    data = full.read_bytes()
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(data[: int(len(data) * 0.6)])
    n_torn = len(LogReader(torn).read("/relsvc/tick"))
    out = tmp_path / "fixed.mcap"
    res = recover(torn, out)
    assert res["was_complete"] is False and res["error"]
    lr = LogReader(out)
    seqs = [t["seq"] for t in lr.read("/relsvc/tick")]
    assert lr.complete is True and seqs == list(range(n_torn)) and n_torn > 100
    assert lr.metadata == LogReader(full).metadata
    with open(out, "rb") as f:
        summ = make_reader(f).get_summary()
    assert sum(summ.statistics.channel_message_counts.values()) == res["messages"]


def write_foreign(path, meta):
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        if meta is not None:
            w.add_metadata("relsvc", meta)
        sid = w.register_schema("x", "jsonschema", b"{}")
        cid = w.register_channel("/x", "json", sid)
        w.add_message(cid, 1, b"{}", 1)
        w.finish()


def test_refuses_logs_it_cannot_read(tmp_path):
    p = tmp_path / "v99.mcap"
    write_foreign(p, {"schema_version": "99", "software_version": "9.0.0", "config": "{}"})
    with pytest.raises(LogError, match=r"schema version 99 \(relsvc 9.0.0\).*newer relsvc"):
        LogReader(p)
    p = tmp_path / "v0.mcap"
    write_foreign(p, {"schema_version": "0", "config": "{}"})
    with pytest.raises(LogError, match="no longer supported"):
        LogReader(p)
    p = tmp_path / "vx.mcap"
    write_foreign(p, {"schema_version": "one"})
    with pytest.raises(LogError, match="bad schema_version 'one'"):
        LogReader(p)
    p = tmp_path / "foreign.mcap"
    write_foreign(p, None)
    with pytest.raises(LogError, match="not a relsvc log"):
        LogReader(p)
    p = tmp_path / "garbage.mcap"
    p.write_bytes(os.urandom(5000))
    with pytest.raises(LogError, match="not readable as an MCAP log"):
        LogReader(p)
    (tmp_path / "empty.mcap").write_bytes(b"")
    with pytest.raises(LogError, match="not readable"):
        LogReader(tmp_path / "empty.mcap")
    with pytest.raises(LogError, match="cannot open"):
        LogReader(tmp_path / "missing.mcap")
    with pytest.raises(LogError, match="schema version 99"):
        recover(tmp_path / "v99.mcap", tmp_path / "r.mcap")


CHILD = textwrap.dedent("""
    import sys, time
    from relsvc.logs import Recorder, TICK_SCHEMA
    r = Recorder(sys.argv[1], {"/relsvc/tick": TICK_SCHEMA}, flush_interval_s=1.0)
    t0 = time.monotonic()
    i = 0
    while True:                       # 100 Hz on absolute deadlines, like the service
        r.record("/relsvc/tick", {"seq": i, "t_ns": time.monotonic_ns(), "state": "engaged",
                                  "tau_req": [0.1] * 6})
        print(i, flush=True)
        i += 1
        time.sleep(max(0.0, t0 + i * 0.01 - time.monotonic()))
""")


def test_sigkill_leaves_a_log_readable_up_to_its_last_second(tmp_path):
    p = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(p)], stdout=subprocess.PIPE, text=True)
    try:
        last = -1
        deadline = time.monotonic() + 20
        while last < 250 and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            last = int(line)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        proc.stdout.close()
    assert last >= 250, "the writer process did not run"
    lr = LogReader(p)
    seqs = [t["seq"] for t in lr.read("/relsvc/tick")]
    lost = last + 1 - len(seqs)
    print(f"\nSIGKILL after {last + 1} records at 100 Hz: {len(seqs)} recovered, {lost} lost "
          f"(flush every 1 s), file {p.stat().st_size} B")
    assert lr.complete is False
    assert seqs == list(range(len(seqs)))
    # at most the last flush interval (1 s = 100 records) plus scheduling slack is lost
    assert lost <= 150
    out = tmp_path / "recovered.mcap"
    assert recover(p, out)["messages"] >= len(seqs)


def test_configuration_round_trips_through_the_log(tmp_path):
    """Replay (issue 6) rebuilds the run's Config from the log's metadata."""
    from relsvc import config as C
    cfg = C.loads("[controller]\nKD = [0.1, 0.2, 0.30000000000000004, 4, 5, 6]\nvariant = 'compared'\n"
                  "[reference]\nkind = 'hold'\n[reference.hold]\nP_m = [0.5, -2, -1]\n")
    p = tmp_path / "c.mcap"
    with Recorder(p, config=cfg.to_dict()):
        pass
    lr = LogReader(p)
    assert C.from_dict(lr.config) == cfg
    s = lr.summary()
    assert s["complete"] is True and s["counts"] == {TOPIC_TF: 1, TOPIC_RECORDER: 1}
    assert s["schema_version"] == rec.SCHEMA_VERSION and s["first_ns"] <= s["last_ns"]


def test_dataclass_records_with_nonfinite_values(tmp_path):
    """The service logs the controller's input dataclasses; a NaN inside one is written as null
    (counted), not lost as unencodable."""
    from relsvc.core.samples import PoseSample
    from relsvc.logs.encode import decode_record as decode
    p = tmp_path / "dc.mcap"
    good = PoseSample(1.5, 1.6, "body", np.array([1.0, 2.0, 0.1]), np.array([1.0, 0, 0, 0]))
    bad = PoseSample(1.5, 1.6, "body", np.array([np.nan, 2.0, 3.0]), np.array([1.0, 0, 0, 0]))
    with Recorder(p, {"/x": {"title": "test.X"}}) as r:
        r.record("/x", {"pose": good})
        r.record("/x", {"pose": bad})
    assert r.stats()["nonfinite"] == 1 and r.stats()["unencodable"] == 0
    a, b = LogReader(p).read("/x")
    back = decode(a["pose"])
    assert back.t == 1.5 and back.p.tobytes() == good.p.tobytes()
    assert b["pose"]["p"] == [None, 2.0, 3.0]

"""Benchmark: a 10-minute log (60 000 ticks at 100 Hz, with truth and two /tf transforms per
tick, as a dry run writes) is read and analysed; the time is printed, not asserted (the
machine's load decides it). Run with -s to see it."""
import json
import time
from pathlib import Path

import pytest

from relsvc import analysis as A
from relsvc.io import recorder as R

GOLDEN = Path(__file__).parent / "data" / "golden.mcap"
N = 60_000


def _write_10_minutes(path: Path) -> None:
    """The golden log's real engaged ticks and truth, cycled to 10 minutes. Written with the
    mcap writer directly (the Recorder's thread takes ~20 s for this many records) in the
    Recorder's layout: the same metadata, schemas, topics, JSON and zstd chunks."""
    from mcap.writer import CompressionType, Writer
    d = A.load(GOLDEN)
    eng = [r for r in d.ticks if r["state"] == "engaged"]
    # the tick without its leading seq/t_ns/deadline_ns, so each record is one format + concat
    bodies = []
    for r in eng:
        rest = {k: v for k, v in r.items() if k not in ("seq", "t_ns", "deadline_ns")}
        bodies.append(json.dumps(rest, separators=(",", ":"))[1:].encode())
    truth = [json.dumps({k: v for k, v in t.items() if k != "t_ns"}, separators=(",", ":"))[1:].encode()
             for t in d.truth]
    tf = json.dumps(R.frame_transform(0, "world", "body", (1.0, 2.0, 3.0), (1.0, 0.0, 0.0, 0.0)))[1:].encode()
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=1 << 20, compression=CompressionType.ZSTD)
        w.start(profile="", library="benchmark")
        w.add_metadata(R.METADATA_NAME, {"schema_version": str(R.SCHEMA_VERSION), "software_version": "bench",
                                         "config": json.dumps(d.config)})
        ch = {}
        for topic, schema in ((A.TICK_TOPIC, R.TICK_SCHEMA), (A.TRUTH_TOPIC, A.TRUTH_SCHEMA),
                              (R.TOPIC_TF, R.FRAME_TRANSFORM_SCHEMA)):
            sid = w.register_schema(schema["title"], "jsonschema", json.dumps(schema).encode())
            ch[topic] = w.register_channel(topic, "json", sid)
        for k in range(N):
            t = k * 10_000_000
            w.add_message(ch[A.TICK_TOPIC], t, b'{"seq":%d,"t_ns":%d,"deadline_ns":%d,' % (k, t, t)
                          + bodies[k % len(bodies)], t)
            w.add_message(ch[A.TRUTH_TOPIC], t, b'{"t_ns":%d,' % (t + 3_000_000) + truth[k % len(truth)], t)
            w.add_message(ch[R.TOPIC_TF], t, b'{"seq":%d,' % k + tf, t)
            w.add_message(ch[R.TOPIC_TF], t, b'{"seq":%d,' % k + tf, t)
        w.finish()


@pytest.mark.benchmark
def test_ten_minute_log_is_analysed_in_a_few_seconds(tmp_path):
    p = tmp_path / "ten_minutes.mcap"
    _write_10_minutes(p)
    t0 = time.perf_counter()
    d = A.load(p)
    t1 = time.perf_counter()
    m = A.mission_metrics(d.ticks, d.truth, d.events, d.recorder)
    t2 = time.perf_counter()
    assert len(d.ticks) == N and d.complete is True
    assert m["engaged_s"] == pytest.approx(600.0)
    try:
        import orjson  # noqa: F401
        dec = "orjson"
    except ImportError:
        dec = "json (install orjson for ~4x faster reading)"
    print(f"\n10-minute log ({p.stat().st_size / 1e6:.0f} MB, {N} ticks, {4 * N} messages): "
          f"read {t1 - t0:.2f} s + metrics {t2 - t1:.2f} s = {t2 - t0:.2f} s with {dec}")

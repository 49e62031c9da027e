#!/usr/bin/env python3
"""Benchmark: `relsvc analyze` and `relsvc replay` on long logs, peak memory and time.

    tools/bench_analysis.py --minutes 10 120 [--replay] [--load] [--keep DIR]

For each length, a log is synthesised from the golden log's real engaged ticks and truth,
cycled (write_long_log: the Recorder's layout, with two /tf transforms per tick as a dry run
writes), then analysed (and replayed) in a child process each, whose peak RSS (ru_maxrss)
and wall time are printed as JSON. A replay of a cycled log diverges where the cycle wraps
(the controller state does not): it measures the streaming, not the bits. --load also times
load() and mission_metrics() on the whole log in memory (what `analyze --plots` does), each
apart, with the JSON decoder in use (orjson reads ~4x faster than the standard library's).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
GOLDEN = ROOT / "tests" / "data" / "golden.mcap"


def write_long_log(path: Path, n: int, golden: Path = GOLDEN) -> None:
    """n ticks at 100 Hz: the golden log's engaged ticks and truth, cycled. Written with the
    mcap writer directly (the Recorder's thread takes ~20 s per 60 000 ticks) in the
    Recorder's layout: the same metadata, schemas, topics, JSON and zstd chunks."""
    from mcap.writer import CompressionType, Writer

    from relsvc import analysis as A
    from relsvc.logs import topics as T
    from relsvc.logs.foxglove import FRAME_TRANSFORM_SCHEMA, TOPIC_TF, frame_transform
    d = A.load(golden)
    eng = [r for r in d.ticks if r["state"] == "engaged"]
    # the tick without its leading seq/t_ns/deadline_ns, so each record is one format + concat
    bodies = []
    for r in eng:
        rest = {k: v for k, v in r.items() if k not in ("seq", "t_ns", "deadline_ns")}
        bodies.append(json.dumps(rest, separators=(",", ":"))[1:].encode())
    truth = [json.dumps({k: v for k, v in t.items() if k != "t_ns"}, separators=(",", ":"))[1:].encode()
             for t in d.truth]
    tf = json.dumps(frame_transform(0, "world", "body", (1.0, 2.0, 3.0), (1.0, 0.0, 0.0, 0.0)))[1:].encode()
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=1 << 20, compression=CompressionType.ZSTD)
        w.start(profile="", library="benchmark")
        w.add_metadata(T.METADATA_NAME, {"schema_version": str(T.SCHEMA_VERSION), "software_version": "bench",
                                         "config": json.dumps(d.config)})
        ch = {}
        for topic, schema in ((T.TICK_TOPIC, T.TICK_SCHEMA), (T.TRUTH_TOPIC, T.TRUTH_SCHEMA),
                              (TOPIC_TF, FRAME_TRANSFORM_SCHEMA)):
            sid = w.register_schema(schema["title"], "jsonschema", json.dumps(schema).encode())
            ch[topic] = w.register_channel(topic, "json", sid)
        for k in range(n):
            t = k * 10_000_000
            w.add_message(ch[T.TICK_TOPIC], t, b'{"seq":%d,"t_ns":%d,"deadline_ns":%d,' % (k, t, t)
                          + bodies[k % len(bodies)], t)
            w.add_message(ch[T.TRUTH_TOPIC], t, b'{"t_ns":%d,' % (t + 3_000_000) + truth[k % len(truth)], t)
            w.add_message(ch[TOPIC_TF], t, b'{"seq":%d,' % k + tf, t)
            w.add_message(ch[TOPIC_TF], t, b'{"seq":%d,' % k + tf, t)
        w.finish()


_CHILD = """
import json, resource, sys, time
sys.path.insert(0, {root!r})
t0 = time.perf_counter()
if {what!r} == "analyze":
    from relsvc.analysis import analyze
    r = analyze({path!r})
    out = {{"engaged_s": r["engaged_s"], "ticks": r["loop"]["ticks"]}}
elif {what!r} == "load":
    from relsvc import analysis as A
    d = A.load({path!r})
    t1 = time.perf_counter()
    m = A.mission_metrics(d.ticks, d.truth, d.events, d.recorder)
    out = {{"engaged_s": m["engaged_s"], "ticks": len(d.ticks), "complete": d.complete,
           "read_s": round(t1 - t0, 2), "metrics_s": round(time.perf_counter() - t1, 2)}}
    try:
        import orjson  # noqa: F401
        out["decoder"] = "orjson"
    except ImportError:
        out["decoder"] = "json"
else:
    from relsvc.replay import replay
    r = replay({path!r})
    out = {{"ticks": r["ticks"]}}
out["seconds"] = round(time.perf_counter() - t0, 2)
ru = resource.getrusage(resource.RUSAGE_SELF)
# CPU time as well as wall time: on a shared machine only the CPU time is linear in the work
out["cpu_s"] = round(ru.ru_utime + ru.ru_stime, 2)
out["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
print(json.dumps(out))
"""


def measure(path: Path, what: str) -> dict:
    code = _CHILD.format(root=str(ROOT), what=what, path=str(path))
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                       env={"PYTHONPATH": str(ROOT), "RELSVC_PURE": "1", "OPENBLAS_NUM_THREADS": "1"})
    return json.loads(p.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, nargs="+", default=[10.0, 120.0])
    ap.add_argument("--replay", action="store_true", help="also replay each log")
    ap.add_argument("--load", action="store_true", help="also time load() + mission_metrics() apart")
    ap.add_argument("--keep", metavar="DIR", help="write the logs there (default: a temporary directory)")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(a.keep or tmp)
        d.mkdir(parents=True, exist_ok=True)
        for minutes in a.minutes:
            path = d / f"long-{minutes:g}min.mcap"
            t0 = time.perf_counter()
            if not path.exists():
                write_long_log(path, int(minutes * 6000))
            res = {"minutes": minutes, "log_mb": round(path.stat().st_size / 1e6, 1),
                   "written_s": round(time.perf_counter() - t0, 1), "analyze": measure(path, "analyze")}
            if a.load:
                res["load"] = measure(path, "load")
            if a.replay:
                res["replay"] = measure(path, "replay")
            print(json.dumps(res), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python3
"""Benchmark: the recorder's cost to the producer, its file size and reading speed, and how late
a 100 Hz sleeper wakes while the recorder writes.

    tools/bench_recorder.py [--ticks 6000] [--loop-ticks 150] [--json]

"write_read": `--ticks` tick records queued (record() cost per call), close (drain, summary),
bytes per tick, LogReader's read rate; every record must come back (else exit status 1).
"lateness": a 100 Hz loop on absolute deadlines (like the service's) without a recorder, then
writing a ~1 KB tick and two transforms per tick with Python's default GIL switch interval and
with 0.5 ms (what the service sets): wake-up lateness p50/p99/max [ms] and the three record()
calls' cost [us]. Figures only: the machine's load decides them, nothing here is a pass/fail.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from relsvc.logs import TICK_SCHEMA, TICK_TOPIC, LogReader, Recorder  # noqa: E402
from relsvc.logs.foxglove import FRAME_B, FRAME_W  # noqa: E402


def tick(i: int, **extra) -> dict:
    """A tick record of the shape the tests write (tests/logs/test_recorder.py)."""
    d = {"seq": i, "t_ns": 1_000_000_000 + i * 10_000_000, "state": "engaged",
         "tau_req": [0.1 * i, -0.2, 0.3, 0.0, 1e-9, -5.0],
         "tau_applied": np.array([0.1 * i, -0.2, 0.3, 0.0, 1e-9, -5.0]),
         "inputs": {"pose": {"t_ns": 123, "p": [1.0, 2.0, 3.0]}}}
    d.update(extra)
    return d


def write_read(directory: Path, n: int) -> dict:
    p = directory / "big.mcap"
    t0 = time.perf_counter()
    with Recorder(p, {TICK_TOPIC: TICK_SCHEMA}, queue_size=n + 10) as r:
        for i in range(n):
            r.record(TICK_TOPIC, tick(i, estimate={"v": list(range(12))}))
        t1 = time.perf_counter()
    t2 = time.perf_counter()
    got = len(LogReader(p).read(TICK_TOPIC))
    t3 = time.perf_counter()
    return {"ticks": n, "read_back": got, "record_us": round((t1 - t0) / n * 1e6, 1),
            "close_s": round(t2 - t1, 2), "bytes_per_tick": round(p.stat().st_size / n),
            "read_ticks_per_s": round(n / (t3 - t2))}


def _loop(recorder: Recorder | None, n: int, rng) -> dict:
    late, cost = [], []
    t0 = time.monotonic() + 0.01
    for k in range(n):
        dl = t0 + k * 0.01
        while (d := dl - time.monotonic()) > 0:
            time.sleep(d)
        late.append(time.monotonic() - dl)
        if recorder is not None:
            tk = tick(k, estimate={"x": rng.standard_normal(40).tolist()})
            a = time.perf_counter()
            recorder.record(TICK_TOPIC, tk)
            recorder.record_tf(time.time_ns(), FRAME_W, FRAME_B, [1, 2, 3], [1, 0, 0, 0])
            recorder.record_tf(time.time_ns(), FRAME_W, "object", [1, 2, 3], [1, 0, 0, 0])
            cost.append(time.perf_counter() - a)
    ms = np.array(late) * 1e3
    out = {"late_p50_ms": round(float(np.percentile(ms, 50)), 3), "late_p99_ms": round(float(np.percentile(ms, 99)), 3),
           "late_max_ms": round(float(ms.max()), 3)}
    if cost:
        us = np.array(cost) * 1e6
        out.update(record3_p50_us=round(float(np.percentile(us, 50))), record3_p99_us=round(float(np.percentile(us, 99))))
    return out


def lateness(directory: Path, n: int) -> dict:
    rng = np.random.default_rng(0)
    res = {"no recorder": _loop(None, n, rng)}
    old = sys.getswitchinterval()
    try:
        for sw in (old, 0.0005):
            sys.setswitchinterval(sw)
            with Recorder(directory / f"b{sw}.mcap", {TICK_TOPIC: TICK_SCHEMA}, flush_interval_s=0.5) as r:
                res[f"recorder, switch {sw * 1e3:.1f} ms"] = _loop(r, n, rng)
    finally:
        sys.setswitchinterval(old)
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ticks", type=int, default=6000, help="tick records written and read back")
    ap.add_argument("--loop-ticks", type=int, default=150, help="ticks of each 100 Hz loop (0 skips them)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        res = {"write_read": write_read(Path(tmp), a.ticks)}
        if a.loop_ticks > 0:
            res["lateness"] = lateness(Path(tmp), a.loop_ticks)
    if a.json:
        print(json.dumps(res))
    else:
        w = res["write_read"]
        print(f"{w['ticks']} ticks: record() {w['record_us']} us each, close {w['close_s']} s, "
              f"file {w['bytes_per_tick']} B/tick, read {w['read_ticks_per_s']} ticks/s")
        for name, f in res.get("lateness", {}).items():
            s = f"late p50 {f['late_p50_ms']:.3f} p99 {f['late_p99_ms']:.3f} max {f['late_max_ms']:.3f} ms"
            if "record3_p50_us" in f:
                s += f"; 3 record() calls p50 {f['record3_p50_us']} us p99 {f['record3_p99_us']} us"
            print(f"{name + ':':28s} {s}")
    if res["write_read"]["read_back"] != a.ticks:
        print(f"bench_recorder: {res['write_read']['read_back']} of {a.ticks} records read back",
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

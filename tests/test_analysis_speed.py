"""Benchmark: a 10-minute log (60 000 ticks at 100 Hz, with truth and two /tf transforms per
tick, as a dry run writes) is read and analysed; the time is printed, not asserted (the
machine's load decides it). Run with -s to see it."""
import time
from pathlib import Path

import pytest

from relsvc import analysis as A
from tools.bench_analysis import write_long_log

GOLDEN = Path(__file__).parent / "data" / "golden.mcap"
N = 60_000


def _write_10_minutes(path: Path) -> None:
    write_long_log(path, N, GOLDEN)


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

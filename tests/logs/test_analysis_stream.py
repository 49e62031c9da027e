"""`relsvc analyze` and `relsvc replay` stream a log: the numbers are those of the whole
decoded log (to the bit when it is read in one block, to the last digits when the sums come
from several), and the memory the analysis holds does not grow with the log's length
(measured with tracemalloc: allocations, not the machine's speed)."""
import json
import tracemalloc

import pytest

from relsvc import analysis as A
from relsvc import replay as R
from tools.bench_analysis import GOLDEN, write_long_log
from tools.logrun import recorded_run


def _whole(path):
    """The metrics of the whole decoded log (load + mission_metrics), as analyze labels them."""
    d = A.load(path)
    m = A.mission_metrics(d.ticks, d.truth, d.events, d.recorder, d.sim_stalls)
    m["log"], m["controller"], m["complete"] = str(d.path), d.controller, d.complete
    return m


@pytest.fixture(scope="module")
def offline_log(tmp_path_factory):
    from relsvc import config as config_mod
    p = tmp_path_factory.mktemp("stream") / "run.mcap"
    recorded_run(config_mod.load(None), p, duration_s=6.0)
    return p


def test_one_block_gives_the_numbers_of_the_whole_log_to_the_bit(monkeypatch, offline_log):
    monkeypatch.setattr(A, "BLOCK", 10**6)
    for p in (GOLDEN, offline_log):
        assert json.dumps(A.analyze(p)) == json.dumps(_whole(p)), p


def _close(a, b, path=""):
    """The same JSON tree, floats to 1e-12 relative (sums added in another order)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and list(a) == list(b), path
        for k in a:
            _close(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _close(x, y, f"{path}[{i}]")
    elif isinstance(a, float) and isinstance(b, float):
        assert a == pytest.approx(b, rel=1e-12, abs=1e-300, nan_ok=True), path
    else:
        assert a == b, path


@pytest.mark.parametrize("block", [1, 37, 256])
def test_blocks_give_the_numbers_of_the_whole_log(monkeypatch, offline_log, block):
    whole = {p: _whole(p) for p in (GOLDEN, offline_log)}
    monkeypatch.setattr(A, "BLOCK", block)
    for p, m in whole.items():
        _close(A.analyze(p), m, str(p))


def test_replay_streams_bit_for_bit(monkeypatch, offline_log):
    monkeypatch.setattr(A, "BLOCK", 50)
    res = R.replay(offline_log)
    assert res["max_abs_diff"] == 0.0 and res["ticks"] == len(A.load(offline_log).ticks) > 100


def _peak(path) -> int:
    tracemalloc.start()
    try:
        A.analyze(path)
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_memory_does_not_grow_with_the_log(tmp_path, monkeypatch):
    """The columns go to the spill's files (small limits here, so that both logs spill), the
    truth is a window: 4x the ticks, the same peak but for the chunks in flight."""
    from relsvc import spill
    monkeypatch.setattr(spill, "SPILL_ROWS", 256)
    monkeypatch.setattr(spill, "CHUNK", 256)
    short, long = tmp_path / "short.mcap", tmp_path / "long.mcap"
    n1, n2 = 4000, 16000
    write_long_log(short, n1)
    write_long_log(long, n2)
    per_tick = (_peak(long) - _peak(short)) / (n2 - n1)
    # measured 39 bytes per tick (a decoded chunk's records differ); with the columns held in
    # memory it was ~500 (truth, timing, tracking errors, estimator figures), a decoded tick
    # record alone is ~10 kB of Python objects
    assert per_tick < 100, f"{per_tick:.0f} bytes per tick"


def test_a_cycled_long_log_is_read_whole(tmp_path):
    """tools/bench_analysis.py's synthetic log (the golden run's engaged ticks, cycled) reads
    back as what it was written: every tick, a complete file, n / 100 Hz engaged."""
    p = tmp_path / "cycled.mcap"
    n = 3000
    write_long_log(p, n, GOLDEN)
    d = A.load(p)
    assert len(d.ticks) == n and d.complete is True
    assert [r["seq"] for r in d.ticks] == list(range(n))
    m = A.mission_metrics(d.ticks, d.truth, d.events, d.recorder)
    assert m["engaged_s"] == pytest.approx(n / 100.0)

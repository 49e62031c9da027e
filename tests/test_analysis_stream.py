"""`relsvc analyze` and `relsvc replay` stream a log (issue 19, item 6): the numbers do not
depend on how many ticks are decoded at a time, they are those of the whole decoded log, and
the memory the analysis holds grows by its few numeric columns per tick, not by the decoded
records (measured with tracemalloc: allocations, not the machine's speed)."""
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


@pytest.mark.parametrize("block", [1, 37, 4096])
def test_blocks_give_the_numbers_of_the_whole_log(monkeypatch, offline_log, block):
    monkeypatch.setattr(A, "BLOCK", block)
    for p in (GOLDEN, offline_log):
        assert json.dumps(A.analyze(p)) == json.dumps(_whole(p)), p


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


def test_memory_grows_by_columns_not_records(tmp_path):
    short, long = tmp_path / "short.mcap", tmp_path / "long.mcap"
    n1, n2 = 4000, 16000
    write_long_log(short, n1)
    write_long_log(long, n2)
    per_tick = (_peak(long) - _peak(short)) / (n2 - n1)
    # the columns: ~0.5 kB per tick (its truth, timing, tracking errors, estimator figures);
    # a decoded tick record alone is ~10 kB of Python objects
    assert per_tick < 1500, f"{per_tick:.0f} bytes per tick"

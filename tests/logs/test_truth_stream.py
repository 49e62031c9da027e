"""The truth streamed along the ticks (relsvc.truth.TruthStream) answers what the whole truth
in memory answers (TruthTable: truth_at over every sample), to the bit: ticks in order, ticks
that go back further than its window, truth stamps that repeat or go back, and the lag of the
simulator's steps over the engaged span."""
import numpy as np
import pytest

from relsvc.truth import TruthStream, TruthTable, truth_arrays
from tests.logs.test_analysis import write_log


def _truth(n, rng, shuffle=False):
    t = np.cumsum(rng.integers(9_000_000, 11_000_000, size=n))
    t[50:53] = t[50]                            # a stamp written three times
    rows = []
    for k, tn in enumerate(t.tolist()):
        q = rng.normal(size=4)
        rows.append({"t_ns": tn, "lag_us": float(rng.exponential(100.0)) if k % 7 else None,
                     "p_WB": rng.normal(size=3).tolist(), "q_WB": (q / np.linalg.norm(q)).tolist(),
                     "p_WC": rng.normal(size=3).tolist(), "q_WC": [1.0, 0.0, 0.0, 0.0]})
    rows.insert(10, {"t_ns": 5, "what": "not a truth sample"})
    if shuffle:
        rows[200], rows[400] = rows[400], rows[200]
    return rows


@pytest.fixture
def small_window(monkeypatch):
    monkeypatch.setattr(TruthStream, "BATCH", 64)
    monkeypatch.setattr(TruthStream, "KEEP_S", 1.0)


def _same(a, b):
    assert list(a) == list(b)
    for k in a:
        assert np.array_equal(a[k], b[k], equal_nan=True), k


@pytest.mark.parametrize("shuffle", [False, True])
def test_the_stream_answers_what_the_whole_truth_answers(tmp_path, small_window, shuffle):
    rng = np.random.default_rng(11)
    rows = _truth(3000, rng, shuffle)
    path = write_log(tmp_path / "t.mcap", [], truth=rows)
    whole = TruthTable(truth_arrays(rows))
    s = TruthStream.open(path)
    t_all = whole.tr["t"]
    # blocks of tick times in order (between, on and beyond the samples), then one that goes
    # back 20 s (the window keeps 1 s: read again from the start), then on to past the end
    blocks = [np.linspace(t_all[0] - 0.5, t_all[0] + 2.0, 250)]
    blocks += [t_all[0] + 2.0 + np.sort(rng.uniform(0, 2.5, 256)) + 2.5 * i for i in range(6)]
    blocks += [blocks[-1] - 20.0, t_all[600:900],                # exactly on samples
               np.linspace(t_all[-1] - 1.0, t_all[-1] + 1.0, 100), np.array([np.nan, t_all[-1]])]
    for b in blocks:
        _same(s.at(b), whole.at(b))
    assert (s.table is not None) == shuffle      # stamps that go back: read whole, sorted
    t0, t1 = t_all[100], t_all[2500]
    def finite(src):
        x = np.concatenate(list(src()))
        return np.sort(x[np.isfinite(x)])
    assert np.array_equal(finite(s.lags(t0, t1)), finite(whole.lags(t0, t1))) and len(finite(whole.lags(t0, t1))) > 2000
    s.close()


def test_stamps_that_go_back_after_the_last_tick_still_give_the_whole_lags(tmp_path, small_window):
    rng = np.random.default_rng(13)
    rows = _truth(1000, rng)
    rows[900], rows[950] = rows[950], rows[900]         # beyond every tick asked about
    path = write_log(tmp_path / "late.mcap", [], truth=rows)
    whole = TruthTable(truth_arrays(rows))
    s = TruthStream.open(path)
    t = whole.tr["t"]
    _same(s.at(t[:300]), whole.at(t[:300]))
    assert s.table is None
    lag = np.concatenate(list(s.lags(t[0], t[-1])()))
    want = next(iter(whole.lags(t[0], t[-1])()))
    assert np.array_equal(np.sort(lag[np.isfinite(lag)]), np.sort(want[np.isfinite(want)]))
    s.close()


def test_a_log_without_a_truth_sample_has_no_stream(tmp_path):
    path = write_log(tmp_path / "n.mcap", [], truth=[{"t_ns": 1, "p_WB": [0, 0, 0]}])
    assert TruthStream.open(path) is None


def test_the_window_stays_small_however_long_the_truth(tmp_path, small_window):
    rng = np.random.default_rng(5)
    rows = _truth(4000, rng)
    path = write_log(tmp_path / "w.mcap", [], truth=rows)
    s = TruthStream.open(path)
    t = truth_arrays(rows)["t"]
    sizes = []
    for i in range(0, 3900, 100):
        s.at(t[i:i + 100])
        sizes.append(len(s.win["t"]))
    # 1 s kept behind the block, a batch read ahead: ~100 + 100 + 64 samples, never the 4000
    assert max(sizes) < 400, sizes
    s.close()

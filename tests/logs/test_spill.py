"""relsvc.spill: columns on disk read back in order, and order statistics from chunks that
are numpy's to the bit (np.percentile's "linear" method, np.median), with the narrowing
forced through many passes by small limits."""
import numpy as np
import pytest

from relsvc import spill as S


@pytest.fixture
def small(monkeypatch):
    """Few values sorted at once and few bins: every rank takes several narrowing passes."""
    monkeypatch.setattr(S, "SELECT_ROWS", 40)
    monkeypatch.setattr(S, "BINS", 8)


def _columns(rng):
    n = 2500
    x = rng.normal(size=n)
    x[rng.random(n) < 0.1] = np.nan
    x[:3] = [np.inf, -np.inf, np.nan]
    heavy = np.exp(rng.normal(size=n) * 30)             # 1e-39 .. 1e39: histograms of one bin
    ties = rng.integers(0, 4, size=n).astype(float)     # four values, many of each
    same = np.full(n, -7.25)
    tiny = 1.0 + rng.integers(0, 3, size=n) * np.finfo(float).eps    # three adjacent floats
    ints = np.cumsum(rng.integers(9_990_000, 10_010_000, size=n))   # deadlines [ns]
    return {"normal": x, "heavy": heavy, "ties": ties, "same": same, "tiny": tiny,
            "ns_diffs": np.diff(ints), "one": np.array([3.5]), "extremes": np.array([-1e308, 1e308, 0.0])}


@pytest.mark.parametrize("pieces", [1, 7, 300])
def test_percentile_and_median_are_numpys_to_the_bit(small, pieces):
    rng = np.random.default_rng(7)
    for name, x in _columns(rng).items():
        chunks = np.array_split(x, min(pieces, len(x)))
        src = lambda: iter(chunks)              # noqa: E731
        f = x[np.isfinite(x)].astype(float)
        for q in (0, 0.1, 1, 25, 37.3, 50, 75, 99, 99.9, 100):
            with np.errstate(invalid="ignore", over="ignore"):
                want = float(np.percentile(f, q))
            got = S.percentile(src, q)
            assert (got == want) or (np.isnan(got) and np.isnan(want)), (name, q, got, want)
        assert S.median(src) == float(np.median(f)), name
        assert S.maximum(src) == float(f.max()), name


def test_no_finite_value_gives_none():
    src = lambda: iter([np.array([np.nan, np.inf]), np.zeros(0)])     # noqa: E731
    assert S.percentile(src, 50) is None and S.median(src) is None and S.maximum(src) is None


def test_columns_go_to_disk_come_back_in_order_and_are_deleted(tmp_path):
    rng = np.random.default_rng(3)
    sp = S.Spill(spill_rows=100)
    a = [rng.normal(size=(int(rng.integers(0, 90)), 3)) for _ in range(40)]
    b = [np.arange(len(x), dtype=np.int64) for x in a]
    for x, y in zip(a, b):
        sp.add(vec=x, idx=y)
    assert sp._dir is not None and sp.rows("vec") == sum(len(x) for x in a) > 1000
    back = np.concatenate(list(sp.chunks("vec", size=64)))
    assert np.array_equal(back, np.concatenate(a)) and back.shape[1] == 3
    n = 0
    for v, i in sp.aligned(("vec", "idx"), size=50):
        assert len(v) == len(i) <= 50
        assert np.array_equal(v, np.concatenate(a)[n:n + len(v)])
        n += len(v)
    assert n == sp.rows("idx")
    d = sp._dir
    sp.close()
    assert not d.exists()


def test_a_short_column_never_touches_the_disk():
    sp = S.Spill()
    sp.add(x=np.arange(10.0))
    assert sp._dir is None and S.median(sp.source("x")) == 4.5
    sp.close()

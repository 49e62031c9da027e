"""Numeric columns of any length with bounded memory, and exact order statistics over them.

`Spill` keeps named columns (one row per tick, or per sample) in memory up to SPILL_ROWS
rows, then appends them to files in a temporary directory; `chunks` reads them back CHUNK
rows at a time. `percentile` and `median` give numpy's numbers (np.percentile's default
"linear" method and np.median, to the bit) from chunks alone: a rank is found by narrowing a
value range with histograms, one pass each, until few enough values are left in it to sort.
So the analysis of a two-hour log (720 000 ticks, ~25 columns: ~140 MB in memory) needs the
memory of one chunk per column, whatever the log's length; the files are deleted on close().
"""
from __future__ import annotations

import math
import shutil
import tempfile
import weakref
from pathlib import Path
from typing import Callable, Iterable, Iterator

import numpy as np

SPILL_ROWS = 1 << 16        # rows of a column held in memory before they go to its file
CHUNK = 1 << 16             # rows read back at a time
SELECT_ROWS = 1 << 15       # values few enough to sort in memory when a rank is narrowed down
BINS = 1024                 # histogram bins per narrowing pass


class Spill:
    """Named numeric columns, appended block by block (add) and read back in order (chunks)."""

    def __init__(self, spill_rows: int | None = None):
        self.spill_rows = SPILL_ROWS if spill_rows is None else spill_rows
        self._mem: dict[str, list] = {}         # blocks not yet written
        self._mem_rows: dict[str, int] = {}
        self._file_rows: dict[str, int] = {}
        self._kind: dict[str, tuple] = {}       # dtype, shape of a row
        self._dir: Path | None = None
        self._cleanup = None

    def add(self, **cols) -> None:
        for name, v in cols.items():
            v = np.asarray(v)
            kind = self._kind.setdefault(name, (v.dtype, v.shape[1:]))
            if (v.dtype, v.shape[1:]) != kind:
                v = v.astype(kind[0]).reshape((-1,) + kind[1])
            if not len(v):
                continue
            self._mem.setdefault(name, []).append(v)
            self._mem_rows[name] = self._mem_rows.get(name, 0) + len(v)
            if self._mem_rows[name] >= self.spill_rows:
                self._write(name)

    def rows(self, name: str) -> int:
        return self._mem_rows.get(name, 0) + self._file_rows.get(name, 0)

    def _path(self, name: str) -> Path:
        if self._dir is None:
            self._dir = Path(tempfile.mkdtemp(prefix="relsvc-analysis-"))
            self._cleanup = weakref.finalize(self, shutil.rmtree, str(self._dir), True)
        return self._dir / f"{name}.bin"

    def _write(self, name: str) -> None:
        with open(self._path(name), "ab") as f:
            for b in self._mem.pop(name, ()):
                np.ascontiguousarray(b).tofile(f)
        self._file_rows[name] = self._file_rows.get(name, 0) + self._mem_rows.pop(name, 0)

    def chunks(self, name: str, size: int | None = None) -> Iterator[np.ndarray]:
        """The column in order, at most `size` rows at a time (the last rows may come in the
        blocks they were added in)."""
        size = CHUNK if size is None else size
        dtype, shape = self._kind.get(name, (np.dtype(float), ()))
        per_row = int(np.prod(shape, dtype=np.int64))
        n = self._file_rows.get(name, 0)
        if n:
            with open(self._path(name), "rb") as f:
                for start in range(0, n, size):
                    m = min(size, n - start)
                    yield np.fromfile(f, dtype, count=m * per_row).reshape((m,) + shape)
        yield from self._mem.get(name, ())

    def aligned(self, names: tuple, size: int | None = None) -> Iterator[tuple]:
        """Chunks of several columns of the same length, row for row."""
        its = [_rechunk(self.chunks(n, size), size or CHUNK) for n in names]
        yield from zip(*its)

    def source(self, name: str, fn: Callable | None = None) -> Callable[[], Iterable[np.ndarray]]:
        """A re-iterable source of the column's chunks (through fn), for percentile and median."""
        return lambda: (c if fn is None else fn(c) for c in self.chunks(name))

    def close(self) -> None:
        self._mem.clear()
        self._mem_rows.clear()
        self._file_rows.clear()
        if self._cleanup is not None:
            self._cleanup()


def _rechunk(chunks: Iterator[np.ndarray], size: int) -> Iterator[np.ndarray]:
    """The same rows in chunks of exactly `size` (the last one shorter), so that columns
    written in different blocks come out aligned."""
    buf: list = []
    have = 0
    for c in chunks:
        buf.append(c)
        have += len(c)
        while have >= size:
            a = np.concatenate(buf) if len(buf) > 1 else buf[0]
            yield a[:size]
            rest = a[size:]
            buf, have = ([rest], len(rest)) if len(rest) else ([], 0)
    if have:
        yield np.concatenate(buf) if len(buf) > 1 else buf[0]


# -- order statistics -----------------------------------------------------------------------------

Source = Callable[[], Iterable[np.ndarray]]


def _finite(c: np.ndarray) -> np.ndarray:
    c = np.asarray(c, float).ravel()
    return c[np.isfinite(c)]


def _count_range(src: Source) -> tuple[int, float, float]:
    n, lo, hi = 0, math.inf, -math.inf
    for c in src():
        c = _finite(c)
        if c.size:
            n += c.size
            lo, hi = min(lo, float(c.min())), max(hi, float(c.max()))
    return n, lo, hi


def _select(src: Source, k: int, n: int, lo: float, hi: float) -> float:
    """The k-th smallest (0-based) of the n finite values, all of which lie in [lo, hi]."""
    below = 0                       # values < lo
    top = float(np.nextafter(hi, math.inf))
    inside = n
    while True:                     # the wanted value lies in [lo, top), with `inside` values
        if float(np.nextafter(lo, math.inf)) >= top:        # one representable value left
            return lo
        if inside <= SELECT_ROWS:
            vals = np.concatenate([v for v in (_in(c, lo, top) for c in src()) if v.size])
            return float(np.partition(vals, k - below)[k - below])
        edges = np.linspace(lo, top, BINS + 1)
        counts = np.zeros(BINS, np.int64)
        for c in src():
            c = _in(c, lo, top)
            if c.size:
                counts += np.bincount(np.searchsorted(edges, c, side="right") - 1, minlength=BINS)[:BINS]
        cum = np.cumsum(counts)
        b = int(np.searchsorted(cum, k - below, side="right"))
        new_lo, new_top = float(edges[b]), float(edges[b + 1])
        if (new_lo, new_top) == (lo, top):
            # a range no histogram can split: a few distinct values, counted one by one
            return _select_distinct(src, k - below, lo, top)
        below += int(cum[b - 1]) if b else 0
        inside = int(counts[b])
        lo, top = new_lo, new_top


def _in(c, lo, top):
    c = _finite(c)
    return c[(c >= lo) & (c < top)]


def _select_distinct(src: Source, k: int, lo: float, top: float) -> float:
    counts: dict[float, int] = {}
    for c in src():
        u, n = np.unique(_in(c, lo, top), return_counts=True)
        for x, m in zip(u.tolist(), n.tolist()):
            counts[x] = counts.get(x, 0) + m
    seen = 0
    for x in sorted(counts):
        seen += counts[x]
        if seen > k:
            return x
    raise AssertionError("rank beyond the values counted")


def percentile(src: Source, q: float) -> float | None:
    """np.percentile(finite values, q) (method "linear"), to the bit; None without a finite value."""
    n, lo, hi = _count_range(src)
    if not n:
        return None
    v = (n - 1) * np.true_divide(q, 100)
    if v >= n - 1:
        return hi
    if v < 0:
        return lo
    prev = math.floor(v)
    a = _select(src, prev, n, lo, hi)
    b = _select(src, prev + 1, n, lo, hi)
    g = v - prev
    d = np.float64(b) - np.float64(a)
    r = np.float64(a) + d * g
    if g >= 0.5:                    # numpy's _lerp: exact at both ends
        r = np.float64(b) - d * (1 - g)
    return float(r)


def median(src: Source) -> float | None:
    """np.median(finite values), to the bit (the mean of the two middle ones for an even count)."""
    n, lo, hi = _count_range(src)
    if not n:
        return None
    if n % 2:
        return _select(src, n // 2, n, lo, hi)
    return (_select(src, n // 2 - 1, n, lo, hi) + _select(src, n // 2, n, lo, hi)) / 2


def maximum(src: Source) -> float | None:
    """The largest finite value, None without one."""
    n, _, hi = _count_range(src)
    return hi if n else None

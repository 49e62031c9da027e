"""The simulator's truth (`/sim/truth`: the true vehicle and object poses, 100 Hz or more)
for measuring errors against: as float columns (TruthColumns), interpolated at tick times
(truth_at), and served to the analysis either whole from memory (TruthTable: a log already
decoded, the plots) or streamed along the ticks (TruthStream: `relsvc analyze`, whose memory
must not grow with the log).
"""
from __future__ import annotations

import math
from array import array
from pathlib import Path

import numpy as np

from relsvc.logs.reader import TopicReader
from relsvc.logs.topics import TRUTH_TOPIC
from relsvc.rotations import mT_m, mT_v, quats_to_R
from relsvc.spill import Spill, Source

_TRUTH_KEYS = ("t_ns", "p_WB", "q_WB", "p_WC", "q_WC")


class TruthColumns:
    """The truth records, kept as float columns as they are read (a 2-hour log holds 720 000
    of them: as decoded dicts that was gigabytes). arrays() sorts them by time."""

    def __init__(self):
        self.t_ns = array("q")          # a list instead once a stamp is not an int64
        self.lag = array("d")
        self.cols = {k: array("d") for k in ("p_WB", "q_WB", "p_WC", "q_WC")}

    def add(self, r) -> None:
        if not (isinstance(r, dict) and all(k in r for k in _TRUTH_KEYS)):
            return
        lag = r.get("lag_us")
        lag = math.nan if lag is None else float(lag)
        rows = []
        for k in ("p_WB", "q_WB", "p_WC", "q_WC"):
            v = r[k]
            if not isinstance(v, list) or len(v) != (4 if k[0] == "q" else 3):
                raise ValueError(f"a truth record's {k} has the wrong shape: {str(v)[:60]}")
            try:
                rows.append(array("d", v))
            except TypeError:       # None (a non-finite value in the log) or junk: NaN, as numpy reads it
                rows.append(array("d", [float(x) if isinstance(x, (int, float)) else math.nan for x in v]))
        try:
            self.t_ns.append(r["t_ns"])
        except (TypeError, OverflowError):
            self.t_ns = list(self.t_ns)
            self.t_ns.append(r["t_ns"])
        for k, vals in zip(("p_WB", "q_WB", "p_WC", "q_WC"), rows):
            self.cols[k].extend(vals)
        self.lag.append(lag)

    def arrays(self) -> dict | None:
        """Sorted by time: t [s], lag_us, p_WB, q_WB, p_WC, q_WC (the attitudes stay quaternions:
        truth_at makes the matrices it needs)."""
        if not self.t_ns:
            return None
        if isinstance(self.t_ns, list):
            order = np.array(sorted(range(len(self.t_ns)), key=self.t_ns.__getitem__), np.intp)
        else:           # the same order: a stable sort by the stamp
            ts = np.frombuffer(self.t_ns, np.int64)
            # written in time order, as a simulator does: no sort, no copies
            order = None if np.all(ts[1:] >= ts[:-1]) else np.argsort(ts, kind="stable")

        def arranged(a):
            return a if order is None else a[order]
        t = arranged(np.array(self.t_ns, float)) * 1e-9
        out = {"t": t, "lag_us": arranged(np.frombuffer(self.lag, float))}
        for k, col in self.cols.items():
            out[k] = arranged(np.frombuffer(col, float).reshape(-1, 4 if k[0] == "q" else 3))
        return out


def truth_arrays(truth: list) -> dict | None:
    tc = TruthColumns()
    for r in truth:
        tc.add(r)
    return tc.arrays()


def truth_at(tr: dict, t: np.ndarray) -> dict:
    """The true vehicle and object at the times t [s]: positions interpolated linearly (held
    outside the truth's span), attitudes from the nearest sample (100 Hz: at most 5 ms away).
    Returns p_WB, R_WB, p_WC, R_WC and the relative P, R_CB."""
    ts = tr["t"]
    t = np.asarray(t, float)
    if len(ts) == 1:
        i = np.zeros(len(t), int)
        a = np.zeros(len(t))
        i0 = i
    else:
        i = np.clip(np.searchsorted(ts, t), 1, len(ts) - 1)
        i0 = i - 1
        span = ts[i] - ts[i0]
        with np.errstate(invalid="ignore", divide="ignore"):
            a = np.where(span == 0.0, 0.0, np.clip((t - ts[i0]) / np.where(span == 0.0, 1.0, span), 0.0, 1.0))
    j = np.where(a >= 0.5, i, i0)
    aa = a[:, None]
    p_WB = tr["p_WB"][i0] + aa * (tr["p_WB"][i] - tr["p_WB"][i0])
    p_WC = tr["p_WC"][i0] + aa * (tr["p_WC"][i] - tr["p_WC"][i0])
    R_WB, R_WC = quats_to_R(tr["q_WB"][j]), quats_to_R(tr["q_WC"][j])
    return {"p_WB": p_WB, "R_WB": R_WB, "p_WC": p_WC, "R_WC": R_WC,
            "P": mT_v(R_WC, p_WB - p_WC), "R_CB": mT_m(R_WC, R_WB)}


class TruthTable:
    """A whole truth in memory (truth_arrays), as the analysis asks for it."""

    def __init__(self, arrays: dict):
        self.tr = arrays

    def at(self, t: np.ndarray) -> dict:
        return truth_at(self.tr, t)

    def lags(self, t0: float, t1: float) -> Source | None:
        """The simulator's step lateness [us] of the samples in [t0, t1] (None: not recorded)."""
        tr = self.tr
        if not np.isfinite(tr["lag_us"]).any():
            return None
        lag = tr["lag_us"][(tr["t"] >= t0) & (tr["t"] <= t1)]
        return lambda: (lag,)

    def done(self) -> None:
        """Every tick has been placed: the positions and attitudes go (2 hours: ~90 MB) before
        the sums and percentiles make their temporaries."""
        for k in ("p_WB", "q_WB", "p_WC", "q_WC"):
            self.tr.pop(k, None)

    def close(self) -> None:
        pass


class TruthStream:
    """The truth of a log read in step with its ticks: at(t) for the ticks of one block reads
    the truth records up to the first at or after the block's last tick and keeps a window
    of the last KEEP_S seconds, so memory does not grow with the log; the answers are
    truth_at's over the whole truth, to the bit (the neighbours of a time are all it uses).
    Ticks that go back in time by more than the window start the truth over from the file's
    beginning; a truth whose stamps go back (not a simulator's) is read whole and sorted
    (TruthTable), as before streaming."""

    KEEP_S = 30.0
    BATCH = 4096        # records read at a time

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.spill = Spill()                # the lag of every sample, once: truth_t, truth_lag
        self.table: TruthTable | None = None
        self.spilled = 0                    # samples whose lag went to the spill
        self._restart()

    def _restart(self) -> None:
        self._records = (d for _, d in TopicReader((TRUTH_TOPIC,)).records(self.path))
        self.win: dict | None = None
        self.last_ns: int | None = None     # the newest stamp read
        self.read = 0                       # samples read since the restart
        self.dropped = False                # samples left behind the window
        self.exhausted = False

    @classmethod
    def open(cls, path: str | Path) -> "TruthStream | None":
        """A stream over the truth of the log at path, None if it has no valid truth sample."""
        s = cls(path)
        s._more()
        if s.win is None and s.table is None:
            s.close()
            return None
        return s

    def _more(self) -> bool:
        """Read the next batch into the window; False once the records are all read."""
        batch = TruthColumns()
        while not batch.t_ns and not self.exhausted:       # records without the fields are skipped
            n = 0
            for d in self._records:
                batch.add(d)
                n += 1
                if n >= self.BATCH:
                    break
            else:
                self.exhausted = True
        if not batch.t_ns:
            return False
        stamps = batch.t_ns
        in_order = (isinstance(stamps, array) and
                    (self.last_ns is None or stamps[0] >= self.last_ns) and
                    bool(np.all(np.diff(np.frombuffer(stamps, np.int64)) >= 0)))
        if not in_order:
            self._read_whole()
            return False
        a = batch.arrays()
        self.last_ns = stamps[-1]
        if self.read + len(a["t"]) > self.spilled:
            new = slice(max(self.spilled - self.read, 0), None)
            self.spill.add(truth_t=a["t"][new], truth_lag=a["lag_us"][new])
            self.spilled = self.read + len(a["t"])
        self.read += len(a["t"])
        if self.win is None:
            self.win = a
        else:
            self.win = {k: np.concatenate((self.win[k], v)) for k, v in a.items()}
        return True

    def _read_whole(self) -> None:
        tc = TruthColumns()
        for _, d in TopicReader((TRUTH_TOPIC,)).records(self.path):
            tc.add(d)
        arrays = tc.arrays()
        self.table = TruthTable(arrays) if arrays is not None else None
        self.win, self.exhausted = None, True

    def at(self, t: np.ndarray) -> dict:
        t = np.asarray(t, float)
        if self.table is not None:
            return self.table.at(t)
        fin = t[np.isfinite(t)]
        if fin.size:
            lo, hi = float(fin.min()), float(fin.max())
            if self.dropped and self.win["t"][0] >= lo:
                self._restart()             # the window has moved past these ticks
                self._more()
            while self.table is None and self.win["t"][-1] < hi and self._more():
                pass
            if self.table is not None:
                return self.table.at(t)
            self._trim(lo - self.KEEP_S)
        return truth_at(self.win, t)

    def _trim(self, before: float) -> None:
        """Drop the samples before `before`, keeping the last two before it (truth_at's left
        neighbour of any later time, and one more)."""
        i = int(np.searchsorted(self.win["t"], before, side="left")) - 2
        if i > 0:
            self.win = {k: v[i:] for k, v in self.win.items()}
            self.dropped = True

    def lags(self, t0: float, t1: float) -> Source | None:
        if self.table is not None:
            return self.table.lags(t0, t1)
        while self._more():                 # every sample's lag is in the spill
            self._trim(math.inf)
        if self.table is not None:          # stamps that went back after the last tick
            return self.table.lags(t0, t1)
        sp = self.spill

        def chunks():
            for t, lag in sp.aligned(("truth_t", "truth_lag")):
                yield lag[(t >= t0) & (t <= t1)]
        if not any(np.isfinite(c).any() for c in sp.chunks("truth_lag")):
            return None
        return chunks

    def done(self) -> None:
        self.win = None
        if self.table is not None:
            self.table.done()

    def close(self) -> None:
        self.spill.close()

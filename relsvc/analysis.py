"""Mission metrics from a relsvc MCAP log: the paper's Table 1 record plus what an operator
needs (saturation per axis, failsafe episodes with causes and durations, loop jitter and
missed deadlines, latency, object-pose age, estimator health and innovation).

Errors are measured against the truth when there is one (`/sim/truth`: in the log itself for
offline runs, in the sibling <stem>.truth.mcap that a dry run's simulator records, see
truth_log_path), else against the controller's own estimate (then `"error_source":
"estimate"`). Only ticks in the engaged state with a controller output count for the tracking
metrics. The dry run prints exactly what `mission_metrics` computes from its log, so
`relsvc analyze` on that log reproduces the dry run's numbers.

Speed: a 10-minute log is 60 000 ticks, so nothing here runs numpy per tick. The records are
turned into arrays once (list comprehensions over the decoded dicts) and every formula works
on whole columns: the rotations, the truth interpolation and the Euler angles are the same
formulas as relsvc.core (quat_to_R, R_to_euler, rotation_angle), written for stacks of
matrices.
"""
from __future__ import annotations

import math
from array import array
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from relsvc.logs.reader import LogReader, TopicReader, read_topics, without_gc
from relsvc.logs.topics import (SIM_STALL_TOPIC, STALL_REPORT_KEY, TICK_TOPIC, TOPIC_EVENT, TOPIC_RECORDER,
                                TRUTH_TOPIC, truth_log_path)
from relsvc.rotations import angle_of, euler_of, mT_m, mT_v, quats_to_R  # noqa: F401 (the plots' and identify's)
from relsvc.spill import Spill, maximum, median, percentile
from relsvc.truth import TruthStream, TruthTable, truth_arrays

AXES = ("X", "Y", "Z", "K", "M", "N")

PAUSE_SLACK_S = 3e-3        # a simulator's stall may begin (or end) this much off its report (_misses_in_pauses)
PAUSE_WAKEUPS = 8           # the loop thread's wake-ups in the tick record around a pause, at most
SATURATION_WARN = 0.2       # a larger share of engaged ticks saturated on an axis is flagged


# -- reading ------------------------------------------------------------------------------------

@dataclass
class LogData:
    """What the analysis and the plots need from one log, read in one pass."""
    path: Path
    ticks: list
    truth: list
    events: list
    recorder: list
    config: dict
    metadata: dict
    schema_version: int
    complete: bool | None
    error: str | None           # where a torn log stopped
    label: str = ""
    # the simulator's late wake-ups (dry runs), None where no simulator reported them
    sim_stalls: list | None = field(default=None)

    @property
    def controller(self) -> str:
        return str(self.config.get("controller", {}).get("variant", "?"))


def _is_tick(r) -> bool:
    """A tick record has these fields; one without them is damage, not data."""
    return isinstance(r, dict) and "t_ns" in r and "state" in r and "deadline_ns" in r


def _stall_records(records: list) -> list:
    """The simulator's stall records that have what the analysis reads of them."""
    return [r for r in records if isinstance(r, dict) and
            isinstance(r.get("t_ns"), int) and isinstance(r.get("late_us"), (int, float))]


def load(path: str | Path) -> LogData:
    """Read a log (raises relsvc.logs.reader.LogError with a clear message if it cannot), with
    the truth from its own /sim/truth topic or else from the sibling truth_log_path(path)."""
    reader = LogReader(path)        # refuses what it cannot read: not MCAP, not relsvc, too new
    want = (TICK_TOPIC, TRUTH_TOPIC, TOPIC_EVENT, TOPIC_RECORDER)
    out, complete, error = read_topics(Path(path), want)
    sibling = truth_log_path(path)
    stalls = None
    if not out[TRUTH_TOPIC] and sibling.exists() and sibling != Path(path):
        sim_meta = LogReader(sibling).metadata
        got = read_topics(sibling, (TRUTH_TOPIC, SIM_STALL_TOPIC))[0]
        out[TRUTH_TOPIC] = got[TRUTH_TOPIC]
        if STALL_REPORT_KEY in sim_meta:
            stalls = _stall_records(got[SIM_STALL_TOPIC])
    out = {k: [r for r in v if isinstance(r, dict)] for k, v in out.items()}
    # a record without the fields every tick has is damage, not data
    ticks = [r for r in out[TICK_TOPIC] if _is_tick(r)]
    return LogData(Path(path), ticks, out[TRUTH_TOPIC], out[TOPIC_EVENT], out[TOPIC_RECORDER],
                   reader.config, reader.metadata, reader.schema_version, complete, error,
                   label=Path(path).stem, sim_stalls=stalls)


# -- columns ------------------------------------------------------------------------------------

def column(rows, get, n: int) -> np.ndarray:
    """A float array (len(rows), n) of get(row), a list of n numbers or a 3x3 nested list
    (n = 9); None (a non-finite value in the log, or a missing field) -> NaN. Flattened with
    itertools and np.fromiter: several times faster than np.array on nested lists."""
    from itertools import chain
    vals = [get(r) for r in rows]
    flat = chain.from_iterable(chain.from_iterable(vals)) if n == 9 else chain.from_iterable(vals)
    try:
        return np.fromiter(flat, float, count=len(rows) * n).reshape(len(rows), n)
    except (TypeError, ValueError):
        return np.array([_row(v, n) for v in vals], float).reshape(len(rows), n)


def _row(v, n):
    if not isinstance(v, list):
        return [math.nan] * n
    if n == 9:
        v = [x for r in v for x in (r if isinstance(r, list) else [math.nan] * 3)]
    v = [x if isinstance(x, (int, float)) else math.nan for x in v]
    return v if len(v) == n else [math.nan] * n


def engaged_ticks(ticks: list) -> list:
    return [r for r in ticks if r["state"] == "engaged" and "error_C" in r]


def tracking_columns(eng: list, tr) -> dict:
    """Per engaged tick: t [s], P and R_CB (the truth's if given: a TruthTable or TruthStream,
    else the controller's view),
    the reference P_d, R_d, the wrench requested and applied."""
    n = len(eng)
    t = np.array([r["t_ns"] for r in eng], float) * 1e-9
    cols = {"t": t,
            "P_d": column(eng, lambda r: r["reference"]["P_d"], 3),
            "R_d": column(eng, lambda r: r["reference"]["R_d"], 9).reshape(n, 3, 3),
            "tau_req": column(eng, lambda r: r["tau_req"], 6),
            "tau_applied": column(eng, lambda r: r.get("tau_applied"), 6)}
    if tr is not None:
        cols.update(tr.at(t))
    else:
        cols["P"] = column(eng, lambda r: r["error_C"]["P"], 3)
        cols["R_CB"] = column(eng, lambda r: r["error_C"]["R_CB"], 9).reshape(n, 3, 3)
    return cols


# -- metrics ------------------------------------------------------------------------------------

def _fcol(dicts, key) -> np.ndarray:
    """d[key] of each dict as floats; None or missing -> NaN (numpy converts None itself)."""
    try:
        return np.array([d.get(key) for d in dicts], dtype=float)
    except (TypeError, ValueError):
        return np.array([_num(d.get(key)) for d in dicts], dtype=float)


def _ms(v, scale=1e-3):
    return None if v is None else v * scale


def period_s(ticks: list) -> float:
    return _period_of(np.array([r["deadline_ns"] for r in ticks], np.int64)) if len(ticks) >= 2 else 0.01


def _period_of(deadline_ns: np.ndarray) -> float:
    if len(deadline_ns) < 2:
        return 0.01
    return float(np.median(np.diff(deadline_ns))) * 1e-9


class _Episodes:
    """Contiguous runs of the failsafe state, from ticks given in order in any number of blocks."""

    def __init__(self):
        self.done: list = []            # (episode, what ended it)
        self.cur: dict | None = None
        self.t_first: float | None = None

    def add(self, ticks: list) -> None:
        if self.t_first is None and ticks:
            self.t_first = ticks[0]["t_ns"] * 1e-9
        for r in ticks:
            if r["state"] == "failsafe":
                if self.cur is None:
                    self.cur = {"start_s": r["t_ns"] * 1e-9, "ticks": 0, "cause": r.get("reason"),
                                "since_start_s": r["t_ns"] * 1e-9 - self.t_first}
                self.cur["ticks"] += 1
            elif self.cur is not None:
                self.done.append((self.cur, f"{r['state']}: {r.get('reason')}"))
                self.cur = None

    def result(self, period: float) -> list:
        eps = self.done + ([(self.cur, None)] if self.cur is not None else [])
        return [{**e, "duration_s": e["ticks"] * period, "ended_by": end} for e, end in eps]


def failsafe_episodes(ticks: list) -> list:
    """Contiguous runs of the failsafe state: start (daemon clock and since the log's first
    tick), ticks, duration, the cause the daemon gave and what ended it."""
    ep = _Episodes()
    ep.add(ticks)
    return ep.result(period_s(ticks))


class _GuardActions:
    """The stability guard's actions in the tick records (relsvc/core/guard.py), from ticks
    given in order in blocks."""

    def __init__(self):
        self.acts: list = []
        self.t_first: float | None = None

    def add(self, ticks: list) -> None:
        if self.t_first is None and ticks:
            self.t_first = ticks[0]["t_ns"] * 1e-9
        for r in ticks:
            g = r.get("guard")
            if isinstance(g, dict) and g.get("action"):
                ax = g.get("axis")
                self.acts.append({"since_start_s": r["t_ns"] * 1e-9 - self.t_first, "action": g["action"],
                                  "axis": AXES[ax] if isinstance(ax, int) and 0 <= ax < 6 else None,
                                  "scale": g.get("scale"), "message": g.get("message")})

    def result(self) -> dict:
        acts = self.acts
        return {"actions": len(acts), "axes": sorted({a["axis"] for a in acts if a["axis"]}, key=AXES.index),
                "events": acts}


def guard_actions(ticks: list) -> dict:
    """How many actions, on which axes, and each with its time since the log's first tick, the
    Mbar factors after it and its message."""
    g = _GuardActions()
    g.add(ticks)
    return g.result()


_LOOP = ("lat", "comp", "cpu", "wakeups", "dl", "seq", "ts")      # a Spill's loop columns


def _loop_columns(ticks: list) -> dict:
    tim = [r.get("timing") or {} for r in ticks]
    return {"lat": _fcol(tim, "lateness_us"), "comp": _fcol(tim, "compute_us"), "cpu": _fcol(tim, "cpu_us"),
            "wakeups": _fcol(tim, "loop_wakeups"),
            "dl": np.array([r["deadline_ns"] for r in ticks], np.int64),
            "seq": np.array([r.get("seq", -1) for r in ticks], np.int64),
            "ts": np.array([r["t_ns"] for r in ticks], np.int64)}


def loop_figures(ticks: list, dt: float, sim_stalls: list | None = None) -> dict:
    c = Spill()
    try:
        if ticks:
            c.add(**_loop_columns(ticks))
        return _loop_result(c, dt, pause_windows(sim_stalls))
    finally:
        c.close()


def _loop_result(c: Spill, dt: float, pauses: tuple | None = None) -> dict:
    """The loop's figures over the ticks whose _LOOP columns are in c, read back a chunk at a
    time (`pauses`: pause_windows of a simulator's stalls, None without a simulator)."""
    misses = overruns = gaps = both_n = 0
    cpu_us, span_ns = 0.0, 0
    skipped = []                            # deadlines skipped inside the pauses' span (_skipped_in)
    n = c.rows("ts")
    prev = None                             # the chunk before's last row: the differences span chunks
    for lat, comp, cpu, _, dl, seq, ts in c.aligned(_LOOP):
        # a tick whose start lateness plus compute exceeds the period ran into the next deadline
        over = np.isfinite(lat) & np.isfinite(comp)
        overruns += int(np.sum((lat[over] + comp[over]) * 1e-6 > dt))
        if prev is not None:
            dl, seq, ts, cpu = (np.concatenate((p, x)) for p, x in zip(prev, (dl, seq, ts, cpu)))
        prev = (dl[-1:], seq[-1:], ts[-1:], cpu[-1:])
        if len(dl) < 2:
            continue
        missed = np.maximum(np.round(np.diff(dl) * 1e-9 / dt) - 1, 0)
        misses += int(np.sum(missed))
        if pauses is not None:
            skipped.append(_skipped_in(dl[:-1], missed, dt, pauses))
        d_seq = np.diff(seq)
        gaps += int(np.sum(np.maximum(d_seq - 1, 0)))
        # each tick's cpu_us is the daemon's CPU since the tick before it started: over the
        # intervals whose both ends are in the log (a record the recorder dropped takes its own)
        both = (d_seq == 1) & np.isfinite(cpu[1:])
        both_n += int(both.sum())
        cpu_us += float(np.sum(cpu[1:][both]))
        span_ns += int(np.sum(np.diff(ts)[both]))
    cpu_pct = (float(100.0 * cpu_us * 1e-6 / (span_ns * 1e-9))
               if both_n >= 0.5 * max(n - 1, 1) and both_n else None)
    alat, comp = c.source("lat", np.abs), c.source("comp")
    return {"period_jitter_p99_ms": _ms(percentile(alat, 99)), "deadline_misses": misses,
            "tick_p50_us": percentile(comp, 50), "tick_p99_us": percentile(comp, 99),
            "period_jitter_p50_ms": _ms(percentile(alat, 50)), "period_jitter_max_ms": _ms(maximum(alat)),
            "tick_max_us": maximum(comp), "overruns": overruns, "ticks": n, "seq_gaps": gaps,
            "period_ms": dt * 1e3,
            "deadline_misses_paused": (None if pauses is None else
                                       _misses_in_pauses(c, np.concatenate(skipped) if skipped else np.zeros(0),
                                                         pauses)),
            "cpu_percent": cpu_pct}


def pause_windows(stalls) -> tuple | None:
    """A simulator's stall records as pause windows: their starts [s], sorted, and the latest
    end [s] of any window begun by then (each widened by PAUSE_SLACK_S: a 2.5 ms loop, a 2 ms
    report threshold: a stall begins up to that much before its report says). None: no
    simulator reported."""
    if stalls is None:
        return None
    if isinstance(stalls, tuple):
        return stalls
    starts, ends = array("d"), array("d")
    for r in stalls:
        if isinstance(r, dict) and isinstance(r.get("t_ns"), int) and isinstance(r.get("late_us"), (int, float)):
            starts.append(r["t_ns"] * 1e-9 - PAUSE_SLACK_S)
            ends.append(r["t_ns"] * 1e-9 + r["late_us"] * 1e-6 + PAUSE_SLACK_S)
    s, e = np.frombuffer(starts, float), np.frombuffer(ends, float)
    order = np.lexsort((e, s))
    return s[order], np.maximum.accumulate(e[order]) if len(e) else e


def _skipped_in(d0_ns: np.ndarray, missed: np.ndarray, dt: float, pauses: tuple) -> np.ndarray:
    """The deadlines skipped after each tick (d0 + k dt, k = 1 .. missed) that can lie in a
    pause: those within the windows' whole span (a deadline jump of hours skips ~10^6)."""
    starts, ends = pauses
    out = []
    if len(starts):
        first, last = float(starts[0]), float(ends[-1])
        for i in np.nonzero(missed > 0)[0]:
            d0 = int(d0_ns[i]) * 1e-9
            k0 = max(1, math.floor((first - d0) / dt))
            k1 = min(int(missed[i]), math.ceil((last - d0) / dt) + 1)
            if k1 >= k0:
                out.append(d0 + dt * np.arange(k0, k1 + 1))
    return np.concatenate(out) if out else np.zeros(0)


def _misses_in_pauses(c: Spill, skipped: np.ndarray, pauses: tuple) -> int:
    """How many of the missed deadlines fell in a pause of the whole machine: both its CPUs
    stopped (dl, wakeups, t: the ticks' deadlines [ns], their timing records' loop_wakeups and
    their start times [s]). A deadline the loop
    skipped (after tick i's, due at d0: d0 + k dt, k = 1 .. missed[i]) counts when, at it,
    - the loop's CPU was stopped: its thread was not woken again and again for the GIL (a
      thread of ours holding it wakes the waiter every switch interval, 0.5 ms, so a hold that
      costs a deadline wakes it 20 times): the timing record whose window (the previous tick's
      start to its own) holds the deadline has at most PAUSE_WAKEUPS wake-ups. (Its time
      runnable is no witness: a pause that strikes between its timer and its switch-in is
      charged to it as waiting, 14-26 ms in dry runs where it was the only SCHED_FIFO 20 task
      on its CPU.)
    - the other CPU was stopped: the simulator's loop there was in one of its reported stalls
      (/sim/stall), widened by PAUSE_SLACK_S (a 2.5 ms loop, a 2 ms report threshold: a stall
      begins up to that much before its report says).
    Per deadline, not per late tick: the work after a pause (the late tick's compute, 0.3-2 ms
    with the backlog of telemetry) is the daemon's, and a pause that covers only part of a long
    miss explains only that part. Neither the CPU times nor the simulator's own wait can tell a
    pause from a busy thread: a pause is charged to whatever was on each CPU when it began (no
    steal time is counted here), e.g. 80.5 ms of daemon CPU in a 90 ms window in which the
    simulator stalled 81 ms, or a simulator "waiting" 51 ms behind a helper. Why it matters: on
    a 2-vCPU VM two bare 100 Hz SCHED_FIFO loops, one per CPU, stopped together for 50-77 ms
    about once a minute; no code in the guest meets a deadline through that. Counted apart,
    never hidden: deadline_misses keeps every miss."""
    starts, ends = pauses
    if not skipped.size:
        return 0
    # the record j covers (t[j-1], t[j]]: the late tick's own or, for a deadline passed in its
    # compute, the next one's (the first tick at or after the deadline: counted chunk by chunk)
    n = c.rows("ts")
    j = np.zeros(len(skipped), np.int64)
    for ts in c.chunks("ts"):
        j += np.searchsorted(ts * 1e-9, skipped, side="left")
    j = np.minimum(j, n - 1)
    wake = np.full(len(skipped), np.nan)
    off = 0
    for w in c.chunks("wakeups"):
        here = (j >= off) & (j < off + len(w))
        wake[here] = w[j[here] - off]
        off += len(w)
    quiet = np.isfinite(wake) & (wake <= PAUSE_WAKEUPS)
    # in a stall: the last stall to begin before the deadline, or any before it, reaches past it
    k = np.searchsorted(starts, skipped, side="right") - 1
    stalled = (k >= 0) & (ends[np.maximum(k, 0)] >= skipped)
    return int(np.sum(quiet & stalled))


def _num(v):
    return v if isinstance(v, (int, float)) else math.nan


_EST_TAIL = 512     # ready ticks kept from the block before: a sample is placed with the tick nearest
                    # its measurement time, never more than max_age_s (1 s) before its own tick


class _EstimatorFigures:
    """Health of the estimator over every tick it ran: readiness, pose staleness, predicted
    sigma, the innovation of each object pose and vehicle position sample against the
    estimate of the tick before it (predicted to the sample's time), and, with a truth, the
    estimate's error. Ticks come in order, in blocks (add)."""

    def __init__(self, tr, spill: Spill):
        self.tr = tr                        # TruthTable, TruthStream or None
        self.n_est = self.n_ready = self.n_stale = 0
        self.age_max: float | None = None
        self.c = spill
        self.obj, self.pos = _Innovations(spill, "est_obj"), _Innovations(spill, "est_pos")
        self.ev, self.eo, self.er = _Rms(), _Rms(), _Rms()
        self.tail: dict | None = None       # the newest _EST_TAIL ready ticks' columns

    def add(self, ticks: list) -> None:
        with_est = [r for r in ticks if isinstance(r.get("estimate"), dict)]
        if not with_est:
            return
        ready = [r for r in with_est if r["estimate"].get("ready")]
        self.n_est += len(with_est)
        self.n_stale += sum(bool(r["estimate"].get("pose_stale")) for r in with_est)
        ages = _fcol([r["estimate"] for r in with_est], "pose_age_s")
        ages = ages[np.isfinite(ages)]
        if ages.size:
            self.age_max = float(ages.max()) if self.age_max is None else max(self.age_max, float(ages.max()))
        self.c.add(est_sigma=_fcol([r["estimate"] for r in ready], "sigma_p_m"))
        if ready:
            self._innovations(ready)
        self.n_ready += len(ready)

    def _innovations(self, ready: list) -> None:
        cur = {"t": np.array([r["t_ns"] for r in ready], float) * 1e-9,
               "p_WC": column(ready, lambda r: r["estimate"]["p_WC"], 3),
               "v_WC": column(ready, lambda r: r["estimate"]["v_WC"], 3),
               "p_WB": column(ready, lambda r: r["estimate"]["p_WB"], 3),
               "R_WB": quats_to_R(column(ready, lambda r: r["estimate"]["q_WB"], 4)),
               "nu": column(ready, lambda r: r["estimate"]["nu"], 6)}
        if self.tr is not None:
            tt = self.tr.at(cur["t"])
            R_WC = quats_to_R(column(ready, lambda r: r["estimate"]["q_WC"], 4))
            P_hat = mT_v(R_WC, cur["p_WB"] - cur["p_WC"])
            er = np.linalg.norm(P_hat - tt["P"], axis=1)
            self.ev.add(np.linalg.norm(cur["p_WB"] - tt["p_WB"], axis=1))
            self.eo.add(np.linalg.norm(cur["p_WC"] - tt["p_WC"], axis=1))
            self.er.add(er)
            self.c.add(est_er=er)
        tail = self.tail
        off = 0 if tail is None else len(tail["t"])
        a = cur if tail is None else {k: np.concatenate((tail[k], v)) for k, v in cur.items()}
        t, p_WC, v_WC, p_WB, R_WB, nu = (a[k] for k in ("t", "p_WC", "v_WC", "p_WB", "R_WB", "nu"))
        # samples that arrived at ready tick k >= 1 (the log's), against tick k-1's estimate
        pose_rows, pos_rows = [], []
        for i, r in enumerate(ready):
            if self.n_ready + i == 0:
                continue
            k = off + i
            inp = r.get("inputs") or {}
            for s in inp.get("poses") or ():
                if isinstance(s, dict) and s.get("p") is not None and s.get("t") is not None:
                    pose_rows.append((k, float(s["t"]), s.get("frame"), s["p"]))
            for s in inp.get("position") or ():
                if isinstance(s, dict) and s.get("p_W") is not None and s.get("t") is not None:
                    pos_rows.append((k, float(s["t"]), s["p_W"]))
        if pose_rows:
            k = np.array([r[0] for r in pose_rows])
            tm = np.array([r[1] for r in pose_rows])
            pm = np.array([r[3] for r in pose_rows], float)
            body = np.array([r[2] == "body" for r in pose_rows])
            pred = p_WC[k - 1] + v_WC[k - 1] * (tm - t[k - 1])[:, None]
            # a pose in B is placed in W with the vehicle estimate nearest its measurement time
            j = np.clip(np.searchsorted(t, tm), 0, len(t) - 1)
            meas = np.where(body[:, None], p_WB[j] + np.einsum("nij,nj->ni", R_WB[j], pm), pm)
            self.obj.add(meas - pred)
        if pos_rows:
            k = np.array([r[0] for r in pos_rows])
            tm = np.array([r[1] for r in pos_rows])
            pm = np.array([r[2] for r in pos_rows], float)
            v_W = np.einsum("nij,nj->ni", R_WB[k - 1], nu[k - 1, :3])
            pred = p_WB[k - 1] + v_W * (tm - t[k - 1])[:, None]
            self.pos.add(pm - pred)
        self.tail = {k: v[-_EST_TAIL:] for k, v in a.items()}

    def result(self) -> dict:
        if not self.n_est:
            return {}
        sigma = self.c.source("est_sigma")
        out = {"ticks": self.n_est, "not_ready_ticks": self.n_est - self.n_ready,
               "pose_stale_fraction": self.n_stale / self.n_est,
               "pose_age_max_ms": _ms(self.age_max, 1e3),
               "sigma_p_p50_mm": _ms(percentile(sigma, 50), 1e3), "sigma_p_p99_mm": _ms(percentile(sigma, 99), 1e3)}
        if self.n_ready < 2:
            return out
        if self.obj.seen:
            out["object_innovation_mm"] = self.obj.result()
        if self.pos.seen:
            out["position_innovation_mm"] = self.pos.result()
        if self.tr is not None:
            out["error_vs_truth"] = {"vehicle_pos_rms_mm": self.ev.result(),
                                     "object_pos_rms_mm": self.eo.result(),
                                     "relative_pos_rms_mm": self.er.result(),
                                     "relative_pos_p99_mm": _ms(percentile(self.c.source("est_er"), 99), 1e3)}
        return out


class _Rms:
    """The RMS [mm] of the finite values of a column given in blocks, from its running sum."""

    def __init__(self):
        self.n, self.sq = 0, 0.0

    def add(self, x: np.ndarray) -> None:
        x = x[np.isfinite(x)]
        self.n += x.size
        self.sq += float(np.add.reduce(x ** 2))

    def result(self) -> float | None:
        return float(np.sqrt(self.sq / self.n) * 1e3) if self.n else None


class _Innovations:
    """Per-axis RMS, count and norm percentiles [mm] of innovation vectors given in blocks:
    running sums, and the norms in the spill for their percentiles."""

    def __init__(self, spill: Spill, name: str):
        self.spill, self.name = spill, name
        self.seen = False                   # a block of them came, finite or not
        self.n = 0
        self.sq = np.zeros(3)
        self.max = -math.inf

    def add(self, d: np.ndarray) -> None:
        self.seen = True
        d = d[np.all(np.isfinite(d), axis=1)]
        if not len(d):
            return
        self.n += len(d)
        self.sq = self.sq + np.add.reduce(d ** 2, axis=0)
        norm = np.linalg.norm(d, axis=1) * 1e3
        self.max = max(self.max, float(norm.max()))
        self.spill.add(**{self.name: norm})

    def result(self) -> dict:
        if not self.n:
            return {"samples": 0}
        rms = np.sqrt(self.sq / self.n) * 1e3
        src = self.spill.source(self.name)
        return {"samples": self.n, "rms_x": float(rms[0]), "rms_y": float(rms[1]), "rms_z": float(rms[2]),
                "norm_p50": percentile(src, 50), "norm_p99": percentile(src, 99), "norm_max": self.max}


class _Table1Sums:
    """relsvc.core.metrics.table1_metrics over samples given in blocks, from running sums (a
    2-hour log's per-tick errors would be ~100 MB of columns). For a log read in one block the
    numbers are table1_metrics' to the last bit (a mean is numpy's sum over the count either
    way); over several blocks the sums are added in another order: the last digit or two may
    differ. The wrench's rate needs the period, known at the end: each block divides by its
    own (the same in a steady log) and the sums are rescaled if the log's differs."""

    def __init__(self):
        self.n = 0
        self.sq_pos = np.zeros(3)
        self.sq_ori = np.zeros(3)
        self.pos = self.theta = self.tau_p = self.tau_o = 0.0
        self.rate: dict = {}            # a block's period: [sum |dF/dt|, sum |dF_R/dt|, rows] of such blocks
        self.last_tau: np.ndarray | None = None

    def add(self, pos_err, ori, theta, tau, dt_block: float) -> None:
        self.n += len(pos_err)
        self.sq_pos = self.sq_pos + np.add.reduce(pos_err ** 2, axis=0)
        self.sq_ori = self.sq_ori + np.add.reduce(ori ** 2, axis=0)
        self.pos += float(np.add.reduce(np.linalg.norm(pos_err, axis=1)))
        self.theta += float(np.add.reduce(theta))
        self.tau_p += float(np.add.reduce(np.linalg.norm(tau[:, :3], axis=1)))
        self.tau_o += float(np.add.reduce(np.linalg.norm(tau[:, 3:], axis=1)))
        t = tau if self.last_tau is None else np.concatenate((self.last_tau, tau))
        if len(t) > 1:
            d = np.diff(t, axis=0) / dt_block
            acc = self.rate.setdefault(dt_block, [0.0, 0.0, 0])
            acc[0] += float(np.add.reduce(np.linalg.norm(d[:, :3], axis=1)))
            acc[1] += float(np.add.reduce(np.linalg.norm(d[:, 3:], axis=1)))
            acc[2] += len(d)
        self.last_tau = tau[-1:]

    def result(self, dt: float) -> dict:
        n = self.n
        rmse_p = np.sqrt(self.sq_pos / n) * 1e3
        rmse_o = np.degrees(np.sqrt(self.sq_ori / n))
        rate = [(p, *acc) for p, acc in self.rate.items()]
        rows = sum(r[3] for r in rate)
        mti_p = sum(r[1] * (r[0] / dt if r[0] != dt else 1.0) for r in rate) / rows if rows else 0.0
        mti_o = sum(r[2] * (r[0] / dt if r[0] != dt else 1.0) for r in rate) / rows if rows else 0.0
        return {
            "rmse": {"x_mm": float(rmse_p[0]), "y_mm": float(rmse_p[1]), "z_mm": float(rmse_p[2]),
                     "roll_deg": float(rmse_o[0]), "pitch_deg": float(rmse_o[1]),
                     "yaw_deg": float(rmse_o[2])},
            "mae_pos_m": self.pos / n,
            "mae_ori_deg": float(np.degrees(self.theta / n)),
            "mai_pos_N": self.tau_p / n,
            "mai_ori_Nm": self.tau_o / n,
            "mti_pos_N_per_s": mti_p,
            "mti_ori_Nm_per_s": mti_o,
        }


class NothingToMeasure(ValueError):
    """A log without an engaged tick; `context` says what the daemon was doing instead."""

    def __init__(self, message: str, context: str = ""):
        super().__init__(message)
        self.context = context


class MissionMetrics:
    """Table 1's record M over the engaged ticks plus the operator's figures, from ticks fed in
    order in blocks of any size (add), so that a log of any length is measured with the memory
    of a chunk of its numeric columns (the rest are in `spill`, on disk), never of its decoded
    records. `tr`: a TruthTable, a TruthStream or None; sim_stalls: a dry run's simulator's
    late wake-ups (or their pause_windows), to tell the machine's pauses from the daemon's
    misses."""

    def __init__(self, tr, sim_stalls=None, spill: Spill | None = None):
        self.tr = tr
        self.pauses = pause_windows(sim_stalls)
        self.c = Spill() if spill is None else spill
        self.n_sat = self.n_sat_any = 0
        self.sat_axes = np.zeros(6, np.int64)
        self.n_eng = 0
        self.t_eng = None               # first and last engaged tick's t_ns
        self.states: dict[str, int] = {}
        self.held = 0
        self.episodes = _Episodes()
        self.guard = _GuardActions()
        self.est = _EstimatorFigures(tr, self.c)
        self.table1 = _Table1Sums()
        self.last_dl: np.ndarray | None = None      # the block before's last deadline

    def add(self, ticks: list) -> None:
        if not ticks:
            return
        loop = _loop_columns(ticks)
        self.c.add(**loop)
        dl = loop["dl"] if self.last_dl is None else np.concatenate((self.last_dl, loop["dl"]))
        self.last_dl = loop["dl"][-1:]
        self.c.add(ddl=np.diff(dl))         # the period: their median
        for r in ticks:
            s = r["state"]
            self.states[s] = self.states.get(s, 0) + 1
        # engaged ticks that sent nothing: the holds after a stall of the daemon (relsvc.safety.holds_late_tick)
        self.held += sum(1 for r in ticks if r["state"] == "engaged" and "commands" in r
                         and r["commands"].get("sent") is None)
        self.episodes.add(ticks)
        self.guard.add(ticks)
        self.est.add(ticks)
        eng = engaged_ticks(ticks)
        if not eng:
            return
        self.t_eng = (eng[0]["t_ns"] if self.t_eng is None else self.t_eng[0], eng[-1]["t_ns"])
        self.n_eng += len(eng)
        c = tracking_columns(eng, self.tr)
        E = mT_m(c["R_d"], c["R_CB"])
        tim = [r.get("timing") or {} for r in eng]
        self.table1.add(c["P"] - c["P_d"], euler_of(E), angle_of(E), c["tau_req"], _period_of(dl))
        self.c.add(to_send=_fcol(tim, "to_send_us"), age=_fcol(tim, "sample_age_us"),
                   pose_age=_fcol([r["estimate"] for r in eng if r.get("estimate")], "pose_age_s"))
        sat = [r["commands"]["saturated"] for r in eng if r.get("commands")]
        if sat:
            sat = np.array(sat, bool).reshape(len(sat), 6)
            self.n_sat += len(sat)
            self.n_sat_any += int(np.count_nonzero(sat.any(axis=1)))
            self.sat_axes += np.count_nonzero(sat, axis=0)

    def _context(self, events: list | None) -> str:
        n = sum(self.states.values())
        last = "; ".join(f"{ev.get('kind')}: {ev.get('message')}" for ev in (events or [])[-3:])
        return (f" ({n} ticks: {', '.join(f'{k} {v}' for k, v in self.states.items()) or 'none'}; "
                f"last events: {last or 'none'})")

    def result(self, events: list | None = None, recorder: list | None = None) -> dict:
        """The record; once (it lets the truth go, and then the spill)."""
        try:
            return self._result(events, recorder)
        finally:
            self.close()

    def close(self) -> None:
        """The spilled columns' files go (result does it; call it if result is never reached)."""
        self.c.close()
        if self.tr is not None:
            self.tr.close()

    def _result(self, events: list | None, recorder: list | None) -> dict:
        if not self.n_eng:
            raise NothingToMeasure("the log has no engaged tick with a controller output: nothing to measure",
                                   self._context(events))
        c, tr = self.c, self.tr
        lags = None
        if tr is not None:
            # the simulated vehicle's own stalls (dry runs): a late step reads the daemon's commands
            # late, which lengthens the actuation latency the allocation models
            lags = tr.lags(self.t_eng[0] * 1e-9, self.t_eng[1] * 1e-9)
            tr.done()
        dt = median(c.source("ddl"))
        dt = 0.01 if dt is None else dt * 1e-9
        m = self.table1.result(dt)
        m["error_source"] = "truth" if tr is not None else "estimate"
        m["engaged_s"] = self.n_eng * dt
        if self.n_sat:
            m["saturated_fraction"] = self.n_sat_any / self.n_sat
            m["saturated_by_axis"] = {a: int(v) / self.n_sat for a, v in zip(AXES, self.sat_axes)}
            # a loop that saturates an axis this often is not tracking but limit-cycling or
            # under-actuated (issue 15: 97 % with the guard absent)
            m["saturation_warning"] = [a for a, v in m["saturated_by_axis"].items() if v > SATURATION_WARN]
        m["guard"] = self.guard.result()
        # loop figures over every tick the daemon ran
        m["loop"] = _loop_result(c, dt, self.pauses)
        age = c.source("age")
        m["latency_ms"] = {"tick_to_send_p99": _ms(percentile(c.source("to_send"), 99)),
                           "sample_age_p50": _ms(percentile(age, 50)), "sample_age_p99": _ms(percentile(age, 99))}
        ages = c.source("pose_age")
        m["object_pose_age_ms"] = {"p50": _ms(percentile(ages, 50), 1e3), "p99": _ms(percentile(ages, 99), 1e3)}
        if lags is not None:
            m["sim_lag_ms"] = {"p50": _ms(percentile(lags, 50)), "p99": _ms(percentile(lags, 99)),
                               "max": _ms(percentile(lags, 100))}
        m["failsafe_episodes"] = self.episodes.result(dt)
        if events is not None:
            m["events"] = len(events)
        states: dict[str, float] = {}
        for k, n in self.states.items():
            v = 0.0
            for _ in range(n):          # as a sum per tick, to the last bit
                v += dt
            states[k] = v
        m["states_s"] = states
        m["held_ticks"] = self.held
        est = self.est.result()
        if est:
            m["estimator"] = est
        if recorder:
            last = recorder[-1]
            m["recorder"] = {"dropped": last.get("dropped"), "dropped_by_topic": last.get("dropped_by_topic"),
                             "nonfinite": last.get("nonfinite"), "final": last.get("final")}
        return m


@without_gc
def mission_metrics(ticks: list, truth: list | None = None, events: list | None = None,
                    recorder: list | None = None, sim_stalls: list | None = None) -> dict:
    """Table 1's record M over the engaged ticks plus the operator's figures (sim_stalls: a dry
    run's simulator's late wake-ups, to tell the machine's pauses from the daemon's misses)."""
    tr = truth_arrays(truth or [])
    mm = MissionMetrics(None if tr is None else TruthTable(tr), sim_stalls)
    mm.add(ticks)
    return mm.result(events, recorder)


BLOCK = 256         # ticks decoded at a time by analyze() and the replay (~8 kB each, decoded)


@dataclass
class LogSide:
    """What a log holds besides its ticks, read in a first pass (analyze, replay): events,
    recorder records, its truth (its own or the sibling truth log's, streamed along the
    ticks) and the simulator's stalls as pause windows."""
    config: dict
    metadata: dict
    events: list
    recorder: list
    truth: TruthStream | None
    sim_stalls: tuple | None


def read_side(path: str | Path, truth: bool = True) -> LogSide:
    """The first pass over a log (raises LogError as load does): everything but the ticks
    and the truth, which are read in the second (truth=False: no truth, no stalls)."""
    reader = LogReader(path)
    p = Path(path)
    got = {TOPIC_EVENT: [], TOPIC_RECORDER: []}
    rd = TopicReader((TOPIC_EVENT, TOPIC_RECORDER))
    for topic, d in rd.records(p):
        if isinstance(d, dict):
            got[topic].append(d)
    stream, pauses = None, None
    if truth:
        stream = TruthStream.open(p) if TRUTH_TOPIC in rd.topics else None
        sibling = truth_log_path(p)
        if stream is None and sibling.exists() and sibling != p:
            stream = TruthStream.open(sibling)
            if STALL_REPORT_KEY in LogReader(sibling).metadata:
                pauses = pause_windows(d for _, d in TopicReader((SIM_STALL_TOPIC,)).records(sibling))
    return LogSide(reader.config, reader.metadata, got[TOPIC_EVENT], got[TOPIC_RECORDER], stream, pauses)


def tick_blocks(path: str | Path, reader: "TopicReader | None" = None, size: int | None = None) -> Iterator[list]:
    """The log's tick records in file order, `size` at a time (a record without the fields
    every tick has is damage, not data, and left out). After the last block, `reader`'s
    complete and error say how the read ended."""
    rd = TopicReader((TICK_TOPIC,)) if reader is None else reader
    size = BLOCK if size is None else size
    block: list = []
    for _, d in rd.records(Path(path)):
        if _is_tick(d):
            block.append(d)
            if len(block) >= size:
                # handed over, not kept: the caller's previous block and this one are the
                # only decoded records alive
                out, block = block, []
                yield out
                out = None
    if block:
        yield block


@without_gc
def analyze(path: str | Path) -> dict:
    """One log's metrics, with where it came from and whether it was torn. Two passes, each
    streaming: the events, then the ticks BLOCK at a time with the truth alongside (peak
    memory: a block of records, a window of the truth and a chunk of each numeric column;
    the columns themselves go to a Spill on disk)."""
    side = read_side(path)
    mm = MissionMetrics(side.truth, side.sim_stalls)
    rd = TopicReader((TICK_TOPIC,))
    try:
        for block in tick_blocks(path, rd):
            mm.add(block)
        block = None                # noqa: F841 (the last block's records, freed before the sums)
        m = mm.result(side.events, side.recorder)
    except NothingToMeasure as e:
        e.complete, e.error = rd.complete, rd.error
        raise
    finally:
        mm.close()
    m["log"] = str(Path(path))
    m["controller"] = str(side.config.get("controller", {}).get("variant", "?"))
    m["complete"] = rd.complete
    if rd.complete is False:
        m["read_error"] = rd.error
    return m


# -- text ---------------------------------------------------------------------------------------

def _f(v, fmt):
    return "n/a" if v is None else format(v, fmt)


def misses_text(lp: dict) -> str:
    """"N missed deadlines", and how many of them fell in pauses of the whole machine where a
    simulator witnessed them (_misses_in_pauses)."""
    n, p = lp["deadline_misses"], lp.get("deadline_misses_paused")
    return f"{n} missed deadlines" + ("" if p is None or not n else f" ({p} in pauses of the whole machine)")


def format_report(m: dict) -> str:
    """The metrics of one log as text (None figures shown as n/a)."""
    r = m["rmse"]
    lines = [f"{m.get('log', 'log')}: controller {m.get('controller', '?')}, {m['engaged_s']:.1f} s engaged, "
             f"errors against the {m['error_source']}"]
    if m.get("complete") is False:
        lines.append(f"  PARTIAL READ: {m.get('read_error')}")
    lines += [
        "  RMSE in {C}:  x %.1f mm  y %.1f mm  z %.1f mm   roll %.3f  pitch %.3f  yaw %.3f deg" % (
            r["x_mm"], r["y_mm"], r["z_mm"], r["roll_deg"], r["pitch_deg"], r["yaw_deg"]),
        f"  MAE pos {m['mae_pos_m'] * 1e3:.1f} mm, ori {m['mae_ori_deg']:.3f} deg; MAI {m['mai_pos_N']:.2f} N, "
        f"{m['mai_ori_Nm']:.3f} N m; MTI {m['mti_pos_N_per_s']:.1f} N/s, {m['mti_ori_Nm_per_s']:.2f} N m/s"]
    if "saturated_fraction" in m:
        by = "  ".join(f"{a} {100 * v:.1f}" for a, v in m["saturated_by_axis"].items())
        lines.append(f"  saturated ticks: {100 * m['saturated_fraction']:.1f} % (per axis %: {by})")
        for a in m.get("saturation_warning", ()):
            lines.append(f"  WARNING: axis {a} saturated in {100 * m['saturated_by_axis'][a]:.1f} % of the engaged "
                         f"ticks (over {100 * SATURATION_WARN:.0f} %): limit cycle or not enough thrust")
    g = m.get("guard")
    if g and g["actions"]:
        lines.append(f"  stability guard: {g['actions']} actions on {', '.join(g['axes'])}")
        for e in g["events"]:
            lines.append(f"    at +{e['since_start_s']:.2f} s: {e['action']}: {e['message']}")
    lp, lt = m["loop"], m["latency_ms"]
    lines.append(f"  loop: {lp['ticks']} ticks at {lp['period_ms']:.1f} ms; jitter p50 {_f(lp['period_jitter_p50_ms'], '.3f')} "
                 f"p99 {_f(lp['period_jitter_p99_ms'], '.3f')} max {_f(lp['period_jitter_max_ms'], '.3f')} ms; "
                 f"{misses_text(lp)}, {lp['overruns']} overruns, "
                 f"{lp['seq_gaps']} records missing; "
                 f"tick p50 {_f(lp['tick_p50_us'], '.0f')} us p99 {_f(lp['tick_p99_us'], '.0f')} us; "
                 f"daemon CPU {_f(lp.get('cpu_percent'), '.1f')} %")
    lines.append(f"  latency: tick-to-send p99 {_f(lt['tick_to_send_p99'], '.3f')} ms, telemetry age p50 "
                 f"{_f(lt['sample_age_p50'], '.1f')} ms p99 {_f(lt['sample_age_p99'], '.1f')} ms; object pose age "
                 f"p50 {_f(m['object_pose_age_ms']['p50'], '.0f')} ms p99 {_f(m['object_pose_age_ms']['p99'], '.0f')} ms")
    sl = m.get("sim_lag_ms")
    if sl:
        lines.append(f"  simulated vehicle: its steps ran late by p50 {_f(sl['p50'], '.2f')} p99 {_f(sl['p99'], '.2f')} "
                     f"max {_f(sl['max'], '.1f')} ms (its own stalls: commands read late)")
    e = m.get("estimator")
    if e:
        s = (f"  estimator: {e['not_ready_ticks']} ticks not ready, pose stale {100 * e['pose_stale_fraction']:.1f} % "
             f"of ticks, sigma_p p99 {_f(e.get('sigma_p_p99_mm'), '.1f')} mm")
        oi = e.get("object_innovation_mm")
        if oi and oi.get("samples"):
            s += f"; object innovation p50 {oi['norm_p50']:.1f} p99 {oi['norm_p99']:.1f} mm ({oi['samples']} poses)"
        lines.append(s)
        ev = e.get("error_vs_truth")
        if ev:
            lines.append(f"  estimate vs truth (RMS): vehicle {_f(ev['vehicle_pos_rms_mm'], '.1f')} mm, object "
                         f"{_f(ev['object_pos_rms_mm'], '.1f')} mm, relative P {_f(ev['relative_pos_rms_mm'], '.1f')} mm")
    states = ", ".join(f"{k} {v:.1f} s" for k, v in m.get("states_s", {}).items())
    held = m.get("held_ticks")
    lines.append(f"  states: {states}" + (f"; {held} engaged ticks held after a stall of the daemon" if held else ""))
    eps = m.get("failsafe_episodes", [])
    lines.append(f"  failsafe episodes: {len(eps)}")
    for ep in eps:
        lines.append(f"    at +{ep['since_start_s']:.2f} s for {ep['duration_s']:.2f} s: {ep['cause']}"
                     f" (ended: {ep['ended_by'] or 'end of log'})")
    rc = m.get("recorder")
    if rc and rc.get("dropped"):
        lines.append(f"  recorder dropped {rc['dropped']} records: {rc['dropped_by_topic']}")
    return "\n".join(lines)

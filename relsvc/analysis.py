"""Mission metrics from a relsvc MCAP log: the paper's Table 1 record plus what an operator
needs (saturation, failsafe episodes, loop timing, object-pose age, estimator health).

Errors are measured against the truth when the log has it (`/sim/truth`, recorded in dry runs
and simulations), else against the controller's own estimate (then `"error_source":
"estimate"`). Only ticks in the engaged state count for the tracking metrics. The dry run
prints exactly what `mission_metrics` computes from its log, so `relsvc analyze` on that log
reproduces the dry run's numbers.
"""
from __future__ import annotations

import math

import numpy as np

from relsvc.core.metrics import orientation_errors, table1_metrics
from relsvc.core.so3 import quat_to_R

TICK_TOPIC = "/relsvc/tick"
TRUTH_TOPIC = "/sim/truth"
EVENT_TOPIC = "/relsvc/event"
AXES = ("X", "Y", "Z", "K", "M", "N")

TRUTH_SCHEMA = {
    "title": "relsvc.SimTruth",
    "description": "The simulator's true vehicle and object state (dry runs only); daemon monotonic clock",
    "type": "object",
    "properties": {
        "t_ns": {"type": "integer"},
        "p_WB": {"type": "array"}, "q_WB": {"type": "array"}, "nu": {"type": "array"},
        "p_WC": {"type": "array"}, "q_WC": {"type": "array"},
    },
    "required": ["t_ns", "p_WB", "q_WB", "p_WC", "q_WC"],
}


def _pct(a, q):
    a = np.asarray([v for v in a if v is not None and math.isfinite(v)], float)
    return float(np.percentile(a, q)) if a.size else None


def _truth_arrays(truth: list) -> dict | None:
    if not truth:
        return None
    truth = sorted(truth, key=lambda r: r["t_ns"])
    return {"t": np.array([r["t_ns"] for r in truth], float) * 1e-9,
            "p_WB": np.array([r["p_WB"] for r in truth], float),
            "q_WB": np.array([r["q_WB"] for r in truth], float),
            "p_WC": np.array([r["p_WC"] for r in truth], float),
            "q_WC": np.array([r["q_WC"] for r in truth], float)}


def _true_relative(tr: dict, t: float):
    """P and R_CB of the true motion at time t: positions interpolated linearly, attitudes
    from the nearest truth sample (100 Hz: at most 5 ms away)."""
    ts = tr["t"]
    i = int(np.clip(np.searchsorted(ts, t), 1, len(ts) - 1))
    a = 0.0 if ts[i] == ts[i - 1] else float(np.clip((t - ts[i - 1]) / (ts[i] - ts[i - 1]), 0.0, 1.0))
    j = i if a >= 0.5 else i - 1
    p_WB = tr["p_WB"][i - 1] + a * (tr["p_WB"][i] - tr["p_WB"][i - 1])
    p_WC = tr["p_WC"][i - 1] + a * (tr["p_WC"][i] - tr["p_WC"][i - 1])
    R_WB, R_WC = quat_to_R(tr["q_WB"][j]), quat_to_R(tr["q_WC"][j])
    return R_WC.T @ (p_WB - p_WC), R_WC.T @ R_WB


def failsafe_episodes(ticks: list) -> list:
    """Contiguous runs of the failsafe state: start, duration and the cause the daemon gave."""
    out, cur = [], None
    period = _period_s(ticks)
    for r in ticks:
        if r["state"] == "failsafe":
            if cur is None:
                cur = {"start_s": r["t_ns"] * 1e-9, "ticks": 0, "cause": r.get("reason")}
            cur["ticks"] += 1
        elif cur is not None:
            cur["duration_s"] = cur["ticks"] * period
            out.append(cur)
            cur = None
    if cur is not None:
        cur["duration_s"] = cur["ticks"] * period
        out.append(cur)
    return out


def _period_s(ticks: list) -> float:
    if len(ticks) < 2:
        return 0.01
    d = np.diff([r["deadline_ns"] for r in ticks])
    return float(np.median(d)) * 1e-9


def mission_metrics(ticks: list, truth: list | None = None, events: list | None = None) -> dict:
    """Table 1's record M over the engaged ticks plus the operator's figures."""
    eng = [r for r in ticks if r["state"] == "engaged" and "error_C" in r]
    if not eng:
        raise ValueError("the log has no engaged tick with a controller output: nothing to measure")
    dt = _period_s(ticks)
    tr = _truth_arrays(truth or [])
    pos_err, R_CB, R_d, tau = [], [], [], []
    for r in eng:
        P_d = np.asarray(r["reference"]["P_d"], float)
        if tr is not None:
            P, R = _true_relative(tr, r["t_ns"] * 1e-9)
        else:
            P, R = np.asarray(r["error_C"]["P"], float), np.asarray(r["error_C"]["R_CB"], float)
        pos_err.append(P - P_d)
        R_CB.append(R)
        R_d.append(np.asarray(r["reference"]["R_d"], float))
        tau.append(r["tau_req"])
    eul, ang = orientation_errors(np.array(R_CB), np.array(R_d))
    m = table1_metrics(np.array(pos_err), eul, ang, np.array(tau, float), dt)
    m["error_source"] = "truth" if tr is not None else "estimate"
    m["engaged_s"] = len(eng) * dt
    sat = [r["commands"]["saturated"] for r in eng if r.get("commands")]
    if sat:
        s = np.array(sat, bool)
        m["saturated_fraction"] = float(np.mean(s.any(axis=1)))
        m["saturated_by_axis"] = {a: float(v) for a, v in zip(AXES, s.mean(axis=0))}
    # loop figures over every tick the daemon ran
    lat = [abs(r["timing"]["lateness_us"]) for r in ticks]
    dl = np.array([r["deadline_ns"] for r in ticks], float)
    misses = int(np.sum(np.maximum(np.round(np.diff(dl) * 1e-9 / dt) - 1, 0))) if len(dl) > 1 else 0
    m["loop"] = {"period_jitter_p99_ms": _ms(_pct(lat, 99)), "deadline_misses": misses,
                 "tick_p50_us": _pct([r["timing"]["compute_us"] for r in ticks], 50),
                 "tick_p99_us": _pct([r["timing"]["compute_us"] for r in ticks], 99)}
    m["latency_ms"] = {"tick_to_send_p99": _ms(_pct([r["timing"].get("to_send_us") for r in eng], 99)),
                       "sample_age_p50": _ms(_pct([r["timing"].get("sample_age_us") for r in eng], 50)),
                       "sample_age_p99": _ms(_pct([r["timing"].get("sample_age_us") for r in eng], 99))}
    ages = [r["estimate"].get("pose_age_s") for r in eng if r.get("estimate")]
    m["object_pose_age_ms"] = {"p50": _ms(_pct(ages, 50), 1e3), "p99": _ms(_pct(ages, 99), 1e3)}
    m["failsafe_episodes"] = failsafe_episodes(ticks)
    if events is not None:
        m["events"] = len(events)
    return m


def _ms(v, scale=1e-3):
    return None if v is None else v * scale

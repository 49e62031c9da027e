"""The tick record of the MCAP log ("/relsvc/tick"), built in one place for every writer, and
the event record ("/relsvc/event").

The daemon (relsvc/service.py) and the offline runner's recorder (tools/logrun.py) describe a
tick with the same function, so the analysis and the replay read one format whoever wrote the
log, and the replay can rebuild the deterministic part of a record from its own step outputs
and compare it field by field with the logged one.

A record: seq, t_ns, deadline_ns, state, reason, reset (the controller state was replaced by
`disengaged_state` before this tick's step), inputs (the StepInputs given to step; encoded by
the recorder's writer thread with relsvc.logs.encode), reference, tau_req, tau_applied,
timing, and when present error_C (the controller's view), commands, estimate, guard (the
stability guard's scores and Mbar factors, its action on the tick it acted). The vectors
are the law's own float tuples (views.raw: no numpy array is made for the log), matrices as
three rows; numpy arrays where a caller gave arrays. The recorder encodes them on its thread.
"""
from __future__ import annotations

import math

from relsvc.core.so3 import quat_of9, r9
from relsvc.core.views import raw


def timing_record(now: float, deadline: float, t_computed: float, sent_at: float | None,
                  sample_t: float | None, cpu_s: float | None = None,
                  loop_sched: tuple | None = None) -> dict:
    """Loop timing of one tick [us]: lateness of the start against its deadline, compute time,
    tick start to the command's send, the age of the newest telemetry sample; and since the
    previous tick started, the process's CPU time (all its threads) and the loop thread's
    (time runnable but not run [s], wake-ups) (each absent where not measured: the offline
    runner, the first tick)."""
    rec = {"lateness_us": (now - deadline) * 1e6, "compute_us": (t_computed - now) * 1e6,
           "to_send_us": None if sent_at is None else (sent_at - now) * 1e6,
           "sample_age_us": None if sample_t is None else (now - sample_t) * 1e6}
    if cpu_s is not None:
        rec["cpu_us"] = cpu_s * 1e6
    if loop_sched is not None:
        rec["loop_waited_us"], rec["loop_wakeups"] = loop_sched[0] * 1e6, loop_sched[1]
    return rec


def _rows(R):
    """A 3x3 as three rows: a row-major 9-tuple split, an array as it is."""
    return (R[0:3], R[3:6], R[6:9]) if type(R) is tuple and len(R) == 9 else R


def tick_record(*, seq: int, t_ns: int, deadline_ns: int, state: str, reason: str, reset: bool,
                inputs, out, sent, sent_ok: bool, timing: dict) -> dict:
    """The tick record (what Foxglove's 3D view shows is derived from it: relsvc/logs/foxglove.py)."""
    ref = out.ref
    rec = {"seq": seq, "t_ns": t_ns, "deadline_ns": deadline_ns, "state": state,
           "reason": reason, "reset": reset, "inputs": inputs,
           "reference": {"t_ref": inputs.t_ref, "P_d": raw(ref, "P_d"), "R_d": _rows(raw(ref, "R_d")),
                         "v_d": raw(ref, "v_d")},
           "tau_req": raw(out, "tau_req"), "tau_applied": raw(out, "tau_applied"), "timing": timing}
    if out.terms is not None:
        terms, rel = out.terms, out.rel
        rec["error_C"] = {"Cx_e": raw(terms, "Cx_e"), "Cxdot_e": raw(terms, "Cxdot_e"), "P": raw(rel, "P"),
                          "R_CB": _rows(raw(rel, "R_CB"))}
    if out.commands is not None:
        c = out.commands
        rec["commands"] = {"manual": c.manual, "rc_pwm": c.rc_pwm, "motor_pwm": c.motor_pwm,
                           "saturated": c.saturated, "sent": sent, "sent_ok": sent_ok}
    g = out.guard
    if g is not None:
        # the stability guard's view: per axis its score and the Mbar factor in force next
        rec["guard"] = {"score": g.score, "scale": g.scale, "neutral": g.neutral}
        if g.action is not None:
            rec["guard"].update(action=g.action, axis=g.axis, message=g.message)
    est = out.estimate
    if est is not None:
        e = {"ready": est.ready,
             "pose_age_s": est.pose_age_s if math.isfinite(est.pose_age_s) else None,
             "pose_stale": est.pose_stale, "sigma_p_m": est.sigma_p_m}
        if est.ready:
            obj = est.obj
            p_WB, p_WC = raw(est, "p_WB"), raw(obj, "p_WC")
            e.update(p_WB=p_WB, q_WB=quat_of9(r9(raw(est, "R_WB"))), nu=raw(est, "nu"), p_WC=p_WC,
                     q_WC=quat_of9(r9(raw(obj, "R_WC"))), v_WC=raw(obj, "v_WC"), w_WC=raw(obj, "w_WC"))
        rec["estimate"] = e
    return rec


def event_record(kind: str, message: str, detail: dict | None, t_ns: int) -> dict:
    """The /relsvc/event record: t_ns on the monotonic clock, as the ticks'."""
    d = {"t_ns": int(t_ns), "kind": kind, "message": message}
    if detail:
        d["detail"] = detail
    return d

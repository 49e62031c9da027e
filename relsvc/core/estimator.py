"""Estimation for the relative TDC: what the law needs, from what a vehicle measures.

    update(params, state, t, attitude, position, poses, tau_prev, Mbar) -> (state, Estimate)

Pure (no clock, no I/O): the state is an immutable tuple tree, so the daemon, the offline
runner and the replay give the same answer for the same samples. One tick ties the parts
together (docs/estimator.md has the design and its measurements):
- sample checks (sample_checks.py): every sample that is malformed, non-finite, not a
  rotation, from the future, too old, or not newer than the newest accepted one of its stream
  is refused and counted (`rejections(state)`), never raised;
- the vehicle filter (vehicle_filter.py): twist, the acceleration of eq. (25), attitude and
  position from the telemetry and the applied wrench; a jump of the autopilot's estimate is
  taken at once and counted (`vehicle_jumps`); after an attitude jump the object restarts
  from its next pose (docs/safety.md);
- the object: a pose measured in {B} (the default) is placed in the vehicle's odometry frame
  with the vehicle's state at the instant it was measured (p_WC = p_odo(t_m) + R_WB(t_m) p_BC,
  R_WC = R_WB(t_m) R_BC, from a short tick history), so that slow errors of the vehicle's
  estimate move the object's the same way and cancel in the relative pose and twist the law
  uses (eq. 5-7); a pose in {W} is tracked in the same frame (W minus the position offset).
  The object model (wave_model.py; EstimatorParams.object_model for an offline one) predicts
  from the newest pose's stamp to the control instant;
- the pose gate (_gate, docs/pose_gate.md): every pose is tested against the object model's
  prediction with the model's own uncertainty; one it cannot explain is an outlier, counted
  and not fused, so the model stays with the stream it started on. Outliers beside that
  stream for pose_conflict_s, or instead of it for pose_lock_lost_s, are `Estimate.pose_fault`;
  a new track consistent with itself and alone for pose_reacquire_s is re-acquired;
- the output stage (_follow): the law gets a pose integrated from the velocity it also gets.
Gaps: the prediction stops advancing after max_coast_s (`pose_lost`), `pose_stale` after
stale_after_s.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Final, NamedTuple, Optional, Tuple, cast

from .estimator_params import (DEG, I9, Z3, Z6, AttSample, EstimatorParams, ObjectModel,  # noqa: F401
                               PosSample, Pred, twist_model, v6)
from .sample_checks import parse_attitude, parse_pose, parse_position, stamp
from .so3 import M9, V3, V6, exp9, log9, mm, mmt, mtv, mv, ortho9
from .vehicle_filter import (Hist, VehicleFilter, attitude_update, hist_at, new_vehicle, position_update,
                             vehicle_predict)
from .views import Estimate, ObjectF  # noqa: F401 (Estimate re-exported)
from .wave_model import ObjectWave, wave_new, wave_predict, wave_update

# (EstimatorParams and ObjectModel are re-exported: callers import the estimator from here)
Counts = Tuple[int, ...]
Out = Tuple[float, V3, V3, M9, V3]            # the output stage: (t, p, v, R, w)

STREAMS = ("attitude", "position", "pose")
REASONS = ("malformed", "nonfinite", "not_rotation", "future", "stale", "out_of_order", "outlier")
_NR: Final = len(REASONS)


class PoseLock(NamedTuple):
    """What the pose gate remembers about the poses it refused (the lock is the object model
    itself: it follows the stream it was initialised on)."""
    outliers: int            # refused by the gate, in all
    reacquired: int          # times the model restarted on a new track
    run: int                 # consecutive mutually consistent outliers since the last inlier
    t_out: float             # stamp of the newest outlier
    p_out: V3                # and its position in the tracking frame
    t_c0: float              # first outlier of the current episode (gaps < pose_conflict_gap_s)


_NO_LOCK: PoseLock = PoseLock(0, 0, 0, -math.inf, (0.0, 0.0, 0.0), -math.inf)


class EstimatorState(NamedTuple):
    t: float                 # last update instant
    veh: Optional[VehicleFilter]
    hist: Hist               # ((t, p_odo, R_WB, nu), ...) newest last
    obj: Optional[Any]       # the object model's state (ObjectWave, or an offline model's)
    t_pose: float            # newest accepted pose stamp
    counts: Counts           # rejections, len(STREAMS) * len(REASONS)
    accepted: Counts         # accepted samples per stream
    raw_att: Optional[AttSample]   # newest accepted samples (raw vehicle model)
    raw_pos: Optional[PosSample]
    out: Optional[Out] = None      # (t, p, v, R, w): the output stage's pose and its rates
    lock: PoseLock = _NO_LOCK      # the pose gate's memory
    jumps: Counts = (0, 0)         # the vehicle's telemetry jumps the filter restarted on (position, attitude)
    last_jump: Tuple[float, float] = (0.0, 0.0)   # the newest one's size: [m], [rad] (0: not that kind)


def initial_state(params: EstimatorParams | None = None) -> EstimatorState:
    return EstimatorState(-math.inf, None, (), None, -math.inf, (0,) * (len(STREAMS) * _NR),
                          (0,) * len(STREAMS), None, None)


def rejections(state: EstimatorState) -> dict[str, int]:
    """{'pose.stale': n, ...} for every stream and reason (zeros included)."""
    return {f"{s}.{r}": state.counts[i * _NR + j]
            for i, s in enumerate(STREAMS) for j, r in enumerate(REASONS)}


def accepted(state: EstimatorState) -> dict[str, int]:
    return dict(zip(STREAMS, state.accepted))


def pose_gate_counts(state: EstimatorState) -> dict[str, int]:
    """The pose gate's counters: outliers refused, re-acquisitions."""
    return {"outliers": state.lock.outliers, "reacquired": state.lock.reacquired}


def vehicle_jumps(state: EstimatorState) -> tuple[int, int]:
    """How many times the vehicle filter restarted on a jump of its telemetry: (position, attitude)."""
    j = state.jumps
    return (j[0], j[1])


def update(params: EstimatorParams, state: EstimatorState, t: float, attitude: Sequence[Any] = (),
           position: Sequence[Any] = (), poses: Sequence[Any] = (), tau_prev: Sequence[float] = Z6,
           Mbar: Sequence[float] = (10.0, 10.0, 10.0, 0.3, 0.3, 0.3),
           model_inertia: Optional[Sequence[float]] = None) -> tuple[EstimatorState, Estimate]:
    """One tick at controller time t with the samples that arrived since the last tick.

    tau_prev is the wrench that acted over the last period (tau(t-L) of eq. 25: after
    allocation and saturation), Mbar the law's diagonal inertia (eq. 12), model_inertia the
    twist filter's inertia for this tick in place of params.model_inertia (None: that)."""
    prm = params
    counts, acc = state.counts, state.accepted      # copied on the first change only
    t = float(t)
    tau = v6(tau_prev)
    if model_inertia is not None:
        Mb, qH = twist_model(prm, model_inertia)
    else:
        Mb, qH = prm.model if prm.model_inertia is not None else twist_model(prm, Mbar)
    model = prm.object_model
    raw = model is not None and model.raw
    veh, hist, obj, t_pose = state.veh, state.hist, state.obj, state.t_pose
    raw_att, raw_pos = state.raw_att, state.raw_pos
    Ts = 1.0 / prm.telemetry_rate_hz
    pW, RW, nu, off = Z3, I9, Z6, Z3      # the vehicle's pose and twist once v_ready

    # ---- vehicle --------------------------------------------------------------------------
    if prm.vehicle_model == "kf":
        if veh is None:
            veh = new_vehicle(t)
        veh = vehicle_predict(veh, t, tau, Mb, qH)
        if veh.t != t:
            veh = VehicleFilter(t, veh.nu, veh.H, veh.P, veh.R, veh.bg, veh.p_odo, veh.off, veh.t_att,
                                veh.t_pos, veh.have_att, veh.have_vel, veh.nu_dot)
    jumps, last_jump = state.jumps, state.last_jump
    veh, raw_att, _, hist, counts, acc, turn = _vehicle_stream(
        0, attitude, veh, raw_att, None, hist, counts, acc, t, prm, Ts, Mb)
    veh, _, raw_pos, hist, counts, acc, shift = _vehicle_stream(
        1, position, veh, None, raw_pos, hist, counts, acc, t, prm, Ts, Mb)
    out_prev = state.out
    if shift > 0.0 or turn > 0.0:
        jumps = (jumps[0] + (1 if shift > 0.0 else 0), jumps[1] + (1 if turn > 0.0 else 0))
        last_jump = (shift, turn)
        if turn > 0.0:
            # the object was placed in W with the old attitude: it restarts from its next pose
            obj, out_prev = None, None

    if veh is not None:
        v_ready = veh.have_att and veh.have_vel
        if v_ready:
            # eq. (25)'s acceleration: the model's, with the H that includes this tick's data
            Hv = veh.H
            nd = ((tau[0] - Hv[0]) / Mb[0], (tau[1] - Hv[1]) / Mb[1], (tau[2] - Hv[2]) / Mb[2],
                  (tau[3] - Hv[3]) / Mb[3], (tau[4] - Hv[4]) / Mb[4], (tau[5] - Hv[5]) / Mb[5])
            if nd != veh.nu_dot:
                veh = VehicleFilter(veh.t, veh.nu, veh.H, veh.P, veh.R, veh.bg, veh.p_odo, veh.off, veh.t_att,
                                    veh.t_pos, veh.have_att, veh.have_vel, nd)
            pW, RW, nu = veh.p_odo, veh.R, veh.nu
            n = prm.history_len
            hist = (hist if len(hist) < n else hist[len(hist) + 1 - n:]) + ((t, pW, RW, nu),)
            off = veh.off
    else:
        v_ready = raw_att is not None and raw_pos is not None
        if v_ready:
            assert raw_att is not None and raw_pos is not None
            RW = raw_att[1]
            pW = raw_pos[1]
            vB, wB = mtv(RW, raw_pos[2]), raw_att[2]
            nu = (vB[0], vB[1], vB[2], wB[0], wB[1], wB[2])
            off = Z3

    # ---- object ---------------------------------------------------------------------------
    lock = state.lock
    for s in (sorted(poses, key=stamp) if len(poses) > 1 else poses):
        r, f = parse_pose(s, t, t_pose, prm)
        if r >= 0 or f is None:
            counts = _bump(counts, 2 * _NR + r)
            continue
        if not v_ready and f[1] == "body":
            continue                  # no vehicle pose yet to place it in W: not a bad sample
        acc = _bump(acc, 2)
        t_m, frame, p_m, R_m = f
        slack_p, slack_r = 0.0, 0.0       # the gate's allowance for the stamp's timing
        if frame == "body":
            if raw or veh is None:
                pv, Rv = pW, RW       # raw: as if the late sample were measured now
            else:
                pv, Rv, nv = hist_at(hist, t_m, (t, pW, RW, nu))
                w_ = math.sqrt(nv[3] * nv[3] + nv[4] * nv[4] + nv[5] * nv[5])
                v_ = (math.sqrt(nv[0] * nv[0] + nv[1] * nv[1] + nv[2] * nv[2])
                      + w_ * math.sqrt(p_m[0] * p_m[0] + p_m[1] * p_m[1] + p_m[2] * p_m[2]))
                slack_p, slack_r = (v_ * prm.pose_gate_timing_s) ** 2, (w_ * prm.pose_gate_timing_s) ** 2
            Rp = mv(Rv, p_m)
            pw = (pv[0] + Rp[0], pv[1] + Rp[1], pv[2] + Rp[2])
            Rw = mm(Rv, R_m)
        else:
            # tracked in the odometry frame like everything else: W minus the offset
            o_ = off if v_ready else Z3
            pw = (p_m[0] - o_[0], p_m[1] - o_[1], p_m[2] - o_[2])
            Rw = R_m
        if obj is not None and prm.pose_gate > 0.0 and not raw \
                and not _gate(prm, obj, t_m, pw, Rw, slack_p, slack_r):
            lock = _outlier(lock, t_m, pw, prm)
            counts = _bump(counts, 2 * _NR + _NR - 1)
            if not (lock.run >= prm.pose_reacquire_n and t_m - t_pose >= prm.pose_reacquire_s):
                continue
            # a new track, consistent with itself, and none of the old one for that long: the
            # object really moved (or the locked stream is gone): start over on it
            obj = None
            lock = PoseLock(lock.outliers, lock.reacquired + 1, 0, -math.inf, Z3, -math.inf)
        elif lock.run:
            lock = PoseLock(lock.outliers, lock.reacquired, 0, lock.t_out, lock.p_out, lock.t_c0)
        if model is None:
            obj = wave_new(t_m, pw, Rw, prm) if obj is None else wave_update(cast(ObjectWave, obj), t_m, pw, Rw, prm)
        else:
            obj = model.new(t_m, pw, Rw, prm) if obj is None else model.update(obj, t_m, pw, Rw, prm)
        t_pose = t_m

    age = t - t_pose
    if not (v_ready and obj is not None):
        new_state = EstimatorState(t, veh, hist, obj, t_pose, counts, acc, raw_att, raw_pos, out_prev, lock,
                                   jumps, last_jump)
        # the vehicle alone may be ready (no pose yet): say what is known
        if v_ready:
            return new_state, Estimate(False, (pW[0] + off[0], pW[1] + off[1], pW[2] + off[2]), RW, nu,
                                        None if veh is None else veh.nu_dot, None, age, True,
                                        age > prm.max_coast_s, math.inf, math.inf,
                                        None if veh is None else veh.H)
        return new_state, Estimate(False, None, None, None, None, None, age, True, age > prm.max_coast_s,
                                    math.inf, math.inf, None)
    p, v, a, R, w, dw, sp, sr = _predict(prm, obj, t)
    out = out_prev
    if not raw and (prm.output_tau_s > 0.0 or (prm.output_tau_pos_s or 0.0) > 0.0):
        tp = prm.output_tau_s if prm.output_tau_pos_s is None else prm.output_tau_pos_s
        out = _follow(out_prev, t, p, v, R, w, prm.output_tau_s, tp)
        _, p, v, R, w = out
    new_state = EstimatorState(t, veh, hist, obj, t_pose, counts, acc, raw_att, raw_pos, out, lock, jumps, last_jump)
    pC, pB = (p[0] + off[0], p[1] + off[1], p[2] + off[2]), (pW[0] + off[0], pW[1] + off[1], pW[2] + off[2])
    of = ObjectF(pC, R, v, a, w, dw)
    ndo = veh.nu_dot if veh is not None else None
    return new_state, Estimate(True, pB, RW, nu, ndo, of.motion(), age, age > prm.stale_after_s,
                                age > prm.max_coast_s, sp, sr, veh.H if veh is not None else None,
                                (pB, RW, nu, ndo, of), _pose_fault(prm, lock, t, t_pose))


def _predict(prm: EstimatorParams, obj: Any, t: float) -> Pred:
    """The object model's prediction at t with its 1-sigma uncertainties."""
    model = prm.object_model
    if model is None:
        return wave_predict(cast(ObjectWave, obj), t, prm)
    return model.predict(obj, t, prm)


def _gate(prm: EstimatorParams, obj: Any, t_m: float, p_m: V3, R_m: M9,
          slack_p: float = 0.0, slack_r: float = 0.0) -> bool:
    """The innovation test: can the object model explain this pose (in the tracking frame)?
    slack_p, slack_r: variances the placement adds (the stamp's timing)."""
    p, _, _, R, _, _, sp, sr = _predict(prm, obj, t_m)
    fp, fr = prm.pose_gate_floor_m, prm.pose_gate_floor_deg * DEG
    Sp = sp * sp + prm.pose_position_noise_m ** 2 + fp * fp + slack_p
    Sr = sr * sr + (prm.pose_angle_noise_deg * DEG) ** 2 + fr * fr + slack_r
    ex, ey, ez = p_m[0] - p[0], p_m[1] - p[1], p_m[2] - p[2]
    d = log9(mmt(R_m, R))
    d2 = (ex * ex + ey * ey + ez * ez) / Sp + (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]) / Sr
    return d2 <= prm.pose_gate         # (a NaN fails it)


def _outlier(lock: PoseLock, t_m: float, p: V3, prm: EstimatorParams) -> PoseLock:
    """The lock's memory after an outlier at t_m (position p in the tracking frame)."""
    q = lock.p_out
    step = math.sqrt((p[0] - q[0]) ** 2 + (p[1] - q[1]) ** 2 + (p[2] - q[2]) ** 2)
    run = lock.run + 1 if lock.run > 0 and step <= prm.pose_reacquire_step_m else 1
    t_c0 = lock.t_c0 if t_m - lock.t_out <= prm.pose_conflict_gap_s else t_m
    return PoseLock(lock.outliers + 1, lock.reacquired, run, t_m, p, t_c0)


def _pose_fault(prm: EstimatorParams, lock: PoseLock, t: float, t_pose: float) -> str:
    """Why the object estimate cannot be trusted although it is fresh ("" when it can): poses
    the model cannot explain keep coming beside the locked stream, or instead of it."""
    if lock.t_out > t_pose and t - t_pose > prm.pose_lock_lost_s:
        return (f"object lock lost: {t - t_pose:.2f} s without a pose consistent with the track, "
                f"{lock.run} outliers in a row")
    if (t - lock.t_out <= prm.pose_conflict_gap_s and lock.t_out - lock.t_c0 >= prm.pose_conflict_s
            and t_pose > lock.t_c0):
        return (f"object pose conflict: poses beside the locked stream that the object model cannot "
                f"explain for {lock.t_out - lock.t_c0:.2f} s ({lock.outliers} outliers): another "
                "publisher, frame id or key?")
    return ""


def _follow(out: Out | None, t: float, p_f: V3, v_f: V3, R_f: M9, w_f: V3, tau: float, tau_p: float) -> Out:
    """The output stage. A filter corrects its pose in jumps at each measurement, and its
    velocity is not the derivative of the pose it reports; the law (eq. 27) then sees a
    velocity error that is not the rate of its position error, and with KP = 9, KD = 12 a slow
    velocity error e_v leaves KD/KP e_v = 1.33 s * e_v of position error (what it cost:
    docs/estimator.md, "The output stage"). So the law gets a pose that is integrated from the
    velocity it also gets (forward Euler at the tick, as the law's own discretisation), steered
    to the filter's pose with time constant tau:
        p_o(t) = p_o(t-dt) + dt v_o(t-dt),   v_o(t) = v_f(t) + (p_f(t) - p_o(t)) / tau
        R_o(t) = exp(dt w_o(t-dt)) R_o(t-dt), w_o(t) = w_f(t) + log(R_f(t) R_o(t)^T) / tau
    """
    if out is None or not t > out[0]:
        if out is not None and t == out[0]:
            return out
        return (t, p_f, v_f, R_f, w_f)
    t0, p0, v0, R0, w0 = out
    dt = t - t0
    if dt > 4.0 * max(tau, tau_p):       # a long stall of the loop: restart on the filter
        return (t, p_f, v_f, R_f, w_f)
    if tau_p > 0.0:
        po = (p0[0] + dt * v0[0], p0[1] + dt * v0[1], p0[2] + dt * v0[2])
        k = 1.0 / tau_p
        vo = (v_f[0] + k * (p_f[0] - po[0]), v_f[1] + k * (p_f[1] - po[1]), v_f[2] + k * (p_f[2] - po[2]))
    else:
        po, vo = p_f, v_f
    if not tau > 0.0:
        return (t, po, vo, R_f, w_f)
    Ro = mm(exp9(dt * w0[0], dt * w0[1], dt * w0[2]), R0)
    k = 1.0 / tau
    d = log9(mmt(R_f, Ro))
    wo = (w_f[0] + k * d[0], w_f[1] + k * d[1], w_f[2] + k * d[2])
    return (t, po, vo, ortho9(Ro), wo)


def _vehicle_stream(k: int, samples: Sequence[Any], veh: VehicleFilter | None, raw_att: AttSample | None,
                    raw_pos: PosSample | None, hist: Hist, counts: Counts, acc: Counts, t: float,
                    prm: EstimatorParams, Ts: float, Mb: V6
                    ) -> tuple[VehicleFilter | None, AttSample | None, PosSample | None, Hist, Counts, Counts,
                               float]:
    """Stream k's samples (0 attitude, 1 position) in stamp order: refused ones counted,
    accepted ones applied to the vehicle filter (or kept as the raw newest without one).
    Returns (veh, raw_att, raw_pos, hist, counts, acc, jump): jump is the largest jump of the
    telemetry the filter restarted on (0.0: none)."""
    jump = 0.0
    if veh is not None:
        t_last = veh.t_att if k == 0 else veh.t_pos
    else:
        raw_t = (raw_att[0] if raw_att else -math.inf) if k == 0 else (raw_pos[0] if raw_pos else -math.inf)
        t_last = raw_t
    for s in (sorted(samples, key=stamp) if len(samples) > 1 else samples):
        fa: AttSample | None = None
        fp: PosSample | None = None
        if k == 0:
            r, fa = parse_attitude(s, t, t_last, prm)
        else:
            r, fp = parse_position(s, t, t_last, prm)
        if r >= 0:
            counts = _bump(counts, k * _NR + r)
            continue
        acc = _bump(acc, k)
        if fa is not None:
            t_s = fa[0]
            if veh is not None:
                dt_s = min(max(t_s - veh.t_att, 0.0), 0.2) if veh.have_att else Ts
                veh, hist, j = attitude_update(veh, prm, t_s, fa[1], fa[2], hist, dt_s, Mb)
                jump = max(jump, j)
            else:
                raw_att = fa
        elif fp is not None:
            t_s = fp[0]
            if veh is not None:
                dt_s = min(max(t_s - veh.t_pos, 0.0), 0.2) if veh.have_vel else Ts
                veh, hist, j = position_update(veh, prm, t_s, fp[1], fp[2], hist, dt_s, Mb)
                jump = max(jump, j)
            else:
                raw_pos = fp
        else:
            continue                # (an accepted sample always has its fields)
        t_last = t_s
    return veh, raw_att, raw_pos, hist, counts, acc, jump


def _bump(counts: Counts, i: int) -> Counts:
    return counts[:i] + (counts[i] + 1,) + counts[i + 1:]

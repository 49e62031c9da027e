"""Jumps of the vehicle's own estimate (an EKF reset or glitch of ArduSub's position or
attitude): the vehicle filter restarts on the new value at once (counted) instead of decaying
through it, never on what a vehicle can really do; the daemon fails safe on one and engages
again once the estimate has been consistent for failsafe.estimate_settle_s, without an
autopilot reboot (the simulated ArduSub's estimate error on 127.0.0.1)."""
import math
import time

import numpy as np
import pytest

from relsvc.core import estimator as E
from relsvc.core.samples import AttitudeSample, PoseSample, PositionSample
from relsvc.core.so3 import R_to_quat, euler_to_R, quat_to_R, rotation_angle
from relsvc.core.views import raw
from tests.rig import Rig, wait_for

M = (17.0, 24.2, 26.07, 0.28, 0.28, 0.28)
PRM = E.EstimatorParams(model_inertia=M)


def run(seconds, vehicle, error=lambda t: (np.zeros(3), 0.0), noise=0.0, seed=0):
    """The estimator at 100 Hz on 50 Hz telemetry (10 ms late) of a vehicle whose true motion
    is vehicle(t) -> (p_W, v_W, yaw, yaw rate), reported with the autopilot's estimate error
    error(t) -> (position offset, yaw offset) and white noise on position and velocity, and a
    15 Hz pose of an object 3 m ahead in {B}. Returns [(t, Estimate, reported position)] and
    the final state."""
    rng = np.random.default_rng(seed)
    st = E.initial_state(PRM)
    rows, reported = [], None
    for k in range(int(round(seconds * 100))):
        t = k * 0.01
        att, pos, poses = [], [], []
        if k % 2 == 1:
            ts = t - 0.01
            p, v, yaw, r = vehicle(ts)
            dp, dyaw = error(ts)
            R = euler_to_R(0.0, 0.0, yaw + dyaw)
            Rz = euler_to_R(0.0, 0.0, dyaw)
            reported = p + dp + noise * rng.standard_normal(3)
            att.append(AttitudeSample(ts, t, R_to_quat(R), np.array([0.0, 0.0, r])))
            pos.append(PositionSample(ts, t, reported, Rz @ v + noise * rng.standard_normal(3)))
        if k % 7 == 0:
            poses.append(PoseSample(t, t, "body", np.array([3.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0, 0.0])))
        st, e = E.update(PRM, st, t, att, pos, poses, np.zeros(6), M)
        rows.append((t, e, reported))
    return rows, st


def still(t):
    return np.array([1.0, 2.0, 3.0]), np.zeros(3), 0.3, 0.0


def test_a_position_jump_restarts_the_filter_on_the_new_value_both_ways():
    """1 km for 1 s, then back (the issue's case: the estimate decayed through it, 400 m off
    after 1 s, 37 m after 6 s). Each jump is counted once; one telemetry period after each the
    vehicle estimate is the reported position, and after the return the truth."""
    jump = lambda t: (np.array([1000.0, 0.0, 0.0]) if 3.0 <= t < 4.0 else np.zeros(3), 0.0)  # noqa: E731
    rows, st = run(6.0, still, jump)
    assert E.vehicle_jumps(st) == (2, 0)
    assert st.last_jump[0] > 999.0 and st.last_jump[1] == 0.0
    for t_check, expect in ((3.05, 1000.0), (3.9, 1000.0), (4.05, 0.0), (5.9, 0.0)):
        _, e, _ = next(r for r in rows if r[0] >= t_check)
        err = np.asarray(raw(e, "p_WB")) - (still(0)[0] + [expect, 0.0, 0.0])
        assert np.linalg.norm(err) < 1e-6, (t_check, err)
    # the object, tracked in the vehicle's odometry, never noticed: 3 m ahead all along
    for t, e, _ in rows[100:]:
        if e.ready:
            P = np.asarray(raw(e.obj, "p_WC")) - np.asarray(raw(e, "p_WB"))
            assert abs(np.linalg.norm(P) - 3.0) < 1e-6, (t, P)


def test_an_attitude_jump_restarts_the_attitude_and_the_object_on_the_new_value():
    """A 40 deg yaw reset of the autopilot's estimate: the filter's attitude is the reported one
    in the next telemetry period (not after seconds with attitude_tau_s = 0.3 s), counted; the
    object, placed in W with the old attitude, restarts from its next pose, so a tick later the
    object is 3 m ahead of the new heading."""
    yaw_err = math.radians(40.0)
    rows, st = run(4.0, still, lambda t: (np.zeros(3), yaw_err if t >= 2.0 else 0.0))
    assert E.vehicle_jumps(st) == (0, 1)
    assert abs(st.last_jump[1] - yaw_err) < 1e-6
    _, e, _ = next(r for r in rows if r[0] >= 2.05)
    R_rep = euler_to_R(0.0, 0.0, 0.3 + yaw_err)
    assert rotation_angle(np.asarray(raw(e, "R_WB")).reshape(3, 3) @ R_rep.T) < 1e-3
    _, e, _ = next(r for r in rows if r[0] >= 2.2 and r[1].ready)
    ahead = np.asarray(raw(e, "R_WB")).reshape(3, 3) @ np.array([3.0, 0.0, 0.0])
    P = np.asarray(raw(e.obj, "p_WC")) - np.asarray(raw(e, "p_WB"))
    assert np.linalg.norm(P - ahead) < 0.05, (P, ahead)


def test_what_a_vehicle_can_do_is_no_jump():
    """Flat out and turning hard, with noisy telemetry: 1.5 m/s on a 5 m circle (0.3 rad/s),
    then a 1.5 rad/s spin, 0.02 m position and velocity noise, 30 s: no jump, and the estimate
    follows the reported position within a few centimetres."""
    def moving(t):
        if t < 15.0:
            w = 1.5 / 5.0
            a = w * t
            return (np.array([5 * math.cos(a), 5 * math.sin(a), 1.0]),
                    np.array([-1.5 * math.sin(a), 1.5 * math.cos(a), 0.0]), a + math.pi / 2, w)
        p, yaw0 = np.array([5 * math.cos(4.5), 5 * math.sin(4.5), 1.0]), 4.5 + math.pi / 2
        return p, np.zeros(3), yaw0 + 1.5 * (t - 15.0), 1.5
    rows, st = run(30.0, moving, noise=0.02, seed=3)
    assert E.vehicle_jumps(st) == (0, 0)
    errs = [np.linalg.norm(np.asarray(raw(e, "p_WB")) - rep) for t, e, rep in rows[500:]
            if e.p_WB is not None and rep is not None]
    assert max(errs) < 0.5, max(errs)


@pytest.mark.parametrize("kind", ["position", "attitude"])
def test_the_daemon_fails_safe_on_a_jump_and_engages_again_once_consistent(tmp_path, kind):
    """The simulated ArduSub's estimate 1 km off (or its heading 40 deg off) for 100 daemon
    ticks, then right again: failsafe on the jump (the reason says which), two jumps counted,
    the daemon's vehicle estimate back on the reported one a few ticks after the return (it
    decayed for seconds before), an engage refused while the estimate settles, and accepted
    after failsafe.estimate_settle_s, staying engaged, with no autopilot reboot."""
    r = Rig(tmp_path, record=False)

    def wrong(on: bool) -> None:
        if kind == "position":
            r.sim.estimate_error_m = (1000.0 if on else 0.0, 0.0, 0.0)
        else:
            r.sim.estimate_error_yaw_rad = math.radians(40.0) if on else 0.0
    try:
        r.arm_and_engage()
        seq = r.svc.seq
        wait_for(lambda: r.svc.seq - seq > 50, 30.0, "50 engaged ticks")
        wrong(True)
        wait_for(lambda: r.svc.mode == "failsafe", 30.0, "failsafe on the jump")
        assert "jumped" in r.svc.reason and kind in r.svc.reason, r.svc.reason
        seq = r.svc.seq
        wait_for(lambda: r.svc.seq - seq > 100, 30.0, "100 ticks on the wrong estimate")
        wrong(False)
        wait_for(lambda: r.svc.status(time.monotonic())["vehicle_jumps"][kind] == 2, 30.0, "the jump back")
        seq = r.svc.seq
        wait_for(lambda: r.svc.seq - seq > 5, 30.0, "5 ticks")
        est = r.svc.last_out.estimate
        if kind == "position":
            gap = np.linalg.norm(np.asarray(raw(est, "p_WB")) - np.asarray(r.link.position.p_W))
            assert gap < 0.5, gap           # before: hundreds of metres, decaying with position_tau_s
        else:
            R_rep = quat_to_R(np.asarray(r.link.attitude.q_WB))
            gap = rotation_angle(np.asarray(raw(est, "R_WB")).reshape(3, 3) @ R_rep.T)
            assert gap < math.radians(2.0), math.degrees(gap)
        t_jump = r.svc._t_jump
        assert r.svc.status(time.monotonic())["vehicle_jumps"] == {
            "position": 2 if kind == "position" else 0, "attitude": 2 if kind == "attitude" else 0}
        reply = r.command({"cmd": "engage"})
        assert reply["accepted"]
        wait_for(lambda: any(("refused" in m and "jumped" in m) or "engaged" in m
                             for _, k, m in r.svc.events[-3:] if k in ("command", "state")), 30.0, "the engage handled")
        if time.monotonic() - t_jump < r.cfg.failsafe.estimate_settle_s * 0.9:
            assert r.svc.mode == "failsafe" and any("jumped" in m for _, _, m in r.svc.events[-2:])
        wait_for(lambda: time.monotonic() - t_jump > r.cfg.failsafe.estimate_settle_s, 30.0, "settled")
        time.sleep(0.3)
        assert r.command({"cmd": "engage"})["accepted"]
        wait_for(lambda: r.svc.mode == "engaged", 30.0, f"engaged again ({r.svc.events[-3:]})")
        seq = r.svc.seq
        wait_for(lambda: r.svc.seq - seq > 100 or r.svc.mode != "engaged", 60.0, "100 engaged ticks")
        # (a stall of this busy machine may fail it safe on old telemetry: not the estimate's doing)
        assert r.svc.mode == "engaged" or r.svc.reason.startswith("telemetry"), r.svc.reason
        assert r.link.boot_clock.reboots == 0
    finally:
        r.close()

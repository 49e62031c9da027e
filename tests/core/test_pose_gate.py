"""The estimator's pose gate (relsvc/core/estimator.py, _gate): poses the object model cannot
explain are counted and not fused; a second stream does not move the estimate; a persistent
conflict or a lost lock is a fault; a real jump of the object is re-acquired."""
from __future__ import annotations

import numpy as np

from relsvc.core import estimator as E
from relsvc.core.samples import PoseSample
from relsvc.core.so3 import R_to_quat
from tests.core.test_estimator import M, OBJ, P_WB, R_WB, errors, feed

OFFSET = np.array([1.6, -1.2, 1.0])       # 2.2 m: the second stream was 2-2.6 m away


def _shifted(tm: float, t: float, offset=OFFSET) -> PoseSample:
    """A well-formed pose (body frame) of an object displaced by `offset` in W."""
    m = OBJ.motion(tm)
    return PoseSample(tm, t, "body", R_WB.T @ (m.p_WC + offset - P_WB), R_to_quat(R_WB.T @ m.R_WC))


def _second_stream(start: float, stop: float = 1e9, offset=OFFSET, every: int = 7, phase: int = 3):
    """extra() for feed: a 15 Hz stream between start and stop, 50 ms late like the true one."""
    def extra(k, t):
        kt = k - 5
        tm = kt * 0.01
        if kt >= 0 and kt % every == phase and start <= tm < stop:
            yield "pose", _shifted(tm, t, offset)
    return extra


def _prm(**kw):
    return E.EstimatorParams(model_inertia=M, **kw)


def test_real_noisy_poses_pass_the_gate():
    _, st = feed(_prm(), 30.0, pose_noise=(0.01, 0.5), seed=3)
    assert E.pose_gate_counts(st) == {"outliers": 0, "reacquired": 0}
    assert E.rejections(st)["pose.outlier"] == 0


def test_a_second_stream_is_counted_never_fused_and_a_persistent_one_is_a_conflict():
    prm = _prm()
    clean, _ = feed(prm, 20.0)
    out, st = feed(prm, 20.0, extra=_second_stream(10.0))
    # the estimate is the true stream's alone, to the last bit
    for (t, a), (_, b) in zip(clean, out):
        if a.ready:
            np.testing.assert_array_equal(a.obj.p_WC, b.obj.p_WC)
    assert errors(out, 10.0)[:, 0].max() < 0.005
    n_false = sum(1 for k in range(5, 2000) if (k - 5) % 7 == 3 and 10.0 <= (k - 5) * 0.01 < 20.0 - 0.05)
    assert E.pose_gate_counts(st)["outliers"] == n_false
    assert E.accepted(st)["pose"] == E.accepted(feed(prm, 20.0)[1])["pose"] + n_false
    by_t = {round(t, 2): e for t, e in out}
    assert by_t[10.5].pose_fault == ""                       # not yet persistent
    assert "conflict" in by_t[11.5].pose_fault and "conflict" in by_t[19.9].pose_fault
    assert not by_t[19.9].pose_stale                         # the true stream still arrives


def test_an_isolated_wrong_pose_is_an_outlier_not_a_fault():
    out, st = feed(_prm(), 15.0, extra=_second_stream(10.0, 10.3))
    assert E.pose_gate_counts(st)["outliers"] == sum(1 for kt in range(1000, 1030) if kt % 7 == 3) == 4
    assert all(e.pose_fault == "" for _, e in out)
    assert errors(out, 10.0)[:, 0].max() < 0.005


def test_a_real_jump_is_a_lost_lock_then_reacquired():
    # the object jumps 2.2 m at 10 s (only the displaced poses arrive from then on)
    prm = _prm()
    out, st = feed(prm, 16.0, gap=(10.0, 1e9), extra=_second_stream(10.0, phase=0))
    by_t = {round(t, 2): e for t, e in out}
    assert by_t[10.4].pose_fault == ""
    assert "lock lost" in by_t[10.7].pose_fault               # after pose_lock_lost_s
    assert E.pose_gate_counts(st)["reacquired"] == 1
    # re-initialised on the new track once pose_reacquire_s passed without an inlier
    # (the last true pose was measured at 9.94 s and arrived 50 ms later)
    t_re = min(t for t, e in out if t > 10.7 and e.pose_fault == "")
    assert 9.94 + prm.pose_reacquire_s <= t_re < 9.94 + prm.pose_reacquire_s + 0.2
    t, e = out[-1]
    m = OBJ.motion(t)
    assert np.linalg.norm(e.obj.p_WC - (m.p_WC + OFFSET)) < 0.01 and e.pose_fault == ""


def test_two_inconsistent_impostors_are_never_reacquired():
    # the true stream stops at 10 s; two streams on either side take over, alternating
    prm = _prm()
    two = _second_stream(10.0, phase=0), _second_stream(10.0, offset=-OFFSET, phase=3)
    out, st = feed(prm, 14.0, gap=(10.0, 1e9), extra=lambda k, t: [*two[0](k, t), *two[1](k, t)])
    assert E.pose_gate_counts(st)["reacquired"] == 0
    assert all("lock lost" in e.pose_fault for t, e in out if t >= 10.7)


def test_gate_params_are_checked():
    import pytest
    for kw in ({"pose_gate": -1.0}, {"pose_reacquire_n": 0}, {"pose_reacquire_s": 0.4},
               {"pose_gate_floor_m": float("nan")}):
        with pytest.raises(ValueError, match="estimator.pose_"):
            E.EstimatorParams(**kw)

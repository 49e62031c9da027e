"""relsvc.core.estimator against known motions: convergence to the true twist and
accelerations, latency compensation, coasting through a gap, refusal of bad samples, the
no-lag property of the vehicle filter, and bit-for-bit reproducibility of the sensing chain."""
import math
import sys

import numpy as np
import pytest

from relsvc.core import estimator as E
from relsvc.core.wave_model import fpf, wave_F, wave_Q
from relsvc.core.samples import AttitudeSample, PoseSample, PositionSample
from relsvc.core.so3 import R_to_quat, euler_to_R, exp_so3, log_so3, rotation_angle
from sim.object_models import KF, POLY, KfParams, PolyParams, raw_estimator
from sim.ocean import DriftingObject

M = (17.0, 24.2, 26.07, 0.28, 0.28, 0.28)      # the Wu BlueROV2's M diagonal (sim/vehicle.py)
OBJ = DriftingObject()                          # the paper's object: drift, sink, heave, rock
P_WB = np.array([3.0, -1.0, 1.0])
R_WB = euler_to_R(0.05, -0.03, 1.2)


def feed(prm, seconds, frame="body", pose_noise=(0.0, 0.0), latency=0.05, gap=None, seed=0,
         extra=None, start_state=None):
    """A still vehicle (exact 50 Hz telemetry, 10 ms late) watching OBJ through a 15 Hz
    recognition module. Returns [(t, Estimate)] for every tick and the final state."""
    rng = np.random.default_rng(seed)
    st = E.initial_state(prm) if start_state is None else start_state
    out = []
    for k in range(int(round(seconds * 100))):
        t = k * 0.01
        att, pos, poses = [], [], []
        if k % 2 == 1:
            att.append(AttitudeSample(t - 0.01, t, R_to_quat(R_WB), np.zeros(3)))
            pos.append(PositionSample(t - 0.01, t, P_WB, np.zeros(3)))
        kt = k - int(round(latency * 100))          # the pose measured `latency` ago
        tm = kt * 0.01
        if kt >= 0 and kt % 7 == 0 and not (gap and gap[0] <= tm < gap[1]):
            m = OBJ.motion(tm)
            R = exp_so3(math.radians(pose_noise[1]) * rng.standard_normal(3))
            if frame == "body":
                p, Rm = R_WB.T @ (m.p_WC - P_WB), R @ R_WB.T @ m.R_WC
            else:
                p, Rm = m.p_WC.copy(), R @ m.R_WC
            poses.append(PoseSample(tm, t, frame, p + pose_noise[0] * rng.standard_normal(3), R_to_quat(Rm)))
        if extra:
            for kind, s in extra(k, t):
                {"att": att, "pos": pos, "pose": poses}[kind].append(s)
        st, e = E.update(prm, st, t, att, pos, poses, np.zeros(6), M)
        out.append((t, e))
    return out, st


def errors(out, t_from):
    rows = []
    for t, e in out:
        if t >= t_from and e.ready:
            m, o = OBJ.motion(t), e.obj
            rows.append([np.linalg.norm(o.p_WC - m.p_WC), np.linalg.norm(o.v_WC - m.v_WC),
                         np.linalg.norm(o.a_WC - m.a_WC), rotation_angle(o.R_WC @ m.R_WC.T),
                         np.linalg.norm(o.w_WC - m.w_WC), np.linalg.norm(o.dw_WC - m.dw_WC)])
    return np.array(rows)


@pytest.mark.parametrize("model", ["wave", "kf", "poly"])
@pytest.mark.parametrize("frame", ["body", "world"])
def test_object_converges_to_the_true_motion(model, frame):
    # Noise-free 15 Hz poses, 50 ms late. OBJ's motion: |v| up to 0.28 m/s, |a| 0.08 m/s^2,
    # |w| 0.11 rad/s, |dw| 0.07 rad/s^2. After 10 s the errors stay below these bounds (the
    # lag of a filter tuned for 0.5 deg / 1 cm noise, measured 2x smaller): 5 mm, 0.02 m/s,
    # 0.06 m/s^2, 0.6 deg, 0.01 rad/s, 0.06 rad/s^2.
    # The wave model's period tracker needs about two wave periods (20 s) to settle from its
    # prior (0.74 deg at 10-20 s, 0.44 deg at 20-30 s): it is held to the bounds after that.
    settle = 20.0 if model == "wave" else 10.0
    offline = {"wave": None, "kf": KF, "poly": POLY}[model]     # wave: the core's, the others sim's
    out, _ = feed(E.EstimatorParams(object_model=offline, model_inertia=M), settle + 10.0, frame=frame)
    err = errors(out, settle).max(axis=0)
    assert err[0] < 0.005 and err[1] < 0.02 and err[2] < 0.06
    assert err[3] < math.radians(0.6) and err[4] < 0.01 and err[5] < 0.06
    t, e = out[-1]
    assert not e.pose_stale and e.pose_age_s < 0.13 and e.sigma_p_m < 0.02


def test_raw_mode_is_the_newest_sample_with_differences():
    out, _ = feed(raw_estimator(), 5.0)
    t, e = out[-1]
    # no latency compensation: the pose is the newest sample's, measured e.pose_age_s ago
    m_late = OBJ.motion(t - e.pose_age_s)
    np.testing.assert_allclose(e.obj.p_WC, m_late.p_WC, atol=1e-9)
    # the velocity is the last difference of 70 ms-apart samples: the true mean velocity
    tm = t - e.pose_age_s
    v_fd = (OBJ.motion(tm).p_WC - OBJ.motion(tm - 0.07).p_WC) / 0.07
    np.testing.assert_allclose(e.obj.v_WC, v_fd, atol=1e-9)
    assert e.nu_dot is None              # the TDC differences the raw twist itself


def test_latency_compensation_beats_the_late_sample():
    # realistic noise (1 cm, 0.5 deg); the estimate at the control instant against the
    # newest (50-120 ms old) sample taken as the present
    noise = (0.01, 0.5)
    est, _ = feed(E.EstimatorParams(model_inertia=M), 30.0, pose_noise=noise, seed=4)
    raw, _ = feed(raw_estimator(), 30.0, pose_noise=noise, seed=4)
    ee, er = errors(est, 5.0), errors(raw, 5.0)
    rms = lambda a: float(np.sqrt(np.mean(a ** 2)))           # noqa: E731
    # the object moves ~0.3 m/s: ~25 mm in the 85 ms mean age on top of the 17 mm (norm) of
    # noise; the estimate: ~12 mm
    assert rms(ee[:, 0]) < 0.6 * rms(er[:, 0])
    assert rms(ee[:, 0]) < 0.015
    assert rms(ee[:, 1]) < 0.3 * rms(er[:, 1])               # and differences are far noisier


def test_coasts_flags_and_recovers_through_a_1s_gap():
    prm = E.EstimatorParams(model_inertia=M)
    out, st = feed(prm, 15.0, gap=(10.0, 11.0))
    by_t = {round(t, 2): e for t, e in out}
    before = by_t[9.9]
    assert not before.pose_stale
    # inside the gap: coasting, flagged stale after stale_after_s, not lost, error bounded
    mid = by_t[10.8]
    assert mid.ready and mid.pose_stale and not mid.pose_lost
    assert mid.pose_age_s == pytest.approx(10.8 - 9.94, abs=0.011)
    assert mid.sigma_p_m > before.sigma_p_m                     # uncertainty grows
    m = OBJ.motion(10.8)
    assert np.linalg.norm(mid.obj.p_WC - m.p_WC) < 0.02         # 0.3 m/s object, ~1 s coasting
    # rocking at 0.1 Hz, 0.1 rad: the accelerations are let go after 0.15 s (Singer coasting,
    # safer with noisy ones), which costs ~1 deg here, noise-free
    assert rotation_angle(mid.obj.R_WC @ m.R_WC.T) < math.radians(2.0)
    # after: fresh again within 0.2 s, and back on the truth within 2 s
    assert not by_t[11.2].pose_stale
    err = errors([(t, e) for t, e in out if t >= 13.0], 13.0).max(axis=0)
    assert err[0] < 0.005 and err[1] < 0.02 and err[4] < 0.01
    assert E.rejections(st) == {k: 0 for k in E.rejections(st)}


def test_lost_after_max_coast_and_prediction_stops():
    prm = E.EstimatorParams(model_inertia=M, max_coast_s=1.0)
    out, _ = feed(prm, 8.0, gap=(5.0, 100.0))
    by_t = {round(t, 2): e for t, e in out}
    assert by_t[7.9].pose_lost and by_t[7.9].pose_stale
    # beyond max_coast_s the prediction no longer advances
    np.testing.assert_array_equal(by_t[7.5].obj.p_WC, by_t[7.9].obj.p_WC)


BAD_POSES = {
    "nonfinite": lambda t: PoseSample(t - 0.05, t, "body", np.array([np.nan, 0, 0]), np.array([1.0, 0, 0, 0])),
    "nonfinite_t": lambda t: PoseSample(math.inf, t, "body", np.zeros(3), np.array([1.0, 0, 0, 0])),
    "not_rotation": lambda t: PoseSample(t - 0.05, t, "body", np.zeros(3), np.array([2.0, 0, 0, 0])),
    "zero_quat": lambda t: PoseSample(t - 0.05, t, "body", np.zeros(3), np.zeros(4)),
    "future": lambda t: PoseSample(t + 0.5, t, "body", np.zeros(3), np.array([1.0, 0, 0, 0])),
    "stale": lambda t: PoseSample(t - 3.0, t, "body", np.zeros(3), np.array([1.0, 0, 0, 0])),
    "out_of_order": lambda t: PoseSample(t - 0.3, t, "body", np.zeros(3), np.array([1.0, 0, 0, 0])),
    "malformed_shape": lambda t: PoseSample(t - 0.05, t, "body", np.zeros(2), np.array([1.0, 0, 0, 0])),
    "malformed_frame": lambda t: PoseSample(t - 0.05, t, "camera", np.zeros(3), np.array([1.0, 0, 0, 0])),
    "malformed_type": lambda t: "not a sample",
    "malformed_none": lambda t: None,
}
REASON = {"nonfinite": "nonfinite", "nonfinite_t": "nonfinite", "not_rotation": "not_rotation",
          "zero_quat": "not_rotation", "future": "future", "stale": "stale", "out_of_order": "out_of_order",
          "malformed_shape": "malformed", "malformed_frame": "malformed", "malformed_type": "malformed",
          "malformed_none": "malformed"}


def test_every_bad_sample_is_refused_and_counted_never_raised():
    prm = E.EstimatorParams(model_inertia=M)
    clean, st_clean = feed(prm, 6.0)
    kinds = list(BAD_POSES)

    def extra(k, t):
        # from 3 s on, one bad sample of each kind per 0.5 s, plus bad telemetry
        if t < 3.0 or k % 50:
            return []
        bad = [("pose", BAD_POSES[name](t)) for name in kinds]
        bad += [("att", AttitudeSample(t - 0.005, t, np.array([0.0, 0, 0, 0]), np.zeros(3))),
                ("att", AttitudeSample(t - 0.005, t, np.array([1.0, 0, 0, 0]), np.array([np.inf, 0, 0]))),
                ("att", AttitudeSample(t + 1.0, t, np.array([1.0, 0, 0, 0]), np.zeros(3))),
                ("pos", PositionSample(t - 2.0, t, np.zeros(3), np.zeros(3))),
                ("pos", PositionSample(t - 0.005, t, np.zeros(4), np.zeros(3))),
                ("pos", PositionSample(t - 0.5 * 0.01, t, np.full(3, np.nan), np.zeros(3)))]
        return bad

    dirty, st = feed(prm, 6.0, extra=extra)
    n = 6                                       # ticks at 3.0, 3.5, ..., 5.5 s
    rej = E.rejections(st)
    want = {}
    for name in kinds:
        want[f"pose.{REASON[name]}"] = want.get(f"pose.{REASON[name]}", 0) + n
    want.update({"attitude.not_rotation": n, "attitude.nonfinite": n, "attitude.future": n,
                 "position.stale": n, "position.malformed": n, "position.nonfinite": n})
    assert {k: v for k, v in rej.items() if v} == want
    # refused samples leave no trace: the estimate is bit for bit the clean one
    for (t1, a), (t2, b) in zip(clean, dirty):
        assert t1 == t2 and a.ready == b.ready
        if a.ready:
            assert np.array_equal(a.obj.p_WC, b.obj.p_WC) and np.array_equal(a.nu, b.nu)
            assert np.array_equal(a.obj.R_WC, b.obj.R_WC)
    assert E.accepted(st) == E.accepted(st_clean)


def test_duplicate_sample_is_out_of_order():
    prm = E.EstimatorParams(model_inertia=M)
    s = PoseSample(0.95, 1.0, "body", np.array([1.0, 0, 0]), np.array([1.0, 0, 0, 0]))
    st = E.initial_state(prm)
    for t in (0.99, 1.0):
        st, _ = E.update(prm, st, t, [AttitudeSample(t - 0.01, t, np.array([1.0, 0, 0, 0]), np.zeros(3))],
                         [PositionSample(t - 0.01, t, np.zeros(3), np.zeros(3))], [], np.zeros(6), M)
    st, _ = E.update(prm, st, 1.01, [], [], [s, s], np.zeros(6), M)
    assert E.rejections(st)["pose.out_of_order"] == 1 and E.accepted(st)["pose"] == 1


KNOWN_H = np.array([3.0, -2.0, 1.0, 0.1, -0.05, 0.02])       # H = 3 N, ..., 0.1 N m, ...


def _known_nu(t):
    return np.array([0.3 * math.sin(0.5 * t), 0.1 * t / (1 + t), -0.2 * math.cos(0.3 * t),
                     0.02 * math.sin(0.7 * t), 0.0, 0.05 * math.sin(0.2 * t)])


def _track_known_motion(late_ticks=0, ticks=3000, L=0.01):
    """The vehicle filter fed a vehicle moving along _known_nu, with the wrench that produces it
    under the filter's model (M nu_dot = tau - H, H = KNOWN_H), noise-free telemetry at 50 Hz
    delivered `late_ticks` ticks after its stamp. Returns the largest errors after 20 s (nu,
    nu_dot, H_B), and the parameters, state, estimate and wrench of the last tick."""
    prm = E.EstimatorParams(model_inertia=M)
    st = E.initial_state(prm)
    R = np.eye(3)
    errs, in_flight = [], []
    for k in range(ticks):
        t = k * L
        nud = (_known_nu(t) - _known_nu(t - L)) / L         # mean acceleration of the last period
        tau = np.array(M) * nud + KNOWN_H                    # the wrench that acted over it
        if k % 2 == 0:
            nu = _known_nu(t)
            t_rx = t + late_ticks * L
            in_flight.append((k + late_ticks, AttitudeSample(t, t_rx, R_to_quat(R), nu[3:].copy()),
                              PositionSample(t, t_rx, np.zeros(3), R @ nu[:3])))
        att = [a for kk, a, _ in in_flight if kk == k]
        pos = [p for kk, _, p in in_flight if kk == k]
        in_flight = [x for x in in_flight if x[0] > k]
        st, e = E.update(prm, st, t, att, pos, [], tau, M)
        R = R @ exp_so3(0.5 * (_known_nu(t) + _known_nu(t + L))[3:] * L)
        if t > 20.0:
            errs.append(np.concatenate((e.nu - _known_nu(t), e.nu_dot - nud, e.H_B - KNOWN_H)))
    return np.abs(np.array(errs)).max(axis=0), prm, st, e, tau


def test_vehicle_twist_and_acceleration_converge_without_lag():
    """A vehicle accelerating along a smooth known profile with noise-free telemetry: nu and
    nu_dot converge to the truth, and a wrench step moves the estimate in the same tick (no
    low-pass lag)."""
    err, prm, st, e, tau = _track_known_motion()
    L = 0.01
    assert err[:3].max() < 2e-3 and err[3:6].max() < 2e-3        # m/s, rad/s
    assert err[6:9].max() < 0.02 and err[9:12].max() < 0.02      # m/s^2, rad/s^2
    assert err[12:15].max() < 0.3                                # N
    # a 10 N surge step: the very next tick's twist has moved by L * 10 / M_u
    nu0 = e.nu.copy()
    st2, e2 = E.update(prm, st, 30.0, [], [], [], tau + np.array([10.0, 0, 0, 0, 0, 0]), M)
    st3, e3 = E.update(prm, st, 30.0, [], [], [], tau, M)
    assert e2.nu[0] - e3.nu[0] == pytest.approx(L * 10.0 / M[0], rel=1e-9)
    assert nu0 is not None


@pytest.mark.parametrize("late", [2, 4, 10])               # ticks between stamp and arrival
def test_vehicle_filter_converges_with_late_samples(late):
    """The same known motion with every telemetry sample delivered 20, 40 or 100 ms after its
    stamp (a sample per 20 ms: 1, 2 or 5 always in flight). A late sample's correction must
    account for the H correction acting on nu since the stamp (without that term, 20 ms
    diverged: errors ~1e20 within 20 s) and be carried into the stored history, against which
    the next sample's innovation is formed (without that, 40 ms diverged); with both the
    estimate is exact."""
    err = _track_known_motion(late)[0]
    assert err[:6].max() < 2e-3 and err[6:12].max() < 0.02


def test_params_are_checked():
    # a name where an ObjectModel belongs: the compiled class refuses its type, the source its value
    with pytest.raises((TypeError, ValueError)):
        E.EstimatorParams(object_model="kf")
    for bad in (dict(vehicle_model="y"), dict(L=0.0), dict(pose_gate_floor_m=-1.0),
                dict(model_inertia=(1.0, 2.0)), dict(output_tau_s=-1.0),
                dict(max_coast_s=math.nan), dict(wave_damping=1.0), dict(wave_period_s=0.0),
                dict(wave_track_tau_s=-1.0)):
        with pytest.raises(ValueError):
            E.EstimatorParams(**bad)
    for make, bad in ((KfParams, dict(jerk_m_s3=-1.0)), (KfParams, dict(coast_accel_tau_s=0.0)),
                      (PolyParams, dict(order=5)), (PolyParams, dict(window_s=math.inf))):
        with pytest.raises(ValueError):
            make(**bad)


def _full(q):
    q00, q01, q02, q03, q11, q12, q13, q22, q23, q33 = q
    return np.array([[q00, q01, q02, q03], [q01, q11, q12, q13], [q02, q12, q22, q23], [q03, q13, q23, q33]])


def test_wave_model_transition_and_process_noise():
    # The closed forms against numpy: F = exp(A dt) by its Taylor series, Q = int F g q g^T F^T
    # by a fine trapezoid (plus the drift's random walk), F P F^T by plain products.
    w0, z, qu, qb = 0.7, 0.1, 3e-4, 2e-6
    A = np.array([[0, 1, 1, 0], [0, 0, 0, 0], [0, 0, 0, 1], [0, 0, -w0 ** 2, -2 * z * w0]])

    def expm(M):
        out, term = np.eye(4), np.eye(4)
        for k in range(1, 60):
            term = term @ M / k
            out = out + term
        return out

    rng = np.random.default_rng(0)
    for dt in (0.07, 0.5, 1.7):
        F = np.array(wave_F(dt, w0, z))
        np.testing.assert_allclose(F, expm(A * dt), atol=1e-12)
        s = np.linspace(0.0, dt, 801)
        cols = np.array([expm(A * x) for x in s])
        g = cols[:, :, 3]
        Q = np.trapezoid(qu * g[:, :, None] * g[:, None, :], s, axis=0)
        d = cols[:, :, 1]
        Q += np.trapezoid(qb * d[:, :, None] * d[:, None, :], s, axis=0)
        np.testing.assert_allclose(_full(wave_Q(dt, w0, z, qu, qb)), Q, rtol=1e-5, atol=1e-14)
        B = rng.standard_normal((4, 4))
        P = B @ B.T
        Pt = tuple(P[i, j] for i, j in ((0, 0), (0, 1), (0, 2), (0, 3), (1, 1), (1, 2), (1, 3),
                                        (2, 2), (2, 3), (3, 3)))
        np.testing.assert_allclose(_full(fpf(wave_F(dt, w0, z), Pt)), F @ P @ F.T, atol=1e-12)


@pytest.mark.parametrize("wave_hz", [0.05, 0.2])
def test_wave_period_is_found_from_noisy_poses(wave_hz, monkeypatch):
    # a 20 s and a 5 s wave, the prior at 10 s, realistic pose noise: both groups' periods
    # within 5 % after 90 s (four crossings of the 20 s wave are 40 s)
    monkeypatch.setattr(sys.modules[__name__], "OBJ", DriftingObject(wave_hz=wave_hz))
    _, st = feed(E.EstimatorParams(model_inertia=M), 90.0, pose_noise=(0.01, 0.5), seed=3)
    T = 1.0 / wave_hz
    assert 2 * math.pi / st.obj.w0r == pytest.approx(T, rel=0.05)
    assert 2 * math.pi / st.obj.w0 == pytest.approx(T, rel=0.05)


def test_wave_period_stays_without_a_wave(monkeypatch):
    # an object that only drifts and sinks: noise alone makes no crossings, the prior stays
    monkeypatch.setattr(sys.modules[__name__], "OBJ", DriftingObject(angle_amp_rad=0.0, heave_amp_m=0.0))
    prm = E.EstimatorParams(model_inertia=M, wave_period_s=8.0)
    _, st = feed(prm, 60.0, pose_noise=(0.01, 0.5), seed=5)
    assert 2 * math.pi / st.obj.w0r == pytest.approx(8.0, rel=1e-12)
    assert 2 * math.pi / st.obj.w0 == pytest.approx(8.0, rel=1e-12)


def test_the_daemon_filter_predicts_with_the_configured_inertia():
    # relsvc/params.py hands the configuration's [model] M to the twist filter: the default
    # config gives the same inertia as before (the Wu BlueROV2), a vehicle twice as heavy half
    # the model acceleration (tau - H) / M_e for the same wrench
    from relsvc import config as C
    from relsvc.params import estimator
    assert estimator(C.Config()).model_inertia == M
    heavy = tuple(2.0 * m for m in M)
    prm2 = estimator(C.loads("[model]\nM = [" + ", ".join(map(str, heavy)) + "]\n"))
    assert prm2.model_inertia == heavy
    tau = (6.0, -3.0, 2.0, 0.1, 0.2, -0.3)
    nu_dot = []
    for prm in (estimator(C.Config()), prm2):
        st = E.initial_state(prm)
        for k in range(3):
            t = 0.01 * k
            att = [AttitudeSample(t, t, R_to_quat(R_WB), np.zeros(3))]
            pos = [PositionSample(t, t, P_WB, np.zeros(3))]
            st, e = E.update(prm, st, t, att, pos, (), tau, M)
        nu_dot.append(np.array(e.nu_dot))
    assert np.all(np.abs(nu_dot[0]) > 0.0)
    np.testing.assert_allclose(nu_dot[1], 0.5 * nu_dot[0], rtol=0.05)

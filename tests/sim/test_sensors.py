"""Sensing models (sim/sensors.py): rates, stamps, float32 fields, noise and bias statistics,
drops and bursts, frames, reproducibility. References: the truth they were fed, and the
configured statistics."""
import math

import numpy as np
import pytest

from relsvc.core.samples import AttitudeSample, PoseSample, PositionSample
from relsvc.core.so3 import euler_to_R, log_so3, quat_to_R
from sim.sensors import (PoseSensor, PoseSensorConfig, SensingConfig, Sensors, TelemetryConfig,
                         VehicleTelemetry)

QUIET = dict(attitude_noise_deg=0.0, rate_noise_deg_s=0.0, velocity_noise_m_s=0.0, position_noise_m=0.0,
             attitude_bias_deg=0.0, rate_bias_deg_s=0.0, velocity_bias_m_s=0.0, position_bias_m=0.0)
R0 = euler_to_R(0.1, -0.2, 2.0)
P0, V0, W0 = np.array([1.0, 2.0, 3.0]), np.array([0.3, -0.1, 0.05]), np.array([0.02, -0.01, 0.2])


def _telemetry(cfg, seconds, seed=1):
    tel = VehicleTelemetry(cfg, seed=seed)
    out = []
    for k in range(int(round(seconds * 100))):
        out += tel.observe(k * 0.01, P0, R0, V0, W0)
    return out


def test_telemetry_rate_stamps_and_float32():
    s = _telemetry(TelemetryConfig(**QUIET), 2.0)
    att = [x for x in s if isinstance(x, AttitudeSample)]
    pos = [x for x in s if isinstance(x, PositionSample)]
    assert len(att) == len(pos) == 100                       # 50 Hz for 2 s
    for a in att:
        ms = a.t * 1000.0
        assert abs(ms - round(ms)) < 1e-9                    # time_boot_ms: whole milliseconds
        assert a.t_rx == pytest.approx(a.t + 0.01)
        # float32 on the wire: every field is exactly a float32 value
        assert np.array_equal(a.q_WB, a.q_WB.astype(np.float32).astype(float))
        assert np.array_equal(a.w_B, a.w_B.astype(np.float32).astype(float))
    assert np.diff([a.t for a in att]) == pytest.approx(0.02)
    # noise-free: the truth to float32 precision
    np.testing.assert_allclose(quat_to_R(att[0].q_WB), R0, atol=1e-6)
    np.testing.assert_allclose(pos[0].p_W, P0, atol=1e-6)
    np.testing.assert_allclose(pos[0].v_W, V0, atol=1e-7)
    np.testing.assert_allclose(att[0].w_B, W0, atol=1e-7)


def test_euler_message_matches_quaternion_message():
    qa = _telemetry(TelemetryConfig(**QUIET), 0.1)
    ea = _telemetry(TelemetryConfig(attitude_message="euler", **QUIET), 0.1)
    for a, b in zip(qa, ea):
        if isinstance(a, AttitudeSample):
            # float32 Euler angles vs float32 quaternion: both within float32 rounding of R0
            assert np.abs(log_so3(quat_to_R(a.q_WB) @ quat_to_R(b.q_WB).T)).max() < 2e-6


def test_white_noise_statistics():
    cfg = TelemetryConfig(**{**QUIET, "velocity_noise_m_s": 0.02, "position_noise_m": 0.05,
                             "rate_noise_deg_s": 0.5, "attitude_noise_deg": 0.2})
    s = _telemetry(cfg, 60.0)
    v = np.array([x.v_W - V0 for x in s if isinstance(x, PositionSample)])
    p = np.array([x.p_W - P0 for x in s if isinstance(x, PositionSample)])
    w = np.array([x.w_B - W0 for x in s if isinstance(x, AttitudeSample)])
    th = np.array([log_so3(quat_to_R(x.q_WB) @ R0.T) for x in s if isinstance(x, AttitudeSample)])
    n = len(v)     # 3000 samples: the std estimate is good to ~3 % (1 sigma)
    assert n == 3000
    np.testing.assert_allclose(v.std(axis=0), 0.02, rtol=0.1)
    np.testing.assert_allclose(p.std(axis=0), 0.05, rtol=0.1)
    np.testing.assert_allclose(w.std(axis=0), math.radians(0.5), rtol=0.1)
    np.testing.assert_allclose(th.std(axis=0), math.radians(0.2), rtol=0.1)
    assert np.abs(v.mean(axis=0)).max() < 0.002                 # white: no offset without bias


def test_bias_is_slow_and_of_the_configured_size():
    # bias only: the error barely moves within a second, and across seeds it has the set std
    cfg = TelemetryConfig(**{**QUIET, "velocity_bias_m_s": 0.02, "bias_tau_s": 60.0})
    starts, moves = [], []
    for seed in range(60):
        s = [x for x in _telemetry(cfg, 1.0, seed=seed) if isinstance(x, PositionSample)]
        e0, e1 = s[0].v_W - V0, s[-1].v_W - V0
        starts.append(e0)
        moves.append(e1 - e0)
    starts, moves = np.array(starts), np.array(moves)
    # std over 180 draws of N(0, 0.02^2): within ~+-15 %
    assert 0.016 < starts.std() < 0.024
    # Gauss-Markov over 1 s of 60 s: the change has std 0.02 * sqrt(1 - exp(-2/60)) = 0.0036
    assert moves.std() < 0.006


def test_pose_sensor_frames_rate_latency():
    cfg = PoseSensorConfig(position_noise_m=0.0, angle_noise_deg=0.0, drop_prob=0.0, burst_rate_per_s=0.0)
    R_WC = euler_to_R(0.1, 0.05, 1.0)
    p_WC = np.array([4.0, 1.0, 2.5])
    for frame in ("body", "world"):
        ps = PoseSensor(PoseSensorConfig(**{**cfg.__dict__, "frame": frame}), seed=3)
        got = []
        for k in range(300):
            got += ps.observe(k * 0.01, P0, R0, p_WC, R_WC)
        assert 44 <= len(got) <= 46                          # 15 Hz for 3 s
        dts = np.diff([g.t for g in got])
        assert dts.min() >= 0.06 - 1e-9 and dts.max() <= 0.07 + 1e-9   # on the 10 ms tick grid
        g = got[3]
        assert g.frame == frame and g.t_rx == pytest.approx(g.t + 0.05)
        if frame == "body":
            np.testing.assert_allclose(g.p, R0.T @ (p_WC - P0), atol=1e-12)
            np.testing.assert_allclose(quat_to_R(g.q), R0.T @ R_WC, atol=1e-12)
        else:
            np.testing.assert_allclose(g.p, p_WC, atol=1e-12)
            np.testing.assert_allclose(quat_to_R(g.q), R_WC, atol=1e-12)


def test_pose_drops_and_bursts():
    ps = PoseSensor(PoseSensorConfig(drop_prob=0.2, burst_rate_per_s=0.0), seed=5)
    n_due = 0
    got = 0
    for k in range(20000):                                   # 200 s: 3000 due samples
        before = ps.dropped
        out = ps.observe(k * 0.01, P0, R0, P0 + 1.0, R0)
        if out or ps.dropped > before:
            n_due += 1
        got += len(out)
    assert n_due == 3000
    assert 0.17 < ps.dropped / n_due < 0.23                  # binomial: 1 sigma 0.7 %
    # bursts: gaps of the configured length appear, no other long gaps
    ps = PoseSensor(PoseSensorConfig(drop_prob=0.0, burst_rate_per_s=0.2, burst_len_s=(0.5, 0.8)), seed=6)
    ts = []
    for k in range(6000):
        ts += [s.t for s in ps.observe(k * 0.01, P0, R0, P0 + 1.0, R0)]
    gaps = np.diff(ts)
    long = gaps[gaps > 0.1]
    assert len(long) >= 5
    assert long.min() >= 0.5 and long.max() <= 0.8 + 0.14    # a burst plus at most two periods


def test_sensors_are_reproducible_bit_for_bit():
    def run(seed):
        s = Sensors(SensingConfig(seed=seed))
        out = []
        for k in range(300):
            t = k * 0.01
            a, p, q = s.step(t, P0 + V0 * t, R0, np.concatenate((V0, W0)), np.array([1.0, 1, 1]) * t, R0)
            out += [x for x in a + p + q]
        return out

    a, b, c = run(7), run(7), run(8)
    assert len(a) == len(b) and len(a) > 100
    for x, y in zip(a, b):
        assert type(x) is type(y) and x.t == y.t and x.t_rx == y.t_rx
        for f in ("q_WB", "w_B", "p_W", "v_W", "p", "q"):
            if hasattr(x, f):
                assert np.array_equal(getattr(x, f), getattr(y, f))
    assert any(not np.array_equal(x.p_W, y.p_W) for x, y in zip(a, c) if isinstance(x, PositionSample))


def test_sensors_deliver_in_arrival_order_and_only_when_arrived():
    s = Sensors(SensingConfig())
    seen = []
    for k in range(100):
        t = k * 0.01
        a, p, q = s.step(t, P0, R0, np.zeros(6), P0 + 2.0, R0)
        for x in a + p + q:
            assert x.t_rx <= t + 1e-9 and x.t <= x.t_rx
            seen.append(x)
    assert any(isinstance(x, PoseSample) for x in seen)
    assert all(isinstance(x, (AttitudeSample, PositionSample, PoseSample)) for x in seen)


@pytest.mark.parametrize("bad", [dict(rate_hz=0.0), dict(latency_s=-1.0), dict(attitude_message="x"),
                                 dict(velocity_noise_m_s=-0.1), dict(bias_tau_s=0.0)])
def test_telemetry_config_errors(bad):
    with pytest.raises(ValueError):
        TelemetryConfig(**bad)


@pytest.mark.parametrize("bad", [dict(frame="camera"), dict(rate_hz=-1.0), dict(drop_prob=1.0),
                                 dict(burst_len_s=(1.0, 0.5)), dict(angle_noise_deg=-1.0)])
def test_pose_config_errors(bad):
    with pytest.raises(ValueError):
        PoseSensorConfig(**bad)

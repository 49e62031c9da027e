"""The allocation's lag lead (relsvc/core/allocation.py, Allocation.allocate) against the
vehicle's side (sim/thrusters.py and sim/pilot.py, written independently): on slow requests the
wrench the simulated chain really delivers follows the request instead of lagging it by the
0.08 s thrust lag; request noise is amplified by at most the designed 1 + lag / tau_f = 1.5;
the lead never cuts a request the static inverse could meet; and closed loop it is what brings
the full chain's pitch under 1 deg (docs/control.md: 1.11 deg without it), also when the vehicle's
real lag is half the modelled one."""
import dataclasses

import numpy as np
import pytest

from relsvc.core.step import StepParams
from sim.runner import Scenario, run
from sim.sensors import SensingConfig
from sim.thrusters import ChainSpec, build_allocation, build_chain
from tools.table1 import estimator_for, rmse_from


def _no_lead(al):
    return dataclasses.replace(al, lead_filter_lags=None)


def _open_loop(al, spec, requests):
    """Each request through the allocation and the vehicle's chain: (delivered, predicted,
    setpoint) per tick, delivered being the chain's mean body wrench over the tick."""
    chain = build_chain(spec, 0.0025)
    st = al.initial_state()
    out = []
    for k, tau in enumerate(requests):
        t = 0.01 * k
        st, cmd, pred = al.allocate(st, tau)
        chain.send_manual_control(t, *cmd.manual)
        w = np.mean([chain.advance(t + 0.0025 * j, 0.0025) for j in range(4)], axis=0)
        out.append((w, pred, cmd.tau_setpoint))
    return [np.array(v) for v in zip(*out)]


def test_delivered_wrench_follows_a_slow_request():
    """The trajectory band (0.05-0.2 Hz) that holds 85 % of the chain's pitch error: without
    the lead the delivered M lags a 0.5 N m, 0.15 Hz request by ~lag_s (rms error ~ omega
    lag A / sqrt 2 = 0.03 N m); with it the error left is the 50 Hz read's and the integer
    channels' (measured 0.0302 -> 0.0065 N m; K 0.0134 -> 0.0101, N 0.0248 -> 0.0103)."""
    spec = ChainSpec()
    t = np.arange(3000) * 0.01
    w = 2 * np.pi * 0.15
    req = np.zeros((len(t), 6))
    req[:, 2] = -3.0                             # the verticals carry a steady lift
    req[:, 3] = 0.2 * np.sin(0.7 * w * t + 1.0)
    req[:, 4] = 0.5 * np.sin(w * t)
    req[:, 5] = 0.3 * np.sin(1.3 * w * t)
    al = build_allocation(spec)
    d_lead, pred, _ = _open_loop(al, spec, req)
    d_plain, _, _ = _open_loop(_no_lead(al), spec, req)
    # tau(t-L) for the TDE is still exactly what the chain delivered, lead included
    np.testing.assert_allclose(pred, d_lead, rtol=1e-9, atol=1e-9)
    k = t >= 2.0
    rms = lambda d: np.sqrt(np.mean((d[k] - req[k]) ** 2, axis=0))  # noqa: E731
    e_lead, e_plain = rms(d_lead), rms(d_plain)
    assert e_plain[4] > 0.025, e_plain           # the lag is there to be compensated
    assert e_lead[4] < 0.3 * e_plain[4] and e_lead[4] < 0.01, (e_lead, e_plain)
    for a in (3, 5):
        assert e_lead[a] < 0.85 * e_plain[a], (a, e_lead, e_plain)


def test_noise_is_amplified_by_at_most_the_design_gain():
    """White request noise (a sensed request's high-frequency part) reaches the static
    setpoint amplified by C(inf) = 1 + lag_s / tau_f = 1.5, not by an unbounded lag inverse."""
    spec = ChainSpec()
    rng = np.random.default_rng(0)
    req = np.zeros((2000, 6))
    req[:, 2] = -3.0 + rng.normal(0.0, 1.0, len(req))
    req[:, 4] = rng.normal(0.0, 0.1, len(req))
    al = build_allocation(spec)
    _, _, sp_lead = _open_loop(al, spec, req)
    _, _, sp_plain = _open_loop(_no_lead(al), spec, req)
    hf = 1.0 + 1.0 / al.lead_filter_lags
    for a in (2, 4):
        ratio = sp_lead[200:, a].std() / sp_plain[200:, a].std()
        assert 1.3 < ratio <= 1.02 * hf, (a, ratio)


def test_the_lead_never_cuts_a_request_the_static_inverse_meets():
    """Requests near and past the limits: from the same state, the lead allocation keeps at
    least the static inverse's share of every group's request, and the same target."""
    spec = ChainSpec()
    al = build_allocation(spec)
    static = _no_lead(al)
    rng = np.random.default_rng(4)
    cap = np.array([45.0, 45.0, 60.0, 8.0, 5.0, 8.0])
    st = al.initial_state()
    tau = np.zeros(6)
    n_lead_cut = 0
    for k in range(600):
        tau = 0.7 * tau + 0.3 * rng.normal(size=6) * cap * rng.choice([0.5, 1.0, 1.5])
        _, ref, _ = static.allocate(st, tau)
        st, cmd, _ = al.allocate(st, tau)
        assert all(a >= b - 1e-9 for a, b in zip(cmd.scale, ref.scale)), (k, cmd.scale, ref.scale)
        if ref.scale == (1.0, 1.0):
            np.testing.assert_allclose(cmd.tau_target, tau, atol=1e-9)
        if any(0.0 <= s < 1.0 for s in cmd.lead_scale) and all(s == 1.0 for s in cmd.scale):
            n_lead_cut += 1
    assert n_lead_cut > 20                       # the limits did bind on the lead


def _pitch(chain, duration, allocation, true_lag=None):
    spec = ChainSpec()
    vehicle = spec if true_lag is None else dataclasses.replace(spec, lag_s=true_lag)
    sc = Scenario(duration_s=duration, actuators=vehicle,
                  sensing=SensingConfig() if chain == "full" else None)
    log = run(sc, StepParams(actuation=allocation(build_allocation(spec)),
                             estimator=estimator_for(chain, "wave")))
    assert log.diverged_s is None
    return rmse_from(log, 5.0)


@pytest.mark.parametrize("chain,bound,without", [("actuators", 0.35, 0.8), ("full", 0.8, 1.1)])
def test_closed_loop_pitch(chain, bound, without):
    """Pitch RMSE from 5 s on (the start is the approach from rest), 30 s: truth through the
    chain 0.99 -> 0.21 deg, the full chain 1.40 -> 0.69 deg (120 s: 0.77 -> 0.18, 1.11 ->
    0.59)."""
    r = _pitch(chain, 30.0, lambda al: al)
    plain = _pitch(chain, 30.0, _no_lead)
    assert r["pitch_deg"] <= bound, r
    assert plain["pitch_deg"] >= without, plain
    for a in ("x_mm", "y_mm", "z_mm"):
        assert r[a] <= 30.0, r


def test_full_chain_with_a_faster_real_thruster():
    """The vehicle's lag 0.04 s, the model's 0.08 (the lead then over-compensates by 2x):
    still stable, pitch 0.67 deg (a lead low-pass of 1.25 lags, gain 1.8, gives 7.7 deg here)."""
    r = _pitch("full", 30.0, lambda al: al, true_lag=0.04)
    for a in ("roll_deg", "pitch_deg", "yaw_deg"):
        assert r[a] <= 1.0, r

"""relsvc/core/allocation.py against the vehicle's side (sim/pilot.py, sim/thrusters.py, written
independently): the forward model reproduces the vehicle's PWMs and the wrench over time
exactly; inverse then forward returns any feasible wrench within 2 %; saturation never flips a
sign and keeps each group's direction; unactuated axes are announced once."""
import dataclasses

import numpy as np
import pytest

from relsvc.core.allocation import (AXES, FRAME_VECTORED, FRAME_VECTORED_6DOF, Allocation,
                                    ActuationCommands)
from sim.pilot import manual_control_channels, manual_mode_inputs
from sim.thrusters import (ChainSpec, Motors6DOF, T200, allocation_matrix, build_allocation,
                           build_chain, thruster_layout)

FRAMES = (FRAME_VECTORED, FRAME_VECTORED_6DOF)


def static_allocation(spec: ChainSpec) -> Allocation:
    """The allocation without its lag lead: the static inverse alone, whose commands aim at
    the request itself (with the lead they aim ahead of it; tests/core/test_pitch_lag_lead.py)."""
    return dataclasses.replace(build_allocation(spec), lead_filter_lags=None)


def vehicle_pwms(frame, offs):
    """The vehicle's motor PWMs for channel offsets in pilot-input order (roll, pitch, yaw,
    throttle, forward, lateral), through sim.pilot's MANUAL mode and sim.thrusters' mixer."""
    r, p, y, t, f, l = offs
    radio = [1500 + p, 1500 + r, 1500 + t, 1500 + y, 1500 + f, 1500 + l] + [1500] * 10
    m = Motors6DOF(frame)
    return m.pwm(m.mix(*manual_mode_inputs(radio)))


def vehicle_wrench(frame, pwms):
    pos, dirs = thruster_layout(frame)
    t = T200.at_voltage(16.0)
    return allocation_matrix(pos, dirs) @ np.array([t.thrust(p) for p in pwms])


def rand_offsets(rng, n, frame, span=200, wide=False):
    """Channel offsets within MANUAL_CONTROL's reach at gain 0.5 (+-200 us on x, y, z, r;
    +-400 on s, t); `wide` also goes past the mixer's limits (clipping / normalisation)."""
    lim = np.array([400, 400, span, span, span, span]) * (2.0 if wide else 1.0)
    o = rng.integers(-lim, lim + 1, size=(n, 6))
    if frame == FRAME_VECTORED:
        o[:, 1] = 0          # no pitch thruster: s moves channel 1 and nothing else
    return o


@pytest.mark.parametrize("frame", FRAMES)
def test_motor_pwms_identical_to_vehicle(frame):
    rng = np.random.default_rng(1)
    al = build_allocation(ChainSpec(frame=frame))
    for offs in rand_offsets(rng, 1500, frame, wide=True):
        offs = tuple(int(v) for v in offs)
        assert al.motor_pwms(offs) == tuple(vehicle_pwms(frame, offs)), offs


@pytest.mark.parametrize("gain,thr_gain", [(0.25, 1.0), (0.5, 1.0), (0.7, 1.0), (1.0, 1.0),
                                           (0.5, 2.0)])
def test_manual_tables_hit_the_channels(gain, thr_gain):
    al = dataclasses.replace(build_allocation(ChainSpec()), thr_gain=thr_gain)
    tb = al.manual_tables(gain)
    for j, c in enumerate(range(1100, 1901)):
        x, got = tb.rpy_cmd[j], tb.rpy_chan[j]
        assert manual_control_channels(gain, thr_gain, x, 0, 500, 0)[5] == got
        z, gz = tb.thr_cmd[j], tb.thr_chan[j]
        assert manual_control_channels(gain, thr_gain, 0, 0, z, 0)[3] == gz
        if 1500 + tb.lo[4] <= c <= 1500 + tb.hi[4]:
            assert got == c                          # every reachable microsecond is hit
    assert tb.rpy_cmd[400] == 0 and tb.thr_cmd[400] == 500   # neutral is the neutral command


def feasible_samples(frame, n, seed):
    """Wrenches the vehicle really produces from commands well inside every limit: the mixer
    passes them unchanged (no clipping, no 6DOF normalisation, and on the vectored frame no
    forward/vertical coupling clamp, |forward| <= 1 - |throttle|)."""
    rng = np.random.default_rng(seed)
    out = []
    # continuous channel offsets and untruncated PWMs: wrenches between the integer grid too
    m = Motors6DOF(frame, truncate=False)
    for offs in rand_offsets(rng, 6 * n, frame, span=194) + rng.uniform(-0.5, 0.5, (6 * n, 6)):
        if frame == FRAME_VECTORED:
            offs[1] = 0.0
            if abs(offs[4]) > 388 - abs(offs[3]):
                continue
        r, pt, y, t, f, l = offs / 400.0
        p = m.pwm(m.mix(r, pt, y, t, f, l))
        if max(abs(v - 1500) for v in p) <= 388:
            out.append(vehicle_wrench(frame, p))
        if len(out) == n:
            break
    return np.array(out)


@pytest.mark.parametrize("frame", FRAMES)
def test_round_trip_within_2_percent(frame):
    W = feasible_samples(frame, 800, seed=frame)
    cap = np.max(np.abs(W), axis=0)          # the feasible set's reach on each axis
    al = static_allocation(ChainSpec(frame=frame))
    st = al.initial_state()
    errs, rel = [], []
    for tau in W:
        st, cmd, _ = al.allocate(st, tau)
        assert cmd.scale == (1.0,) * len(cmd.scale) and not any(cmd.saturated), tau
        fwd = al.forward_static(cmd)
        # the commands really do that on the vehicle (independent implementation)
        np.testing.assert_allclose(vehicle_wrench(frame, vehicle_pwms(
            frame, tuple(c - 1500 for c in _by_input(cmd)))), fwd, atol=1e-9)
        e = (fwd - tau) / cap
        errs.append(np.max(np.abs(e)))
        nrm = np.linalg.norm(tau / cap)
        if nrm > 0.25:
            rel.append(np.linalg.norm(e) / nrm)
    errs = np.array(errs)
    assert np.max(errs) <= 0.02, np.max(errs)
    assert np.max(rel) <= 0.02, np.max(rel)
    assert len(rel) > 250 and np.median(errs) < 0.005


def _by_input(cmd: ActuationCommands):
    ch = cmd.channels          # ch1..ch6 = pitch, roll, throttle, yaw, forward, lateral
    return (ch[1], ch[0], ch[3], ch[2], ch[4], ch[5])


@pytest.mark.parametrize("frame", FRAMES)
def test_saturation_never_flips_a_sign(frame):
    W = feasible_samples(frame, 400, seed=10 + frame)
    cap = np.max(np.abs(W), axis=0)
    rng = np.random.default_rng(3)
    al = static_allocation(ChainSpec(frame=frame))
    act = [a for a in range(6) if AXES[a] not in al.unactuated_axes]
    st = al.initial_state()
    n_sat = n_kept = 0
    for k in range(800):
        tau = rng.normal(size=6) * cap * rng.choice([0.5, 2.0, 5.0, 20.0])
        if k % 5 == 0:
            tau[rng.integers(0, 6)] *= 1e-3            # tiny axes next to huge ones
        st, cmd, _ = al.allocate(st, tau)
        tgt = np.asarray(cmd.tau_target)
        fwd = al.forward_static(cmd)
        for a in act:
            assert tgt[a] * tau[a] >= 0.0, (AXES[a], tau, tgt)       # exact: a scaled ray
            assert abs(tgt[a]) <= abs(tau[a]) + 1e-9
            # realised within the quantisation of the feasible target: no flip beyond it
            assert fwd[a] * np.sign(tau[a]) >= -0.02 * cap[a], (AXES[a], tau, fwd)
        np.testing.assert_array_less(np.abs(fwd - tgt)[act], 0.02 * cap[act] + 1e-9)
        if any(cmd.saturated):
            n_sat += 1
            # within each mixing group: the rotation whole and the translation scaled, or
            # (the rotation alone out of reach) the whole group along its ray
            for g, s in zip(al._c["groups"], cmd.scale):
                ax = list(g.axes)
                rot, tr = [a for a in ax if a >= 3], [a for a in ax if a < 3]
                if s < 1.0:
                    if rot and tr and np.array_equal(tgt[rot], tau[rot]):
                        np.testing.assert_allclose(tgt[tr], s * tau[tr], rtol=1e-9, atol=1e-12)
                        n_kept += 1
                    else:
                        np.testing.assert_allclose(tgt[ax], s * tau[ax], rtol=1e-9, atol=1e-12)
                    assert all(cmd.saturated[a] for a in ax if tau[a] != 0)
        # never a command the vehicle would clip or normalise
        assert max(abs(p - 1500) for p in cmd.motor_pwm) <= 401
    assert n_sat > 400 and n_kept > 50, (n_sat, n_kept)


@pytest.mark.parametrize("frame", FRAMES)
def test_saturation_keeps_the_attitude_first(frame):
    """A heave request far out of reach beside a roll (and pitch) request within it: the
    vertical group delivers the roll and pitch whole and scales heave; with the rotation
    itself out of reach too, the whole group is scaled along its ray, as before."""
    W = feasible_samples(frame, 400, seed=20 + frame)
    cap = np.max(np.abs(W), axis=0)
    al = static_allocation(ChainSpec(frame=frame))
    rot = [a for a in (3, 4) if AXES[a] not in al.unactuated_axes]
    tau = np.zeros(6)
    tau[2] = 5.0 * cap[2]
    tau[rot] = 0.2 * cap[rot] * np.array([1.0, -1.0])[:len(rot)]
    st, cmd, _ = al.allocate(al.initial_state(), tau)
    tgt, fwd = np.asarray(cmd.tau_target), al.forward_static(cmd)
    assert cmd.saturated[2] and 0.0 < tgt[2] < tau[2]
    assert np.array_equal(tgt[rot], tau[rot])
    np.testing.assert_allclose(fwd[rot], tau[rot], atol=0.02 * cap[rot].max())
    # the old rule (the group's ray) would have cut roll and pitch by the heave's factor
    assert tgt[2] / tau[2] < 0.5
    # rotation alone out of reach: the group's ray
    tau[rot] = 3.0 * cap[rot] * np.array([1.0, -1.0])[:len(rot)]
    st, cmd, _ = al.allocate(al.initial_state(), tau)
    tgt = np.asarray(cmd.tau_target)
    s = cmd.scale[[i for i, g in enumerate(al._c["groups"]) if 2 in g.axes][0]]
    np.testing.assert_allclose(tgt[[2] + rot], s * tau[[2] + rot], rtol=1e-9)


@pytest.mark.parametrize("frame,spec_kw", [(FRAME_VECTORED_6DOF, {}),
                                           (FRAME_VECTORED, {}),
                                           (FRAME_VECTORED_6DOF, {"latency_s": 0.0075}),
                                           (FRAME_VECTORED_6DOF, {"rc_read_phase_s": 0.0}),
                                           (FRAME_VECTORED_6DOF, {"read_50hz": False}),
                                           (FRAME_VECTORED_6DOF, {"lag_s": 0.0}),
                                           (FRAME_VECTORED_6DOF, {"command_mode": "rc_override"})])
def test_forward_model_over_time_equals_the_chain(frame, spec_kw):
    """tau_applied (what the TDC uses as tau(t-L)) is the mean wrench the vehicle's chain
    delivers over the tick: 50 Hz read, superseded commands, lag, quantisation, all of it."""
    spec = ChainSpec(frame=frame, **spec_kw)
    al = build_allocation(spec)
    chain = build_chain(spec, 0.0025)
    rng = np.random.default_rng(7)
    st = al.initial_state()
    tau = np.zeros(6)
    for k in range(300):
        t = 0.01 * k
        tau = 0.8 * tau + rng.normal(size=6) * np.array([8, 8, 8, 1, 1, 1])
        st, cmd, pred = al.allocate(st, tau)
        if spec.command_mode == "rc_override":
            chain.send_rc_override(t, cmd.rc_pwm)
        else:
            chain.send_manual_control(t, *cmd.manual)
        w = np.mean([chain.advance(t + 0.0025 * j, 0.0025) for j in range(4)], axis=0)
        np.testing.assert_allclose(pred, w, rtol=1e-9, atol=1e-9, err_msg=f"tick {k}")


def test_unactuated_pitch_is_announced_once():
    al = build_allocation(ChainSpec(frame=FRAME_VECTORED))
    assert al.unactuated_axes == ("M",)
    st = al.initial_state()
    st, c1, _ = al.allocate(st, np.array([0, 0, 0, 0, 5.0, 0]))
    st, c2, _ = al.allocate(st, np.array([0, 0, 0, 0, 5.0, 0]))
    assert c1.notice and "M" in c1.notice and c2.notice is None
    # the pitch request changes nothing and saturates nothing
    assert c1.manual == (0, 0, 500, 0, 0, 0) and not any(c1.saturated)
    heavy = build_allocation(ChainSpec())
    assert heavy.unactuated_axes == ()
    assert heavy.allocate(heavy.initial_state(), np.zeros(6))[1].notice is None


def test_pilot_gain_in_force():
    al = build_allocation(ChainSpec())
    tau = np.array([10.0, -5.0, 3.0, 0.2, 0.1, 0.5])
    _, c05, _ = al.allocate(al.initial_state(), tau)
    _, c10, _ = al.allocate(al.initial_state(), tau, pilot_gain=1.0)
    assert c05.channels == c10.channels
    for i in (0, 1, 3):
        assert abs(c10.manual[i] - c05.manual[i] / 2) <= 2
    assert c10.manual[4:] == c05.manual[4:]           # s, t are not scaled by the gain
    _, rc, _ = dataclasses.replace(al, command_mode="rc_override").allocate(
        dataclasses.replace(al, command_mode="rc_override").initial_state(), tau)
    assert rc.rc_pwm[:6] == c05.channels and rc.rc_pwm[6:] == (65535, 65535)


def test_bad_inputs_are_errors():
    al = build_allocation(ChainSpec())
    with pytest.raises(ValueError):
        al.allocate(al.initial_state(), np.array([np.nan, 0, 0, 0, 0, 0]))
    with pytest.raises(ValueError):
        al.manual_tables(0.0)
    with pytest.raises(ValueError):
        dataclasses.replace(al, frame=7)
    with pytest.raises(ValueError):
        dataclasses.replace(al, T=al.T[:5])
    with pytest.raises(ValueError):
        dataclasses.replace(al, pilot_gain=1.5)
    pos, dirs = thruster_layout(2)
    tilted = list(dirs)
    tilted[4] = (0.3, 0.0, 0.95)            # a vertical that also pushes forward
    with pytest.raises(ValueError):
        Allocation.from_layout(2, pos, tilted, al.curve_pwm_us, al.curve_thrust_N)


def test_reversed_motors_round_trip():
    """MOT_n_DIRECTION = -1 on a motor whose thruster is mounted the other way: the same wrench
    comes out, through the mirrored (weaker-forward) curve of that motor."""
    d = (1, -1, 1, 1, -1, 1, 1, 1)
    spec = ChainSpec(directions=d)
    al = static_allocation(spec)
    chain = build_chain(spec, 0.0025)
    plain = static_allocation(ChainSpec())
    rng = np.random.default_rng(5)
    st = al.initial_state()
    for _ in range(200):
        tau = rng.normal(size=6) * np.array([6, 6, 6, 0.6, 0.6, 0.6])
        st, cmd, _ = al.allocate(st, tau)
        fwd = al.forward_static(cmd)
        assert np.all(np.abs(fwd - tau) <= 0.02 * np.array([60, 60, 90, 35, 20, 16])), (tau, fwd)
        # the vehicle's mixer with those directions gives the PWMs the model predicts
        m = chain.motors
        offs = tuple(c - 1500 for c in _by_input(cmd))
        r, p, y, t, f, l = offs
        radio = [1500 + p, 1500 + r, 1500 + t, 1500 + y, 1500 + f, 1500 + l] + [1500] * 10
        assert tuple(m.pwm(m.mix(*manual_mode_inputs(radio)))) == cmd.motor_pwm
        # a reversed motor runs mirrored around 1500 compared with the plain vehicle (up to
        # the asymmetric curve's different inverse)
        _, c0, _ = plain.allocate(plain.initial_state(), tau)
        assert np.sign(cmd.motor_pwm[1] - 1500) * np.sign(c0.motor_pwm[1] - 1500) <= 0


def test_uniform_fallback_when_coupling_alone_is_out_of_reach():
    """Verticals with almost no roll lever arm cannot cancel the roll moment of large lateral
    forces from the horizontals 8.5 cm below the centre: then one factor scales everything."""
    pos, dirs = thruster_layout(2)
    pos = list(pos)
    for i in range(4, 8):
        x, y, z = pos[i]
        pos[i] = (x, 0.004 * np.sign(y), z)
    base = build_allocation(ChainSpec())
    al = Allocation.from_layout(2, pos, dirs, base.curve_pwm_us, base.curve_thrust_N)
    st = al.initial_state()
    tau = np.array([0.0, 40.0, 5.0, 0.0, 0.0, 0.0])
    st, cmd, _ = al.allocate(st, tau)
    assert cmd.scale[0] == cmd.scale[1] < 1.0
    tgt, fwd = np.asarray(cmd.tau_target), al.forward_static(cmd)
    np.testing.assert_allclose(tgt, cmd.scale[0] * tau, atol=1e-9)
    assert fwd[1] > 0 and fwd[2] > 0
    np.testing.assert_allclose(fwd, tgt, atol=0.3)

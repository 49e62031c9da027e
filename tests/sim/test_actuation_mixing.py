"""sim/thrusters.py: AP_Motors6DOF mixing against hand-computed outputs (both frames, a clipped
and a normalised case, the coupling limit), the T200 against the published table points, the
lag, and the layout: each pilot axis alone pushes the way its name says."""
import math

import numpy as np
import pytest

from relsvc.core import allocation as core_alloc
from sim.pilot import manual_mode_inputs
from sim.thrusters import (FACTORS, FRAME_VECTORED, FRAME_VECTORED_6DOF, KGF_TO_N, T200,
                           ActuatorChain, Motors6DOF, ThrusterBank, allocation_matrix,
                           close_dead_band, t200_curve_at, thruster_layout)


def pwms(frame, roll=1500, pitch=1500, throttle=1500, yaw=1500, forward=1500, lateral=1500,
         directions=()):
    """Motor PWMs for channel values, through MANUAL mode's norm_input and the mixer."""
    radio = [pitch, roll, throttle, yaw, forward, lateral] + [1500] * 10
    m = Motors6DOF(frame, directions)
    return m.pwm(m.mix(*manual_mode_inputs(radio)))


def test_factor_tables_agree_between_vehicle_and_controller():
    for frame in (FRAME_VECTORED, FRAME_VECTORED_6DOF):
        assert np.array_equal(np.array(FACTORS[frame]), np.array(core_alloc.MIX_FACTORS[frame]))


def test_6dof_hand_computed():
    # yaw 0.2, forward 0.5: yfl = (0.2-0.5, -0.2-0.5, -0.2+0.5, 0.2+0.5); 1500 + 400 out
    assert pwms(2, yaw=1580, forward=1700) == [1380, 1220, 1620, 1780, 1500, 1500, 1500, 1500]
    # throttle 0.25 up, roll 0.1, pitch -0.2: rpt_i = r Rf + p Pf - t
    assert pwms(2, throttle=1600, roll=1540, pitch=1420) == \
        [1500] * 4 + [1500 + 40 + 80 - 100, 1500 - 40 + 80 - 100, 1500 + 40 - 80 - 100, 1500 - 40 - 80 - 100]


def test_6dof_normalised():
    # yaw 0.6, forward 0.8: yfl = (-0.2, -1.4, 0.2, 1.4), yfl_max 1.4 -> out = yfl / 1.4;
    # 1500 - 400*0.2/1.4 = 1442.86 truncates to 1442 (toward zero), 1557.14 to 1557
    assert pwms(2, yaw=1740, forward=1820)[:4] == [1442, 1100, 1557, 1900]
    # full throttle up and roll 0.5: rpt = (-0.5, -1.5, -0.5, -1.5) / 1.5 -> 1366.67 -> 1366
    # (section 8: "a saturated 6DOF output gives 1366, not 1367")
    assert pwms(2, throttle=1900, roll=1700)[4:] == [1366, 1100, 1366, 1100]


def test_vectored_clipped_not_normalised():
    # the same yaw 0.6 / forward 0.8 on the 6-thruster frame only clips
    assert pwms(1, yaw=1740, forward=1820) == [1420, 1100, 1580, 1900, 1500, 1500]
    # roll 0.75 with throttle 0.5 up: M5 0.75 - 0.5 = 0.25, M6 -0.75 - 0.5 = -1.25 -> clip
    assert pwms(1, roll=1800, throttle=1700)[4:] == [1600, 1100]


def test_vectored_forward_vertical_coupling():
    # section 8: at gain 1, x=500 with z=1000 leaves servo 3/4 at 1500 (limit 1 - |thr| = 0)
    out = pwms(1, forward=1700, throttle=1900)
    assert out == [1300, 1300, 1500, 1500, 1100, 1100]
    # throttle 0.5: the limit is 0.5 on the motors whose coupling direction matches
    assert pwms(1, forward=1820, throttle=1700)[:4] == [1180, 1180, 1700, 1700]
    assert pwms(1, forward=1180, throttle=1700)[:4] == [1700, 1700, 1180, 1180]
    m = Motors6DOF(1, fv_cplng_k=0.0)                     # MOT_FV_CPLNG_K 0: no limit
    radio = [1500, 1500, 1900, 1500, 1700, 1500] + [1500] * 10
    assert m.pwm(m.mix(*manual_mode_inputs(radio)))[:4] == [1300, 1300, 1700, 1700]
    # the 6DOF frame has no coupling limit
    assert pwms(2, forward=1700, throttle=1900)[:4] == [1300, 1300, 1700, 1700]


def test_motor_direction_reverses_output():
    d = (1, -1, 1, 1, 1, 1, -1, 1)
    assert pwms(2, yaw=1580, forward=1700, throttle=1600, directions=d) == \
        [1380, 1780, 1620, 1780, 1400, 1400, 1600, 1400]
    with pytest.raises(ValueError):
        Motors6DOF(2, (1, 2, 1, 1, 1, 1, 1, 1))


# -- T200 ----------------------------------------------------------------------------------------
PUBLISHED_16V = {1900: 5.25, 1100: -4.07, 1600: 0.60, 1700: 1.82, 1400: -0.48, 1300: -1.44}
PUBLISHED_12V = {1900: 3.71, 1100: -2.90, 1600: 0.39, 1700: 1.28, 1400: -0.32, 1300: -1.02}


@pytest.mark.parametrize("volts,points,band", [(16.0, PUBLISHED_16V, (1472, 1528)),
                                               (12.0, PUBLISHED_12V, (1464, 1536))])
def test_t200_against_published_points(volts, points, band):
    # docs/bluerov2.md 2c (extracted from Blue Robotics' t200_force_plot.js)
    t = T200.at_voltage(volts)
    for pwm, kgf in points.items():
        assert t.thrust(pwm) == pytest.approx(kgf * KGF_TO_N, abs=1e-9)
    lo, hi = band
    assert all(t.thrust(p) == 0.0 for p in range(lo, hi + 1))
    assert t.thrust(lo - 4) < 0 < t.thrust(hi + 4)
    # reverse is weaker: about 78 % of forward at full scale
    for d in range(100, 401, 4):
        assert abs(t.thrust(1500 - d)) < t.thrust(1500 + d)
    assert t.thrust(1100) / -t.thrust(1900) == pytest.approx(0.78, abs=0.02)


def test_t200_voltage_interpolation_and_errors():
    p14, f14 = t200_curve_at(14.0)
    p16, f16 = t200_curve_at(16.0)
    p15, f15 = t200_curve_at(15.0)
    np.testing.assert_allclose(f15, 0.5 * (f14 + f16))
    with pytest.raises(ValueError):
        t200_curve_at(24.0)
    t = T200.at_voltage(16.0)
    assert t.thrust(1000) == t.thrust(1100) and t.thrust(2000) == t.thrust(1900)
    p, f = close_dead_band(p16, f16)
    t_nb = T200(tuple(p), tuple(f))
    assert t_nb.thrust(1500) == 0.0 and t_nb.thrust(1501) > 0.0 and t_nb.thrust(1499) < 0.0
    assert t_nb.thrust(1504) == pytest.approx(0.04 * KGF_TO_N)


def test_first_order_lag():
    pos, dirs = thruster_layout(2)
    bank = ThrusterBank(T200.at_voltage(16.0), pos, dirs, lag_s=0.08)
    bank.set_pwm([1900] * 8)
    F_max = 5.25 * KGF_TO_N
    means = [bank.advance(0.0025)[0] for _ in range(32)]     # 0.08 s
    assert bank.F[0] == pytest.approx(F_max * (1 - math.exp(-1.0)), rel=1e-12)
    # the mean over the whole interval is the integral of the exponential approach
    assert np.mean(means) == pytest.approx(F_max * (1 - (1 - math.exp(-1.0))), rel=1e-12)
    nolag = ThrusterBank(T200.at_voltage(16.0), pos, dirs, lag_s=0.0)
    nolag.set_pwm([1700] * 8)
    assert nolag.advance(0.0025)[3] == pytest.approx(1.82 * KGF_TO_N)


# -- layout ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("frame", [FRAME_VECTORED, FRAME_VECTORED_6DOF])
def test_each_pilot_axis_does_what_its_name_says(frame):
    pos, dirs = thruster_layout(frame)
    T = allocation_matrix(pos, dirs)
    t200 = T200.at_voltage(16.0)
    # channel: (pilot axis, wrench index, expected sign); throttle up is -Z in FRD
    cases = {"forward": (0, 1), "lateral": (1, 1), "throttle": (2, -1), "roll": (3, 1),
             "pitch": (4, 1), "yaw": (5, 1)}
    for axis, (idx, sign) in cases.items():
        out = pwms(frame, **{axis: 1700})
        w = T @ np.array([t200.thrust(p) for p in out])
        if frame == FRAME_VECTORED and axis == "pitch":
            assert np.allclose(w, 0.0)          # no pitch thruster (section 8)
            continue
        assert np.sign(w[idx]) == sign, (axis, w)
        group = w[:3] if idx < 3 else w[3:]
        assert abs(w[idx]) == pytest.approx(np.max(np.abs(group))), (axis, w)
        if idx >= 3:   # couples: a net force only from the T200's weaker reverse
            Fs = np.array([t200.thrust(p) for p in out])
            assert np.linalg.norm(w[:3]) <= 0.25 * np.sum(np.abs(Fs)), (axis, w)
        else:                                   # forces: only the lever-arm torques of the
            assert np.all(np.abs(w[3:]) < 0.1 * abs(w[idx]))   # thrusters' 7-9 cm offset


def test_allocation_matrix_columns():
    T = allocation_matrix([(1.0, 2.0, 3.0)], [(0.0, 0.0, 1.0)])
    np.testing.assert_allclose(T[:, 0], [0, 0, 1, 2.0, -1.0, 0])


def test_chain_no_thrust_when_disarmed():
    from sim.pilot import Pilot
    pos, dirs = thruster_layout(2)
    chain = ActuatorChain(Pilot(), Motors6DOF(2), ThrusterBank(T200.at_voltage(16.0), pos, dirs, 0.0))
    chain.send_manual_control(0.0, 1000, 0, 1000, 0)
    w = chain.advance(0.0, 0.0025)
    assert w == [0.0] * 6 and chain.pwm == [1500] * 8
    chain.pilot.arm(0.01)
    chain.send_manual_control(0.01, 1000, 0, 500, 0)
    chain.advance(0.01, 0.0025)
    w = chain.advance(0.02, 0.0025)
    assert w[0] > 10.0

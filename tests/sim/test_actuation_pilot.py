"""sim/pilot.py against ArduSub's pilot-input rules (docs/ardusub.md sections 1, 2 and 8): values
observed on a real SITL, hand-computed float32 results, override special values, the 50 Hz
read, the failsafe timing, sender acceptance."""
import pytest

from sim.pilot import (CH_FORWARD, CH_LATERAL, CH_PITCH, CH_ROLL, CH_THROTTLE, CH_YAW, Pilot,
                       PilotParams, accept_manual_control, accept_rc_override, initial_gain,
                       manual_control_channels, manual_mode_inputs)


def mc(gain, **kw):
    args = dict(x=0, y=0, z=500, r=0, s=0, t=0)
    args.update(kw)
    return manual_control_channels(gain, 1.0, **args)


# -- MANUAL_CONTROL -> channels ------------------------------------------------------------------
def test_observed_truncation_values():
    # section 8: "at gain 0.5, x=333 gives 1566 (1566.6); at gain 1, x=-333 gives 1366 (1366.8)"
    assert mc(0.5, x=333)[CH_FORWARD] == 1566
    assert mc(1.0, x=-333)[CH_FORWARD] == 1366
    # "s=800 -> 1900", "z=-1000 -> 1100", "x=32767 ... 1900"
    assert mc(0.5, s=800)[CH_PITCH] == 1900
    assert mc(0.5, z=-1000)[CH_THROTTLE] == 1100
    assert mc(0.5, x=32767)[CH_FORWARD] == 1900


def test_float32_not_float64():
    # 0.4 * 0.5 stored as float32 is 0.200000003; -5 * that = -1.0000000149, which float32
    # rounds to -1.0, so 1500 - 1 = 1499 exactly. In float64 the sum is 1498.99999998 -> 1498.
    assert mc(0.5, x=-5)[CH_FORWARD] == 1499
    assert mc(0.5, y=5)[CH_LATERAL] == 1501


def test_scales_and_neutral():
    # default gain 0.5: full stick is +-200 us (section 1); z 0..1000 with 500 neutral
    ch = mc(0.5, x=1000, y=-1000, r=1000, z=1000, s=-400, t=123)
    assert ch == {CH_FORWARD: 1700, CH_LATERAL: 1300, CH_YAW: 1700, CH_THROTTLE: 1700,
                  CH_PITCH: 1100, CH_ROLL: 1623}
    assert mc(0.5, z=0)[CH_THROTTLE] == 1300
    assert set(mc(0.5).values()) == {1500}
    # JS_THR_GAIN 2 at gain 0.5: throttleScale 0.8, base 1500 - 400 = 1100; z=750 -> 1700
    assert manual_control_channels(0.5, 2.0, 0, 0, 750, 0)[CH_THROTTLE] == 1700
    assert manual_control_channels(1.0, 1.0, 0, 0, 1000, 0)[CH_THROTTLE] == 1900


def test_gain_clamps_and_steps():
    assert initial_gain(PilotParams()) == 0.5
    assert initial_gain(PilotParams(js_gain_default=2.0)) == 1.0          # JS_GAIN_MAX
    assert initial_gain(PilotParams(js_gain_default=0.05)) == 0.25        # JS_GAIN_MIN
    assert initial_gain(PilotParams(js_gain_default=0.05, js_gain_min=0.05)) == pytest.approx(0.1)
    p = Pilot()
    p.arm(0.0)
    gains = []
    for i, b in enumerate((11, 0, 11, 0, 11, 0, 12, 0, 12, 0, 12, 0, 12)):  # gain+ x3, gain- x4
        p.manual_control(0.01 * i, 255, 1, 0, 0, 500, 0, buttons=(1 << b) if b else 0)
        gains.append(p.gain)
    # (max - min)/(steps - 1) = 0.25 per press, clamped to 0.25..1
    assert [round(g, 6) for g in gains[::2]] == [0.75, 1.0, 1.0, 0.75, 0.5, 0.25, 0.25]


def test_manual_mode_inputs():
    radio = [1500] * 16
    radio[CH_ROLL - 1], radio[CH_PITCH - 1], radio[CH_THROTTLE - 1] = 1700, 1100, 1900
    radio[CH_YAW - 1], radio[CH_FORWARD - 1], radio[CH_LATERAL - 1] = 1400, 2000, 1000
    roll, pitch, yaw, thr, fwd, lat = manual_mode_inputs(radio)
    assert (roll, pitch, yaw, thr) == (0.5, -1.0, -0.25, 1.0)
    assert (fwd, lat) == (1.0, -1.0)      # norm_input is constrained to -1..1


# -- sender acceptance ---------------------------------------------------------------------------
def test_sender_acceptance():
    p = PilotParams()
    assert accept_manual_control(p, 255, 1)
    for sysid, target in ((1, 1), (200, 1), (255, 0), (255, 2)):   # section 8: all ignored
        assert not accept_manual_control(p, sysid, target)
    assert accept_rc_override(p, 255, 1) and accept_rc_override(p, 255, 0)
    assert not accept_rc_override(p, 1, 1) and not accept_rc_override(p, 255, 2)
    rng = PilotParams(gcs_sysid=250, gcs_sysid_hi=255)
    assert accept_manual_control(rng, 252, 1) and not accept_manual_control(rng, 249, 1)


def test_ignored_sender_is_counted_and_is_not_pilot_input():
    p = Pilot()
    p.arm(0.0)
    assert p.manual_control(0.0, 255, 1, 500, 0, 500, 0)
    assert not p.manual_control(0.01, 1, 1, -500, 0, 500, 0)
    assert p.rejected["sender"] == 1
    p.update(0.02)
    assert p.radio_in[CH_FORWARD - 1] == 1600
    for k in range(1, 400):               # a non-GCS sender keeps talking: still a failsafe
        p.manual_control(0.01 * k, 200, 1, 0, 0, 500, 0)
    p.update(3.02)
    assert not p.armed and p.failsafe_pilot_input


def test_bad_wire_values():
    p = Pilot()
    with pytest.raises(ValueError):
        p.manual_control(0.0, 255, 1, 40000, 0, 500, 0)
    with pytest.raises(TypeError):
        p.manual_control(0.0, 255, 1, 1.5, 0, 500, 0)
    with pytest.raises(ValueError):
        p.rc_channels_override(0.0, 255, 1, [1500] * 19)
    with pytest.raises(ValueError):
        p.rc_channels_override(0.0, 255, 1, [70000])
    with pytest.raises(ValueError):
        PilotParams(fs_pilot_timeout_s=5.0)


# -- RC override special values, last writer -----------------------------------------------------
def test_rc_override_special_values_with_receiver():
    # a receiver present (SITL's own RC, all 1500) makes releases and expiry visible
    p = Pilot(PilotParams(rc_receiver=True))
    p.rc_channels_override(0.0, 255, 1, [1500, 1500, 1500, 1500, 1700, 1600, 1500, 1500])
    p.update(0.0)
    assert p.radio_in[4:6] == [1700, 1600]
    # 65535 on ch5 leaves the override (not refreshed); ch6 refreshed every second
    for k in range(1, 4):
        p.rc_channels_override(float(k), 255, 1, [65535] * 5 + [1650] + [65535] * 2)
    p.update(2.98)
    assert p.radio_in[4:6] == [1700, 1650]
    p.update(3.0)                         # RC_OVERRIDE_TIME 3 s after ch5 was last set
    assert p.radio_in[4:6] == [1500, 1650]
    # 0 releases ch1-8 at once
    p.rc_channels_override(3.1, 255, 1, [65535] * 5 + [0])
    p.update(3.12)
    assert p.radio_in[5] == 1500
    # ch9-16: 0 and 65535 ignore, 65534 releases
    p.rc_channels_override(3.2, 255, 1, [65535] * 8 + [1234, 1300])
    p.update(3.22)
    assert p.radio_in[8:10] == [1234, 1300]
    p.rc_channels_override(3.3, 255, 1, [65535] * 8 + [0, 65535])
    p.update(3.32)
    assert p.radio_in[8:10] == [1234, 1300]
    p.rc_channels_override(3.4, 255, 1, [65535] * 8 + [65534, 65535])
    p.update(3.42)
    assert p.radio_in[8:10] == [1500, 1300]


def test_release_without_receiver_keeps_last_value():
    # read_input only runs on new overrides; a released channel then keeps its radio_in
    p = Pilot()
    p.rc_channels_override(0.0, 255, 1, [65535] * 4 + [1800])
    p.update(0.0)
    p.rc_channels_override(0.01, 255, 1, [65535] * 4 + [0])
    p.update(0.04)
    assert p.radio_in[4] == 1800


def test_last_writer_wins_and_override_disable():
    p = Pilot()
    p.manual_control(0.001, 255, 1, 500, 0, 500, 0)                    # ch5 1600
    p.rc_channels_override(0.002, 255, 1, [65535] * 4 + [1800])
    p.update(0.02)
    assert p.radio_in[4] == 1800
    p.rc_channels_override(0.021, 255, 1, [65535] * 4 + [1200])
    p.manual_control(0.022, 255, 1, -500, 0, 500, 0)                   # 1400
    p.update(0.04)
    assert p.radio_in[4] == 1400
    off = Pilot(PilotParams(rc_override_time_s=0))                      # 0 disables overrides
    off.manual_control(0.0, 255, 1, 1000, 0, 500, 0)
    off.update(0.0)
    assert off.radio_in[4] == 1500
    ign = Pilot(PilotParams(rc_ignore_overrides=True, rc_receiver=True))
    ign.manual_control(0.0, 255, 1, 1000, 0, 500, 0)
    ign.update(0.0)
    assert ign.radio_in[4] == 1500


# -- 50 Hz read ------------------------------------------------------------------------------------
def test_channels_read_at_50_hz():
    p = Pilot(PilotParams(rc_read_phase_s=0.005))
    seen = []
    for k in range(10):                   # MANUAL_CONTROL at 100 Hz, x = 100 k
        t = 0.01 * k
        p.manual_control(t, 255, 1, 100 * k, 0, 500, 0)
        p.update(t + 0.009)               # just before the next message
        seen.append(p.radio_in[CH_FORWARD - 1])
    # reads at 5, 25, 45 ... ms: each sees the newest message; the odd ticks' values (1520,
    # 1560, ...) are superseded before any read uses them
    assert seen == [1500, 1500, 1540, 1540, 1580, 1580, 1620, 1620, 1660, 1660]
    assert p.reads == 5


def test_read_at_the_message_time_sees_it():
    p = Pilot(PilotParams(rc_read_phase_s=0.0))
    p.manual_control(0.02, 255, 1, 1000, 0, 500, 0)     # exactly at a read
    p.update(0.02)
    assert p.radio_in[CH_FORWARD - 1] == 1700
    p.manual_control(0.0401, 255, 1, -1000, 0, 500, 0)  # just after one
    p.update(0.059)
    assert p.radio_in[CH_FORWARD - 1] == 1700
    p.update(0.06)
    assert p.radio_in[CH_FORWARD - 1] == 1300


# -- failsafe ------------------------------------------------------------------------------------
def _feed(p, t_end, x=400):
    k = 0
    while 0.01 * k <= t_end + 1e-9:
        p.manual_control(0.01 * k, 255, 1, x, 0, 500, 0)
        p.update(0.01 * k)
        k += 1


def test_failsafe_neutral_then_disarm_after_timeout():
    p = Pilot()
    p.arm(0.0)
    _feed(p, 1.0)                          # last input at t = 1.0
    assert p.radio_in[CH_FORWARD - 1] == 1580 and not p.failsafe_pilot_input
    p.update(3.98)
    assert p.armed and p.radio_in[CH_FORWARD - 1] == 1580
    p.update(4.0)                          # FS_PILOT_TIMEOUT 3 s after the last input
    assert not p.armed and p.failsafe_pilot_input
    assert p.radio_in[:6] == [1500] * 6
    crit = [e for e in p.events if e[2] == "Lost manual control"]
    assert len(crit) == 1 and crit[0][0] == pytest.approx(4.0) and crit[0][1] == 2
    p.update(10.0)
    assert len([e for e in p.events if e[2] == "Lost manual control"]) == 1   # only once
    p.manual_control(10.0, 255, 1, 0, 0, 500, 0)
    p.update(10.02)
    assert not p.failsafe_pilot_input and not p.armed    # input back, still disarmed


def test_failsafe_modes_and_timeout_parameter():
    warn = Pilot(PilotParams(fs_pilot_input=1, fs_pilot_timeout_s=0.5))
    warn.arm(0.0)
    _feed(warn, 0.2)
    warn.update(0.68)
    assert not warn.failsafe_pilot_input
    warn.update(0.70)
    assert warn.failsafe_pilot_input and warn.armed and warn.radio_in[4] == 1500
    off = Pilot(PilotParams(fs_pilot_input=0))
    off.arm(0.0)
    _feed(off, 0.1)
    off.update(20.0)
    assert off.armed and not off.failsafe_pilot_input and off.radio_in[4] == 1580


def test_sitl_receiver_case_override_expires_no_failsafe():
    # section 8: with the SITL's RC input present, stopping input only lets the override expire
    p = Pilot(PilotParams(rc_receiver=True))
    p.arm(0.0)
    _feed(p, 1.0)
    p.update(3.98)
    assert p.radio_in[4] == 1580
    p.update(4.0)
    assert p.radio_in[4] == 1500 and p.armed and not p.failsafe_pilot_input


def test_r32_is_float32_rounding():
    import numpy as np
    from sim.pilot import r32
    rng = np.random.default_rng(0)
    for x in np.concatenate((rng.normal(size=2000) * 1e3, rng.integers(-400, 401, 500) / 400.0)):
        assert r32(float(x)) == float(np.float32(x))
    # one float32 operation emulated: 0.1f * 3 in float32 differs from the float64 product
    a = r32(0.1)
    assert r32(a * 3.0) == float(np.float32(a) * np.float32(3.0)) != a * 3.0


@pytest.mark.parametrize("phase_s", [0.0, 0.005, 0.0125, 0.0199])
def test_a_read_run_early_by_a_message_still_moves_the_motors(phase_s):
    """A read due between two sub-step boundaries is run when the next message arrives (before
    it, so it sees the previous input); what it changed must still reach the mixer. It did not:
    with the read 19.9 ms after the ticks the motors never left neutral, and the networked
    simulator lost such reads at a phase that varied from run to run."""
    from sim.thrusters import ChainSpec, build_chain
    ch = build_chain(ChainSpec(rc_read_phase_s=phase_s), 0.0025)
    neutral = ch.pwm
    moved_at = None
    for k in range(10):
        t = 0.01 * k
        ch.send_manual_control(t, 500, 0, 500, 0)        # forward, every tick
        for j in range(4):
            ch.advance(t + 0.0025 * j, 0.0025)
        if moved_at is None and ch.pwm != neutral:
            moved_at = t
    assert moved_at is not None and moved_at <= 0.03, (phase_s, moved_at)

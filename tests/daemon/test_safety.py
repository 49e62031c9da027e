"""The safety decisions (relsvc/safety.py) on known cases: every reason to hand back, every
engage blocker, every failsafe of an engaged tick with its exact text (the events, the status
and the log carry it), which one wins when several hold, and the hold-once rule."""
import math
from dataclasses import replace

import pytest

from relsvc import safety as S
from relsvc.config import FailsafeConfig

FS = FailsafeConfig()               # telemetry 0.2 s, object 1 s, 15 m, MANUAL, settle 1 s
PERIOD = 0.01
GUARD = "stability guard: surge score 0.97 over 0.95: neutral"


# -- hand back --------------------------------------------------------------------------------
@pytest.mark.parametrize("armed, mode, why", [
    (True, "MANUAL", None),
    (None, None, "mode changed to None"),               # no heartbeat at all
    (False, "MANUAL", "pilot disarmed"),
    (False, "STABILIZE", "pilot disarmed"),             # disarming is the news, not the mode
    (True, "STABILIZE", "mode changed to STABILIZE"),
    (True, "ALT_HOLD", "mode changed to ALT_HOLD"),
])
def test_hand_back_when_disarmed_or_out_of_the_allowed_modes(armed, mode, why):
    assert S.hand_back(FS, armed, mode) == why


def test_hand_back_follows_the_configured_modes():
    fs = replace(FS, allowed_modes=("MANUAL", "STABILIZE"))
    assert S.hand_back(fs, True, "STABILIZE") is None
    assert S.hand_back(fs, True, "ALT_HOLD") == "mode changed to ALT_HOLD"


# -- engage blockers --------------------------------------------------------------------------
FIT = dict(armed=True, autopilot_mode="MANUAL", telemetry_age_s=0.05, object_ready=True, object_age_s=0.1,
           pose_fault=None, input_ignored=None, since_jump_s=None)


def blockers(**change):
    return S.engage_blockers(FS, **{**FIT, **change})


def test_a_fit_vehicle_engages():
    assert blockers() == []
    assert blockers(since_jump_s=1.0) == []             # settled exactly the configured time


@pytest.mark.parametrize("change, why", [
    (dict(armed=False), "vehicle is not armed"),
    (dict(autopilot_mode="STABILIZE"), "mode STABILIZE not in ['MANUAL']"),
    (dict(telemetry_age_s=0.25), "telemetry 0.25 s old (timeout 0.2 s)"),
    (dict(telemetry_age_s=math.inf), "telemetry inf s old (timeout 0.2 s)"),
    (dict(object_ready=False), "no fresh object estimate"),
    (dict(object_age_s=1.5), "no fresh object estimate"),
    (dict(pose_fault="pose conflict: 2 sources 0.8 m apart"), "pose conflict: 2 sources 0.8 m apart"),
    (dict(input_ignored="ArduSub ignores MANUAL_CONTROL from sysid 255"),
     "ArduSub ignores MANUAL_CONTROL from sysid 255"),
    (dict(since_jump_s=0.25), "the vehicle's estimate jumped 0.25 s ago (EKF reset or glitch; "
                              "consistent for 1.0 s first)"),
])
def test_each_engage_blocker_alone(change, why):
    assert blockers(**change) == [why]


def test_no_heartbeat_blocks_on_arming_and_mode_and_every_reason_is_listed_in_order():
    assert blockers(armed=None, autopilot_mode=None) == ["vehicle is not armed", "mode None not in ['MANUAL']"]
    assert blockers(armed=False, autopilot_mode="ALT_HOLD", telemetry_age_s=0.3, object_ready=False,
                    input_ignored="ignored", since_jump_s=0.5) == [
        "vehicle is not armed", "mode ALT_HOLD not in ['MANUAL']", "telemetry 0.30 s old (timeout 0.2 s)",
        "no fresh object estimate", "ignored",
        "the vehicle's estimate jumped 0.50 s ago (EKF reset or glitch; consistent for 1.0 s first)"]


def test_a_pose_fault_is_only_named_for_a_fresh_estimate():
    assert blockers(object_age_s=2.0, pose_fault="lost lock") == ["no fresh object estimate"]


# -- an engaged tick --------------------------------------------------------------------------
CALM = dict(jump=None, now=100.0, lateness_s=0.0002, period_s=PERIOD, hold_since=None, caught_up_t=99.995,
            telemetry_age_s=0.02,
            object_ready=True, object_age_s=0.05, pose_fault=None, distance_m=3.0, guard_neutral=False,
            guard_reason=None, command_finite=True)


def tick(**change):
    return S.engaged_tick(FS, **{**CALM, **change})


def test_a_calm_tick_flies_on():
    assert tick() == S.TickDecision(False, None, None, None)
    assert tick(distance_m=None, command_finite=None) == S.TickDecision(False, None, None, None)
    assert tick(distance_m=15.0).failsafe is None       # at the limit, not beyond


@pytest.mark.parametrize("change, cause, why", [
    (dict(jump="the vehicle's estimate jumped: position by 2 m"), S.JUMP,
     "the vehicle's estimate jumped: position by 2 m"),
    (dict(telemetry_age_s=0.2031), S.TELEMETRY, "telemetry 0.203 s old (timeout 0.2 s)"),
    (dict(object_age_s=1.25), S.OBJECT, "object estimate 1.250 s old (timeout 1.0 s)"),
    (dict(object_ready=False, object_age_s=math.inf), S.OBJECT, "object estimate inf s old (timeout 1.0 s)"),
    (dict(pose_fault="lost lock: 5 poses refused"), S.POSE_FAULT, "lost lock: 5 poses refused"),
    (dict(distance_m=15.04), S.DISTANCE, "object 15.0 m away (limit 15.0 m)"),
    (dict(distance_m=22.0), S.DISTANCE, "object 22.0 m away (limit 15.0 m)"),
    (dict(guard_neutral=True, guard_reason=GUARD), S.GUARD, GUARD),
    (dict(guard_neutral=True), S.GUARD, "stability guard: neutral"),
    (dict(command_finite=False), S.NONFINITE, "controller produced a non-finite command"),
])
def test_each_failsafe_reason_alone(change, cause, why):
    d = tick(**change)
    assert (d.hold, d.failsafe, d.cause) == (False, why, cause)


def test_the_first_reason_wins():
    everything = dict(jump="jumped", telemetry_age_s=0.5, object_age_s=2.0, pose_fault="fault", distance_m=20.0,
                      guard_neutral=True, command_finite=False)
    order = ["jump", "telemetry_age_s", "object_age_s", "pose_fault", "distance_m", "guard_neutral",
             "command_finite"]
    causes = [S.JUMP, S.TELEMETRY, S.OBJECT, S.POSE_FAULT, S.DISTANCE, S.GUARD, S.NONFINITE]
    for k, cause in enumerate(causes):
        assert tick(**{key: everything[key] for key in order[k:]}).cause == cause


def test_a_late_tick_holds_on_old_inputs_until_the_reader_has_caught_up():
    late, on_time = 0.07, 0.0002
    assert tick(lateness_s=on_time, telemetry_age_s=0.3).cause == S.TELEMETRY   # on time: ages are the truth
    assert tick(lateness_s=late) == S.TickDecision(False, None, None, None)    # late, fresh: nothing to hold for
    assert tick(lateness_s=PERIOD, telemetry_age_s=0.3).cause == S.TELEMETRY   # exactly a period: not a stall

    def episode(steps):
        """steps: (now, lateness, telemetry age, when the reader last caught up)."""
        since, seq = None, []
        for now, lateness, tel_age, caught_up in steps:
            d = tick(now=now, lateness_s=lateness, telemetry_age_s=tel_age, hold_since=since, caught_up_t=caught_up)
            since = d.hold_since
            seq.append("hold" if d.hold else d.cause or "fly")
        return seq
    # a stall at 100.0: the reader still reads its backlog for two ticks, then has it: fresh
    assert episode([(100.0, late, 0.3, 99.6), (100.01, on_time, 0.31, 99.6), (100.02, on_time, 0.32, 99.6),
                    (100.03, on_time, 0.02, 100.025)]) == ["hold", "hold", "hold", "fly"]
    # the reader caught up and the telemetry is still old: the vehicle went quiet, failsafe
    assert episode([(100.0, late, 0.3, 99.6), (100.01, on_time, 0.31, 100.005)]) == ["hold", S.TELEMETRY]
    # a reader that never catches up: the hold ends at the telemetry timeout (0.2 s)
    steps = [(100.0 + 0.01 * k, late if k == 0 else on_time, 0.3 + 0.01 * k, 99.6) for k in range(25)]
    seq = episode(steps)
    assert seq[:20] == ["hold"] * 20 and seq[20] == S.TELEMETRY
    # a hold that ended on fresh inputs leaves none behind: a new stall holds again
    assert episode([(100.0, late, 0.3, 99.6), (100.01, on_time, 0.02, 100.005), (100.5, late, 0.3, 100.1)]) \
        == ["hold", "fly", "hold"]
    # an old object estimate after a stall holds as old telemetry does
    assert tick(lateness_s=late, object_age_s=1.5) == S.TickDecision(True, None, None, 100.0)
    assert tick(lateness_s=on_time, object_age_s=1.5, hold_since=99.99, caught_up_t=99.995).cause == S.OBJECT


def test_a_jump_fails_safe_even_on_a_late_tick_and_leaves_the_hold_memory_alone():
    for since in (None, 99.99):
        d = tick(jump="jumped", lateness_s=0.07, telemetry_age_s=0.3, hold_since=since)
        assert (d.hold, d.cause, d.hold_since) == (False, S.JUMP, since)


def test_the_pure_rule_itself():
    assert S.holds_late_tick(0.07, PERIOD, True, None, 100.0, 99.6, 0.2)           # a stall starts a hold
    assert not S.holds_late_tick(0.07, PERIOD, False, None, 100.0, 99.6, 0.2)      # fresh inputs: none
    assert not S.holds_late_tick(0.005, PERIOD, True, None, 100.0, 99.6, 0.2)      # not late: none
    assert S.holds_late_tick(0.0, PERIOD, True, 100.0, 100.05, 99.9, 0.2)          # reader behind: goes on
    assert not S.holds_late_tick(0.0, PERIOD, True, 100.0, 100.05, 100.01, 0.2)    # reader caught up: ends
    assert not S.holds_late_tick(0.0, PERIOD, True, 100.0, 100.2, 99.9, 0.2)       # bounded by max_hold_s

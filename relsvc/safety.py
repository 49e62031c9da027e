"""The daemon's safety decisions as pure functions: what a tick knows in, the decision and its
reason out (no clock, no link, no state kept here; relsvc/service.py gathers the inputs, acts
on the decision and keeps the one memory the rules need, whether the tick before held).

- hand_back: the pilot (or ArduSub's own failsafe) disarmed or changed mode: the daemon hands
  the vehicle back at once, engaged or in failsafe.
- engage_blockers: why an engage command is refused (none: it is taken).
- engaged_tick: an engaged tick flies on, holds once after a stall of the daemon, or fails
  safe, and why.

`fs` is the configuration's [failsafe] section (relsvc.config.FailsafeConfig). The reasons are
the strings the daemon's events, status and log carry: tests and the analysis read them.
"""
from __future__ import annotations

from dataclasses import dataclass

# what caused a failsafe (TickDecision.cause), in the order engaged_tick checks them
JUMP, TELEMETRY, OBJECT, POSE_FAULT, DISTANCE, GUARD, NONFINITE = (
    "jump", "telemetry", "object", "pose_fault", "distance", "guard", "nonfinite")


def holds_late_tick(lateness_s: float, period_s: float, inputs_old: bool, hold_since: float | None,
                    now: float, caught_up_t: float, max_hold_s: float) -> bool:
    """Whether an engaged tick holds (sends nothing, judges no age) rather than fail safe on
    inputs that look older than their timeout. A hold starts on a tick that starts over a
    period late: the daemon itself was stopped (its computer stalled), and the loop, above the
    MAVLink reader and zenoh in priority, runs before they have read what arrived meanwhile.
    Its newest samples are then as old as the stop even though the vehicle never stopped
    sending (measured: SIGSTOP of the daemon alone for 300 ms failed safe on "telemetry 0.303 s
    old" every time). The hold goes on while the MAVLink reader has not had everything it was
    given handled since the hold began (`caught_up_t` < `hold_since`: it is still reading the
    stall's backlog, which took longer than a tick on a loaded machine), and never longer than
    `max_hold_s` (the telemetry timeout: a failsafe at most that much later than without the
    stall). Once the reader has caught up, old inputs are the vehicle's: failsafe. ArduSub
    keeps the last command meanwhile."""
    if not inputs_old:
        return False
    if hold_since is None:
        return lateness_s > period_s
    return caught_up_t < hold_since and now - hold_since < max_hold_s


def hand_back(fs, armed: bool | None, autopilot_mode: str | None) -> str | None:
    """Why the daemon hands the vehicle back now (disarmed, or a mode outside
    fs.allowed_modes), or None. armed None: no heartbeat at all (its mode is then None too)."""
    if armed is None:
        return f"mode changed to {autopilot_mode}"
    if not armed:
        return "pilot disarmed"
    if autopilot_mode not in fs.allowed_modes:
        return f"mode changed to {autopilot_mode}"
    return None


def engage_blockers(fs, *, armed: bool | None, autopilot_mode: str | None, telemetry_age_s: float,
                    object_ready: bool, object_age_s: float, pose_fault: str | None,
                    input_ignored: str | None, since_jump_s: float | None) -> list[str]:
    """Every reason an engage is refused, in a fixed order; empty: it is taken. armed None: no
    heartbeat. object_ready False: no object estimate (or not yet ready). input_ignored: the
    link's word that ArduSub ignores our input (a wrong sysid, say). since_jump_s: time since
    the vehicle's own estimate last jumped, None if it never did."""
    why = []
    if not armed:
        why.append("vehicle is not armed")
    if autopilot_mode not in fs.allowed_modes:
        why.append(f"mode {autopilot_mode} not in {list(fs.allowed_modes)}")
    if telemetry_age_s > fs.telemetry_timeout_s:
        why.append(f"telemetry {telemetry_age_s:.2f} s old (timeout {fs.telemetry_timeout_s} s)")
    if not object_ready or object_age_s > fs.object_timeout_s:
        why.append("no fresh object estimate")
    elif pose_fault:
        why.append(pose_fault)
    if input_ignored:
        why.append(input_ignored)
    if since_jump_s is not None and since_jump_s < fs.estimate_settle_s:
        why.append(f"the vehicle's estimate jumped {since_jump_s:.2f} s ago (EKF reset or "
                   f"glitch; consistent for {fs.estimate_settle_s} s first)")
    return why


@dataclass(frozen=True)
class TickDecision:
    """What an engaged tick does: hold (send nothing this tick), fail safe with `failsafe` as
    the reason (`cause` one of this module's constants), or neither (fly on). hold_since is when
    the hold in progress began, for the next tick (None: none; unchanged when the rule was not
    asked: a jump)."""
    hold: bool
    failsafe: str | None
    cause: str | None
    hold_since: float | None


def engaged_tick(fs, *, jump: str | None, now: float, lateness_s: float, period_s: float,
                 hold_since: float | None, caught_up_t: float, telemetry_age_s: float, object_ready: bool, object_age_s: float,
                 pose_fault: str | None, distance_m: float | None, guard_neutral: bool,
                 guard_reason: str | None, command_finite: bool | None) -> TickDecision:
    """The decision of an engaged tick, first match wins: a jump of the vehicle's estimate
    (`jump`, its event text), a hold after a stall (holds_late_tick), telemetry or the object
    estimate older than their timeouts, a pose fault, the object farther than the limit
    (distance_m None: no relative pose), the stability guard's neutral (`guard_reason`, its
    message), a non-finite command (command_finite None: the step gave none)."""
    def failsafe(reason: str, cause: str, since: float | None = None) -> TickDecision:
        return TickDecision(False, reason, cause, since)

    if jump:
        return failsafe(jump, JUMP, hold_since)
    tel_old = telemetry_age_s > fs.telemetry_timeout_s
    obj_old = not object_ready or object_age_s > fs.object_timeout_s
    if holds_late_tick(lateness_s, period_s, tel_old or obj_old, hold_since, now, caught_up_t,
                       fs.telemetry_timeout_s):
        return TickDecision(True, None, None, now if hold_since is None else hold_since)
    if tel_old:
        return failsafe(f"telemetry {telemetry_age_s:.3f} s old (timeout {fs.telemetry_timeout_s} s)",
                        TELEMETRY)
    if obj_old:
        return failsafe(f"object estimate {object_age_s:.3f} s old (timeout {fs.object_timeout_s} s)", OBJECT)
    if pose_fault:
        return failsafe(pose_fault, POSE_FAULT)
    if distance_m is not None and distance_m > fs.max_relative_distance_m:
        return failsafe(f"object {distance_m:.1f} m away (limit {fs.max_relative_distance_m} m)", DISTANCE)
    if guard_neutral:
        return failsafe(guard_reason or "stability guard: neutral", GUARD)
    if command_finite is False:
        return failsafe("controller produced a non-finite command", NONFINITE)
    return TickDecision(False, None, None, None)

"""The relsvc daemon: the 100 Hz loop, its watchdogs and the engage/failsafe state machine.

One tick, on absolute deadlines (t0 + k * period; a late tick never makes the next one early):
read the newest samples (the MAVLink reader thread and the zenoh callback only store them),
take queued commands, run `core.step` (estimator -> TDC -> allocation), decide (the pure rules of
relsvc/safety.py), send, and hand the tick record to the recorder's queue. Nothing here blocks on I/O: the link's sends are
non-blocking (a send that would block is dropped and counted), the recorder's queue drops when
full (counted), and the status is published by zenoh's own thread from the dict handed over.

States
- waiting:  no autopilot heartbeat yet, or its telemetry is older than the timeout.
- ready:    telemetry is fresh; the controller runs (its estimator keeps tracking) but nothing
            is sent, so the pilot's GCS has the vehicle.
- engaged:  on an engage command only, and only while armed, in an allowed mode (MANUAL by
            default), with fresh telemetry and a fresh object estimate. Commands are sent.
- failsafe: engaged, but telemetry older than its timeout (0.2 s), the object estimate older
            than its timeout (1 s), poses that contradict it (a conflict or a lost lock, see
            the estimator's pose gate), the object farther than the limit, or a jump of the
            vehicle's own estimate (an EKF reset or glitch: the estimator restarts on the new
            value): neutral commands are sent. It stays there until a disengage (-> ready) or a
            new engage; after a jump an engage waits until the estimate has been consistent
            for failsafe.estimate_settle_s.
A pilot disarming or changing mode disengages at once (engaged or failsafe -> ready); every
hand-back (those, and a disengage command) sends one neutral command, then nothing: ArduSub
would otherwise keep our last command until its pilot-input timeout. Nothing re-engages
without a new command, and an engage while engaged changes nothing (no reset: the reference's
t_ref goes on). On shutdown: neutral commands, closed log.

While not engaged the controller's delayed values are reset every tick (the wrench acting on
the vehicle is the pilot's, not ours), so an engage starts the TDE from rest; the estimator's
state is kept. The tick record says when a reset happened, so the replay reproduces it.
"""
from __future__ import annotations

import gc
import logging
import math
import os
import signal
import threading
import time
from array import array
from dataclasses import replace

from relsvc.align import TelemetryAligner
from relsvc.logclock import LogClock
from relsvc.core.estimator import pose_gate_counts
from relsvc.core.step import StepInputs, StepParams, disengaged_state, initial_state, step
from relsvc.core.estimator import vehicle_jumps
from relsvc.core.views import raw
from relsvc.osthread import ThreadSchedStat
from relsvc.logs import TICK_TOPIC, TOPIC_EVENT, event_record, tick_record, timing_record
from relsvc.safety import NONFINITE, engage_blockers, engaged_tick, hand_back

log = logging.getLogger("relsvc.service")

WAITING, READY, ENGAGED, FAILSAFE = "waiting", "ready", "engaged", "failsafe"
NEUTRAL_MANUAL = (0, 0, 500, 0, 0, 0)          # MANUAL_CONTROL: z 500 is no vertical thrust
NEUTRAL_RC = (1500,) * 6 + (65535, 65535)       # RC override ch1..6 neutral, ch7/8 untouched
GC_SLACK_S = 3e-3       # collect garbage only when at least this long is left before the next tick
GC_FORCE = 20           # ... unless it has been put off this many times the usual threshold
KICK_EVERY = 20         # wake the recorder's writer every 20 ticks, right after the tick: its batch
                        # (~45 records, ~1-2 ms) then runs while the loop sleeps, not inside a tick,
                        # and pays the writer's cold-cache start once for 20 ticks


def _finite(seq) -> bool:
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in seq)


class LoopFigures:
    """Per-tick timing kept as figures: preallocated, no allocation on the 100 Hz path, and
    plain array.array items (numpy's item assignment would be the tick's first numpy call
    after the sleep, ~30 us cold). Columns: FIELDS, in seconds."""
    FIELDS = ("lateness_s", "compute_s", "to_send_s", "sample_age_s")

    def __init__(self, capacity: int = 1 << 17):
        self.capacity = capacity
        self.n = 0
        self.deadline_misses = 0
        self._cols = tuple(array("d", [math.nan]) * capacity for _ in self.FIELDS)

    def add(self, lateness, compute, to_send, sample_age):
        i = self.n % self.capacity
        a, b, c, d = self._cols
        a[i] = lateness
        b[i] = compute
        c[i] = to_send
        d[i] = sample_age
        self.n += 1

    def summary(self, window: int | None = None) -> dict:
        """Percentiles over every kept tick, or over the newest `window` ticks (the status asks
        once a second for the newest 500: plain floats, ~0.2 ms where numpy took ~2 ms)."""
        m = min(self.n, self.capacity)
        w = m if window is None else min(window, m)
        start = (self.n - w) % self.capacity

        def pct(col, qs, scale, fn=None):
            a = self._cols[col]
            vals = a[start:start + w] + (a[:start + w - self.capacity] if start + w > self.capacity else a[:0])
            vals = sorted(v if fn is None else fn(v) for v in vals if math.isfinite(v))
            return [percentile_sorted(vals, q) * scale for q in qs] if vals else [None] * len(qs)
        jit99, jitmax = pct(0, (99, 100), 1e3, abs)
        tick50, tick99 = pct(1, (50, 99), 1e6)
        age50, age99 = pct(3, (50, 99), 1e3)
        return {"ticks": self.n, "deadline_misses": self.deadline_misses,
                "period_jitter_p99_ms": jit99, "period_jitter_max_ms": jitmax,
                "tick_p50_us": tick50, "tick_p99_us": tick99,
                "tick_to_send_p99_ms": pct(2, (99,), 1e3)[0],
                "sample_age_p50_ms": age50, "sample_age_p99_ms": age99}


def percentile_sorted(vals: list, q: float) -> float:
    """The q-th percentile of sorted values, interpolated linearly (numpy's default method)."""
    pos = (len(vals) - 1) * q / 100.0
    lo = int(pos)
    hi = min(lo + 1, len(vals) - 1)
    return vals[lo] + (vals[hi] - vals[lo]) * (pos - lo)


class Service:
    """The daemon's loop around a MAVLink link, a zenoh link and a recorder (any may be absent
    in tests: recorder None records nothing). `params` is the StepParams built from the config.
    `live` (relsvc.io.live.LiveView) gets the records the recorder gets; `log_clock` maps the
    loop's clock to their log times (pass the recorder's)."""

    SPIN_S = 5e-5           # the last part of the wait spent spinning (run())

    def __init__(self, cfg, params: StepParams, link, zlink, recorder=None, *,
                 clock=time.monotonic, references: dict | None = None, live=None,
                 log_clock: LogClock | None = None):
        self.cfg = cfg
        self.params = params
        self.link = link
        self.zlink = zlink
        self.recorder = recorder
        self.live = live
        self.log_clock = LogClock() if log_clock is None else log_clock
        self.clock = clock
        self.references = references or {}
        self.period = 1.0 / cfg.controller.rate_hz
        self._status_every = max(1, round(cfg.controller.rate_hz / cfg.zenoh.status_hz))   # ticks
        self.state = initial_state(params)
        self.mode = WAITING
        self.reason = "no autopilot heartbeat yet"
        self.t_engage: float | None = None
        self.seq = 0
        self.figures = LoopFigures()
        self.events: list = []                      # (t, kind, message) kept for the status
        self._seen = {"attitude": None, "position": None}
        self._stop = threading.Event()
        self._last_out = None
        self._sent_count = 0
        self._neutral_sent = 0
        self._nonfinite_blocked = 0
        self._held_late = 0                         # late ticks that held instead of judging ages
        self._hold_since: float | None = None       # ... and when the hold in progress began
        self.errors = 0                             # ticks that raised (logged, counted)
        self._summary = None                        # (seq, loop figures) for the status
        self._engaged_now = False                   # an engage was accepted in this tick
        self._inputs = None                         # this tick's StepInputs, once built
        self._gain_in_use = getattr(params.actuation, "pilot_gain", None)
        self._announced: set = set()
        self.Mbar_override: tuple | None = None     # the tune procedure's Mbar (StepInputs.Mbar)
        self.model_inertia_override: tuple | None = None    # ... its M_eff (StepInputs.model_inertia)
        self._pending_references: list = []         # use_reference(), for the next tick
        self._guard_actions = 0
        self._guard_reason: str | None = None
        self._jumps = (0, 0)                        # the estimator's vehicle jumps (position, attitude)
        self._t_jump: float | None = None           # ... and when the newest was seen
        self.cpu_s = 0.0
        self.wall_s = 0.0
        c = cfg.controller
        self.aligner = TelemetryAligner(self.period, c.telemetry_lead_ms * 1e-3) if c.align_telemetry else None
        self.phase_s = 0.0                          # run()'s deadlines: t0 + k period + phase_s
        # run(), since the last tick began: the process's CPU, and the loop thread's time
        # runnable but waiting for its CPU and its wake-ups (the kernel's schedstat)
        self._tick_cpu_s: float | None = None
        self._tick_sched: tuple | None = None

    # -- events and status -------------------------------------------------------------------
    def _guard_event(self, now: float, verdict) -> None:
        """Every action of the stability guard (relsvc/core/guard.py) is an event; a neutral
        one is also the reason of the failsafe it causes."""
        self._guard_actions += 1
        if verdict.action == "neutral":
            self._guard_reason = verdict.message
        self._event(now, "guard", verdict.message, action=verdict.action, axis=verdict.axis,
                    Mbar_scale=list(verdict.scale))

    def _event(self, now: float, event_kind: str, message: str, /, **detail) -> None:
        # positional-only: a detail may itself be called `kind` (a reference command's)
        log.info("%s: %s", event_kind, message)
        self.events.append((now, event_kind, message))
        del self.events[:-20]
        self._publish(TOPIC_EVENT, event_record(event_kind, message, detail or None, int(now * 1e9)))

    def _publish(self, topic: str, rec: dict) -> None:
        """A record to the log and the live view, at the log time of its monotonic t_ns."""
        t = self.log_clock.wall_ns(rec["t_ns"])
        if self.recorder is not None:
            self.recorder.record(topic, rec, t)
        if self.live is not None:
            self.live.record(topic, rec, t)

    def _set_mode(self, now: float, mode: str, reason: str) -> None:
        if mode != self.mode:
            self._event(now, "state", f"{self.mode} -> {mode}: {reason}", old=self.mode, new=mode,
                        reason=reason)
        self.mode, self.reason = mode, reason

    def _loop_summary(self) -> dict:
        """The loop figures over the newest 500 ticks, recomputed once a second (percentiles
        cost ~1 ms: at the 10 Hz status rate they would be a tenth of the loop's CPU)."""
        if self._summary is None or self.seq - self._summary[0] >= 100:
            self._summary = (self.seq, self.figures.summary(window=500))
        return self._summary[1]

    def status(self, now: float) -> dict:
        est = None if self._last_out is None else self._last_out.estimate
        att, pos = self.link.attitude, self.link.position
        return {
            "t_ns": int(now * 1e9), "state": self.mode, "reason": self.reason,
            "engaged_s": None if self.t_engage is None else now - self.t_engage,
            "ages_s": {"attitude": None if att is None else now - att.t_rx,
                       "position": None if pos is None else now - pos.t_rx,
                       "object": None if est is None or not math.isfinite(est.pose_age_s) else est.pose_age_s},
            # the estimator's pose gate (docs/pose_gate.md): outliers refused, re-acquisitions, fault
            "pose_gate": None if self.state.estimator is None else
            {**pose_gate_counts(self.state.estimator),
             "fault": None if est is None or not est.pose_fault else est.pose_fault},
            "sent": self._sent_count, "neutral_sent": self._neutral_sent,
            "nonfinite_blocked": self._nonfinite_blocked, "errors": self.errors,
            "held_late_ticks": self._held_late,
            "vehicle_jumps": dict(zip(("position", "attitude"), self._jumps)),
            "loop": self._loop_summary(),
            "telemetry_align": None if self.aligner is None else
            {"locked": self.aligner.locked, "shift_ms": self.phase_s * 1e3},
            "mavlink": self.link.report(),
            "zenoh": self.zlink.counters() if self.zlink is not None else None,
            "recorder": None if self.recorder is None else self.recorder.stats(),
            "live": None if self.live is None else self.live.stats(),
            "events": [f"{k}: {m}" for _, k, m in self.events[-5:]],
            "guard": self._guard_status(),
        }

    def _guard_status(self) -> dict:
        g = self.params.guard
        v = None if self._last_out is None else self._last_out.guard
        return {"mode": g.mode, "actions": self._guard_actions,
                "Mbar": None if v is None else [m * s for m, s in zip(self.params.gains.floats[0], v.scale)],
                "score": None if v is None else [round(x, 3) for x in v.score]}

    # -- commands ----------------------------------------------------------------------------
    def _engage_blockers(self, now: float, est) -> list[str]:
        st = self.link.status
        return engage_blockers(self.cfg.failsafe, armed=None if st is None else st.armed,
                               autopilot_mode=None if st is None else st.mode,
                               telemetry_age_s=self._telemetry_age(now),
                               object_ready=est is not None and est.ready,
                               object_age_s=math.inf if est is None else est.pose_age_s,
                               pose_fault=None if est is None else est.pose_fault,
                               input_ignored=self.link.input_ignored,
                               since_jump_s=None if self._t_jump is None else now - self._t_jump)

    def _handle(self, now: float, cmd) -> None:
        est = None if self._last_out is None else self._last_out.estimate
        if cmd.cmd == "engage":
            if self.mode == ENGAGED:
                # a repeated engage changes nothing: a reset here would restart the TDE and the
                # reference (t_ref back to 0: a step in the desired pose) at every repeat
                self._event(now, "command", f"engage #{cmd.id}: already engaged", id=cmd.id)
                return
            why = self._engage_blockers(now, est)
            if why:
                self._event(now, "command", f"engage #{cmd.id} refused: {'; '.join(why)}", id=cmd.id)
                return
            self.t_engage = now
            self._engaged_now = True            # this tick starts from a reset state (logged)
            self._set_mode(now, ENGAGED, f"engage command #{cmd.id}")
        elif cmd.cmd == "disengage":
            self.disengage(now, f"disengage command #{cmd.id}")
        elif cmd.cmd == "reference":
            if self.mode in (ENGAGED, FAILSAFE):
                self._event(now, "command", f"reference #{cmd.id} refused: disengage first "
                            "(a new reference while engaged would be a step)", id=cmd.id)
                return
            self._use_reference(now, cmd.reference, cmd.kind, cmd.params, f"reference #{cmd.id}", id=cmd.id)

    def event(self, now: float, kind: str, message: str, **detail) -> None:
        """From the loop's thread (a hook): an event in the log and the status, as the
        daemon's own."""
        self._event(now, kind, message, **detail)

    def use_reference(self, reference, kind: str, params, what: str) -> None:
        """From the loop's thread: fly `reference` (the configuration's `kind` with `params`)
        from the next tick on, taken like a reference command at that tick's start."""
        self._pending_references.append((reference, kind, params, what))

    def _use_reference(self, now: float, reference, kind: str, params, what: str, **detail) -> None:
        # the event the replay applies from this time on (before this tick's step)
        self.params = replace(self.params, reference=reference)
        self._event(now, "command", f"{what}: {kind}", kind=kind, params=params, **detail)

    def disengage(self, now: float, reason: str) -> None:
        """From the loop's thread (a tick, or an on_tick hook such as the tune procedure's):
        hand the vehicle back, one neutral command if we were flying, then nothing."""
        if self.mode in (ENGAGED, FAILSAFE):
            # ArduSub keeps a pilot input until the next one or its timeout (RC_OVERRIDE_TIME,
            # FS_PILOT_TIMEOUT): going quiet would leave our last command acting
            self._send(self._neutral())
            self._neutral_sent += 1
        self.t_engage = None
        ok = self.link.status is not None and self._telemetry_age(now) <= self.cfg.failsafe.telemetry_timeout_s
        self._set_mode(now, READY if ok else WAITING, reason)

    # -- the tick ----------------------------------------------------------------------------
    def _telemetry_age(self, now: float) -> float:
        att, pos = self.link.attitude, self.link.position
        if att is None or pos is None:
            return math.inf
        return now - min(att.t_rx, pos.t_rx)

    def _new(self, name: str, sample):
        """The sample if it arrived since the last tick, as a tuple for StepInputs."""
        if sample is None or sample is self._seen[name]:
            return ()
        self._seen[name] = sample
        return (sample,)

    def _pilot_gain(self, now: float) -> float | None:
        """ArduSub scales MANUAL_CONTROL by the PilotGain in force (a changed JS_GAIN_DEFAULT
        only applies after a reboot), so the allocation is told the gain ArduSub reports; None
        (the configured gain) until one arrives or with pilot_gain_policy "assume"."""
        if self.cfg.vehicle.pilot_gain_policy != "read":
            return None
        g = self.link.pilot_gain
        if g is None or not (math.isfinite(g.value) and 0.0 < g.value <= 1.0):
            return None
        if g.value != self._gain_in_use:
            self._event(now, "pilot_gain", f"PilotGain {g.value:g} in force (was {self._gain_in_use})")
            self._gain_in_use = g.value
        return float(g.value)

    def tick(self, now: float, deadline: float) -> None:
        fs = self.cfg.failsafe
        for c in (self.zlink.take_commands() if self.zlink is not None else ()):
            self._handle(now, c)
        while self._pending_references:
            self._use_reference(now, *self._pending_references.pop(0))
        gain = self._pilot_gain(now)
        st = self.link.status
        # the pilot (or ArduSub's own failsafe) disarmed or changed mode: hand back at once
        if self.mode in (ENGAGED, FAILSAFE):
            why = hand_back(fs, None if st is None else st.armed, None if st is None else st.mode)
            if why is not None:
                self.disengage(now, why)
        tel_age = self._telemetry_age(now)
        if self.mode == WAITING and st is not None and tel_age <= fs.telemetry_timeout_s:
            self._set_mode(now, READY, "telemetry fresh")
        elif self.mode == READY and tel_age > fs.telemetry_timeout_s:
            self._set_mode(now, WAITING, f"telemetry {tel_age:.2f} s old")

        reset = self.mode != ENGAGED or self._engaged_now
        self._engaged_now = False
        if reset:
            self.state = disengaged_state(self.params, self.state)
        att, pos = self.link.attitude, self.link.position
        inputs = StepInputs(t_ref=0.0 if self.t_engage is None else now - self.t_engage, t=now,
                            attitude=self._new("attitude", att),
                            position=self._new("position", pos),
                            poses=() if self.zlink is None else self.zlink.take_poses(),
                            pilot_gain=gain, Mbar=self.Mbar_override, model_inertia=self.model_inertia_override)
        self._inputs = (reset, inputs)
        self.state, out = step(self.params, self.state, inputs)
        t_computed = self.clock()
        self._last_out = out
        if out.guard is not None and out.guard.action is not None:
            self._guard_event(now, out.guard)
        jumped = self._estimate_jumps(now)

        hold, sent_at, sent = False, None, None
        if self.mode == ENGAGED:
            est = out.estimate
            cmd = None if out.commands is None else self._command_of(out.commands)
            d = engaged_tick(fs, jump=jumped, now=now, lateness_s=now - deadline, period_s=self.period,
                             hold_since=self._hold_since, caught_up_t=self.link.caught_up_t,
                             telemetry_age_s=tel_age,
                             object_ready=est is not None and est.ready,
                             object_age_s=math.inf if est is None else est.pose_age_s,
                             pose_fault=None if est is None else est.pose_fault,
                             distance_m=None if out.rel is None else math.hypot(*raw(out.rel, "P")),
                             guard_neutral=out.guard is not None and out.guard.neutral,
                             guard_reason=self._guard_reason,
                             command_finite=None if cmd is None else _finite(cmd))
            self._hold_since = d.hold_since
            hold = d.hold
            if hold:
                self._held_late += 1
            elif d.failsafe is not None:
                if d.cause == NONFINITE:
                    self._nonfinite_blocked += 1
                self._set_mode(now, FAILSAFE, d.failsafe)
            elif cmd is not None:
                sent = cmd
        if self.mode == FAILSAFE:
            sent = self._neutral()
            self._neutral_sent += 1
        if sent is not None:
            sent_at = self._send(sent)
            if sent_at is not None:
                self._sent_count += 1
        if out.commands is not None and out.commands.notice and "notice" not in self._announced:
            self._announced.add("notice")
            self._event(now, "actuation", out.commands.notice)

        age = math.nan if att is None else now - att.t
        self.figures.add(now - deadline, t_computed - now,
                         math.nan if sent_at is None else sent_at - now, age)
        if inputs.position and self.aligner is not None:
            # moves the next deadlines (run()). LOCAL_POSITION_NED: one message at the attitude's
            # rate (the same ArduSub bucket by default), where the attitude has two streams at
            # two phases. From its arrival, not its stamp: the tick must follow the reader.
            self.phase_s += self.aligner.update(deadline - pos.t_rx)
        if self.recorder is not None or self.live is not None:
            self._record(now, deadline, reset, inputs, out, sent, sent_at, t_computed, att)
        self.seq += 1
        if self.zlink is not None and self.seq % self._status_every == 0:
            self.zlink.set_status(self.status(now))
        if self.recorder is not None and self.seq % KICK_EVERY == 0:
            self.recorder.kick()
        if self.live is not None:
            self.live.kick()

    def _estimate_jumps(self, now: float) -> str | None:
        """A jump of ArduSub's own position or attitude in this tick (the estimator restarted
        its vehicle filter on the new value): an event, and what the failsafe says. None
        without one."""
        est = self.state.estimator
        jumps = (0, 0) if est is None else vehicle_jumps(est)
        if jumps == self._jumps:
            return None
        m, rad = est.last_jump
        what = [w for w, n, n0 in zip((f"position by {m:.4g} m", f"attitude by {math.degrees(rad):.4g} deg"),
                                      jumps, self._jumps) if n > n0]
        self._jumps = jumps
        self._t_jump = now
        text = (f"the vehicle's estimate jumped: {' and '.join(what)}, beyond what it can move in the "
                "time (EKF reset or glitch); it restarts on the new value")
        self._event(now, "estimate", text, jumps=dict(zip(("position", "attitude"), jumps)))
        return text

    def _manual(self) -> bool:
        return self.cfg.mavlink.command == "manual_control"

    def _neutral(self) -> tuple:
        return NEUTRAL_MANUAL if self._manual() else NEUTRAL_RC

    def _command_of(self, commands) -> tuple:
        return tuple(commands.manual) if self._manual() else tuple(commands.rc_pwm)

    def _send(self, cmd: tuple):
        if self._manual():
            return self.link.send_manual_control(*cmd)
        return self.link.send_rc_override(cmd)

    def _record(self, now, deadline, reset, inputs, out, sent, sent_at, t_computed, att) -> None:
        # att: the attitude the tick read at its start, not the link's newest (one may have
        # arrived while it computed: its age would be the log's and not the tick's)
        rec = tick_record(seq=self.seq, t_ns=int(now * 1e9), deadline_ns=int(deadline * 1e9),
                               state=self.mode, reason=self.reason, reset=reset, inputs=inputs, out=out,
                               sent=sent, sent_ok=sent_at is not None,
                               timing=timing_record(now, deadline, t_computed, sent_at,
                                                    None if att is None else att.t, self._tick_cpu_s,
                                                    self._tick_sched))
        self._publish(TICK_TOPIC, rec)

    # -- the loop ----------------------------------------------------------------------------
    @property
    def last_out(self):
        """The newest tick's StepOutputs (estimate, relative pose, terms, commands, guard), or
        None before the first tick: read-only, for hooks and helpers that watch the loop."""
        return self._last_out

    def stop(self) -> None:
        """End the loop after the current tick (any thread)."""
        self._stop.set()

    @property
    def stopping(self) -> bool:
        """stop() was called (or a signal came)."""
        return self._stop.is_set()

    def wait_stopped(self, timeout: float | None = None) -> bool:
        """Block until stop() is called, or timeout; whether it was."""
        return self._stop.wait(timeout)

    def run(self, duration_s: float | None = None, on_tick=None) -> dict:
        """Tick on absolute deadlines until stop() (or a signal, or duration_s). Sleeps to just
        before each deadline and spins the last SPIN_S: the sleep's wake-up error is what would
        otherwise show as jitter. Measured in 40 s dry runs: 0.2 ms of spin cost 1.5 % of a core
        more than 0.05 ms, for a period jitter p99 of 0.18 against 0.24 ms."""
        gc_on = gc.isenabled()
        gc.collect()
        gc.freeze()             # what start-up built is never collected: a full pass stays short
        gc.disable()            # ... and the collector runs after a tick, never inside one
        t0 = self.clock()
        cpu0 = time.process_time()
        k = 0
        spin = self.SPIN_S
        cpu_prev = sched_prev = None
        sched = ThreadSchedStat()
        try:
            while not self._stop.is_set():
                deadline = t0 + k * self.period + self.phase_s
                if duration_s is not None and deadline - t0 >= duration_s:
                    break
                now = self.clock()
                if now < deadline - spin:
                    time.sleep(deadline - spin - now)
                while (now := self.clock()) < deadline:
                    pass
                # per tick in the log: every thread's CPU (what the daemon costs), and whether
                # the loop's thread was woken and kept waiting (for its CPU, or the GIL: a
                # wake-up every switch interval) or not woken at all, as in a pause of the
                # whole machine (analysis._misses_in_pauses)
                cpu, sch = time.process_time(), sched.sample()
                self._tick_cpu_s = None if cpu_prev is None else cpu - cpu_prev
                self._tick_sched = (None if sch is None or sched_prev is None else
                                    ((sch[1] - sched_prev[1]) * 1e-9, sch[2] - sched_prev[2]))
                cpu_prev, sched_prev = cpu, sch
                try:
                    self._inputs = None
                    self.tick(now, deadline)
                except Exception as e:          # a bug must not leave thrusters running
                    self._tick_failed(now, deadline, e)
                if on_tick is not None:
                    on_tick(self, now)
                k += 1
                self._collect_garbage(t0 + k * self.period + self.phase_s)
                late = self.clock() - (t0 + k * self.period + self.phase_s)
                if late > 0:
                    # this tick ran past the next deadline: count the misses and skip them,
                    # never burst to catch up
                    missed = int(late / self.period) + 1
                    self.figures.deadline_misses += missed
                    k += missed
        finally:
            self.wall_s = self.clock() - t0
            self.cpu_s = time.process_time() - cpu0
            sched.close()
            gc.unfreeze()
            if gc_on:
                gc.enable()
            self.shutdown()
        return self.figures.summary()

    def _collect_garbage(self, next_deadline: float) -> None:
        """The garbage collector's work, done between ticks: automatic collection (disabled in
        run()) would strike wherever an allocation crosses its threshold, often inside a tick
        before the send (measured: young collections up to 2.5 ms, full ones 20-28 ms, the main
        cause of the loop's p99 lateness and its missed deadlines). Same generations and
        thresholds as the automatic collector, at a moment with time to spare."""
        c0, c1, c2 = gc.get_count()
        t0, t1, t2 = gc.get_threshold()
        if c0 < t0:
            return
        if c0 < GC_FORCE * t0 and next_deadline - self.clock() < GC_SLACK_S:
            return
        gen = 2 if c2 >= t2 and c1 >= t1 else 1 if c1 >= t1 else 0
        gc.collect(gen)

    def _tick_failed(self, now: float, deadline: float, e: Exception) -> None:
        self.errors += 1
        if self.errors <= 3 or self.errors % 1000 == 0:
            log.exception("tick %d failed", self.seq)
            self._event(now, "error", f"tick {self.seq} failed ({self.errors} so far): {type(e).__name__}: {e}")
        if self.mode in (ENGAGED, FAILSAFE):
            self._set_mode(now, FAILSAFE, f"controller error: {type(e).__name__}: {e}")
            try:
                self._send(self._neutral())
                self._neutral_sent += 1
            except Exception:
                log.exception("neutral command failed")
        self.state = disengaged_state(self.params, self.state)
        if self._inputs is not None:
            # the inputs that made it fail, so the replay can run (and fail on) the same tick
            reset, inputs = self._inputs
            self._publish(TICK_TOPIC, {
                "seq": self.seq, "t_ns": int(now * 1e9), "deadline_ns": int(deadline * 1e9),
                "state": self.mode, "reason": self.reason, "reset": reset, "inputs": inputs,
                "timing": timing_record(now, deadline, self.clock(), None, None, self._tick_cpu_s,
                                        self._tick_sched),
                "error": f"{type(e).__name__}: {e}"})
        self._inputs = None
        self.seq += 1

    def shutdown(self) -> None:
        """Neutral commands if we were flying, then stop. The log is closed by the owner."""
        now = self.clock()
        if self.mode in (ENGAGED, FAILSAFE):
            for _ in range(3):
                self._send(self._neutral())
                self._neutral_sent += 1
            self._event(now, "shutdown", "neutral commands sent, disengaged")
            self.t_engage = None
            self.mode, self.reason = READY, "shut down"


def install_signal_handlers(service: Service) -> None:
    """SIGINT/SIGTERM end the loop after the current tick (then neutral, then the log closes)."""
    def handler(signum, frame):
        service.stop()
    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


_LOOP_CPU: int | None = None     # the CPU tune_process kept for the loop thread, if any


def tune_process(priority: int, pin: bool = False) -> str:
    """Make this process fit to run the loop, before its links and recorder start: a short GIL
    switch interval (the MAVLink reader, zenoh and the recorder's writer threads otherwise hold
    the GIL for up to 5 ms when the loop wakes: measured p99 lateness 2.3 ms at the default,
    0.43 ms at 0.5 ms), and with a priority > 0 SCHED_FIFO at priority - 1 for this thread, so
    that every thread started after it (MAVLink reader, recorder writer, zenoh's runtime, and a
    dry run's simulator process) inherits it. That matters as much as the loop's own priority:
    the loop needs the GIL, and a helper that holds it must not be preempted by an ordinary
    process on a busy CPU (measured with the other core loaded and only the loop thread
    SCHED_FIFO: 8-13 missed deadlines in 20 s, ticks up to 28 ms late).
    With `pin` (and a priority, and two or more CPUs) this thread, and so everything started
    after it, is also kept off the last CPU the process may use, which `realtime_loop` gives
    to the loop thread alone: its caches then hold the loop's code and data between ticks
    (measured, other core loaded: tick p99 1050-1814 -> 753-1066 us, tick-to-send p99
    1.29-2.07 -> 0.89-1.34 ms, daemon CPU 17-19 -> 14.4 %).
    Then call `realtime_loop(priority)` from the loop's thread. Returns what was done."""
    global _LOOP_CPU
    import sys
    sys.setswitchinterval(0.0005)
    helpers = try_realtime(max(1, priority - 1)) if priority > 0 else "off"
    _LOOP_CPU = None
    pinned = ""
    plan = loop_cpu_plan(pin, helpers)
    if plan is not None:
        helper_cpus, loop_cpu = plan
        try:
            os.sched_setaffinity(0, helper_cpus)
            _LOOP_CPU = loop_cpu
            pinned = f", on CPUs {','.join(map(str, helper_cpus))} (CPU {loop_cpu} kept for the loop)"
        except OSError as e:
            pinned = f", not pinned ({e})"
    return f"GIL switch interval 0.5 ms, helper threads' scheduling {helpers}{pinned}"


def loop_cpu_plan(pin: bool, scheduling: str) -> tuple[list, int] | None:
    """(helper CPUs, the loop's CPU) when the loop gets a CPU of its own: with `pin`, under
    SCHED_FIFO (`scheduling` as try_realtime reported it), on two or more CPUs; the loop takes
    the last CPU this process may use. None otherwise."""
    if not (pin and scheduling.startswith("SCHED_FIFO") and hasattr(os, "sched_getaffinity")):
        return None
    cpus = sorted(os.sched_getaffinity(0))
    return (cpus[:-1], cpus[-1]) if len(cpus) >= 2 else None


def realtime_loop(priority: int) -> str:
    """SCHED_FIFO `priority` for the calling (loop) thread: above the helpers of
    `tune_process`, so its wake-ups preempt them; and the CPU tune_process kept for it, if it
    kept one. Returns what happened, for the log."""
    rt = try_realtime(priority)
    if _LOOP_CPU is not None and rt.startswith("SCHED_FIFO"):
        try:
            os.sched_setaffinity(0, {_LOOP_CPU})
            rt += f" on CPU {_LOOP_CPU}"
        except OSError as e:
            rt += f", not pinned ({e})"
    return rt


_LATENCY_FD: int | None = None   # /dev/cpu_dma_latency, held open while the request stands


def hold_cpu_latency(us: int, path: str = "/dev/cpu_dma_latency") -> str:
    """Ask the kernel (PM QoS) to keep every CPU's idle exit latency at most `us` for as long
    as this process runs or until release_cpu_latency(); -1 asks nothing. With 0, an idle CPU
    polls instead of halting: the loop's 10 ms sleeps no longer leave it to wake on a cold,
    halted CPU (measured on this 2-vCPU VM, quiet, 30 s dry runs: tick p50 650 -> 446 us,
    p99 2161 -> 1194 us, daemon CPU 23.2 -> 13.8 %: the same work in fewer cycles; 4 runs:
    tick p99 783-1218 us, tick-to-send p99 0.86-1.50 ms, CPU 11.8-15.0 %). The cost is the idle
    CPUs' power, and on a virtual machine more: the host took the polling vCPUs away ten times
    as often (steal 3 -> 30 ticks per run), stalls of 10-50 ms, 12-13 missed deadlines per
    30 s with the other core loaded (1-2 without). Off by default. Returns what happened."""
    global _LATENCY_FD
    if us < 0:
        return "cpu latency untouched"
    release_cpu_latency()
    try:
        fd = os.open(path, os.O_WRONLY)
    except OSError as e:
        return f"cpu latency request not available ({e.strerror or e})"
    try:
        os.write(fd, int(us).to_bytes(4, "little", signed=True))
    except OSError as e:
        os.close(fd)
        return f"cpu latency request refused ({e.strerror or e})"
    _LATENCY_FD = fd
    return f"cpu idle exit latency <= {us} us"


def release_cpu_latency() -> None:
    global _LATENCY_FD
    if _LATENCY_FD is not None:
        try:
            os.close(_LATENCY_FD)
        except OSError:
            pass
        _LATENCY_FD = None


def normal_scheduling(cpus=None) -> None:
    """Back to SCHED_OTHER (and `cpus`, if given) for the calling thread: what runs after the
    loop (a dry run's analysis) must not hold a CPU at real-time priority."""
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        if cpus is not None:
            os.sched_setaffinity(0, cpus)
    except (AttributeError, OSError):
        pass


def try_realtime(priority: int) -> str:
    """SCHED_FIFO for the calling thread when allowed (root on Linux): a busy other core then
    cannot delay its wake-ups. Returns what happened, for the log."""
    if priority <= 0:
        return "off"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return f"SCHED_FIFO {priority}"
    except (AttributeError, PermissionError, OSError) as e:
        return f"not available ({e})"

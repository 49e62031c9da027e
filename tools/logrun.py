#!/usr/bin/env python3
"""An offline closed-loop run (sim.runner) that writes the daemon's MCAP log format.

`recorded_run(cfg, path)` flies the paper's scenario through the full chain (the simulator's
sensors -> the daemon's estimator -> TDC -> ArduSub allocation -> the simulated pilot input,
mixer and T200s) with exactly the StepParams the daemon would run for `cfg`
(relsvc.params.step_params), and writes every tick with the daemon's own record builder
(relsvc.logs.tickrecord), the run's configuration in the metadata, the simulator's truth on
/sim/truth and the events a daemon would log. So `relsvc analyze` and `relsvc replay` read it
as they read a daemon's log, and tests get real logs without sockets or a clock.

It can also act out what the daemon does around the controller: the stability guard's events
and its failsafe (neutral, the controller state reset every tick after), ticks before `engage_at_s`
are in the "ready" state (the controller state is reset by `disengaged_state` before each
step, nothing is sent: the vehicle gets neutral commands), the engage resets the controller
state and restarts the reference clock, and `reference_change` swaps the reference while
ready, as the daemon's "reference" command does. That gives the replay every case it must
reproduce bit for bit.

Why the step is wrapped instead of hooked: sim.runner.run has no per-tick callback and
belongs to the simulator's owners; the wrapper replaces the `step` the runner looked up in
its module for the duration of one run (restored in a finally) and sees exactly what the
runner passes and gets back.
"""
from __future__ import annotations

import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

# here, not in sim/: it writes with relsvc.io's Recorder, and sim never imports the daemon's I/O
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from relsvc.core.so3 import R_to_quat  # noqa: E402
from relsvc.core.step import disengaged_state  # noqa: E402
from relsvc.core.step import step as core_step  # noqa: E402
from relsvc.logs import TICK_TOPIC, TRUTH_TOPIC, tick_record, timing_record  # noqa: E402
from sim import runner  # noqa: E402

NEUTRAL_MANUAL = (0, 0, 500, 0, 0, 0)
NEUTRAL_RC = (1500,) * 6 + (65535, 65535)


def scenario_for(cfg, duration_s: float = 120.0, seed: int = 1) -> runner.Scenario:
    """The paper's scenario through the chain `cfg` configures: the vehicle's frame, battery,
    thrust lag, pilot gain and command message, with the simulator's sensors."""
    from relsvc.thrusters import FRAMES
    from sim.sensors import SensingConfig
    from sim.thrusters import ChainSpec
    v = cfg.vehicle
    spec = ChainSpec(frame=FRAMES[v.frame], voltage=v.battery_voltage_v, lag_s=v.thrust_lag_s,
                     pilot_gain=v.pilot_gain, command_mode=cfg.mavlink.command)
    return runner.Scenario(duration_s=duration_s, control_dt_s=1.0 / cfg.controller.rate_hz,
                           sensing=SensingConfig(seed=seed), actuators=spec)


class _MiniService:
    """The daemon's behaviour around step, for one offline run (see the module docstring)."""

    def __init__(self, cfg, params, engage_at_s: float, reference_change):
        self.cfg, self.params = cfg, params
        self.engage_at_s = engage_at_s
        self.reference_change = reference_change
        self.ticks: list = []           # (inputs, out, mode, reason, reset, compute_s, sample_t)
        self.events: list = []          # (tick index, kind, message, detail)
        self.mode = "engaged" if engage_at_s <= 0.0 else "ready"
        self.reason = "offline run" if self.mode == "engaged" else "telemetry fresh"
        self.t_engage = 0.0 if self.mode == "engaged" else None
        self.sample_t = None
        self._manual = cfg.mavlink.command == "manual_control"

    def __call__(self, params, state, inputs):
        k = len(self.ticks)
        t = inputs.t_ref if inputs.t is None else inputs.t
        rc = self.reference_change
        if rc is not None and self.mode != "engaged" and t >= rc[0] - 1e-9:
            _, kind, overrides = rc
            self.params = replace(self.params, reference=self.cfg.reference.build(kind, overrides))
            self.events.append((k, "command", f"reference #2: {kind}",
                                {"id": 2, "kind": kind, "params": overrides}))
            self.reference_change = None
        if self.mode == "ready" and t >= self.engage_at_s - 1e-9:
            # the daemon's engage command: fresh TDE and actuation model, reference clock at 0
            state = disengaged_state(self.params, state)
            self.t_engage = t
            self.events.append((k, "state", "ready -> engaged: engage command #1",
                                {"old": "ready", "new": "engaged", "reason": "engage command #1"}))
            self.mode, self.reason = "engaged", "engage command #1"
        reset = self.mode != "engaged"
        if reset:
            state = disengaged_state(self.params, state)
        inputs = replace(inputs, t_ref=0.0 if self.t_engage is None else t - self.t_engage)
        if inputs.attitude:
            self.sample_t = max(s.t for s in inputs.attitude)
        c0 = time.perf_counter()
        state, out = core_step(self.params, state, inputs)
        compute = time.perf_counter() - c0
        g = out.guard
        if g is not None and g.action is not None:
            # the daemon's guard event, and its failsafe on a neutral verdict (Service.tick)
            self.events.append((k, "guard", g.message, {"action": g.action, "axis": g.axis,
                                                        "Mbar_scale": list(g.scale)}))
        if g is not None and g.neutral and self.mode == "engaged":
            self.events.append((k, "state", f"engaged -> failsafe: {g.message}",
                                {"old": "engaged", "new": "failsafe", "reason": g.message}))
            self.mode, self.reason = "failsafe", g.message
        self.ticks.append((inputs, out, self.mode, self.reason, reset, compute, self.sample_t))
        if self.mode != "engaged" and out.commands is not None:
            # nothing is sent while ready: the vehicle's own neutral, not our wrench
            out = replace(out, tau_applied=np.zeros(6),
                          commands=replace(out.commands, manual=NEUTRAL_MANUAL, rc_pwm=NEUTRAL_RC))
        return state, out

    def sent(self, commands, mode):
        if mode != "engaged" or commands is None:
            return None
        return list(commands.manual) if self._manual else list(commands.rc_pwm)


def recorded_run(cfg, path: str | Path, *, duration_s: float = 120.0, seed: int = 1,
                 engage_at_s: float = 0.0, reference_change: tuple | None = None,
                 scenario: runner.Scenario | None = None, metadata: dict | None = None,
                 chunk_size: int = 1 << 20, params=None):
    """Fly `cfg` offline and write the log to `path` (a new file). `reference_change` is
    (t_s, kind, overrides), applied while ready (so before `engage_at_s`). `params`: other
    StepParams than the daemon's for `cfg` (e.g. without the estimator, for a scenario whose
    controller sees the truth). Returns (RunLog, Path)."""
    from relsvc.logs import TICK_SCHEMA, TRUTH_SCHEMA, Recorder
    from relsvc.logs.foxglove import FoxgloveView
    from relsvc.logclock import LogClock
    from relsvc.params import step_params

    params = step_params(cfg) if params is None else params
    sc = scenario if scenario is not None else scenario_for(cfg, duration_s, seed)
    svc = _MiniService(cfg, params, engage_at_s, reference_change)
    saved = runner.step
    runner.step = svc
    try:
        log = runner.run(sc, params)
    finally:
        runner.step = saved
    dt = sc.control_dt_s
    meta = {"kind": "offline", "seed": seed, "engage_at_s": engage_at_s}
    meta.update(metadata or {})
    rec = Recorder(path, topics={TICK_TOPIC: TICK_SCHEMA, TRUTH_TOPIC: TRUTH_SCHEMA},
                   config=cfg.to_dict(), metadata=meta, queue_size=1 << 30,
                   chunk_size=chunk_size, view=FoxgloveView(cfg.reference, cfg.controller.rate_hz),
                   clock=LogClock(offset_ns=time.time_ns()))   # simulated t = 0: when it is written
    try:
        ev = {}
        for k, kind, msg, detail in svc.events:
            ev.setdefault(k, []).append((kind, msg, detail))
        for k, (inputs, out, mode, reason, reset, compute, sample_t) in enumerate(svc.ticks):
            t = k * dt
            t_ns = int(round(t * 1e9))
            for kind, msg, detail in ev.get(k, ()):
                rec.event(kind, msg, detail, t_ns=t_ns)
            sent = svc.sent(out.commands, mode)
            r = tick_record(seq=k, t_ns=t_ns, deadline_ns=t_ns, state=mode, reason=reason,
                                 reset=reset, inputs=inputs, out=out, sent=sent,
                                 sent_ok=sent is not None,
                                 timing=timing_record(t, t, t + compute, None if sent is None else t + compute,
                                                      sample_t))
            log_time = rec.clock.wall_ns(t_ns)
            rec.record(TICK_TOPIC, r, log_time)
            # the truth: RunLog holds the true p_WB, p_WC and R_CB; R_WC is the object's own
            obj = sc.obj.motion(t)
            R_WB = obj.R_WC @ log.R_CB[k]
            rec.record(TRUTH_TOPIC, {"t_ns": t_ns, "p_WB": log.p_WB[k], "q_WB": R_to_quat(R_WB),
                                     "p_WC": log.p_WC[k], "q_WC": R_to_quat(obj.R_WC)}, log_time)
    finally:
        # the whole run is queued at once: wait for the writer however long it takes (close's
        # default 10 s is the daemon's bound; on a loaded machine a 30 s identification flight
        # took longer, and the writer was cut off mid-file)
        stats = rec.close(timeout=None)
    if stats["dropped"] or stats["error"]:
        raise RuntimeError(f"recording {path} lost records: {stats}")
    return log, Path(path)


def main(argv=None) -> int:
    """`tools/logrun.py OUT.mcap [--config FILE] [--set KEY=VALUE ...] [--duration S]`:
    one offline run written as a daemon log, e.g. the proposed-versus-compared pair:
        tools/logrun.py proposed.mcap
        tools/logrun.py compared.mcap --set controller.variant=compared
        relsvc analyze proposed.mcap compared.mcap --plots figures/"""
    import argparse
    from relsvc import config as config_mod
    from relsvc.replay import apply_sets
    ap = argparse.ArgumentParser(prog="logrun.py", description=main.__doc__.split("\n")[0])
    ap.add_argument("out", help="the log to write (must not exist)")
    ap.add_argument("--config", help="TOML file (default: the built-in defaults)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--duration", type=float, default=120.0, help="seconds (default 120)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--engage-at", type=float, default=0.0, help="seconds in the ready state first")
    a = ap.parse_args(argv)
    try:
        cfg = config_mod.from_dict(apply_sets(config_mod.load(a.config).to_dict(), a.set))
    except config_mod.ConfigError as e:
        ap.error(str(e))
    log, path = recorded_run(cfg, a.out, duration_s=a.duration, seed=a.seed, engage_at_s=a.engage_at)
    print(f"{path}: {len(log.t)} ticks, {cfg.controller.variant} controller, {log.wall_s:.1f} s of computing")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""`relsvc dry-run`: the simulated vehicle and the daemon on loopback, the paper's mission.

The simulated ArduSub (`relsvc sim`) runs in its own process, as SITL would: it speaks MAVLink
on a TCP port, publishes the drifting object's pose on zenoh as a recognition module does, and
(dry runs only) records its true state in a log of its own, LOG's sibling `<stem>.truth.mcap`, so
that the errors are measured against the true motion while the daemon never sees the truth (nor
pays for it: carried over zenoh and recorded by the daemon, it was ~1 % of a core). This process
is the daemon, exactly as `relsvc run` builds it, plus a helper thread that does what the pilot
would: wait for the links, arm, select MANUAL and send the engage command over zenoh.

The printed metrics are computed from the logs the run wrote (relsvc.analysis reads the
sibling truth log), so `relsvc analyze LOG` gives the same numbers.
"""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

from relsvc import config as config_mod
from relsvc.analysis import analyze
from relsvc.logs import truth_log_path
from relsvc.osthread import NamedThread



def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def loopback_config(cfg, mav_port: int, zenoh_port: int, daemon_zenoh_port: int):
    """The configuration with its links pointed at the simulator on loopback. The daemon also
    listens on its own zenoh port: a peer does not route for others, so whoever sends it
    commands (the dry run's pilot, a user's `z_get`) connects there. A dry run is a local peer on
    plain TCP: the vehicle's zenoh file (its TLS and access control) is left out."""
    return replace(cfg,
                   mavlink=replace(cfg.mavlink, connection=f"tcp:127.0.0.1:{mav_port}"),
                   zenoh=replace(cfg.zenoh, config_file="", mode="peer", listen=(f"tcp/127.0.0.1:{daemon_zenoh_port}",),
                                 connect=(f"tcp/127.0.0.1:{zenoh_port}",), multicast_scouting=False))


def start_sim(mav_port: int, zenoh_port: int, *, frame: str, noise: bool, seed: int,
              truth_log: str | None = None, extra: tuple = ()) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "relsvc.cli", "sim", "--listen", f"tcp:127.0.0.1:{mav_port}",
           "--zenoh-listen", f"tcp/127.0.0.1:{zenoh_port}",
           *(("--truth-log", truth_log) if truth_log else ()), "--frame", frame,
           "--seed", str(seed), "--freeze-until-thrust", *(("--noise",) if noise else ()), *extra]
    return subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)


def _engage_over_zenoh(session, key: str, timeout: float = 2.0) -> dict:
    for r in session.get(key, payload=json.dumps({"cmd": "engage"}), timeout=timeout):
        if r.ok is not None:
            return json.loads(r.ok.payload.to_string())
    return {"accepted": False, "error": "no reply from the daemon's queryable"}


class Pilot(NamedThread):
    """Does what the pilot would before a mission: wait for telemetry and an object estimate,
    arm, select MANUAL, engage. Never touches the loop's thread."""

    def __init__(self, service, link, cfg, daemon_zenoh_port: int, timeout_s: float = 30.0):
        super().__init__(name="dry-run-pilot", daemon=True)
        self.service, self.link, self.cfg = service, link, cfg
        self.daemon_zenoh_port = daemon_zenoh_port
        self.timeout_s = timeout_s
        self.engaged_at: float | None = None
        self.error: str | None = None
        self.done = threading.Event()

    def _wait(self, pred, what: str, deadline: float) -> None:
        while not pred():
            if time.monotonic() > deadline or self.service.stopping:
                raise TimeoutError(f"dry run: timed out waiting for {what}")
            time.sleep(0.02)

    def run(self) -> None:
        from relsvc.io.zenoh import open_session
        deadline = time.monotonic() + self.timeout_s
        session = None
        try:
            self._wait(lambda: self.service.mode == "ready", "fresh telemetry", deadline)
            out = lambda: self.service.last_out        # noqa: E731
            self._wait(lambda: out() is not None and out().estimate is not None and out().estimate.ready,
                       "an object estimate", deadline)
            self.link.set_mode("MANUAL")
            self.link.arm()
            session = open_session(replace(self.cfg.zenoh, listen=(),
                                           connect=(f"tcp/127.0.0.1:{self.daemon_zenoh_port}",)))
            for _ in range(20):
                reply = _engage_over_zenoh(session, self.cfg.zenoh.cmd_key)
                if reply.get("rate_limited"):   # retried faster than zenoh.command_rate_hz
                    time.sleep(1.0 / self.cfg.zenoh.command_rate_hz)
                    continue
                if not reply.get("accepted"):
                    raise RuntimeError(f"dry run: engage refused: {reply.get('error')}")
                t_ask = time.monotonic()
                self._wait(lambda: self.service.mode != "ready" or time.monotonic() - t_ask > 0.2,
                           "the loop to take the engage command", deadline)
                if self.service.mode == "engaged":
                    self.engaged_at = time.monotonic()
                    return
                time.sleep(0.05)        # refused by the loop (see its events); try again
            raise RuntimeError(f"dry run: the daemon did not engage: {self.service.events[-3:]}")
        except Exception as e:
            self.error = str(e)
            self.service.stop()
        finally:
            if session is not None:
                # closing a zenoh session holds the GIL for a while: not while the loop flies
                # (measured: a 100 ms late tick right after the engage)
                if self.engaged_at is not None:
                    self.service.wait_stopped()
                session.close()
            self.done.set()


DRY_RUN_PRIORITY = 20      # SCHED_FIFO for a dry run as root when the configuration sets none


def dry_run_priority(configured: int) -> int:
    """The configured priority, or DRY_RUN_PRIORITY when it is 0 and we may (root). Measured in
    one session, 20 s engaged, the other core busy with a spinning process: period jitter p99
    3.8 ms and 15 missed deadlines under normal scheduling, 0.31 ms and 2 with SCHED_FIFO for
    the loop (and the helpers below it). A real vehicle's `relsvc run` keeps the configured
    value (0 by default: a companion computer's other services are the operator's call)."""
    if configured > 0:
        return configured
    geteuid = getattr(os, "geteuid", None)
    return DRY_RUN_PRIORITY if geteuid is not None and geteuid() == 0 else 0


def dry_run(duration_s: float = 120.0, *, config_path=None, log_dir: str | None = None,
            noise: bool = True, seed: int = 1, realtime: bool = True, progress=None,
            plant_path=None, plant_draw: str | None = None, foxglove: str | None = None,
            say=None, tune: bool = False) -> dict:
    """Fly the mission; returns the metrics record (and where the log is). The simulated
    vehicle is `plant_path`'s (sim/plant.py; a family file with `plant_draw` "SEED:INDEX"),
    default the Heavy; the daemon never sees it, but it must have the configured frame.
    `foxglove` ([HOST:]PORT) overrides the configuration's live view; `say(line)` is told
    where it is. With `tune`, the tune procedure (relsvc tune's, relsvc/tunehook.py) flies
    first against a simulated vehicle of its own, and the mission then flies with its Mbar."""
    from sim.plant import require_frame, resolve_plant
    base = config_mod.load(config_path)
    plant = resolve_plant(plant_path, plant_draw)      # before anything runs: a bad file is one line
    require_frame(plant, base.vehicle.frame)
    plant_args = (() if plant_path is None else ("--plant", str(plant_path))) + \
        (() if plant_draw is None else ("--plant-draw", plant_draw))
    fly = dict(log_dir=log_dir, noise=noise, seed=seed, realtime=realtime, plant=plant, plant_args=plant_args,
               foxglove=foxglove, say=say)
    tuned = None
    if tune:
        from relsvc.tunehook import TuneHook
        hook = TuneHook(base)
        if say is not None:
            say(f"tune: {hook.settings.identify_s:.0f} s identification flight, then Mbar from "
                f"{hook.settings.start_fraction:.0%} of the configured values scaled to the vehicle, at most "
                f"{hook.settings.max_s:.0f} s")
        t = _fly(base, None, hook=hook, prefix="dry-run-tune", progress=None, **fly)
        if hook.tuner.aborted or not hook.tuner.done:
            raise RuntimeError(f"dry run: the tune procedure stopped: {hook.tuner.aborted or 'not done'}")
        tuned = {**hook.tuner.result(), "log": t["log"], "identification": hook.identification,
                 "model_inertia": None if hook.model_inertia is None else list(hook.model_inertia)}
        if say is not None:
            say("tune: Mbar = [" + ", ".join(f"{v:.4g}" for v in hook.tuner.Mbar) + "]"
                + ("" if hook.model_inertia is None else
                   ", [model] M = [" + ", ".join(f"{v:.4g}" for v in hook.model_inertia) + "]"))
        base = replace(base, controller=replace(base.controller, Mbar=tuple(hook.tuner.Mbar)))
        if hook.model_inertia is not None:
            # the mission's twist filter predicts with what the tune identified, as it did then
            base = replace(base, model=replace(base.model, M=tuple(hook.model_inertia)))
    m = _fly(base, duration_s, progress=progress, **fly)
    m["tune"] = tuned
    return m


def _fly(base, duration_s: float | None, *, log_dir, noise: bool, seed: int, realtime: bool, progress,
         plant, plant_args: tuple, foxglove, say, hook=None, prefix: str = "dry-run") -> dict:
    """One flight: a simulated vehicle process, the daemon in this one, engaged by the pilot
    helper, for duration_s engaged (or, with a `hook` on the loop's ticks, until it stops the
    loop); the metrics of its logs."""
    from relsvc.daemon import build_daemon
    from relsvc.service import loop_cpu_plan, normal_scheduling, release_cpu_latency, try_realtime

    mav_port, zenoh_port, daemon_port = free_port(), free_port(), free_port()
    cfg = loopback_config(base, mav_port, zenoh_port, daemon_port)
    prio = dry_run_priority(cfg.controller.realtime_priority) if realtime else 0
    cpus = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    # The simulator stands in for an autopilot on its own processor: a busy CPU here must not
    # slow it down, so it inherits SCHED_FIFO, but below the daemon's helpers and on every
    # CPU (pinned beside the helpers at their priority, a helper holding the GIL queued behind
    # a simulator step: measured, ticks 1-2 ms late dozens of times in 30 s).
    sim_rt = try_realtime(max(1, prio - 2)) if prio > 0 else "off"
    plan = loop_cpu_plan(cfg.controller.pin_loop, sim_rt)
    # its truth-log writer is disk I/O: off the loop's CPU (latetrace caught it holding that
    # CPU for 15.7 ms inside a kernel call while the loop was due, PREEMPT_NONE)
    sim_extra = ("--truth-log-cpus", ",".join(map(str, plan[0]))) if plan is not None else ()
    log_directory = Path(cfg.log.directory if log_dir is None else log_dir)
    log_directory.mkdir(parents=True, exist_ok=True)
    # named after the daemon's log once both are closed (the daemon's is created below)
    truth_tmp = log_directory / f".truth-{os.getpid()}-{mav_port}.mcap"
    sim = start_sim(mav_port, zenoh_port, frame=cfg.vehicle.frame, noise=noise, seed=seed,
                    truth_log=str(truth_tmp), extra=sim_extra + plant_args)

    def sim_alive() -> None:
        if sim.poll() is not None:
            raise RuntimeError(f"dry run: the simulator exited: {sim.stderr.read()[-2000:]}")
    daemon = None
    try:
        # the simulator opens its zenoh listener a moment after it starts: the connect is
        # retried. build_daemon tunes the process before any thread starts (they inherit it);
        # its idle-latency request is off by default (see hold_cpu_latency: on this 2-vCPU VM
        # polling idle CPUs made the hypervisor take them away for tens of ms)
        daemon = build_daemon(cfg, priority=prio, foxglove=foxglove, record=True, log_directory=log_directory,
                              log_prefix=prefix, log_metadata={"kind": "dry-run", "seed": seed, "noise": noise,
                                                               "plant": json.dumps(plant.to_dict())},
                              zenoh_wait_s=5.0, waiting=sim_alive, say=say)
        service, recorder = daemon.service, daemon.recorder
        rt = f"{daemon.scheduling}, simulator {sim_rt}"
        pilot = Pilot(service, daemon.link, cfg, daemon_port)
        pilot.start()
        rt += f", loop thread {daemon.schedule_loop_thread()}"         # after the pilot's thread started
        what = "the tune procedure" if duration_s is None else f"{duration_s:g} s"
        recorder.event("start", f"dry run: {what}, noise {noise}, seed {seed}, {rt}")
        cpu = {}

        def on_tick(svc, now):
            if hook is not None:
                hook(svc, now)
                return
            if pilot.engaged_at is not None:
                if "t0" not in cpu:
                    cpu.update(t0=time.monotonic(), c0=time.process_time())
                if now - pilot.engaged_at >= duration_s:
                    cpu.update(t1=time.monotonic(), c1=time.process_time())
                    svc.stop()
                elif progress is not None and svc.seq % 1000 == 0:
                    progress(now - pilot.engaged_at, svc)
            if svc.mode == "ready" and pilot.engaged_at is not None and now - pilot.engaged_at > 0.5:
                svc.stop()              # the pilot or a failsafe disengaged: the mission is over
        try:
            daemon.run(on_tick=on_tick)
        finally:
            normal_scheduling(cpus)     # the analysis below is no real-time work
            release_cpu_latency()
        pilot.done.wait(5.0)
        if pilot.error:
            raise RuntimeError(pilot.error)
        try:
            daemon.link.disarm()
        except Exception:
            pass
        loop = service.figures.summary()
        live_stats = None if daemon.live is None else daemon.live.stats()
    finally:
        if daemon is not None:
            daemon.close()
        sim.terminate()
        try:
            sim.wait(5.0)
        except subprocess.TimeoutExpired:
            sim.kill()
            sim.wait()
        if daemon is not None and daemon.recorder is not None and truth_tmp.exists():
            os.replace(truth_tmp, truth_log_path(daemon.recorder.path))
        truth_tmp.unlink(missing_ok=True)
    m = analyze(recorder.path)          # what `relsvc analyze LOG` prints, by the same code
    truth = truth_log_path(recorder.path)
    m["truth_log"] = str(truth) if truth.exists() else None
    m["daemon_cpu_percent"] = (100.0 * (cpu["c1"] - cpu["c0"]) / (cpu["t1"] - cpu["t0"])
                               if "c1" in cpu else None)
    m["loop_live"] = loop
    m["live_view"] = live_stats
    return m

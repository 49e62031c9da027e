"""The composition root: `build_daemon(cfg, ...)` builds the daemon from a configuration (the
live view, the MAVLink link, the zenoh link, the recorder, the Service around them, and the
process's scheduling for the loop), and the returned Daemon runs its loop and closes it all.

`relsvc run` and `relsvc tune` (relsvc/cli.py), the dry run (relsvc/dryrun.py) and the test
rig (tests/rig.py) all build it here; what they need differently is a parameter:

- priority: the loop's SCHED_FIFO priority, and so the process's tuning for it (the GIL's
  switch interval, the helpers' scheduling, the CPU pinning, the idle-latency request); None
  leaves the process as it is (the rig inside a test process);
- record, log_directory, log_prefix, log_metadata: whether and where the run is recorded (a dry
  run always is: its metrics come from its log);
- zenoh_wait_s, waiting: retry the zenoh session that long, calling waiting() between tries
  (a simulator that opens its endpoint a moment after it starts; waiting() may raise when it
  knows the wait is vain, e.g. the simulator exited);
- foxglove: the live view's [HOST:]PORT over the configuration's; signals: SIGINT/SIGTERM
  stop the loop (the CLI); say(line): where the daemon's start-up and closing notes go.

Every start-up failure is a StartupError, one line naming the configuration key it is about,
raised after whatever had started is closed.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any, Callable

log = logging.getLogger("relsvc.daemon")


class StartupError(RuntimeError):
    """A start-up step of the daemon failed; str() is one line naming the key it is about."""


def _startup(key: str, what, *args, **kw):
    """what(*args, **kw), any failure turned into a StartupError naming `key`."""
    try:
        return what(*args, **kw)
    except Exception as e:
        log.debug("start-up step for %s failed", key, exc_info=True)
        text = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise StartupError(f"{key}: {text}") from None


@dataclass
class Daemon:
    """A built daemon: its parts, and what was done to the process for its loop."""
    cfg: Any
    service: Any                    # relsvc.service.Service
    link: Any                       # relsvc.io.mavlink.MavlinkLink
    zlink: Any                      # relsvc.io.zenoh.ZenohLink
    recorder: Any                   # relsvc.logs.Recorder, or None (not recording)
    live: Any                       # relsvc.io.live.LiveView, or None (no live view)
    priority: int | None            # the loop's priority; None: the process was left as it was
    scheduling: str                 # what was done to the process ("" when nothing)
    say: Callable[[str], None] | None = None

    def schedule_loop_thread(self) -> str:
        """From the thread that will run the loop, just before run(): its real-time priority
        (and CPU) as the process's tuning planned. Returns what happened, for the log."""
        from relsvc.service import realtime_loop
        return realtime_loop(self.priority or 0)

    def run(self, duration_s: float | None = None, on_tick=None) -> dict:
        """The loop on the calling thread until stop (Service.run); its figures."""
        from relsvc.osthread import os_thread_name
        with os_thread_name("relsvc-loop"):     # ps, top -H, tools/latetrace.py
            return self.service.run(duration_s=duration_s, on_tick=on_tick)

    def close(self) -> None:
        """Close what started, live view first and the log last; a failing close is said and
        does not stop the others."""
        _close_all((self.live, self.zlink, self.link, self.recorder), self.priority is not None, self.say)

    def __enter__(self) -> "Daemon":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _close_all(parts, release_latency: bool, say) -> None:
    from relsvc.service import release_cpu_latency
    for p in parts:
        if p is not None:
            try:
                p.close()
            except Exception as e:
                (say or log.warning)(f"closing {type(p).__name__}: {e}")
    if release_latency:
        release_cpu_latency()


def build_daemon(cfg, *, priority: int | None = None, foxglove: str | None = None,
                 record: bool | None = None, log_directory=None, log_prefix: str = "relsvc",
                 log_metadata: dict | None = None, zenoh_wait_s: float = 0.0,
                 waiting: Callable[[], None] | None = None, signals: bool = False,
                 say: Callable[[str], None] | None = None) -> Daemon:
    """The daemon of configuration `cfg` (a relsvc.config.Config), its links open and its
    loop not yet started (Daemon.run). `record` None: as cfg.log.enabled says. See the module's
    docstring for each parameter; StartupError (one line naming the key) if a part fails."""
    from relsvc.io.live import LiveUnavailable, describe, live_for_config
    from relsvc.io.mavlink import LinkSettings, MavlinkLink
    from relsvc.logs import TICK_SCHEMA, TICK_TOPIC, Recorder
    from relsvc.logs.writer import limit_malloc_arenas
    from relsvc.params import step_params
    from relsvc.service import Service, hold_cpu_latency, install_signal_handlers, tune_process

    limit_malloc_arenas()           # before any thread allocates: the heap stays flat over a dive
    scheduling = ""
    if priority is not None:
        # before any thread starts: they inherit the helpers' scheduling (tune_process)
        scheduling = tune_process(priority, pin=cfg.controller.pin_loop)
        scheduling += ", " + hold_cpu_latency(cfg.controller.cpu_dma_latency_us)
    topics = {TICK_TOPIC: TICK_SCHEMA}
    live = link = zlink = recorder = None
    try:
        try:
            live = live_for_config(cfg, topics, foxglove)
        except LiveUnavailable as e:        # its message names the key (or --foxglove)
            raise StartupError(str(e)) from None
        for line in describe(live) if live is not None and say is not None else ():
            say(line)
        link = _startup("mavlink.connection", lambda: MavlinkLink(LinkSettings.from_config(cfg.mavlink)).start())
        zlink = _open_zenoh(cfg, zenoh_wait_s, waiting)
        if cfg.log.enabled if record is None else record:
            recorder = _startup("log.directory", Recorder.for_config, cfg, topics, prefix=log_prefix,
                                directory=log_directory, metadata=log_metadata)
        service = _startup("controller", lambda: Service(cfg, step_params(cfg), link, zlink, recorder, live=live,
                                                         log_clock=None if recorder is None else recorder.clock))
    except BaseException:
        _close_all((live, zlink, link, recorder), priority is not None, say)
        raise
    if signals:
        install_signal_handlers(service)
    return Daemon(cfg, service, link, zlink, recorder, live, priority, scheduling, say)


def _open_zenoh(cfg, wait_s: float, waiting):
    """The daemon's zenoh link, retried for wait_s (waiting() between tries)."""
    from relsvc.io.zenoh import ZenohLink
    key = "zenoh.listen" if cfg.zenoh.listen else "zenoh.connect"
    end = time.monotonic() + wait_s
    while True:
        try:
            return _startup(key, lambda: ZenohLink(cfg.zenoh, reference=cfg.reference,
                                                   max_distance_m=cfg.failsafe.max_relative_distance_m).open())
        except StartupError:
            if time.monotonic() >= end:
                raise
        if waiting is not None:
            waiting()
        time.sleep(0.1)

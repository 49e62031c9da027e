"""A test rig on loopback: the simulated ArduSub (in-process, its own thread), a recognition
module publishing the object's pose on zenoh, and the daemon's real links and loop."""
from __future__ import annotations

import json
import math
import os
import threading
import time
from dataclasses import replace

os.environ.setdefault("MAVLINK20", "1")

from relsvc import config as config_mod  # noqa: E402
from relsvc.dryrun import free_port, loopback_config  # noqa: E402
from relsvc.io.mavlink import LinkSettings, MavlinkLink  # noqa: E402
from relsvc.logs import TICK_SCHEMA, Recorder  # noqa: E402
from relsvc.io.zenoh import PosePublisher, ZenohLink, open_session  # noqa: E402
from relsvc.params import step_params  # noqa: E402
from relsvc.service import TICK_TOPIC, Service  # noqa: E402
import sim.ardusub as sim_ardusub  # noqa: E402
from tests.waits import poll  # noqa: E402


def wait_for(pred, timeout: float, what: str = "condition", step: float = 0.01):
    v = poll(pred, timeout, step)
    if not v:
        raise AssertionError(f"timed out after {timeout} s waiting for {what}")
    return v


class SimSide:
    """The vehicle's side: the simulated ArduSub on a TCP port and the recognition module's
    zenoh session (listening) that publishes the object's pose."""

    def __init__(self, cfg, mav_port: int, zenoh_port: int, sim_cfg: dict | None = None):
        self.poses_on = True
        self.zs = open_session(replace(cfg.zenoh, listen=(f"tcp/127.0.0.1:{zenoh_port}",), connect=()))
        self.pub = PosePublisher(self.zs)
        sc = sim_ardusub.SimConfig(listen=(f"tcp:127.0.0.1:{mav_port}",), **(sim_cfg or {}))
        self.sim = sim_ardusub.SimArduSub(sc, pose_sink=self._pose).start()

    def _pose(self, t_ns, frame, p, q):
        if self.poses_on:
            self.pub.put(t_ns, frame, p, q)

    def close(self) -> None:
        self.sim.close()
        self.pub.close()
        self.zs.close()


def rig_config(cfg_changes=None):
    """The default configuration on loopback, for the Heavy (the simulator's frame), and its
    ports (MAVLink, the simulator's zenoh, the daemon's zenoh)."""
    ports = free_port(), free_port(), free_port()
    cfg = loopback_config(config_mod.load(None), *ports)
    cfg = replace(cfg, vehicle=replace(cfg.vehicle, frame="vectored_6dof"))
    return (cfg if cfg_changes is None else cfg_changes(cfg)), ports


def send_command(cfg, daemon_zenoh_port: int, cmd: dict) -> dict:
    """A command to the daemon's queryable, as a user's zenoh peer would send it."""
    s = open_session(replace(cfg.zenoh, listen=(), connect=(f"tcp/127.0.0.1:{daemon_zenoh_port}",)))
    try:
        for _ in range(100):
            for r in s.get(cfg.zenoh.cmd_key, payload=json.dumps(cmd), timeout=2.0):
                if r.ok is not None:
                    return json.loads(r.ok.payload.to_string())
            time.sleep(0.05)            # the peers are still meeting
        raise AssertionError("no reply from the daemon's command queryable")
    finally:
        s.close()


class Rig:
    """SimSide plus the daemon's real links and loop, the loop on a thread of its own."""

    def __init__(self, tmp_path=None, *, record: bool = True, sim_cfg: dict | None = None,
                 cfg_changes=None, loop: bool = True, hook=None):
        cfg, (self.mav_port, self.sim_zenoh_port, self.daemon_zenoh_port) = rig_config(cfg_changes)
        self.cfg = cfg
        # hook(cfg) -> what the loop also calls after each tick, as `relsvc tune` does
        self.hook = None if hook is None else hook(cfg)
        self.ticks: list = []               # (now, mode, oldest telemetry rx time) per tick
        self.position_rx: list = []         # (now, arrival of the newest LOCAL_POSITION_NED) per tick
        self.pose_ages: list = []           # the object estimate's pose age per tick (inf: not ready)
        self._closed = False
        self.side = SimSide(cfg, self.mav_port, self.sim_zenoh_port, sim_cfg)
        self.sim, self.zs = self.side.sim, self.side.zs
        self.link = MavlinkLink(LinkSettings.from_config(cfg.mavlink)).start()
        self.zlink = wait_for(self._open_zenoh, 30.0, "the daemon's zenoh session")
        self.recorder = None
        if record:
            self.log_path = tmp_path / "rig.mcap"
            self.recorder = Recorder(self.log_path, topics={TICK_TOPIC: TICK_SCHEMA}, config=cfg.to_dict())
        self.svc = Service(cfg, step_params(cfg), self.link, self.zlink, self.recorder)
        self.thread = None
        if loop:        # else the test drives svc.tick itself, on a clock it chooses (drive())
            self.thread = threading.Thread(target=self.svc.run, kwargs={"on_tick": self._on_tick}, daemon=True)
            self.thread.start()

    def _open_zenoh(self):
        try:
            return ZenohLink(self.cfg.zenoh, reference=self.cfg.reference,
                             max_distance_m=self.cfg.failsafe.max_relative_distance_m).open()
        except Exception:
            return None

    @property
    def poses_on(self) -> bool:
        return self.side.poses_on

    @poses_on.setter
    def poses_on(self, v: bool) -> None:
        self.side.poses_on = v

    def _on_tick(self, svc, now):
        # the older of the two telemetry streams: the one whose age the failsafe watches
        att, pos = svc.link.attitude, svc.link.position
        self.ticks.append((now, svc.mode, None if att is None or pos is None else min(att.t_rx, pos.t_rx)))
        self.position_rx.append((now, None if pos is None else pos.t_rx))
        out = svc._last_out
        est = None if out is None else out.estimate
        self.pose_ages.append(None if est is None else est.pose_age_s if est.ready else math.inf)
        if self.hook is not None:
            self.hook(svc, now)

    def drive(self, until, timeout: float, what: str = "condition") -> None:
        """Without the loop thread (loop=False): tick on time, every period by the real clock,
        until `until()` holds; a tick's lateness is then what the test gives it, not the machine's."""
        end = time.monotonic() + timeout
        while not until():
            if time.monotonic() > end:
                raise AssertionError(f"timed out after {timeout} s waiting for {what}")
            now = time.monotonic()
            self.svc.tick(now, now)
            self._on_tick(self.svc, now)
            time.sleep(self.svc.period)

    def ticks_since(self, mode: str) -> int:
        """How many ticks the rig has recorded (all of _on_tick done) since the first in `mode`."""
        n = len(self.pose_ages)         # appended last in _on_tick
        first = next((k for k in range(n) if self.ticks[k][1] == mode), None)
        return 0 if first is None else n - first

    def command(self, cmd: dict) -> dict:
        return send_command(self.cfg, self.daemon_zenoh_port, cmd)

    def ready(self, timeout: float = 30.0) -> None:
        wait_for(lambda: self.svc.mode == "ready", timeout, "state ready")
        wait_for(lambda: self.svc._last_out is not None and self.svc._last_out.estimate is not None
                 and self.svc._last_out.estimate.ready, timeout, "an object estimate")

    def arm_and_engage(self, timeout: float = 30.0) -> None:
        self.ready(timeout)
        self.link.set_mode("MANUAL")
        self.link.arm()
        reply = self.command({"cmd": "engage"})
        assert reply["accepted"], reply
        wait_for(lambda: self.svc.mode == "engaged", 30.0, f"engaged (events {self.svc.events[-3:]})")

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.svc.stop()
        if self.thread is not None:
            self.thread.join(5.0)
        self.zlink.close()
        self.link.close()
        if self.recorder is not None:
            self.recorder.close()
        self.side.close()

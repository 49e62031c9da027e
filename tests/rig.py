"""A test rig on loopback: the simulated ArduSub (in-process, its own thread), a recognition
module publishing the object's pose on zenoh, and the daemon's real links and loop."""
from __future__ import annotations

import json
import os
import threading
import time
from dataclasses import replace

os.environ.setdefault("MAVLINK20", "1")

from relsvc import config as config_mod  # noqa: E402
from relsvc.dryrun import free_port, loopback_config  # noqa: E402
from relsvc.io.mavlink import LinkSettings, MavlinkLink  # noqa: E402
from relsvc.io.recorder import TICK_SCHEMA, Recorder  # noqa: E402
from relsvc.io.zenoh import PosePublisher, ZenohLink, open_session  # noqa: E402
from relsvc.params import step_params  # noqa: E402
from relsvc.service import TICK_TOPIC, Service  # noqa: E402
import sim.ardusub as sim_ardusub  # noqa: E402


def wait_for(pred, timeout: float, what: str = "condition", step: float = 0.01):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        v = pred()
        if v:
            return v
        time.sleep(step)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


class Rig:
    def __init__(self, tmp_path=None, *, record: bool = True, sim_cfg: dict | None = None,
                 cfg_changes=None):
        self.mav_port, self.sim_zenoh_port, self.daemon_zenoh_port = free_port(), free_port(), free_port()
        cfg = loopback_config(config_mod.load(None), self.mav_port, self.sim_zenoh_port, self.daemon_zenoh_port)
        cfg = replace(cfg, vehicle=replace(cfg.vehicle, frame="vectored_6dof"))
        if cfg_changes is not None:
            cfg = cfg_changes(cfg)
        self.cfg = cfg
        self.poses_on = True
        self.ticks: list = []               # (now, mode, telemetry rx time) per tick
        self.zs = open_session(replace(cfg.zenoh, listen=(f"tcp/127.0.0.1:{self.sim_zenoh_port}",), connect=()))
        self.pub = PosePublisher(self.zs)
        sc = sim_ardusub.SimConfig(listen=(f"tcp:127.0.0.1:{self.mav_port}",), **(sim_cfg or {}))
        self.sim = sim_ardusub.SimArduSub(sc, pose_sink=self._pose).start()
        self.link = MavlinkLink(LinkSettings.from_config(cfg.mavlink)).start()
        self.zlink = wait_for(self._open_zenoh, 5.0, "the daemon's zenoh session")
        self.recorder = None
        if record:
            self.log_path = tmp_path / "rig.mcap"
            self.recorder = Recorder(self.log_path, topics={TICK_TOPIC: TICK_SCHEMA}, config=cfg.to_dict())
        self.svc = Service(cfg, step_params(cfg), self.link, self.zlink, self.recorder)
        self.thread = threading.Thread(target=self.svc.run, kwargs={"on_tick": self._on_tick}, daemon=True)
        self.thread.start()

    def _open_zenoh(self):
        try:
            return ZenohLink(self.cfg.zenoh, reference=self.cfg.reference).open()
        except Exception:
            return None

    def _pose(self, t_ns, frame, p, q):
        if self.poses_on:
            self.pub.put(t_ns, frame, p, q)

    def _on_tick(self, svc, now):
        att = svc.link.attitude
        self.ticks.append((now, svc.mode, None if att is None else att.t_rx))

    # -- actions ---------------------------------------------------------------------------
    def command(self, cmd: dict) -> dict:
        s = open_session(replace(self.cfg.zenoh, listen=(), connect=(f"tcp/127.0.0.1:{self.daemon_zenoh_port}",)))
        try:
            for _ in range(50):
                for r in s.get(self.cfg.zenoh.cmd_key, payload=json.dumps(cmd), timeout=2.0):
                    if r.ok is not None:
                        return json.loads(r.ok.payload.to_string())
                time.sleep(0.05)            # the peers are still meeting
            raise AssertionError("no reply from the daemon's command queryable")
        finally:
            s.close()

    def ready(self, timeout: float = 10.0) -> None:
        wait_for(lambda: self.svc.mode == "ready", timeout, "state ready")
        wait_for(lambda: self.svc._last_out is not None and self.svc._last_out.estimate is not None
                 and self.svc._last_out.estimate.ready, timeout, "an object estimate")

    def arm_and_engage(self, timeout: float = 10.0) -> None:
        self.ready(timeout)
        self.link.set_mode("MANUAL")
        self.link.arm()
        reply = self.command({"cmd": "engage"})
        assert reply["accepted"], reply
        wait_for(lambda: self.svc.mode == "engaged", 3.0, f"engaged (events {self.svc.events[-3:]})")

    def close(self) -> None:
        self.svc.stop()
        self.thread.join(5.0)
        self.zlink.close()
        self.link.close()
        if self.recorder is not None:
            self.recorder.close()
        self.sim.close()
        self.pub.close()
        self.zs.close()

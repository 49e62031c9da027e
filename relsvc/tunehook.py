"""The tune procedure (relsvc/tune.py) in the daemon's own loop: `relsvc tune` and
`relsvc dry-run --tune` run the daemon exactly as `relsvc run` does, with this hook as the
loop's on_tick. On the loop's thread, after every tick:

- while not engaged, it keeps the reference on the `excite` station keeping at the vehicle's
  present pose relative to the object (re-set when the vehicle has moved by more than
  RESET_M or RESET_RAD, so that the engage starts from where the vehicle is); each setting is
  logged as a reference event, which the replay applies;
- engaged, it first flies the identification flight (TuneSettings.identify_s at the tuner's
  starting Mbar), then runs `relsvc identify` on the daemon's own log in a child process (its
  seconds of numpy never touch the loop's thread or its GIL; the vehicle keeps station
  meanwhile) and, with the vehicle's M_eff, gives every later tick the twist filter's inertia
  (the Service's model_inertia_override, logged as StepInputs.model_inertia) and restarts the
  tuner on the scaled Mbar (relsvc.tune.identified_start); no log, or identify refusing it:
  the configured values stay, said in an event;
- then it gives the tuner the tick's error and the guard's scores, and the next tick the
  tuner's Mbar (the Service's Mbar_override, logged as StepInputs.Mbar);
- once the tuner is done it disengages (the daemon's hand-back sends neutral) and stops the loop; a
  failsafe or a disengage by anyone else ends the procedure without a result.
"""
from __future__ import annotations

import json
import math
import os
import sys
from dataclasses import replace

import numpy as np

from relsvc.tune import TuneSettings, Tuner, identified_start

RESET_M = 0.5
RESET_RAD = math.radians(10.0)
TOO_LITTLE = "too little engaged data"      # identify's refusal of a log with too short a stretch
RETRY_S = 3.0                   # ... after which it tries again, the flight going on


class _Child:
    """A child process started at normal scheduling (posix_spawn's scheduler setting): spawned
    from the loop's thread it would inherit SCHED_FIFO, and its seconds of numpy then held a CPU
    above the simulated vehicle and the MAVLink reader (a dry run's tune failed safe on a stale
    attitude, taken for an 88 deg jump, right after its identification flight). Its stdout and
    stderr go to pipes that are read once it has exited (identify prints a few kB)."""

    def __init__(self, argv: list):
        out_r, out_w = os.pipe()
        err_r, err_w = os.pipe()
        try:
            self.pid = os.posix_spawn(argv[0], argv, os.environ, file_actions=[
                (os.POSIX_SPAWN_OPEN, 0, os.devnull, os.O_RDONLY, 0),
                (os.POSIX_SPAWN_DUP2, out_w, 1), (os.POSIX_SPAWN_DUP2, err_w, 2)],
                scheduler=(os.SCHED_OTHER, os.sched_param(0)))
        finally:
            os.close(out_w)
            os.close(err_w)
        self._fds = (out_r, err_r)
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            pid, status = os.waitpid(self.pid, os.WNOHANG)
            if pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def output(self) -> tuple[str, str]:
        texts = []
        for fd in self._fds:
            chunks = []
            while True:
                b = os.read(fd, 65536)
                if not b:
                    break
                chunks.append(b)
            os.close(fd)
            texts.append(b"".join(chunks).decode(errors="replace"))
        return texts[0], texts[1]

    def kill(self) -> None:
        if self.poll() is None:
            os.kill(self.pid, 9)
            self.returncode = os.waitstatus_to_exitcode(os.waitpid(self.pid, 0)[1])
        for fd in self._fds:
            try:
                os.close(fd)
            except OSError:
                pass


class TuneHook:
    def __init__(self, cfg, settings: TuneSettings = TuneSettings()):
        self.cfg = cfg
        self.settings = settings
        self.identifying = settings.identify_s > 0
        self.tuner = Tuner(cfg.controller.Mbar, settings.remark5() if self.identifying else settings)
        self.identification: dict | None = None     # identify's JSON, or {"error": why}
        self.model_inertia: tuple | None = None      # the twist filter's inertia after it
        self._identify = None                        # (child process, started at)
        self._identify_began: float | None = None    # the first try's start
        self._retry_at = -math.inf
        self._ref_pose = None           # (P, R_CB) the excite reference was set at
        self._was_engaged = False
        self.engaged_at: float | None = None
        self._tuning_from: float | None = None

    def progress(self, now: float) -> str:
        if self.identifying:
            flown = 0.0 if self.engaged_at is None else now - self.engaged_at
            return (f"tune: identification flight {min(flown, self.settings.identify_s):.0f} of "
                    f"{self.settings.identify_s:.0f} s" + (", identifying" if self._identify else ""))
        return self.tuner.progress()

    def __call__(self, svc, now: float) -> None:
        t = self.tuner
        if t.done:
            return
        svc.Mbar_override = tuple(t.Mbar)
        out = svc.last_out
        if svc.mode == "engaged":
            if self.engaged_at is None:
                self.engaged_at = now
            self._was_engaged = True
            if self.identifying:
                self._identification_flight(svc, now)
                return
            if self._tuning_from is None:
                self._tuning_from = now
            t.observe(now - self._tuning_from, None if out.terms is None else out.terms.Cx_e,
                      None if out.guard is None else out.guard.score)
            svc.Mbar_override = tuple(t.Mbar)
            if t.done:
                svc.disengage(now, "tune procedure done")     # one neutral command, then quiet
                svc.stop()
            return
        if self._was_engaged:
            self._stop_identify()
            t.abort(f"{svc.mode}: {svc.reason}")
            svc.stop()
            return
        if svc.mode == "ready" and out is not None and out.rel is not None:
            self._keep_reference_here(svc, now, np.asarray(out.rel.P, float), np.asarray(out.rel.R_CB, float))

    def _keep_reference_here(self, svc, now: float, P, R) -> None:
        if self._ref_pose is not None:
            P0, R0 = self._ref_pose
            angle = math.acos(max(-1.0, min(1.0, (np.trace(R0.T @ R) - 1.0) / 2.0)))
            if np.linalg.norm(P - P0) < RESET_M and angle < RESET_RAD:
                return
        params = {"P_m": [float(v) for v in P], "R_d": [[float(v) for v in r] for r in R]}
        svc.use_reference(self.cfg.reference.build("excite", params), "excite", params, "tune: station keeping here")
        self._ref_pose = (P, R)

    # -- the identification flight --------------------------------------------------------------
    def _identification_flight(self, svc, now: float) -> None:
        if now - self.engaged_at < self.settings.identify_s:
            return
        if self._identify is None:
            if now < self._retry_at:
                return
            path = None if svc.recorder is None else svc.recorder.path
            if path is None:
                return self.identified(svc, now, {"error": "no log to identify from (log.enabled is false)"})
            # the recorder has flushed all but its last second: identify reads a log being written
            self._identify = (_Child([sys.executable, "-m", "relsvc.cli", "identify", str(path), "--json"]), now)
            return
        proc, started = self._identify
        if self._identify_began is None:
            self._identify_began = started
        if proc.poll() is None:
            if now - self._identify_began > self.settings.identify_wait_s:
                self._stop_identify()
                self.identified(svc, now, {"error": f"identify gave no result within {self.settings.identify_wait_s:g} s "
                                                    f"(tune.identify_wait_s)"})
            return
        stdout, stderr = proc.output()
        self._identify = None
        try:
            found = json.loads(stdout) if proc.returncode == 0 else {"error": stderr.strip() or "identify failed"}
        except ValueError:
            found = {"error": f"identify printed no JSON: {stdout[:200]!r}"}
        if (isinstance(found, dict) and TOO_LITTLE in str(found.get("error", ""))
                and now - self._identify_began < self.settings.identify_wait_s):
            # telemetry gaps (a busy companion computer) broke the flight into short stretches:
            # the vehicle keeps station, the log grows, the next try (in RETRY_S) has more
            self._retry_at = now + RETRY_S
            return
        self.identified(svc, now, found)

    def identified(self, svc, now: float, found: dict) -> None:
        """The identification flight's outcome (identify's JSON, or {"error": why}): the twist
        filter's inertia and the scaled Mbar Remark 5 starts from, from the next tick on."""
        M_eff = found.get("M_eff") if isinstance(found, dict) else None
        if not (isinstance(M_eff, list) and len(M_eff) == 6 and all(
                m is None or (isinstance(m, (int, float)) and math.isfinite(m) and m > 0) for m in M_eff)):
            if not isinstance(found, dict) or "error" not in found:
                found = {"error": f"identify gave no M_eff of 6 positive numbers: {str(found)[:200]}"}
            M_eff = [None] * 6
        start, model = identified_start(self.cfg.controller.Mbar, self.cfg.model.M, M_eff)
        self.identification, self.model_inertia = found, model
        svc.model_inertia_override = model
        # Remark 5 has what is left of max_s (the identification may have taken longer than
        # identify_s on a busy machine): the whole procedure stays within its limit
        flown = 0.0 if self.engaged_at is None else now - self.engaged_at
        self.tuner = Tuner(start, replace(self.settings, identify_s=0.0, max_s=max(self.settings.max_s - flown, 1.0)),
                           identified=tuple(m is not None for m in M_eff))
        svc.Mbar_override = tuple(self.tuner.Mbar)
        self.identifying = False
        if "error" in found:
            svc.event(now, "tune", f"tune: not identified ({found['error']}): the configured Mbar and "
                      f"[model] M stay", model_inertia=list(model))
        else:
            svc.event(now, "tune", "tune: identified M_eff [" + ", ".join(f"{m:.4g}" for m in model)
                      + "]: the twist filter predicts with it, Mbar rises from ["
                      + ", ".join(f"{m:.4g}" for m in self.tuner.Mbar) + "]",
                      model_inertia=list(model), M_eff=M_eff)

    def _stop_identify(self) -> None:
        if self._identify is not None:
            self._identify[0].kill()
            self._identify = None

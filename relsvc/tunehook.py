"""The tune procedure (relsvc/tune.py) in the daemon's own loop: `relsvc tune` and
`relsvc dry-run --tune` run the daemon exactly as `relsvc run` does, with this hook as the
loop's on_tick. On the loop's thread, after every tick:

- while not engaged, it keeps the reference on the `excite` station keeping at the vehicle's
  present pose relative to the object (re-set when the vehicle has moved by more than
  RESET_M or RESET_RAD, so that the engage starts from where the vehicle is); each setting is
  logged as a reference event, which the replay applies;
- while engaged, it gives the tuner the tick's error and the guard's scores, and the next
  tick the tuner's Mbar (the Service's Mbar_override, logged as StepInputs.Mbar);
- once the tuner is done it disengages (the daemon's hand-back sends neutral) and stops the loop; a
  failsafe or a disengage by anyone else ends the procedure without a result.
"""
from __future__ import annotations

import math

import numpy as np

from relsvc.tune import TuneSettings, Tuner

RESET_M = 0.5
RESET_RAD = math.radians(10.0)


class TuneHook:
    def __init__(self, cfg, settings: TuneSettings = TuneSettings()):
        self.cfg = cfg
        self.tuner = Tuner(cfg.controller.Mbar, settings)
        self._ref_pose = None           # (P, R_CB) the excite reference was set at
        self._was_engaged = False
        self.engaged_at: float | None = None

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
            t.observe(now - self.engaged_at, None if out.terms is None else out.terms.Cx_e,
                      None if out.guard is None else out.guard.score)
            svc.Mbar_override = tuple(t.Mbar)
            if t.done:
                svc.disengage(now, "tune procedure done")     # one neutral command, then quiet
                svc.stop()
            return
        if self._was_engaged:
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

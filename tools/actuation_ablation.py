#!/usr/bin/env python3
"""What in the ArduSub actuator chain costs the most accuracy: the paper's scenario on the
BlueROV2 Heavy through the chain (table1 --chain actuators) with one part switched off at a
time, on both sides at once (the vehicle in sim/ and the controller's model), plus a few
model mismatches. Prints a table, or one JSON object with --json."""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from relsvc.core.step import StepParams  # noqa: E402
from sim.runner import Scenario, run  # noqa: E402
from sim.thrusters import ChainSpec, build_allocation  # noqa: E402

AXES = ("x_mm", "y_mm", "z_mm", "roll_deg", "pitch_deg", "yaw_deg")


class Commanded:
    """Gives the TDC the wrench asked of the allocation (after saturation) as tau(t-L) instead
    of the one the chain produces (what docs/equations.md section 6 warns against)."""

    def __init__(self, alloc):
        self.alloc = alloc

    def initial_state(self):
        return self.alloc.initial_state()

    def allocate(self, state, tau, **kw):
        state, cmds, _ = self.alloc.allocate(state, tau, **kw)
        return state, cmds, cmds.tau_target


def cases():
    b = ChainSpec()
    r = dataclasses.replace
    return [
        ("baseline", b, None),
        ("no lag", r(b, lag_s=0.0), None),
        ("no 50 Hz read", r(b, read_50hz=False), None),
        ("no quantisation", r(b, quantize=False), None),
        ("no dead band", r(b, dead_band=False), None),
        ("no saturation", r(b, limits=False), None),
        ("all off", r(b, lag_s=0.0, read_50hz=False, quantize=False, dead_band=False, limits=False), None),
        ("pilot gain 1.0", r(b, pilot_gain=1.0), None),
        ("RC override", r(b, command_mode="rc_override"), None),
        ("model: read phase 0 (true 5 ms)", b, lambda a: dataclasses.replace(a, read_phase_s=0.0)),
        ("model: no lag (true 0.08 s)", b, lambda a: dataclasses.replace(a, lag_s=0.0)),
        ("model: no lag lead (static inverse)", b,
         lambda a: dataclasses.replace(a, lead_filter_lags=None)),
        ("model: lag 0.08 s (true 0.04 s)", r(b, lag_s=0.04),
         lambda a: dataclasses.replace(a, lag_s=0.08)),
        ("TDC fed the commanded wrench", b, Commanded),
    ]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--duration", type=float, default=120.0)
    a = ap.parse_args(argv)
    res = {}
    if not a.json:
        print(f"{'proposed controller, RMSE':<34}" + "".join(f"{k:>10}" for k in AXES) + f"{'sat':>10}")
    for name, spec, wrap in cases():
        alloc = build_allocation(spec)
        if wrap is not None:
            alloc = wrap(alloc)
        log = run(Scenario(duration_s=a.duration, actuators=spec), StepParams(actuation=alloc))
        row = dict(log.metrics(0.01)["rmse"])
        row["saturated_fraction"] = float(log.saturated.mean())
        res[name] = row
        if not a.json:
            print(f"{name:<34}" + "".join(f"{row[k]:>10.3f}" for k in AXES)
                  + f"{100 * row['saturated_fraction']:>9.2f}%", flush=True)
    if a.json:
        print(json.dumps({"duration_s": a.duration, "proposed_rmse": res}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

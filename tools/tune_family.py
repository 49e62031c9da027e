#!/usr/bin/env python3
"""The tune procedure against vehicles the configuration does not describe: for each plant
(family draws SEED:INDEX from a family file, and named variants of the Heavy), the offline
full chain with the default configuration, untuned and after `--tune` (identification flight,
then Remark 5: tools/table1.py's tune_on_plant), against the nominal vehicle.

    tools/tune_family.py [--family config/plants/bluerov2_like.toml] [--draws 1:0,1:1,...]
                         [--duration 60] [--json]

Prints per plant the tuned Mbar, the RMSE after 10 s per axis as a multiple of the nominal
vehicle's, the saturated share after 10 s, and whether anything diverged."""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import table1  # noqa: E402
from sim.plant import PlantSpec, load_family  # noqa: E402

VARIANTS = {
    "rotational authority x3": dict(authority=(1.0, 1.0, 1.0, 3.0, 3.0, 3.0)),
    "rotational authority x0.33": dict(authority=(1.0, 1.0, 1.0, 0.33, 0.33, 0.33)),
    "lag-free quadratic 40 N, rotational x3": dict(thrust_curve="quadratic", max_thrust_N=40.0, thrust_lag_s=0.0,
                                                   authority=(1.0, 1.0, 1.0, 3.0, 3.0, 3.0)),
}


def fly(plant, duration_s, tune=False) -> dict:
    """The proposed controller's mission on `plant` (table1.run_table, the default
    configuration), after the tune procedure with `tune`."""
    res = table1.run_table("full", duration_s, plant=plant, controllers=("proposed",), tune=tune)
    p = res["controllers"]["proposed"]
    return {"rmse_after_10s": p["rmse_after_10s"], "saturated_after_10s": p["saturated_after_10s"],
            "diverged_s": p.get("diverged_s"), "tune": res.get("tune")}


def check(name, plant, duration_s, nominal) -> dict:
    untuned = fly(plant, duration_s)
    tuned = fly(plant, duration_s, tune=True)
    t = tuned.pop("tune")
    ratio = {a: v / nominal[a] for a, v in tuned["rmse_after_10s"].items()}
    return {"plant": name, "summary": plant.summary(), "Mbar": t["Mbar"], "tune_aborted": t["aborted"],
            "M_eff": t["identify"].get("M_eff"), "model_inertia": t["identify"]["model_inertia"],
            "untuned": untuned, "tuned": tuned, "tuned_over_nominal": ratio,
            "ok": (tuned["diverged_s"] is None and max(ratio.values()) <= 3.0
                   and (tuned["saturated_after_10s"] or 0.0) < 0.05)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--family", default="config/plants/bluerov2_like.toml")
    ap.add_argument("--draws", default="1:0,1:1,1:2,1:3", help="SEED:INDEX,... of the family")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    nominal = fly(PlantSpec(), a.duration)["rmse_after_10s"]
    fam = load_family(a.family)
    plants = [(f"{Path(a.family).name} draw {d}", fam.draw(*map(int, d.split(":")))) for d in a.draws.split(",") if d]
    plants += [(name, replace(PlantSpec(), **kw)) for name, kw in VARIANTS.items()]
    rows = []
    for name, plant in plants:
        rows.append(check(name, plant, a.duration, nominal))
        if not a.json:
            r = rows[-1]
            ratio = r["tuned_over_nominal"]
            u = r["untuned"]["rmse_after_10s"]
            print(f"{name}: {r['summary']}\n  tuned Mbar [{', '.join(f'{v:.3g}' for v in r['Mbar'])}], "
                  f"model inertia [{', '.join(f'{v:.3g}' for v in r['model_inertia'])}]; "
                  f"RMSE / nominal " + ", ".join(f"{k.split('_')[0]} {v:.2f}" for k, v in ratio.items())
                  + f"; saturated {100 * (r['tuned']['saturated_after_10s'] or 0):.1f} %; "
                  f"untuned roll/pitch/yaw {u['roll_deg']:.2f}/{u['pitch_deg']:.2f}/{u['yaw_deg']:.2f} deg, "
                  f"saturated {100 * (r['untuned']['saturated_after_10s'] or 0):.1f} %  "
                  f"{'OK' if r['ok'] else 'NOT WITHIN THE BOUNDS'}", flush=True)
    if a.json:
        print(json.dumps({"nominal_rmse_after_10s": nominal, "plants": rows}))
    else:
        print("nominal RMSE after 10 s: " + ", ".join(f"{k} {v:.3f}" for k, v in nominal.items()))
    return 0 if all(r["ok"] for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())

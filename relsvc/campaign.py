"""Monte Carlo campaigns: one controller configuration flown over many vehicles, seas and sensing
seeds drawn from a plant family, offline, in parallel, resumable (docs/campaign.md).

Mission i of a campaign with seed S is a pure function of (S, i): its plant is the family's
draw(S, i), its object motion and sensing seed come from a stream of their own seeded with
(S, i). Each mission is tools/table1.py's run_table on that draw, run in a local worker process
(the default) or on a Dask cluster (`--cluster tcp://HOST:PORT`). The parent process stores
every result as it arrives, one JSON file per mission written atomically, in a directory keyed
on the arguments that decide the results: a rerun skips what is there, and a worker that dies
takes with it only the missions it had not finished.
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import importlib.util
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

CONTROLLERS = {"proposed": ("proposed",), "compared": ("compared",), "both": ("proposed", "compared")}
AXES = ("x_mm", "y_mm", "z_mm", "roll_deg", "pitch_deg", "yaw_deg")
# The sea and the object of each mission, drawn around the paper's Section 4 object (heave 0.2 m,
# 0.1 Hz waves, 0.1 rad angles): uniform in these ranges. The current is the plant's (family).
SEA = {"heave_amp_m": (0.1, 0.3), "wave_hz": (0.05, 0.15), "angle_amp_rad": (0.05, 0.15)}
_SEA_STREAM = 0x5EA     # the mission's own stream: SeedSequence([S, i, _SEA_STREAM])
TIMING_KEYS = ("realtime_factor",)      # wall-clock figures: not part of a mission's result


class CampaignError(Exception):
    """A user's mistake: one line, no traceback."""


def _table1():
    """tools/table1.py, the offline runner every simulated comparison uses (not an installed
    module: it lives beside the package in the source tree)."""
    try:
        from tools import table1
        return table1
    except ImportError:
        path = Path(__file__).resolve().parent.parent / "tools" / "table1.py"
        spec = importlib.util.spec_from_file_location("relsvc_table1", path)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return mod


@dataclasses.dataclass(frozen=True)
class Mission:
    """Everything one mission needs, drawn in the parent and shipped to a worker (picklable)."""
    index: int | None           # None: the nominal vehicle's reference mission
    plant: object               # sim.plant.PlantSpec
    obj: object                 # sim.ocean.DriftingObject
    sensing_seed: int
    chain: str
    duration_s: float
    controllers: tuple
    tune: bool


def draw_sea(seed: int, index: int) -> tuple:
    """(DriftingObject, sensing seed) of mission `index`, from (seed, index) alone."""
    from sim.ocean import DriftingObject
    rng = np.random.default_rng(np.random.SeedSequence([seed, index, _SEA_STREAM]))
    sea = {k: float(rng.uniform(lo, hi)) for k, (lo, hi) in SEA.items()}
    return DriftingObject(**sea), int(rng.integers(1, 2 ** 31))


def missions(family, seed: int, n: int, *, chain: str, duration_s: float, controllers: tuple,
             tune: bool) -> list:
    """The nominal reference mission (the family's nominal plant, the paper's object, sensing
    seed 1: what tools/table1.py flies) followed by missions 0 .. n-1."""
    from sim.ocean import DriftingObject
    common = dict(chain=chain, duration_s=duration_s, controllers=controllers, tune=tune)
    out = [Mission(None, family.nominal, DriftingObject(), 1, **common)]
    for i in range(n):
        obj, sensing_seed = draw_sea(seed, i)
        out.append(Mission(i, family.draw(seed, i), obj, sensing_seed, **common))
    return out


def run_mission(m: Mission) -> dict:
    """One mission: run_table on its draw. The record holds the draw, the result and (apart,
    since it is no result) the wall time."""
    table1 = _table1()
    t0 = time.perf_counter()
    res = table1.run_table(m.chain, m.duration_s, plant=m.plant, obj=m.obj, sensing_seed=m.sensing_seed,
                           controllers=m.controllers, tune=m.tune)
    wall = time.perf_counter() - t0
    for k in TIMING_KEYS:
        res.pop(k, None)
    return {"index": m.index, "sensing_seed": m.sensing_seed, "object": dataclasses.asdict(m.obj),
            "result": res, "wall_s": wall}


# -- storage -----------------------------------------------------------------------------------

def campaign_key(family_bytes: bytes, *, seed: int, chain: str, controller: str, tune: bool,
                 duration_s: float) -> str:
    """The arguments that decide a mission's result (not N: mission i is the same in any N;
    not the engine or the workers: they decide only where it runs)."""
    args = {"family_sha256": hashlib.sha256(family_bytes).hexdigest(), "seed": seed, "chain": chain,
            "controller": controller, "tune": tune, "duration_s": float(duration_s)}
    return hashlib.sha256(json.dumps(args, sort_keys=True).encode()).hexdigest()[:12]


def mission_file(directory: Path, index) -> Path:
    return directory / ("nominal.json" if index is None else f"mission-{index:06d}.json")


def write_atomic(path: Path, record: dict) -> None:
    """Whole or absent: a reader (or a rerun) never sees half a file."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w") as f:
        json.dump(record, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def read_record(path: Path):
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


# -- engines -----------------------------------------------------------------------------------

class _Progress:
    """done / running / failed and an ETA on one terminal line (stderr), if it is a terminal."""

    def __init__(self, total: int, slots: int, stream=None):
        self.total, self.slots, self.stream = total, slots, stream or sys.stderr
        self.done = self.failed = 0
        self.t0 = time.monotonic()
        self.tty = getattr(self.stream, "isatty", lambda: False)()

    def update(self, ok: bool) -> None:
        if ok:
            self.done += 1
        else:
            self.failed += 1
        self.show()

    def show(self) -> None:
        if not self.tty:
            return
        left = self.total - self.done - self.failed
        el = time.monotonic() - self.t0
        eta = f"{el / self.done * left:.0f} s" if self.done else "?"
        self.stream.write(f"\rcampaign: {self.done}/{self.total} done, {min(self.slots, left)} running, "
                          f"{self.failed} failed, ETA {eta}   ")
        self.stream.flush()
        if left == 0:
            self.stream.write("\n")


def _run_local(todo, fn, workers: int, on_result, on_failure):
    import concurrent.futures as cf
    import multiprocessing
    # spawn: a clean interpreter per worker (no state forked from the caller, same on every OS)
    with cf.ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as ex:
        futures = {ex.submit(fn, m): m for m in todo}
        for fut in cf.as_completed(futures):
            try:
                rec = fut.result()
            except Exception as e:      # a dead worker breaks the pool: every unfinished mission
                on_failure(futures[fut], e)
            else:
                on_result(futures[fut], rec)


def _run_dask(todo, fn, address: str, on_result, on_failure):
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise CampaignError("--cluster needs Dask's distributed: pip install -e '.[cluster]'") from None
    try:
        client = Client(address, timeout=20, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as e:
        raise CampaignError(f"--cluster {address}: cannot connect: {e}") from None
    try:
        futures = client.map(fn, todo, pure=False)
        by_key = dict(zip((f.key for f in futures), todo))
        for fut in as_completed(futures, loop=client.loop):
            try:
                rec = fut.result()
            except Exception as e:      # KilledWorker after the scheduler's retries, or the mission's error
                on_failure(by_key[fut.key], e)
            else:
                on_result(by_key[fut.key], rec)
    finally:
        client.close()


def cluster_slots(address: str) -> int:
    from distributed import Client
    with Client(address, timeout=20, set_as_default=False) as c:
        return max(1, sum(c.nthreads().values()))


def run_campaign(family_path, n: int, *, seed: int = 0, controller: str = "both", chain: str = "full",
                 tune: bool = False, duration_s: float = 120.0, workers: int | None = None,
                 cluster: str | None = None, out="out/campaign", progress_stream=None,
                 mission_fn=run_mission) -> dict:
    """Run (or complete) a campaign; return {"directory", "ran", "failed", "records"}, records
    by index (None: the nominal) of every mission stored, this run's and earlier ones'."""
    from relsvc.config import ConfigError
    from sim.plant import load_family
    if not isinstance(n, int) or n <= 0:
        raise CampaignError(f"--missions: expected a positive integer, got {n!r}")
    if seed < 0:
        raise CampaignError(f"--seed: expected a non-negative integer, got {seed!r}")
    if controller not in CONTROLLERS:
        raise CampaignError(f"--controller: expected one of {', '.join(CONTROLLERS)}, got {controller!r}")
    table1 = _table1()
    if chain not in table1.CHAINS:
        raise CampaignError(f"--chain: expected one of {', '.join(table1.CHAINS)}, got {chain!r}")
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise CampaignError(f"--duration: expected a positive number of seconds, got {duration_s!r}")
    if workers is not None and workers <= 0:
        raise CampaignError(f"--workers: expected a positive integer, got {workers!r}")
    try:
        family = load_family(family_path)
        family_bytes = Path(family_path).read_bytes()
    except ConfigError as e:
        raise CampaignError(f"--family {family_path}: {e}") from None
    key = campaign_key(family_bytes, seed=seed, chain=chain, controller=controller, tune=tune,
                       duration_s=duration_s)
    directory = Path(out) / f"{Path(family_path).stem}-{key}"
    directory.mkdir(parents=True, exist_ok=True)
    write_atomic(directory / "campaign.json", {"family": str(family_path), "seed": seed, "chain": chain,
                                               "controller": controller, "tune": tune, "duration_s": duration_s,
                                               "key": key})
    plan = missions(family, seed, n, chain=chain, duration_s=duration_s, controllers=CONTROLLERS[controller],
                    tune=tune)
    records, todo = {}, []
    for m in plan:
        rec = read_record(mission_file(directory, m.index))
        if rec is not None and rec.get("index") == m.index:
            records[m.index] = rec
        else:
            todo.append(m)
    failed = []
    if todo:
        slots = (workers or os.cpu_count() or 1) if cluster is None else cluster_slots(cluster)
        prog = _Progress(len(plan), slots, progress_stream)
        prog.done = len(plan) - len(todo)
        prog.show()

        def on_result(m, rec):
            rec["plant"] = m.plant.to_dict()
            write_atomic(mission_file(directory, m.index), rec)
            records[m.index] = rec
            prog.update(True)

        def on_failure(m, e):
            failed.append((m.index, f"{type(e).__name__}: {e}"))
            prog.update(False)

        if cluster is None:
            _run_local(todo, mission_fn, min(slots, len(todo)), on_result, on_failure)
        else:
            _run_dask(todo, mission_fn, cluster, on_result, on_failure)
    return {"directory": str(directory), "ran": len(todo) - len(failed), "failed": failed, "records": records,
            "controllers": CONTROLLERS[controller], "missions": n}


# -- the distribution --------------------------------------------------------------------------

def _metric_leaves(m: dict, prefix=()):
    """(path, value) of every numeric leaf of a per-controller metrics record M."""
    for k, v in m.items():
        if isinstance(v, dict):
            yield from _metric_leaves(v, prefix + (k,))
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            yield prefix + (k,), float(v)


def _set(d: dict, path: tuple, v) -> None:
    for k in path[:-1]:
        d = d.setdefault(k, {})
    d[path[-1]] = v


def _by_mission_row(rec: dict, controllers) -> dict:
    res = rec["result"]
    p = rec["plant"]
    return {"index": rec["index"], "sensing_seed": rec["sensing_seed"], "object": rec["object"],
            "plant": p, "wall_s": rec["wall_s"],
            "controllers": {c: res["controllers"][c] for c in controllers}}


def summarize(run: dict) -> dict:
    """The campaign's JSON object: the nominal row, p50 / p95 / worst of every metric over the
    missions that did not diverge (per controller), and the divergences with their plants."""
    from sim.plant import plant_from_dict
    controllers = run["controllers"]
    recs = [run["records"][i] for i in range(run["missions"]) if i in run["records"]]
    diverged = []
    stats = {"p50": {}, "p95": {}, "worst": {}}
    for c in controllers:
        values: dict = {}
        for rec in recs:
            m = rec["result"]["controllers"][c]
            if m.get("diverged_s") is not None:
                diverged.append({"index": rec["index"], "controller": c, "diverged_s": m["diverged_s"],
                                 "plant": rec["plant"], "summary": plant_from_dict(rec["plant"]).summary()})
                continue
            for path, v in _metric_leaves({k: v for k, v in m.items() if k != "estimator"}):
                values.setdefault(path, []).append(v)
        for name, f in (("p50", lambda a: np.percentile(a, 50)), ("p95", lambda a: np.percentile(a, 95)),
                        ("worst", np.max)):
            out: dict = {}
            for path, vs in values.items():
                _set(out, path, float(f(np.asarray(vs))))
            stats[name][c] = out
    nominal = run["records"].get(None)
    return {"missions": len(recs), "diverged": diverged,
            "nominal": None if nominal is None else {c: nominal["result"]["controllers"][c] for c in controllers},
            **stats, "by_mission": [_by_mission_row(r, controllers) for r in recs],
            "failed": [{"index": i, "error": e} for i, e in run["failed"]], "directory": run["directory"]}


def format_summary(s: dict, controllers) -> str:
    lines = [f"campaign: {s['missions']} missions, {len(s['diverged'])} diverged runs, results in {s['directory']}"]
    for c in controllers:
        lines.append("")
        lines.append(f"{c:<22}" + "".join(f"{a:>11}" for a in AXES) + f"{'MTI pos':>10}{'MTI ori':>10}{'sat %':>8}")
        rows = [("nominal vehicle", (s["nominal"] or {}).get(c))] + [(label, s[k].get(c)) for k, label in
                                                                    (("p50", "median"), ("p95", "95th percentile"), ("worst", "worst"))]
        for label, m in rows:
            if not m or "rmse" not in m:
                continue
            sat = m.get("saturated_fraction")
            lines.append(f"{label:<22}" + "".join(f"{m['rmse'][a]:>11.3f}" for a in AXES)
                         + f"{m['mti_pos_N_per_s']:>10.1f}{m['mti_ori_Nm_per_s']:>10.2f}"
                         + (f"{100 * sat:>8.1f}" if sat is not None else f"{'-':>8}"))
    for d in s["diverged"]:
        lines.append(f"DIVERGED: mission {d['index']}, {d['controller']} at {d['diverged_s']:.2f} s: {d['summary']}")
    for f in s["failed"]:
        lines.append(f"FAILED: mission {f['index']}: {f['error']}")
    return "\n".join(lines)


# -- plots -------------------------------------------------------------------------------------

def rotational_authority(plant: dict) -> float:
    """Geometric mean of the K, M, N authority: one number for how much more (or less) torque the
    vehicle has than the controller's model expects."""
    return float(np.exp(np.mean(np.log(plant["authority"][3:]))))


def write_plots(s: dict, controllers, directory) -> list:
    """Histograms of each axis' RMSE, and RMSE against rotational authority and thrust lag."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    rows = s["by_mission"]
    paths = []
    fig, axs = plt.subplots(2, 3, figsize=(12, 6.5))
    for ax, a in zip(axs.flat, AXES):
        for c in controllers:
            v = [r["controllers"][c]["rmse"][a] for r in rows if r["controllers"][c].get("diverged_s") is None]
            ax.hist(v, bins=20, alpha=0.6, label=c)
            if s["nominal"]:
                ax.axvline(s["nominal"][c]["rmse"][a], ls="--", color="k", lw=0.8)
        ax.set_xlabel(f"RMSE {a}")
    axs.flat[0].legend()
    fig.suptitle(f"RMSE over {s['missions']} missions (dashed: nominal vehicle)")
    fig.tight_layout()
    paths.append(Path(directory) / "rmse_hist.png")
    fig.savefig(paths[-1], dpi=90)
    plt.close(fig)
    fig, axs = plt.subplots(2, 6, figsize=(18, 6))
    for j, a in enumerate(AXES):
        for c in controllers:
            ok = [r for r in rows if r["controllers"][c].get("diverged_s") is None]
            y = [r["controllers"][c]["rmse"][a] for r in ok]
            axs[0, j].scatter([rotational_authority(r["plant"]) for r in ok], y, s=8, label=c)
            axs[1, j].scatter([r["plant"]["thrust_lag_s"] for r in ok], y, s=8, label=c)
        axs[0, j].set_xscale("log")
        axs[0, j].set_xlabel("rotational authority")
        axs[1, j].set_xlabel("thrust lag [s]")
        axs[0, j].set_title(f"RMSE {a}")
    axs[0, 0].legend()
    fig.tight_layout()
    paths.append(Path(directory) / "rmse_vs_authority_lag.png")
    fig.savefig(paths[-1], dpi=90)
    plt.close(fig)
    return [str(p) for p in paths]


# -- command line ------------------------------------------------------------------------------

class _OneLineParser(argparse.ArgumentParser):
    def error(self, message):
        print(f"{self.prog}: {message}", file=sys.stderr)
        raise SystemExit(2)


def build_parser(prog="relsvc campaign") -> argparse.ArgumentParser:
    ap = _OneLineParser(prog=prog, description="Monte Carlo campaign over a plant family (docs/campaign.md)")
    ap.add_argument("--family", required=True, metavar="FILE", help="a family file (config/plants/bluerov2_like.toml)")
    ap.add_argument("--missions", required=True, type=int, metavar="N", help="missions drawn from the family")
    ap.add_argument("--seed", type=int, default=0, help="mission i's draw depends on (seed, i) only (default 0)")
    ap.add_argument("--controller", default="both", choices=tuple(CONTROLLERS))
    ap.add_argument("--chain", default="full", choices=("ideal", "actuators", "sensing", "full"))
    ap.add_argument("--tune", action="store_true", help="tune Mbar offline on each mission's plant first (Remark 5)")
    ap.add_argument("--duration", type=float, default=120.0, help="mission length [s] (default 120)")
    ap.add_argument("--workers", type=int, default=None, help="local worker processes (default: the CPUs)")
    ap.add_argument("--cluster", metavar="ADDRESS", default=None, help="a Dask scheduler, tcp://HOST:PORT")
    ap.add_argument("--out", default="out/campaign", help="results directory (default out/campaign)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    return ap


def main(argv=None, prog="relsvc campaign") -> int:
    a = build_parser(prog).parse_args(argv)
    try:
        run = run_campaign(a.family, a.missions, seed=a.seed, controller=a.controller, chain=a.chain,
                           tune=a.tune, duration_s=a.duration, workers=a.workers, cluster=a.cluster, out=a.out)
    except CampaignError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 2
    s = summarize(run)
    try:
        s["plots"] = write_plots(s, run["controllers"], run["directory"]) if s["by_mission"] else []
    except ImportError:
        print(f"{prog}: no plots (matplotlib missing: pip install -e '.[plots]')", file=sys.stderr)
    print(json.dumps(s) if a.json else format_summary(s, run["controllers"]))
    if run["failed"]:
        print(f"{prog}: {len(run['failed'])} missions failed; the finished ones are stored in {run['directory']}: "
              "run the same command again to complete the rest", file=sys.stderr)
        return 1
    return 0

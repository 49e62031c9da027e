#!/usr/bin/env python3
"""Speed figures: one controller tick (core.step) in microseconds, measured inside the paper's
closed loop so the inputs are realistic, and the offline loop's real-time factor.

Prints figures, asserts nothing: the targets (tick p99 <= 300 us, loop >= 50x real time) are
read off the output, not enforced by a timed test that would flake on a loaded machine.

"tick_cold_us" is the tick as the daemon runs it: one every 10 ms with a sleep in between, so
caches and branch predictors are cold at each tick (several times the back-to-back cost). The
recorded full-chain ticks are replayed with a 9.5 ms sleep before each, under SCHED_FIFO and
pinned to one CPU when the process may do so (root), else as an ordinary process; the garbage
collector is off during the replay as in the daemon's loop."""
from __future__ import annotations

import argparse
import gc
import json
import os
import sys
import time
from contextlib import contextmanager
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

import relsvc.core.step as core_step  # noqa: E402
from relsvc.core.step import StepParams  # noqa: E402
from sim import runner  # noqa: E402
from sim.runner import Scenario, run  # noqa: E402


def percentiles_us(samples_s) -> dict:
    a = np.asarray(samples_s) * 1e6
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "n": int(a.size)}


def timed(fn, samples: list, keep: list | None = None):
    """fn, with each call's duration appended to `samples` (and its arguments to `keep`)."""
    def wrapper(*a, **k):
        if keep is not None:
            keep.append(a)              # the controller's states are immutable: safe to keep
        t0 = time.perf_counter()
        r = fn(*a, **k)
        samples.append(time.perf_counter() - t0)
        return r
    return wrapper


@contextmanager
def patched(obj, name: str, value):
    """obj.name = value for the block (the runner's step, the step's estimator)."""
    real = getattr(obj, name)
    setattr(obj, name, value)
    try:
        yield real
    finally:
        setattr(obj, name, real)


def time_ticks(duration_s: float) -> dict:
    """Every core.step call of the closed loop, timed on its own."""
    samples = []
    with patched(runner, "step", timed(core_step.step, samples)):
        run(Scenario(duration_s=duration_s), StepParams())
    return percentiles_us(samples)


class _TimedActuation:
    """Delegates to an Allocation and times each allocate() call on its own."""

    def __init__(self, alloc):
        self.alloc, self.samples = alloc, []

    def initial_state(self):
        return self.alloc.initial_state()

    def allocate(self, state, tau, **kw):
        t0 = time.perf_counter()
        r = self.alloc.allocate(state, tau, **kw)
        self.samples.append(time.perf_counter() - t0)
        return r


def time_actuated(duration_s: float) -> dict:
    """The paper's scenario through the ArduSub actuator chain (table1 --chain actuators):
    the allocation alone, and the whole tick (TDC + allocation), each call timed."""
    from sim.thrusters import ChainSpec, build_allocation
    spec = ChainSpec()
    timed_alloc = _TimedActuation(build_allocation(spec))
    ticks = []
    with patched(runner, "step", timed(core_step.step, ticks)):
        log = run(Scenario(duration_s=duration_s, actuators=spec), StepParams(actuation=timed_alloc))
    # the same requests again, each call repeated 3 times and the fastest kept: the code's own
    # cost per tick, without the preemptions a loaded machine adds to single timings
    alloc = timed_alloc.alloc
    st, best = alloc.initial_state(), []
    for tau in log.tau_req:
        b = float("inf")
        for _ in range(3):
            t0 = time.perf_counter()
            r = alloc.allocate(st, tau)
            b = min(b, time.perf_counter() - t0)
        st = r[0]
        best.append(b)
    return {"allocation_us": percentiles_us(timed_alloc.samples),
            "allocation_min_of_3_us": percentiles_us(best),
            "tick_actuators_us": percentiles_us(ticks),
            "realtime_factor_actuators": duration_s / log.wall_s}


def _record_full_chain(duration_s: float):
    """Run the full chain (table1 --chain full: sensors -> estimator -> TDC -> allocation ->
    ArduSub actuator chain) with every tick's arguments kept and each tick and estimator call
    timed: (log, recs, tick samples, estimator samples)."""
    from relsvc.core.estimator import EstimatorParams
    from sim.sensors import SensingConfig
    from sim.thrusters import ChainSpec, build_allocation
    spec = ChainSpec()
    sc = Scenario(duration_s=duration_s, actuators=spec, sensing=SensingConfig())
    est = EstimatorParams(model_inertia=tuple(float(v) for v in np.diag(sc.vehicle.M())))
    est_samples, ticks, recs = [], [], []
    with patched(core_step, "estimator_update", timed(core_step.estimator_update, est_samples)), \
            patched(runner, "step", timed(core_step.step, ticks, keep=recs)):
        log = run(sc, StepParams(actuation=build_allocation(spec), estimator=est))
    return log, recs, ticks, est_samples


def time_sensing(duration_s: float, recorded=None) -> dict:
    """The full chain: the estimator alone and the whole tick (estimator + TDC + allocation)."""
    log, recs, ticks, est_samples_all = recorded or _record_full_chain(duration_s)
    # the same ticks again, each repeated 3 times and the fastest kept (as for the allocation):
    # the code's own cost, without a loaded machine's preemptions
    real_step, est_samples, best_tick, best_est = core_step.step, [], [], []
    with patched(core_step, "estimator_update", timed(core_step.estimator_update, est_samples)):
        for p, s_, i in recs:
            del est_samples[:]
            bt = float("inf")
            for _ in range(3):
                t0 = time.perf_counter()
                real_step(p, s_, i)
                bt = min(bt, time.perf_counter() - t0)
            best_tick.append(bt)
            best_est.append(min(est_samples))
    return {"estimator_us": percentiles_us(est_samples_all), "tick_full_us": percentiles_us(ticks),
            "estimator_min_of_3_us": percentiles_us(best_est), "tick_full_min_of_3_us": percentiles_us(best_tick),
            "realtime_factor_full": duration_s / log.wall_s}


@contextmanager
def realtime(cpu: int | None = None):
    """SCHED_FIFO (priority 50) pinned to one CPU (the last one by default) for the block, as
    the daemon runs; silently an ordinary process when that is not permitted. Yields whether
    it is in effect."""
    try:
        policy, prio = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
        cpus = os.sched_getaffinity(0)
        os.sched_setaffinity(0, {max(cpus) if cpu is None else cpu})
    except (AttributeError, OSError):
        yield False
        return
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
        rt = True
    except OSError:
        rt = False
    try:
        yield rt
    finally:
        if rt:
            os.sched_setscheduler(0, policy, os.sched_param(prio))
        os.sched_setaffinity(0, cpus)


def time_cold(duration_s: float, n_ticks: int = 1500, sleep_s: float = 0.0095, recorded=None) -> dict:
    """The recorded full-chain ticks (after the first 2 s) replayed one at a time with a sleep
    of sleep_s before each: the whole tick as the daemon pays it, with cold caches."""
    recs = (recorded or _record_full_chain(duration_s))[1]
    recs = recs[200:200 + n_ticks]
    samples, real_step, pc = [], core_step.step, time.perf_counter
    gc_on = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        with realtime() as rt:
            for p, s_, i in recs:
                time.sleep(sleep_s)
                t0 = pc()
                real_step(p, s_, i)
                samples.append(pc() - t0)
    finally:
        if gc_on:
            gc.enable()
    return {"tick_cold_us": percentiles_us(samples), "tick_cold_sched_fifo": rt}


def realtime_factor(duration_s: float, repeats: int = 3) -> float:
    """Best of a few runs: the figure is the loop's speed, not the machine's other load."""
    best = min(run(Scenario(duration_s=duration_s), StepParams()).wall_s for _ in range(repeats))
    return duration_s / best


CAMPAIGN_MISSION_S = 120.0     # a campaign's default mission: the paper's 120 s, full chain, both controllers


def campaign_throughput(duration_s: float, repeats: int = 3) -> dict:
    """Campaign missions (relsvc/campaign.py's run_mission on the family's first draw) per minute
    of one core, for missions of CAMPAIGN_MISSION_S: measured on `duration_s`-long ones (the
    loop's cost is per tick), best of `repeats`, in this process (a worker runs exactly this)."""
    from relsvc import campaign
    from sim.plant import load_family
    family = load_family(Path(__file__).resolve().parent.parent / "config" / "plants" / "bluerov2_like.toml")
    m = campaign.missions(family, 0, 1, chain="full", duration_s=duration_s, controllers=("proposed", "compared"),
                          tune=False)[1]
    wall = min(campaign.run_mission(m)["wall_s"] for _ in range(repeats))
    per_mission_s = wall * CAMPAIGN_MISSION_S / duration_s
    return {"campaign_missions_per_core_min": 60.0 / per_mission_s, "campaign_mission_s": CAMPAIGN_MISSION_S,
            "campaign_mission_wall_s": per_mission_s}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--duration", type=float, default=120.0,
                    help="simulated seconds per run (default: the paper's whole mission, whose saturated "
                         "start-up, ~1.3 s, then weighs in the percentiles as it does in a mission)")
    ap.add_argument("--cold-ticks", type=int, default=1500,
                    help="ticks replayed for tick_cold_us (10 ms each); 0 skips it")
    a = ap.parse_args(argv)
    res = {"tick_us": time_ticks(a.duration), "realtime_factor": realtime_factor(a.duration)}
    res.update(time_actuated(a.duration))
    recorded = _record_full_chain(a.duration)
    res.update(time_sensing(a.duration, recorded))
    if a.cold_ticks > 0:
        res.update(time_cold(a.duration, a.cold_ticks, recorded=recorded))
    res.update(campaign_throughput(min(a.duration, 30.0)))
    if a.json:
        print(json.dumps(res))
    else:
        t = res["tick_us"]
        print(f"controller tick: p50 {t['p50']:.1f} us, p99 {t['p99']:.1f} us over {t['n']} ticks")
        print(f"offline loop: {res['realtime_factor']:.0f}x real time")
        al, ta = res["allocation_us"], res["tick_actuators_us"]
        print(f"allocation: p50 {al['p50']:.1f} us, p99 {al['p99']:.1f} us; tick with allocation: "
              f"p50 {ta['p50']:.1f} us, p99 {ta['p99']:.1f} us; actuator-chain loop "
              f"{res['realtime_factor_actuators']:.0f}x real time")
        es, tf = res["estimator_min_of_3_us"], res["tick_full_min_of_3_us"]
        print(f"estimator: p50 {es['p50']:.1f} us, p99 {es['p99']:.1f} us; whole tick (estimator + TDC + "
              f"allocation): p50 {tf['p50']:.1f} us, p99 {tf['p99']:.1f} us (fastest of 3 per tick); full-chain loop "
              f"{res['realtime_factor_full']:.0f}x real time")
        if "tick_cold_us" in res:
            tc = res["tick_cold_us"]
            print(f"whole tick, cold (9.5 ms sleep before each, "
                  f"{'SCHED_FIFO, pinned' if res['tick_cold_sched_fifo'] else 'ordinary scheduling'}): "
                  f"median {tc['p50']:.1f} us, p99 {tc['p99']:.1f} us over {tc['n']} ticks")
        print(f"campaign: {res['campaign_missions_per_core_min']:.2f} missions per core-minute "
              f"({res['campaign_mission_s']:.0f} s full-chain missions, both controllers, "
              f"{res['campaign_mission_wall_s']:.1f} s each on one core)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

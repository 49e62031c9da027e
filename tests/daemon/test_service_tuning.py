"""The loop's process tuning: garbage collection between ticks, scheduling choices."""
import gc
import os
import threading

import pytest

from relsvc import dryrun, service
from relsvc.config import Config
from relsvc.params import step_params


class _Link:
    attitude = position = status = pilot_gain = None
    input_ignored = None

    def report(self):
        return {}


def test_run_collects_garbage_between_ticks_and_restores_the_collector():
    cfg = Config()
    svc = service.Service(cfg, step_params(cfg), _Link(), None)
    assert gc.isenabled()
    seen = []

    def on_tick(s, now):
        seen.append(gc.isenabled())
        for _ in range(3000):                   # cycles: only the collector frees them
            a = []
            a.append(a)
    collected = []
    gc.callbacks.append(lambda phase, info: phase == "stop" and collected.append(threading.get_ident()))
    try:
        svc.run(duration_s=0.1, on_tick=on_tick)
    finally:
        gc.callbacks.pop()
    assert seen and not any(seen)               # automatic collection off while the loop runs
    assert collected and set(collected) == {threading.get_ident()}      # ... done by the loop itself
    assert gc.isenabled() and gc.get_freeze_count() == 0


def test_collect_garbage_waits_for_slack_but_not_forever(monkeypatch):
    cfg = Config()
    svc = service.Service(cfg, step_params(cfg), _Link(), None)
    calls = []
    monkeypatch.setattr(service.gc, "collect", lambda gen=2: calls.append(gen))
    t0 = gc.get_threshold()[0]
    monkeypatch.setattr(service.gc, "get_count", lambda: (t0 + 1, 0, 0))
    svc._collect_garbage(svc.clock() + 1e-3)            # 1 ms left: not now
    assert calls == []
    svc._collect_garbage(svc.clock() + 9e-3)            # time to spare: the young generation
    assert calls == [0]
    monkeypatch.setattr(service.gc, "get_count", lambda: (service.GC_FORCE * t0, 0, 0))
    svc._collect_garbage(svc.clock())                   # put off too long: now, whatever is left
    assert calls == [0, 0]


def test_dry_run_priority(monkeypatch):
    assert dryrun.dry_run_priority(7) == 7
    monkeypatch.setattr(os, "geteuid", lambda: 0)
    assert dryrun.dry_run_priority(0) == dryrun.DRY_RUN_PRIORITY
    monkeypatch.setattr(os, "geteuid", lambda: 1000)
    assert dryrun.dry_run_priority(0) == 0


def test_try_realtime_off_and_refused(monkeypatch):
    assert service.try_realtime(0) == "off"

    def refuse(*a):
        raise PermissionError("not root")
    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    assert service.try_realtime(10).startswith("not available")
    assert "off" in service.tune_process(0)


def test_the_allocation_builds_its_rest_state_once_and_per_allocation():
    """Every tick not engaged starts from the actuation's rest state: built once per
    Allocation (its pilot-gain tables cost ~1.6 ms), equal to a fresh build, and rebuilt for
    an Allocation with another gain."""
    import dataclasses
    alloc = step_params(Config()).actuation
    first = alloc.initial_state()
    assert alloc.initial_state() is first                       # the second one is the cache
    fresh = dataclasses.replace(alloc)                          # same settings, new cache
    assert fresh.initial_state() == first and fresh.initial_state() is not first
    other = dataclasses.replace(alloc, pilot_gain=1.0)
    assert other.initial_state().tables == other.manual_tables(1.0)
    assert other.initial_state().tables != first.tables


def test_pinning_keeps_the_last_cpu_for_the_loop(monkeypatch):
    calls = []
    monkeypatch.setattr(os, "sched_setscheduler", lambda pid, pol, prm: calls.append(("fifo", prm.sched_priority)))
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2})
    monkeypatch.setattr(os, "sched_setaffinity", lambda pid, cpus: calls.append(("cpus", sorted(cpus))))
    text = service.tune_process(20, pin=True)
    assert calls == [("fifo", 19), ("cpus", [0, 1])] and "CPU 2 kept for the loop" in text
    calls.clear()
    assert service.realtime_loop(20) == "SCHED_FIFO 20 on CPU 2"
    assert calls == [("fifo", 20), ("cpus", [2])]
    calls.clear()
    service.tune_process(20, pin=False)                 # no pinning asked: none, and none kept
    assert calls == [("fifo", 19)] and service.realtime_loop(20) == "SCHED_FIFO 20"
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {3})
    calls.clear()
    service.tune_process(20, pin=True)                  # one CPU: nothing to pin
    assert calls == [("fifo", 19)] and service._LOOP_CPU is None
    calls.clear()
    service.tune_process(0, pin=True)                   # no real-time: no pinning either
    assert calls == [] and service._LOOP_CPU is None


def test_cpu_latency_request_is_held_and_released(tmp_path):
    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"")
    assert service.hold_cpu_latency(-1, str(dev)) == "cpu latency untouched" and service._LATENCY_FD is None
    assert service.hold_cpu_latency(0, str(dev)) == "cpu idle exit latency <= 0 us"
    assert service._LATENCY_FD is not None and dev.read_bytes() == b"\0\0\0\0"     # an s32, held open
    service.release_cpu_latency()
    assert service._LATENCY_FD is None
    assert service.hold_cpu_latency(0, str(tmp_path / "missing")).startswith("cpu latency request not available")


def test_the_logged_sample_age_is_that_of_the_sample_the_tick_used(monkeypatch):
    """A telemetry sample that arrives while a tick computes is the next tick's: the tick's
    record (and its loop figure) give the age of the one it read at its start."""
    from relsvc.core.samples import AttitudeSample

    class Recorder:
        records = []

        def record(self, topic, data, t_ns):
            self.records.append(data)

        def record_tf(self, *a):
            pass

    cfg = Config()
    link = _Link()
    now = 100.0
    link.attitude = AttitudeSample(now - 0.004, now - 0.003, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    real_step = service.step

    def step_while_a_sample_arrives(params, state, inputs):
        link.attitude = AttitudeSample(now + 0.001, now + 0.001, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        return real_step(params, state, inputs)
    monkeypatch.setattr(service, "step", step_while_a_sample_arrives)
    svc = service.Service(cfg, step_params(cfg), link, None, Recorder())
    svc.tick(now, now)
    rec, = Recorder.records
    assert rec["timing"]["sample_age_us"] == pytest.approx(4000.0, abs=1e-3)
    assert svc.figures.summary()["sample_age_p50_ms"] == pytest.approx(4.0, abs=1e-6)

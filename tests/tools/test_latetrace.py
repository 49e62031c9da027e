"""Late-tick attribution against the kernel's scheduler trace: the parser on lines in tracefs's
own format (copied from a real dry run's trace), the split of a late tick's delay on
hand-built timelines with known answers, the tracer's settings put back (on a stand-in
tracefs directory), and, where this process may trace (root, tracefs), a real trace of a
sleeping child process."""
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tools import latetrace as S

HEADER = """# tracer: nop
#
# entries-in-buffer/entries-written: 199970/200012   #P:2
#
#           TASK-PID     CPU#  |||||  TIMESTAMP  FUNCTION
#              | |         |   |||||     |         |
"""

LOOP = 100


def sw(t, cpu, prev, prev_pid, state, nxt, next_pid, task=None):
    task = task or f"{prev}-{prev_pid}"
    return (f"{task:>16s}   [{cpu:03d}] d..2. {t:.6f}: sched_switch: prev_comm={prev} prev_pid={prev_pid} "
            f"prev_prio=79 prev_state={state} ==> next_comm={nxt} next_pid={next_pid} next_prio=79")


def wake(t, cpu, pid, target, waker="<idle>-0", irq=True):
    flags = "dNh4." if irq else "d..3."
    return (f"{waker:>16s}   [{cpu:03d}] {flags} {t:.6f}: sched_wakeup: comm=python pid={pid} prio=79 "
            f"target_cpu={target:03d}")


def tick(seq, deadline, start, compute_us=200.0, state="engaged"):
    return {"seq": seq, "deadline_ns": round(deadline * 1e9), "t_ns": round(start * 1e9), "state": state,
            "timing": {"lateness_us": (start - deadline) * 1e6, "compute_us": compute_us}}


def trace(*lines):
    return S.parse(HEADER + "\n".join(lines) + "\n")


def test_parse_real_lines():
    text = HEADER + "\n".join([
        "          <idle>-0       [001] dNh4. 32808.414093: sched_wakeup: comm=python pid=30586 prio=79 target_cpu=001",
        "          <idle>-0       [001] dNh4. 32808.414123: sched_wakeup: comm=memfd:sealed-91 pid=29605 prio=120 target_cpu=001",
        "           net-0-30591   [000] d.h3. 32808.422646: sched_wakeup: comm=python pid=30589 prio=80 target_cpu=000",
        "          <idle>-0       [001] d..2. 32808.422791: sched_switch: prev_comm=swapper/1 prev_pid=0 prev_prio=120 "
        "prev_state=R ==> next_comm=python next_pid=30586 next_prio=79",
        "     python-30596   [000] d..2. 32808.423243: sched_switch: prev_comm=python prev_pid=30596 prev_prio=81 "
        "prev_state=S ==> next_comm=net-0 next_pid=30594 next_prio=81",
        "  tokio-rt-worker-341   [000] d..3. 32808.423300: sched_wakeup: comm=python pid=30586 prio=79 target_cpu=001",
        "          <idle>-0       [000] ..s1. 32808.404408: softirq_entry: vec=7 [action=SCHED]",
    ])
    tr = S.parse(text)
    assert tr.lost_events == 42
    assert [(w.pid, w.target_cpu, w.in_irq, w.waker) for w in tr.wakeups] == [
        (30586, 1, True, "<idle>-0"), (29605, 1, True, "<idle>-0"), (30589, 0, True, "net-0-30591"),
        (30586, 1, False, "tokio-rt-worker-341")]
    assert [(s.prev, s.prev_state, s.next, s.cpu) for s in tr.switches] == [
        ("swapper/1-0", "R", "python-30586", 1), ("python-30596", "S", "net-0-30594", 0)]


def woken_on_time_then_blocked(block_at, release_at, run_at, waker="python-300"):
    """The loop's wait ends on time (0.00995, deadline 0.010); it blocks at block_at until
    `waker` releases it (None: an interrupt, a timed wait ending) at release_at."""
    return trace(sw(0.001, 1, "python", LOOP, "S", "swapper/1", 0),
                 wake(0.00995, 1, LOOP, 1),
                 sw(0.00995, 1, "swapper/1", 0, "R", "python", LOOP, task="<idle>-0"),
                 sw(block_at, 1, "python", LOOP, "S", "swapper/1", 0),
                 wake(release_at, 0 if waker else 1, LOOP, 1, **({"waker": waker, "irq": False} if waker else {})),
                 sw(run_at, 1, "swapper/1", 0, "R", "python", LOOP, task="<idle>-0"))


def test_late_timer_then_idle_cpu_is_the_host():
    # the loop sleeps from 0.001; its 0.010 deadline's timer fires at 0.013, the idle CPU
    # only runs it at 0.015; the tick starts at 0.0151
    tr = trace(sw(0.001, 1, "python", LOOP, "S", "swapper/1", 0),
               wake(0.013, 1, LOOP, 1),
               sw(0.015, 1, "swapper/1", 0, "R", "python", LOOP, task="<idle>-0"))
    a = S.attribute(tr, [tick(1, 0.010, 0.0151)], LOOP, 0.01)
    (row,) = a["ticks"]
    la = row["lateness"]
    assert la["timer_ms"] == pytest.approx(3.0, abs=1e-3)
    assert la["idle_ms"] == pytest.approx(2.0, abs=1e-3)
    assert la["oncpu_ms"] == pytest.approx(0.1, abs=1e-3)
    assert la["guest_ms"] == 0 and row["cause"] == "host"


def test_another_task_on_the_loops_cpu_is_the_guest():
    # woken on time, but hog-200 holds CPU 1 until 0.014
    tr = trace(sw(0.001, 1, "python", LOOP, "S", "hog", 200),
               wake(0.00995, 1, LOOP, 1, waker="hog-200"),
               sw(0.014, 1, "hog", 200, "R", "python", LOOP))
    a = S.attribute(tr, [tick(1, 0.010, 0.0141)], LOOP, 0.01)
    (row,) = a["ticks"]
    assert row["lateness"]["tasks"] == {"hog-200": pytest.approx(4.0, abs=1e-3)}
    assert row["cause"] == "guest" and a["late_guest"] == 1 and a["late_host"] == 0


def test_a_lock_taken_after_the_wait_is_the_guest_and_names_its_holder():
    # awake at 0.00995, blocks at 0.0100 (the GIL), released by python-300 at 0.0125
    tr = woken_on_time_then_blocked(0.0100, 0.0125, 0.0126)
    a = S.attribute(tr, [tick(1, 0.010, 0.0127)], LOOP, 0.01)
    (row,) = a["ticks"]
    assert row["lateness"]["blocked_on"] == {"python-300": pytest.approx(2.5, abs=1e-3)}
    assert row["lateness"]["idle_ms"] == pytest.approx(0.1, abs=1e-3)
    assert row["cause"] == "guest"


def usual_ticks(n=5, t0=0.04):
    """n on-time ticks of the usual 200 us compute, after the ones under test."""
    return [tick(10 + k, t0 + 0.01 * k, t0 + 0.01 * k) for k in range(n)]


def test_blocking_inside_the_compute_counts_and_own_cpu_time_does_not():
    # on time; 0.3 ms into the tick it waits 8 ms for python-300's lock, then 2.2 ms of its own
    tr = woken_on_time_then_blocked(0.0103, 0.0183, 0.0183)
    ticks = [tick(1, 0.010, 0.01001, compute_us=10_500.0), tick(2, 0.030, 0.0300)] + usual_ticks()
    a = S.attribute(tr, ticks, LOOP, 0.01)
    (row,) = a["ticks"]
    assert row["missed"] == 1 and a["deadline_misses"] == 1
    assert row["compute"]["blocked_on"] == {"python-300": pytest.approx(8.0, abs=1e-3)}
    assert row["compute"]["oncpu_ms"] == pytest.approx(2.5, abs=1e-2)
    assert row["cause"] == "guest" and a["misses_guest"] == 1 and a["usual_compute_ms"] == 0.2


def test_a_compute_long_on_the_cpu_is_on_cpu_not_the_small_wait_inside_it():
    # as seen in a dry run: 12.4 ms on the CPU, 0.3 ms of it a timed lock wait; the usual
    # compute is 0.2 ms. Neither the lock (guest) nor the host explains it: on-cpu
    tr = woken_on_time_then_blocked(0.0103, 0.0106, 0.0106, waker=None)
    ticks = [tick(1, 0.010, 0.01001, compute_us=12_700.0), tick(2, 0.030, 0.0300)] + usual_ticks()
    a = S.attribute(tr, ticks, LOOP, 0.01)
    (row,) = a["ticks"]
    assert row["compute"]["blocked_on"] == {"timed wait": pytest.approx(0.3, abs=1e-3)}
    assert row["cause"] == "on-cpu" and a["misses_oncpu"] == 1 and a["misses_guest"] == 0


def test_late_ticks_finds_gaps_and_lateness():
    ticks = [tick(1, 0.010, 0.0101), tick(2, 0.020, 0.0225), tick(3, 0.050, 0.0501), tick(4, 0.060, 0.0601)]
    got = [(r["seq"], m) for r, m in S.late_ticks(ticks, 0.01, 1e-3)]
    assert got == [(2, 2)]          # 2.5 ms late, then 0.03 and 0.04 skipped


def test_no_events_for_the_thread_is_unknown_not_host():
    tr = trace(sw(0.001, 1, "other", 7, "S", "swapper/1", 0))
    a = S.attribute(tr, [tick(1, 0.010, 0.013)], LOOP, 0.01)
    la = a["ticks"][0]["lateness"]
    assert la["host_ms"] == 0 and la["guest_ms"] == 0


def fake_tracefs(tmp_path):
    root = tmp_path / "tracing"
    for name, value in {"trace": "", "trace_clock": "[local] global mono\n", "buffer_size_kb": "1408\n",
                        "tracing_on": "1\n"}.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text(value)
    for e in S.EVENTS:
        (root / "events" / e).mkdir(parents=True, exist_ok=True)
        (root / "events" / e / "enable").write_text("0\n")
    return root


def test_tracing_sets_the_events_and_puts_everything_back(tmp_path):
    root = fake_tracefs(tmp_path)
    with S.Tracing(str(root), buffer_kb=4096):
        assert (root / "trace_clock").read_text() == "mono"
        assert (root / "buffer_size_kb").read_text() == "4096"
        assert all((root / "events" / e / "enable").read_text() == "1" for e in S.EVENTS)
        assert (root / "tracing_on").read_text() == "1"
        (root / "trace").write_text(HEADER + "x\n")
    assert (root / "trace_clock").read_text() == "local"
    assert (root / "buffer_size_kb").read_text() == "1408"
    assert (root / "tracing_on").read_text() == "1"
    assert all((root / "events" / e / "enable").read_text() == "0" for e in S.EVENTS)


def _may_trace() -> bool:
    return os.geteuid() == 0 and Path(S.TRACEFS).is_dir() and sys.platform.startswith("linux")


@pytest.mark.skipif(not _may_trace(), reason="tracing needs root and tracefs")
def test_a_real_trace_of_a_sleeping_child():
    """A child sleeping 5 ms twenty times: its timeline on the real trace has each sleep as a
    blocked span ended by an interrupt-context wakeup, and a span in its sleep is a late timer
    (it sleeps while 'due'), not guest time."""
    try:
        tracing = S.Tracing(buffer_kb=4096).__enter__()
    except (RuntimeError, OSError) as e:
        pytest.skip(f"cannot trace here: {e}")
    try:
        child = subprocess.Popen([sys.executable, "-c", "import time\nfor _ in range(20): time.sleep(0.005)"])
        child.wait(10)
        time.sleep(0.01)
    finally:
        tracing.__exit__(None, None, None)
    tr = S.parse(tracing.captured)
    tl = S.ThreadTimeline(tr, child.pid)
    # its sleeps: blocked spans of about 5 ms, each ended by an interrupt-context wakeup
    sleeps = [i for i in range(len(tl.spans) - 1)
              if tl.spans[i][0] == "blocked" and 0.004 < tl.times[i + 1] - tl.times[i] < 0.05]
    assert len(sleeps) >= 15, tl.spans
    assert sum(1 for i in sleeps if tl.wakers[i + 1] is not None and tl.wakers[i + 1].in_irq) >= 15
    # one of them, taken as if its deadline had been at its end: all of it is timer time
    i = sleeps[len(sleeps) // 2]
    a, b = tl.times[i], tl.times[i + 1]
    d = tl.delay(a, b, deadline=b + 1.0)
    assert d.timer == pytest.approx(b - a, rel=1e-6) and d.guest == 0


def test_command_line_on_a_recorded_log_and_trace(tmp_path, capsys):
    """`tools/latetrace.py --trace T --log L --tid N --json` on a real MCAP log (written by the
    Recorder, read back by the analysis loader) and a trace file."""
    import json

    from tests.logs.test_analysis import tick as log_tick
    from tests.logs.test_analysis import write_log
    # ticks every 10 ms from 1.000 s; the one due at 1.020 starts 12 ms late (timer), so 1.030
    # is skipped
    ticks = [log_tick(k, t_ns=round((1.0 + 0.01 * k) * 1e9)) for k in range(2)]
    ticks.append(log_tick(2, t_ns=round(1.032 * 1e9), deadline_ns=round(1.020 * 1e9), lateness_us=12_000.0))
    ticks += [log_tick(k, t_ns=round((1.0 + 0.01 * k) * 1e9)) for k in range(4, 6)]
    log = write_log(tmp_path / "d.mcap", ticks)
    tr = tmp_path / "t.trace"
    tr.write_text(HEADER + "\n".join([sw(1.011, 1, "python", LOOP, "S", "swapper/1", 0),
                                      wake(1.0319, 1, LOOP, 1),
                                      sw(1.0319, 1, "swapper/1", 0, "R", "python", LOOP, task="<idle>-0")]) + "\n")
    assert S.main(["--trace", str(tr), "--log", str(log), "--tid", str(LOOP), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["deadline_misses"] == 1 and out["misses_host"] == 1 and out["lost_events"] == 42
    (row,) = out["ticks"]
    assert row["seq"] == 2 and row["lateness"]["timer_ms"] == pytest.approx(11.9, abs=1e-3)


def test_tracing_refuses_to_take_over_a_recording_in_progress(tmp_path):
    root = fake_tracefs(tmp_path)
    (root / "events" / S.EVENTS[0] / "enable").write_text("1\n")
    with pytest.raises(RuntimeError, match="already recording"):
        S.Tracing(str(root)).__enter__()
    assert (root / "events" / S.EVENTS[0] / "enable").read_text() == "1\n"


def test_a_delay_outside_the_trace_is_untraced():
    tr = trace(sw(0.0135, 1, "swapper/1", 0, "R", "python", LOOP, task="<idle>-0"))   # trace began at 0.0135
    a = S.attribute(tr, [tick(1, 0.010, 0.0136)], LOOP, 0.01)
    assert a["ticks"][0]["cause"] == "untraced" and a["late_untraced"] == 1
    assert a["ticks"][0]["lateness"]["unknown_ms"] == pytest.approx(3.5, abs=1e-3)


def test_a_lock_wait_that_times_out_is_still_the_guest():
    # awake on time, then waits for the GIL in timed waits (interrupt-ended) until 0.013
    tr = woken_on_time_then_blocked(0.00996, 0.013, 0.013, waker=None)
    a = S.attribute(tr, [tick(1, 0.010, 0.0131)], LOOP, 0.01)
    (row,) = a["ticks"]
    assert row["lateness"]["blocked_on"] == {"timed wait": pytest.approx(3.0, abs=1e-3)}
    assert row["lateness"]["timer_ms"] == 0 and row["cause"] == "guest"

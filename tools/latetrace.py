#!/usr/bin/env python3
"""Who made a tick late: the daemon's late ticks set against the kernel's scheduler trace.

A tick that starts late, or runs into the next deadline, was held up either inside this
machine (another task ran on the loop's CPU while the loop was runnable; the loop blocked on a
lock, the GIL above all, that another thread held) or below it (the CPU sat idle while the
loop was due, or its timer interrupt came late: on a virtual machine, the hypervisor not
running the vCPU). The daemon alone cannot tell these apart. The kernel's sched_switch and
sched_wakeup events can: `record` runs a command (a dry run by default) with them traced on
the monotonic clock the daemon's tick records use, and `attribute` splits every late tick's
delay into

- host: `timer_ms` (the loop's sleep ended by an interrupt later than its deadline),
  `idle_ms` (runnable while its CPU ran nothing), `oncpu_ms` (on its CPU: its own code, or
  the vCPU taken away while it ran: for the start lateness, which holds nothing but the last
  microseconds of the wait, that is the hypervisor);
- guest: `tasks` (other tasks that ran on its CPU while it was runnable) and `blocked_on`
  (threads whose release woke it after it blocked past the end of its wait: the lock holders;
  "timed wait" for a lock wait that an interrupt ended).

Needs Linux's tracefs and root (both in the dry run's VM; on a companion computer, root).
The trace is read from the text form of /sys/kernel/tracing/trace. A development tool for the
loop's timing (docs/timing.md), not part of the installed package:

    sudo .venv/bin/python tools/latetrace.py [--threshold-ms 1] [--json] [-- COMMAND ...]"""
from __future__ import annotations

import bisect
import json
import re
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

TRACEFS = "/sys/kernel/tracing"
EVENTS = ("sched/sched_switch", "sched/sched_wakeup")
# a sleep that began this long before the deadline is the loop's wait between ticks (it ends
# Service.SPIN_S = 50 us before the deadline); a block that began later is a lock taken after
# the wait ended
WAIT_MIN_S = 2e-4

_LINE = re.compile(r"^\s*(.+?)-(\d+)\s+\[(\d+)\]\s+(\S+)\s+(\d+\.\d+): (sched_switch|sched_wakeup): (.*)$")
_SWITCH = re.compile(r"prev_comm=(.*) prev_pid=(\d+) prev_prio=\d+ prev_state=(\S+) ==> "
                     r"next_comm=(.*) next_pid=(\d+) next_prio=\d+")
_WAKEUP = re.compile(r"comm=(.*) pid=(\d+) prio=\d+ target_cpu=(\d+)")


@dataclass(frozen=True)
class Switch:
    t: float
    cpu: int
    prev: str           # "comm-pid"
    prev_pid: int
    prev_state: str     # R (preempted, still runnable), S, D, ...
    next: str
    next_pid: int


@dataclass(frozen=True)
class Wakeup:
    t: float
    cpu: int            # where the waker ran
    waker: str          # "comm-pid" of the task running when it happened
    in_irq: bool        # raised in interrupt context (a timer), not by another task
    pid: int
    target_cpu: int


@dataclass
class Trace:
    switches: list = field(default_factory=list)
    wakeups: list = field(default_factory=list)
    lost_events: int = 0

    def per_cpu(self) -> dict:
        """cpu -> (times, task names) of what each switch put on it, in time order."""
        out: dict = {}
        for s in self.switches:
            ts, names = out.setdefault(s.cpu, ([], []))
            ts.append(s.t)
            names.append(s.next)
        return out


def parse(text: str) -> Trace:
    """The sched_switch and sched_wakeup lines of a tracefs text trace, in time order."""
    tr = Trace()
    for line in text.splitlines():
        if line.startswith("#"):
            m = re.search(r"entries-in-buffer/entries-written: (\d+)/(\d+)", line)
            if m:
                tr.lost_events = int(m.group(2)) - int(m.group(1))
            continue
        m = _LINE.match(line)
        if m is None:
            continue
        task, pid, cpu, flags, t, event, rest = m.groups()
        if event == "sched_switch":
            s = _SWITCH.match(rest)
            if s:
                tr.switches.append(Switch(float(t), int(cpu), f"{s.group(1)}-{s.group(2)}", int(s.group(2)),
                                          s.group(3), f"{s.group(4)}-{s.group(5)}", int(s.group(5))))
        else:
            w = _WAKEUP.match(rest)
            if w:
                # the flags' third character: h (hard irq), s (softirq), H (both) or '.'
                in_irq = len(flags) > 2 and flags[2] in "hsH"
                tr.wakeups.append(Wakeup(float(t), int(cpu), f"{task.strip()}-{pid}", in_irq,
                                         int(w.group(2)), int(w.group(3))))
    tr.switches.sort(key=lambda s: s.t)
    tr.wakeups.sort(key=lambda w: w.t)
    return tr


def _is_idle(name: str) -> bool:
    return name.endswith("-0")      # swapper/N-0: the CPU's idle task


def _ran_on(cpus: dict, cpu: int, a: float, b: float) -> dict:
    """Seconds each task ran on `cpu` within [a, b]."""
    if cpu not in cpus or b <= a:
        return {}
    ts, names = cpus[cpu]
    i = max(bisect.bisect_right(ts, a) - 1, 0)
    out: dict = {}
    while i < len(ts) and ts[i] < b:
        s = max(ts[i], a)
        e = min(ts[i + 1] if i + 1 < len(ts) else b, b)
        if e > s and ts[i] <= b:
            out[names[i]] = out.get(names[i], 0.0) + (e - s)
        i += 1
    return out


@dataclass
class Delay:
    """Where a span of a loop thread's time went (seconds)."""
    timer: float = 0.0
    idle: float = 0.0
    oncpu: float = 0.0
    tasks: dict = field(default_factory=dict)
    blocked_on: dict = field(default_factory=dict)
    unknown: float = 0.0        # before the trace's first event for this thread

    @property
    def host(self) -> float:
        return self.timer + self.idle + self.oncpu

    @property
    def guest(self) -> float:
        return sum(self.tasks.values()) + sum(self.blocked_on.values())

    def as_dict(self) -> dict:
        ms = lambda v: round(v * 1e3, 3)  # noqa: E731
        return {"host_ms": ms(self.host), "guest_ms": ms(self.guest), "timer_ms": ms(self.timer),
                "idle_ms": ms(self.idle), "oncpu_ms": ms(self.oncpu), "unknown_ms": ms(self.unknown),
                "tasks": {k: ms(v) for k, v in sorted(self.tasks.items(), key=lambda x: -x[1])},
                "blocked_on": {k: ms(v) for k, v in sorted(self.blocked_on.items(), key=lambda x: -x[1])}}


class ThreadTimeline:
    """One thread's states over the trace: running on a CPU, runnable (waiting for one), or
    blocked, each span with how it began."""

    def __init__(self, trace: Trace, tid: int):
        # at equal timestamps (microsecond resolution) a wakeup comes before the switch-in
        ev = [(s.t, 1, s) for s in trace.switches if s.prev_pid == tid or s.next_pid == tid]
        ev += [(w.t, 0, w) for w in trace.wakeups if w.pid == tid]
        ev.sort(key=lambda e: (e[0], e[1]))
        self.cpus = trace.per_cpu()
        # span k: from times[k] to times[k + 1], spans[k] = (state, cpu) with state "run" |
        # "ready" | "blocked", wakers[k] the Wakeup that began it, if one did
        self.times: list = []
        self.spans: list = []
        self.wakers: list = []
        for t, _, e in ev:
            if isinstance(e, Switch):
                if e.next_pid == tid:
                    self._add(t, "run", e.cpu, None)
                else:
                    self._add(t, "ready" if e.prev_state.startswith("R") else "blocked", e.cpu, None)
            else:
                if self.spans and self.spans[-1][0] == "run":
                    continue        # already running (a wakeup racing its own switch-in)
                self._add(t, "ready", e.target_cpu, e)

    def _add(self, t, state, cpu, waker):
        self.times.append(t)
        self.spans.append((state, cpu))
        self.wakers.append(waker)

    def delay(self, a: float, b: float, deadline: float) -> Delay:
        """Where [a, b] went; `deadline` tells the wait between ticks from a lock."""
        d = Delay()
        if not self.times or b <= a:
            return d
        i = bisect.bisect_right(self.times, a) - 1
        if i < 0:
            d.unknown += min(self.times[0], b) - a
            i = 0
        # the wakeup that will end each blocked span decides what the blocked time was
        while i < len(self.spans) and self.times[i] < b:
            t = self.times[i]
            state, cpu = self.spans[i]
            s = max(t, a)
            e = min(self.times[i + 1], b) if i + 1 < len(self.spans) else b
            if e > s:
                if state == "run":
                    d.oncpu += e - s
                elif state == "ready":
                    for name, v in _ran_on(self.cpus, cpu, s, e).items():
                        if _is_idle(name):
                            d.idle += v
                        else:
                            d.tasks[name] = d.tasks.get(name, 0.0) + v
                else:
                    w = self.wakers[i + 1] if i + 1 < len(self.wakers) else None
                    if t <= deadline - WAIT_MIN_S:
                        d.timer += e - s            # the wait between ticks ended late
                    else:
                        # blocked after its wait: a lock, named by the thread that released
                        # it; a timed wait ended by an interrupt (CPython's GIL wait times out
                        # every switch interval to ask the holder to let go) is still a lock
                        who = w.waker if w is not None and not w.in_irq else "timed wait"
                        d.blocked_on[who] = d.blocked_on.get(who, 0.0) + (e - s)
            i += 1
        return d


def late_ticks(ticks: list, period_s: float, threshold_s: float) -> list:
    """Ticks that started more than threshold_s late or were followed by a missed deadline,
    with how many deadlines were missed after each."""
    out = []
    for k, r in enumerate(ticks):
        tim = r.get("timing") or {}
        late = (tim.get("lateness_us") or 0.0) * 1e-6
        missed = 0
        if k + 1 < len(ticks):
            missed = max(round((ticks[k + 1]["deadline_ns"] - r["deadline_ns"]) * 1e-9 / period_s) - 1, 0)
        if late > threshold_s or missed:
            out.append((r, missed))
    return out


CAUSES = ("host", "guest", "on-cpu", "untraced")


def attribute(trace: Trace, ticks: list, tid: int, period_s: float, threshold_s: float = 1e-3) -> dict:
    """Every late tick's start lateness and compute split into causes: "host", "guest", or
    "on-cpu" when most of it was a compute far longer than the loop's usual (median) one on
    its CPU, uninterrupted: its own code took long, or the vCPU was taken away while it ran (the
    scheduler's trace cannot tell which); "untraced" when the trace does not cover it."""
    tl = ThreadTimeline(trace, tid)
    rows = []
    t_first = ticks[0]["t_ns"] * 1e-9 if ticks else 0.0
    computes = sorted((r.get("timing") or {}).get("compute_us") or 0.0 for r in ticks)
    usual = computes[len(computes) // 2] * 1e-6 if computes else 0.0
    for r, missed in late_ticks(ticks, period_s, threshold_s):
        tim = r.get("timing") or {}
        deadline, start = r["deadline_ns"] * 1e-9, r["t_ns"] * 1e-9
        compute = (tim.get("compute_us") or 0.0) * 1e-6
        late = tl.delay(deadline, start, deadline)
        work = tl.delay(start, start + compute, deadline)
        # what was spent off the CPU while computing is delay too; on it, what exceeds the
        # usual compute
        score = {"host": late.host + work.host - work.oncpu, "guest": late.guest + work.guest,
                 "on-cpu": max(0.0, work.oncpu - usual)}
        # a delay the trace does not cover (it began later, or lost events) is nobody's
        traced = score["host"] + score["guest"] >= 0.5 * max(start - deadline, 0.0)
        rows.append({"seq": r["seq"], "t_s": round(start - t_first, 3), "state": r["state"],
                     "lateness_ms": round((start - deadline) * 1e3, 3), "compute_ms": round(compute * 1e3, 3),
                     "missed": missed, "cause": max(score, key=score.__getitem__) if traced else "untraced",
                     "lateness": late.as_dict(), "compute": work.as_dict()})
    out = {"late_ticks": len(rows), "deadline_misses": sum(x["missed"] for x in rows),
           "usual_compute_ms": round(usual * 1e3, 3)}
    for c in CAUSES:
        key = c.replace("-", "")
        out[f"misses_{key}"] = sum(x["missed"] for x in rows if x["cause"] == c)
        out[f"late_{key}"] = sum(1 for x in rows if x["cause"] == c)
    out.update(lost_events=trace.lost_events, threshold_ms=threshold_s * 1e3, ticks=rows)
    return out


class Tracing:
    """The scheduler events traced on the monotonic clock while the block runs; the tracer's
    previous settings are put back afterwards."""

    def __init__(self, root: str = TRACEFS, buffer_kb: int = 32768):
        self.root, self.buffer_kb, self._saved = Path(root), buffer_kb, {}

    def _write(self, name: str, value: str) -> None:
        (self.root / name).write_text(value)

    def _read(self, name: str) -> str:
        return (self.root / name).read_text()

    def __enter__(self) -> "Tracing":
        self._mounted = False
        if not (self.root / "trace").exists():
            r = subprocess.run(["mount", "-t", "tracefs", "nodev", str(self.root)], capture_output=True, text=True)
            if r.returncode != 0:
                raise RuntimeError(f"no tracefs at {self.root} and cannot mount it ({r.stderr.strip()}): "
                                   "tracing needs root on Linux")
            self._mounted = True        # unmounted again on exit: the system as we found it
        if self._read("tracing_on").strip() == "1" and any(
                self._read(f"events/{e}/enable").strip() == "1" for e in EVENTS):
            self._unmount()
            # clearing the buffer would destroy another recording's trace
            raise RuntimeError("the kernel's scheduler tracer is already recording (another latetrace?)")
        clock = re.search(r"\[(\w+)\]", self._read("trace_clock"))
        self._saved = {"trace_clock": clock.group(1) if clock else "local",
                       "buffer_size_kb": self._read("buffer_size_kb").split()[0],
                       "tracing_on": self._read("tracing_on").strip()}
        self._saved.update({f"events/{e}/enable": self._read(f"events/{e}/enable").strip() for e in EVENTS})
        self._write("tracing_on", "0")
        self._write("trace_clock", "mono")      # time.monotonic's clock, as in the tick records
        self._write("buffer_size_kb", str(self.buffer_kb))
        self._write("trace", "")
        for e in EVENTS:
            self._write(f"events/{e}/enable", "1")
        self._write("tracing_on", "1")
        return self

    def text(self) -> str:
        return self._read("trace")

    def __exit__(self, *exc) -> None:
        self._write("tracing_on", "0")
        self.captured = self.text()
        for name, value in self._saved.items():
            try:
                self._write(name, value)
            except OSError:
                pass
        self._unmount()

    def _unmount(self) -> None:
        if getattr(self, "_mounted", False):
            subprocess.run(["umount", str(self.root)], capture_output=True)
            self._mounted = False


DEFAULT_COMMAND = [sys.executable, "-m", "relsvc.cli", "dry-run", "--duration", "60", "--json"]


def record(command: list, out_dir: Path, buffer_kb: int = 32768) -> tuple[Path, int, dict]:
    """Run `command` (it must print a JSON object with its log's path under "log" as its last
    line, as `relsvc dry-run --json` does) under the scheduler trace; the trace goes to
    out_dir. Returns the trace's path, the command's pid (its main thread runs the loop)
    and its JSON record."""
    out_dir.mkdir(parents=True, exist_ok=True)
    with Tracing(buffer_kb=buffer_kb) as tr:
        p = subprocess.Popen(command, stdout=subprocess.PIPE, text=True)
        out, _ = p.communicate()
    if p.returncode != 0:
        raise RuntimeError(f"{command[0]} exited {p.returncode}")
    lines = [x for x in out.splitlines() if x.strip()]
    result = json.loads(lines[-1]) if lines else {}
    path = out_dir / f"sched-{p.pid}.trace"
    path.write_text(tr.captured)
    return path, p.pid, result


def report(a: dict) -> str:
    lines = [f"{a['late_ticks']} ticks late by more than {a['threshold_ms']:g} ms or followed by a missed "
             f"deadline: {a['late_host']} held up below this machine (host), {a['late_guest']} inside it "
             f"(guest), {a['late_oncpu']} by a long compute on the CPU (own code or a stolen vCPU: on-cpu), "
             f"{a['late_untraced']} not in the trace; missed deadlines {a['deadline_misses']}: host "
             f"{a['misses_host']}, guest {a['misses_guest']}, on-cpu {a['misses_oncpu']}"]
    if a["lost_events"]:
        lines.append(f"warning: the trace buffer overflowed, {a['lost_events']} events lost: "
                     "use a larger --buffer-kb")
    for x in a["ticks"]:
        la, co = x["lateness"], x["compute"]
        guest = {**la["tasks"], **{f"lock {k}": v for k, v in la["blocked_on"].items()},
                 **{f"compute: {k}": v for k, v in co["tasks"].items()},
                 **{f"compute: lock {k}": v for k, v in co["blocked_on"].items()}}
        who = ", ".join(f"{k} {v:.2f}" for k, v in list(guest.items())[:4]) or "-"
        lines.append(f"  tick {x['seq']:6d} t={x['t_s']:8.3f} s {x['state']:9s} late {x['lateness_ms']:7.2f} ms "
                     f"compute {x['compute_ms']:6.2f} ms missed {x['missed']}: {x['cause']:6s} "
                     f"(late timer {la['timer_ms']:.2f}, idle cpu {la['idle_ms']:.2f}, on cpu {la['oncpu_ms']:.2f}; "
                     f"compute on cpu {co['oncpu_ms']:.2f}, off cpu {co['timer_ms'] + co['idle_ms']:.2f}; "
                     f"guest ms: {who})")
    return "\n".join(lines)


def main(argv=None, prog: str = "latetrace.py") -> int:
    import argparse
    from relsvc.analysis import load, period_s
    ap = argparse.ArgumentParser(prog=prog, description="Run a dry run (or COMMAND) under the kernel's "
                                 "scheduler trace and say, for every late tick, whether this machine or the "
                                 "one below it (the hypervisor) held it up. Needs root and tracefs.")
    ap.add_argument("--trace", help="attribute an existing trace (with --log and --tid) instead of recording")
    ap.add_argument("--log", help="the daemon's MCAP log (with --trace)")
    ap.add_argument("--tid", type=int, help="the loop thread's id (default: the command's pid)")
    ap.add_argument("--threshold-ms", type=float, default=1.0, help="report ticks later than this (default 1)")
    ap.add_argument("--out", default="logs", help="directory for the trace (default logs/)")
    ap.add_argument("--buffer-kb", type=int, default=32768, help="trace buffer per CPU (default 32768)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("command", nargs="*", help="what to run (after --; default: relsvc dry-run --duration 60 --json)")
    a = ap.parse_args(argv)
    if a.trace:
        if not (a.log and a.tid):
            ap.error("--trace needs --log and --tid")
        trace_path, tid, log, result = Path(a.trace), a.tid, a.log, {}
    else:
        trace_path, pid, result = record(a.command or DEFAULT_COMMAND, Path(a.out), a.buffer_kb)
        tid, log = a.tid or pid, result.get("log")
        if not log:
            print(f"{prog}: the command printed no log path", file=sys.stderr)
            return 2
    d = load(log)
    out = attribute(parse(trace_path.read_text()), d.ticks, tid, period_s(d.ticks), a.threshold_ms * 1e-3)
    out.update(trace=str(trace_path), log=str(log), tid=tid)
    if result:
        out["run"] = result         # the command's own record (a dry run's metrics)
    print(json.dumps(out) if a.json else report(out) + f"\ntrace {trace_path}, log {log}, loop thread {tid}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

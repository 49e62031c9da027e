"""Replay a relsvc log through the same `step` the daemon ran, and ask "what if".

Replay (`replay(path)`): the configuration stored in the log gives the StepParams
(relsvc.params.step_params, what the daemon runs), the state starts at `initial_state`, and
every tick is replayed in order, doing what the daemon did around step:
- a "reference" command event (detail: kind, params) swaps the reference at its time, as the
  daemon's `replace(params, reference=cfg.reference.build(kind, params))`;
- the controller state is replaced by `disengaged_state` when the tick says `reset`, and also
  at an engage: the daemon resets the state when it accepts an engage command, in the tick
  whose own `reset` is false (relsvc/service.py `_handle`). An engage shows in the log as a
  tick in the engaged state after one that was not, or as the reference clock `t_ref`
  restarting while engaged (a new engage while engaged); disengaged_state is idempotent, so
  a log whose engage tick also says reset is replayed the same;
- the logged inputs are decoded (relsvc.logs.encode: bit for bit) and stepped.
The outputs are compared with the logged ones: the wrench requested and applied, the
commands (MANUAL_CONTROL, RC override, motor PWMs, saturation flags), and the reference, the
errors in {C} and the estimate. A log written by this version replays with max_abs_diff 0.

What if (`what_if(path, cfg)`): the same inputs through another configuration (other gains,
another variant...), open loop: the vehicle's motion is the logged one, so this tells how the
commands would have differed at each tick, not how the vehicle would have moved.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import tomllib
from dataclasses import replace

import numpy as np

from relsvc import config as config_mod
from relsvc.core.step import disengaged_state, initial_state, step
from relsvc.logs.encode import decode_record
from relsvc.logs.tickrecord import tick_record, timing_record


COMPARED = ("tau_req", "tau_applied", "commands", "reference", "error_C", "estimate", "guard")
NOT_OUTPUTS = {"sent", "sent_ok"}       # what the daemon did with the commands, not step's output


def plain(x):
    """Numpy and tuples to JSON-shaped lists, as the recorder writes them."""
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, (list, tuple)):
        return [plain(v) for v in x]
    if isinstance(x, dict):
        return {k: plain(v) for k, v in x.items()}
    return x


def diff(logged, replayed) -> float:
    """Largest absolute difference between two JSON-shaped trees: 0 when identical, inf when
    their shapes differ. A null in the log stands for a non-finite value (the recorder writes
    NaN and infinities as null): it matches a non-finite replayed value."""
    if isinstance(replayed, float) and not math.isfinite(replayed):
        return 0.0 if logged is None or (isinstance(logged, float) and not math.isfinite(logged)) else math.inf
    if isinstance(logged, bool) or isinstance(replayed, bool):
        return 0.0 if logged == replayed else 1.0
    if isinstance(logged, (int, float)) and isinstance(replayed, (int, float)):
        return abs(float(logged) - float(replayed))
    if isinstance(logged, list) and isinstance(replayed, list):
        if len(logged) != len(replayed):
            return math.inf
        return max((diff(a, b) for a, b in zip(logged, replayed)), default=0.0)
    if isinstance(logged, dict) and isinstance(replayed, dict):
        keys = (set(logged) | set(replayed)) - NOT_OUTPUTS
        return max((diff(logged.get(k), replayed.get(k)) for k in keys), default=0.0)
    return 0.0 if logged == replayed else math.inf


class ReplayError(RuntimeError):
    pass


def log_config(stored: dict) -> dict:
    """The configuration a log was flown with, as a dict for config.from_dict. A log written
    before the stability guard existed has no controller.guard: its daemon ran none, so it
    replays with the guard off (the default, "scale", could act where that daemon did not)."""
    d = json.loads(json.dumps(stored))
    ctrl = d.setdefault("controller", {})
    if isinstance(ctrl, dict) and "guard" not in ctrl:
        ctrl["guard"] = "off"
    return d


def _reference_events(events: list) -> list:
    """Accepted reference commands, (t_ns, kind, params), in time order. A refused command's
    event has no kind in its detail."""
    out = []
    for e in events:
        d = e.get("detail") or {}
        if e.get("kind") == "command" and isinstance(d, dict) and isinstance(d.get("kind"), str):
            out.append((int(e["t_ns"]), d["kind"], d.get("params")))
    return sorted(out, key=lambda x: x[0])


def drive(ticks, events: list, cfg, on_tick) -> None:
    """Step every tick of `ticks` (an iterable, in log order) with the configuration `cfg`,
    doing what the daemon did around step (`events`: the log's, for its reference commands);
    on_tick(k, record, inputs, outputs) after each."""
    from relsvc.params import step_params
    params = step_params(cfg)
    state = initial_state(params)
    refs = _reference_events(events)
    ie = 0
    prev = None
    for k, r in enumerate(ticks):
        while ie < len(refs) and refs[ie][0] <= r["t_ns"]:
            _, kind, overrides = refs[ie]
            params = replace(params, reference=cfg.reference.build(kind, overrides or None))
            ie += 1
        try:
            inputs = decode_record(r["inputs"])
            engage = (prev is not None and r["state"] == "engaged"
                      and (prev[0] != "engaged" or inputs.t_ref < prev[1]))
            if r.get("reset") or engage:
                state = disengaged_state(params, state)
            if "error" in r:
                # the daemon's step raised in this tick: it must raise again, then the daemon
                # went on from a disengaged state
                try:
                    step(params, state, inputs)
                except Exception as e:
                    if f"{type(e).__name__}: {e}" != r["error"]:
                        raise ReplayError(f"tick {k}: the daemon failed with {r['error']!r}, the replay "
                                          f"with {type(e).__name__}: {e}") from e
                else:
                    raise ReplayError(f"tick {k}: the daemon failed with {r['error']!r}, the replay did not")
                state = disengaged_state(params, state)
                prev = (r["state"], inputs.t_ref)
                continue
            state, out = step(params, state, inputs)
        except ReplayError:
            raise
        except Exception as e:      # a record this version cannot step: say which, stop there
            raise ReplayError(f"tick {k} (seq {r.get('seq')}): cannot replay: {type(e).__name__}: {e}") from e
        on_tick(k, r, inputs, out)
        prev = (r["state"], inputs.t_ref)


def _replayed_record(r: dict, inputs, out) -> dict:
    """The record the daemon's builder makes of the replayed outputs (timing and what was
    sent are the daemon's, not step's: not compared)."""
    return tick_record(seq=r.get("seq"), t_ns=r["t_ns"], deadline_ns=r["deadline_ns"], state=r["state"],
                       reason=r.get("reason"), reset=r.get("reset"), inputs=inputs, out=out, sent=None,
                       sent_ok=False, timing=timing_record(0.0, 0.0, 0.0, None, None))


def replay(path, *, data=None) -> dict:
    """Replay a log with its own configuration; the JSON the tool prints with --json, plus
    per-field maxima and whether the log was torn. The log is read twice, streaming (its
    events, then its ticks BLOCK at a time): memory does not grow with its length. `data`
    (an analysis.LogData already loaded) is replayed instead of reading `path`."""
    from relsvc.analysis import read_side, tick_blocks
    from relsvc.logs.reader import TopicReader
    from relsvc.logs.topics import TICK_TOPIC
    rd = None
    if data is not None:
        config, events, ticks = data.config, data.events, data.ticks
    else:
        side = read_side(path, truth=False)
        rd = TopicReader((TICK_TOPIC,))
        config, events = side.config, side.events
        ticks = (r for block in tick_blocks(path, rd) for r in block)
    cfg = config_mod.from_dict(log_config(config))
    fields = {k: 0.0 for k in COMPARED}
    res = {"ticks": 0, "max_abs_diff": 0.0, "first_mismatch_tick": None}
    seq = {"last": None, "gaps": 0}

    def on_tick(k, r, inputs, out):
        rec = plain(_replayed_record(r, inputs, out))
        worst = 0.0
        for f in COMPARED:
            if f not in r and f not in rec:
                continue
            x = diff(r.get(f), rec.get(f))
            fields[f] = max(fields[f], x)
            worst = max(worst, x)
        res["ticks"] += 1
        res["max_abs_diff"] = max(res["max_abs_diff"], worst)
        if worst != 0.0 and res["first_mismatch_tick"] is None:
            res["first_mismatch_tick"] = k
            res["first_mismatch_seq"] = r.get("seq")

    def counted(ticks):
        for r in ticks:
            a, b = seq["last"], r.get("seq")
            if isinstance(a, int) and isinstance(b, int) and b != a + 1:
                seq["gaps"] += 1
            seq["last"] = b
            yield r

    drive(counted(ticks), events, cfg, on_tick)
    res["fields"] = fields
    complete, error = (data.complete, data.error) if rd is None else (rd.complete, rd.error)
    res["complete"] = complete
    if complete is False:
        res["read_error"] = error
    if seq["gaps"]:
        # a dropped tick record: its inputs are lost, so the replay diverges from there
        res["seq_gaps"] = seq["gaps"]
    return res


def what_if(path, cfg, *, data=None) -> dict:
    """The logged inputs through `cfg` (open loop): per-axis RMS and max differences of the
    wrench and the commands against the logged ones, over the engaged ticks (all ticks if the
    log has none). Streamed as replay is: the differences are summed as they come, for both
    sets of ticks, so memory does not grow with the log. `data`: an analysis.LogData instead
    of reading `path`."""
    from relsvc.analysis import read_side, tick_blocks
    from relsvc.logs.reader import TopicReader
    from relsvc.logs.topics import TICK_TOPIC
    rd = None
    if data is not None:
        events, ticks = data.events, data.ticks
    else:
        events = read_side(path, truth=False).events
        rd = TopicReader((TICK_TOPIC,))
        ticks = (r for block in tick_blocks(path, rd) for r in block)
    sums = {"engaged": _WhatIfSums(), "all": _WhatIfSums()}

    def on_tick(k, r, inputs, out):
        for which in (("all", "engaged") if r["state"] == "engaged" else ("all",)):
            sums[which].add(r, out)

    drive(ticks, events, cfg, on_tick)
    res = (sums["engaged"] if sums["engaged"].ticks else sums["all"]).result()
    res["complete"] = data.complete if rd is None else rd.complete
    if res["complete"] is False:
        res["read_error"] = data.error if rd is None else rd.error
    return res


class _WhatIfSums:
    """Logged (A) and replayed (B) rows per key, buffered and folded into running sums of
    (B - A)^2, A^2, B^2 (NaN-free counts) and max |B - A| every FOLD rows."""

    FOLD = 4096

    def __init__(self):
        self.ticks = 0
        self.rows = {k: ([], []) for k in ("tau_req", "tau_applied", "manual", "motor_pwm", "saturated")}
        self.acc: dict = {}
        self.sat = [0, 0, 0]                # rows, logged any, replayed any

    def add(self, r: dict, out) -> None:
        self.ticks += 1
        rows = self.rows
        rows["tau_req"][0].append(r.get("tau_req"))
        rows["tau_req"][1].append(out.tau_req)
        rows["tau_applied"][0].append(r.get("tau_applied"))
        rows["tau_applied"][1].append(out.tau_applied)
        c = r.get("commands")
        if c is not None and out.commands is not None:
            rows["manual"][0].append(c["manual"])
            rows["manual"][1].append(out.commands.manual)
            rows["motor_pwm"][0].append(c["motor_pwm"])
            rows["motor_pwm"][1].append(out.commands.motor_pwm)
            rows["saturated"][0].append(c["saturated"])
            rows["saturated"][1].append(out.commands.saturated)
        if len(rows["tau_req"][0]) >= self.FOLD:
            self._fold()

    def _fold(self) -> None:
        for key, (a, b) in self.rows.items():
            if not a:
                continue
            if key == "saturated":
                self.sat[0] += len(a)
                self.sat[1] += int(np.count_nonzero(np.any(np.array(a, bool), axis=1)))
                self.sat[2] += int(np.count_nonzero(np.any(np.array(b, bool), axis=1)))
            elif self.acc.get(key, {}).get("error") is None:
                A = np.array([[math.nan if v is None else v for v in row] for row in a], float)
                B = np.array(b, float)
                self._sum(key, A, B)
            a.clear()
            b.clear()

    def _sum(self, key: str, A: np.ndarray, B: np.ndarray) -> None:
        acc = self.acc.get(key)
        if acc is None:
            acc = self.acc[key] = {"shape": A.shape[1:], "error": None}
            m = A.shape[1] if A.ndim == 2 else 0
            for name in ("d2", "a2", "b2"):
                acc[name], acc["n_" + name] = np.zeros(m), np.zeros(m, np.int64)
            acc["max"] = np.full(m, np.nan)
        if A.shape != B.shape or A.ndim != 2 or A.shape[1:] != acc["shape"]:
            acc["error"] = f"shape {A.shape} in the log, {B.shape} replayed"
            return
        D = B - A
        for name, x in (("d2", D), ("a2", A), ("b2", B)):
            acc[name] = acc[name] + np.nansum(x ** 2, axis=0)
            acc["n_" + name] = acc["n_" + name] + np.count_nonzero(~np.isnan(x), axis=0)
        with np.errstate(invalid="ignore"):
            acc["max"] = np.fmax(acc["max"], np.nanmax(np.abs(D), axis=0) if np.any(~np.isnan(D)) else np.nan)

    def result(self) -> dict:
        from relsvc.analysis import AXES
        names = {"tau_req": AXES, "tau_applied": AXES, "manual": ("x", "y", "z", "r", "s", "t")}
        self._fold()
        res = {"ticks": self.ticks, "open_loop": True}
        for key, acc in self.acc.items():
            if acc["error"] is not None:
                res[key] = {"error": acc["error"]}
                continue
            labels = names.get(key, tuple(f"m{i + 1}" for i in range(len(acc["d2"]))))
            with np.errstate(invalid="ignore", divide="ignore"):
                rms = {n: np.sqrt(acc[n] / acc["n_" + n]) for n in ("d2", "a2", "b2")}
            res[key] = {lab: {"rms": float(rms["d2"][i]), "max": float(acc["max"][i]),
                              "logged_rms": float(rms["a2"][i]), "new_rms": float(rms["b2"][i])}
                        for i, lab in enumerate(labels)}
        if self.sat[0]:
            res["saturated_fraction"] = {"logged": self.sat[1] / self.sat[0], "new": self.sat[2] / self.sat[0]}
        return res


# -- configuration edits ------------------------------------------------------------------------

def apply_sets(cfg_dict: dict, sets: list[str]) -> dict:
    """`section.key=VALUE` edits (VALUE in TOML syntax: 12, [1, 2, 3], "text"; a bare word is
    a string) on a copy of a configuration dict."""
    d = json.loads(json.dumps(cfg_dict))
    for s in sets:
        key, sep, text = s.partition("=")
        if not sep or not key.strip():
            raise config_mod.ConfigError("--set", f"expected section.key=VALUE, got {s!r}")
        try:
            value = tomllib.loads(f"v = {text.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = text.strip()
        parts = key.strip().split(".")
        node = d
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise config_mod.ConfigError(key, "is not a table")
        node[parts[-1]] = value
    return d


# -- command line -------------------------------------------------------------------------------

def _fmt_whatif(res: dict) -> str:
    lines = [f"open loop over {res['ticks']} engaged ticks (the logged motion; differences new - logged):"]
    for key, unit in (("tau_req", "N | N m"), ("tau_applied", "N | N m"), ("manual", "MANUAL_CONTROL units"),
                      ("motor_pwm", "us")):
        v = res.get(key)
        if not v or "error" in v:
            continue
        lines.append(f"  {key} [{unit}]: " + "  ".join(f"{a} rms {x['rms']:.3g} max {x['max']:.3g}" for a, x in v.items()))
    if "saturated_fraction" in res:
        s = res["saturated_fraction"]
        lines.append(f"  saturated ticks: logged {100 * s['logged']:.1f} %, new {100 * s['new']:.1f} %")
    return "\n".join(lines)


def main(argv=None, prog: str = "replay") -> int:
    ap = argparse.ArgumentParser(prog=prog, description="Replay a relsvc MCAP log through core.step and compare "
                                 "with the logged outputs; with --set/--config, the commands another "
                                 "configuration would have sent (open loop).")
    ap.add_argument("log")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--config", help="TOML file: replay with this configuration instead of the log's")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="change one configuration key, e.g. controller.KD=[10,10,10,10,10,10] (repeatable)")
    a = ap.parse_args(argv)
    from relsvc.analysis import read_side
    from relsvc.logs import LogError
    try:
        if a.config or a.set:       # open loop: every engaged tick's outputs, summed as they come
            side = read_side(a.log, truth=False)
            base = config_mod.load(a.config).to_dict() if a.config else log_config(side.config)
            cfg = config_mod.from_dict(apply_sets(base, a.set))
            res = what_if(a.log, cfg)
            if not res["ticks"]:
                print(f"{prog}: {a.log}: no tick records to replay", file=sys.stderr)
                return 2
            complete, error = res["complete"], res.get("read_error")
        else:
            res = replay(a.log)
            if not res["ticks"]:
                print(f"{prog}: {a.log}: no tick records to replay", file=sys.stderr)
                return 2
            complete, error = res["complete"], res.get("read_error")
    except LogError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 2
    except config_mod.ConfigError as e:
        print(f"{prog}: configuration: {e}", file=sys.stderr)
        return 2
    except ReplayError as e:
        print(f"{prog}: {a.log}: {e}", file=sys.stderr)
        return 2
    if complete is False:
        print(f"{prog}: {a.log}: partial read, replayed up to the last complete chunk ({error})",
              file=sys.stderr)
    if a.json:
        print(json.dumps(res))
    elif "open_loop" in res:
        print(_fmt_whatif(res))
    else:
        ok = res["max_abs_diff"] == 0.0
        print(f"{a.log}: {res['ticks']} ticks replayed, max |difference| {res['max_abs_diff']:.3g}"
              + ("" if ok else f", first mismatch at tick {res['first_mismatch_tick']}")
              + "; per field: " + ", ".join(f"{k} {v:.3g}" for k, v in res["fields"].items()))
    return 0 if ("open_loop" in res or res["max_abs_diff"] == 0.0) else 1


if __name__ == "__main__":
    sys.exit(main())

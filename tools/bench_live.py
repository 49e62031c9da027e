#!/usr/bin/env python3
"""What the live view costs the loop: dry runs with it off and on (one Foxglove WebSocket
client subscribed to every channel), alternated in one invocation (off, on, on, off, ... so a
drift of the machine's load weighs on both alike), and the loop's figures of each: period
jitter p99, tick p99 (compute) and the daemon's CPU. Prints the medians of each case and
their ratio on / off. Asserts nothing: read it on a machine as quiet as you can find.

    tools/bench_live.py [--duration 30] [--pairs 2] [--json]
"""
from __future__ import annotations

import argparse
import json
import statistics
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from relsvc.dryrun import free_port  # noqa: E402

FIGURES = (("jitter_p99_ms", ("loop", "period_jitter_p99_ms")), ("tick_p99_us", ("loop", "tick_p99_us")),
           ("cpu_percent", ("daemon_cpu_percent",)))


class Client(threading.Thread):
    """A Foxglove WebSocket client subscribed to every advertised channel, counting messages."""

    def __init__(self, port: int):
        super().__init__(daemon=True)
        self.port, self.messages, self.error = port, 0, None

    def run(self) -> None:
        from websockets.exceptions import ConnectionClosed
        from websockets.sync.client import connect
        deadline = time.monotonic() + 60
        while True:
            try:
                ws = connect(f"ws://127.0.0.1:{self.port}", subprotocols=["foxglove.sdk.v1"], open_timeout=2)
                break
            except OSError as e:
                if time.monotonic() > deadline:
                    self.error = str(e)
                    return
                time.sleep(0.1)
        with ws:
            try:
                subscribed = set()
                while True:
                    m = ws.recv(timeout=120)
                    if isinstance(m, str):
                        d = json.loads(m)
                        if d.get("op") == "advertise":
                            new = [c["id"] for c in d["channels"] if c["id"] not in subscribed]
                            subscribed.update(new)
                            ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                                {"id": cid, "channelId": cid} for cid in new]}))
                    elif m[:1] == b"\x01":
                        struct.unpack_from("<IQ", m, 1)
                        self.messages += 1
            except (ConnectionClosed, TimeoutError):
                pass


def one_run(duration: float, live: bool) -> dict:
    cmd = [sys.executable, "-m", "relsvc.cli", "dry-run", "--json", "--duration", str(duration),
           "--log-dir", "/tmp/relsvc-bench-live"]
    client = None
    if live:
        port = free_port()
        cmd += ["--foxglove", f"127.0.0.1:{port}"]
        client = Client(port)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    if client is not None:
        client.start()
    out, err = proc.communicate()
    if proc.returncode != 0:
        raise RuntimeError(f"dry run failed: {err[-2000:]}")
    m = json.loads(out)
    res = {}
    for name, path in FIGURES:
        v = m
        for k in path:
            v = v[k]
        res[name] = v
    res["deadline_misses"] = m["loop"]["deadline_misses"]
    if client is not None:
        client.join(10)
        res["client_messages"] = client.messages
        res["live_dropped"] = (m.get("live_view") or {}).get("dropped")
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=30.0, help="engaged seconds per dry run")
    ap.add_argument("--pairs", type=int, default=2, help="off/on pairs (default 2: off on on off)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    order = []
    for i in range(a.pairs):
        order += [False, True] if i % 2 == 0 else [True, False]
    runs = {False: [], True: []}
    for live in order:
        r = one_run(a.duration, live)
        runs[live].append(r)
        if not a.json:
            print(f"  live {'on ' if live else 'off'}: " + ", ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}"
                                                            for k, v in r.items()), flush=True)
    med = {case: {name: statistics.median(r[name] for r in runs[case]) for name, _ in FIGURES} for case in runs}
    ratio = {name: med[True][name] / med[False][name] for name, _ in FIGURES}
    res = {"off": med[False], "on_one_client": med[True], "ratio_on_off": ratio, "runs": {"off": runs[False], "on": runs[True]},
           "duration_s": a.duration}
    if a.json:
        print(json.dumps(res))
    else:
        for name, _ in FIGURES:
            print(f"{name}: off {med[False][name]:.3f}, on (one client) {med[True][name]:.3f}, "
                  f"ratio {ratio[name]:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

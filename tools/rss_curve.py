#!/usr/bin/env python3
"""The resident memory of a command over its run: VmRSS of the process (the dry run's daemon
runs in the `relsvc dry-run` process itself; its simulated vehicle is a child, not counted),
sampled every --every-s seconds, printed as one JSON object when it ends.

    tools/rss_curve.py [--every-s 10] [--warm-s 60] [-- COMMAND ...]

Default command: `relsvc dry-run --duration 600 --no-realtime --json`. `growth_after_warm_mb`
is the last sample minus the first one at or after --warm-s (issue 19's figure: at most 2 MB
over 10 minutes after the first minute)."""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

DEFAULT = [sys.executable, "-m", "relsvc.cli", "dry-run", "--duration", "600", "--no-realtime", "--json"]


def vm_rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except (FileNotFoundError, ProcessLookupError):
        return None
    return None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--every-s", type=float, default=10.0)
    ap.add_argument("--warm-s", type=float, default=60.0)
    ap.add_argument("command", nargs="*")
    a = ap.parse_args(argv)
    p = subprocess.Popen(a.command or DEFAULT, stdout=subprocess.PIPE, text=True)
    t0, samples = time.monotonic(), []
    while p.poll() is None:
        rss = vm_rss_mb(p.pid)
        if rss is not None:
            samples.append((round(time.monotonic() - t0, 1), round(rss, 2)))
        time.sleep(a.every_s)
    out = p.stdout.read().strip().splitlines()
    warm = [r for t, r in samples if t >= a.warm_s]
    res = {"returncode": p.returncode, "samples_s_mb": samples,
           "growth_after_warm_mb": round(warm[-1] - warm[0], 2) if len(warm) >= 2 else None,
           "command_output": out[-1] if out else None}
    print(json.dumps(res))
    return 0 if p.returncode == 0 else 1


if __name__ == "__main__":
    sys.exit(main())

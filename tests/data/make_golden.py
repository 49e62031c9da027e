#!/usr/bin/env python3
"""Regenerate tests/data/golden.mcap: a real closed-loop run (tools/logrun.py: the simulator's
sensors and ArduSub chain, the daemon's StepParams, record builder and log format), 2 s at
100 Hz with the daemon's behaviour around the controller: ready (reset every tick, nothing
sent), a reference command at 0.3 s (petal with a 4.5 m amplitude), engage at 0.6 s.

tests/logs/test_replay.py replays it bit for bit. Changing the controller's numerics on purpose
(core/, params.py, the estimator or the allocation) changes what the replay computes from the
same inputs; then regenerate with `.venv/bin/python tests/data/make_golden.py` and say so in
the commit."""
from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from relsvc.config import Config  # noqa: E402
from tools.logrun import recorded_run  # noqa: E402

GOLDEN = Path(__file__).resolve().parent / "golden.mcap"
DURATION_S, ENGAGE_AT_S = 2.0, 0.6
REFERENCE_CHANGE = (0.3, "petal", {"amplitude_m": 4.5})


def main() -> int:
    tmp = GOLDEN.with_suffix(".new")
    tmp.unlink(missing_ok=True)
    recorded_run(Config(), tmp, duration_s=DURATION_S, engage_at_s=ENGAGE_AT_S,
                 reference_change=REFERENCE_CHANGE, chunk_size=1 << 15,
                 metadata={"purpose": "golden log for tests/logs/test_replay.py"})
    tmp.replace(GOLDEN)
    print(f"{GOLDEN}: {GOLDEN.stat().st_size} bytes")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

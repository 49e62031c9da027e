#!/usr/bin/env python3
"""Replay a relsvc MCAP log through core.step (also `relsvc replay`): `--json` prints
{"ticks": N, "max_abs_diff": x, "first_mismatch_tick": null | k, ...}; with `--set KEY=VALUE`
or `--config FILE`, how the commands would have differed (open loop)."""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from relsvc.replay import main  # noqa: E402

if __name__ == "__main__":
    raise SystemExit(main(prog="replay.py"))

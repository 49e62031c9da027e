#!/usr/bin/env python3
"""Mission metrics of relsvc MCAP logs (also `relsvc analyze`): the paper's Table 1 record,
saturation per axis, failsafe episodes, loop jitter and missed deadlines, latency, object-pose
age, estimator innovation. `--json`: one JSON object per log; `--plots DIR`: Figures 4-9."""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from relsvc.analyze_cli import main  # noqa: E402

if __name__ == "__main__":
    raise SystemExit(main(prog="analyze.py"))

#!/usr/bin/env python3
"""Who made the daemon's ticks late (also `relsvc latetrace`): a dry run, or any command that
prints the daemon's JSON record, under the kernel's scheduler trace; every late tick and
missed deadline is split into time lost below this machine (the hypervisor: late timers, an
idle CPU that did not run the loop) and inside it (other tasks on the loop's CPU, locks such
as the GIL held by other threads), with their names. Needs root and tracefs."""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from relsvc.schedtrace import main  # noqa: E402

if __name__ == "__main__":
    raise SystemExit(main(prog="latetrace.py"))

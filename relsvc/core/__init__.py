"""The control law: pure (no clock, no I/O, no globals), called alike by the daemon, the offline
runner and the log replay.

The per-tick modules (COMPILED) are compiled to C with mypyc when the package is built
(setup.py); their .py files stay the reference. RELSVC_PURE=1 in the environment runs the
Python source instead (to step through it, or after an edit without a rebuild), and a compiled
module whose source changed after the build is refused, so that an edit is never silently
ignored.
"""
from __future__ import annotations

import glob
import hashlib
import importlib.abc
import importlib.util
import json
import os
import sys

COMPILED = ("so3", "relative", "tdc", "trajectory", "allocation", "estimator_params", "sample_checks",
            "vehicle_filter", "wave_model", "estimator")

_HERE = os.path.dirname(os.path.abspath(__file__))


def pure() -> bool:
    """True when the Python source runs even where a compiled module exists."""
    return os.environ.get("RELSVC_PURE", "0") not in ("", "0")


class _SourceFirst(importlib.abc.MetaPathFinder):
    """Imports PACKAGE.X from X.py, ahead of a compiled X.*.so beside it."""

    def __init__(self, package: str, here: str):
        self.package, self.here = package, here

    def find_spec(self, name, path=None, target=None):
        pkg, _, mod = name.rpartition(".")
        source = os.path.join(self.here, mod + ".py")
        if pkg != self.package or not os.path.exists(source):
            return None
        return importlib.util.spec_from_file_location(name, source)


GROUP = "relsvc_core__mypyc"     # mypyc's shared library: the compiled code of all of them


def _refuse_stale(here: str) -> None:
    exts = glob.glob(os.path.join(here, "*.so")) + glob.glob(os.path.join(here, "*.pyd"))
    if not exts:
        return
    try:        # the build's record of the sources it compiled (setup.py BuildCore)
        with open(os.path.join(here, "_compiled.json")) as f:
            built = json.load(f)
    except (OSError, ValueError):
        built = {}
    rel = os.path.relpath(here, os.path.dirname(os.path.dirname(_HERE)))
    for ext in exts:
        mod = os.path.basename(ext).split(".", 1)[0]
        source = os.path.join(here, mod + ".py")
        if not os.path.exists(source):
            continue
        with open(source, "rb") as f:
            digest = hashlib.sha256(f.read()).hexdigest()
        if built.get(mod) != digest:
            raise ImportError(
                f"{rel}/{mod}.py has changed since it was compiled ({os.path.basename(ext)}): "
                f"rebuild (pip install -e . , or python setup.py build_ext --inplace) or run the "
                f"source with RELSVC_PURE=1")


def guard_compiled(package: str, here: str) -> None:
    """For a package with mypyc-compiled modules in directory `here` (relsvc.core, sim): its
    source under RELSVC_PURE=1, else refuse a compiled module whose source changed."""
    if pure():
        sys.meta_path.insert(0, _SourceFirst(package, here))
    else:
        _refuse_stale(here)


guard_compiled(__name__, _HERE)

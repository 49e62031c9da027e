"""Build: the per-tick core and the simulator's per-sub-step modules compiled to C with mypyc,
the rest of the package as it is.

The modules below are what the 100 Hz loop runs every tick (the law, the estimator, the
allocation: relsvc.core.COMPILED) and what the offline runner runs every plant sub-step (the
rigid body, pilot input, mixing and thrusters: sim.COMPILED; campaigns multiply it). mypyc compiles their own source, type annotations included, into one C extension
per module; the .py files stay the reference and are what runs with RELSVC_PURE=1. Why: on a
2-core companion computer CPython's per-tick cost was the daemon's largest (docs/timing.md, Speed).
The results are the same to the last bit (tests/core/test_compiled.py).

    pip install -e .                  compiled core (needs a C compiler: gcc or clang)
    RELSVC_PURE=1 pip install -e .    interpreted core, nothing compiled
"""
import ast
import hashlib
import json
import os

from setuptools import setup
from setuptools.command.build_ext import build_ext


GROUP = "relsvc_core"       # the shared library relsvc_core__mypyc (relsvc.core.GROUP)
# package directory -> mypyc group (one shared library each)
PACKAGES = {"relsvc/core": GROUP, "sim": "relsvc_sim"}


def compiled_modules(package: str = "relsvc/core") -> tuple:
    """The package's COMPILED, read from its source (importing the package would refuse the
    stale compiled modules that this build is about to replace)."""
    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), package, "__init__.py")
    for node in ast.parse(open(path).read()).body:
        if isinstance(node, ast.Assign) and any(getattr(t, "id", "") == "COMPILED" for t in node.targets):
            return ast.literal_eval(node.value)
    raise RuntimeError(f"{package}/__init__.py defines no COMPILED")


class BuildCore(build_ext):
    """build_ext, then the SHA-256 of each compiled module's source in relsvc/core/_compiled.json,
    beside the modules: relsvc.core refuses a compiled module whose source has changed since."""

    def run(self):
        super().run()
        if not self.extensions:
            return
        root = os.path.dirname(os.path.abspath(__file__))
        for package in PACKAGES:
            digests = {m: hashlib.sha256(open(os.path.join(root, package, m + ".py"), "rb").read()).hexdigest()
                       for m in compiled_modules(package)}
            d = (os.path.join(root, package) if self.inplace or getattr(self, "editable_mode", False) else
                 os.path.join(self.build_lib, package))
            os.makedirs(d, exist_ok=True)
            with open(os.path.join(d, "_compiled.json"), "w") as f:
                json.dump(digests, f, indent=1, sort_keys=True)


def ext_modules():
    if os.environ.get("RELSVC_PURE", "0") not in ("", "0"):
        return []
    from mypyc.build import mypycify
    return [ext for package, group in PACKAGES.items()
            for ext in mypycify([f"{package}/{m}.py" for m in compiled_modules(package)], opt_level="3",
                                debug_level="0", group_name=group)]


setup(ext_modules=ext_modules(), cmdclass={"build_ext": BuildCore})

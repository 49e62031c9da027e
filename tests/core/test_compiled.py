"""The compiled core (setup.py, mypyc) against its own Python source.

The golden-log replay (tests/logs/test_replay.py) already holds the compiled law to a log the interpreted
one wrote; here: the build really compiled what relsvc.core.COMPILED names, the source still
type-checks (mypyc compiles from the annotations, and miscompiles code whose type errors are
ignored), a closed-loop run gives the same numbers to the last digit in both forms, and an
edit after the build is refused rather than silently ignored.
"""
import importlib
import json
import subprocess
import sys
from pathlib import Path

import pytest

import relsvc.core
from relsvc.core import COMPILED
from tests.build import built_modules, child_env, skip_unless_built

ROOT = Path(__file__).resolve().parents[2]
CORE = ROOT / "relsvc" / "core"
BUILT = built_modules(CORE)
needs_build = skip_unless_built(BUILT)


@needs_build
def test_the_build_compiled_exactly_the_listed_modules():
    assert BUILT == sorted(COMPILED)
    if not relsvc.core.pure():
        for name in COMPILED:
            mod = importlib.import_module(f"relsvc.core.{name}")
            assert mod.__file__.endswith(".so"), mod.__file__


def test_the_compiled_modules_type_check():
    pytest.importorskip("mypy")
    files = [str(CORE / f"{m}.py") for m in COMPILED]
    r = subprocess.run([sys.executable, "-m", "mypy", "--follow-imports=silent", "--no-incremental", *files],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr


def _table1(pure: bool) -> dict:
    cmd = [sys.executable, "tools/table1.py", "--chain", "full", "--duration", "6", "--json"]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=child_env(pure), timeout=300)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    out.pop("realtime_factor")          # wall clock: the one figure that should differ
    return out


@needs_build
def test_compiled_and_source_give_the_same_closed_loop_to_the_last_digit():
    compiled, source = _table1(False), _table1(True)
    assert compiled["controllers"]["proposed"]["rmse"]["x_mm"] > 0
    assert json.dumps(compiled) == json.dumps(source)      # every float to its last bit


def _which(env: dict) -> str:
    code = "import relsvc.core.so3 as m; print(m.__file__)"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, env=env)
    return r.stdout.strip() + r.stderr


@needs_build
def test_pure_runs_the_source_and_a_stale_build_is_refused(tmp_path):
    assert _which(child_env(True)).endswith("so3.py")
    # a copy of the package whose so3.py was edited after the build
    copy = tmp_path / "pkg"
    (copy / "relsvc").mkdir(parents=True)
    (copy / "relsvc" / "__init__.py").write_text("")
    core = copy / "relsvc" / "core"
    core.mkdir()
    for f in CORE.iterdir():
        if f.suffix in (".py", ".so") or f.name == "_compiled.json":
            (core / f.name).write_bytes(f.read_bytes())
    for lib in ROOT.glob(relsvc.core.GROUP + "*"):
        (copy / lib.name).write_bytes(lib.read_bytes())
    env = child_env(False)
    env["PYTHONPATH"] = str(copy)
    r = subprocess.run([sys.executable, "-c", "import relsvc.core.so3 as m; print(m.__file__)"],
                       capture_output=True, text=True, cwd=copy, env=env)
    assert r.returncode == 0 and r.stdout.strip().endswith(".so"), r.stderr      # as built: taken
    (core / "so3.py").write_text((core / "so3.py").read_text() + "\n# an edit\n")
    r = subprocess.run([sys.executable, "-c", "import relsvc.core.so3"], capture_output=True, text=True,
                       cwd=copy, env=env)
    assert r.returncode != 0 and "so3.py has changed since it was compiled" in r.stderr, r.stderr
    env["RELSVC_PURE"] = "1"
    r = subprocess.run([sys.executable, "-c", "import relsvc.core.so3 as m; print(m.__file__)"],
                       capture_output=True, text=True, cwd=copy, env=env)
    assert r.returncode == 0 and r.stdout.strip().endswith("so3.py"), r.stderr

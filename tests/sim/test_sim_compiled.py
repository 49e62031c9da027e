"""The simulator's compiled modules (sim.COMPILED, setup.py) against their own Python source: the
build compiled what sim.COMPILED names, the source type-checks (mypyc compiles from the
annotations), campaign missions give the same numbers to the last bit both ways, and an edit
after the build is refused (relsvc.core.guard_compiled, shared with the core)."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

import sim
from sim import COMPILED
from tests.build import built_modules, child_env, skip_unless_built

ROOT = Path(__file__).resolve().parents[2]
SIM = ROOT / "sim"
BUILT = built_modules(SIM)
needs_build = skip_unless_built(BUILT)


@needs_build
def test_the_build_compiled_exactly_the_listed_modules():
    assert BUILT == sorted(COMPILED)


def test_the_compiled_modules_type_check():
    pytest.importorskip("mypy")
    files = [str(SIM / f"{m}.py") for m in COMPILED]
    r = subprocess.run([sys.executable, "-m", "mypy", "--follow-imports=silent", "--no-incremental", *files],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr


# two campaign missions of the family (its first draws: other thrust curves, lags, authorities)
# and the nominal one, on the full chain: every compiled module runs
_MISSIONS = """
import json, sys
from relsvc import campaign
from sim.plant import load_family
import sim.vehicle
fam = load_family("config/plants/bluerov2_like.toml")
out = {"vehicle": sim.vehicle.__file__}
for m in campaign.missions(fam, 3, 2, chain="full", duration_s=4.0, controllers=("proposed", "compared"), tune=False):
    out[str(m.index)] = campaign.run_mission(m)["result"]
print(json.dumps(out))
"""


def _missions(pure: bool) -> dict:
    r = subprocess.run([sys.executable, "-c", _MISSIONS], capture_output=True, text=True, cwd=ROOT,
                       env=child_env(pure), timeout=600)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


@needs_build
def test_compiled_and_source_fly_the_same_missions_to_the_last_bit():
    compiled, source = _missions(False), _missions(True)
    assert compiled.pop("vehicle").endswith(".so") and source.pop("vehicle").endswith("vehicle.py")
    assert compiled["0"]["controllers"]["proposed"]["rmse"]["x_mm"] > 0
    assert json.dumps(compiled) == json.dumps(source)      # every float to its last bit


@needs_build
def test_a_stale_build_is_refused(tmp_path):
    # a copy of the package tree whose vehicle.py was edited after the build
    copy = tmp_path / "pkg"
    for d in ("relsvc", "relsvc/core", "sim"):
        (copy / d).mkdir(parents=True)
    (copy / "relsvc" / "__init__.py").write_text("")
    for src, dst in ((ROOT / "relsvc" / "core", copy / "relsvc" / "core"), (SIM, copy / "sim")):
        for f in src.iterdir():
            if f.suffix in (".py", ".so") or f.name == "_compiled.json":
                (dst / f.name).write_bytes(f.read_bytes())
    for lib in ROOT.glob("relsvc_*__mypyc*"):
        (copy / lib.name).write_bytes(lib.read_bytes())
    env = child_env(False)
    env["PYTHONPATH"] = str(copy)
    code = "import sim.vehicle as m; print(m.__file__)"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=copy, env=env)
    assert r.returncode == 0 and r.stdout.strip().endswith(".so"), r.stderr      # as built: taken
    (copy / "sim" / "vehicle.py").write_text((copy / "sim" / "vehicle.py").read_text() + "\n# an edit\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=copy, env=env)
    assert r.returncode != 0 and "sim/vehicle.py has changed since it was compiled" in r.stderr, r.stderr
    env["RELSVC_PURE"] = "1"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=copy, env=env)
    assert r.returncode == 0 and r.stdout.strip().endswith("vehicle.py"), r.stderr
    assert sim.COMPILED == COMPILED

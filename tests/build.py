"""What the compiled-build tests share: which modules of a package directory were compiled,
and a child environment that runs the build or the source (RELSVC_PURE)."""
import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def built_modules(package_dir: Path) -> list:
    return sorted(p.name.split(".", 1)[0] for p in package_dir.glob("*.so"))


def skip_unless_built(built: list):
    return pytest.mark.skipif(not built, reason="interpreted install (RELSVC_PURE=1): nothing compiled")


def child_env(pure: bool) -> dict:
    env = dict(os.environ)
    env.pop("RELSVC_PURE", None)
    if pure:
        env["RELSVC_PURE"] = "1"
    return env

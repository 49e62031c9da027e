"""The pure core imports no I/O, clock or simulator; sim never imports relsvc.io."""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CORE_FORBIDDEN = {"pymavlink", "zenoh", "mcap", "sim", "socket", "threading", "time", "logging",
                  "asyncio", "os", "subprocess", "random", "datetime", "select", "signal"}


def imported_modules(path: Path):
    tree = ast.parse(path.read_text(), str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.module


def test_core_is_pure():
    files = sorted((ROOT / "relsvc" / "core").glob("*.py"))
    assert len(files) >= 6
    for f in files:
        if f.name == "__init__.py":
            # the package's import machinery (compiled modules or their source), not the law
            assert set(imported_modules(f)) <= {"__future__", "glob", "hashlib", "importlib.abc",
                                                "importlib.util", "json", "os", "sys"}
            continue
        for mod in imported_modules(f):
            top = mod.split(".")[0]
            assert top not in CORE_FORBIDDEN, f"{f.name} imports {mod}"
            assert not mod.startswith("relsvc.io"), f"{f.name} imports {mod}"
            assert top in {"numpy", "math", "dataclasses", "typing", "__future__", "relsvc",
                           "functools", "collections", "enum", "bisect", "itertools",
                           "struct", "operator"}, f"{f.name} imports {mod}: not numpy or the standard library"


def test_sim_does_not_import_the_daemon_io():
    for f in sorted((ROOT / "sim").glob("*.py")):
        for mod in imported_modules(f):
            assert not mod.startswith("relsvc.io"), f"{f.name} imports {mod}"


def test_the_safety_decisions_are_pure():
    """relsvc/safety.py decides from values alone: no clock, no I/O, nothing of the daemon."""
    mods = set(imported_modules(ROOT / "relsvc" / "safety.py"))
    assert mods <= {"__future__", "dataclasses"}, mods


def _relsvc_imports() -> dict:
    """Module name -> the relsvc modules it imports anywhere in its text (lazy imports too)."""
    files = {".".join(f.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__"): f
             for f in (ROOT / "relsvc").rglob("*.py")}
    graph = {}
    for name, f in files.items():
        deps = set()
        for node in ast.walk(ast.parse(f.read_text(), str(f))):
            if isinstance(node, ast.Import):
                deps |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                deps |= {node.module} | {f"{node.module}.{a.name}" for a in node.names}
        graph[name] = {d for d in deps if d in files and d != name}
    return graph


def test_relsvc_has_no_import_cycle():
    """Each module can be read knowing only what it imports (analysis and plots were a cycle)."""
    graph = _relsvc_imports()
    assert "relsvc.plots" in graph["relsvc.analyze_cli"]        # the walk sees imports at all
    done, path = set(), []

    def visit(m):
        assert m not in path, "import cycle: " + " -> ".join(path[path.index(m):] + [m])
        if m in done:
            return
        path.append(m)
        for d in sorted(graph[m]):
            visit(d)
        path.pop()
        done.add(m)
    for m in sorted(graph):
        visit(m)


def test_the_log_package_knows_none_of_its_users():
    """relsvc.logs is the log format: the recorder, analysis, replay and tools use it, not it them."""
    graph = _relsvc_imports()
    logs = [m for m in graph if m == "relsvc.logs" or m.startswith("relsvc.logs.")]
    assert len(logs) >= 6
    allowed = ("relsvc.logs", "relsvc.core", "relsvc.logclock", "relsvc.osthread")
    for m in logs:
        for d in graph[m]:
            assert d.startswith(allowed), f"{m} imports {d}"

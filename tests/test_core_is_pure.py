"""House habit 1: nothing under onboard/core imports I/O, clocks, threads or foreign protocol stacks."""

import ast
from pathlib import Path

FORBIDDEN = {"asyncio", "socket", "serial", "pymavlink", "mavsdk", "mcap", "time", "threading",
             "subprocess", "os", "io", "pathlib", "shutil", "select", "selectors", "datetime",
             "urllib", "http", "tqdm", "multiprocessing", "concurrent", "signal"}

CORE = Path(__file__).resolve().parents[1] / "onboard" / "core"


def imported_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


def test_core_modules_import_no_io():
    files = sorted(CORE.glob("*.py"))
    assert len(files) >= 8, "the core should hold geometry, sync, tracker, background, ..."
    offenders = {f.name: sorted(imported_modules(f) & FORBIDDEN) for f in files}
    offenders = {k: v for k, v in offenders.items() if v}
    assert offenders == {}


def test_core_calls_no_builtin_open():
    for f in CORE.glob("*.py"):
        tree = ast.parse(f.read_text(encoding="utf-8"))
        calls = [n for n in ast.walk(tree) if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)
                 and n.func.id in {"open", "print", "input"}]
        assert not calls, f"{f.name} calls {[c.func.id for c in calls]}"


def test_the_checker_catches_an_offender(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("import time\nfrom socket import socket\n")
    assert imported_modules(bad) & FORBIDDEN == {"time", "socket"}

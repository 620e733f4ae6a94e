"""calib/ stays pure: no I/O layers (drivers, service, serial, zenoh, rerun) and no clock."""

from __future__ import annotations

import ast
import pathlib

CALIB = pathlib.Path(__file__).resolve().parents[1] / "calib"
FORBIDDEN_MODULES = {"drivers", "service", "serial", "zenoh", "rerun", "time", "datetime", "scipy"}
FORBIDDEN_CALLS = {"now", "utcnow", "today", "time", "monotonic", "perf_counter"}


def test_calib_imports_and_clock():
    files = sorted(CALIB.glob("*.py"))
    assert len(files) >= 8
    problems = []
    for path in files:
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
            else:
                names = []
            for n in names:
                if n.split(".")[0] in FORBIDDEN_MODULES:
                    problems.append(f"{path.name}:{node.lineno} imports {n}")
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr in FORBIDDEN_CALLS:
                problems.append(f"{path.name}:{node.lineno} calls .{node.func.attr}()")
    assert problems == []

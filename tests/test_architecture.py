"""The wall: ahrs/ and calib/ know no I/O (drivers, service, serial, zenoh, rerun) and read
no clock; drivers/ know no filter; the output sinks (Zenoh, Rerun, the replay CSV) and the
output pipeline know the filter only through its types. Checked statically (AST) and at run
time (sys.modules)."""

from __future__ import annotations

import ast
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
IO_MODULES = {"drivers", "service", "serial", "zenoh", "rerun", "socket", "scipy"}
CLOCK_CALLS = {"now", "utcnow", "today", "time", "monotonic", "perf_counter", "time_ns", "monotonic_ns"}
# The output pipeline and every sink: they format an OutputRecord, they do not reach into
# the filter. From ahrs/ they may read the types (AhrsOutput, CalStatus...) and the
# quaternion helpers, nothing else.
SINK_MODULES = ("service/output.py", "service/payloads.py", "service/zenoh_io.py", "service/rerun_sink.py",
                "service/csv_sink.py")
SINK_ALLOWED_AHRS = {"ahrs.types", "ahrs.quat"}


def _imports_and_calls(path: pathlib.Path):
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield node.lineno, "import", a.name
        elif isinstance(node, ast.ImportFrom):
            yield node.lineno, "import", node.module or ""
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
            yield node.lineno, "call", node.func.attr


def _problems(package: str, forbidden: set[str], calls: set[str]) -> list[str]:
    out = []
    files = sorted((ROOT / package).rglob("*.py"))  # subpackages too (ahrs/aiding)
    assert files, f"no files in {package}/"
    for path in files:
        rel = path.relative_to(ROOT)
        for line, kind, name in _imports_and_calls(path):
            if kind == "import" and name.split(".")[0] in forbidden:
                out.append(f"{rel}:{line} imports {name}")
            if kind == "import" and name.split(".")[0] == "time":
                out.append(f"{rel}:{line} imports time (a clock)")
            if kind == "call" and name in calls:
                out.append(f"{rel}:{line} calls .{name}()")
    return out


def test_estimation_core_and_calib_have_no_io_and_no_clock():
    assert _problems("ahrs", IO_MODULES, CLOCK_CALLS) == []
    assert _problems("calib", IO_MODULES, CLOCK_CALLS) == []


def test_drivers_know_no_filter_or_service():
    out = []
    files = sorted((ROOT / "drivers").rglob("*.py"))  # subpackages too (drivers/sim)
    assert ROOT / "drivers" / "sim" / "simulator.py" in files
    for path in files:
        for line, kind, name in _imports_and_calls(path):
            if kind == "import" and (name.startswith("ahrs.filter") or name.startswith("ahrs.calibrator")
                                     or name.split(".")[0] == "service"):
                out.append(f"{path.relative_to(ROOT)}:{line} imports {name}")
    assert out == []


def test_the_estimation_core_does_not_hold_or_import_the_simulator():
    # the simulator is a source of samples (drivers/sim/), not part of the estimation core
    assert not (ROOT / "ahrs" / "sim.py").exists() and not (ROOT / "ahrs" / "sim").exists()
    back = [f"{p.relative_to(ROOT)}:{line} imports {name}" for p in sorted((ROOT / "ahrs").rglob("*.py"))
            for line, kind, name in _imports_and_calls(p)
            if kind == "import" and (name.startswith("drivers.sim") or name.startswith("ahrs.sim"))]
    assert back == []
    code = (
        "import sys, importlib, pkgutil, ahrs, ahrs.aiding;"
        "[importlib.import_module(m.name) for p in (ahrs, ahrs.aiding) for m in pkgutil.iter_modules(p.__path__, p.__name__ + '.')];"
        "print(','.join(m for m in sys.modules if m.startswith('drivers') or m == 'ahrs.sim'))"
    )
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert res.stdout.strip() == ""


def test_the_wall_covers_the_aiding_sources():
    files = {p.name for p in (ROOT / "ahrs" / "aiding").glob("*.py")}
    assert {"record.py", "mag_control.py", "mag_fuse.py", "accel_control.py", "accel_fuse.py", "rest.py"} <= files
    assert _problems("ahrs/aiding", IO_MODULES, CLOCK_CALLS) == []
    # the sources know the settings, the state index and the models, not the filter
    back = [f"{p.name}:{line}" for p in (ROOT / "ahrs" / "aiding").glob("*.py")
            for line, kind, name in _imports_and_calls(p) if kind == "import" and name == "ahrs.filter"]
    assert back == []


def test_importing_the_core_loads_no_io_module():
    code = (
        "import sys, ahrs.filter, ahrs.calibrator, calib.fit, calib.persistence, calib.temperature, calib.linear;"
        "bad=[m for m in ('serial','zenoh','rerun','drivers','service') if m in sys.modules];"
        "print(','.join(bad))"
    )
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert res.stdout.strip() == ""


def _ahrs_imports(source: str, filename: str = "<source>"):
    """(line, module) of every import from the ahrs package, ``from ahrs import x`` as ``ahrs.x``."""
    for node in ast.walk(ast.parse(source, filename=filename)):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == "ahrs":
                    yield node.lineno, a.name
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").split(".")[0] == "ahrs":
            if node.module == "ahrs":
                for a in node.names:
                    yield node.lineno, f"ahrs.{a.name}"
            else:
                yield node.lineno, node.module


def test_sinks_do_not_import_the_filter_internals():
    out = []
    for rel in SINK_MODULES:
        path = ROOT / rel
        assert path.exists(), rel
        for line, name in _ahrs_imports(path.read_text(), rel):
            if name not in SINK_ALLOWED_AHRS:
                out.append(f"{rel}:{line} imports {name}")
    assert out == []
    # the check sees both import forms
    assert list(_ahrs_imports("from ahrs.filter import AhrsFilter\nfrom ahrs import aiding\nimport ahrs.models\n")) \
        == [(1, "ahrs.filter"), (2, "ahrs.aiding"), (3, "ahrs.models")]


def test_importing_the_sinks_loads_no_filter_module():
    mods = ",".join(m[:-3].replace("/", ".") for m in SINK_MODULES)
    code = (
        f"import sys, {mods};"
        "bad=[m for m in sys.modules if m in ('ahrs.filter','ahrs.calibrator','ahrs.calhealth','ahrs.models',"
        "'ahrs.index') or (m.startswith('ahrs.aiding.') and m != 'ahrs.aiding.record')];"
        "print(','.join(sorted(bad)))"
    )
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert res.stdout.strip() == ""

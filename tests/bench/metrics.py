"""Error metrics shared by the accuracy benchmarks (BROAD's definitions).

Error quaternion in the world frame ``e = q_est * q_true^-1`` (both body -> world):
total ``2 acos|e_w|``, heading ``2 atan(|e_z / e_w|)``, inclination
``2 acos sqrt(e_w^2 + e_z^2)``. Reference: Laidig et al., "BROAD - A Benchmark for Robust
Inertial Orientation Estimation", Data 6(7):72, 2021.
"""

from __future__ import annotations

import datetime
import os
import platform
import shlex
import sys

import numpy as np

from ahrs.quat import quat_conj_array, quat_mul_array


def errors_deg(q_est: np.ndarray, q_true: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(total, heading, inclination) errors in degrees, per sample."""
    e = quat_mul_array(q_est, quat_conj_array(q_true))
    w = np.abs(e[:, 0])
    z = np.abs(e[:, 3])
    total = 2 * np.degrees(np.arccos(np.clip(w, 0.0, 1.0)))
    heading = 2 * np.degrees(np.arctan2(z, w))
    incl = 2 * np.degrees(np.arccos(np.clip(np.sqrt(e[:, 0] ** 2 + e[:, 3] ** 2), 0.0, 1.0)))
    return total, heading, incl


def rmse(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x * x))) if x.size else float("nan")


def percentile(xs: list[float], p: float) -> float:
    """The ``p``-th percentile of ``xs`` as the nearest sample (no interpolation)."""
    xs = sorted(xs)
    return xs[min(len(xs) - 1, max(0, int(round(p / 100.0 * (len(xs) - 1)))))]


def cpu_model() -> str:
    """The CPU's model name (from /proc/cpuinfo where there is one)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def machine_line() -> str:
    return f"{platform.node()} / {cpu_model()} / {os.cpu_count()} cores / Python {platform.python_version()}"


#: The virtual environment with the PyPI package ``AHRS`` (import name ``ahrs``, like ours)
#: whose Madgwick MARG update the speed benchmarks compare against; bench_cpu.py creates it.
MADGWICK_VENV = os.path.join(os.path.expanduser("~"), ".cache", "ahrs-bench", "madgwick-venv")


def kernel_line() -> str:
    """Which covariance kernel the filter runs on (:mod:`ahrs.kernel`): the compiled one,
    or the numpy reference and why."""
    from ahrs import kernel

    if kernel.KERNEL == "c":
        return "c (ahrs/_kernel.c)"
    if os.environ.get("AHRS_KERNEL", "").strip().lower() == "python":
        return "python (the numpy reference, AHRS_KERNEL=python)"
    return "python (the numpy reference: the extension is not built)"


def header(title: str) -> str:
    return (
        f"# {title}\n"
        f"command: {shlex.join([os.path.basename(sys.executable)] + sys.argv)}\n"
        f"date: {datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='seconds')}\n"
        f"machine: {machine_line()}\n"
        f"kernel: {kernel_line()}\n"
    )


def parse_overrides(items: list[str], defaults) -> dict:
    """``FIELD=VALUE`` strings (``--set``) to overrides of a settings dataclass, each typed
    like the field's default (numeric and boolean fields only)."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not hasattr(defaults, key):
            raise SystemExit(f"--set {item!r}: expected FIELD=VALUE with a field of {type(defaults).__name__}")
        current = getattr(defaults, key)
        if isinstance(current, bool):
            out[key] = value.strip().lower() in ("1", "true", "yes")
        elif isinstance(current, (int, float)):
            out[key] = type(current)(value)
        else:
            raise SystemExit(f"--set {key}: only numeric and boolean fields can be set")
    return out


def cachegrind_instructions(argv: list[str], env: dict[str, str] | None = None) -> int:
    """Instructions executed by ``python ARGV...`` (this interpreter) under valgrind's
    cachegrind. One BLAS thread and a fixed hash seed, so that the count repeats to about
    0.1 % (it varied by about 8 % without); ``env`` adds to the environment. Raises
    RuntimeError with valgrind's output when the run fails."""
    import re
    import subprocess
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        r = subprocess.run(["valgrind", "--tool=cachegrind", "--cache-sim=no", f"--cachegrind-out-file={tmp}/cg.out",
                            sys.executable, *argv], capture_output=True, text=True,
                           env=dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONHASHSEED="0", **(env or {})))
    m = re.search(r"I\s+refs:\s+([\d,]+)", r.stderr)
    if r.returncode != 0 or m is None:
        raise RuntimeError(f"cachegrind run failed ({' '.join(argv)}):\n{r.stderr[-2000:]}")
    return int(m.group(1).replace(",", ""))

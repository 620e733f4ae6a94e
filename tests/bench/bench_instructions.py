"""Instructions per filter step, counted by valgrind's cachegrind (repeatable whatever the
machine's load, unlike the wall-clock figure of ``bench_speed.py``).

Steps the default ``AhrsFilter`` over the first N samples of the simulator's ``mixed``
scenario at 200 Hz (seed 1; ``--rate 800`` for a VN-100's binary rate, where most samples
have no measurement update), once with N = 0 (the imports and the data) and once with N,
and prints (I(N) - I(0)) / N for each source tree given (default: this one). Give an older
checkout (``git worktree add /tmp/base COMMIT``) as a second tree to compare.
``--mode advance`` counts ``AhrsFilter.advance`` (no output built) instead of ``step``
(a tree without ``advance`` is counted with ``step`` and says so).

Run:  python tests/bench/bench_instructions.py [--samples 8000] [--rate 200] [--mode step|advance] [TREE ...]
Needs valgrind on PATH; skips (exit 0, says so) without it.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from metrics import cachegrind_instructions, header  # noqa: E402

_ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))

# Run inside valgrind with the tree first on sys.path. The samples come from this tree's
# simulator (the data file), so every tree steps the same samples.
_STEPPER = """
import sys
sys.path.insert(0, sys.argv[1])
import numpy as np
d = np.load(sys.argv[2])
from ahrs.filter import AhrsFilter
f = AhrsFilter()
call = getattr(f, sys.argv[4], f.step)
t, g, a, m = d["t"], d["g"], d["a"], d["m"]
for i in range(int(sys.argv[3])):
    call(float(t[i]), g[i], a[i], None if m[i][0] != m[i][0] else m[i])
"""


def _instructions(tree: str, data: str, stepper: str, n: int, mode: str) -> int:
    return cachegrind_instructions([stepper, tree, data, str(n), mode])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=8000)
    ap.add_argument("--rate", type=float, default=200.0, help="IMU sample rate, Hz")
    ap.add_argument("--mode", choices=("step", "advance"), default="step")
    ap.add_argument("trees", nargs="*", default=[_ROOT])
    args = ap.parse_args(argv)
    if shutil.which("valgrind") is None:
        print("valgrind not found: skipped")
        return 0
    sys.path.insert(0, _ROOT)
    import numpy as np

    from drivers.sim import SimSettings, simulate

    ch = simulate(SimSettings(scenario="mixed", seed=1, rate_hz=args.rate), args.samples / args.rate + 1.0)
    print(header(f"Instructions per filter step (cachegrind, mixed scenario, {args.rate:g} Hz, {args.samples} samples)"))
    print("| tree | commit | call | instructions/sample |")
    print("|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        data = os.path.join(tmp, "samples.npz")
        np.savez(data, t=ch.t_s, g=ch.gyro_rad_s, a=ch.accel_m_s2, m=ch.mag_uT)
        stepper = os.path.join(tmp, "step.py")
        with open(stepper, "w") as fh:
            fh.write(_STEPPER)
        for tree in args.trees:
            tree = os.path.abspath(tree)
            commit = subprocess.run(["git", "-C", tree, "rev-parse", "--short", "HEAD"], capture_output=True,
                                    text=True).stdout.strip() or "?"
            dirty = subprocess.run(["git", "-C", tree, "status", "--porcelain", "--untracked-files=no"],
                                   capture_output=True, text=True).stdout.strip()
            has_advance = "def advance(" in open(os.path.join(tree, "ahrs", "filter.py")).read()
            mode = args.mode if has_advance else "step"
            base = _instructions(tree, data, stepper, 0, mode)
            full = _instructions(tree, data, stepper, args.samples, mode)
            label = commit + (" + changes" if dirty else "")
            call = f"{mode}()" + ("" if mode == args.mode else " (no advance in this tree)")
            print(f"| {tree} | {label} | {call} | {(full - base) / args.samples:,.0f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

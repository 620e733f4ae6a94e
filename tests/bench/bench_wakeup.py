"""What a wake-up costs: the same filter steps, and the same Madgwick updates, run back to
back and run in bursts with a sleep between them, as a daemon runs them.

``ahrsd`` handles a device's samples in bursts (a fake VN-100 at 800 Hz writes 4 samples
every 5 ms; ``sim://`` releases 4 every 20 ms at 200 Hz) and sleeps in between. On this
VM the first instructions after a sleep run several times slower than in a hot loop
(cold caches, the virtual CPU descheduled while idle), so a step in the daemon costs more
CPU than the same step in ``bench_speed.py``. This benchmark measures that directly: CPU
time (``time.thread_time``) of the steps only, the sleeps excluded, for each pattern; and
the pure-Python Madgwick MARG update of ``bench_cpu.py`` (PyPI ``AHRS``, its own venv,
``--madgwick-venv``) under the same patterns, so that the ratio of the two is read under
equal conditions.

Run:  python tests/bench/bench_wakeup.py [--patterns 4:0,4:5,4:20,1:5] [--madgwick-venv DIR]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..")))

import numpy as np  # noqa: E402
from metrics import MADGWICK_VENV, header  # noqa: E402

from ahrs.filter import AhrsFilter  # noqa: E402
from drivers.sim import SimSettings, Simulator  # noqa: E402

_WARM = 2000  # samples run first (initialisation, the first calibration), not timed

_MADGWICK = textwrap.dedent("""
    import json, sys, time
    import numpy as np
    from ahrs.filters import Madgwick
    d = np.load(sys.argv[1])
    patterns = json.loads(sys.argv[2])
    rows = [(d["gyr"][i], d["acc"][i], d["mag"][i]) for i in range(len(d["gyr"]))]
    out = {}
    for burst, sleep_s in patterns:
        f = Madgwick(frequency=float(sys.argv[3]))
        q = np.array([1.0, 0.0, 0.0, 0.0])
        for g, a, m in rows[:500]:
            q = f.updateMARG(q, gyr=g, acc=a, mag=m)
        cpu, n = 0.0, 0
        for i in range(500, len(rows), burst):
            if sleep_s:
                time.sleep(sleep_s)
            t0 = time.thread_time()
            for g, a, m in rows[i:i + burst]:
                q = f.updateMARG(q, gyr=g, acc=a, mag=m)
            cpu += time.thread_time() - t0
            n += len(rows[i:i + burst])
        out[f"{burst}:{sleep_s}"] = cpu / n * 1e6
    print(json.dumps(out))
""")


def _ours(ch, burst: int, sleep_s: float) -> float:
    rows = [(float(ch.t_s[i]), ch.gyro_rad_s[i], ch.accel_m_s2[i],
             None if math.isnan(ch.mag_uT[i][0]) else ch.mag_uT[i]) for i in range(len(ch.t_s))]
    f = AhrsFilter()
    for r in rows[:_WARM]:
        f.step(*r)
    cpu, n = 0.0, 0
    for i in range(_WARM, len(rows), burst):
        if sleep_s:
            time.sleep(sleep_s)
        t0 = time.thread_time()
        for r in rows[i:i + burst]:
            f.step(*r)
        cpu += time.thread_time() - t0
        n += len(rows[i:i + burst])
    return cpu / n * 1e6


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--patterns", default="4:0,4:5,4:20,1:5",
                    help="BURST:SLEEP_MS, comma-separated (0 ms: back to back)")
    ap.add_argument("--rate", type=float, default=800.0, help="sample rate of the simulated data, Hz")
    ap.add_argument("--samples", type=int, default=6000, help="timed samples per pattern")
    ap.add_argument("--madgwick-venv", type=Path, default=Path(MADGWICK_VENV))
    args = ap.parse_args(argv)
    patterns = []
    for p in args.patterns.split(","):
        b, _, s = p.partition(":")
        patterns.append((int(b), float(s) / 1000.0))
    print(header(f"What a wake-up costs: CPU per filter step and per Madgwick update, back to back and in bursts "
                 f"({args.rate:g} Hz tumble data)"))
    ch = Simulator(SimSettings(scenario="tumble", seed=1, rate_hz=args.rate)).generate(_WARM + args.samples)
    ours = {p: _ours(ch, *p) for p in patterns}
    mw = None
    py = args.madgwick_venv / "bin" / "python"
    if py.exists():
        ok = ~np.isnan(ch.mag_uT).any(axis=1)
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "s.npz"
            np.savez(path, gyr=ch.gyro_rad_s[ok], acc=ch.accel_m_s2[ok], mag=ch.mag_uT[ok])
            script = Path(tmp) / "mw.py"
            script.write_text(_MADGWICK)
            r = subprocess.run([str(py), "-I", str(script), str(path), json.dumps(patterns), str(args.rate)],
                               cwd=tmp, capture_output=True, text=True)
            if r.returncode == 0:
                mw = json.loads(r.stdout.strip().splitlines()[-1])
            else:
                print(f"Madgwick: SKIPPED ({r.stderr.strip()[-300:]})")
    else:
        print(f"Madgwick: SKIPPED (no venv at {args.madgwick_venv}; bench_cpu.py creates it)")
    print()
    print("| pattern | our filter step, us CPU | Madgwick update, us CPU | ours / Madgwick |")
    print("|---|---|---|---|")
    for (b, s) in patterns:
        label = f"{b} back to back" if s == 0 else f"bursts of {b}, {s * 1e3:g} ms sleep"
        m = None if mw is None else mw.get(f"{b}:{s}")
        ratio = "-" if m is None else f"{ours[(b, s)] / m:.2f}x"
        print(f"| {label} | {ours[(b, s)]:.1f} | {'-' if m is None else f'{m:.1f}'} | {ratio} |")
    print("\nCPU time of the steps only (time.thread_time), the sleeps excluded; the filter with its defaults "
          "(online calibration), the kernel named above.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

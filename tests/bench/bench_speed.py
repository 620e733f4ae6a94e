"""Speed of the full 9-axis filter step with online calibration (one core).

Feeds pre-generated simulator samples (mixed scenario, 200 Hz) to AhrsFilter.step and
prints microseconds per sample for runs of growing length, to show the cost does not grow
with run length. Target: <= 100 us/sample (>= 10,000 samples/s).

Run:  python tests/bench/bench_speed.py [--minutes 1,5,20]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..")))

from metrics import header  # noqa: E402

from ahrs.filter import AhrsFilter  # noqa: E402
from drivers.sim import SimSettings, simulate  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", default="1,5,20")
    args = ap.parse_args(argv)
    print(header("Filter step speed (9-axis, online calibration, mixed scenario, 200 Hz)"))
    print("| run length | samples | us/sample (whole run) | us/sample (last 10 %) | samples/s |")
    print("|---|---|---|---|---|")
    for minutes in (float(m) for m in args.minutes.split(",")):
        ch = simulate(SimSettings(scenario="mixed", seed=1), minutes * 60.0)
        rows = [(float(ch.t_s[i]), ch.gyro_rad_s[i], ch.accel_m_s2[i],
                 None if math.isnan(ch.mag_uT[i][0]) else ch.mag_uT[i]) for i in range(len(ch.t_s))]
        f = AhrsFilter()
        n = len(rows)
        tail = n - n // 10
        t0 = time.perf_counter()
        t_tail = None
        for i, r in enumerate(rows):
            if i == tail:
                t_tail = time.perf_counter()
            f.step(*r)
        t1 = time.perf_counter()
        us = (t1 - t0) / n * 1e6
        us_tail = (t1 - t_tail) / (n - tail) * 1e6
        print(f"| {minutes:g} min | {n} | {us:.1f} | {us_tail:.1f} | {1e6 / us:.0f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

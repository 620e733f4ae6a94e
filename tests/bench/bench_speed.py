"""Speed of the full 9-axis filter step with online calibration (one core).

Feeds pre-generated simulator samples (mixed scenario, 200 Hz by default; ``--rate 800``
is a VN-100's binary rate, where most samples have no measurement update) to
AhrsFilter.step and prints microseconds per sample for runs of growing length, to show the
cost does not grow with run length. ``--mode advance`` times AhrsFilter.advance alone
(the filter without building an output per sample, as a sink that publishes only some
samples calls it); ``--mode both`` prints the two. Target: <= 100 us/sample
(>= 10,000 samples/s) at 200 Hz.

Run:  python tests/bench/bench_speed.py [--minutes 1,5,20] [--rate 200] [--mode step|advance|both]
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
    ap.add_argument("--rate", type=float, default=200.0, help="IMU sample rate, Hz")
    ap.add_argument("--mode", choices=("step", "advance", "both"), default="step")
    args = ap.parse_args(argv)
    modes = ("step", "advance") if args.mode == "both" else (args.mode,)
    print(header(f"Filter step speed (9-axis, online calibration, mixed scenario, {args.rate:g} Hz)"))
    print("| run length | samples | call | us/sample (whole run) | us/sample (last 10 %) | samples/s |")
    print("|---|---|---|---|---|---|")
    for minutes in (float(m) for m in args.minutes.split(",")):
        ch = simulate(SimSettings(scenario="mixed", seed=1, rate_hz=args.rate), minutes * 60.0)
        rows = [(float(ch.t_s[i]), ch.gyro_rad_s[i], ch.accel_m_s2[i],
                 None if math.isnan(ch.mag_uT[i][0]) else ch.mag_uT[i]) for i in range(len(ch.t_s))]
        n = len(rows)
        tail = n - n // 10
        for mode in modes:
            f = AhrsFilter()
            call = f.step if mode == "step" else f.advance
            t0 = time.perf_counter()
            t_tail = None
            for i, r in enumerate(rows):
                if i == tail:
                    t_tail = time.perf_counter()
                call(*r)
            t1 = time.perf_counter()
            us = (t1 - t0) / n * 1e6
            us_tail = (t1 - t_tail) / (n - tail) * 1e6
            print(f"| {minutes:g} min | {n} | {mode}() | {us:.1f} | {us_tail:.1f} | {1e6 / us:.0f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

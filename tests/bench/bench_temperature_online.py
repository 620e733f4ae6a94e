"""Online hard-iron temperature slope: a 5 -> 45 C ramp while the body mostly yaws.

    python tests/bench/bench_temperature_online.py [--duration 800] [--seeds 1,2,3] [--scenario drive]

Simulator (``drivers.sim``): the ``drive`` scenario (a vehicle: mostly yaw, pitch and roll
within +-5 deg) by default, temperature rising linearly from 5 to 45 C over the run, a
hard iron that moves ``--tempco`` uT/C (default 0.3, -0.2, 0.4), nothing loaded (an
uncalibrated start, default FilterSettings, as ``ahrs-replay`` runs it). Each sample is
given to the filter with its temperature, exactly as the daemon does.

Printed per seed, counted from the first accepted calibration (status >= 1, often a
sphere fit during the dance) and from the first GOOD one (status >= 2) to the end: the
worst and the 95th-percentile |b - b_true(T)| (uT), the hard iron's error at the end,
the learned slope against the true one, and the heading RMSE against VQF fed the true
calibration (VQF* = VQF 2.x with every sample compensated by the truth at its temperature).
Targets (issue 11): |b - b_true(T)| within 1 uT for every sample after the first accepted
calibration; heading within 1.2 x VQF*.
The same run with the temperature withheld from the filter (``--no-temp``) is the baseline.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from metrics import errors_deg, header, rmse  # noqa: E402

from ahrs.filter import AhrsFilter  # noqa: E402
from ahrs.types import FilterSettings  # noqa: E402
from drivers.sim import SimSettings, simulate  # noqa: E402


def run(ch, with_temp: bool):
    f = AhrsFilter(FilterSettings())
    n = len(ch.t_s)
    q = np.full((n, 4), np.nan)
    b = np.full((n, 3), np.nan)
    status = np.zeros(n, int)
    slope = None
    g, a, m, t, T = ch.gyro_rad_s, ch.accel_m_s2, ch.mag_uT, ch.t_s, ch.temp_C
    for i in range(n):
        mi = m[i]
        kw = {"temp_C": float(T[i])} if with_temp else {}
        out = f.step(float(t[i]), g[i], a[i], None if math.isnan(mi[0]) else mi, **kw)
        if out is not None:
            q[i] = out.quat
            b[i] = out.calibration.b_uT
            status[i] = int(out.calibration.status)
    est = f.calibration_estimate()
    slope = getattr(est, "hard_iron_tempco_uT_per_C", None)
    return q, b, status, slope


def run_vqf(ch):
    from bench_sim_accuracy import run_vqf as _vqf

    return _vqf(ch)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=800.0)
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--scenario", default="tumble_then_drive")
    ap.add_argument("--tempco", default="0.3,-0.2,0.4", help="true hard-iron slope, uT/C, x,y,z")
    ap.add_argument("--no-temp", action="store_true", help="withhold the temperature from the filter (baseline)")
    args = ap.parse_args(argv)
    tempco = tuple(float(v) for v in args.tempco.split(","))
    print(header("Online hard-iron temperature slope: 5 -> 45 C ramp, mostly yaw, uncalibrated start"))
    print(f"scenario {args.scenario}, {args.duration:g} s at 100 Hz, ramp {40.0 / args.duration:.4f} C/s, "
          f"true slope {tempco} uT/C, temperature {'withheld' if args.no_temp else 'given'} to the filter\n")
    print("| seed | first accepted / GOOD (s) | max / p95 abs(b - b_true(T)) after accepted (uT) "
          "| max abs(b - b_true(T)) after GOOD (uT) | at end (uT) | learned slope (uT/C) "
          "| heading RMSE ours / VQF* after accepted (deg) | ratio | after GOOD (deg) | ratio |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    worst, worst_good, ratios, ratios_good = [], [], [], []
    for seed in (int(s) for s in args.seeds.split(",")):
        sim = SimSettings(scenario=args.scenario, seed=seed, rate_hz=100.0, temp_start_C=5.0,
                          temp_ramp_C_per_s=40.0 / args.duration, hard_iron_tempco_uT_per_C=tempco)
        ch = simulate(sim, args.duration)
        q, b, status, slope = run(ch, not args.no_temp)
        acc, good = np.flatnonzero(status >= 1), np.flatnonzero(status >= 2)
        if acc.size == 0 or good.size == 0:
            print(f"| {seed} | {'never' if acc.size == 0 else ch.t_s[acc[0]]} | - | - | - | - | - | - | - | - |")
            continue
        i0, i1 = int(acc[0]), int(good[0])
        err = np.linalg.norm(b - ch.hard_iron_true_uT, axis=1)
        vq = run_vqf(ch)
        _, h_ours, _ = errors_deg(q, ch.quat_true)
        _, h_vqf, _ = errors_deg(vq, ch.quat_true)
        r0, v0 = rmse(h_ours[i0:]), rmse(h_vqf[i0:])
        r1, v1 = rmse(h_ours[i1:]), rmse(h_vqf[i1:])
        worst.append(float(np.max(err[i0:])))
        worst_good.append(float(np.max(err[i1:])))
        ratios.append(r0 / v0)
        ratios_good.append(r1 / v1)
        sl = "-" if slope is None else ", ".join(f"{v:+.3f}" for v in slope)
        print(f"| {seed} | {ch.t_s[i0]:.1f} / {ch.t_s[i1]:.1f} | {np.max(err[i0:]):.2f} / {np.percentile(err[i0:], 95):.2f} "
              f"| {np.max(err[i1:]):.2f} | {err[-1]:.2f} | {sl} | {r0:.3f} / {v0:.3f} | {r0 / v0:.2f} "
              f"| {r1:.3f} / {v1:.3f} | {r1 / v1:.2f} |")
    if worst:
        print(f"\nworst abs(b - b_true(T)): {max(worst):.2f} uT after the first accepted calibration, "
              f"{max(worst_good):.2f} uT after the first GOOD one (target 1.0 after the first accepted); "
              f"worst heading ratio {max(ratios):.2f} after accepted, {max(ratios_good):.2f} after GOOD (target 1.2)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Simulation accuracy benchmark: online calibration and heading against known truth.

For each scenario: run :class:`ahrs.filter.AhrsFilter` from an uncalibrated start on the
raw simulated data; after ``--learn`` seconds compare hard iron (uT, norm of the error)
and soft iron (relative Frobenius error of C) with the truth; then compare the heading
RMSE over the rest of the run with VQF 2.x (9D, defaults) fed *perfectly calibrated*
magnetometer data (the truth applied), the target being within 1.2x of VQF.

``--realism`` runs the same scenarios with :meth:`drivers.sim.SimSettings.with_realism`
applied (scale/misalignment errors, bias instability, a 10 ms late magnetometer at half
the rate, quantisation, a room field varying with position, light vibration; ``--taps``
adds taps; ``--realism-only`` keeps only the named fields of it).  ``--scenarios`` takes
any of :data:`drivers.sim.SCENARIOS`, e.g. the newer ``fast_tumble,clip_magnet,carried_past_magnet``. ``--hard-iron X,Y,Z`` and
``--soft-iron-identity`` set the simulated sensor's iron (``0,0,0`` with the identity: a
factory-calibrated sensor, whose readings the filter should keep as they come).

Run:  python tests/bench/bench_sim_accuracy.py [--duration 300] [--learn 60] [--seeds 1,2,3]
      [--scenarios mixed,tumble,...] [--realism [--taps] [--realism-only FIELDS]] [--hard-iron X,Y,Z]
      [--soft-iron-identity]
"""

from __future__ import annotations

import argparse
from dataclasses import replace
import math
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..")))

from metrics import errors_deg, header, parse_overrides, rmse  # noqa: E402

from ahrs.filter import AhrsFilter  # noqa: E402
from ahrs.quat import quat_mul_array, rotmat_to_quat  # noqa: E402
from drivers.sim import SCENARIOS, SimSettings, simulate  # noqa: E402
from ahrs.types import FilterSettings  # noqa: E402

# VQF's 9D world frame is ENU (checked: a NWU guess gives a 90 deg heading error)
_Q_ENU_TO_NED = rotmat_to_quat(np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]))


def run_ours(ch, settings: FilterSettings, learn_idx: int):
    f = AhrsFilter(settings)
    n = len(ch.t_s)
    q = np.full((n, 4), np.nan)
    cal_at_learn = None
    mag_dist = np.zeros(n, bool)
    sig_d = np.full(n, np.nan)  # published 1-sigma heading uncertainty, deg
    status = np.zeros(n, int)  # published cal_status
    t0 = time.perf_counter()
    g, a, m, t = ch.gyro_rad_s, ch.accel_m_s2, ch.mag_uT, ch.t_s
    for i in range(n):
        mi = m[i]
        out = f.step(float(t[i]), g[i], a[i], None if math.isnan(mi[0]) else mi)
        if out is not None:
            q[i] = out.quat
            mag_dist[i] = out.mag_disturbed
            sig_d[i] = out.attitude_sigma_deg[2]
            status[i] = int(out.calibration.status)
        if i == learn_idx:
            cal_at_learn = f.calibration_estimate()
    el = time.perf_counter() - t0
    return q, cal_at_learn, f.calibration_estimate(), el / n * 1e6, mag_dist, f, sig_d, status


def run_vqf(ch):
    from vqf import VQF

    # apply the (possibly time-varying) true calibration per sample
    C = ch.soft_iron_C_true
    mag = (ch.mag_uT - ch.hard_iron_true_uT) @ C.T
    mag = np.where(np.isnan(mag), 0.0, mag)  # VQF: zeros mean "no mag sample"
    v = VQF(float(ch.t_s[1] - ch.t_s[0]))
    out = v.updateBatch(np.ascontiguousarray(ch.gyro_rad_s), np.ascontiguousarray(ch.accel_m_s2), np.ascontiguousarray(mag))
    return quat_mul_array(_Q_ENU_TO_NED, out["quat9D"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=300.0)
    ap.add_argument("--learn", type=float, default=60.0)
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--scenarios", default="mixed,tumble,strong_iron,temp_ramp,magnet,attached_magnet",
                    help=f"comma-separated, from: {', '.join(SCENARIOS)}")
    ap.add_argument("--realism", action="store_true",
                    help="apply SimSettings.with_realism() (real-sensor errors at typical MEMS values)")
    ap.add_argument("--taps", action="store_true", help="with --realism: taps too (30 m/s^2 about every 20 s)")
    ap.add_argument("--realism-only", metavar="FIELDS",
                    help="with --realism: only these SimSettings fields of with_realism() (comma-separated, e.g. "
                         "gyro_scale_error,gyro_misalignment_rad): what each real-sensor error costs")
    ap.add_argument("--field-known", action="store_true",
                    help="give the filter the field strength (as a WMM location would) instead of learning it")
    ap.add_argument("--hard-iron", metavar="X,Y,Z", help="the simulated sensor's hard iron, uT (default the simulator's "
                    "18,-9,6); 0,0,0 with --soft-iron-identity: a factory-calibrated sensor")
    ap.add_argument("--soft-iron-identity", action="store_true", help="the simulated sensor's soft iron C = I")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a FilterSettings field (repeatable), e.g. gyro_scale_noise_sqrt_s=0.0015")
    args = ap.parse_args(argv)
    scenarios = args.scenarios.split(",")
    unknown = [x for x in scenarios if x not in SCENARIOS]
    if unknown:
        ap.error(f"unknown scenario(s) {', '.join(unknown)}; accepted: {', '.join(SCENARIOS)}")
    if args.taps and not args.realism:
        ap.error("--taps needs --realism")
    # the fields with_realism() changes, and their values
    plain, real = SimSettings(), SimSettings().with_realism(taps=args.taps)
    realism = {f: getattr(real, f) for f in vars(plain) if getattr(real, f) != getattr(plain, f)}
    only = None
    if args.realism_only:
        if not args.realism:
            ap.error("--realism-only needs --realism")
        only = args.realism_only.split(",")
        bad = [f for f in only if f not in realism]
        if bad:
            ap.error(f"--realism-only: {', '.join(bad)} not among with_realism()'s fields: {', '.join(realism)}")
    overrides = parse_overrides(args.set, FilterSettings())
    iron: dict = {}
    if args.hard_iron:
        try:
            iron["hard_iron_uT"] = tuple(float(x) for x in args.hard_iron.split(","))
        except ValueError:
            ap.error(f"--hard-iron takes X,Y,Z in uT, got {args.hard_iron!r}")
        if len(iron["hard_iron_uT"]) != 3:
            ap.error(f"--hard-iron takes X,Y,Z in uT, got {args.hard_iron!r}")
    if args.soft_iron_identity:
        iron["soft_iron_C"] = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    print(header("Simulation accuracy: online calibration vs truth, heading vs VQF on perfect calibration"))
    if overrides:
        print(f"FilterSettings overrides: {overrides}")
    if args.field_known:
        print("field strength given to the filter (FilterSettings.field_strength_uT = the simulator's)")
    if iron:
        print("simulated sensor's iron: " + ", ".join(f"{k}={v}" for k, v in iron.items()))
    if args.realism:
        changed = {f: v for f, v in realism.items() if only is None or f in only}
        print("simulator realism on (SimSettings.with_realism" + ("(taps=True)" if args.taps else "()")
              + (", only these fields" if only else "") + "): " + ", ".join(f"{k}={_fmt(v)}" for k, v in changed.items()))
    print(f"duration {args.duration:g} s, calibration checked at {args.learn:g} s, heading RMSE over "
          f"[{args.learn:g}, {args.duration:g}] s\n")
    print("| scenario | seed | hard iron err (uT) | soft iron err (%) | heading RMSE ours (deg) | heading RMSE VQF* (deg) "
          "| ratio | inclination RMSE ours / VQF* (deg) | us/sample |")
    print("|---|---|---|---|---|---|---|---|---|")
    ratios = []
    honesty = []  # per run: (heading error, sigma_d, cal_status) over every sample from the start
    worst_b = worst_c = 0.0
    for scen in scenarios:
        for seed in (int(s) for s in args.seeds.split(",")):
            sim_settings = SimSettings(scenario=scen, seed=seed, **iron)
            if args.realism:
                real = sim_settings.with_realism(taps=args.taps)
                sim_settings = real if only is None else replace(sim_settings, **{f: getattr(real, f) for f in only})
            ch = simulate(sim_settings, args.duration)
            li = int(args.learn * 200.0)
            fs = FilterSettings(field_strength_uT=float(sim_settings.field_strength_uT)) if args.field_known else FilterSettings()
            fs = replace(fs, **overrides)
            q, cal60, cal_end, us, _, _, sig_d, status = run_ours(ch, fs, li)
            ci = li
            if scen in ("attached_magnet", "clip_magnet"):
                # the magnet is clipped on at 60 s (clip_magnet: and off at 120 s): judge the
                # re-learned calibration at the end
                cal60, ci = cal_end, len(ch.t_s) - 1
            qv = run_vqf(ch)
            sl = slice(li, None)
            _, h_all, _ = errors_deg(q, ch.quat_true)
            honesty.append((h_all, sig_d, status))
            _, h, inc = errors_deg(q[sl], ch.quat_true[sl])
            _, hv, incv = errors_deg(qv[sl], ch.quat_true[sl])
            b_err = float(np.linalg.norm(cal60.b_uT - ch.hard_iron_true_uT[ci]))
            Ct = ch.soft_iron_C_true
            c_err = 100.0 * float(np.linalg.norm(cal60.C - Ct) / np.linalg.norm(Ct))
            r = rmse(h) / rmse(hv)
            ratios.append(r)
            worst_b, worst_c = max(worst_b, b_err), max(worst_c, c_err)
            print(f"| {scen} | {seed} | {b_err:.3f} | {c_err:.2f} | {rmse(h):.3f} | {rmse(hv):.3f} | {r:.2f} | "
                  f"{rmse(inc):.3f} / {rmse(incv):.3f} | {us:.0f} |", flush=True)
    print(f"\nworst hard-iron error {worst_b:.3f} uT (target <= 1), worst soft-iron error {worst_c:.2f} % "
          f"(target <= 2), median heading ratio {np.median(ratios):.2f}, worst {max(ratios):.2f} (target <= 1.2)")
    print(honesty_line(honesty))
    print("VQF* = VQF 2.x 9D defaults fed the magnetometer corrected with the TRUE calibration.")
    print("attached_magnet: a sensor-fixed +(25,-15,10) uT hard iron appears at 60 s; its calibration "
          "errors are taken at the end of the run (re-learned), not at 60 s.")
    if "clip_magnet" in scenarios:
        print("clip_magnet: the same magnet is there from 60 s to 120 s only; errors taken at the end of the run.")
    if args.realism:
        print("realism: heading and inclination errors are against the true attitude; the room field's direction "
              "varies by up to 5 deg along the path, so part of the heading error is the room's, for VQF* too.")
    return 0


def honesty_line(runs) -> str:
    """The published status and sigma against the truth, over every sample of every run
    from its uncalibrated start (issue 8's honesty targets, as bench_broad.py reports them)."""
    h = np.concatenate([r[0] for r in runs])
    sig = np.concatenate([r[1] for r in runs])
    st = np.concatenate([r[2] for r in runs])
    ok = np.isfinite(h) & np.isfinite(sig)
    h, sig, st = h[ok], sig[ok], st[ok]
    within = 100.0 * float(np.mean(h < 3.0 * sig))
    good = st >= 2
    bad_good = 100.0 * float(np.mean((h > 10.0) & good))
    exc = h[st == 3]
    p95 = f"{np.percentile(exc, 95):.2f} deg ({exc.size} samples)" if exc.size else "n/a (never 3)"
    return (f"honesty over all {h.size} samples (from the uncalibrated start): |heading error| < 3 sigma_d for "
            f"{within:.1f} % (target >= 97); heading error > 10 deg while cal_status >= 2: {bad_good:.2f} % "
            f"(target <= 0.5; cal_status >= 2 on {100.0 * float(np.mean(good)):.0f} % of samples); heading error "
            f"p95 while cal_status = 3: {p95} (target <= 3)")


def _fmt(v) -> str:
    if isinstance(v, tuple):
        return "(" + ", ".join(f"{x:.4g}" for x in v) + ")"
    return f"{v:.4g}" if isinstance(v, float) else str(v)


if __name__ == "__main__":
    raise SystemExit(main())

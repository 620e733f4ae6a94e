"""BROAD benchmark: ``ahrs-replay`` over real IMU data with optical ground truth (25 trials), VQF alongside.

Laidig, Caruso, Cereatti, Seel, "BROAD - A Benchmark for Robust Inertial Orientation
Estimation", Data 6(7):72, 2021 (CC BY 4.0).

Each trial (npz: ``imu_gyr`` rad/s, ``imu_acc`` m/s^2, ``imu_mag`` uT, ``opt_quat`` truth
[w, x, y, z] sensor -> ENU, ``movement`` mask, ``sampling_rate``) is written to the replay
CSV format (:mod:`drivers.recording`, ``t = i / fs``) in a temporary directory and run
through the ``ahrs-replay`` command itself (:func:`service.replay_cli.main`, in-process,
in worker processes); its output CSV is read back and scored. So the headline, with no
options, is what a user gets from ``ahrs-replay trial.csv -o out.csv``: the default
profile, no start calibration, online calibration on. ``--replay-args`` passes options to
``ahrs-replay`` (e.g. ``"--profile vehicle"``, ``"--set mag_noise_uT=5"``);
``--identity`` starts from an identity calibration file (BROAD's magnetometer data were
calibrated by its authors; C = I, b = 0, no field strength, so the filter learns it).

Metric as the dataset README: per trial the RMSE over ``movement`` samples of the total /
heading / inclination error of ``e = q_est * q_true^-1`` (world ENU), NaN truth and rows
without an attitude (before initialisation) skipped; the figure is the plain mean over
trials. Our filter's world is NED (magnetic north), mapped to ENU by a fixed rotation.
VQF 2.x (pip package ``vqf``, 9D, defaults, ``VQF(1/fs).updateBatch(gyr, acc, mag)["quat9D"]``,
already ENU) runs on the same trials in the same run; a trial is ok when our total is at
most ``max(1.5 * VQF_total, VQF_total + 1.5)``. ``--json FILE`` writes the per-trial results.

Skips cleanly (exit 0, a message) when the data folder is absent.

Run:  python tests/bench/bench_broad.py [--data DIR] [--jobs 2] [--replay-args "ARGS"] [--identity]
                                        [--vqf-only] [--json FILE] [--quiet]
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import glob
import io
import json
import os
import shlex
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from importlib import metadata

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..")))

from metrics import errors_deg, header, rmse  # noqa: E402

from ahrs.quat import quat_mul_array, rotmat_to_quat  # noqa: E402
from calib.model import HardSoftIron  # noqa: E402
from calib.persistence import CalibrationRecord, save_calibration  # noqa: E402
from drivers.recording import RecordingWriter  # noqa: E402
from drivers.sample import Sample  # noqa: E402
from service import replay_cli  # noqa: E402

DEFAULT_DATA = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..", "..", "shared", "datasets", "broad"))
_Q_NED_TO_ENU = rotmat_to_quat(np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]))
_QUAT_COLS = [replay_cli.OUTPUT_COLUMNS.index(c) for c in ("qw", "qx", "qy", "qz")]
_STATUS_COL = replay_cli.OUTPUT_COLUMNS.index("cal_status")
_SIGMA_D_COL = replay_cli.OUTPUT_COLUMNS.index("sigma_d_deg")


def limit_deg(vqf_total: float) -> float:
    """The per-trial bound on our total RMSE: 1.5 x VQF's, or VQF's + 1.5 deg if larger."""
    return max(1.5 * vqf_total, vqf_total + 1.5)


def write_recording(path: str, gyr: np.ndarray, acc: np.ndarray, mag: np.ndarray, fs: float) -> None:
    """One trial in the replay format, ``t = i / fs`` (NaN cells are "not sampled")."""
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = RecordingWriter(f, flush_every=10_000)
        for i in range(len(gyr)):
            w.write(Sample(t_s=i / fs, gyro_rad_s=gyr[i], accel_m_s2=acc[i], mag_uT=mag[i]))


def read_output(path: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The output quaternions (N, 4), ``cal_status`` (N,) and ``sigma_d_deg`` (N,) of
    ``ahrs-replay``; NaN where it gave none."""
    with open(path, newline="", encoding="utf-8") as f:
        rows = csv.reader(f)
        head = next(rows)
        if tuple(head) != replay_cli.OUTPUT_COLUMNS:
            raise RuntimeError(f"{path}: unexpected header {head!r}")
        cols = _QUAT_COLS + [_STATUS_COL, _SIGMA_D_COL]
        a = np.array([[float(r[i]) if r[i] else np.nan for i in cols] for r in rows])
    return a[:, :4], a[:, 4], a[:, 5]


def read_quats(path: str) -> np.ndarray:
    """The (N, 4) output quaternions of ``ahrs-replay``; NaN rows where it gave none."""
    return read_output(path)[0]


def honesty(q_enu: np.ndarray, truth: np.ndarray, status: np.ndarray, sigma_d: np.ndarray) -> dict:
    """What the status and the sigma claim against the heading error, over every sample
    with truth and an output (rest phases too): counts of samples within 3 sigma_d, with a
    heading error over 10 deg while cal_status >= 2, and the heading errors while
    cal_status = 3 (every 10th, for a percentile over all trials)."""
    ok = np.all(np.isfinite(truth), axis=1) & np.all(np.isfinite(q_enu), axis=1)
    _, head, _ = errors_deg(q_enu[ok], truth[ok])
    st, sd = status[ok], sigma_d[ok]
    return {"n": int(ok.sum()), "within_3_sigma": int(np.sum(head < 3.0 * sd)),
            "over_10_while_good": int(np.sum((head > 10.0) & (st >= 2))), "good": int(np.sum(st >= 2)),
            "excellent_errors_deg": head[st == 3][::10].round(3).tolist()}


def _score(q_enu: np.ndarray, truth: np.ndarray, movement: np.ndarray) -> dict:
    sel = movement & np.all(np.isfinite(truth), axis=1) & np.all(np.isfinite(q_enu), axis=1)
    tot, head, inc = errors_deg(q_enu[sel], truth[sel])
    return {"total": rmse(tot), "heading": rmse(head), "inclination": rmse(inc), "scored_samples": int(sel.sum())}


def run_trial(path: str, replay_args: list[str], tmpdir: str, vqf_only: bool = False) -> dict:
    d = np.load(path)
    gyr, acc, mag, truth = (np.ascontiguousarray(d[k], dtype=float) for k in ("imu_gyr", "imu_acc", "imu_mag",
                                                                                "opt_quat"))
    fs = float(d["sampling_rate"])
    movement = d["movement"].astype(bool)
    n = len(gyr)
    name = os.path.basename(path)[:-4]
    result: dict = {"trial": name, "samples": n, "ours": None, "replay_stderr": None}
    if not vqf_only:
        rec = os.path.join(tmpdir, f"{name}.rec.csv")
        out = os.path.join(tmpdir, f"{name}.out.csv")
        write_recording(rec, gyr, acc, mag, fs)
        err = io.StringIO()
        t0 = time.perf_counter()
        with contextlib.redirect_stderr(err):
            rc = replay_cli.main([rec, "-o", out, *replay_args])
        us = (time.perf_counter() - t0) / n * 1e6
        result["replay_stderr"] = err.getvalue()
        result["replay_rc"] = rc
        os.remove(rec)
        if rc != 0:
            return result
        q, status, sigma_d = read_output(out)
        os.remove(out)
        if len(q) != n:
            raise RuntimeError(f"{name}: ahrs-replay wrote {len(q)} rows for {n} samples")
        q_enu = quat_mul_array(_Q_NED_TO_ENU, q)
        result["ours"] = {**_score(q_enu, truth, movement), "us_per_sample": us}
        result["honesty"] = honesty(q_enu, truth, status, sigma_d)
    from vqf import VQF

    t0 = time.perf_counter()
    q_vqf = VQF(1.0 / fs).updateBatch(gyr, acc, mag)["quat9D"]
    us = (time.perf_counter() - t0) / n * 1e6
    result["vqf"] = {**_score(q_vqf, truth, movement), "us_per_sample": us}
    result["limit"] = limit_deg(result["vqf"]["total"])
    result["ok"] = None if result["ours"] is None else bool(result["ours"]["total"] <= result["limit"])
    return result


def _mean(results: list[dict], who: str) -> dict:
    return {k: float(np.mean([r[who][k] for r in results])) for k in ("total", "heading", "inclination")}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=DEFAULT_DATA)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--replay-args", default="", metavar="ARGS",
                    help='options for ahrs-replay, one string (shlex), e.g. "--profile vehicle --set mag_noise_uT=5"')
    ap.add_argument("--identity", action="store_true",
                    help="start from an identity calibration file (--calibration-in; BROAD's data are pre-calibrated)")
    ap.add_argument("--vqf-only", action="store_true", help="run VQF only (no ahrs-replay)")
    ap.add_argument("--json", metavar="FILE", help="write the per-trial results here as JSON")
    ap.add_argument("--quiet", action="store_true", help="only the summary")
    args = ap.parse_args(argv)
    files = sorted(glob.glob(os.path.join(args.data, "*.npz")))
    if not files:
        print(f"BROAD data not found in {args.data}: benchmark skipped")
        return 0
    try:
        replay_args = shlex.split(args.replay_args)
    except ValueError as e:
        print(f"--replay-args {args.replay_args!r}: {e}", file=sys.stderr)
        return 2
    if args.identity and "--calibration-in" in replay_args:
        print("--identity and --calibration-in in --replay-args: give one of them", file=sys.stderr)
        return 2
    vqf_version = metadata.version("vqf")
    print(header(f"BROAD ({len(files)} trials): ahrs-replay vs VQF, RMSE per trial, degrees"))
    with tempfile.TemporaryDirectory(prefix="bench_broad_") as tmpdir:
        shown_args = list(replay_args)
        if args.identity:
            ident = os.path.join(tmpdir, "identity.calibration.json")
            save_calibration(ident, CalibrationRecord(HardSoftIron.identity(), field_uT=None, source="identity"))
            replay_args += ["--calibration-in", ident]
            shown_args += ["--calibration-in", "IDENTITY.json"]
        if not args.vqf_only:
            print(f"ahrs-replay arguments: {shlex.join(shown_args) if shown_args else '(none: the defaults)'}"
                  + ("  [IDENTITY.json: C = I, b = 0, no field strength, written by --identity]" if args.identity
                     else ""))
        print(f"VQF: vqf {vqf_version}, 9D, default parameters\n")
        if not args.vqf_only:  # the arguments checked by ahrs-replay itself on 10 samples, before the trials
            d = np.load(files[0])
            probe = os.path.join(tmpdir, "probe.rec.csv")
            write_recording(probe, d["imu_gyr"][:10], d["imu_acc"][:10], d["imu_mag"][:10], float(d["sampling_rate"]))
            err = io.StringIO()
            with contextlib.redirect_stderr(err):
                rc = replay_cli.main([probe, "-o", os.path.join(tmpdir, "probe.out.csv"), *replay_args])
            if rc != 0:
                print(f"ahrs-replay {shlex.join(shown_args)}: exit {rc}", file=sys.stderr)
                print(err.getvalue(), end="", file=sys.stderr)
                return 2
        t0 = time.perf_counter()
        with ProcessPoolExecutor(max_workers=args.jobs) as ex:
            results = list(ex.map(run_trial, files, [replay_args] * len(files), [tmpdir] * len(files),
                                  [args.vqf_only] * len(files)))
        wall_s = time.perf_counter() - t0
    failed = [r for r in results if not args.vqf_only and r["ours"] is None]
    if failed:
        print(f"ahrs-replay failed (exit {failed[0]['replay_rc']}) on {failed[0]['trial']}:", file=sys.stderr)
        print(failed[0]["replay_stderr"], end="", file=sys.stderr)
        return 2
    vqf_mean = _mean(results, "vqf")
    if args.vqf_only:
        if not args.quiet:
            print("| trial | VQF total | VQF heading | VQF inclination |")
            print("|---|---|---|---|")
            for r in results:
                v = r["vqf"]
                print(f"| {r['trial']} | {v['total']:.2f} | {v['heading']:.2f} | {v['inclination']:.2f} |")
        print(f"\nVQF mean over {len(results)} trials: total {vqf_mean['total']:.3f}, heading {vqf_mean['heading']:.3f},"
              f" inclination {vqf_mean['inclination']:.3f} deg ({wall_s:.0f} s)")
        ours_mean, over = None, None
    else:
        first = results[0]["replay_stderr"].splitlines()
        print(f"ahrs-replay ran with: {first[0].removeprefix('ahrs-replay: ') if first else '?'}\n")
        if not args.quiet:
            print("| trial | ours total | ours heading | ours inclination | VQF total | VQF heading | VQF inclination "
                  "| limit | ok |")
            print("|---|---|---|---|---|---|---|---|---|")
            for r in results:
                o, v = r["ours"], r["vqf"]
                print(f"| {r['trial']} | {o['total']:.2f} | {o['heading']:.2f} | {o['inclination']:.2f} "
                      f"| {v['total']:.2f} | {v['heading']:.2f} | {v['inclination']:.2f} | {r['limit']:.2f} "
                      f"| {'ok' if r['ok'] else 'OVER'} |")
        ours_mean = _mean(results, "ours")
        over = [r["trial"] for r in results if not r["ok"]]
        us = float(np.mean([r["ours"]["us_per_sample"] for r in results]))
        print(f"\nmean over {len(results)} trials: ours total {ours_mean['total']:.3f}, heading "
              f"{ours_mean['heading']:.3f}, inclination {ours_mean['inclination']:.3f} deg; VQF total "
              f"{vqf_mean['total']:.3f}, heading {vqf_mean['heading']:.3f}, inclination "
              f"{vqf_mean['inclination']:.3f} deg")
        print(f"trials over the limit max(1.5*VQF_total, VQF_total+1.5): {len(over)} of {len(results)}"
              + (f" ({', '.join(over)})" if over else ""))
        hs = [r["honesty"] for r in results]
        n = sum(h["n"] for h in hs)
        exc = np.array([e for h in hs for e in h["excellent_errors_deg"]])
        print(f"honesty over all {n} samples with truth: |heading error| < 3 sigma_d for "
              f"{100.0 * sum(h['within_3_sigma'] for h in hs) / n:.1f} %; heading error > 10 deg while cal_status >= 2: "
              f"{100.0 * sum(h['over_10_while_good'] for h in hs) / n:.2f} % (cal_status >= 2 on "
              f"{100.0 * sum(h['good'] for h in hs) / n:.0f} % of samples); heading error p95 while cal_status = 3: "
              + (f"{np.percentile(exc, 95):.2f} deg ({len(exc) * 10} samples)" if exc.size else "no such samples"))
        print(f"ahrs-replay arguments: {shlex.join(shown_args) if shown_args else '(none)'}; "
              f"{us:.0f} us/sample through the command (CSV in and out); {wall_s:.0f} s with {args.jobs} jobs")
    print("reference (dataset README): VQF 2.1.2 9D defaults: total 2.18, heading 2.01, inclination 0.73")
    if args.json:
        doc = {
            "benchmark": "BROAD",
            "command": shlex.join([os.path.basename(sys.executable)] + sys.argv),
            "replay_args": None if args.vqf_only else shown_args,
            "identity": args.identity,
            "replay_setup": None if args.vqf_only else results[0]["replay_stderr"].splitlines()[0],
            "vqf_version": vqf_version,
            "limit": "max(1.5*VQF_total, VQF_total+1.5)",
            "trials": [{k: r.get(k) for k in ("trial", "samples", "ours", "vqf", "limit", "ok", "honesty")}
                       for r in results],
            "mean": {"ours": ours_mean, "vqf": vqf_mean},
            "over_limit": over,
        }
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(doc, f, indent=2)
            f.write("\n")
        print(f"per-trial results written to {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

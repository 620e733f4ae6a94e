"""A temperature-dependent calibration fitted from one recording, replayed on another with
online calibration off: heading against VQF fed the true calibration.

    python tests/bench/bench_temperature_replay.py [--seeds 1,2,3] [--duration 600]

As a user would, through the command-line tools (subprocesses):

1. a calibration recording (simulator, ``temp_sweep``: static poses and tumbles, 5 -> 45 C at
   0.02 C/s, 200 Hz) with a cubic temperature dependence of every coefficient of all three
   sensors (:meth:`SimSettings.with_temperature_dependence`);
2. ``ahrs-calib fit-temperature``, ``fit-accel``, ``fit-gyro`` on it, into one CAL.json;
3. a second recording of the same sensors (another seed, ``tumble_then_drive``, 5 -> 45 C over
   ``--duration``), replayed with ``ahrs-replay REC.csv -o OUT.csv --calibration-in CAL.json
   --no-online-calibration`` (the file's models applied at the edge, the filter's
   calibration fixed);
4. VQF* = VQF 2.x on the second recording with every sample corrected by the simulator's
   true models at its temperature (gyro, accelerometer and magnetometer).

Printed per seed: heading RMSE of ours and of VQF* over the whole run, their ratio
(target: <= 1.1); the same replay with the simulator's true models written as the file
(what the fits would give if they were perfect: separates the fits' error from the
pipeline's); and ``ahrs-replay`` with no file (online calibration on, the default), beside
VQF on the same raw readings (no model applied: the fair comparison for that run; VQF*'s
ratio there only says how far a calibration file helps).
"""

from __future__ import annotations

import argparse
import csv
import math
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from metrics import errors_deg, header, rmse  # noqa: E402

from calib.persistence import CalibrationRecord, save_calibration  # noqa: E402
from calib.sensor_model import ImuCalibration  # noqa: E402
from drivers.recording import RecordingWriter  # noqa: E402
from drivers.sample import Sample  # noqa: E402
from drivers.sim import SimSettings, simulate  # noqa: E402


def write(ch, path: Path) -> None:
    with open(path, "w", newline="") as f:
        w = RecordingWriter(f, flush_every=10_000)
        for i in range(len(ch.t_s)):
            m = ch.mag_uT[i]
            w.write(Sample(t_s=float(ch.t_s[i]), gyro_rad_s=ch.gyro_rad_s[i], accel_m_s2=ch.accel_m_s2[i],
                           mag_uT=None if np.isnan(m[0]) else m, temp_C=float(ch.temp_C[i])))


def cli(*args: str) -> str:
    r = subprocess.run([sys.executable, "-m", *args], cwd=REPO, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(args[:2])} failed ({r.returncode}): {r.stderr[-2000:]}")
    return r.stdout


def read_quat(path: Path, t_s: np.ndarray) -> np.ndarray:
    """The output's quaternions placed at the input sample of the same time (the output
    has no row for samples before the filter's initialisation)."""
    n = len(t_s)
    q = np.full((n, 4), np.nan)
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            try:
                i = int(np.searchsorted(t_s, float(row["t"]) - 1e-9))
                if i < n and abs(t_s[i] - float(row["t"])) < 1e-6:
                    q[i] = [float(row[k]) for k in ("qw", "qx", "qy", "qz")]
            except (KeyError, ValueError):
                pass
    return q


def vqf_true(ch) -> np.ndarray:
    from bench_sim_accuracy import _Q_ENU_TO_NED
    from vqf import VQF

    from ahrs.quat import quat_mul_array

    tm = ch.true_models
    n = len(ch.t_s)
    g = np.empty((n, 3))
    a = np.empty((n, 3))
    m = np.zeros((n, 3))
    for i in range(n):
        T = float(ch.temp_C[i])
        g[i] = tm.gyro.apply(ch.gyro_rad_s[i], T)[0]
        a[i] = tm.accel.apply(ch.accel_m_s2[i], T)[0]
        if not math.isnan(ch.mag_uT[i][0]):
            m[i] = tm.mag.apply(ch.mag_uT[i], T)[0]
    v = VQF(float(ch.t_s[1] - ch.t_s[0]))
    out = v.updateBatch(np.ascontiguousarray(g), np.ascontiguousarray(a), np.ascontiguousarray(m))
    return quat_mul_array(_Q_ENU_TO_NED, out["quat9D"])


def vqf_raw(ch) -> np.ndarray:
    """VQF 2.x on the readings as they come (no model applied): what the "no file" run of
    ours is to be compared with."""
    from bench_sim_accuracy import _Q_ENU_TO_NED
    from vqf import VQF

    from ahrs.quat import quat_mul_array

    m = np.where(np.isnan(ch.mag_uT), 0.0, ch.mag_uT)  # VQF: zeros mean "no mag sample"
    v = VQF(float(ch.t_s[1] - ch.t_s[0]))
    out = v.updateBatch(np.ascontiguousarray(ch.gyro_rad_s), np.ascontiguousarray(ch.accel_m_s2), np.ascontiguousarray(m))
    return quat_mul_array(_Q_ENU_TO_NED, out["quat9D"])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--duration", type=float, default=600.0)
    args = ap.parse_args(argv)
    print(header("Temperature-dependent calibration file, replayed with online calibration off, vs VQF*"))
    print("| seed | heading RMSE ours, fitted file, online off (deg) | VQF* (deg) | ratio "
          "| ours, true models as the file (deg) | ratio | ours, no file, online on (deg) | ratio "
          "| VQF on the raw readings (deg) | ours no file / VQF raw |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    ratios = []
    with tempfile.TemporaryDirectory(prefix="bench_temp_replay_") as tmp_s:
        tmp = Path(tmp_s)
        for seed in (int(s) for s in args.seeds.split(",")):
            base = SimSettings(seed=seed, rate_hz=200.0).with_temperature_dependence()
            cal_ch = simulate(SimSettings(**{**vars(base), "scenario": "temp_sweep", "temp_start_C": 5.0,
                                             "temp_ramp_C_per_s": 0.02}), 2000.0)
            rec_cal, cal = tmp / f"cal{seed}.csv", tmp / f"cal{seed}.json"
            write(cal_ch, rec_cal)
            for cmd in ("fit-temperature", "fit-accel", "fit-gyro"):
                cli("service.calib_cli", cmd, str(rec_cal), "-o", str(cal))
            test = SimSettings(**{**vars(base), "seed": seed + 100, "rate_hz": 100.0, "scenario": "tumble_then_drive",
                                  "temp_start_C": 5.0, "temp_ramp_C_per_s": 40.0 / args.duration})
            ch = simulate(test, args.duration)
            rec = tmp / f"test{seed}.csv"
            write(ch, rec)
            out_file, out_online = tmp / f"out{seed}.csv", tmp / f"online{seed}.csv"
            cli("service.replay_cli", str(rec), "-o", str(out_file), "--calibration-in", str(cal),
                "--no-online-calibration")
            cli("service.replay_cli", str(rec), "-o", str(out_online))
            tm = ch.true_models
            true_cal, out_true = tmp / f"true{seed}.json", tmp / f"true{seed}.csv"
            save_calibration(true_cal, CalibrationRecord.from_models(
                ImuCalibration(tm.gyro, tm.accel, tm.mag), field_uT=float(np.linalg.norm(ch.field_world_uT)),
                source="simulator truth"))
            cli("service.replay_cli", str(rec), "-o", str(out_true), "--calibration-in", str(true_cal),
                "--no-online-calibration")
            q_file, q_online, q_true = (read_quat(p, ch.t_s) for p in (out_file, out_online, out_true))
            vq = vqf_true(ch)
            vr = vqf_raw(ch)
            ok = ~np.isnan(q_file[:, 0]) & ~np.isnan(q_online[:, 0]) & ~np.isnan(q_true[:, 0])
            r_file, r_online, r_true, r_vqf, r_raw = (rmse(errors_deg(q[ok], ch.quat_true[ok])[1])
                                                      for q in (q_file, q_online, q_true, vq, vr))
            ratios.append(r_file / r_vqf)
            print(f"| {seed} | {r_file:.3f} | {r_vqf:.3f} | {r_file / r_vqf:.2f} | {r_true:.3f} | {r_true / r_vqf:.2f} "
                  f"| {r_online:.3f} | {r_online / r_vqf:.2f} | {r_raw:.3f} | {r_online / r_raw:.2f} |", flush=True)
    print(f"\nworst ratio with the file: {max(ratios):.2f} (target 1.1)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

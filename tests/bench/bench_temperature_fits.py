"""Temperature fits benchmark: ahrs-calib's fit-temperature, fit-accel and fit-gyro
(:mod:`calib.fit_sensors`) against the simulator's truth over a temperature sweep.

The simulator (scenario ``temp_sweep``: 12 static poses and 30 s of tumble every 108 s,
temperature ramping ``--ramp`` C/s from ``--start``) with a cubic temperature dependence
of every coefficient of all three sensors (:meth:`SimSettings.with_temperature_dependence`:
gyro and accelerometer bias, scale and misalignment, hard and soft iron) on top of
scale-factor errors and misalignments at 25 C, sensor noise on. Each fit runs on the whole
recording; the figures are the worst error over the recording's temperature range (61
temperatures), against the issue's targets:

* hard iron ``max |b_fit(T) - b_true(T)|`` (uT, norm): 0.5 uT
* soft iron ``max ||C_fit(T) - C_true(T)||_F / ||C_true(T)||_F``: 1 % (the fit normalised
  to the true field strength; the data cannot tell the scale of C otherwise)
* accelerometer bias ``max |b_fit - b_true|`` per axis: 0.02 m/s^2
* accelerometer scale ``max |s_fit / s_true - 1|`` per axis: 0.1 %, the truth put in the
  fit's convention (``A`` lower triangular: ``A diag(1/s)`` of the truth times the rotation
  that makes it lower triangular; the misalignment error is printed too, no target)
* gyro bias ``max |b_fit - b_true|`` per axis: 0.01 deg/s (the truth without its random walk)
* gyro scale ``max |s_fit / s_true - 1|`` per axis (from the turns between the poses, in the
  fitted accelerometer's frame; 0.1 %, the accelerometer's target) and the largest entry
  error of its matrix ``A diag(1/s)`` (no target)

``--realism`` adds :meth:`SimSettings.with_realism` (quantisation, bias instability, a
10 ms late magnetometer at half rate, light vibration, 0.5 % scale errors) but without its
room field (a fit in a uniform field).

Run:  python tests/bench/bench_temperature_fits.py [--seeds 1,2,3] [--rate 200] [--start 5]
      [--span 40] [--ramp 0.02] [--realism]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..")))

from metrics import header  # noqa: E402

from calib.fit_sensors import fit_accel, fit_gyro, fit_mag_temperature  # noqa: E402
from drivers.sim import SimSettings, simulate  # noqa: E402

TARGETS = {"hard iron uT": 0.5, "soft iron %": 1.0, "accel bias m/s^2": 0.02, "accel scale %": 0.1,
           "gyro bias deg/s": 0.01, "gyro scale %": 0.1}


def lower_triangular_form(T: np.ndarray) -> np.ndarray:
    """``L`` lower triangular with a positive diagonal and ``|L x| = |T x|`` for every x
    (``T = Q L``, Q a rotation): the fit's convention applied to a true matrix."""
    J = np.eye(3)[::-1]
    G = np.linalg.cholesky(J @ (T.T @ T) @ J)  # J T^T T J = G G^T
    return J @ G.T @ J


def canonical(lin) -> tuple[np.ndarray, np.ndarray]:
    """(scale, misalignment) of a linear model in the lower-triangular convention."""
    L = lower_triangular_form(lin.matrix)
    s = 1.0 / np.diag(L)
    return s, L * s[None, :]


def run(seed: int, args) -> dict[str, float]:
    s = SimSettings(scenario="temp_sweep", rate_hz=args.rate, seed=seed, temp_start_C=args.start,
                    temp_ramp_C_per_s=args.ramp, gyro_scale_error=(0.005, -0.004, 0.006),
                    gyro_misalignment_rad=(0.002, -0.001, 0.0015, 0.002, -0.002, 0.001),
                    accel_scale_error=(0.003, -0.002, 0.004),
                    accel_misalignment_rad=(0.0015, -0.001, 0.001, 0.0008, -0.0015, 0.001))
    if args.realism:
        s = dataclasses.replace(s.with_realism(), room_field_variation=0.0, room_field_direction_deg=0.0)
    s = s.with_temperature_dependence()
    t0 = time.perf_counter()
    c = simulate(s, args.span / args.ramp)
    t_sim = time.perf_counter() - t0
    truth = c.true_models
    temps = np.linspace(float(np.nanmin(c.temp_C)), float(np.nanmax(c.temp_C)), 61)
    t0 = time.perf_counter()
    m = fit_mag_temperature(c.mag_uT, c.temp_C, normalize=s.field_strength_uT)
    a = fit_accel(c.t_s, c.gyro_rad_s, c.accel_m_s2, c.temp_C, c.mag_uT, gravity_m_s2=s.gravity_m_s2)
    g = fit_gyro(c.t_s, c.gyro_rad_s, c.accel_m_s2, c.temp_C, c.mag_uT, accel_model=a.model)
    t_fit = time.perf_counter() - t0
    hard = max(float(np.linalg.norm(m.model.at(T).b_uT - truth.mag.at(T).b_uT)) for T in temps)
    soft = max(float(np.linalg.norm(m.model.at(T).C - truth.mag.at(T).C) / np.linalg.norm(truth.mag.at(T).C))
               for T in temps)
    a_bias = max(float(np.abs(a.model.at(T).bias - truth.accel.at(T).bias).max()) for T in temps)
    a_scale = a_mis = 0.0
    for T in temps:
        s_true, A_true = canonical(truth.accel.at(T))
        lin = a.model.at(T)
        a_scale = max(a_scale, float(np.abs(lin.scale / s_true - 1.0).max()))
        a_mis = max(a_mis, float(np.abs(lin.misalignment - A_true).max()))
    g_bias = max(float(np.abs(g.model.at(T).bias - truth.gyro.at(T).bias).max()) for T in temps)
    g_scale = max(float(np.abs(g.model.at(T).scale / truth.gyro.at(T).scale - 1.0).max()) for T in temps)
    g_matrix = max(float(np.abs(g.model.at(T).matrix - truth.gyro.at(T).matrix).max()) for T in temps)
    return {
        "hard iron uT": hard, "soft iron %": 100.0 * soft, "accel bias m/s^2": a_bias, "accel scale %": 100.0 * a_scale,
        "gyro bias deg/s": float(np.degrees(g_bias)), "gyro scale %": 100.0 * g_scale,
        "gyro matrix max abs": g_matrix, "accel misalignment mrad": 1e3 * a_mis,
        "range C": f"{temps[0]:.1f}-{temps[-1]:.1f}", "degrees m/a/g": f"{m.degree}/{a.degree}/{g.degree}",
        "mag bins": f"{sum(b.used for b in m.bins)}/{len(m.bins)}", "poses": len(a.poses),
        "sim s": t_sim, "fit s": t_fit,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--rate", type=float, default=200.0, help="sample rate, Hz")
    ap.add_argument("--start", type=float, default=5.0, help="start temperature, C")
    ap.add_argument("--span", type=float, default=40.0, help="temperature span of the sweep, C")
    ap.add_argument("--ramp", type=float, default=0.02, help="temperature ramp, C/s")
    ap.add_argument("--realism", action="store_true", help="with_realism() without the room field")
    args = ap.parse_args()
    seeds = [int(x) for x in args.seeds.split(",")]
    print(header("temperature fits vs truth (fit-temperature, fit-accel, fit-gyro)"), end="")
    print(f"temp_sweep {args.start:g} -> {args.start + args.span:g} C at {args.ramp:g} C/s "
          f"({args.span / args.ramp:.0f} s), {args.rate:g} Hz, seeds {seeds}{', realism' if args.realism else ''}; "
          f"worst error over the range")
    rows = [run(seed, args) for seed in seeds]
    keys = list(rows[0])
    w = max(len(k) for k in keys)
    print(f"{'':<{w}}  " + "  ".join(f"seed {sd:<6}" for sd in seeds) + "  worst      target")
    for k in keys:
        vals = [r[k] for r in rows]
        if isinstance(vals[0], float):
            worst = max(vals)
            tgt = TARGETS.get(k)
            verdict = "" if tgt is None else f"{tgt:<8g} {'ok' if worst <= tgt else 'MISSED'}"
            print(f"{k:<{w}}  " + "  ".join(f"{v:<11.4g}" for v in vals) + f"  {worst:<10.4g} {verdict}")
        else:
            print(f"{k:<{w}}  " + "  ".join(f"{str(v):<11}" for v in vals))


if __name__ == "__main__":
    main()

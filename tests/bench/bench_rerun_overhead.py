"""What the Rerun sink costs the filter loop: time per ``RerunSink.write`` call.

Feeds precomputed synthetic (Sample, AhrsOutput) steps, turned into output records by the
device's pipeline (``service.output``) beforehand, at 200 Hz and 800 Hz of sensor time
into a sink writing a real .rrd (default RerunSettings), and prints the cost per call
averaged over every call (due and not due), the cost of a call when nothing is due (the
fast path), the worst single call, all compared with a 100 us filter step budget (the
target: logging under 10 % of it).

Run: ``cd /work/main && .venv/bin/python tests/bench/bench_rerun_overhead.py [--seconds 30]``
"""

from __future__ import annotations

import argparse
import datetime as dt
import math
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import rerun as rr  # noqa: E402

from ahrs.quat import euler_deg_to_quat, quat_to_rotmat  # noqa: E402
from ahrs.types import AhrsOutput, CalibrationEstimate, CalStatus  # noqa: E402
from drivers.sample import Sample  # noqa: E402
from service.output import OutputPipeline, OutputRecord  # noqa: E402
from service.rerun_sink import RerunSettings, RerunSink  # noqa: E402

BUDGET_US = 100.0
C_TRUE = np.array([[1.10, 0.05, 0.00], [0.05, 0.92, 0.03], [0.00, 0.03, 1.02]])
B_TRUE = np.array([12.0, -7.0, 20.0])


def records(seconds: float, rate_hz: float) -> list[OutputRecord]:
    """A body turning in a 50 uT field; AhrsOutput built from the truth (no filter cost),
    through the output pipeline (its cost not counted here either)."""
    m_world = 50.0 * np.array([math.cos(math.radians(60)), 0.0, math.sin(math.radians(60))])
    C_inv = np.linalg.inv(C_TRUE)
    out_list = []
    pipe = OutputPipeline("imu0")
    for k in range(int(seconds * rate_hz)):
        t = k / rate_hz
        yaw, pitch, roll = (30.0 * t) % 360.0, 15.0 * math.sin(0.5 * t), 25.0 * math.sin(0.9 * t)
        q = euler_deg_to_quat(yaw, pitch, roll)
        R = quat_to_rotmat(q)
        H = C_inv @ (R.T @ m_world) + B_TRUE
        sample = Sample(t_s=t, gyro_rad_s=np.zeros(3), accel_m_s2=R.T @ np.array([0, 0, -9.80665]), mag_uT=H,
                        temp_C=25.0)
        cal = CalibrationEstimate(C=C_TRUE, b_uT=B_TRUE, b_sigma_uT=np.full(3, 0.5), C_sigma=np.full((3, 3), 0.01),
                                  status=CalStatus.GOOD, learning="learning", field_uT=50.0, dip_deg=60.0,
                                  coverage=0.8, residual_pct=1.5)
        out = AhrsOutput(t_s=t, quat=q, yaw_deg=yaw, pitch_deg=pitch, roll_deg=roll, heading_mag_deg=yaw,
                         heading_true_deg=yaw + 2.0, declination_deg=2.0, attitude_sigma_deg=np.array([0.5, 0.5, 2.0]),
                         gyro_bias_rad_s=np.zeros(3), calibration=cal, mag_disturbed=False, accel_disturbed=False,
                         mag_used=True, accel_used=True, mag_nis=1.0, accel_nis=2.0,
                         mag_innovation_uT=np.zeros(3), accel_innovation_m_s2=np.zeros(3), at_rest=False)
        out_list.append(pipe.step(sample, out))
    return out_list


def run(recs: list[OutputRecord], path: Path, settings: RerunSettings) -> dict:
    sink = RerunSink(f"save:{path}", settings=settings)
    sink.write(recs[0])  # first call creates the device (statics, blueprint)
    per_call = np.empty(len(recs) - 1)
    clock = time.perf_counter_ns
    for i, rec in enumerate(recs[1:]):
        t0 = clock()
        sink.write(rec)
        per_call[i] = clock() - t0
    # The same loop without the per-call timers, for the CPU time the filter's thread loses.
    sink2 = RerunSink(f"save:{path.with_suffix('.2.rrd')}", settings=settings)
    sink2.write(recs[0])
    write = sink2.write
    cpu0 = time.thread_time_ns()
    for rec in recs[1:]:
        write(rec)
    cpu_plain = time.thread_time_ns() - cpu0
    sink2.close()
    t_close0 = clock()
    sink.close()
    close_ms = (clock() - t_close0) * 1e-6
    # Timer overhead, to subtract from the per-call figures.
    probe = np.empty(10000)
    for i in range(probe.size):
        t0 = clock()
        probe[i] = clock() - t0
    timer_ns = float(np.median(probe))
    calls_us = (per_call - timer_ns) * 1e-3
    return {
        "mean_us": float(np.mean(calls_us)),
        "cpu_mean_us": cpu_plain * 1e-3 / per_call.size,
        "fast_us": float(np.median(calls_us)),
        "p99_us": float(np.percentile(calls_us, 99)),
        "max_us": float(np.max(calls_us)),
        "close_ms": close_ms,
        "errors": sink.errors,
        "rows": sink.rows_sent,
        "file_kB": path.stat().st_size / 1024,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=30.0, help="sensor time per rate (default 30 s)")
    args = ap.parse_args(argv)
    print(f"command: {' '.join([sys.executable] + sys.argv)}")
    print(f"date: {dt.datetime.now().astimezone().isoformat(timespec='seconds')}")
    print(f"machine: {platform.node()} {platform.machine()} {platform.processor() or ''} "
          f"cpus={os.cpu_count()} load={os.getloadavg()[0]:.2f} python={platform.python_version()} "
          f"rerun-sdk={rr.__version__} numpy={np.__version__}")
    settings = RerunSettings()
    print(f"settings: {settings}")
    print(f"budget: filter step {BUDGET_US:.0f} us; target: logging < 10 % ({BUDGET_US / 10:.0f} us per call)")
    print()
    print(f"{'rate':>6} {'calls':>7} {'mean us':>8} {'% budget':>9} {'cpu us':>7} {'% budget':>9} {'fast us':>8} "
          f"{'p99 us':>8} {'max us':>8} {'close ms':>9} {'rows':>7} {'file kB':>8} {'errors':>6}")
    with tempfile.TemporaryDirectory() as tmp:
        for rate in (200.0, 800.0):
            recs = records(args.seconds, rate)
            r = run(recs, Path(tmp) / f"bench_{int(rate)}.rrd", settings)
            print(f"{rate:6.0f} {len(recs) - 1:7d} {r['mean_us']:8.2f} {100 * r['mean_us'] / BUDGET_US:8.1f}% "
                  f"{r['cpu_mean_us']:7.2f} {100 * r['cpu_mean_us'] / BUDGET_US:8.1f}% {r['fast_us']:8.2f} "
                  f"{r['p99_us']:8.1f} {r['max_us']:8.0f} {r['close_ms']:9.1f} {r['rows']:7d} "
                  f"{r['file_kB']:8.0f} {r['errors']:6d}")
    print()
    print("mean: wall time of every call averaged (due rows, ring, clouds, column sends included); cpu: CPU time of "
          "the calling thread per call, same loop without per-call timers (rerun's own background threads not "
          "included); fast: median call (nothing due); max: the worst call (a column send or the cloud/ellipsoid "
          "log); close: final send and flush.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

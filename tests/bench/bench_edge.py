"""Cost of the sensor models at the edge: microseconds per sample of
``service.edge.EdgeCorrection.apply`` (the daemon's and ahrs-replay's per-sample
correction) against ``calib.sensor_model.correct_readings`` called as it is, for no models,
constant models and temperature-dependent (cubic) models of all three sensors. Budget: a
small share of the 100 us filter step.

Run:  python tests/bench/bench_edge.py [--n 20000]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..")))

import numpy as np  # noqa: E402
from metrics import header  # noqa: E402

from calib.linear import LinearSensorModel  # noqa: E402
from calib.model import HardSoftIron  # noqa: E402
from calib.sensor_model import ImuCalibration, MagModel, SensorModel, correct_readings  # noqa: E402
from calib.temperature import TemperatureModel  # noqa: E402
from drivers.sample import Sample  # noqa: E402
from service.edge import EdgeCorrection  # noqa: E402


def _cubic(params: np.ndarray) -> TemperatureModel:
    c = np.zeros((12, 4))
    c[:, 0] = params
    c[:, 1] = 1e-5
    c[9:12, 1:] = [2e-3, 1e-5, -1e-7]
    return TemperatureModel(c, range_C=(5.0, 45.0))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20000, help="samples per case")
    args = ap.parse_args(argv)
    lin = LinearSensorModel(np.array([[1, 0.01, 0], [0, 1, 0.002], [0.003, 0, 1]]), [1.01, 0.99, 1.0],
                            [0.01, -0.02, 0.03])
    mag = HardSoftIron(np.array([[1.02, 0.01, 0], [0.01, 0.98, 0], [0, 0, 1.0]]), [18.0, -9.0, 6.0])
    cases = {
        "no models": ImuCalibration(),
        "constant gyro, accel, mag": ImuCalibration(SensorModel.constant(lin), SensorModel.constant(lin),
                                                    MagModel.constant(mag)),
        "cubic gyro, accel, mag": ImuCalibration(SensorModel(_cubic(lin.params())), SensorModel(_cubic(lin.params())),
                                                 MagModel(_cubic(mag.params()))),
    }
    rng = np.random.default_rng(1)
    samples = [Sample(0.005 * i, rng.normal(size=3), rng.normal(size=3) * 9.0, rng.normal(size=3) * 50.0,
                      temp_C=20.0 + 1e-3 * i) for i in range(args.n)]
    print(header("Sensor models at the edge: cost per sample"))
    print("| models | EdgeCorrection.apply us/sample | correct_readings us/sample |")
    print("|---|---|---|")
    for name, cal in cases.items():
        edge = EdgeCorrection(cal)
        t0 = time.perf_counter()
        for s in samples:
            edge.apply(s)
        t_edge = (time.perf_counter() - t0) / len(samples) * 1e6
        t0 = time.perf_counter()
        for s in samples:
            correct_readings(cal, s.gyro_rad_s, s.accel_m_s2, s.mag_uT, s.temp_C)
        t_ref = (time.perf_counter() - t0) / len(samples) * 1e6
        print(f"| {name} | {t_edge:.1f} | {t_ref:.1f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

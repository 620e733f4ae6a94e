"""End to end without hardware: a fake VN-100 writing real binary packets into a pty, read
by the VN-100 driver, fed to the filter, converging on the simulator's truth."""

from __future__ import annotations

import time

import numpy as np

from ahrs.filter import AhrsFilter
from drivers import open_device
from drivers.base import DeviceClosed
from drivers.fake_vn100 import FakeVn100


def test_fake_vn100_through_the_driver_into_the_filter_converges():
    soft = ((1.08, 0.04, 0.0), (0.04, 0.93, 0.02), (0.0, 0.02, 1.0))
    b_true = (35.0, -22.0, 12.0)
    f = AhrsFilter()
    outs = []
    # 10x real time: 60 s of tumbling in about 6 s; binary packets carry device time
    with FakeVn100(binary=True, rate_hz=200, scenario="tumble", seed=12, speed=10.0,
                   hard_iron_uT=b_true, soft_iron_C=soft) as fake:
        truth = fake.true_calibration()
        with open_device(f"vn100+binary://{fake.port_path}") as dev:
            deadline = time.monotonic() + 30.0
            t_first = None
            while time.monotonic() < deadline:
                try:
                    batch = dev.read(0.5)
                except DeviceClosed:
                    break
                for s in batch:
                    t_first = s.t_s if t_first is None else t_first
                    out = f.step(s.t_s, s.gyro_rad_s, s.accel_m_s2, s.mag_uT)
                    if out is not None:
                        outs.append(out)
                if outs and outs[-1].t_s - t_first > 60.0:
                    break
            stats = dev.stats
    assert outs and outs[-1].t_s - t_first > 60.0, "not enough data from the fake device"
    assert stats["crc_failures"] == 0
    est = f.calibration_estimate()
    assert np.linalg.norm(est.b_uT - truth.b_uT) < 1.0
    assert np.linalg.norm(est.C - truth.C) / np.linalg.norm(truth.C) < 0.02
    assert est.status >= 2

"""The simulator's cubic temperature dependence of every coefficient, its truth
(SimChunk.true_models) and the temp_sweep calibration scenario."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from ahrs.quat import euler_deg_to_quat, quat_to_rotmat, quat_to_rotmat_array
from drivers import open_device
from drivers.base import DeviceClosed
from drivers.sim import SimSettings, Simulator, simulate
from drivers.sim.sensor_errors import TEMPCO_RANGE_C
from drivers.sim.trajectory import SWEEP_POSES_DEG

G = 9.80665


def _sweep(duration_s: float = 250.0, **kw) -> tuple[SimSettings, object]:
    s = SimSettings(scenario="temp_sweep", rate_hz=50.0, seed=4, temp_start_C=5.0, temp_ramp_C_per_s=0.15, **kw)
    s = s.with_temperature_dependence().without_noise()
    return s, simulate(s, duration_s)


def test_defaults_have_no_cubic_terms_and_zero_tables_change_nothing():
    s = SimSettings()
    assert s.gyro_tempco is None and s.accel_tempco is None and s.mag_tempco is None and s.accel_bias_m_s2 == (0, 0, 0)
    base = SimSettings(scenario="temp_ramp", rate_hz=50.0, seed=2).with_realism()
    zero = ((0.0, 0.0, 0.0),) * 12
    a = simulate(base, 60.0)
    b = simulate(dataclasses.replace(base, gyro_tempco=zero, accel_tempco=zero, mag_tempco=zero), 60.0)
    # the temperature-dependent path computes the same readings as the constant one (to rounding)
    for f in ("gyro_rad_s", "accel_m_s2", "mag_uT", "gyro_bias_true", "hard_iron_true_uT"):
        np.testing.assert_allclose(getattr(b, f), getattr(a, f), rtol=0, atol=1e-9, err_msg=f)
    # the truth of the default: only the linear gyro-bias and hard-iron tempcos depend on temperature
    tm = a.true_models
    assert not tm.accel.depends_on_temperature
    np.testing.assert_allclose(tm.gyro.at(35.0).bias, np.add(base.gyro_bias_rad_s, np.multiply(base.gyro_bias_tempco_rad_s_per_C, 10.0)))
    np.testing.assert_allclose(tm.mag.at(35.0).b_uT, np.add(base.hard_iron_uT, np.multiply(base.hard_iron_tempco_uT_per_C, 10.0)))
    np.testing.assert_allclose(tm.gyro.at(25.0).scale, 1.0 + np.array(base.gyro_scale_error))


def test_every_coefficient_follows_its_cubic_and_the_truth_undoes_the_readings():
    s, c = _sweep()
    tm = c.true_models
    assert c.temp_C.min() == 5.0 and c.temp_C.max() > 40.0
    for name, model in (("gyro", tm.gyro), ("accel", tm.accel)):
        table = np.array(getattr(s, f"{name}_tempco"))
        p25 = model.at(25.0).params()
        for T in (5.0, 17.0, 40.0):
            dT = T - 25.0
            cubic = p25 + table @ np.array([dT, dT**2, dT**3])
            if name == "gyro":
                cubic[9:12] += np.multiply(s.gyro_bias_tempco_rad_s_per_C, dT)
            np.testing.assert_allclose(model.at(T).params(), cubic, rtol=0, atol=1e-12)
        assert model.depends_on_temperature and model.range_C == TEMPCO_RANGE_C
    # the readings, undone by the true model at each sample's temperature, are the truth
    for i in range(0, len(c), 97):
        T = float(c.temp_C[i])
        np.testing.assert_allclose(tm.gyro.apply(c.gyro_rad_s[i], T)[0], c.gyro_true_rad_s[i], atol=1e-9)
        np.testing.assert_allclose(tm.accel.apply(c.accel_m_s2[i], T)[0], c.accel_true_m_s2[i], atol=1e-9)
        np.testing.assert_allclose(tm.gyro.at(T).bias, c.gyro_bias_true[i], atol=1e-12)
        np.testing.assert_allclose(tm.mag.at(T).b_uT, c.hard_iron_true_uT[i], atol=1e-12)
        M = c.true_calibration(i).apply(c.mag_uT[i])
        assert np.linalg.norm(M) == pytest.approx(s.field_strength_uT, rel=1e-9)
    # the magnetometer's C changes with temperature, stays symmetric
    C5, C40 = tm.mag.at(5.0).C, tm.mag.at(40.0).C
    np.testing.assert_allclose(C5, C5.T, atol=1e-15)
    assert np.abs(C40 - C5).max() > 5e-3
    # the hard iron moves 0.2-0.4 uT/C, as in the ramp
    slope = (tm.mag.at(35.0).b_uT - tm.mag.at(15.0).b_uT) / 20.0
    assert np.all((np.abs(slope) > 0.2) & (np.abs(slope) < 0.4))


def test_cubic_terms_hold_their_end_values_outside_the_range():
    s = SimSettings(scenario="temp_ramp", rate_hz=10.0, temp_start_C=80.0, temp_ramp_C_per_s=1.0).with_temperature_dependence()
    c = simulate(s.without_noise(), 20.0)  # 80 -> 99.9 C
    hot = c.temp_C > TEMPCO_RANGE_C[1]
    assert hot.any()
    np.testing.assert_allclose(c.hard_iron_true_uT[hot], np.tile(c.true_models.mag.at(TEMPCO_RANGE_C[1]).b_uT, (hot.sum(), 1)))


def test_accel_bias_alone():
    s = SimSettings(scenario="rest", rate_hz=20.0, accel_bias_m_s2=(0.1, -0.2, 0.05)).without_noise()
    c = simulate(s, 1.0)
    np.testing.assert_allclose(c.accel_m_s2 - c.accel_true_m_s2, np.tile([0.1, -0.2, 0.05], (len(c), 1)), atol=1e-12)
    np.testing.assert_allclose(c.true_models.accel.at(25.0).bias, [0.1, -0.2, 0.05])


def test_temperature_dependence_is_chunking_independent():
    s = SimSettings(scenario="temp_sweep", rate_hz=40.0, seed=9, temp_ramp_C_per_s=0.2).with_temperature_dependence()
    one = simulate(s, 30.0)
    sim = Simulator(s)
    parts = [sim.generate(n) for n in (7, 300, 1, 892)]
    from drivers.sim import SimChunk

    two = SimChunk.concatenate(parts)
    for f in ("gyro_rad_s", "accel_m_s2", "mag_uT", "hard_iron_true_uT", "temp_C"):
        np.testing.assert_allclose(getattr(two, f), getattr(one, f), rtol=0, atol=1e-9, err_msg=f)


def test_temp_sweep_holds_well_spread_poses_repeated_across_temperature():
    s, c = _sweep(duration_s=250.0)
    cycle_s = 12 * 6.5 + 30.0
    rest = c.phase == 0
    # still while at rest (after its first sample, whose interval ends the turn): no rotation
    held = rest.copy()
    held[1:] &= rest[:-1]
    assert np.abs(c.gyro_true_rad_s[held]).max() < 1e-9
    # every cycle visits the 12 poses: the specific force along each pose's "up"
    R = quat_to_rotmat_array(c.quat_true)
    for cyc in range(2):
        for k, pose in enumerate(SWEEP_POSES_DEG):
            t_mid = cyc * cycle_s + k * 6.5 + 2.5 + 2.0
            i = int(round(t_mid * s.rate_hz))
            assert rest[i]
            want = quat_to_rotmat(euler_deg_to_quat(*pose)).T @ np.array([0.0, 0.0, -G])
            np.testing.assert_allclose(c.accel_true_m_s2[i], want, atol=1e-6)
            np.testing.assert_allclose(R[i], quat_to_rotmat(euler_deg_to_quat(*pose)), atol=1e-6)
    # the poses point the specific force within 60 deg of each axis, both ways
    ups = np.array([quat_to_rotmat(euler_deg_to_quat(*p)).T @ [0.0, 0.0, -1.0] for p in SWEEP_POSES_DEG])
    assert np.all(ups.max(axis=0) > 0.5) and np.all(ups.min(axis=0) < -0.5)
    # and the tumble covers the directions (magnetometer coverage)
    tumble = c.phase == 1
    assert 0.2 < tumble.mean() < 0.35
    d = c.accel_true_m_s2[tumble] / np.linalg.norm(c.accel_true_m_s2[tumble], axis=1, keepdims=True)
    assert np.all(d.max(axis=0) > 0.8) and np.all(d.min(axis=0) < -0.8)
    # the default ramp of temp_sweep: 0.02 C/s, so 30 C in 1500 s
    t = simulate(SimSettings(scenario="temp_sweep", rate_hz=10.0, temp_start_C=5.0), 1.0).temp_C
    assert np.diff(t) == pytest.approx(np.full(len(t) - 1, 0.002))


@pytest.mark.parametrize("kwargs", [
    {"gyro_tempco": ((0.0, 0.0, 0.0),) * 11},
    {"accel_tempco": ((0.0, 0.0, float("nan")),) * 12},
    {"gyro_tempco": ((0.0, 0.0, 0.0),) * 6 + ((0.01, 0.0, 0.0),) + ((0.0, 0.0, 0.0),) * 5},  # scale to 0.35 at -40 C
    {"accel_tempco": ((0.002, 0.0, 0.0),) + ((0.0, 0.0, 0.0),) * 11},  # misalignment 0.12 rad at 85 C
    {"mag_tempco": ((0.0, 0.0, 0.0),) + ((1e-4, 0.0, 0.0),) + ((0.0, 0.0, 0.0),) * 10},  # C01 != C10
    {"mag_tempco": ((0.0, 0.0, -1e-5),) + ((0.0, 0.0, 0.0),) * 11},  # C00 negative at 85 C
    {"accel_bias_m_s2": (0.0, 1e3, 0.0)},
])
def test_bad_temperature_settings_raise(kwargs):
    with pytest.raises(ValueError):
        SimSettings(**kwargs)


def test_sim_url_exposes_the_sweep_and_the_temperature_dependence():
    dev = open_device("sim://?realtime=0&scenario=temp_sweep&tempco=1&temp=5&temp_ramp=0.5&duration=2&rate=100")
    samples = []
    try:
        while True:
            samples.extend(dev.read(0.1))
    except DeviceClosed:
        pass
    assert len(samples) == 200
    assert samples[0].temp_C == 5.0 and samples[-1].temp_C == pytest.approx(5.0 + 0.5 * 1.99)
    s = SimSettings(scenario="temp_sweep", rate_hz=100.0, temp_start_C=5.0, temp_ramp_C_per_s=0.5).with_temperature_dependence()
    c = simulate(s, 2.0)
    np.testing.assert_array_equal(np.array([x.accel_m_s2 for x in samples]), c.accel_m_s2)
    assert math.isclose(samples[-1].mag_uT[0], c.mag_uT[-1, 0])

"""calib.sensor_model: the linear models at a temperature, the range flags, and the
magnetometer's mapping to its reference temperature."""

import numpy as np
import pytest

from calib.linear import LinearSensorModel
from calib.model import HardSoftIron
from calib.sensor_model import ImuCalibration, MagModel, SensorModel, correct_readings
from calib.temperature import TemperatureModel


def _gyro_model() -> SensorModel:
    lin = LinearSensorModel(np.array([[1, 0.01, 0], [0, 1, -0.02], [0.005, 0, 1]]), [1.01, 0.99, 1.002], [0.01, -0.02, 0.003])
    c = np.zeros((12, 4))
    c[:, 0] = lin.params()
    c[9:12, 1] = [1e-4, -2e-4, 5e-5]  # bias slope per C
    c[6, 2] = 1e-6  # x scale, quadratic
    return SensorModel(TemperatureModel(c, range_C=(0.0, 50.0)))


def test_sensor_model_evaluates_the_cubic_and_flags_out_of_range():
    m = _gyro_model()
    lin40 = m.at(40.0)
    assert lin40.bias[0] == pytest.approx(0.01 + 1e-4 * 15)
    assert lin40.scale[0] == pytest.approx(1.01 + 1e-6 * 225)
    reading = np.array([0.1, 0.2, -0.3])
    out, flagged = m.apply(reading, 40.0)
    np.testing.assert_allclose(out, lin40.apply(reading))
    assert not flagged
    out60, flagged60 = m.apply(reading, 60.0)  # held at 50 C, flagged
    np.testing.assert_allclose(out60, m.at(50.0).apply(reading))
    assert flagged60
    out_none, flagged_none = m.apply(reading, None)
    np.testing.assert_allclose(out_none, m.at(25.0).apply(reading))
    assert flagged_none


def test_constant_model_is_never_flagged():
    m = SensorModel.identity()
    out, flagged = m.apply(np.array([1.0, 2.0, 3.0]), None)
    np.testing.assert_allclose(out, [1, 2, 3])
    assert not flagged


def test_model_invalid_in_its_range_is_refused():
    c = np.zeros((12, 4))
    c[6:9, 0] = 1.0
    c[6, 1] = -0.1  # x scale reaches 0 at 35 C
    with pytest.raises(ValueError):
        SensorModel(TemperatureModel(c, range_C=(20.0, 40.0)))


def test_mag_to_reference_then_reference_calibration_equals_full_model():
    c = np.zeros((12, 4))
    ref = HardSoftIron(np.array([[1.1, 0.05, 0], [0.05, 0.9, 0.02], [0, 0.02, 1.0]]), [10.0, -5.0, 3.0])
    c[:, 0] = ref.params()
    c[9:12, 1] = [0.3, -0.2, 0.4]  # hard iron uT/C
    c[0, 1] = 1e-3  # C00 per C
    mag = MagModel(TemperatureModel(c, range_C=(5.0, 45.0)))
    H = np.array([[30.0, 10.0, -40.0], [-20.0, 25.0, 35.0]])
    for T in (5.0, 25.0, 41.0):
        full, _ = mag.apply(H, T)
        to_ref, _ = mag.to_reference(H, T)
        np.testing.assert_allclose(mag.reference.apply(to_ref), full, atol=1e-9)
    np.testing.assert_allclose(mag.to_reference(H, 25.0)[0], H, atol=1e-9)


def test_correct_readings_applies_each_sensor_and_collects_flags():
    cal = ImuCalibration(gyro=_gyro_model(), accel=SensorModel.identity())
    g = np.array([0.1, 0.0, 0.0])
    a = np.array([0.0, 0.0, -9.81])
    m = np.array([20.0, 0.0, 40.0])
    out = correct_readings(cal, g, a, m, 70.0)
    np.testing.assert_allclose(out.gyro_rad_s, _gyro_model().at(50.0).apply(g))
    np.testing.assert_allclose(out.accel_m_s2, a)
    np.testing.assert_allclose(out.mag_uT, m)  # no mag model: unchanged
    assert out.out_of_range == frozenset({"gyro"})
    none = correct_readings(ImuCalibration(), None, a, None, None)
    assert none.gyro_rad_s is None and none.mag_uT is None and not none.out_of_range

"""Linear sensor model and cubic temperature model."""

from __future__ import annotations

import numpy as np
import pytest

from calib.linear import LinearSensorModel
from calib.model import HardSoftIron
from calib.temperature import (
    TemperatureFitError,
    TemperatureModel,
    auto_degree,
    fit_hard_soft_iron_temperature,
    fit_temperature_model,
    hard_soft_iron_at,
)


def _model():
    A = np.array([[1.0, 0.02, -0.01], [0.015, 1.0, 0.03], [-0.02, 0.01, 1.0]])
    return LinearSensorModel(A, np.array([1.05, 0.97, 1.1]), np.array([0.1, -0.2, 0.3]))


def test_apply_matches_definition_and_inverts():
    m = _model()
    rng = np.random.default_rng(0)
    x = rng.normal(size=(20, 3)) * 9.81
    want = (m.misalignment @ np.diag(1.0 / m.scale) @ (x - m.bias).T).T
    np.testing.assert_allclose(m.apply(x), want)
    np.testing.assert_allclose(m.apply(x[0]), want[0])
    np.testing.assert_allclose(m.invert(m.apply(x)), x, atol=1e-12)
    np.testing.assert_allclose(m.invert(m.apply(x[3])), x[3], atol=1e-12)


def test_identity_and_params_round_trip():
    x = np.array([1.0, 2.0, 3.0])
    np.testing.assert_array_equal(LinearSensorModel.identity().apply(x), x)
    m = _model()
    p = m.params()
    assert p.shape == (12,)
    m2 = LinearSensorModel.from_params(p)
    np.testing.assert_array_equal(m2.misalignment, m.misalignment)
    np.testing.assert_array_equal(m2.scale, m.scale)
    np.testing.assert_array_equal(m2.bias, m.bias)
    with pytest.raises(ValueError):
        LinearSensorModel.from_params(np.zeros(9))


def test_validation():
    with pytest.raises(ValueError, match="unit diagonal"):
        LinearSensorModel(np.diag([1.0, 2.0, 1.0]), np.ones(3), np.zeros(3))
    with pytest.raises(ValueError, match="non-zero"):
        LinearSensorModel(np.eye(3), np.array([1.0, 0.0, 1.0]), np.zeros(3))
    with pytest.raises(ValueError, match="NaN"):
        LinearSensorModel(np.eye(3), np.ones(3), np.array([np.nan, 0, 0]))
    with pytest.raises(ValueError, match="singular"):
        LinearSensorModel(np.ones((3, 3)), np.ones(3), np.zeros(3))


def test_hard_soft_iron_bridge():
    m = _model()
    cal = m.to_hard_soft_iron()
    x = np.random.default_rng(1).normal(size=(5, 3)) * 50
    np.testing.assert_allclose(cal.apply(x), m.apply(x))
    back = LinearSensorModel.from_hard_soft_iron(cal)
    np.testing.assert_allclose(back.params(), m.params(), atol=1e-12)
    C = np.array([[0.9, 0.1, 0.0], [0.1, 1.1, 0.05], [0.0, 0.05, 1.0]])
    cal2 = HardSoftIron(C, np.array([3.0, 4.0, 5.0]))
    np.testing.assert_allclose(LinearSensorModel.from_hard_soft_iron(cal2).apply(x), cal2.apply(x))


# -- temperature ---------------------------------------------------------------------------


def test_evaluate_cubic_about_25C():
    c = np.array([[1.0, 0.1, 0.01, 0.001], [2.0, 0.0, 0.0, 0.0]])
    tm = TemperatureModel(c)
    dT = 35.0 - 25.0
    np.testing.assert_allclose(tm.evaluate(35.0), [1 + 0.1 * dT + 0.01 * dT**2 + 0.001 * dT**3, 2.0])
    np.testing.assert_allclose(tm.evaluate(25.0), [1.0, 2.0])
    assert tm.evaluate(np.array([20.0, 30.0])).shape == (2, 2)


def test_fit_recovers_cubic():
    rng = np.random.default_rng(2)
    true = rng.normal(size=(12, 4)) * np.array([1.0, 1e-2, 1e-4, 1e-6])
    T = np.linspace(-20.0, 70.0, 12)
    P = TemperatureModel(true).evaluate(T)
    tm = fit_temperature_model(T, P)
    np.testing.assert_allclose(tm.coeffs, true, rtol=1e-6, atol=1e-12)
    assert tm.range_C == (-20.0, 70.0)


def test_degree_rules():
    assert [auto_degree(n) for n in (1, 2, 3, 4, 10)] == [0, 1, 2, 3, 3]
    P = np.array([[1.0], [1.2], [1.4]])
    tm = fit_temperature_model([15.0, 25.0, 35.0], P, degree=1)
    np.testing.assert_allclose(tm.coeffs[0], [1.2, 0.02, 0.0, 0.0], atol=1e-12)
    two = fit_temperature_model([15.0, 35.0, 35.0], P)  # 2 distinct -> line
    assert np.all(two.coeffs[:, 2:] == 0.0)
    with pytest.raises(TemperatureFitError, match="at least 4 distinct"):
        fit_temperature_model([15.0, 25.0, 35.0], P, degree=3)
    with pytest.raises(TemperatureFitError, match="0-3"):
        fit_temperature_model([15.0, 25.0, 35.0], P, degree=4)
    with pytest.raises(TemperatureFitError):
        fit_temperature_model([15.0, 25.0], P)
    with pytest.raises(TemperatureFitError, match="NaN"):
        fit_temperature_model([15.0, np.nan, 35.0], P)


def test_range_clamps_extrapolation():
    T = np.array([0.0, 10.0, 20.0, 30.0])
    P = (0.01 * (T - 25.0) ** 3)[:, None]
    tm = fit_temperature_model(T, P)
    np.testing.assert_allclose(tm.evaluate(80.0), tm.evaluate(30.0))
    np.testing.assert_allclose(tm.evaluate(-40.0), tm.evaluate(0.0))
    with pytest.raises(ValueError):
        tm.evaluate(np.nan)


def test_hard_soft_iron_temperature_model_and_dict():
    temps = [0.0, 20.0, 40.0, 60.0]
    cals = [
        HardSoftIron(np.eye(3) * (1 + 1e-3 * (t - 25)), np.array([10.0 + 0.05 * (t - 25), -3.0, 2.0])) for t in temps
    ]
    tm = fit_hard_soft_iron_temperature(temps, cals)
    at = hard_soft_iron_at(tm, 50.0)
    np.testing.assert_allclose(at.b_uT, [10.0 + 0.05 * 25, -3.0, 2.0], atol=1e-9)
    np.testing.assert_allclose(at.C, np.eye(3) * 1.025, atol=1e-9)
    back = TemperatureModel.from_dict(tm.to_dict())
    np.testing.assert_array_equal(back.coeffs, tm.coeffs)
    assert back.range_C == tm.range_C and back.reference_C == 25.0
    with pytest.raises(ValueError, match="12"):
        hard_soft_iron_at(TemperatureModel(np.zeros((3, 4))), 20.0)
    with pytest.raises(ValueError):
        TemperatureModel.from_dict({"coeffs": [[1, 2, 3]]})
    with pytest.raises(ValueError):
        TemperatureModel(np.zeros((12, 4)), range_C=(30.0, 10.0))

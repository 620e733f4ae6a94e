"""calib.sensor_model.refine_mag_model: a loaded magnetometer temperature model refined by
what the filter learned on readings mapped to the reference temperature, checked against
the composition it stands for at every temperature of the range."""

from __future__ import annotations

import numpy as np
import pytest

from calib.model import HardSoftIron
from calib.sensor_model import MagModel, refine_mag_model
from calib.temperature import TemperatureModel

RNG = np.random.default_rng(11)
H = RNG.normal(size=(200, 3))
H = 50.0 * H / np.linalg.norm(H, axis=1, keepdims=True) + np.array([15.0, -8.0, 25.0])
LEARNED = HardSoftIron(np.array([[1.01, 0.004, -0.002], [0.004, 0.99, 0.003], [-0.002, 0.003, 1.005]]),
                       [0.8, -0.5, 1.2])
SLOPE = np.array([0.05, -0.03, 0.02])


def _composed(model: MagModel | None, learned: HardSoftIron, k: np.ndarray, T: float) -> np.ndarray:
    """What the filter's output is at T: C_L (H_ref(T) - b_L - k (T - 25))."""
    H_ref = H if model is None else model.to_reference(H, T)[0]
    return (H_ref - learned.b_uT - k * (T - 25.0)) @ learned.C.T


def _cubic_model(c_dependent: bool = True) -> MagModel:
    ref = HardSoftIron(np.array([[1.05, 0.02, 0.0], [0.02, 0.96, 0.01], [0.0, 0.01, 1.0]]), [15.0, -8.0, 25.0])
    c = np.zeros((12, 4))
    c[:, 0] = ref.params()
    c[9:12, 1] = [0.3, -0.2, 0.4]  # hard iron uT/C
    c[9:12, 2] = [2e-3, 1e-3, -1e-3]
    c[9:12, 3] = [-3e-5, 2e-5, 1e-5]
    if c_dependent:
        c[0, 1], c[4, 1], c[8, 1] = 8e-4, -5e-4, 3e-4  # soft iron per C
        c[1, 1] = c[3, 1] = 2e-4
        c[0, 2], c[4, 3] = 1e-5, -2e-7
    return MagModel(TemperatureModel(c, range_C=(5.0, 45.0)))


def test_no_model_no_slope_is_the_learned_calibration():
    m = refine_mag_model(None, LEARNED)
    assert not m.depends_on_temperature and m.range_C is None
    np.testing.assert_allclose(m.reference.C, LEARNED.C, rtol=0, atol=1e-15)
    np.testing.assert_allclose(m.reference.b_uT, LEARNED.b_uT, rtol=0, atol=1e-15)


def test_no_model_with_a_slope_is_exact():
    m = refine_mag_model(None, LEARNED, SLOPE, range_C=(0.0, 40.0))
    assert m.range_C == (0.0, 40.0)
    for T in np.linspace(0.0, 40.0, 9):
        np.testing.assert_allclose(m.apply(H, T)[0], _composed(None, LEARNED, SLOPE, T), rtol=0, atol=1e-11)
    np.testing.assert_allclose(m.at(35.0).b_uT, LEARNED.b_uT + 10.0 * SLOPE, atol=1e-12)


def test_constant_soft_iron_model_is_refined_exactly():
    model = _cubic_model(c_dependent=False)
    m = refine_mag_model(model, LEARNED, SLOPE)
    assert m.range_C == model.range_C
    for T in np.linspace(5.0, 45.0, 11):
        np.testing.assert_allclose(m.apply(H, T)[0], _composed(model, LEARNED, SLOPE, T), rtol=0, atol=1e-10)


@pytest.mark.parametrize("slope", [None, SLOPE], ids=["no slope", "slope"])
def test_full_cubic_model_refined_within_a_thousandth_of_a_uT_over_its_range(slope):
    model = _cubic_model()
    m = refine_mag_model(model, LEARNED, slope)
    k = np.zeros(3) if slope is None else slope
    assert m.range_C == (5.0, 45.0) and m.temperature_model.reference_C == 25.0
    G = LEARNED.C @ np.linalg.inv(model.reference.C)
    worst = 0.0
    for T in np.linspace(5.0, 45.0, 161):
        np.testing.assert_allclose(m.at(T).C, G @ model.at(T).C, rtol=0, atol=1e-13)  # C_tot: exact
        worst = max(worst, float(np.max(np.abs(m.apply(H, T)[0] - _composed(model, LEARNED, k, T)))))
    print(f"refine_mag_model: worst field error over 5-45 C: {worst:.2e} uT")
    assert worst < 1e-3
    # outside the range both hold their end values
    np.testing.assert_allclose(m.apply(H, 60.0)[0], m.apply(H, 45.0)[0], rtol=0, atol=0)


def test_identity_learned_leaves_the_model_as_it_was():
    model = _cubic_model()
    m = refine_mag_model(model, model.reference)
    for T in (5.0, 20.0, 45.0):
        np.testing.assert_allclose(m.apply(H, T)[0], model.apply(H, T)[0], rtol=0, atol=1e-6)


def test_refine_refuses_bad_arguments():
    with pytest.raises(ValueError, match="learned"):
        refine_mag_model(None, np.eye(3))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="model"):
        refine_mag_model(LEARNED, LEARNED)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="slope"):
        refine_mag_model(None, LEARNED, np.array([1.0, np.nan, 0.0]))
    with pytest.raises(ValueError, match="range_C"):
        refine_mag_model(None, LEARNED, SLOPE, range_C=(40.0, 0.0))

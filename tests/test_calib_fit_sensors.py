"""calib.fit_sensors: the gyro, accelerometer and magnetometer-temperature fits recover the
simulator's truth on a small temperature sweep, and refuse what the data cannot support."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from calib.fit_sensors import (
    SensorFitError,
    StaticSettings,
    find_static_segments,
    fit_accel,
    fit_gyro,
    fit_mag_temperature,
    supported_degree,
)
from calib.linear import OFFDIAG_INDEX
from drivers.sim import SimSettings, simulate

DEG = np.pi / 180.0


@pytest.fixture(scope="module")
def sweep():
    """5 -> 35 C in 600 s at 50 Hz, cubic coefficients on all three sensors, scale and
    misalignment errors on top, sensor noise on."""
    s = SimSettings(scenario="temp_sweep", rate_hz=50.0, seed=3, temp_start_C=5.0, temp_ramp_C_per_s=0.05,
                    accel_scale_error=(0.004, -0.003, 0.002), gyro_scale_error=(0.005, -0.004, 0.006))
    s = s.with_temperature_dependence()
    return s, simulate(s, 600.0)


def _temps(c) -> np.ndarray:
    return np.linspace(c.temp_C.min(), c.temp_C.max(), 61)


def test_static_segments_are_the_held_poses(sweep):
    s, c = sweep
    segs = find_static_segments(c.t_s, c.gyro_rad_s, c.accel_m_s2, c.temp_C, c.mag_uT)
    # 12 poses in each 108 s cycle: 5.5 cycles -> 66 or so, each inside a rest phase
    assert 60 <= len(segs) <= 70
    for seg in segs:
        i0, i1 = int(round(seg.start_s * s.rate_hz)), int(round(seg.end_s * s.rate_hz))
        assert np.all(c.phase[i0 : i1 + 1] == 0)
        assert seg.end_s - seg.start_s >= 1.0 and seg.temp_C == pytest.approx(c.temp_C[i0:i1 + 1].mean())


def test_fits_recover_the_truth_over_the_sweep(sweep):
    s, c = sweep
    truth = c.true_models
    T = _temps(c)
    g = fit_gyro(c.t_s, c.gyro_rad_s, c.accel_m_s2, c.temp_C, c.mag_uT)
    assert g.degree == 3 and g.range_C[1] - g.range_C[0] > 25.0
    err = max(np.abs(g.model.at(t).bias - truth.gyro.at(t).bias).max() for t in T)
    assert err < 0.01 * DEG
    # without the accelerometer's model: scale and misalignment stay identity
    np.testing.assert_array_equal(g.model.at(30.0).scale, 1.0)
    np.testing.assert_array_equal(g.model.at(30.0).misalignment, np.eye(3))
    assert g.response_pairs is None

    a = fit_accel(c.t_s, c.gyro_rad_s, c.accel_m_s2, c.temp_C, c.mag_uT, gravity_m_s2=s.gravity_m_s2)
    # with it: the response from the turns between the poses (0.4-0.6 % scale errors and
    # their cubic in temperature in the truth), in the accelerometer's frame
    gr = fit_gyro(c.t_s, c.gyro_rad_s, c.accel_m_s2, c.temp_C, c.mag_uT, accel_model=a.model)
    assert gr.response_pairs >= 50 and gr.response_residual_deg < 0.05
    assert max(np.abs(gr.model.at(t).scale / truth.gyro.at(t).scale - 1.0).max() for t in T) < 1e-3
    assert max(np.abs(gr.model.at(t).matrix - truth.gyro.at(t).matrix).max() for t in T) < 3e-3
    assert max(np.abs(gr.model.at(t).bias - truth.gyro.at(t).bias).max() for t in T) < 0.01 * DEG
    assert a.degree == 3 and a.misalignment_fitted and a.n_orientations == 12
    assert max(np.abs(a.model.at(t).bias - truth.accel.at(t).bias).max() for t in T) < 0.02
    assert max(np.abs(a.model.at(t).scale / truth.accel.at(t).scale - 1.0).max() for t in T) < 1e-3
    # the convention: A lower triangular
    for i, j in OFFDIAG_INDEX:
        if i < j:
            assert a.model.at(20.0).misalignment[i, j] == 0.0
    # corrected specific force at rest has the magnitude of gravity at every pose
    for seg in a.poses[::7]:
        corrected, _ = a.model.apply(seg.accel_m_s2, seg.temp_C)
        assert np.linalg.norm(corrected) == pytest.approx(s.gravity_m_s2, abs=0.01)

    m = fit_mag_temperature(c.mag_uT, c.temp_C, normalize=s.field_strength_uT)
    assert m.degree == 3 and all(b.used for b in m.bins) and m.quality.status == 3
    assert max(np.linalg.norm(m.model.at(t).b_uT - truth.mag.at(t).b_uT) for t in T) < 0.5
    assert max(np.linalg.norm(m.model.at(t).C - truth.mag.at(t).C) / np.linalg.norm(truth.mag.at(t).C) for t in T) < 0.01
    # "field": the raw field strength near 25 C, the same for every bin
    f = fit_mag_temperature(c.mag_uT, c.temp_C)
    assert f.field_uT == pytest.approx(s.field_strength_uT / np.linalg.det(truth.mag.at(25.0).C) ** (1 / 3), rel=2e-3)
    M, _ = f.model.apply(c.mag_uT[-1], float(c.temp_C[-1]))
    assert np.linalg.norm(M) == pytest.approx(f.field_uT, rel=0.02)


def test_without_temperature_the_fits_are_constant(sweep):
    s, c = sweep
    n = int(120 * s.rate_hz)  # first 120 s: 5-11 C
    g = fit_gyro(c.t_s[:n], c.gyro_rad_s[:n], c.accel_m_s2[:n])
    assert g.degree == 0 and g.range_C is None and not g.model.depends_on_temperature
    a = fit_accel(c.t_s[:n], c.gyro_rad_s[:n], c.accel_m_s2[:n])
    assert a.degree == 0 and not a.model.depends_on_temperature
    assert np.abs(a.model.at(25.0).bias - c.true_models.accel.at(8.0).bias).max() < 0.02


def test_degree_follows_the_bins_and_the_range():
    assert supported_degree(10, 40.0) == 3
    assert supported_degree(3, 40.0) == 2
    assert supported_degree(10, 15.0) == 2
    assert supported_degree(10, 5.0) == 1
    assert supported_degree(1, 40.0) == 0
    assert supported_degree(5, 1.0) == 0


def test_a_short_range_gives_a_lower_degree(sweep):
    s, c = sweep
    n = int(180 * s.rate_hz)  # 5 -> 14 C
    g = fit_gyro(c.t_s[:n], c.gyro_rad_s[:n], c.accel_m_s2[:n], c.temp_C[:n])
    assert g.degree == 1
    a = fit_accel(c.t_s[:n], c.gyro_rad_s[:n], c.accel_m_s2[:n], c.temp_C[:n])
    assert a.degree <= 1


def test_gyro_refuses_a_recording_without_stillness():
    c = simulate(SimSettings(scenario="tumble", rate_hz=50.0), 60.0)
    with pytest.raises(SensorFitError, match="no static segment"):
        fit_gyro(c.t_s, c.gyro_rad_s, c.accel_m_s2, c.temp_C)


def test_accel_refuses_too_few_or_badly_spread_orientations(sweep):
    c = simulate(SimSettings(scenario="rest", rate_hz=50.0), 30.0)
    with pytest.raises(SensorFitError, match="1 distinct static orientations"):
        fit_accel(c.t_s, c.gyro_rad_s, c.accel_m_s2)
    s, c = sweep
    # keep only the poses whose x points down less than 60 deg: no pose with x down
    keep = ~((c.phase == 0) & (c.accel_true_m_s2[:, 0] < -0.5 * 9.8))
    with pytest.raises(SensorFitError, match="within 60 deg of -x"):
        fit_accel(c.t_s[keep], c.gyro_rad_s[keep], c.accel_m_s2[keep])


def test_accel_with_six_to_eight_orientations_fits_no_misalignment(sweep):
    s, c = sweep
    n = int(6 * 6.5 * s.rate_hz)  # the first six poses (the faces) of the first cycle
    a = fit_accel(c.t_s[:n], c.gyro_rad_s[:n], c.accel_m_s2[:n])
    assert a.n_orientations == 6 and not a.misalignment_fitted
    np.testing.assert_array_equal(a.model.at(25.0).misalignment, np.eye(3))
    assert np.abs(a.model.at(25.0).bias - c.true_models.accel.at(6.0).bias).max() < 0.02


def test_mag_refuses_a_short_range_or_bins_without_coverage(sweep):
    s, c = sweep
    n = int(150 * s.rate_hz)  # 5 -> 12.5 C
    with pytest.raises(SensorFitError, match="under the 10 C"):
        fit_mag_temperature(c.mag_uT[:n], c.temp_C[:n])
    # only the static poses: every bin lacks direction coverage
    still = c.phase == 0
    with pytest.raises(SensorFitError, match="coverage"):
        fit_mag_temperature(c.mag_uT[still], c.temp_C[still])
    # the tumble only below 15 C: the bins above lack coverage, the covered ones span < 10 C
    keep = (c.phase == 0) | (c.temp_C < 15.0)
    with pytest.raises(SensorFitError, match="span|coverage"):
        fit_mag_temperature(c.mag_uT[keep], c.temp_C[keep])
    with pytest.raises(SensorFitError, match="temperature"):
        fit_mag_temperature(c.mag_uT, np.full(len(c), np.nan))


def test_mag_leaves_out_a_bin_without_coverage_and_says_why(sweep):
    s, c = sweep
    keep = (c.phase == 0) | (c.temp_C < 20.0) | (c.temp_C >= 25.0)  # no rotation at 20-25 C
    m = fit_mag_temperature(c.mag_uT[keep], c.temp_C[keep], normalize=s.field_strength_uT)
    left_out = [b for b in m.bins if not b.used]
    assert len(left_out) == 1 and left_out[0].low_C == pytest.approx(20.0) and "coverage" in left_out[0].reason
    truth = c.true_models
    assert max(np.linalg.norm(m.model.at(t).b_uT - truth.mag.at(t).b_uT) for t in _temps(c)) < 0.5


def test_bad_arguments_are_refused(sweep):
    s, c = sweep
    with pytest.raises(SensorFitError):
        fit_gyro(c.t_s, c.gyro_rad_s[:, :2], c.accel_m_s2)
    with pytest.raises(SensorFitError):
        fit_accel(c.t_s, c.gyro_rad_s, c.accel_m_s2, gravity_m_s2=float("nan"))
    with pytest.raises(SensorFitError):
        fit_mag_temperature(c.mag_uT, c.temp_C, bin_width_C=0.0)
    with pytest.raises(SensorFitError):
        fit_mag_temperature(c.mag_uT, c.temp_C, normalize="minor-axis")
    with pytest.raises(ValueError):
        StaticSettings(window_s=0.0)
    # readings in other units: the accelerometer in g gives scale factors far from 1
    with pytest.raises(SensorFitError, match="units"):
        fit_accel(c.t_s, c.gyro_rad_s, c.accel_m_s2 / 9.80665)
    assert issubclass(SensorFitError, ValueError)
    assert dataclasses.is_dataclass(StaticSettings())

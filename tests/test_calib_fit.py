"""Batch fits: the VectorNav worked example, recovery of a known truth, degenerate data."""

from __future__ import annotations

import numpy as np
import pytest

from calib.fit import (
    FitError,
    FitLimits,
    fit_acceptable,
    fit_ellipse2d,
    fit_ellipsoid,
    fit_sphere,
    sqrtm_spd,
)
from calib.model import HardSoftIron


def _rot(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _sphere_dirs(rng: np.random.Generator, n: int) -> np.ndarray:
    u = rng.normal(size=(n, 3))
    return u / np.linalg.norm(u, axis=1)[:, None]


def _truth(rng):
    """A distorted sensor: raw = Cinv (field) + b with symmetric Cinv."""
    R = _rot(rng)
    Cinv = R @ np.diag([1.25, 0.85, 1.0]) @ R.T
    b = np.array([12.0, -25.0, 7.5])
    return Cinv, b


# -- the VectorNav notes' worked example ----------------------------------------------


def test_ellipse2d_reproduces_vectornav_worked_example():
    """Ellipse centred (200, 100) mGauss, major axis 30 deg from x, major = 1.5 x minor."""
    th = np.deg2rad(30.0)
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    minor = 300.0  # mGauss
    t = np.linspace(0.0, 2 * np.pi, 360, endpoint=False)
    xy = np.array([200.0, 100.0]) + np.column_stack([1.5 * minor * np.cos(t), minor * np.sin(t)]) @ R.T
    H = np.column_stack([xy, np.zeros(len(t))])
    res = fit_ellipse2d(H, normalize="minor-axis")
    expected_C = np.array([[0.75, -0.1443, 0.0], [-0.1443, 0.9167, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(res.calibration.C, expected_C, atol=1e-3)
    np.testing.assert_allclose(res.calibration.b_uT, [200.0, 100.0, 0.0], atol=1e-3)
    assert res.model == "ellipse2d"
    assert res.field_uT == pytest.approx(minor, rel=1e-6)  # the minor axis is kept
    assert res.residual_uT_rms < 1e-6


def test_ellipse2d_z_offset_is_mean_and_normalisations():
    rng = np.random.default_rng(3)
    t = rng.uniform(0, 2 * np.pi, 400)
    xy = np.column_stack([30 * np.cos(t) + 5, 20 * np.sin(t) - 4]) + rng.normal(scale=0.2, size=(400, 2))
    z = 40.0 + rng.normal(scale=0.3, size=400)
    H = np.column_stack([xy, z])
    res = fit_ellipse2d(H, normalize="field")
    assert res.calibration.b_uT[2] == pytest.approx(z.mean())
    assert res.calibration.C[2, 2] == 1.0
    np.testing.assert_allclose(res.calibration.C[2, :2], 0.0)
    assert np.linalg.det(res.calibration.C[:2, :2]) == pytest.approx(1.0)
    assert res.field_uT == pytest.approx(np.sqrt(30 * 20), rel=0.01)
    np.testing.assert_allclose(res.calibration.b_uT[:2], [5, -4], atol=0.1)
    res25 = fit_ellipse2d(H, normalize=25.0)
    assert res25.field_uT == pytest.approx(25.0, rel=0.01)
    unit = fit_ellipse2d(H, normalize="unit").calibration.apply(H)
    # horizontal part of unit strength; M_z keeps the raw z noise (C[2, 2] = 1)
    assert np.mean(np.linalg.norm(unit[:, :2], axis=1)) == pytest.approx(1.0, rel=0.01)


# -- recovery of a known truth ------------------------------------------------------------


def test_sphere_recovers_hard_iron():
    rng = np.random.default_rng(1)
    b = np.array([10.0, -20.0, 30.0])
    H = 48.0 * _sphere_dirs(rng, 1500) + b + rng.normal(scale=0.4, size=(1500, 3))
    res = fit_sphere(H)
    np.testing.assert_array_equal(res.calibration.C, np.eye(3))
    np.testing.assert_allclose(res.calibration.b_uT, b, atol=0.1)
    assert res.field_uT == pytest.approx(48.0, rel=0.005)
    assert res.residual_uT_rms == pytest.approx(0.4, rel=0.15)
    assert np.all(res.b_sigma_uT > 0) and np.all(res.b_sigma_uT < 0.05)
    assert res.n_samples == 1500 and res.model == "sphere"


def test_ellipsoid_recovers_truth():
    rng = np.random.default_rng(2)
    Cinv, b = _truth(rng)
    F = 50.0
    H = (F * _sphere_dirs(rng, 2000)) @ Cinv.T + b + rng.normal(scale=0.5, size=(2000, 3))
    res = fit_ellipsoid(H, normalize=F)
    np.testing.assert_allclose(res.calibration.b_uT, b, atol=0.1)
    np.testing.assert_allclose(res.calibration.C, np.linalg.inv(Cinv), atol=5e-3)
    np.testing.assert_allclose(res.calibration.C, res.calibration.C.T, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(res.calibration.C) > 0)
    assert res.field_uT == pytest.approx(F, rel=2e-3)
    assert res.residual_uT_rms == pytest.approx(0.5, rel=0.15)


def test_ellipsoid_normalisations():
    rng = np.random.default_rng(4)
    Cinv, b = _truth(rng)
    H = (45.0 * _sphere_dirs(rng, 800)) @ Cinv.T + b + rng.normal(scale=0.2, size=(800, 3))
    field = fit_ellipsoid(H, normalize="field")
    assert np.linalg.det(field.calibration.C) == pytest.approx(1.0)
    # det Cinv = 1.0625 here, so the kept "mean radius" is 45 * det^(1/3)
    assert field.field_uT == pytest.approx(45.0 * np.linalg.det(Cinv) ** (1 / 3), rel=0.01)
    minor = fit_ellipsoid(H, normalize="minor-axis")
    assert np.linalg.svd(minor.calibration.C, compute_uv=False)[0] == pytest.approx(1.0)
    assert minor.field_uT == pytest.approx(45.0 * 0.85, rel=0.01)
    assert fit_ellipsoid(H, normalize="unit").field_uT == pytest.approx(1.0, rel=0.01)
    for r in (field, minor):
        np.testing.assert_allclose(r.calibration.b_uT, field.calibration.b_uT)
    with pytest.raises(ValueError, match="normalisation"):
        fit_ellipsoid(H, normalize="bogus")
    with pytest.raises(ValueError):
        fit_ellipsoid(H, normalize=-3.0)


def test_b_sigma_matches_monte_carlo_spread():
    """The reported 1-sigma of b matches the spread of b over repeated noisy fits."""
    rng = np.random.default_rng(5)
    Cinv, b = _truth(rng)
    clean = (50.0 * _sphere_dirs(rng, 600)) @ Cinv.T + b
    bs, sig = [], []
    for _ in range(60):
        res = fit_ellipsoid(clean + rng.normal(scale=1.0, size=clean.shape))
        bs.append(res.calibration.b_uT)
        sig.append(res.b_sigma_uT)
    ratio = np.std(bs, axis=0) / np.mean(sig, axis=0)
    assert np.all((ratio > 0.7) & (ratio < 1.4)), ratio
    bs, sig = [], []
    clean = 50.0 * _sphere_dirs(rng, 300) + b
    for _ in range(60):
        res = fit_sphere(clean + rng.normal(scale=1.0, size=clean.shape))
        bs.append(res.calibration.b_uT)
        sig.append(res.b_sigma_uT)
    ratio = np.std(bs, axis=0) / np.mean(sig, axis=0)
    assert np.all((ratio > 0.7) & (ratio < 1.4)), ratio


def test_calibrated_data_is_a_sphere():
    rng = np.random.default_rng(6)
    Cinv, b = _truth(rng)
    H = (50.0 * _sphere_dirs(rng, 500)) @ Cinv.T + b
    res = fit_ellipsoid(H)
    r = np.linalg.norm(res.calibration.apply(H), axis=1)
    assert np.ptp(r) < 1e-6 * r.mean()


# -- degenerate data -----------------------------------------------------------------------


@pytest.mark.parametrize("fit", [fit_sphere, fit_ellipsoid, fit_ellipse2d])
def test_five_points_raise(fit):
    rng = np.random.default_rng(7)
    H = 50 * _sphere_dirs(rng, 5)
    with pytest.raises(FitError, match="at least"):
        fit(H)


@pytest.mark.parametrize("fit", [fit_sphere, fit_ellipsoid])
def test_coplanar_points_raise(fit):
    t = np.linspace(0, 2 * np.pi, 200, endpoint=False)
    H = np.column_stack([40 * np.cos(t) + 3, 40 * np.sin(t), np.full(200, 20.0)])
    R = _rot(np.random.default_rng(8))
    with pytest.raises(FitError, match="coplanar"):
        fit(H @ R.T)


def test_collinear_points_raise_for_ellipse2d():
    x = np.linspace(-30, 30, 50)
    with pytest.raises(FitError, match="collinear"):
        fit_ellipse2d(np.column_stack([x, 2 * x + 1, np.zeros(50)]))


def test_hyperboloid_raises():
    rng = np.random.default_rng(9)
    u = rng.uniform(-2, 2, 400)
    phi = rng.uniform(0, 2 * np.pi, 400)
    # one-sheet hyperboloid x^2 + y^2 - z^2 = 1, scaled
    H = 30 * np.column_stack([np.cosh(u) * np.cos(phi), np.cosh(u) * np.sin(phi), np.sinh(u)])
    with pytest.raises(FitError, match="not an ellipsoid"):
        fit_ellipsoid(H)


def test_hyperbola_raises_for_ellipse2d():
    u = np.linspace(-2, 2, 100)
    H = np.column_stack([30 * np.cosh(u), 30 * np.sinh(u), np.zeros(100)])
    with pytest.raises(FitError, match="not an ellipse"):
        fit_ellipse2d(H)


def test_bad_input_raises():
    with pytest.raises(FitError, match="NaN"):
        fit_sphere(np.full((20, 3), np.nan))
    with pytest.raises(FitError, match="shape"):
        fit_ellipsoid(np.zeros((20, 2)))
    with pytest.raises(FitError, match="identical"):
        fit_sphere(np.ones((20, 3)))


def test_sqrtm_spd():
    rng = np.random.default_rng(10)
    A = rng.normal(size=(3, 3))
    A = A @ A.T + np.eye(3)
    S = sqrtm_spd(A)
    np.testing.assert_allclose(S @ S, A, atol=1e-10)
    np.testing.assert_allclose(S, S.T)
    with pytest.raises(FitError):
        sqrtm_spd(np.diag([1.0, -1.0, 1.0]))


# -- acceptance limits ---------------------------------------------------------------------


def _good_fit(rng, n=400, noise=0.3):
    Cinv, b = _truth(rng)
    H = (50.0 * _sphere_dirs(rng, n)) @ Cinv.T + b + rng.normal(scale=noise, size=(n, 3))
    return fit_ellipsoid(H, normalize="field"), H


def test_fit_acceptable_accepts_a_good_fit():
    ok, why = fit_acceptable(_good_fit(np.random.default_rng(11))[0], FitLimits())
    assert ok and why == "ok"


def test_fit_acceptable_refusals():
    res, H = _good_fit(np.random.default_rng(12))
    cases = [
        (FitLimits(min_samples=10_000), "samples"),
        (FitLimits(field_min_uT=60.0), "field strength"),
        (FitLimits(residual_max_pct=0.1), "residual"),
        (FitLimits(hard_iron_max_uT=5.0), "hard-iron"),
        (FitLimits(condition_max=1.01), "condition"),
        (FitLimits(diag_max=1.0), "diagonal"),
        (FitLimits(offdiag_max=0.01), "off-diagonal"),
    ]
    for limits, word in cases:
        ok, why = fit_acceptable(res, limits)
        assert not ok and word in why, (limits, why)
    unit = fit_ellipsoid(H, normalize="unit")
    ok, why = fit_acceptable(unit)
    assert not ok and "field strength" in why
    strong = HardSoftIron(np.diag([4.0, 1.0, 0.7]), np.zeros(3))
    res2 = type(res)(strong, "ellipsoid", 50.0, 0.1, np.zeros(3), 400)
    ok, why = fit_acceptable(res2)
    assert not ok and "condition" in why

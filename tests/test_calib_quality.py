"""quality_report: residual, coverage on calibrated directions, condition number, status."""

from __future__ import annotations

import numpy as np
import pytest

from ahrs.calhealth import HealthSettings
from calib.fit import fit_ellipsoid
from calib.model import HardSoftIron
from calib.quality import STATUS_POLICY, Quality, StatusPolicy, quality_report, status_of


def _dirs(rng, n):
    u = rng.normal(size=(n, 3))
    return u / np.linalg.norm(u, axis=1)[:, None]


def _distorted(rng, n, noise):
    A = np.array([[1.2, 0.1, 0.0], [0.1, 0.9, 0.05], [0.0, 0.05, 1.0]])
    b = np.array([15.0, -8.0, 20.0])
    return (50.0 * _dirs(rng, n)) @ A.T + b + rng.normal(scale=noise, size=(n, 3))


def test_good_calibration_is_excellent():
    rng = np.random.default_rng(0)
    H = _distorted(rng, 2000, 0.2)
    cal = fit_ellipsoid(H, normalize=50.0).calibration
    q = quality_report(cal, H)
    assert q.status == 3
    assert q.coverage > 0.95
    assert q.residual_pct < 1.0
    assert q.condition_number == pytest.approx(np.linalg.cond(cal.C))
    assert q.n_samples == 2000
    assert q.field_uT == pytest.approx(50.0, rel=0.01)


def test_uncalibrated_is_poor_and_field_reference_used():
    rng = np.random.default_rng(1)
    H = _distorted(rng, 1000, 0.2)
    q = quality_report(HardSoftIron.identity(), H)
    assert q.residual_pct > 10.0
    assert q.status == 0
    q2 = quality_report(fit_ellipsoid(H, normalize=50.0).calibration, H, field_uT=40.0)
    assert q2.field_uT == 40.0
    assert q2.residual_pct == pytest.approx(25.0, rel=0.05)  # |M| ~ 50 against 40
    assert q2.status == 0


def test_coverage_counts_calibrated_directions():
    rng = np.random.default_rng(2)
    u = _dirs(rng, 3000)
    half = u[u[:, 2] > 0]  # one hemisphere of calibrated directions
    b = np.array([30.0, 0.0, 0.0])
    cal = HardSoftIron(np.eye(3), b)
    q = quality_report(cal, 50.0 * half + b)
    assert 0.4 <= q.coverage <= 0.6
    # the same raw data judged with a wrong centre (identity) covers other bins
    assert quality_report(HardSoftIron.identity(), 50.0 * half + b).coverage < q.coverage


def test_status_thresholds():
    assert status_of(0.5, 0.9, 1.2, 500) == 3
    assert status_of(0.5, 0.6, 1.2, 500) == 2
    assert status_of(2.0, 0.9, 1.2, 500) == 2
    assert status_of(5.0, 0.3, 1.2, 500) == 2
    assert status_of(6.0, 0.3, 1.2, 500) == 1
    assert status_of(0.5, 0.29, 1.2, 500) == 1
    assert status_of(0.5, 0.9, 1.2, 30) == 1
    assert status_of(0.5, 0.9, 20.0, 500) == 0
    assert status_of(15.0, 1.0, 1.0, 500) == 0
    assert status_of(0.5, 0.1, 1.0, 500) == 0


def test_status_levels_are_the_filters_online_limits():
    """One policy: excellent below 1.5 % and above 60 % coverage (strict, as online), good
    up to 5 % (online the status drops to coarse above it) and from 30 % coverage (the
    calibration health's coverage), the offline extra conditions apart."""
    assert status_of(1.49, 0.61, 1.2, 500) == 3
    assert status_of(1.5, 0.9, 1.2, 500) == 2  # not below 1.5 %
    assert status_of(0.5, 0.6, 1.2, 500) == 2  # not above 60 %
    assert status_of(0.5, 0.9, 3.5, 500) == 2  # offline: condition number
    assert status_of(0.5, 0.9, 1.2, 99) == 2  # offline: sample count
    assert status_of(5.01, 0.9, 1.2, 500) == 1
    p = STATUS_POLICY
    assert (p.excellent_max_residual_pct, p.excellent_min_coverage) == (1.5, 0.6)
    assert p.excellent_max_hard_iron_sigma_uT == 1.0
    assert (p.good_max_residual_pct, p.good_min_coverage) == (5.0, 0.3)
    assert HealthSettings().min_coverage == p.good_min_coverage
    assert status_of(1.49, 0.61, 1.2, 500, StatusPolicy(excellent_max_residual_pct=1.0)) == 2


def test_bad_input():
    cal = HardSoftIron.identity()
    with pytest.raises(ValueError):
        quality_report(cal, np.zeros((5, 2)))
    with pytest.raises(ValueError, match="finite"):
        quality_report(cal, np.full((5, 3), np.nan))
    with pytest.raises(ValueError):
        quality_report(cal, np.ones((5, 3)), field_uT=-1.0)
    # NaN rows are ignored, not propagated
    H = np.vstack([50.0 * _dirs(np.random.default_rng(3), 100), [np.nan, 0, 0]])
    q = quality_report(cal, H)
    assert q.n_samples == 100 and np.isfinite(q.residual_pct)


def test_quality_dict_round_trip_and_validation():
    q = Quality(0.8, 0.9, 1.3, 3, 500, 49.5)
    assert Quality.from_dict(q.to_dict()) == q
    bad = q.to_dict() | {"status": 7}
    with pytest.raises(ValueError, match="status"):
        Quality.from_dict(bad)
    with pytest.raises(ValueError, match="lacks"):
        Quality.from_dict({"status": 1})
    with pytest.raises(ValueError, match="NaN"):
        Quality.from_dict(q.to_dict() | {"residual_pct": float("nan")})

"""Property tests: exact recovery of noise-free ellipsoids; buffer invariants."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calib.buffer import DirectionBuffer
from calib.fit import FitError, fit_ellipsoid
from calib.model import HardSoftIron

seeds = st.integers(min_value=0, max_value=2**32 - 1)


@settings(max_examples=25, deadline=None)
@given(seed=seeds, field=st.floats(20.0, 70.0), b_scale=st.floats(0.0, 100.0))
def test_noise_free_ellipsoid_is_recovered(seed, field, b_scale):
    rng = np.random.default_rng(seed)
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    axes = rng.uniform(0.6, 1.6, 3)
    Cinv = (q * axes) @ q.T  # symmetric positive definite distortion
    b = rng.uniform(-1, 1, 3) * b_scale
    u = rng.normal(size=(200, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    H = (field * u) @ Cinv.T + b
    res = fit_ellipsoid(H, normalize=field)
    np.testing.assert_allclose(res.calibration.b_uT, b, atol=1e-6 * (field + b_scale))
    np.testing.assert_allclose(res.calibration.C, np.linalg.inv(Cinv), atol=1e-7)
    assert res.residual_uT_rms < 1e-6 * field


@settings(max_examples=25, deadline=None)
@given(seed=seeds, n_bins=st.integers(1, 80), per_bin=st.integers(1, 6), n=st.integers(0, 400))
def test_buffer_invariants(seed, n_bins, per_bin, n):
    rng = np.random.default_rng(seed)
    buf = DirectionBuffer(n_bins=n_bins, per_bin=per_bin)
    c = rng.normal(size=3) * 10
    X = c + rng.normal(size=(n, 3)) * 40
    for x in X:
        buf.add(x, c)
    counts = buf.bin_counts()
    assert buf.count == counts.sum() == len(buf.samples()) <= n_bins * per_bin
    assert counts.max(initial=0) <= per_bin
    assert buf.coverage() == np.count_nonzero(counts) / n_bins
    # every kept sample is one that was added
    added = {tuple(x) for x in X}
    assert all(tuple(s) in added for s in buf.samples())
    before = buf.count
    buf.rebin(c + rng.normal(size=3))
    assert buf.count <= before and buf.bin_counts().max(initial=0) <= per_bin


def test_unit_normalisation_of_raw_counts_is_a_fit_error_not_a_crash():
    """Data in large raw units with 'unit' scale: det(C) below the model's bound -> FitError."""
    rng = np.random.default_rng(3)
    u = rng.normal(size=(100, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    with pytest.raises(FitError, match="singular"):  # det C = 5000^-3, below 1e-9
        fit_ellipsoid(5000.0 * u, normalize="unit")
    res = fit_ellipsoid(5000.0 * u, normalize="minor-axis")  # the same data, kept scale: fine
    assert isinstance(res.calibration, HardSoftIron)
    np.testing.assert_allclose(res.field_uT, 5000.0, rtol=1e-6)

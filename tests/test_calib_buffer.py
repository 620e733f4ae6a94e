"""DirectionBuffer: balanced storage of raw magnetometer samples over direction bins."""

from __future__ import annotations

import numpy as np
import pytest

from calib.buffer import DirectionBuffer, fibonacci_directions, nearest_bins


def _dirs(rng, n):
    u = rng.normal(size=(n, 3))
    return u / np.linalg.norm(u, axis=1)[:, None]


def test_fibonacci_directions_are_unit_and_spread():
    d = fibonacci_directions(100)
    assert d.shape == (100, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    np.testing.assert_allclose(d.mean(axis=0), 0.0, atol=0.02)
    # nearest-neighbour angles are all similar (near-uniform): within a factor 1.6
    cosang = d @ d.T
    np.fill_diagonal(cosang, -1.0)
    nn = np.degrees(np.arccos(cosang.max(axis=1)))
    assert nn.max() / nn.min() < 1.6
    with pytest.raises(ValueError):
        fibonacci_directions(0)


def test_add_puts_sample_in_bin_of_its_direction_from_centre():
    buf = DirectionBuffer(n_bins=50, per_bin=3)
    centre = np.array([10.0, -5.0, 2.0])
    for k in (0, 17, 49):
        raw = centre + 40.0 * buf.directions[k]
        assert buf.add(raw, centre)
        assert buf.bin_counts()[k] == 1
    assert buf.count == 3
    assert buf.coverage() == pytest.approx(3 / 50)
    got = buf.samples()
    assert got.shape == (3, 3)
    np.testing.assert_allclose(sorted(nearest_bins(got - centre, buf.directions)), [0, 17, 49])


def test_ring_keeps_newest_per_bin():
    buf = DirectionBuffer(n_bins=20, per_bin=4)
    d = buf.directions[5]
    for i in range(10):
        buf.add((30.0 + i) * d, np.zeros(3))
    assert buf.count == 4
    assert buf.coverage() == pytest.approx(1 / 20)
    radii = sorted(np.linalg.norm(buf.samples(), axis=1))
    np.testing.assert_allclose(radii, [36.0, 37.0, 38.0, 39.0])


def test_full_sphere_coverage_and_bounded_count():
    rng = np.random.default_rng(0)
    buf = DirectionBuffer(n_bins=100, per_bin=5)
    c = np.array([3.0, 4.0, -2.0])
    for x in c + 50.0 * _dirs(rng, 5000):
        buf.add(x, c)
    assert buf.coverage() == 1.0
    assert buf.count == 500
    assert buf.samples().shape == (500, 3)
    counts = buf.bin_counts()
    assert counts.min() == counts.max() == 5


def test_one_direction_does_not_flood():
    buf = DirectionBuffer(n_bins=100, per_bin=4)
    rng = np.random.default_rng(1)
    for _ in range(1000):
        buf.add(np.array([50.0, 0.0, 0.0]) + rng.normal(scale=0.2, size=3), np.zeros(3))
    assert buf.count <= 8  # one or two neighbouring bins
    assert buf.coverage() <= 0.02


def test_zero_direction_and_nonfinite():
    buf = DirectionBuffer()
    assert not buf.add(np.ones(3), np.ones(3))
    assert buf.count == 0
    with pytest.raises(ValueError, match="NaN"):
        buf.add(np.array([np.nan, 0, 0]), np.zeros(3))
    with pytest.raises(ValueError, match="NaN"):
        buf.add(np.array([1.0, 0, 0]), np.array([np.inf, 0, 0]))
    assert buf.count == 0
    with pytest.raises(ValueError):
        DirectionBuffer(n_bins=0)


def test_clear():
    buf = DirectionBuffer(n_bins=10, per_bin=2)
    for k in range(10):
        buf.add(buf.directions[k], np.zeros(3))
    assert buf.count == 10
    buf.clear()
    assert buf.count == 0 and buf.coverage() == 0.0 and buf.samples().shape == (0, 3)
    buf.add(buf.directions[3], np.zeros(3))
    assert buf.count == 1


def test_rebin_matches_adding_with_new_centre():
    """After rebin, the buffer equals one built by adding the kept samples with the new centre."""
    rng = np.random.default_rng(2)
    true_c = np.array([20.0, -10.0, 15.0])
    raw = true_c + 45.0 * _dirs(rng, 600)
    buf = DirectionBuffer(n_bins=60, per_bin=3)
    for x in raw:
        buf.add(x, np.zeros(3))  # wrong centre at first
    kept_before = buf.samples()
    buf.rebin(true_c)
    ref = DirectionBuffer(n_bins=60, per_bin=3)
    # the kept samples in their insertion order, added with the right centre
    order = {tuple(x): i for i, x in enumerate(raw)}
    for x in sorted(kept_before.tolist(), key=lambda v: order[tuple(v)]):
        ref.add(np.array(x), true_c)
    np.testing.assert_array_equal(buf.bin_counts(), ref.bin_counts())
    a = sorted(map(tuple, buf.samples()))
    b = sorted(map(tuple, ref.samples()))
    assert a == b
    assert buf.count == ref.count and buf.coverage() == ref.coverage()
    # new samples keep the ring semantics after a rebin: the oldest in the bin goes
    k = 7
    before = buf.bin_counts()[k]
    for i in range(5):
        buf.add(true_c + (50.0 + i) * buf.directions[k], true_c)
    assert buf.bin_counts()[k] == 3
    assert buf.count == ref.count - before + 3


def test_rebin_rejects_nonfinite_centre():
    buf = DirectionBuffer()
    with pytest.raises(ValueError):
        buf.rebin(np.array([np.nan, 0.0, 0.0]))

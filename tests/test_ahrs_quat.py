"""The quaternion helpers (ahrs.quat) against their definitions: Hamilton, scalar first,
body to world, ZYX Euler angles."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ahrs.quat import (
    cross3,
    euler_deg_to_quat,
    quat_conj,
    quat_from_rotvec,
    quat_mul,
    quat_mul_exp,
    quat_normalize,
    quat_to_euler_deg,
    quat_to_rotmat,
    quat_to_rotvec,
    rotmat_to_quat,
    skew,
)


def _random_quat(rng) -> np.ndarray:
    return quat_normalize(rng.normal(size=4))


@pytest.mark.parametrize("seed", range(5))
def test_product_composes_rotations_and_rotmat_round_trips(seed):
    rng = np.random.default_rng(seed)
    p, q = _random_quat(rng), _random_quat(rng)
    np.testing.assert_allclose(quat_to_rotmat(quat_mul(p, q)), quat_to_rotmat(p) @ quat_to_rotmat(q), atol=1e-12)
    R = quat_to_rotmat(p)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(rotmat_to_quat(R), p, atol=1e-12)
    np.testing.assert_allclose(quat_mul(p, quat_conj(p)), [1.0, 0.0, 0.0, 0.0], atol=1e-12)


def test_a_yaw_of_90_deg_turns_body_forward_to_world_east():
    q = euler_deg_to_quat(90.0, 0.0, 0.0)
    np.testing.assert_allclose(quat_to_rotmat(q) @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)
    # a pitch up of 30 deg lifts the nose: forward gets a negative (up) NED z component
    q = euler_deg_to_quat(0.0, 30.0, 0.0)
    assert (quat_to_rotmat(q) @ [1.0, 0.0, 0.0])[2] == pytest.approx(-0.5)


@pytest.mark.parametrize("seed", range(5))
def test_euler_and_rotvec_round_trip(seed):
    rng = np.random.default_rng(seed)
    ypr = (rng.uniform(-179, 179), rng.uniform(-85, 85), rng.uniform(-179, 179))
    np.testing.assert_allclose(quat_to_euler_deg(euler_deg_to_quat(*ypr)), ypr, atol=1e-9)
    theta = rng.normal(size=3)
    theta *= rng.uniform(0.0, 3.0) / np.linalg.norm(theta)
    np.testing.assert_allclose(quat_to_rotvec(quat_from_rotvec(theta)), theta, atol=1e-12)


@pytest.mark.parametrize("seed", range(5))
def test_the_hot_path_kernels_match_the_general_forms(seed):
    rng = np.random.default_rng(seed)
    q = _random_quat(rng)
    for theta in (rng.normal(size=3) * 0.3, rng.normal(size=3) * 1e-10):
        np.testing.assert_allclose(quat_mul_exp(q, theta), quat_normalize(quat_mul(q, quat_from_rotvec(theta))),
                                   atol=1e-14)
    a, b = rng.normal(size=3), rng.normal(size=3)
    np.testing.assert_allclose(cross3(a, b), np.cross(a, b), atol=1e-14)
    np.testing.assert_allclose(skew(a) @ b, np.cross(a, b), atol=1e-14)


def test_a_zero_quaternion_cannot_be_normalised():
    with pytest.raises(ValueError):
        quat_normalize(np.zeros(4))
    with pytest.raises(ValueError):
        quat_normalize(np.array([math.nan, 0.0, 0.0, 1.0]))

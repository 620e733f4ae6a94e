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
    quat_conj_array,
    quat_exp_array,
    quat_log_array,
    quat_mul_array,
    quat_normalize_array,
    quat_prefix_mul,
    quat_to_euler_deg_array,
    quat_to_rotmat_array,
    quat_to_rotvec,
    quat_yaw_array,
    rotate,
    rotate_array,
    rotmat_to_quat,
    rotmat_transpose_apply,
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


# ---------------------------------------------------------------------- array versions
def _quats(rng, shape) -> np.ndarray:
    q = rng.normal(size=shape + (4,))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _each(shape):
    return list(np.ndindex(*shape))


@pytest.mark.parametrize("shape", [(7,), (3, 5)])
def test_array_versions_agree_with_the_scalar_kernels(shape):
    rng = np.random.default_rng(11)
    p, q = _quats(rng, shape), _quats(rng, shape)
    v = rng.normal(size=shape + (3,))
    theta = rng.normal(size=shape + (3,))
    pq = quat_mul_array(p, q)
    R = quat_to_rotmat_array(q)
    e = quat_exp_array(theta)
    assert pq.shape == shape + (4,) and R.shape == shape + (3, 3) and e.shape == shape + (4,)
    for i in _each(shape):
        np.testing.assert_allclose(pq[i], quat_mul(p[i], q[i]), rtol=0, atol=1e-15)
        np.testing.assert_array_equal(quat_conj_array(q)[i], quat_conj(q[i]))
        np.testing.assert_allclose(quat_normalize_array(3.0 * q)[i], quat_normalize(3.0 * q[i]), atol=1e-15)
        np.testing.assert_allclose(R[i], quat_to_rotmat(q[i]), atol=1e-15)
        np.testing.assert_allclose(rotate_array(q, v)[i], rotate(q[i], v[i]), atol=1e-14)
        np.testing.assert_allclose(e[i], quat_from_rotvec(theta[i]), atol=1e-15)
        np.testing.assert_allclose(quat_log_array(q)[i], quat_to_rotvec(q[i]), atol=1e-13)
        np.testing.assert_allclose(quat_to_euler_deg_array(q)[i], quat_to_euler_deg(q[i]), atol=1e-12)
        assert quat_yaw_array(q)[i] == pytest.approx(math.radians(quat_to_euler_deg(q[i])[0]), abs=1e-13)


def test_array_versions_broadcast_over_leading_axes():
    rng = np.random.default_rng(12)
    q = _quats(rng, (6,))
    one = euler_deg_to_quat(90.0, 0.0, 0.0)
    left = quat_mul_array(one, q)  # (4,) with (6, 4)
    for k in range(6):
        np.testing.assert_allclose(left[k], quat_mul(one, q[k]), atol=1e-15)
    v = np.array([1.0, 0.0, 0.0])
    np.testing.assert_allclose(rotate_array(np.broadcast_to(one, (6, 4)), v), np.tile([0.0, 1.0, 0.0], (6, 1)),
                               atol=1e-15)
    R = quat_to_rotmat_array(q)
    w = rng.normal(size=(6, 3))
    np.testing.assert_allclose(rotmat_transpose_apply(R, w), np.einsum("nji,nj->ni", R, w))
    np.testing.assert_allclose(rotmat_transpose_apply(R, v), np.stack([Rk.T @ v for Rk in R]))


def test_array_small_angles_and_prefix_products():
    tiny = np.array([[1e-9, -2e-9, 0.5e-9], [0.0, 0.0, 0.0]])
    e = quat_exp_array(tiny)
    np.testing.assert_allclose(np.linalg.norm(e, axis=1), 1.0, atol=1e-15)
    np.testing.assert_allclose(e[0, 1:], 0.5 * tiny[0], rtol=1e-12)
    np.testing.assert_allclose(quat_log_array(e), tiny, atol=1e-20)
    # the log takes the shorter way: q and -q give the same rotation vector
    q = _quats(np.random.default_rng(13), (4,))
    np.testing.assert_allclose(quat_log_array(-q), quat_log_array(q), atol=1e-15)
    dq = quat_exp_array(np.random.default_rng(14).normal(scale=0.1, size=(37, 3)))
    P = quat_prefix_mul(dq)
    acc = np.array([1.0, 0.0, 0.0, 0.0])
    for k in range(37):
        acc = quat_mul(acc, dq[k])
        np.testing.assert_allclose(P[k], acc, atol=1e-14)


def test_a_heading_is_in_0_360_and_never_prints_as_360():
    """Issue 10, item 8: heading_deg could print 360 (a tiny negative yaw, or 359.9999999999
    printed to 9 digits)."""
    from ahrs.quat import heading_deg

    for a in (-1e-15, -1e-12, 359.9999999999, 720.0, -360.0, 0.0):
        h = heading_deg(a)
        assert 0.0 <= h < 360.0 and f"{h:.9g}" != "360"
    assert heading_deg(-90.0) == 270.0 and heading_deg(450.0) == 90.0

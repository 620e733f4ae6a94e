"""Jacobians of the EKF measurement and process models against finite differences,
at random states (PX4 checks its generated Jacobians the same way)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ahrs.index import IDX
from ahrs.models import accel_rows, attitude_transition, mag_rows
from ahrs.quat import quat_from_rotvec, quat_mul, quat_normalize, quat_to_rotmat
from calib.model import sym6_to_mat

G = 9.80665


def _random_state(rng):
    q = quat_normalize(rng.normal(size=4))
    A = rng.normal(scale=0.1, size=(3, 3))
    D = np.eye(3) + 0.5 * (A + A.T)
    b = rng.normal(scale=30.0, size=3)
    dip = math.radians(rng.uniform(-80, 80))
    return q, D, b, dip


def _perturbed(q, D, b, dip, dx):
    q2 = quat_mul(q, quat_from_rotvec(dx[IDX.attitude]))
    D2 = D + sym6_to_mat(dx[IDX.soft_iron])
    b2 = b + dx[IDX.hard_iron]
    return q2, D2, b2, dip + float(dx[IDX.field_dip][0])


def _mag_true(q, D, b, dip, F):
    Rt = quat_to_rotmat(q).T
    return D @ (Rt @ np.array([F * math.cos(dip), 0.0, F * math.sin(dip)])) + b


def _accel_true(q):
    return quat_to_rotmat(q).T @ np.array([0.0, 0.0, -G])


@pytest.mark.parametrize("seed", range(8))
def test_mag_jacobian_matches_finite_differences(seed):
    rng = np.random.default_rng(seed)
    q, D, b, dip = _random_state(rng)
    F = 48.0
    H = np.zeros((3, IDX.dim))
    h = mag_rows(quat_to_rotmat(q).T, D, b, F, dip, H)
    assert np.allclose(h, _mag_true(q, D, b, dip, F))
    eps = 1e-6
    J = np.zeros((3, IDX.dim))
    for k in range(IDX.dim):
        dx = np.zeros(IDX.dim)
        dx[k] = eps
        hp = _mag_true(*_perturbed(q, D, b, dip, dx), F)
        hm = _mag_true(*_perturbed(q, D, b, dip, -dx), F)
        J[:, k] = (hp - hm) / (2 * eps)
    np.testing.assert_allclose(H, J, atol=1e-5, rtol=1e-6)
    # gyro bias does not enter the measurement
    assert np.all(H[:, IDX.gyro_bias] == 0.0)


@pytest.mark.parametrize("seed", range(8))
def test_accel_jacobian_matches_finite_differences(seed):
    rng = np.random.default_rng(100 + seed)
    q, D, b, dip = _random_state(rng)
    H = np.zeros((3, IDX.dim))
    h = accel_rows(quat_to_rotmat(q).T, G, H)
    assert np.allclose(h, _accel_true(q))
    eps = 1e-6
    for k in range(IDX.dim):
        dx = np.zeros(IDX.dim)
        dx[k] = eps
        hp = _accel_true(_perturbed(q, D, b, dip, dx)[0])
        hm = _accel_true(_perturbed(q, D, b, dip, -dx)[0])
        np.testing.assert_allclose(H[:, k], (hp - hm) / (2 * eps), atol=1e-6)


def test_heading_only_mag_jacobian_keeps_only_rotation_about_down():
    rng = np.random.default_rng(7)
    q, D, b, dip = _random_state(rng)
    Rt = quat_to_rotmat(q).T
    H = np.zeros((3, IDX.dim))
    mag_rows(Rt, D, b, 50.0, dip, H, tilt_coupling=False)
    down = Rt[:, 2]
    tilt_axis = np.cross(down, rng.normal(size=3))
    assert np.allclose(H[:, IDX.attitude] @ tilt_axis, 0.0, atol=1e-9)
    Hfull = np.zeros((3, IDX.dim))
    mag_rows(Rt, D, b, 50.0, dip, Hfull, tilt_coupling=True)
    np.testing.assert_allclose(H[:, IDX.attitude] @ down, Hfull[:, IDX.attitude] @ down)


@pytest.mark.parametrize("seed", range(5))
def test_attitude_transition_matches_error_propagation(seed):
    """Propagate a small attitude error through one step numerically and compare."""
    rng = np.random.default_rng(200 + seed)
    q = quat_normalize(rng.normal(size=4))
    w = rng.normal(scale=1.5, size=3)
    dt = 0.005
    dtheta = rng.normal(scale=1e-5, size=3)
    q_true = quat_mul(q, quat_from_rotvec(dtheta))
    q1 = quat_mul(q, quat_from_rotvec(w * dt))
    q1_true = quat_mul(q_true, quat_from_rotvec(w * dt))
    err = quat_mul(np.array([q1[0], -q1[1], -q1[2], -q1[3]]), q1_true)
    err_vec = 2.0 * err[1:] * np.sign(err[0])
    np.testing.assert_allclose(attitude_transition(w * dt) @ dtheta, err_vec, rtol=2e-3, atol=1e-12)

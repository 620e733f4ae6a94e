"""Measurement and process models of the error-state EKF, with their Jacobians.

Attitude error convention: the true attitude is ``q = q_nom * exp(dtheta)`` (a rotation
in the body frame), so a world vector seen in the body is
``R(q)^T v = (I - [dtheta]x) R_nom^T v``, and ``d(R^T v)/d(dtheta) = [R_nom^T v]x``.
Reference: J. Sola, "Quaternion kinematics for the error-state Kalman filter",
arXiv:1711.02508, sections 6 and 7 (right/local error).

Magnetometer: raw reading ``H = D R^T m_w + b`` with ``D = C^-1`` (symmetric) so the
VectorNav model ``M = C (H - b)`` holds; linear in ``D`` and ``b``.
Accelerometer: specific force ``a = R^T g_w`` with ``g_w = [0, 0, -g]`` when there is no
linear acceleration (NED, at rest reads ``[0, 0, -g]`` level).

Every Jacobian here is checked against finite differences in ``tests/test_ahrs_models.py``.
"""

from __future__ import annotations

import numpy as np

from ahrs.index import IDX
from ahrs.quat import skew

__all__ = ["accel_model", "mag_model", "soft_iron_jacobian", "attitude_transition"]


def accel_model(Rt: np.ndarray, gravity_m_s2: float) -> tuple[np.ndarray, np.ndarray]:
    """Predicted specific force and its Jacobian (3 x dim) w.r.t. the error state.

    ``Rt`` is ``R(q_nom)^T`` (world to body).
    """
    h = Rt[:, 2] * (-gravity_m_s2)
    H = np.zeros((3, IDX.dim))
    H[:, IDX.attitude] = skew(h)
    return h, H


def soft_iron_jacobian(m_body: np.ndarray) -> np.ndarray:
    """d(D m)/d(sym6(D)) for the entry order (00, 11, 22, 01, 02, 12)."""
    m0, m1, m2 = float(m_body[0]), float(m_body[1]), float(m_body[2])
    return np.array(
        [
            [m0, 0.0, 0.0, m1, m2, 0.0],
            [0.0, m1, 0.0, m0, 0.0, m2],
            [0.0, 0.0, m2, 0.0, m0, m1],
        ]
    )


def mag_model(
    Rt: np.ndarray, D: np.ndarray, b_uT: np.ndarray, field_world_uT: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Predicted raw magnetometer reading, its Jacobian (3 x dim), and the body field.

    ``H = D R^T m_w + b``.
    """
    m_body = Rt @ field_world_uT
    h = D @ m_body + b_uT
    H = np.zeros((3, IDX.dim))
    H[:, IDX.attitude] = D @ skew(m_body)
    H[:, IDX.hard_iron] = np.eye(3)
    H[:, IDX.soft_iron] = soft_iron_jacobian(m_body)
    return h, H, m_body


def attitude_transition(omega_dt: np.ndarray) -> np.ndarray:
    """Error-state transition of the attitude block over one step: ``exp(-[w dt]x)``.

    (Sola eq. 269, right error.) Returned as a 3x3 rotation matrix (Rodrigues).
    """
    angle = float(np.linalg.norm(omega_dt))
    K = skew(omega_dt)
    if angle < 1e-8:
        return np.eye(3) - K
    Kn = K / angle
    return np.eye(3) - np.sin(angle) * Kn + (1.0 - np.cos(angle)) * (Kn @ Kn)

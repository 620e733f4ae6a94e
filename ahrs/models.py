"""Measurement and process models of the error-state EKF, with their Jacobians.

Attitude error convention: the true attitude is ``q = q_nom * exp(dtheta)`` (a rotation
in the body frame), so a world vector seen in the body is
``R(q)^T v = (I - [dtheta]x) R_nom^T v``, and ``d(R^T v)/d(dtheta) = [R_nom^T v]x``.
Reference: J. Sola, "Quaternion kinematics for the error-state Kalman filter",
arXiv:1711.02508, sections 6 and 7 (right/local error).

Magnetometer: raw reading ``H = D R^T m_w(dip) + b`` with ``D = C^-1`` (symmetric) so the
VectorNav model ``M = C (H - b)`` holds; linear in ``D`` and ``b``;
``m_w = F [cos(dip), 0, sin(dip)]`` in magnetic-north NED.
Accelerometer: specific force ``a = R^T g_w`` with ``g_w = [0, 0, -g]`` when there is no
linear acceleration (NED, at rest reads ``[0, 0, -g]`` level).

The filter fills its measurement rows with these functions; every Jacobian here is
checked against finite differences of the nonlinear models in ``tests/test_ahrs_models.py``.
"""

from __future__ import annotations

import math

import numpy as np

from ahrs.index import IDX
from ahrs.quat import skew

__all__ = ["accel_rows", "mag_rows", "soft_iron_jacobian", "attitude_transition"]

_I3 = np.eye(3)


def accel_rows(Rt: np.ndarray, gravity_m_s2: float, H: np.ndarray) -> np.ndarray:
    """Predicted specific force; fills ``H`` (3 x dim, zeroed by the caller).

    ``Rt`` is ``R(q_nom)^T`` (world to body).
    """
    h = Rt[:, 2] * (-gravity_m_s2)
    H[:, IDX.attitude] = skew(h)
    return h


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


def mag_rows(
    Rt: np.ndarray,
    D: np.ndarray,
    b_uT: np.ndarray,
    strength_uT: float,
    dip_rad: float,
    H: np.ndarray,
    tilt_coupling: bool = True,
) -> np.ndarray:
    """Predicted raw magnetometer reading ``D R^T m_w + b``; fills ``H`` (3 x dim).

    With ``tilt_coupling`` False the attitude block keeps only the heading part (the
    error about world down), so the magnetometer cannot tilt the estimate.
    """
    sd, cd = math.sin(dip_rad), math.cos(dip_rad)
    m_world = np.array([strength_uT * cd, 0.0, strength_uT * sd])
    m_body = Rt @ m_world
    Ha = D @ skew(m_body)
    if not tilt_coupling:
        down = Rt[:, 2]
        Ha = np.outer(Ha @ down, down)
    H[:, IDX.attitude] = Ha
    H[:, IDX.hard_iron] = _I3
    H[:, IDX.soft_iron] = soft_iron_jacobian(m_body)
    H[:, IDX.field_dip] = (D @ (Rt @ np.array([-strength_uT * sd, 0.0, strength_uT * cd])))[:, None]
    return D @ m_body + b_uT


def attitude_transition(omega_dt: np.ndarray) -> np.ndarray:
    """First-order error-state transition of the attitude block, ``I - [w dt]x``.

    (Sola eq. 269, right error; the exact form is ``exp(-[w dt]x)``; per step the angle
    is small, so the first order keeps the covariance to ~1e-4 relative.)
    """
    return _I3 - skew(omega_dt)

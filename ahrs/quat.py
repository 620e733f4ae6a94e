"""Quaternion and rotation helpers.

Conventions (project-wide): Hamilton quaternions, scalar first ``[w, x, y, z]``,
rotating body (FRD) vectors into the world (NED) frame: ``v_world = R(q) @ v_body``.
Euler angles are the aerospace ZYX sequence (yaw about z, then pitch about y, then roll
about x), the same as VectorNav's yaw/pitch/roll.

Reference: J. Sola, "Quaternion kinematics for the error-state Kalman filter", 2017,
arXiv:1711.02508 (sections 1-4).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "quat_mul",
    "quat_conj",
    "quat_normalize",
    "quat_to_rotmat",
    "rotmat_to_quat",
    "quat_from_rotvec",
    "quat_to_rotvec",
    "quat_to_euler_deg",
    "euler_deg_to_quat",
    "skew",
    "cross3",
    "rotate",
]


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrix: ``skew(a) @ b == np.cross(a, b)``."""
    x, y, z = float(v[0]), float(v[1]), float(v[2])
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.cross(a, b)`` of two 3-vectors in float arithmetic (the hot path: numpy's
    general cross costs ten times as much on one pair)."""
    a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
    b0, b1, b2 = float(b[0]), float(b[1]), float(b[2])
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def quat_mul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product ``p * q`` (apply q first, then p, when rotating vectors)."""
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return np.array(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ]
    )


def quat_conj(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternion with non-negative scalar part (one of the two equal rotations)."""
    n = math.sqrt(float(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]))
    if not n > 0.0 or not math.isfinite(n):
        raise ValueError(f"cannot normalise quaternion {q!r}")
    q = np.asarray(q, dtype=float) / n
    return -q if q[0] < 0.0 else q


def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    """Rotation matrix R with ``v_world = R @ v_body`` for body-to-world ``q``."""
    w, x, y, z = float(q[0]), float(q[1]), float(q[2]), float(q[3])
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """Inverse of :func:`quat_to_rotmat` (Shepperd's method), scalar part >= 0."""
    R = np.asarray(R, dtype=float)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    return quat_normalize(np.array(q))


def quat_from_rotvec(theta: np.ndarray) -> np.ndarray:
    """Exponential map: rotation vector (rad) to unit quaternion."""
    tx, ty, tz = float(theta[0]), float(theta[1]), float(theta[2])
    angle = math.sqrt(tx * tx + ty * ty + tz * tz)
    if angle < 1e-9:
        # second-order series keeps unit norm to double precision for tiny angles
        return np.array([1.0 - angle * angle / 8.0, 0.5 * tx, 0.5 * ty, 0.5 * tz])
    s = math.sin(0.5 * angle) / angle
    return np.array([math.cos(0.5 * angle), s * tx, s * ty, s * tz])


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    """Logarithmic map: unit quaternion to rotation vector (rad), angle in [0, pi]."""
    q = quat_normalize(q)
    v = q[1:]
    sn = float(np.linalg.norm(v))
    if sn < 1e-12:
        return 2.0 * v
    angle = 2.0 * math.atan2(sn, float(q[0]))
    return v * (angle / sn)


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate body vector v into the world: ``R(q) @ v``."""
    return quat_to_rotmat(q) @ v


def quat_to_euler_deg(q: np.ndarray) -> tuple[float, float, float]:
    """(yaw, pitch, roll) in degrees, ZYX aerospace sequence; yaw in (-180, 180]."""
    w, x, y, z = float(q[0]), float(q[1]), float(q[2]), float(q[3])
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    sp = max(-1.0, min(1.0, 2 * (w * y - z * x)))
    pitch = math.asin(sp)
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    return math.degrees(yaw), math.degrees(pitch), math.degrees(roll)


def euler_deg_to_quat(yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """Inverse of :func:`quat_to_euler_deg`."""
    cy, sy = math.cos(math.radians(yaw_deg) / 2), math.sin(math.radians(yaw_deg) / 2)
    cp, sp = math.cos(math.radians(pitch_deg) / 2), math.sin(math.radians(pitch_deg) / 2)
    cr, sr = math.cos(math.radians(roll_deg) / 2), math.sin(math.radians(roll_deg) / 2)
    return quat_normalize(
        np.array(
            [
                cr * cp * cy + sr * sp * sy,
                sr * cp * cy - cr * sp * sy,
                cr * sp * cy + sr * cp * sy,
                cr * cp * sy - sr * sp * cy,
            ]
        )
    )


def quat_mul_exp(q: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """``normalize(q * exp(theta))`` in one pass of float arithmetic (the filter's hot path:
    gyro integration and error injection), scalar part kept >= 0."""
    tx, ty, tz = float(theta[0]), float(theta[1]), float(theta[2])
    a2 = tx * tx + ty * ty + tz * tz
    if a2 < 1e-18:
        dw, s = 1.0 - a2 / 8.0, 0.5
    else:
        angle = math.sqrt(a2)
        dw, s = math.cos(0.5 * angle), math.sin(0.5 * angle) / angle
    dx, dy, dz = s * tx, s * ty, s * tz
    pw, px, py, pz = float(q[0]), float(q[1]), float(q[2]), float(q[3])
    w = pw * dw - px * dx - py * dy - pz * dz
    x = pw * dx + px * dw + py * dz - pz * dy
    y = pw * dy - px * dz + py * dw + pz * dx
    z = pw * dz + px * dy - py * dx + pz * dw
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0.0:
        n = -n
    return np.array([w / n, x / n, y / n, z / n])

"""Vectorised quaternion helpers of the simulator (same conventions as :mod:`ahrs.quat`:
Hamilton ``[w, x, y, z]``, body to world; arrays with the sample on the first axis)."""

from __future__ import annotations

import numpy as np

CONJ = np.array([1.0, -1.0, -1.0, -1.0])  # q * CONJ is the conjugate of q


def qmul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product of (..., 4) arrays (broadcasting)."""
    pw, px, py, pz = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    qw, qx, qy, qz = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        axis=-1,
    )


def qexp(theta: np.ndarray) -> np.ndarray:
    """Exponential map of (N, 3) rotation vectors to unit quaternions (N, 4)."""
    angle = np.linalg.norm(theta, axis=-1)
    half = 0.5 * angle
    small = angle < 1e-6
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.where(small, 0.5 - angle * angle / 48.0, np.sin(half) / np.where(small, 1.0, angle))
    return np.concatenate([np.cos(half)[:, None], s[:, None] * theta], axis=1)


def qlog(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (N, 3) of unit quaternions (N, 4), the shorter way round."""
    q = q * np.where(q[:, :1] < 0.0, -1.0, 1.0)
    vn = np.linalg.norm(q[:, 1:], axis=1)
    small = vn < 1e-9
    with np.errstate(invalid="ignore", divide="ignore"):
        k = np.where(small, 2.0 / np.maximum(q[:, 0], 1e-300), 2.0 * np.arctan2(vn, q[:, 0]) / np.where(small, 1.0, vn))
    return k[:, None] * q[:, 1:]


def prefix_qmul(dq: np.ndarray) -> np.ndarray:
    """Inclusive prefix products ``P[k] = dq[0] * dq[1] * ... * dq[k]`` (Hillis-Steele scan)."""
    P = dq.copy()
    off = 1
    while off < P.shape[0]:
        P[off:] = qmul(P[:-off], P[off:])
        off *= 2
    return P


def qnormalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternions with ``w >= 0``."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0.0, -q, q)


def rotmats(q: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotation matrices of (N, 4) body-to-world quaternions."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    R = np.empty((q.shape[0], 3, 3))
    R[:, 0, 0] = 1 - 2 * (y * y + z * z)
    R[:, 0, 1] = 2 * (x * y - w * z)
    R[:, 0, 2] = 2 * (x * z + w * y)
    R[:, 1, 0] = 2 * (x * y + w * z)
    R[:, 1, 1] = 1 - 2 * (x * x + z * z)
    R[:, 1, 2] = 2 * (y * z - w * x)
    R[:, 2, 0] = 2 * (x * z - w * y)
    R[:, 2, 1] = 2 * (y * z + w * x)
    R[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def to_body(R: np.ndarray, v_world: np.ndarray) -> np.ndarray:
    """``R^T v`` for (N, 3, 3) R and (N, 3) or (3,) v."""
    if v_world.ndim == 1:
        return np.einsum("nji,j->ni", R, v_world)
    return np.einsum("nji,nj->ni", R, v_world)


def yaw(q: np.ndarray) -> np.ndarray:
    """ZYX yaw (rad) of (N, 4) quaternions."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))

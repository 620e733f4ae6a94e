"""Quaternion and rotation helpers.

Conventions (project-wide): Hamilton quaternions, scalar first ``[w, x, y, z]``,
rotating body (FRD) vectors into the world (NED) frame: ``v_world = R(q) @ v_body``.
Euler angles are the aerospace ZYX sequence (yaw about z, then pitch about y, then roll
about x), the same as VectorNav's yaw/pitch/roll.

Two kinds of function live here, on the same conventions:

* **scalar kernels** (``quat_mul``, ``quat_to_rotmat``, ``quat_mul_exp``...) on one
  quaternion or vector in float arithmetic, for the filter's hot path (no numpy call
  overhead per element). Those with the suffix ``_floats`` take and return plain
  sequences of floats (tuples), without any array: the filter's per-sample path keeps
  its quaternion as a tuple (building a small array costs as much as the arithmetic).
  The array kernels of the same name wrap them, so each formula is written once;
* **array versions** (suffix ``_array``; ``quat_prefix_mul``) on ``(..., 4)`` quaternions and
  ``(..., 3)`` vectors with numpy broadcasting over the leading axes, for the simulator, the
  sinks, the benchmarks and the tests. They agree with the scalar kernels to rounding
  (``tests/test_ahrs_quat.py``); their exact formulas are those the simulator has always
  used, so its output is bit for bit what it was.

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
    "heading_deg",
    "rotate",
    "quat_mul_exp",
    "quat_mul_floats",
    "quat_normalize_floats",
    "quat_to_rotmat_floats",
    "quat_mul_exp_floats",
    "quat_to_euler_deg_floats",
    "rotmat_floats_to_euler_deg",
    "QUAT_CONJ_SIGNS",
    "quat_mul_array",
    "quat_conj_array",
    "quat_normalize_array",
    "quat_exp_array",
    "quat_log_array",
    "quat_prefix_mul",
    "quat_to_rotmat_array",
    "rotate_array",
    "rotmat_transpose_apply",
    "quat_yaw_array",
    "quat_to_euler_deg_array",
]


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrix: ``skew(a) @ b == np.cross(a, b)``."""
    x, y, z = float(v[0]), float(v[1]), float(v[2])
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def heading_deg(angle_deg: float) -> float:
    """An angle as a heading in [0, 360) degrees (``x % 360`` gives 360.0 for a tiny
    negative ``x``; so does printing 359.9999999999 to 9 digits, hence the margin)."""
    h = angle_deg % 360.0
    return 0.0 if h >= 360.0 - 1e-9 else h


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.cross(a, b)`` of two 3-vectors in float arithmetic (the hot path: numpy's
    general cross costs ten times as much on one pair)."""
    a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
    b0, b1, b2 = float(b[0]), float(b[1]), float(b[2])
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def quat_mul_floats(p, q) -> tuple[float, float, float, float]:
    """Hamilton product ``p * q`` of two 4-sequences, as a tuple."""
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return (
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    )


def quat_mul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product ``p * q`` (apply q first, then p, when rotating vectors)."""
    return np.array(quat_mul_floats(p, q))


def quat_conj(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


def quat_normalize_floats(q) -> tuple[float, float, float, float]:
    """:func:`quat_normalize` of a 4-sequence of floats, as a tuple."""
    w, x, y, z = q
    n = math.sqrt(float(w * w + x * x + y * y + z * z))
    if not n > 0.0 or not math.isfinite(n):
        raise ValueError(f"cannot normalise quaternion {q!r}")
    w, x, y, z = float(w) / n, float(x) / n, float(y) / n, float(z) / n
    return (-w, -x, -y, -z) if w < 0.0 else (w, x, y, z)


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternion with non-negative scalar part (one of the two equal rotations)."""
    n = math.sqrt(float(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]))
    if not n > 0.0 or not math.isfinite(n):
        raise ValueError(f"cannot normalise quaternion {q!r}")
    q = np.asarray(q, dtype=float) / n
    return -q if q[0] < 0.0 else q


def quat_to_rotmat_floats(q) -> tuple[float, float, float, float, float, float, float, float, float]:
    """The entries of :func:`quat_to_rotmat` row by row (9 floats) of a 4-sequence of floats."""
    w, x, y, z = q
    return (
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    )


def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    """Rotation matrix R with ``v_world = R @ v_body`` for body-to-world ``q``."""
    r = quat_to_rotmat_floats((float(q[0]), float(q[1]), float(q[2]), float(q[3])))
    return np.array(((r[0], r[1], r[2]), (r[3], r[4], r[5]), (r[6], r[7], r[8])))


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


def quat_to_euler_deg_floats(q) -> tuple[float, float, float]:
    """:func:`quat_to_euler_deg` of a 4-sequence of floats."""
    w, x, y, z = q
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    sp = 2 * (w * y - z * x)
    sp = sp if sp < 1.0 else 1.0  # clipped to [-1, 1] (min and max, NaN to 1, without their calls)
    pitch = math.asin(sp if sp > -1.0 else -1.0)
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    return math.degrees(yaw), math.degrees(pitch), math.degrees(roll)


def rotmat_floats_to_euler_deg(r) -> tuple[float, float, float]:
    """:func:`quat_to_euler_deg_floats` of ``q`` from ``r = quat_to_rotmat_floats(q)``, the
    same numbers (its terms are entries of R: yaw from R10 and R00, pitch from -R20, roll
    from R21 and R22), for a caller that has R already (pitch's 0 - R20: an exact zero is
    +0.0 as in the quaternion form)."""
    sp = 0.0 - r[6]
    sp = sp if sp < 1.0 else 1.0
    pitch = math.asin(sp if sp > -1.0 else -1.0)
    return math.degrees(math.atan2(r[3], r[0])), math.degrees(pitch), math.degrees(math.atan2(r[7], r[8]))


def quat_to_euler_deg(q: np.ndarray) -> tuple[float, float, float]:
    """(yaw, pitch, roll) in degrees, ZYX aerospace sequence; yaw in (-180, 180]."""
    return quat_to_euler_deg_floats((float(q[0]), float(q[1]), float(q[2]), float(q[3])))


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


def quat_mul_exp_floats(q, tx: float, ty: float, tz: float) -> tuple[float, float, float, float]:
    """``normalize(q * exp(theta))`` of a 4-sequence ``q`` and the rotation vector
    ``theta = (tx, ty, tz)`` (rad) in one pass of float arithmetic, as a tuple, scalar part
    kept >= 0 (the filter's hot path: gyro integration and error injection)."""
    a2 = tx * tx + ty * ty + tz * tz
    if a2 < 1e-18:
        dw, s = 1.0 - a2 / 8.0, 0.5
    else:
        angle = math.sqrt(a2)
        dw, s = math.cos(0.5 * angle), math.sin(0.5 * angle) / angle
    dx, dy, dz = s * tx, s * ty, s * tz
    pw, px, py, pz = q
    w = pw * dw - px * dx - py * dy - pz * dz
    x = pw * dx + px * dw + py * dz - pz * dy
    y = pw * dy - px * dz + py * dw + pz * dx
    z = pw * dz + px * dy - py * dx + pz * dw
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0.0:
        n = -n
    return (w / n, x / n, y / n, z / n)


def quat_mul_exp(q: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """``normalize(q * exp(theta))`` (:func:`quat_mul_exp_floats` on arrays), scalar part >= 0."""
    return np.array(quat_mul_exp_floats((float(q[0]), float(q[1]), float(q[2]), float(q[3])),
                                        float(theta[0]), float(theta[1]), float(theta[2])))


# ---------------------------------------------------------------------- array versions
#: ``q * QUAT_CONJ_SIGNS`` is the conjugate of ``q`` (any leading axes).
QUAT_CONJ_SIGNS = np.array([1.0, -1.0, -1.0, -1.0])


def quat_mul_array(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton products ``p * q`` of (..., 4) arrays, broadcasting over the leading axes."""
    p = np.asarray(p, dtype=float)
    q = np.asarray(q, dtype=float)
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


def quat_conj_array(q: np.ndarray) -> np.ndarray:
    """Conjugates of (..., 4) quaternions."""
    return np.asarray(q, dtype=float) * QUAT_CONJ_SIGNS


def quat_normalize_array(q: np.ndarray) -> np.ndarray:
    """Unit quaternions with ``w >= 0`` of (..., 4) arrays (no check for zero norm: the
    callers' quaternions are products of unit ones)."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0.0, -q, q)


# below this angle (rad) the exponential map's sin(a/2)/a is its series
_EXP_SERIES_RAD = 1e-6
# below this |vector part| the logarithmic map's angle/|v| is its limit 2/w
_LOG_SERIES = 1e-9


def quat_exp_array(theta: np.ndarray) -> np.ndarray:
    """Exponential map of (..., 3) rotation vectors (rad) to unit quaternions (..., 4)
    (the array version of :func:`quat_from_rotvec`)."""
    theta = np.asarray(theta, dtype=float)
    angle = np.linalg.norm(theta, axis=-1)
    half = 0.5 * angle
    small = angle < _EXP_SERIES_RAD
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.where(small, 0.5 - angle * angle / 48.0, np.sin(half) / np.where(small, 1.0, angle))
    return np.concatenate([np.cos(half)[..., None], s[..., None] * theta], axis=-1)


def quat_log_array(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) of unit quaternions (..., 4), the shorter way round (the
    array version of :func:`quat_to_rotvec`)."""
    q = np.asarray(q, dtype=float)
    q = q * np.where(q[..., :1] < 0.0, -1.0, 1.0)
    vn = np.linalg.norm(q[..., 1:], axis=-1)
    small = vn < _LOG_SERIES
    with np.errstate(invalid="ignore", divide="ignore"):
        k = np.where(small, 2.0 / np.maximum(q[..., 0], 1e-300),
                     2.0 * np.arctan2(vn, q[..., 0]) / np.where(small, 1.0, vn))
    return k[..., None] * q[..., 1:]


def quat_prefix_mul(dq: np.ndarray) -> np.ndarray:
    """Inclusive prefix products ``P[k] = dq[0] * dq[1] * ... * dq[k]`` along the first axis
    of (N, 4) quaternions (Hillis-Steele scan: log2(N) array products)."""
    P = np.array(dq, dtype=float)
    off = 1
    while off < P.shape[0]:
        P[off:] = quat_mul_array(P[:-off], P[off:])
        off *= 2
    return P


def quat_to_rotmat_array(q: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices ``R`` (``v_world = R @ v_body``) of (..., 4) body-to-world
    quaternions."""
    q = np.asarray(q, dtype=float)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def rotate_array(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Body vectors (..., 3) rotated into the world by unit quaternions (..., 4): ``R(q) v``.

    ``q v q*`` written as ``v + w t + u x t`` with ``u`` the vector part and ``t = 2 u x v``
    (the rotation of a vector by a quaternion expanded; Sola 2017), without forming R.
    """
    q = np.asarray(q, dtype=float)
    v = np.asarray(v, dtype=float)
    u = q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + q[..., :1] * t + np.cross(u, t)


def rotmat_transpose_apply(R: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``R^T v`` (world to body) for (N, 3, 3) ``R`` and (N, 3) or (3,) ``v``."""
    if v.ndim == 1:
        return np.einsum("nji,j->ni", R, v)
    return np.einsum("nji,nj->ni", R, v)


def quat_yaw_array(q: np.ndarray) -> np.ndarray:
    """ZYX yaw (rad, in (-pi, pi]) of (..., 4) quaternions."""
    q = np.asarray(q, dtype=float)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def quat_to_euler_deg_array(q: np.ndarray) -> np.ndarray:
    """(..., 3) of (yaw, pitch, roll) in degrees, ZYX aerospace sequence, of (..., 4)
    quaternions (the array version of :func:`quat_to_euler_deg`)."""
    q = np.asarray(q, dtype=float)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    return np.degrees(np.stack([yaw, pitch, roll], axis=-1))

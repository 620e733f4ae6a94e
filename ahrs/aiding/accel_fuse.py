"""Accelerometer fusion: the low-passed specific force and its measurement rows.

VQF's approach to linear acceleration: low-pass the specific force (time constant
``accel_lp_tau_s``) in an inertial frame propagated by the gyro alone, where motion
accelerations (and the centripetal terms of rotations) average out and gravity does not;
the rows compare it, in the current body frame, with gravity. Reference: D. Laidig,
T. Seel, "VQF: Highly accurate IMU orientation estimation with bias estimation and
magnetic disturbance rejection", Information Fusion 91, 2023, sec. 3.1.
"""

from __future__ import annotations

import math

import numpy as np

from ahrs import kernel
from ahrs.types import FilterSettings

__all__ = ["AccelLowPass", "fill_rows", "rotate_back", "rotate_back_floats"]


def rotate_back_floats(v, x: float, y: float, z: float) -> tuple[float, float, float]:
    """:func:`rotate_back` of a 3-sequence of floats ``v`` by ``wdt = (x, y, z)``, as a tuple."""
    th2 = x * x + y * y + z * z
    if th2 < 1e-16:
        return v
    th = math.sqrt(th2)
    return _rodrigues_back(v, x, y, z, th2, math.sin(th) / th, (1.0 - math.cos(th)) / th2)


def _rodrigues_back(v, x: float, y: float, z: float, th2: float, s: float, c: float) -> tuple[float, float, float]:
    """``R^T v = v - s (w x v) + c (w x (w x v))`` with ``w x (w x v) = w (w.v) - v th^2``,
    ``s = sin(th) / th`` and ``c = (1 - cos(th)) / th^2`` (``th2 = th^2 = |w|^2``)."""
    v0, v1, v2 = v
    cx, cy, cz = y * v2 - z * v1, z * v0 - x * v2, x * v1 - y * v0  # wdt x v
    d = x * v0 + y * v1 + z * v2
    return (v0 - s * cx + c * (x * d - v0 * th2),
            v1 - s * cy + c * (y * d - v1 * th2),
            v2 - s * cz + c * (z * d - v2 * th2))


def rotate_back(v: np.ndarray, wdt: np.ndarray) -> np.ndarray:
    """A world-fixed vector seen in the body after the body turned by ``wdt`` (rad):
    ``exp(-[wdt]x) v`` (Rodrigues)."""
    x, y, z = float(wdt[0]), float(wdt[1]), float(wdt[2])
    if x * x + y * y + z * z < 1e-16:
        return v
    return np.array(rotate_back_floats((float(v[0]), float(v[1]), float(v[2])), x, y, z))


class AccelLowPass:
    """The specific-force low-pass (one or two first-order stages of ``accel_lp_tau_s``).

    Its state is held in the body frame and turned back by each gyro increment
    (:meth:`rotate`), which is the same as filtering in a gyro-propagated inertial frame,
    without a second strapdown quaternion. It runs at every sample (decimating first
    would alias vibration); the state is kept in floats (tuples), the filter's
    per-sample path building no array (:meth:`feed`, :meth:`rotate`); :meth:`value`
    gives it as an array when an update reads it.
    """

    __slots__ = ("_tau_s", "_second", "lp", "lp1", "t")

    def __init__(self, settings: FilterSettings) -> None:
        self._tau_s = settings.accel_lp_tau_s
        self._second = settings.accel_lp_order == 2
        self.lp: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.lp1: tuple[float, float, float] = (0.0, 0.0, 0.0)  # first stage of a second-order low-pass
        self.t: float | None = None  # time of the last reading; None: restart from the next

    def reset(self) -> None:
        self.t = None

    def rotate(self, x: float, y: float, z: float) -> None:
        """The body turned by ``wdt = (x, y, z)`` (rad): turn the state with it."""
        if self.t is None:
            return
        th2 = x * x + y * y + z * z
        if th2 < 1e-16:
            return
        th = math.sqrt(th2)
        s, c = math.sin(th) / th, (1.0 - math.cos(th)) / th2  # once for both stages
        self.lp = _rodrigues_back(self.lp, x, y, z, th2, s, c)
        if self._second:
            self.lp1 = _rodrigues_back(self.lp1, x, y, z, th2, s, c)

    def feed(self, accel, t_s: float) -> None:
        """Feed one reading (a 3-sequence of floats)."""
        if self.t is None:
            self.lp = self.lp1 = tuple(accel)
            self.t = t_s
            return
        k = t_s - self.t
        k = (k if k > 0.0 else 0.0) / self._tau_s
        if not k < 1.0:  # min(1, max(0, dt) / tau) without the calls
            k = 1.0
        self.t = t_s
        x0, x1, x2 = accel
        if self._second:
            # two first-order stages: -40 dB/decade for vibration
            l0, l1, l2 = self.lp1
            x0, x1, x2 = self.lp1 = (l0 + k * (x0 - l0), l1 + k * (x1 - l1), l2 + k * (x2 - l2))
        l0, l1, l2 = self.lp
        self.lp = (l0 + k * (x0 - l0), l1 + k * (x1 - l1), l2 + k * (x2 - l2))

    def value(self) -> np.ndarray:
        """The low-passed specific force in the current body frame (a new array)."""
        return np.array(self.lp)

    def update(self, accel: np.ndarray, t_s: float) -> np.ndarray:
        """Feed one reading; the low-passed specific force in the current body frame."""
        self.feed((float(accel[0]), float(accel[1]), float(accel[2])), t_s)
        return self.value()


def fill_rows(accel: np.ndarray, Rt: np.ndarray, gravity_m_s2: float, H: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Fill the accelerometer rows (``H`` 3 x dim, zeroed by the caller; ``y`` (3,) view)
    for the (low-passed) specific force ``accel``; returns the innovation.

    ``Rt`` is ``R(q_nom)^T`` (world to body); the prediction is gravity seen in the body
    (:func:`ahrs.models.accel_rows`, through :func:`ahrs.kernel.accel_rows`: C-contiguous
    arrays).
    """
    kernel.accel_rows(accel, Rt, gravity_m_s2, H, y)
    return y.copy()

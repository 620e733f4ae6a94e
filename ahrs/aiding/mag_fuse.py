"""Magnetometer fusion: the observation (delay-compensated, calibrated) and its rows.

Model (:func:`ahrs.models.mag_rows`): raw reading ``H = D R^T m_w(dip) + b`` with
``D = C^-1``, so that the VectorNav calibration ``M = C (H - b)`` holds; the rows are in
the raw reading's units (uT) and observe attitude, hard iron, soft iron and dip.
"""

from __future__ import annotations

import math

import numpy as np

from ahrs import kernel
from ahrs.quat import cross3
from ahrs.types import FilterSettings

__all__ = ["compensate_delay", "calibrated_field", "dip_deg", "fill_rows", "noise_var"]

_UNCALIBRATED_REL_SIGMA = 0.05  # uncalibrated: 1-sigma at least this share of the field strength


def compensate_delay(mag: np.ndarray, w_body: np.ndarray, b_uT: np.ndarray, C: np.ndarray, D: np.ndarray,
                     delay_s: float) -> np.ndarray:
    """The reading brought forward by ``delay_s``: it shows the body as it was that long
    ago, and a world-fixed field seen in the body turns by ``-w x m``; applied to the
    hard-iron free part (``w_body``: bias-corrected rate, rad/s)."""
    m0 = mag - b_uT
    return b_uT + m0 - delay_s * (D @ cross3(w_body, C @ m0))


def calibrated_field(mag: np.ndarray, C: np.ndarray, b_uT: np.ndarray) -> tuple[np.ndarray, float]:
    """``M = C (H - b)`` and its magnitude."""
    M = C @ (mag - b_uT)
    return M, math.sqrt(float(M @ M))


def dip_deg(M: np.ndarray, F: float, down_body: np.ndarray) -> float:
    """The dip (inclination, positive down) of the calibrated field ``M`` of magnitude
    ``F > 0``, with ``down_body`` the world vertical seen in the body."""
    return math.degrees(math.asin(max(-1.0, min(1.0, float(M @ down_body) / F))))


def fill_rows(mag: np.ndarray, Rt: np.ndarray, D: np.ndarray, b_uT: np.ndarray, strength_uT: float, dip_rad: float,
              tilt_coupling: bool, H: np.ndarray, y: np.ndarray) -> None:
    """Fill the magnetometer rows (``H`` 3 x dim zeroed by the caller, ``y`` (3,) view):
    :func:`ahrs.models.mag_rows`, through :func:`ahrs.kernel.mag_rows` (C-contiguous
    arrays)."""
    kernel.mag_rows(mag, Rt, D, b_uT, strength_uT, dip_rad, tilt_coupling, H, y)


def noise_var(settings: FilterSettings, calibrated: bool, strength_uT: float, scale: float = 1.0) -> float:
    """Variance of each mag row: ``mag_noise_uT`` squared, at least 5 % of the field while
    uncalibrated; times ``scale`` (the control's weakening of a long-disturbed field)."""
    sig2 = settings.mag_noise_uT**2
    if not calibrated:
        sig2 = max(sig2, (_UNCALIBRATED_REL_SIGMA * strength_uT) ** 2)
    return sig2 if scale == 1.0 else scale * sig2

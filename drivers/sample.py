"""The one record every driver produces."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Sample", "TimeFlags", "NO_TIME_FLAGS"]


@dataclass(frozen=True)
class TimeFlags:
    """What the driver noticed about this sample's timestamp."""

    gap: bool = False  # time since the previous sample well above the nominal period
    duplicate: bool = False  # same timestamp as the previous sample
    backwards: bool = False  # earlier than the previous sample


#: Nothing noticed: the one instance every sample without a flag shares (frozen; a new
#: one per sample cost a call each).
NO_TIME_FLAGS = TimeFlags()


@dataclass(frozen=True)
class Sample:
    """One sample of an IMU, in the project's units and the FRD body frame.

    Every sensor field is optional: ``None`` means "not in this sample" (never a zero
    vector).

    Attributes:
        t_s: time, s. Device time where the device sends it, else host monotonic time.
        gyro_rad_s: angular rate (3,), rad/s.
        accel_m_s2: specific force (3,), m/s^2 (level and at rest: [0, 0, -9.81]).
        mag_uT: magnetic field (3,), uT (raw/uncompensated where the device offers it).
        temp_C: temperature, deg C.
        pressure_kPa: barometric pressure, kPa.
        device_time: True when ``t_s`` came from the device, False for host arrival time.
        source: short tag of what produced it (e.g. "VNYMR", "binary", "sim").
        quat_device: the device's own attitude estimate [w, x, y, z] if it sent one.
        time_flags: gap / duplicate / backwards detection for this sample.
    """

    t_s: float
    gyro_rad_s: np.ndarray | None = None
    accel_m_s2: np.ndarray | None = None
    mag_uT: np.ndarray | None = None
    temp_C: float | None = None
    pressure_kPa: float | None = None
    device_time: bool = False
    source: str = ""
    quat_device: np.ndarray | None = None
    time_flags: TimeFlags = NO_TIME_FLAGS

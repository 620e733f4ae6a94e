"""Settings and typed results of the estimation core.

Settings are frozen dataclasses with units in field names; the filter state lives in the
filter object (see :mod:`ahrs.filter`), never in the settings.
"""

from __future__ import annotations

import datetime as _dt
import enum
import math
import numbers
from dataclasses import dataclass
from typing import Any

import numpy as np

from ahrs.aiding.record import AID_SOURCES, AidSourceRecord

__all__ = [
    "Location",
    "FilterSettings",
    "CalStatus",
    "CalibrationEstimate",
    "AhrsOutput",
    "SettingError",
    "check_number",
    "check_int",
    "check_bool",
    "check_choice",
]


# ---------------------------------------------------------------------------------------
# Field checks for the settings dataclasses' ``__post_init__`` (here and in service.config)
# ---------------------------------------------------------------------------------------
class SettingError(ValueError):
    """A settings field holds a bad value. ``field`` names it; ``str()`` is
    ``"<field>: <message>"``; ``message`` is the part after the name."""

    def __init__(self, field: str, message: str):
        self.field = field
        self.message = message
        super().__init__(f"{field}: {message}")


def _set(obj: Any, name: str, value: Any) -> None:
    object.__setattr__(obj, name, value)  # frozen dataclasses: normalise in __post_init__


def check_number(obj: Any, name: str, lo: float | None = None, hi: float | None = None, *,
                 lo_open: bool = False, optional: bool = False) -> None:
    """``obj.<name>`` must be a finite real number (not a bool) in ``[lo, hi]`` (``(lo, hi]``
    with ``lo_open``), or None when ``optional``; it is stored as a float."""
    v = getattr(obj, name)
    if v is None:
        if optional:
            return
        raise SettingError(name, "must be a number, not None")
    if isinstance(v, bool) or not isinstance(v, numbers.Real):
        raise SettingError(name, f"must be a number, got {v!r}")
    f = float(v)
    if not math.isfinite(f):
        raise SettingError(name, f"must be finite, got {f!r}")
    if lo is not None and (f < lo or (lo_open and f <= lo)):
        raise SettingError(name, f"must be {'>' if lo_open else '>='} {lo:g}, got {f:g}")
    if hi is not None and f > hi:
        raise SettingError(name, f"must be <= {hi:g}, got {f:g}")
    _set(obj, name, f)


def check_int(obj: Any, name: str, lo: int | None = None, hi: int | None = None, *,
              choices: tuple[int, ...] | None = None, optional: bool = False) -> None:
    """``obj.<name>`` must be an integer (not a bool, not a float such as 1.5 or 2.0) in
    ``[lo, hi]`` or among ``choices``, or None when ``optional``; stored as an int."""
    v = getattr(obj, name)
    if v is None:
        if optional:
            return
        raise SettingError(name, "must be an integer, not None")
    if isinstance(v, bool) or not isinstance(v, numbers.Integral):
        raise SettingError(name, f"must be an integer, got {v!r}")
    i = int(v)
    if choices is not None and i not in choices:
        raise SettingError(name, f"must be {' or '.join(str(c) for c in choices)}, got {i}")
    if lo is not None and i < lo:
        raise SettingError(name, f"must be >= {lo}, got {i}")
    if hi is not None and i > hi:
        raise SettingError(name, f"must be <= {hi}, got {i}")
    _set(obj, name, i)


def check_bool(obj: Any, name: str, *, optional: bool = False) -> None:
    """``obj.<name>`` must be True or False (not 0 or 1), or None when ``optional``."""
    v = getattr(obj, name)
    if v is None and optional:
        return
    if not isinstance(v, bool):
        raise SettingError(name, f"must be true or false, got {v!r}")


def check_choice(obj: Any, name: str, choices: tuple[str, ...], *, optional: bool = False) -> None:
    """``obj.<name>`` must be one of the strings ``choices``, or None when ``optional``."""
    v = getattr(obj, name)
    if v is None and optional:
        return
    if not isinstance(v, str):
        raise SettingError(name, f"must be a string, got {v!r}")
    if v not in choices:
        raise SettingError(name, f"must be one of {', '.join(choices)}; got {v!r}")


@dataclass(frozen=True)
class Location:
    """Where the device is, for the World Magnetic Model (declination, field strength, dip)."""

    lat_deg: float
    lon_deg: float
    alt_m: float
    date: _dt.date

    def __post_init__(self) -> None:
        check_number(self, "lat_deg", -90.0, 90.0)
        check_number(self, "lon_deg", -180.0, 360.0)
        check_number(self, "alt_m", -10_000.0, 1_000_000.0)  # -10 km ... 1000 km
        if isinstance(self.date, _dt.datetime) or not isinstance(self.date, _dt.date):
            raise SettingError("date", f"must be a date, got {self.date!r}")


class CalStatus(enum.IntEnum):
    """Calibration status 0-3 (as NXP/ArduPilot report it)."""

    UNCALIBRATED = 0  # nothing fitted yet, identity/defaults
    COARSE = 1  # a seed fit exists but coverage or residual is poor
    GOOD = 2  # accepted fit, refined online
    EXCELLENT = 3  # accepted, full coverage, small residual and uncertainty


@dataclass(frozen=True)
class FilterSettings:
    """Tuning of :class:`ahrs.filter.AhrsFilter`. Every field has its unit in its name.

    Noise densities are continuous-time (per square-root hertz); per-sample standard
    deviations are per sample at whatever rate the sensor runs.
    """

    gyro_noise_rad_s_sqrt_hz: float = 3.0e-4  # angular random walk (incl. unmodelled errors)
    gyro_scale_noise_sqrt_s: float = 0.0015  # extra angle noise density per rad/s of rate (scale/misalignment, ~0.2-1 %)
    gyro_point_sampled: bool = False  # True: readings are instantaneous rates (trapezoid); False: mean over the interval
    gyro_bias_walk_rad_s2_sqrt_hz: float = 1.0e-4  # gyro bias instability as a random walk
    gyro_bias_init_sigma_rad_s: float = 0.02
    # ... when a sensor model removes the gyro's bias before the filter (a calibration file's
    # gyro model): what is left is the bias's run-to-run change, not the raw bias
    gyro_bias_init_sigma_modelled_rad_s: float = 0.003
    accel_noise_m_s2: float = 0.5  # per sample, includes small unmodelled motion
    accel_motion_gain: float = 0.0  # extra accel sigma per m/s^2 of |a| - g (sustained accelerations: see the vehicle profile)
    accel_lp_tau_s: float = 0.9  # > 0: use the specific force low-passed in a gyro-propagated inertial frame (VQF)
    accel_lp_order: int = 2  # 1: one first-order stage of accel_lp_tau_s; 2: two such stages in series
    accel_gate_nis: float = 30.0  # reject accel updates whose NIS exceeds this (3 dof)
    mag_noise_uT: float = 5.0  # per sample; includes the spatially correlated variation of an indoor field
    mag_delay_s: float | None = None  # the reading lags the gyro by this much (rotated forward); None: estimated online
    mag_delay_window_s: float = 60.0  # the online lag estimate forgets over this much rotation time
    uncalibrated_inlier_share: float = 0.8  # uncalibrated: readings used as they are while this share of strengths agree
    mag_gate_nis: float = 16.0  # innovation test for magnetic disturbance (3 dof; 16.3 = chi-square 99.9 %)
    mag_gate_timeout_s: float = 2.0  # rejected by the innovation test alone this long: re-acquire heading
    mag_disturbance_timeout_s: float = 30.0  # strength/dip off this long: use it again (weakly), learn nothing
    mag_tilt_coupling: bool = True  # False: the magnetometer corrects heading only, not tilt
    mag_strength_tolerance: float = 0.12  # |M| outside (1 +- tol) * reference: disturbed
    mag_strength_tolerance_min: float = 0.04  # ... tightened down to this with a small residual
    mag_dip_tolerance_deg: float = 6.0  # dip outside reference +- tol: disturbed
    hard_iron_walk_uT_sqrt_s: float = 0.02  # slow drift allowed for b (beyond its temperature slope)
    hard_iron_tempco_sigma_uT_per_C: float = 0.3  # prior 1-sigma of the hard iron's temperature slope (learned when samples carry a temperature)
    hard_iron_tempco_walk_uT_per_C_sqrt_s: float = 1.0e-4  # slow change allowed for that slope
    max_temp_step_C: float = 2.0  # a temperature change larger than this between two samples is a jump: b is not moved by it
    soft_iron_walk_per_sqrt_s: float = 2.0e-5  # slow drift allowed for C
    field_dip_walk_deg_sqrt_s: float = 0.005  # slow change allowed for the reference dip
    uncalibrated_hard_iron_sigma_uT: float = 30.0  # prior 1-sigma of b when no calibration is given
    loaded_hard_iron_sigma_uT: float = 2.0  # prior 1-sigma of b for a given/loaded calibration
    online_calibration: bool = True  # estimate b and C while running
    location: Location | None = None  # enables WMM field reference and true heading
    field_strength_uT: float | None = None  # override the reference field strength
    rest_gyro_rad_s: float = 0.015  # rest: low-passed rate (bias removed) below this
    rest_accel_m_s2: float = 0.3  # rest: specific force within this of its low-passed value
    rest_min_s: float = 1.0  # rest: that long before the rate is taken as gyro bias
    gravity_m_s2: float = 9.80665
    update_rate_hz: float = 100.0  # covariance prediction and accel/mag updates at most this often
    max_dt_s: float = 0.5  # larger steps are gaps: covariance grows, no integration across

    def __post_init__(self) -> None:
        """Type and range of every field; ValueError (:class:`SettingError`) naming it.
        Zero is allowed where it switches something off: walks, the motion gain, the
        rate-dependent noise, the accel low-pass (raw specific force) and the mag lag."""
        for name in (
            "gyro_noise_rad_s_sqrt_hz", "gyro_bias_init_sigma_rad_s", "gyro_bias_init_sigma_modelled_rad_s",
            "accel_noise_m_s2", "accel_gate_nis",
            "mag_noise_uT", "mag_delay_window_s", "mag_gate_nis", "mag_gate_timeout_s", "mag_disturbance_timeout_s",
            "mag_strength_tolerance", "mag_strength_tolerance_min", "mag_dip_tolerance_deg",
            "uncalibrated_hard_iron_sigma_uT", "loaded_hard_iron_sigma_uT", "rest_gyro_rad_s", "rest_accel_m_s2",
            "rest_min_s", "gravity_m_s2", "update_rate_hz", "max_dt_s", "hard_iron_tempco_sigma_uT_per_C",
            "max_temp_step_C",
        ):
            check_number(self, name, 0.0, lo_open=True)
        for name in (
            "gyro_scale_noise_sqrt_s", "gyro_bias_walk_rad_s2_sqrt_hz", "accel_motion_gain", "accel_lp_tau_s",
            "hard_iron_walk_uT_sqrt_s", "soft_iron_walk_per_sqrt_s", "field_dip_walk_deg_sqrt_s",
            "hard_iron_tempco_walk_uT_per_C_sqrt_s",
        ):
            check_number(self, name, 0.0)
        check_number(self, "mag_delay_s", 0.0, optional=True)
        check_number(self, "uncalibrated_inlier_share", 0.0, 1.0)
        check_number(self, "field_strength_uT", 1.0, 200.0, optional=True)
        check_int(self, "accel_lp_order", choices=(1, 2))
        for name in ("gyro_point_sampled", "mag_tilt_coupling", "online_calibration"):
            check_bool(self, name)
        if self.location is not None and not isinstance(self.location, Location):
            raise SettingError("location", f"must be a Location or None, got {type(self.location).__name__}")


@dataclass(frozen=True)
class CalibrationEstimate:
    """The magnetometer calibration as the filter currently holds it."""

    C: np.ndarray  # 3x3 soft iron, M = C (H - b)
    b_uT: np.ndarray  # (3,) hard iron
    b_sigma_uT: np.ndarray  # (3,) 1-sigma of b
    C_sigma: np.ndarray  # (3, 3) 1-sigma of the entries of C
    status: CalStatus
    learning: str  # state of the calibration state machine (an ahrs.calibrator.CalibratorState)
    field_uT: float | None  # reference field strength the scale of C is tied to
    dip_deg: float | None  # reference inclination (positive down, NED)
    coverage: float  # share of direction bins visited, 0-1
    residual_pct: float | None  # RMS of |M| - field, percent of field, recent samples
    status_reason: str = ""  # why the status is what it is (e.g. "readings no longer fit: ...")
    temp_C: float | None = None  # the temperature b_uT holds at (the latest sample's); None: no temperature seen
    hard_iron_tempco_uT_per_C: np.ndarray | None = None  # (3,) db/dT learned online; None without temperatures
    hard_iron_tempco_sigma_uT_per_C: np.ndarray | None = None  # (3,) its 1-sigma


@dataclass(frozen=True)
class AhrsOutput:
    """One step's result: attitude, heading, uncertainty, calibration and flags.

    ``quat`` rotates body (FRD) to world (NED). The world's north is true north when a
    declination is known (``location`` given), else magnetic north.

    ``aiding`` holds one :class:`ahrs.aiding.AidSourceRecord` per aiding source, always
    all three and in the fixed order of :data:`ahrs.aiding.AID_SOURCES`: accel, mag, rest
    (:meth:`aid` looks one up by name). The flat ``mag_*``/``accel_*`` fields repeat the
    accel and mag records (``*_used`` is ``fused``, ``*_nis`` is ``nis``,
    ``*_innovation_*`` is ``innovation``); ``*_disturbed`` are latched flags, held
    between readings of the sensor. Outputs built elsewhere (tests) may leave it empty.
    """

    t_s: float
    quat: np.ndarray  # [w, x, y, z]
    yaw_deg: float
    pitch_deg: float
    roll_deg: float
    heading_mag_deg: float  # 0-360 from magnetic north
    heading_true_deg: float | None  # 0-360 from true north, None without a location
    declination_deg: float | None
    attitude_sigma_deg: np.ndarray  # (3,) 1-sigma about world north, east, down axes
    gyro_bias_rad_s: np.ndarray  # (3,)
    calibration: CalibrationEstimate
    mag_disturbed: bool
    accel_disturbed: bool
    mag_used: bool  # a magnetometer update was applied this step
    accel_used: bool
    mag_nis: float | None  # normalised innovation squared of this step's mag update
    accel_nis: float | None
    mag_innovation_uT: np.ndarray | None  # (3,)
    accel_innovation_m_s2: np.ndarray | None  # (3,)
    at_rest: bool
    aiding: tuple[AidSourceRecord, ...] = ()  # accel, mag, rest (AID_SOURCES order)

    # Written out rather than generated: a frozen dataclass's generated __init__ sets each
    # field through object.__setattr__, three times the cost of filling the instance's
    # dict, and the filter builds one output per published sample. (A dataclass keeps an
    # __init__ its class defines; tests/test_ahrs_filter_fastpath.py checks that this
    # one's parameters are the fields, in order, with their defaults.)
    def __init__(
        self, t_s: float, quat: np.ndarray, yaw_deg: float, pitch_deg: float, roll_deg: float,
        heading_mag_deg: float, heading_true_deg: float | None, declination_deg: float | None,
        attitude_sigma_deg: np.ndarray, gyro_bias_rad_s: np.ndarray, calibration: CalibrationEstimate,
        mag_disturbed: bool, accel_disturbed: bool, mag_used: bool, accel_used: bool, mag_nis: float | None,
        accel_nis: float | None, mag_innovation_uT: np.ndarray | None, accel_innovation_m_s2: np.ndarray | None,
        at_rest: bool, aiding: tuple[AidSourceRecord, ...] = (),
    ) -> None:
        d = self.__dict__
        d["t_s"] = t_s
        d["quat"] = quat
        d["yaw_deg"] = yaw_deg
        d["pitch_deg"] = pitch_deg
        d["roll_deg"] = roll_deg
        d["heading_mag_deg"] = heading_mag_deg
        d["heading_true_deg"] = heading_true_deg
        d["declination_deg"] = declination_deg
        d["attitude_sigma_deg"] = attitude_sigma_deg
        d["gyro_bias_rad_s"] = gyro_bias_rad_s
        d["calibration"] = calibration
        d["mag_disturbed"] = mag_disturbed
        d["accel_disturbed"] = accel_disturbed
        d["mag_used"] = mag_used
        d["accel_used"] = accel_used
        d["mag_nis"] = mag_nis
        d["accel_nis"] = accel_nis
        d["mag_innovation_uT"] = mag_innovation_uT
        d["accel_innovation_m_s2"] = accel_innovation_m_s2
        d["at_rest"] = at_rest
        d["aiding"] = aiding

    def aid(self, name: str) -> AidSourceRecord | None:
        """The record of the aiding source ``name`` ("accel", "mag", "rest"); None when the
        output carries no records. An unknown name raises ValueError."""
        if name not in AID_SOURCES:
            raise ValueError(f"unknown aiding source {name!r}; known: {', '.join(AID_SOURCES)}")
        i = AID_SOURCES.index(name)
        return self.aiding[i] if i < len(self.aiding) else None

"""Calibration files: JSON, written atomically, validated on load.

Format (``schema_version`` 3): one file for the whole IMU::

    {
      "schema_version": 3,
      "units": {"b": "uT", "C": "1", "temperature": "degC"},
      "C": [[c00, c01, c02], [c10, c11, c12], [c20, c21, c22]] | null,
      "b": [b0, b1, b2] | null,
      "quality": {"residual_pct": .., "coverage": .., "condition_number": ..,
                  "status": 0-3, "n_samples": .., "field_uT": ..} | null,
      "device": "vn100-0123" | null,
      "created_utc": "2025-01-01T12:00:00+00:00" | null,
      "source": "fit:ellipsoid" | "online" | "vn100" | ...,
      "field_uT": 49.8 | null,
      "b_sigma_uT": [s0, s1, s2] | null,
      "temperature_C": 31.5 | null,
      "temperature_model": {"reference_C": 25.0, "coeffs": [[c0, c1, c2, c3] x 12],
                            "range_C": [low, high] | null} | null,
      "bank": [{"C": [[..] x 3], "b_uT": [b0, b1, b2], "field_uT": 49.8 | null,
                "residual_pct": 0.9 | null, "accepted_s": 1234.5 | null,
                "source": "fit" | "as_is" | "loaded" | "sensor_fixed" | "file" | ...}, ...],
      "gyro": SENSOR | null,
      "accel": SENSOR | null
    }

    SENSOR = {
      "units": {"bias": "rad/s" (gyro) | "m/s^2" (accel), "scale": "1", "misalignment": "1",
                "temperature": "degC"},
      "misalignment": [[1, a01, a02], [a10, 1, a12], [a20, a21, 1]],
      "scale": [s0, s1, s2],
      "bias": [b0, b1, b2],
      "temperature_model": {"reference_C": 25.0, "coeffs": [[c0, c1, c2, c3] x 12],
                            "range_C": [low, high] | null} | null
    }

The magnetometer is VectorNav's ``M = C (H - b)`` (:class:`calib.model.HardSoftIron`);
``C``, ``b`` are its values at the reference temperature (25 C) when a
``temperature_model`` is given (one cubic per parameter in the order of
:meth:`HardSoftIron.params`: C row-major, then b; its ``c0`` column equals ``C``, ``b``).
``C`` and ``b`` may be null (both) in a file that holds only a gyroscope or accelerometer
model: such a file gives the filter no magnetometer calibration.

A gyroscope or accelerometer (``SENSOR``) is ``corrected = A diag(1/s) (reading - bias)``
(:class:`calib.linear.LinearSensorModel`): ``misalignment`` ``A`` (unit diagonal),
``scale`` ``s``, ``bias`` at the reference temperature (the polynomials' values there,
even when it lies outside the fitted range, as ``C``, ``b`` are); its ``temperature_model`` has one
cubic per parameter in the order of :meth:`LinearSensorModel.params` (the 6 off-diagonals
of ``A`` row by row, ``s``, ``bias``), its ``c0`` column equal to those values, and
``range_C`` the range it was fitted over (outside it the end values hold and the sample is
flagged). Optional keys may be absent or null.

``bank`` (:mod:`calib.bank`): up to 8 calibrations the filter accepted earlier, most
recent first; absent or null means empty. Schema 2 (no ``gyro``/``accel``, ``C`` and
``b`` required) and schema 1 (schema 2 without ``bank``) are still read; a ``bank`` key in
a schema-1 file is ignored, as the schema-1 reader did, and so are ``gyro``/``accel`` keys
in a schema-1 or 2 file. Files are always written as schema 3.

Writing: temp file in the same directory, fsync, ``os.replace``, fsync of the directory,
so that a crash or full disk leaves either the old or the new file, never a torn one.
Loading: any defect (unreadable, not JSON, NaN/Infinity, a number too large, wrong schema
version or units, wrong shapes, singular C, a misalignment without a unit diagonal, a
scale factor or a matrix that crosses zero inside the fitted temperature range, a
temperature model that disagrees with the values at its reference, a malformed bank
entry...) raises :class:`CalibrationFileError` naming the file.

This module reads no clock: ``created_utc`` is whatever the caller passes.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from calib.atomicfile import atomic_text_writer
from calib.bank import BANK_MAX_ENTRIES, StoredCalibration, validate_bank
from calib.linear import LinearSensorModel
from calib.model import PLAUSIBLE_FIELD_UT, HardSoftIron
from calib.quality import Quality
from calib.sensor_model import ImuCalibration, MagModel, SensorModel
from calib.temperature import TemperatureModel

__all__ = [
    "SCHEMA_VERSION",
    "READABLE_SCHEMA_VERSIONS",
    "UNITS",
    "SENSOR_UNITS",
    "CalibrationFileError",
    "CalibrationFileUnreadable",
    "check_usable",
    "CalibrationRecord",
    "save_calibration",
    "load_calibration",
    "loads_calibration",
    "record_to_dict",
    "record_from_dict",
    "sensor_to_dict",
]

#: The schema version written.
SCHEMA_VERSION = 3
#: The schema versions read (1: no bank; 2: no gyro/accel models, C and b required).
READABLE_SCHEMA_VERSIONS = (1, 2, 3)
UNITS = {"b": "uT", "C": "1", "temperature": "degC"}
#: The units of a gyroscope's and an accelerometer's model in a schema-3 file.
SENSOR_UNITS = {
    "gyro": {"bias": "rad/s", "scale": "1", "misalignment": "1", "temperature": "degC"},
    "accel": {"bias": "m/s^2", "scale": "1", "misalignment": "1", "temperature": "degC"},
}
#: No coefficient of a temperature model comes near this; beyond it a cubic evaluated
#: inside the temperatures a sensor reports could overflow.
_MAX_ABS_COEFF = 1e9
#: Temperatures (deg C) a temperature model's range and reference may take.
_TEMPERATURE_LIMITS_C = (-100.0, 200.0)
#: How closely the c0 column of a temperature model must match the values stored beside it.
_C0_TOLERANCE = 1e-9


class CalibrationFileError(ValueError):
    """A calibration file or payload that cannot be read or written; names the file."""


class CalibrationFileUnreadable(CalibrationFileError):
    """The file exists but the system would not let us read it (permissions, a directory
    in its place, an I/O error): not evidence that its content is bad."""


@dataclass(frozen=True)
class CalibrationRecord:
    """The calibration of one IMU with its quality and provenance, as stored in a
    calibration file.

    Attributes:
        calibration: the magnetometer's ``M = C (H - b)`` (at the reference temperature
            when ``temperature_model`` is given), or None (no magnetometer calibration: a
            file of an accelerometer or gyroscope fit only).
        quality: quality report of the magnetometer calibration at the time of saving, or None.
        field_uT: field strength the scale of C is tied to, uT, or None.
        b_sigma_uT: (3,) 1-sigma of b, uT, or None.
        device: device name/serial, or None.
        created_utc: ISO 8601 UTC time given by the caller, or None.
        source: what produced it (``"fit:ellipsoid"``, ``"online"``, ``"vn100"``...).
        temperature_C: sensor temperature the calibration holds at, or None.
        temperature_model: cubic temperature model of the magnetometer's 12 parameters, or
            None; needs ``calibration``, which must equal it at its reference temperature.
        bank: calibrations the filter accepted earlier, most recent first, at most
            :data:`calib.bank.BANK_MAX_ENTRIES` (8); a list is stored as a tuple.
        gyro: the gyroscope's model (rad/s), or None.
        accel: the accelerometer's model (m/s^2), or None.
    """

    calibration: HardSoftIron | None
    quality: Quality | None = None
    field_uT: float | None = None
    b_sigma_uT: np.ndarray | None = None
    device: str | None = None
    created_utc: str | None = None
    source: str = "unknown"
    temperature_C: float | None = None
    temperature_model: TemperatureModel | None = None
    bank: tuple[StoredCalibration, ...] = ()
    gyro: SensorModel | None = None
    accel: SensorModel | None = None

    def __post_init__(self) -> None:
        if self.calibration is not None and not isinstance(self.calibration, HardSoftIron):
            raise ValueError("calibration must be a HardSoftIron or None")
        for name in ("gyro", "accel"):
            v = getattr(self, name)
            if v is not None and not isinstance(v, SensorModel):
                raise ValueError(f"{name} must be a SensorModel or None")
        if self.calibration is None and self.gyro is None and self.accel is None:
            raise ValueError("holds no calibration: a magnetometer, gyroscope or accelerometer model is needed")
        if self.quality is not None and not isinstance(self.quality, Quality):
            raise ValueError("quality must be a Quality or None")
        if self.field_uT is not None:
            f = float(self.field_uT)
            if not (math.isfinite(f) and f > 0):
                raise ValueError(f"field_uT must be positive and finite, got {self.field_uT!r}")
            object.__setattr__(self, "field_uT", f)
        if self.b_sigma_uT is not None:
            s = np.array(self.b_sigma_uT, dtype=float).reshape(-1)
            if s.shape != (3,) or not np.all(np.isfinite(s)) or np.any(s < 0):
                raise ValueError(f"b_sigma_uT must be 3 finite non-negative values, got {self.b_sigma_uT!r}")
            s.setflags(write=False)
            object.__setattr__(self, "b_sigma_uT", s)
        if self.temperature_C is not None:
            t = float(self.temperature_C)
            if not math.isfinite(t):
                raise ValueError("temperature_C must be finite")
            object.__setattr__(self, "temperature_C", t)
        if self.temperature_model is not None:
            if not isinstance(self.temperature_model, TemperatureModel):
                raise ValueError("temperature_model must be a TemperatureModel or None")
            if self.temperature_model.n_params != 12:
                raise ValueError(
                    f"temperature_model must cover the 12 calibration parameters, has {self.temperature_model.n_params}"
                )
            if self.calibration is None:
                raise ValueError("a magnetometer temperature_model needs the calibration (C, b) at its reference "
                                 "temperature")
            MagModel(self.temperature_model)  # valid (non-singular C) over its whole range
        for name in ("device", "created_utc"):
            v = getattr(self, name)
            if v is not None and not isinstance(v, str):
                raise ValueError(f"{name} must be a string or None")
        if not isinstance(self.source, str) or not self.source:
            raise ValueError("source must be a non-empty string")
        object.__setattr__(self, "bank", validate_bank(self.bank))

    @classmethod
    def from_models(cls, imu: ImuCalibration, **provenance: Any) -> "CalibrationRecord":
        """A record of ``imu``'s models: the magnetometer's reference calibration as
        ``calibration`` and, when it depends on temperature, its ``temperature_model``;
        ``provenance`` are the other fields (``source``, ``device``, ``quality``...)."""
        mag = imu.mag
        tm = mag.temperature_model if mag is not None and mag.depends_on_temperature else None
        # C, b: the polynomials at the reference (c0), even where it lies outside the range
        cal = None if mag is None else HardSoftIron.from_params(mag.temperature_model.coeffs[:, 0])
        return cls(calibration=cal, temperature_model=tm, gyro=imu.gyro, accel=imu.accel, **provenance)

    @property
    def mag_model(self) -> MagModel | None:
        """The magnetometer's model: the temperature model when there is one, else the
        calibration as a constant model, else None."""
        if self.temperature_model is not None:
            return MagModel(self.temperature_model)
        if self.calibration is not None:
            return MagModel.constant(self.calibration)
        return None

    def imu_calibration(self) -> ImuCalibration:
        """The sensor models of the file, to apply at the edge (:func:`calib.sensor_model.correct_readings`)."""
        return ImuCalibration(gyro=self.gyro, accel=self.accel, mag=self.mag_model)


# -- dict <-> record -------------------------------------------------------------------------


def record_to_dict(record: CalibrationRecord) -> dict:
    """The JSON-ready dict of a record (schema version 3)."""
    cal = record.calibration
    return {
        "schema_version": SCHEMA_VERSION,
        "units": dict(UNITS),
        "C": None if cal is None else [[float(v) for v in row] for row in cal.C],
        "b": None if cal is None else [float(v) for v in cal.b_uT],
        "quality": None if record.quality is None else record.quality.to_dict(),
        "device": record.device,
        "created_utc": record.created_utc,
        "source": record.source,
        "field_uT": record.field_uT,
        "b_sigma_uT": None if record.b_sigma_uT is None else [float(v) for v in record.b_sigma_uT],
        "temperature_C": record.temperature_C,
        "temperature_model": None if record.temperature_model is None else _tm_to_dict(record.temperature_model),
        "bank": [_stored_to_dict(e) for e in record.bank],
        "gyro": None if record.gyro is None else sensor_to_dict(record.gyro, "gyro"),
        "accel": None if record.accel is None else sensor_to_dict(record.accel, "accel"),
    }


def _tm_to_dict(tm: TemperatureModel) -> dict:
    return {"reference_C": float(tm.reference_C), "coeffs": [[float(v) for v in row] for row in tm.coeffs],
            "range_C": None if tm.range_C is None else [float(v) for v in tm.range_C]}


def sensor_to_dict(model: SensorModel, kind: str) -> dict:
    """A gyroscope's or accelerometer's ``SENSOR`` object (``kind`` ``"gyro"`` or
    ``"accel"``): the linear model at the reference temperature, and the temperature
    model when it depends on temperature."""
    tm = model.temperature_model
    lin = LinearSensorModel.from_params(tm.coeffs[:, 0])  # at the reference, even outside the range
    return {
        "units": dict(SENSOR_UNITS[kind]),
        "misalignment": [[float(v) for v in row] for row in lin.misalignment],
        "scale": [float(v) for v in lin.scale],
        "bias": [float(v) for v in lin.bias],
        "temperature_model": _tm_to_dict(tm) if model.depends_on_temperature or tm.range_C is not None else None,
    }


def _stored_to_dict(e: StoredCalibration) -> dict:
    return {
        "C": [[float(v) for v in row] for row in e.calibration.C],
        "b_uT": [float(v) for v in e.calibration.b_uT],
        "field_uT": e.field_uT,
        "residual_pct": e.residual_pct,
        "accepted_s": e.accepted_s,
        "source": e.source,
    }


def _is_number(v: Any) -> bool:
    """A JSON number that converts to a float (an integer of 400 digits does not: float()
    would raise OverflowError)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    return not isinstance(v, int) or -1e300 < v < 1e300


def _numbers(v: Any, shape: tuple[int, ...], key: str, name: str) -> np.ndarray:
    def bad(why: str) -> CalibrationFileError:
        return CalibrationFileError(f"{name}: {key!r} {why}")

    if len(shape) == 2:
        if not isinstance(v, list) or len(v) != shape[0]:
            raise bad(f"must be {shape[0]} rows of {shape[1]} numbers")
        return np.stack([_numbers(row, shape[1:], key, name) for row in v])
    if not isinstance(v, list) or len(v) != shape[0]:
        raise bad(f"must be a list of {shape[0]} numbers, got {v!r}"[:200])
    if not all(_is_number(x) for x in v):
        raise bad(f"must contain only numbers, got {v!r}"[:200])
    a = np.array(v, dtype=float)
    if not np.all(np.isfinite(a)):
        raise bad("contains NaN or infinite values")
    return a


def _opt_number(d: dict, key: str, name: str) -> float | None:
    v = d.get(key)
    if v is None:
        return None
    if not _is_number(v) or not math.isfinite(float(v)):
        raise CalibrationFileError(f"{name}: {key!r} must be a finite number or null, got {v!r}")
    return float(v)


def _opt_str(d: dict, key: str, name: str) -> str | None:
    v = d.get(key)
    if v is not None and not isinstance(v, str):
        raise CalibrationFileError(f"{name}: {key!r} must be a string or null, got {v!r}")
    return v


def _check_units(units: Any, want: dict[str, str], where: str) -> None:
    if units is None:
        return
    if not isinstance(units, dict):
        raise CalibrationFileError(f"{where}: 'units' must be an object like {want}")
    for k, w in want.items():
        if k in units and units[k] != w:
            raise CalibrationFileError(f"{where}: units of {k!r} are {units[k]!r}, expected {w!r}")


def _tm_from_dict(v: Any, where: str) -> TemperatureModel:
    """A 12-parameter temperature model, every value checked (shapes, numbers, sizes that
    cannot overflow, a range of real temperatures)."""
    key = "temperature_model"
    if not isinstance(v, dict):
        raise CalibrationFileError(f"{where}: {key!r} must be an object, got {type(v).__name__}")
    if "coeffs" not in v:
        raise CalibrationFileError(f"{where}: {key!r} lacks 'coeffs'")
    coeffs = v["coeffs"]
    if not isinstance(coeffs, list) or len(coeffs) != 12:
        n = len(coeffs) if isinstance(coeffs, list) else type(coeffs).__name__
        raise CalibrationFileError(f"{where}: {key!r} 'coeffs' must be 12 rows (one per parameter) of "
                                   f"[c0, c1, c2, c3], got {n}")
    c = _numbers(coeffs, (12, 4), f"{key}.coeffs", where)
    if np.max(np.abs(c)) > _MAX_ABS_COEFF:
        raise CalibrationFileError(f"{where}: {key!r} has a coefficient beyond {_MAX_ABS_COEFF:g}")
    lo_lim, hi_lim = _TEMPERATURE_LIMITS_C
    ref = v.get("reference_C", 25.0)
    if not _is_number(ref) or not lo_lim <= float(ref) <= hi_lim:
        raise CalibrationFileError(f"{where}: {key!r} 'reference_C' must be a temperature in "
                                   f"{lo_lim:g}..{hi_lim:g} degC, got {ref!r}"[:200])
    rng = v.get("range_C")
    if rng is not None:
        r = _numbers(rng, (2,), f"{key}.range_C", where)
        if not (lo_lim <= r[0] <= r[1] <= hi_lim):
            raise CalibrationFileError(f"{where}: {key!r} 'range_C' must be [low, high] with "
                                       f"{lo_lim:g} <= low <= high <= {hi_lim:g} degC, got {rng!r}"[:200])
        rng = (float(r[0]), float(r[1]))
    try:
        return TemperatureModel(c, float(ref), rng)
    except ValueError as e:
        raise CalibrationFileError(f"{where}: {key!r}: {e}") from None


def _check_c0(tm: TemperatureModel, params: np.ndarray, where: str, what: str) -> None:
    at_ref = tm.coeffs[:, 0]
    if not np.allclose(at_ref, params, rtol=_C0_TOLERANCE, atol=_C0_TOLERANCE):
        raise CalibrationFileError(f"{where}: 'temperature_model' disagrees with {what} at its reference "
                                   f"temperature {tm.reference_C:g} degC (its c0 column must equal them)")


def _sensor_from_dict(v: Any, kind: str, name: str) -> SensorModel:
    where = f"{name}: {kind}"
    if not isinstance(v, dict):
        raise CalibrationFileError(f"{where}: expected an object or null, got {type(v).__name__}")
    _check_units(v.get("units"), SENSOR_UNITS[kind], where)
    for key in ("misalignment", "scale", "bias"):
        if key not in v:
            raise CalibrationFileError(f"{where}: missing {key!r}")
    A = _numbers(v["misalignment"], (3, 3), "misalignment", where)
    s = _numbers(v["scale"], (3,), "scale", where)
    b = _numbers(v["bias"], (3,), "bias", where)
    if max(np.max(np.abs(A)), np.max(np.abs(s)), np.max(np.abs(b))) > _MAX_ABS_COEFF:
        raise CalibrationFileError(f"{where}: a value beyond {_MAX_ABS_COEFF:g}")
    try:
        lin = LinearSensorModel(A, s, b)
    except ValueError as e:
        raise CalibrationFileError(f"{where}: {e}") from None
    tm_d = v.get("temperature_model")
    if tm_d is None:
        tm = TemperatureModel.constant(lin.params())
    else:
        tm = _tm_from_dict(tm_d, where)
        _check_c0(tm, lin.params(), where, "misalignment, scale and bias")
    try:
        return SensorModel(tm)
    except ValueError as e:
        raise CalibrationFileError(f"{where}: {e}") from None


def record_from_dict(d: Any, name: str = "<dict>") -> CalibrationRecord:
    """Validate a dict (e.g. a Zenoh payload or a parsed file) into a record.

    Raises :class:`CalibrationFileError` whose message starts with ``name``.
    """
    if not isinstance(d, dict):
        raise CalibrationFileError(f"{name}: expected a JSON object, got {type(d).__name__}")
    readable = ", ".join(str(v) for v in READABLE_SCHEMA_VERSIONS[:-1]) + f" and {READABLE_SCHEMA_VERSIONS[-1]}"
    if "schema_version" not in d:
        raise CalibrationFileError(f"{name}: no 'schema_version' (expected {readable})")
    ver = d["schema_version"]
    if not (isinstance(ver, int) and not isinstance(ver, bool)) or ver not in READABLE_SCHEMA_VERSIONS:
        raise CalibrationFileError(f"{name}: unsupported schema_version {ver!r} (this version reads {readable})")
    _check_units(d.get("units"), UNITS, name)
    cal = None
    if ver >= 3 and d.get("C") is None and d.get("b") is None:
        pass  # no magnetometer calibration
    else:
        for key in ("C", "b"):
            if key not in d or (ver >= 3 and d[key] is None):
                raise CalibrationFileError(f"{name}: missing {key!r}" + (" (C and b go together)" if ver >= 3 else ""))
        C = _numbers(d["C"], (3, 3), "C", name)
        b = _numbers(d["b"], (3,), "b", name)
        try:
            cal = HardSoftIron(C, b)
        except ValueError as e:
            raise CalibrationFileError(f"{name}: invalid calibration: {e}") from None
    quality = None
    if d.get("quality") is not None:
        try:
            quality = Quality.from_dict(d["quality"])
        except ValueError as e:
            raise CalibrationFileError(f"{name}: {e}") from None
    b_sigma = None if d.get("b_sigma_uT") is None else _numbers(d["b_sigma_uT"], (3,), "b_sigma_uT", name)
    tm = None
    if d.get("temperature_model") is not None:
        tm = _tm_from_dict(d["temperature_model"], name)
        if cal is None:
            raise CalibrationFileError(f"{name}: a magnetometer 'temperature_model' needs 'C' and 'b' (its values "
                                       "at the reference temperature)")
        if ver >= 3:
            _check_c0(tm, cal.params(), name, "C and b")
        try:
            MagModel(tm)
        except ValueError as e:
            raise CalibrationFileError(f"{name}: 'temperature_model': {e}") from None
    source = d.get("source", "unknown")
    if not isinstance(source, str) or not source:
        raise CalibrationFileError(f"{name}: 'source' must be a non-empty string, got {source!r}")
    bank = _bank_from_list(d.get("bank"), name) if ver >= 2 else ()
    gyro = accel = None
    if ver >= 3:
        gyro = None if d.get("gyro") is None else _sensor_from_dict(d["gyro"], "gyro", name)
        accel = None if d.get("accel") is None else _sensor_from_dict(d["accel"], "accel", name)
    try:
        return CalibrationRecord(
            calibration=cal,
            quality=quality,
            field_uT=_opt_number(d, "field_uT", name),
            b_sigma_uT=b_sigma,
            device=_opt_str(d, "device", name),
            created_utc=_opt_str(d, "created_utc", name),
            source=source,
            temperature_C=_opt_number(d, "temperature_C", name),
            temperature_model=tm,
            bank=bank,
            gyro=gyro,
            accel=accel,
        )
    except ValueError as e:
        raise CalibrationFileError(f"{name}: {e}") from None


def _bank_from_list(v: Any, name: str) -> tuple[StoredCalibration, ...]:
    if v is None:
        return ()
    if not isinstance(v, list):
        raise CalibrationFileError(f"{name}: 'bank' must be a list of calibrations, got {type(v).__name__}")
    if len(v) > BANK_MAX_ENTRIES:
        raise CalibrationFileError(f"{name}: 'bank' holds {len(v)} calibrations, at most {BANK_MAX_ENTRIES}")
    return tuple(_stored_from_dict(e, f"{name}: bank entry {i}") for i, e in enumerate(v))


def _stored_from_dict(d: Any, where: str) -> StoredCalibration:
    if not isinstance(d, dict):
        raise CalibrationFileError(f"{where}: expected an object, got {type(d).__name__}")
    for key in ("C", "b_uT", "source"):
        if key not in d:
            raise CalibrationFileError(f"{where}: missing {key!r}")
    C = _numbers(d["C"], (3, 3), "C", where)
    b = _numbers(d["b_uT"], (3,), "b_uT", where)
    source = d["source"]
    if not isinstance(source, str) or not source:
        raise CalibrationFileError(f"{where}: 'source' must be a non-empty string, got {source!r}")
    try:
        return StoredCalibration(
            calibration=HardSoftIron(C, b),
            field_uT=_opt_number(d, "field_uT", where),
            residual_pct=_opt_number(d, "residual_pct", where),
            accepted_s=_opt_number(d, "accepted_s", where),
            source=source,
        )
    except ValueError as e:
        raise CalibrationFileError(f"{where}: {e}") from None


# -- files ---------------------------------------------------------------------------------


def _reject_constant(c: str) -> None:
    raise ValueError(f"{c} is not allowed")


def save_calibration(path: str | os.PathLike, record: CalibrationRecord) -> None:
    """Write ``record`` to ``path`` atomically (temp file, fsync, rename, fsync of the dir).

    The record is serialised and checked before anything is written; on any failure the
    previous file at ``path`` is left as it was and no temp file remains. Raises
    :class:`CalibrationFileError` naming the file.
    """
    path = os.fspath(path)
    try:
        text = json.dumps(record_to_dict(record), indent=2, allow_nan=False) + "\n"
    except (TypeError, ValueError, AttributeError) as e:
        raise CalibrationFileError(f"{path}: cannot serialise the calibration: {e}") from None
    try:
        with atomic_text_writer(path) as f:
            f.write(text)
    except OSError as e:
        raise CalibrationFileError(f"{path}: cannot write calibration: {e.strerror or e}") from None


def check_usable(record: CalibrationRecord, name: str) -> CalibrationRecord:
    """Raise :class:`CalibrationFileError` naming ``name`` when a valid file cannot serve
    for heading: its field strength is not an Earth field in uT (a fit written with
    ``--normalize unit`` or ``field=250``, or of readings in other units). Returns the
    record."""
    lo, hi = PLAUSIBLE_FIELD_UT
    f = record.field_uT
    if f is not None and not lo <= f <= hi:
        raise CalibrationFileError(
            f"{name}: field strength {f:.4g} uT is not an Earth field ({lo:g}-{hi:g} uT): not a calibration "
            f"in uT for heading (written with --normalize unit or field=..., or from readings in other units?)")
    return record


def load_calibration(path: str | os.PathLike) -> CalibrationRecord:
    """Read and validate a calibration file; raises :class:`CalibrationFileError` naming it."""
    name = os.fspath(path)
    try:
        with open(name, "rb") as f:
            raw = f.read()
    except OSError as e:
        raise CalibrationFileUnreadable(f"{name}: cannot read calibration: {e.strerror or e}") from None
    return loads_calibration(raw, name)


def loads_calibration(raw: bytes, name: str = "<bytes>") -> CalibrationRecord:
    """A calibration file's bytes to a validated record; raises :class:`CalibrationFileError`
    naming ``name`` (the only exception malformed content can raise)."""
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise CalibrationFileError(f"{name}: not UTF-8 text ({e.reason} at byte {e.start})") from None
    try:
        d = json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as e:
        raise CalibrationFileError(f"{name}:{e.lineno}:{e.colno}: not valid JSON: {e.msg}") from None
    except ValueError as e:  # NaN / Infinity
        raise CalibrationFileError(f"{name}: not valid calibration JSON: {e}") from None
    return record_from_dict(d, name=name)

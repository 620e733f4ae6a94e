"""Calibration files: JSON, written atomically, validated on load.

Format (``schema_version`` 2)::

    {
      "schema_version": 2,
      "units": {"b": "uT", "C": "1", "temperature": "degC"},
      "C": [[c00, c01, c02], [c10, c11, c12], [c20, c21, c22]],
      "b": [b0, b1, b2],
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
                "source": "fit" | "loaded" | "sensor_fixed" | "file" | ...}, ...]
    }

The model is VectorNav's ``M = C (H - b)`` (:class:`calib.model.HardSoftIron`); the
temperature model has one cubic per parameter in the order of
:meth:`HardSoftIron.params` (C row-major, then b). Optional keys may be absent or null.

``bank`` (:mod:`calib.bank`): up to 8 calibrations the filter accepted earlier, most
recent first; absent or null means empty. Schema 1 (the same layout without ``bank``) is
still read, with an empty bank; a ``bank`` key in a schema-1 file is ignored, as the
schema-1 reader did. Files are always written as schema 2.

Writing: temp file in the same directory, fsync, ``os.replace``, fsync of the directory,
so that a crash or full disk leaves either the old or the new file, never a torn one.
Loading: any defect (unreadable, not JSON, NaN/Infinity, wrong schema version or units,
wrong shapes, singular C, a malformed bank entry...) raises :class:`CalibrationFileError` naming the file.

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
from calib.model import PLAUSIBLE_FIELD_UT, HardSoftIron
from calib.quality import Quality
from calib.temperature import TemperatureModel

__all__ = [
    "SCHEMA_VERSION",
    "READABLE_SCHEMA_VERSIONS",
    "UNITS",
    "CalibrationFileError",
    "CalibrationFileUnreadable",
    "check_usable",
    "CalibrationRecord",
    "save_calibration",
    "load_calibration",
    "loads_calibration",
    "record_to_dict",
    "record_from_dict",
]

#: The schema version written.
SCHEMA_VERSION = 2
#: The schema versions read (1: no bank).
READABLE_SCHEMA_VERSIONS = (1, 2)
UNITS = {"b": "uT", "C": "1", "temperature": "degC"}


class CalibrationFileError(ValueError):
    """A calibration file or payload that cannot be read or written; names the file."""


class CalibrationFileUnreadable(CalibrationFileError):
    """The file exists but the system would not let us read it (permissions, a directory
    in its place, an I/O error): not evidence that its content is bad."""


@dataclass(frozen=True)
class CalibrationRecord:
    """A calibration with its quality and provenance, as stored in a calibration file.

    Attributes:
        calibration: ``M = C (H - b)``.
        quality: quality report at the time of saving, or None.
        field_uT: field strength the scale of C is tied to, uT, or None.
        b_sigma_uT: (3,) 1-sigma of b, uT, or None.
        device: device name/serial, or None.
        created_utc: ISO 8601 UTC time given by the caller, or None.
        source: what produced it (``"fit:ellipsoid"``, ``"online"``, ``"vn100"``...).
        temperature_C: sensor temperature the calibration holds at, or None.
        temperature_model: cubic temperature model of the 12 parameters, or None.
        bank: calibrations the filter accepted earlier, most recent first, at most
            :data:`calib.bank.BANK_MAX_ENTRIES` (8); a list is stored as a tuple.
    """

    calibration: HardSoftIron
    quality: Quality | None = None
    field_uT: float | None = None
    b_sigma_uT: np.ndarray | None = None
    device: str | None = None
    created_utc: str | None = None
    source: str = "unknown"
    temperature_C: float | None = None
    temperature_model: TemperatureModel | None = None
    bank: tuple[StoredCalibration, ...] = ()

    def __post_init__(self) -> None:
        if not isinstance(self.calibration, HardSoftIron):
            raise ValueError("calibration must be a HardSoftIron")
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
        for name in ("device", "created_utc"):
            v = getattr(self, name)
            if v is not None and not isinstance(v, str):
                raise ValueError(f"{name} must be a string or None")
        if not isinstance(self.source, str) or not self.source:
            raise ValueError("source must be a non-empty string")
        object.__setattr__(self, "bank", validate_bank(self.bank))


# -- dict <-> record -------------------------------------------------------------------------


def record_to_dict(record: CalibrationRecord) -> dict:
    """The JSON-ready dict of a record (schema version 2)."""
    cal = record.calibration
    return {
        "schema_version": SCHEMA_VERSION,
        "units": dict(UNITS),
        "C": [[float(v) for v in row] for row in cal.C],
        "b": [float(v) for v in cal.b_uT],
        "quality": None if record.quality is None else record.quality.to_dict(),
        "device": record.device,
        "created_utc": record.created_utc,
        "source": record.source,
        "field_uT": record.field_uT,
        "b_sigma_uT": None if record.b_sigma_uT is None else [float(v) for v in record.b_sigma_uT],
        "temperature_C": record.temperature_C,
        "temperature_model": None if record.temperature_model is None else record.temperature_model.to_dict(),
        "bank": [_stored_to_dict(e) for e in record.bank],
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


def record_from_dict(d: Any, name: str = "<dict>") -> CalibrationRecord:
    """Validate a dict (e.g. a Zenoh payload or a parsed file) into a record.

    Raises :class:`CalibrationFileError` whose message starts with ``name``.
    """
    if not isinstance(d, dict):
        raise CalibrationFileError(f"{name}: expected a JSON object, got {type(d).__name__}")
    readable = " and ".join(str(v) for v in READABLE_SCHEMA_VERSIONS)
    if "schema_version" not in d:
        raise CalibrationFileError(f"{name}: no 'schema_version' (expected {readable})")
    ver = d["schema_version"]
    if not (isinstance(ver, int) and not isinstance(ver, bool)) or ver not in READABLE_SCHEMA_VERSIONS:
        raise CalibrationFileError(f"{name}: unsupported schema_version {ver!r} (this version reads {readable})")
    units = d.get("units")
    if units is not None:
        if not isinstance(units, dict):
            raise CalibrationFileError(f"{name}: 'units' must be an object like {UNITS}")
        for k, want in UNITS.items():
            if k in units and units[k] != want:
                raise CalibrationFileError(f"{name}: units of {k!r} are {units[k]!r}, expected {want!r}")
    for key in ("C", "b"):
        if key not in d:
            raise CalibrationFileError(f"{name}: missing {key!r}")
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
        try:
            tm = TemperatureModel.from_dict(d["temperature_model"])
        except ValueError as e:
            raise CalibrationFileError(f"{name}: {e}") from None
    source = d.get("source", "unknown")
    if not isinstance(source, str) or not source:
        raise CalibrationFileError(f"{name}: 'source' must be a non-empty string, got {source!r}")
    bank = _bank_from_list(d.get("bank"), name) if ver >= 2 else ()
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

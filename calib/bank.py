"""The calibration memory bank: calibrations the filter accepted earlier.

When the active calibration stops explaining the readings (a magnet clipped to the sensor
is removed, the sensor is moved back to its old mount...), the filter can test the stored
ones against the readings and switch back to one that fits instead of learning anew. This
module only holds and validates the entries; the calibration file stores them
(:mod:`calib.persistence`, schema 2, ``"bank"``), the filter decides what goes in.

This module reads no clock: ``accepted_s`` is the filter's sample time given by the caller.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

from calib.model import HardSoftIron

__all__ = ["StoredCalibration", "BANK_MAX_ENTRIES", "BANK_FIELD_RANGE_UT", "validate_bank"]

#: Most entries a bank holds (most recent first).
BANK_MAX_ENTRIES = 8
#: Plausible strength of the field a stored calibration is tied to, uT (Earth: 25-65).
BANK_FIELD_RANGE_UT = (1.0, 1000.0)


def _opt_finite(value: object, what: str) -> float | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{what} must be a number or None, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{what} must be finite, got {value!r}")
    return v


@dataclass(frozen=True)
class StoredCalibration:
    """One calibration the filter accepted earlier.

    Attributes:
        calibration: ``M = C (H - b)`` (finite, C invertible: checked by HardSoftIron).
        field_uT: field strength the scale of C is tied to, uT (1-1000), or None.
        residual_pct: RMS of ``|M| - field`` in % of the field when accepted (>= 0), or None.
        accepted_s: the filter's sample time when it was accepted, s, or None when unknown.
        source: how it came about: ``"fit"``, ``"as_is"`` (readings kept as they came),
            ``"loaded"``, ``"sensor_fixed"``, ``"file"``...
    """

    calibration: HardSoftIron
    field_uT: float | None
    residual_pct: float | None
    accepted_s: float | None
    source: str

    def __post_init__(self) -> None:
        if not isinstance(self.calibration, HardSoftIron):
            raise ValueError(f"calibration must be a HardSoftIron, got {type(self.calibration).__name__}")
        field = _opt_finite(self.field_uT, "field_uT")
        lo, hi = BANK_FIELD_RANGE_UT
        if field is not None and not lo <= field <= hi:
            raise ValueError(f"field_uT must be between {lo:g} and {hi:g} uT or None, got {field!r}")
        residual = _opt_finite(self.residual_pct, "residual_pct")
        if residual is not None and residual < 0:
            raise ValueError(f"residual_pct must be >= 0 or None, got {residual!r}")
        accepted = _opt_finite(self.accepted_s, "accepted_s")
        if not isinstance(self.source, str) or not self.source:
            raise ValueError(f"source must be a non-empty string, got {self.source!r}")
        object.__setattr__(self, "field_uT", field)
        object.__setattr__(self, "residual_pct", residual)
        object.__setattr__(self, "accepted_s", accepted)


def validate_bank(bank: object) -> tuple[StoredCalibration, ...]:
    """``bank`` as a tuple of at most :data:`BANK_MAX_ENTRIES` StoredCalibration; else ValueError."""
    if isinstance(bank, (str, bytes)) or not hasattr(bank, "__iter__"):
        raise ValueError(f"bank must be a sequence of StoredCalibration, got {type(bank).__name__}")
    entries = tuple(bank)  # type: ignore[arg-type]
    for i, e in enumerate(entries):
        if not isinstance(e, StoredCalibration):
            raise ValueError(f"bank entry {i} must be a StoredCalibration, got {type(e).__name__}")
    if len(entries) > BANK_MAX_ENTRIES:
        raise ValueError(f"bank holds at most {BANK_MAX_ENTRIES} calibrations, got {len(entries)}")
    return entries

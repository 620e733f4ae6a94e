"""Earth magnetic field reference: from NOAA's World Magnetic Model or learned from data.

The WMM comes from NOAA's own ``wmm-calculator`` package (module ``wmm``, WMM-2025
coefficients shipped inside the package, works offline). Reference: NOAA NCEI / BGS,
"The US/UK World Magnetic Model for 2025-2030", technical report, 2024.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from ahrs.types import Location
from calib.model import PLAUSIBLE_FIELD_UT

__all__ = ["FieldSource", "FieldReference", "wmm_reference"]


class FieldSource(enum.StrEnum):
    """Where the reference field came from (str-valued)."""

    WMM = "wmm"  # the World Magnetic Model at the configured location
    SETTINGS = "settings"  # FilterSettings.field_strength_uT
    LOADED = "loaded"  # given with a loaded calibration
    PROVISIONAL = "provisional"  # the first plausible reading, until the first accepted fit
    LEARNED = "learned"  # averaged through a given calibration, or from the first ellipsoid fit


@dataclass(frozen=True)
class FieldReference:
    """Field strength and geometry at the device.

    ``dip_deg`` positive means the field points down (northern hemisphere, NED).
    ``declination_deg`` positive means magnetic north is east of true north; None when
    unknown (no location).
    """

    strength_uT: float
    dip_deg: float
    declination_deg: float | None
    source: FieldSource

    def __post_init__(self) -> None:
        lo, hi = PLAUSIBLE_FIELD_UT
        if not (lo <= self.strength_uT <= hi):
            raise ValueError(f"field strength {self.strength_uT} uT is implausible ({lo:g}-{hi:g} uT)")
        if not -90.0 <= self.dip_deg <= 90.0:
            raise ValueError(f"dip {self.dip_deg} deg outside [-90, 90]")


def wmm_reference(location: Location) -> FieldReference:
    """Field strength, dip and declination from WMM-2025 at ``location``."""
    import wmm  # local import: only needed when a location is configured

    model = wmm.wmm_calc()
    model.setup_env(location.lat_deg, location.lon_deg, location.alt_m / 1000.0, unit="km")
    model.setup_time(location.date.year, location.date.month, location.date.day)
    r = model.get_all()
    f_nT = float(np.asarray(r["f"]).reshape(-1)[0])
    inc = float(np.asarray(r["inc"]).reshape(-1)[0])
    dec = float(np.asarray(r["dec"]).reshape(-1)[0])
    return FieldReference(strength_uT=f_nT / 1000.0, dip_deg=inc, declination_deg=dec, source=FieldSource.WMM)

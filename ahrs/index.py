"""The one named index map of the EKF error state (see PX4's generated ``state.h``).

Error state (19): attitude error (3, rad, body frame: q = q_nom * exp(dtheta)),
gyro bias (3, rad/s), hard iron b (3, uT, at the current temperature), soft iron (6, the
unique entries of the symmetric distortion matrix D = C^-1 in the order of
:data:`calib.model.SYM6_INDEX`), the dip (inclination) of the reference field (1, rad),
and the hard iron's temperature slope k (3, uT/C): between two predictions the
temperature changes by dT and b by k dT (the process model; no measurement sees k
directly, the magnetometer sees the b it moves). The field strength is not a
state: soft-iron scale is only observable relative to it, so it is held fixed (WMM,
settings, or learned once from the first accepted fit).
"""

from __future__ import annotations

from typing import NamedTuple

__all__ = ["StateIndex", "IDX"]


class StateIndex(NamedTuple):
    attitude: slice = slice(0, 3)
    gyro_bias: slice = slice(3, 6)
    hard_iron: slice = slice(6, 9)
    soft_iron: slice = slice(9, 15)
    field_dip: slice = slice(15, 16)  # inclination of the reference field, rad
    hard_iron_tempco: slice = slice(16, 19)  # db/dT, uT per deg C
    calibration: slice = slice(6, 19)  # hard iron, soft iron, field dip and the hard iron's slope together
    dim: int = 19


IDX = StateIndex()

"""Aiding sources of the attitude filter, PX4 EKF2 style (``aid_sources/``).

Each source has a *control* part, which decides whether and how its reading is fused this
step and, if not, why not (the field tests, innovation gates and their timeouts, which
states the update may move), and a *fuse* part, which builds its measurement rows
(prediction, Jacobian, innovation, variance). Every source reports the same small
record, :class:`AidSourceRecord`, once per filter output.

================  ==========================================================================
``record``        :class:`AidSourceRecord` and :class:`RejectReason`, shared by all sources
``accel_control`` observation noise with motion, halved at rest; innovation gate; tilt-only gain
``accel_fuse``    low-pass of the specific force (VQF); its rows
``mag_control``   field strength/dip tests and their timeout; innovation gate, its timeout
                  and heading re-acquisition; calibration estimated or used as known; gain mask
``mag_fuse``      delay compensation; calibrated field; rows, innovation and variance
``mag_approach``  what a disturbance's approach taught (heading, calibration), undone at its detection
``rest``          rest detection (low-passes, timer) and the zero-rate (ZARU) rows
================  ==========================================================================

The filter (:mod:`ahrs.filter`) owns the state vector, the covariance and the one stacked
update; the sources own their timers and low-pass states; the settings stay in
:class:`ahrs.types.FilterSettings`. This package imports nothing from ``ahrs.filter``.
Only the record module is imported here (``ahrs.types`` imports it).
"""

from ahrs.aiding.record import AID_SOURCES, AidSourceRecord, RejectReason

__all__ = ["AID_SOURCES", "AidSourceRecord", "RejectReason"]

"""Accelerometer control: how much to trust the specific force, whether to fuse it, and
what it may correct.

* Noise: ``accel_noise_m_s2`` plus ``accel_motion_gain`` per m/s^2 that the raw reading's
  magnitude is off gravity (linear acceleration), halved after 0.5 s at rest.
* Gate: rejected (and flagged disturbed) when its NIS exceeds ``accel_gate_nis``.
* Gain: the accelerometer may correct the tilt only; the update projects its attitude
  gain off the world vertical, so it cannot turn the heading. A fused reading whose NIS
  is over :data:`BIAS_NIS` (chi-square 95 % for 3 degrees of freedom) does not teach the
  gyro bias: the specific force is then unlikely to be gravity alone (a sustained
  acceleration the low-pass does not remove, as in a car), and the tilt error it brings
  would be learned as a bias and integrated into the heading (the simulator's `mixed`
  drive: a bias 0.6-0.9 deg/s off, 12 deg of heading).
"""

from __future__ import annotations

import math

import numpy as np

from ahrs.aiding.record import AidSourceRecord, RejectReason, idle_record
from ahrs.types import FilterSettings

__all__ = ["AccelControl", "BIAS_NIS"]

_NAME = "accel"
_REST_HALVING_S = 0.5  # at rest this long: the specific force is gravity, trust it twice as much
#: a fused reading's NIS above this (chi-square 95 %, 3 dof) corrects the tilt but not the gyro bias
BIAS_NIS = 7.81


class AccelControl:
    """Decisions of the accelerometer source; ``disturbed`` is latched between readings."""

    __slots__ = ("_s", "disturbed", "_idle")

    def __init__(self, settings: FilterSettings) -> None:
        self._s = settings
        self.disturbed = False  # the last reading was rejected by the gate
        self._idle = {r: idle_record(_NAME, r) for r in RejectReason}

    def idle(self, reason: RejectReason) -> AidSourceRecord:
        return self._idle[reason]

    def noise_var(self, accel_raw: np.ndarray, rest_s: float) -> float:
        """Variance of each accel row for this reading (the raw, not low-passed, reading
        tells how much the body accelerates)."""
        s = self._s
        na = math.sqrt(float(accel_raw @ accel_raw))
        sig = s.accel_noise_m_s2 + s.accel_motion_gain * abs(na - s.gravity_m_s2)
        if rest_s > _REST_HALVING_S:
            sig *= 0.5
        return sig * sig

    def gate(self, innovation: np.ndarray, innovation_variance: np.ndarray, nis: float) -> AidSourceRecord:
        """The innovation gate on a reading whose rows were built: its record (fused or
        ``GATE``); sets ``disturbed``."""
        gate = self._s.accel_gate_nis
        if nis > gate:
            self.disturbed = True
            return AidSourceRecord(_NAME, innovation, innovation_variance, nis, nis / gate, False, RejectReason.GATE)
        self.disturbed = False
        return AidSourceRecord(_NAME, innovation, innovation_variance, nis, nis / gate, True, None)

    @staticmethod
    def teaches_bias(record: AidSourceRecord) -> bool:
        """Whether a fused reading may teach the gyro bias (its NIS within :data:`BIAS_NIS`)."""
        return record.nis is None or record.nis <= BIAS_NIS

    #: Rows of a fused reading, leading the stacked update, whose attitude gain is tilt only.
    TILT_ONLY_ROWS = 3

"""The one record every aiding source reports per filter output.

After PX4 EKF2's ``estimator_aid_source1d/2d/3d`` messages: what the source observed
against the prediction (innovation and its variance), the test statistic, whether the
reading was fused and, if not, why not.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

__all__ = ["AID_SOURCES", "AidSourceRecord", "RejectReason", "idle_record"]

#: Names of the aiding sources, in the order of :attr:`ahrs.types.AhrsOutput.aiding`.
AID_SOURCES: tuple[str, ...] = ("accel", "mag", "rest")


class RejectReason(enum.Enum):
    """Why a source did not fuse its reading in this step."""

    NOT_INITIALISED = "not_initialised"  # the filter initialised its attitude from this sample
    NOT_SAMPLED = "not_sampled"  # no (finite) reading in this sample
    NOT_DUE = "not_due"  # no measurement update this sample (updates run at most at update_rate_hz)
    REPEATED = "repeated"  # the magnetometer repeated its last reading bit for bit (a held value)
    NO_REFERENCE = "no_reference"  # no plausible reference field yet: the reading only feeds the batch fit
    STRENGTH = "strength"  # calibrated field strength off the reference (a magnetic disturbance)
    DIP = "dip"  # calibrated field's dip off the reference (strength within tolerance)
    GATE = "gate"  # NIS above the source's innovation gate
    TIMEOUT = "timeout"  # rejected by the gate for its timeout: heading re-acquired, not fused this step
    MOVING = "moving"  # rest: rate or specific force not steady
    SETTLING = "settling"  # rest: still, for less than rest_min_s
    COLLECTING = "collecting"  # rest: at rest, averaging the rate for the next zero-rate update


@dataclass(frozen=True, slots=True)
class AidSourceRecord:
    """One aiding source in one filter output.

    Attributes:
        name: the source, one of :data:`AID_SOURCES`.
        innovation: (n,) reading minus prediction in the source's units (accel m/s^2 of the
            low-passed specific force, mag uT of the raw reading, rest rad/s of the mean
            rate minus the gyro bias); None when no rows were built.
        innovation_variance: (n,) diagonal of the innovation covariance ``S = H P H^T + R``.
        nis: normalised innovation squared ``y^T S^-1 y`` (n dof).
        test_ratio: ``nis`` over the source's innovation gate (PX4's test ratio: above 1
            fails it); None for a source without a gate (rest). A gate may be applied
            only in some states (the magnetometer's, once a calibration exists).
        fused: the reading entered this step's update.
        rejected_reason: why not, None when fused. A reading may be fused with reason None
            and still be flagged disturbed by the filter (a magnetometer disturbed for
            longer than its timeout is used again, with less weight).
    """

    name: str
    innovation: np.ndarray | None
    innovation_variance: np.ndarray | None
    nis: float | None
    test_ratio: float | None
    fused: bool
    rejected_reason: RejectReason | None


_IDLE: dict[tuple[str, RejectReason], AidSourceRecord] = {}


def idle_record(name: str, reason: RejectReason) -> AidSourceRecord:
    """The record of a source that built no rows this step (shared: records are frozen)."""
    rec = _IDLE.get((name, reason))
    if rec is None:
        rec = _IDLE[(name, reason)] = AidSourceRecord(name, None, None, None, None, False, reason)
    return rec

"""Quality of a magnetometer calibration on a set of raw samples.

The status scale 0-3 is that of NXP's sensor-fusion library and ArduPilot's calibration
report (and :class:`ahrs.types.CalStatus`): 0 uncalibrated/unusable, 1 coarse, 2 good,
3 excellent. One policy, :data:`STATUS_POLICY`, decides the levels both here (offline) and
in the filter's online status (:meth:`ahrs.filter.AhrsFilter.calibration_estimate`); all
conditions must hold for a level:

============  =============  ===========  ===================  =========
status        residual_pct   coverage     condition_number     n_samples
============  =============  ===========  ===================  =========
3 excellent   < 1.5 %        > 0.60       <= 3                 >= 100
2 good        <= 5.0 %       >= 0.30      <= 5                 >= 50
1 coarse      <= 10.0 %      >= 0.20      <= 10                >= 20
0 unusable    anything else
============  =============  ===========  ===================  =========

The residual and coverage limits of levels 3 and 2 are the filter's online ones (it also
asks, for 3, that the hard iron be known within 1 uT; for 2, that the calibration explain
the recent readings, :class:`ahrs.calhealth.CalibrationHealth`). The condition-number and
sample-count limits, and the whole of level 1, are offline conditions only (online, 1 is
any calibration in use that does not reach 2).

``residual_pct`` is the RMS of ``|M| - field`` in percent of the field (the "fit error"
NXP reports as a percentage; ArduPilot's "fitness" in mGauss), ``coverage`` the share of
the :func:`calib.buffer.fibonacci_directions` bins (100) visited by the *calibrated*
directions ``M / |M|``, and ``condition_number`` the 2-norm condition number of C (the
axis ratio of the raw ellipsoid; large values mean strong soft iron or a bad fit).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calib.buffer import fibonacci_directions, nearest_bins
from calib.model import HardSoftIron

__all__ = ["Quality", "quality_report", "status_of", "StatusPolicy", "STATUS_POLICY", "COVERAGE_BINS"]

#: Number of direction bins used for ``coverage``.
COVERAGE_BINS = 100
_DIRECTIONS = fibonacci_directions(COVERAGE_BINS)

@dataclass(frozen=True)
class StatusPolicy:
    """The limits of the calibration status levels, shared by the offline report
    (:func:`status_of`) and the filter's online status. Residuals are percent of the field,
    coverage the share of direction bins (0-1)."""

    # 3 excellent: residual below, coverage above (the online limits the benchmarks'
    # status-honesty figures were measured with)
    excellent_max_residual_pct: float = 1.5
    excellent_min_coverage: float = 0.6
    excellent_max_hard_iron_sigma_uT: float = 1.0  # online only: b known this well
    excellent_max_condition_number: float = 3.0  # offline only
    excellent_min_samples: int = 100  # offline only
    # 2 good: residual at most (online, above it the status drops to coarse), coverage at
    # least (online, unless the calibration was given: :class:`ahrs.calhealth.HealthSettings`)
    good_max_residual_pct: float = 5.0
    good_min_coverage: float = 0.3
    good_max_condition_number: float = 5.0  # offline only
    good_min_samples: int = 50  # offline only
    # 1 coarse: offline only (online, coarse is any calibration in use short of good)
    coarse_max_residual_pct: float = 10.0
    coarse_min_coverage: float = 0.2
    coarse_max_condition_number: float = 10.0
    coarse_min_samples: int = 20

    def excellent(self, residual_pct: float, coverage: float) -> bool:
        """Residual and coverage good enough for 3 (the other conditions apart)."""
        return residual_pct < self.excellent_max_residual_pct and coverage > self.excellent_min_coverage

    def residual_good(self, residual_pct: float) -> bool:
        """Residual small enough for 2."""
        return residual_pct <= self.good_max_residual_pct

    def coverage_good(self, coverage: float) -> bool:
        """Coverage enough for 2."""
        return coverage >= self.good_min_coverage


#: The one status policy (offline report and online filter).
STATUS_POLICY = StatusPolicy()


@dataclass(frozen=True)
class Quality:
    """Quality of a calibration on a sample set.

    Attributes:
        residual_pct: RMS of ``|M| - field_uT``, percent of ``field_uT``.
        coverage: share of direction bins visited by the calibrated samples, 0-1.
        condition_number: 2-norm condition number of C.
        status: 0 unusable, 1 coarse, 2 good, 3 excellent (see the module docstring).
        n_samples: samples the report was computed on.
        field_uT: the field strength the residual is measured against.
    """

    residual_pct: float
    coverage: float
    condition_number: float
    status: int
    n_samples: int
    field_uT: float

    def to_dict(self) -> dict:
        return {
            "residual_pct": float(self.residual_pct),
            "coverage": float(self.coverage),
            "condition_number": float(self.condition_number),
            "status": int(self.status),
            "n_samples": int(self.n_samples),
            "field_uT": float(self.field_uT),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Quality":
        """Inverse of :meth:`to_dict`; raises ValueError (KeyError/TypeError wrapped) if malformed."""
        if not isinstance(d, dict):
            raise ValueError(f"quality must be an object, got {type(d).__name__}")
        try:
            q = cls(
                residual_pct=float(d["residual_pct"]),
                coverage=float(d["coverage"]),
                condition_number=float(d["condition_number"]),
                status=int(d["status"]),
                n_samples=int(d["n_samples"]),
                field_uT=float(d["field_uT"]),
            )
        except KeyError as e:
            raise ValueError(f"quality lacks key {e.args[0]!r}") from None
        except (TypeError, ValueError) as e:
            raise ValueError(f"quality has a malformed value: {e}") from None
        vals = (q.residual_pct, q.coverage, q.condition_number, q.field_uT)
        if not all(np.isfinite(vals)):
            raise ValueError("quality contains NaN or infinite values")
        if q.status not in (0, 1, 2, 3):
            raise ValueError(f"quality status must be 0-3, got {q.status}")
        if not 0.0 <= q.coverage <= 1.0:
            raise ValueError(f"quality coverage must be within 0-1, got {q.coverage}")
        return q


def status_of(residual_pct: float, coverage: float, condition_number: float, n_samples: int,
              policy: StatusPolicy = STATUS_POLICY) -> int:
    """Status 0-3 of an offline report by :data:`STATUS_POLICY` (see the module docstring)."""
    p = policy
    if (p.excellent(residual_pct, coverage) and condition_number <= p.excellent_max_condition_number
            and n_samples >= p.excellent_min_samples):
        return 3
    if (p.residual_good(residual_pct) and p.coverage_good(coverage) and condition_number <= p.good_max_condition_number
            and n_samples >= p.good_min_samples):
        return 2
    if (residual_pct <= p.coarse_max_residual_pct and coverage >= p.coarse_min_coverage
            and condition_number <= p.coarse_max_condition_number and n_samples >= p.coarse_min_samples):
        return 1
    return 0


def quality_report(cal: HardSoftIron, raw_uT: np.ndarray, field_uT: float | None = None) -> Quality:
    """Quality of ``cal`` on the raw samples ``raw_uT`` (N, 3).

    ``field_uT`` is the expected field strength (e.g. from the World Magnetic Model); when
    None the mean compensated strength of the samples is used. Non-finite rows are ignored;
    with no finite row at all it raises ValueError (no report of made-up numbers).
    """
    H = np.asarray(raw_uT, dtype=float)
    if H.ndim != 2 or H.shape[1] != 3:
        raise ValueError(f"quality_report needs an (N, 3) array, got shape {H.shape}")
    H = H[np.all(np.isfinite(H), axis=1)]
    if len(H) == 0:
        raise ValueError("quality_report: no finite samples")
    M = cal.apply(H)
    r = np.linalg.norm(M, axis=1)
    if field_uT is None:
        field = float(r.mean())
    else:
        field = float(field_uT)
        if not (np.isfinite(field) and field > 0):
            raise ValueError(f"quality_report: field_uT must be positive, got {field_uT!r}")
    if not field > 0:
        raise ValueError("quality_report: compensated field strength is zero")
    residual_pct = 100.0 * float(np.sqrt(np.mean((r - field) ** 2))) / field
    nz = r > 0
    visited = np.unique(nearest_bins(M[nz], _DIRECTIONS)).size if np.any(nz) else 0
    coverage = visited / COVERAGE_BINS
    cond = float(np.linalg.cond(cal.C))
    return Quality(
        residual_pct=residual_pct,
        coverage=coverage,
        condition_number=cond,
        status=status_of(residual_pct, coverage, cond, len(H)),
        n_samples=int(len(H)),
        field_uT=field,
    )

"""Quality of a magnetometer calibration on a set of raw samples.

The status scale 0-3 is that of NXP's sensor-fusion library and ArduPilot's calibration
report (and :class:`ahrs.types.CalStatus`): 0 uncalibrated/unusable, 1 coarse, 2 good,
3 excellent. Thresholds (all must hold for a level):

============  =============  ===========  ===================  =========
status        residual_pct   coverage     condition_number     n_samples
============  =============  ===========  ===================  =========
3 excellent   <= 1.0 %       >= 0.80      <= 3                 >= 100
2 good        <= 3.0 %       >= 0.50      <= 5                 >= 50
1 coarse      <= 10.0 %      >= 0.20      <= 10                >= 20
0 unusable    anything else
============  =============  ===========  ===================  =========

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

__all__ = ["Quality", "quality_report", "status_of", "STATUS_THRESHOLDS", "COVERAGE_BINS"]

#: Number of direction bins used for ``coverage``.
COVERAGE_BINS = 100
_DIRECTIONS = fibonacci_directions(COVERAGE_BINS)

#: (status, max residual %, min coverage, max condition number, min samples), best first.
STATUS_THRESHOLDS: tuple[tuple[int, float, float, float, int], ...] = (
    (3, 1.0, 0.80, 3.0, 100),
    (2, 3.0, 0.50, 5.0, 50),
    (1, 10.0, 0.20, 10.0, 20),
)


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


def status_of(residual_pct: float, coverage: float, condition_number: float, n_samples: int) -> int:
    """Status 0-3 from the thresholds of :data:`STATUS_THRESHOLDS`."""
    for status, res_max, cov_min, cond_max, n_min in STATUS_THRESHOLDS:
        if residual_pct <= res_max and coverage >= cov_min and condition_number <= cond_max and n_samples >= n_min:
            return status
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

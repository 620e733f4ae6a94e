"""The hard/soft-iron magnetometer model of the VectorNav calibration notes.

    M = C (H - b)

``H`` is the raw reading (uT, sensor frame), ``b`` the hard-iron offset (uT), ``C`` the
3x3 soft-iron compensation matrix, ``M`` the compensated field.  The 12 parameters are
ordered as VectorNav's register 23: the 9 entries of ``C`` row by row, then ``b``.

This one module applies, composes and normalises the model; the batch fits and the EKF
both call it (see x-io Fusion's ``FusionModelMagnetic`` for the same habit).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["HardSoftIron", "sym6_to_mat", "SYM6_INDEX", "PLAUSIBLE_FIELD_UT"]

#: Field strengths (uT) a calibrated field (or a reference) may have: the Earth field is
#: 22-67 uT; beyond this a reading is no Earth field in uT (a unit-normalised fit, say).
PLAUSIBLE_FIELD_UT = (5.0, 200.0)

# Order of the 6 unique entries of a symmetric 3x3 matrix as used by the EKF's soft-iron
# error state: (00, 11, 22, 01, 02, 12).
SYM6_INDEX: tuple[tuple[int, int], ...] = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))


#: No soft-iron matrix comes near this (a real one is within 0.2-5 per entry); beyond it
#: the determinant would overflow.
_MAX_ABS_C = 1e6


def sym6_to_mat(s: np.ndarray) -> np.ndarray:
    """Symmetric 3x3 matrix from its 6 unique entries (order :data:`SYM6_INDEX`)."""
    return np.array([[s[0], s[3], s[4]], [s[3], s[1], s[5]], [s[4], s[5], s[2]]], dtype=float)


@dataclass(frozen=True)
class HardSoftIron:
    """Magnetometer calibration ``M = C (H - b)``.

    Attributes:
        C: 3x3 soft-iron compensation matrix (dimensionless).
        b_uT: hard-iron offset, uT, sensor frame.
    """

    C: np.ndarray
    b_uT: np.ndarray

    def __post_init__(self) -> None:
        C = np.array(self.C, dtype=float)
        b = np.array(self.b_uT, dtype=float).reshape(-1)
        if C.shape != (3, 3):
            raise ValueError(f"soft-iron matrix C must be 3x3, got shape {C.shape}")
        if b.shape != (3,):
            raise ValueError(f"hard-iron offset b must have 3 values, got shape {b.shape}")
        if not (np.all(np.isfinite(C)) and np.all(np.isfinite(b))):
            raise ValueError("calibration contains NaN or infinite values")
        if np.max(np.abs(C)) > _MAX_ABS_C:
            raise ValueError(f"soft-iron matrix C has an entry beyond {_MAX_ABS_C:g}")
        if abs(np.linalg.det(C)) < 1e-9:
            raise ValueError("soft-iron matrix C is singular")
        C.setflags(write=False)
        b.setflags(write=False)
        object.__setattr__(self, "C", C)
        object.__setattr__(self, "b_uT", b)

    # -- construction -------------------------------------------------------------------
    @classmethod
    def identity(cls) -> "HardSoftIron":
        return cls(np.eye(3), np.zeros(3))

    @classmethod
    def from_params(cls, p: np.ndarray) -> "HardSoftIron":
        """From the 12 parameters: C row-major (9), then b (3), as VN register 23."""
        p = np.asarray(p, dtype=float).reshape(-1)
        if p.shape != (12,):
            raise ValueError(f"expected 12 calibration parameters, got {p.size}")
        return cls(p[:9].reshape(3, 3), p[9:])

    def params(self) -> np.ndarray:
        """The 12 parameters: C row-major, then b."""
        return np.concatenate([self.C.reshape(-1), self.b_uT])

    # -- use ---------------------------------------------------------------------------
    def apply(self, H: np.ndarray) -> np.ndarray:
        """Compensate raw readings: ``M = C (H - b)``; ``H`` is (3,) or (N, 3)."""
        H = np.asarray(H, dtype=float)
        return (H - self.b_uT) @ self.C.T

    def compose(self, inner: "HardSoftIron") -> "HardSoftIron":
        """The calibration equal to applying ``inner`` first, then ``self``.

        ``self.apply(inner.apply(H)) = C2 (C1 (H - b1) - b2) = C2 C1 (H - (b1 + C1^-1 b2))``.
        """
        C = self.C @ inner.C
        b = inner.b_uT + np.linalg.solve(inner.C, self.b_uT)
        return HardSoftIron(C, b)

    def scaled(self, factor: float) -> "HardSoftIron":
        """Same centre, C multiplied by ``factor`` (changes the compensated field strength)."""
        return HardSoftIron(self.C * float(factor), self.b_uT)

    # -- normalisation -----------------------------------------------------------------
    def normalized(self, mode: str, raw: np.ndarray | None = None, field_uT: float | None = None) -> "HardSoftIron":
        """Rescale C; the shape (ellipsoid axes directions and ratios) is unchanged.

        ``mode``:
          * ``"minor-axis"``: keep the minor axis of the raw ellipsoid: the smallest
            singular value of C^-1 becomes 1, so C's largest singular value is 1
            (VectorNav's worked example).
          * ``"unit"``: compensated field of unit strength (needs ``raw`` readings).
          * ``"field"``: compensated field of ``field_uT`` (needs ``raw`` readings).
        """
        if mode == "minor-axis":
            return self.scaled(1.0 / float(np.linalg.svd(self.C, compute_uv=False)[0]))
        if mode in ("unit", "field"):
            if raw is None:
                raise ValueError(f"normalisation {mode!r} needs the raw readings")
            target = 1.0 if mode == "unit" else field_uT
            if target is None or not np.isfinite(target) or target <= 0:
                raise ValueError("normalisation 'field' needs a positive field_uT")
            mean_norm = float(np.mean(np.linalg.norm(self.apply(raw), axis=-1)))
            if not mean_norm > 0:
                raise ValueError("compensated field strength is zero; cannot normalise")
            return self.scaled(target / mean_norm)
        raise ValueError(f"unknown normalisation {mode!r}; accepted: minor-axis, unit, field")

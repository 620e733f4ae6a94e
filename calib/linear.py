"""The linear sensor model of the VectorNav calibration notes (magnetometer, accelerometer,
gyroscope alike):

    corrected = A diag(1/s) (reading - bias)

``A`` is the misalignment matrix with a unit diagonal (cross-axis coupling), ``s`` the
per-axis scale factors, ``bias`` the offset in the sensor's units (uT, m/s^2 or rad/s).
See VectorNav AN012 and the VN-100 user manual (UM001, "IMU Configuration Registers"),
and e.g. D. Tedaldi, A. Pretto, E. Menegatti, "A robust and easy to implement method for
IMU calibration without external equipments", ICRA 2014, for the same factorisation.

For a magnetometer the model is a :class:`calib.model.HardSoftIron` with
``C = A diag(1/s)`` and ``b = bias`` (:meth:`LinearSensorModel.to_hard_soft_iron`).

Flat parameter vector (12): the 6 off-diagonal entries of ``A`` in row order
(A01, A02, A10, A12, A20, A21), then ``s`` (3), then ``bias`` (3).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calib.model import HardSoftIron

__all__ = ["LinearSensorModel", "OFFDIAG_INDEX"]

#: Order of the off-diagonal entries of the misalignment matrix in the flat parameters.
OFFDIAG_INDEX: tuple[tuple[int, int], ...] = ((0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1))


@dataclass(frozen=True)
class LinearSensorModel:
    """``corrected = misalignment @ diag(1/scale) @ (reading - bias)``.

    Attributes:
        misalignment: 3x3, unit diagonal (checked), non-singular.
        scale: (3,) scale factors, non-zero (dimensionless: raw units per true unit).
        bias: (3,) offset in the reading's units.
    """

    misalignment: np.ndarray
    scale: np.ndarray
    bias: np.ndarray

    def __post_init__(self) -> None:
        A = np.array(self.misalignment, dtype=float)
        s = np.array(self.scale, dtype=float).reshape(-1)
        b = np.array(self.bias, dtype=float).reshape(-1)
        if A.shape != (3, 3):
            raise ValueError(f"misalignment must be 3x3, got shape {A.shape}")
        if s.shape != (3,) or b.shape != (3,):
            raise ValueError(f"scale and bias must have 3 values, got shapes {s.shape}, {b.shape}")
        if not (np.all(np.isfinite(A)) and np.all(np.isfinite(s)) and np.all(np.isfinite(b))):
            raise ValueError("linear sensor model contains NaN or infinite values")
        if not np.allclose(np.diag(A), 1.0, rtol=0.0, atol=1e-9):
            raise ValueError(f"misalignment matrix must have a unit diagonal, got {np.diag(A).tolist()}")
        np.fill_diagonal(A, 1.0)
        if np.any(s == 0.0):
            raise ValueError(f"scale factors must be non-zero, got {s.tolist()}")
        if abs(np.linalg.det(A)) < 1e-9:
            raise ValueError("misalignment matrix is singular")
        for a in (A, s, b):
            a.setflags(write=False)
        object.__setattr__(self, "misalignment", A)
        object.__setattr__(self, "scale", s)
        object.__setattr__(self, "bias", b)

    @classmethod
    def identity(cls) -> "LinearSensorModel":
        return cls(np.eye(3), np.ones(3), np.zeros(3))

    @property
    def matrix(self) -> np.ndarray:
        """The combined matrix ``A diag(1/s)``."""
        return self.misalignment / self.scale[None, :]

    def apply(self, reading: np.ndarray) -> np.ndarray:
        """Correct a reading (3,) or readings (N, 3)."""
        r = np.asarray(reading, dtype=float)
        return (r - self.bias) @ self.matrix.T

    def invert(self, corrected: np.ndarray) -> np.ndarray:
        """The reading that gives ``corrected``: ``s * (A^-1 corrected) + bias``."""
        c = np.asarray(corrected, dtype=float)
        x = np.linalg.solve(self.misalignment, np.atleast_2d(c).T).T.reshape(c.shape)
        return x * self.scale + self.bias

    # -- parameters ----------------------------------------------------------------------
    def params(self) -> np.ndarray:
        """Flat 12 parameters: off-diagonals of A (``OFFDIAG_INDEX``), scale, bias."""
        off = [self.misalignment[i, j] for i, j in OFFDIAG_INDEX]
        return np.concatenate([off, self.scale, self.bias])

    @classmethod
    def from_params(cls, p: np.ndarray) -> "LinearSensorModel":
        p = np.asarray(p, dtype=float).reshape(-1)
        if p.shape != (12,):
            raise ValueError(f"expected 12 linear-model parameters, got {p.size}")
        A = np.eye(3)
        for k, (i, j) in enumerate(OFFDIAG_INDEX):
            A[i, j] = p[k]
        return cls(A, p[6:9], p[9:12])

    # -- magnetometer bridge -------------------------------------------------------------
    def to_hard_soft_iron(self) -> HardSoftIron:
        """The same correction as ``M = C (H - b)``: ``C = A diag(1/s)``, ``b = bias``."""
        return HardSoftIron(self.matrix, self.bias)

    @classmethod
    def from_hard_soft_iron(cls, cal: HardSoftIron) -> "LinearSensorModel":
        """Factor ``C = A diag(1/s)`` with a unit diagonal in ``A`` (needs ``C[j, j] != 0``)."""
        d = np.diag(cal.C)
        if np.any(d == 0.0):
            raise ValueError("soft-iron matrix has a zero diagonal entry; no unit-diagonal factorisation")
        scale = 1.0 / d
        return cls(cal.C * scale[None, :], scale, cal.b_uT)

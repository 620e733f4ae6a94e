"""Temperature dependence of calibration parameters, as the VectorNav notes model it.

Every coefficient ``c`` of a parameter vector (e.g. the 12 of ``M = C (H - b)``) is a cubic
in ``dT = T - 25 degC``:

    c(T) = c0 + c1 dT + c2 dT^2 + c3 dT^3

(VectorNav AN012 / the VN-100 user manual's temperature-compensation registers use the
same cubic form about a reference temperature.)

Outside the temperature range it was fitted on, a cubic runs away quickly; a model that
knows its range (``range_C``) therefore evaluates at the nearest end of the range.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calib.model import HardSoftIron

__all__ = [
    "REFERENCE_TEMPERATURE_C",
    "TemperatureModel",
    "TemperatureFitError",
    "fit_temperature_model",
    "auto_degree",
    "hard_soft_iron_at",
    "fit_hard_soft_iron_temperature",
]

REFERENCE_TEMPERATURE_C = 25.0
_DT_SCALE = 10.0  # dT is divided by this inside the least squares, for conditioning


class TemperatureFitError(ValueError):
    """Not enough distinct temperatures (or bad data) for the requested fit."""


@dataclass(frozen=True)
class TemperatureModel:
    """Cubic temperature model of a parameter vector of length P.

    Attributes:
        coeffs: (P, 4) ``[c0, c1, c2, c3]`` per parameter, with ``dT = T - reference_C`` in
            deg C (c1 per degC, c2 per degC^2, c3 per degC^3).
        reference_C: the reference temperature, 25 deg C.
        range_C: (low, high) temperatures the model was fitted over, or None (no clamp).
    """

    coeffs: np.ndarray
    reference_C: float = REFERENCE_TEMPERATURE_C
    range_C: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        c = np.array(self.coeffs, dtype=float)
        if c.ndim != 2 or c.shape[1] != 4 or c.shape[0] < 1:
            raise ValueError(f"temperature coefficients must have shape (P, 4), got {c.shape}")
        if not np.all(np.isfinite(c)):
            raise ValueError("temperature coefficients contain NaN or infinite values")
        ref = float(self.reference_C)
        if not np.isfinite(ref):
            raise ValueError("reference temperature must be finite")
        rng = None
        if self.range_C is not None:
            lo, hi = (float(v) for v in self.range_C)
            if not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi):
                raise ValueError(f"temperature range must be finite with low <= high, got {self.range_C!r}")
            rng = (lo, hi)
        c.setflags(write=False)
        object.__setattr__(self, "coeffs", c)
        object.__setattr__(self, "reference_C", ref)
        object.__setattr__(self, "range_C", rng)

    @property
    def n_params(self) -> int:
        return int(self.coeffs.shape[0])

    @classmethod
    def constant(cls, params: np.ndarray) -> "TemperatureModel":
        """A model without temperature dependence."""
        p = np.asarray(params, dtype=float).reshape(-1)
        c = np.zeros((p.size, 4))
        c[:, 0] = p
        return cls(c)

    def evaluate(self, temp_C: float | np.ndarray) -> np.ndarray:
        """Parameters at ``temp_C``: (P,) for a scalar, (K, P) for K temperatures."""
        t = np.asarray(temp_C, dtype=float)
        if not np.all(np.isfinite(t)):
            raise ValueError("temperature must be finite")
        if self.range_C is not None:
            t = np.clip(t, *self.range_C)
        dT = t - self.reference_C
        powers = np.stack([np.ones_like(dT), dT, dT * dT, dT * dT * dT], axis=-1)
        return powers @ self.coeffs.T

    def to_dict(self) -> dict:
        return {
            "reference_C": self.reference_C,
            "coeffs": self.coeffs.tolist(),
            "range_C": None if self.range_C is None else list(self.range_C),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "TemperatureModel":
        """Inverse of :meth:`to_dict`; raises ValueError when malformed."""
        if not isinstance(d, dict):
            raise ValueError(f"temperature_model must be an object, got {type(d).__name__}")
        if "coeffs" not in d:
            raise ValueError("temperature_model lacks 'coeffs'")
        try:
            coeffs = np.array(d["coeffs"], dtype=float)
            ref = float(d.get("reference_C", REFERENCE_TEMPERATURE_C))
        except (TypeError, ValueError) as e:
            raise ValueError(f"temperature_model has malformed values: {e}") from None
        rng = d.get("range_C")
        if rng is not None:
            if not isinstance(rng, (list, tuple)) or len(rng) != 2:
                raise ValueError(f"temperature_model range_C must be [low, high], got {rng!r}")
            try:
                rng = (float(rng[0]), float(rng[1]))
            except (TypeError, ValueError):
                raise ValueError(f"temperature_model range_C must be numbers, got {rng!r}") from None
        return cls(coeffs, ref, rng)


def auto_degree(n_distinct: int) -> int:
    """Degree used when none is given: ``min(3, n_distinct - 1)``.

    One temperature gives a constant, two a line, three a parabola, four or more a cubic.
    """
    if n_distinct < 1:
        raise TemperatureFitError("no temperatures to fit")
    return min(3, n_distinct - 1)


def fit_temperature_model(
    temps_C: np.ndarray,
    params: np.ndarray,
    degree: int | None = None,
    reference_C: float = REFERENCE_TEMPERATURE_C,
) -> TemperatureModel:
    """Least-squares fit of each column of ``params`` (K, P) as a polynomial in ``T - 25``.

    ``degree`` (0-3) defaults to :func:`auto_degree` of the number of distinct temperatures;
    an explicit degree needs at least ``degree + 1`` distinct temperatures, else
    :class:`TemperatureFitError`. Unused higher coefficients are 0. The model remembers the
    fitted range and holds its end values outside it.
    """
    T = np.asarray(temps_C, dtype=float).reshape(-1)
    P = np.asarray(params, dtype=float)
    if P.ndim == 1:
        P = P[:, None]
    if P.ndim != 2 or P.shape[0] != T.size:
        raise TemperatureFitError(f"params must have shape (K, P) with K = {T.size} temperatures, got {P.shape}")
    if T.size == 0:
        raise TemperatureFitError("no temperatures to fit")
    if not (np.all(np.isfinite(T)) and np.all(np.isfinite(P))):
        raise TemperatureFitError("temperatures or parameters contain NaN or infinite values")
    n_distinct = int(np.unique(T).size)
    if degree is None:
        degree = auto_degree(n_distinct)
    elif isinstance(degree, bool) or not (isinstance(degree, (int, np.integer)) and 0 <= degree <= 3):
        raise TemperatureFitError(f"degree must be an integer 0-3, got {degree!r}")
    elif n_distinct < degree + 1:
        raise TemperatureFitError(
            f"a degree-{degree} temperature model needs at least {degree + 1} distinct temperatures, got {n_distinct}"
        )
    x = (T - reference_C) / _DT_SCALE
    V = np.stack([x**k for k in range(degree + 1)], axis=1)
    sol, *_ = np.linalg.lstsq(V, P, rcond=None)  # (degree+1, P)
    coeffs = np.zeros((P.shape[1], 4))
    coeffs[:, : degree + 1] = (sol / (_DT_SCALE ** np.arange(degree + 1))[:, None]).T
    return TemperatureModel(coeffs, reference_C, (float(T.min()), float(T.max())))


def hard_soft_iron_at(model: TemperatureModel, temp_C: float) -> HardSoftIron:
    """The calibration ``M = C (H - b)`` at ``temp_C`` from a model over its 12 parameters."""
    if model.n_params != 12:
        raise ValueError(f"a hard/soft-iron temperature model has 12 parameters, this one {model.n_params}")
    return HardSoftIron.from_params(model.evaluate(float(temp_C)))


def fit_hard_soft_iron_temperature(
    temps_C: np.ndarray, calibrations: list[HardSoftIron], degree: int | None = None
) -> TemperatureModel:
    """Fit a temperature model to calibrations found at several temperatures.

    The calibrations should share one normalisation (e.g. all fitted with the same field
    strength), or the scale of C varies for reasons other than temperature.
    """
    if len(calibrations) == 0:
        raise TemperatureFitError("no calibrations to fit")
    P = np.stack([c.params() for c in calibrations])
    return fit_temperature_model(temps_C, P, degree)

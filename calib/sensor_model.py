"""The whole-IMU sensor model of the VectorNav calibration notes, at a temperature.

Every sensor (gyroscope, accelerometer, magnetometer) has the linear model

    corrected = A diag(1/s) (reading - bias)          (calib.linear.LinearSensorModel)

and every one of its 12 coefficients may be a cubic in ``dT = T - 25 C``
(calib.temperature.TemperatureModel). For the magnetometer the same model is written
``M = C (H - b)`` with ``C = A diag(1/s)`` and ``b = bias``; its 12 temperature-dependent
parameters are those of :meth:`calib.model.HardSoftIron.params` (C row-major, then b).

Outside the temperature range a model was fitted over, the end values hold and the
reading is flagged (``out_of_range``); a reading without a temperature is corrected at
the reference temperature (25 C) and flagged too (``no_temperature``) when the model
depends on temperature at all.

This module is pure: arrays and floats in, arrays and flags out; no clock, no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calib.linear import LinearSensorModel
from calib.model import HardSoftIron
from calib.temperature import TemperatureModel

__all__ = ["SensorModel", "MagModel", "ImuCalibration", "Corrected", "correct_readings"]


def _depends_on_temperature(tm: TemperatureModel) -> bool:
    return bool(np.any(tm.coeffs[:, 1:] != 0.0))


def _at(tm: TemperatureModel, temp_C: float | None) -> tuple[np.ndarray, bool]:
    """Parameters at ``temp_C`` and whether the reading is flagged (no temperature where
    the model needs one, or outside the fitted range)."""
    if temp_C is None or not np.isfinite(temp_C):
        return tm.evaluate(tm.reference_C), _depends_on_temperature(tm)
    flagged = False
    if tm.range_C is not None and _depends_on_temperature(tm):
        lo, hi = tm.range_C
        flagged = not lo <= temp_C <= hi
    return tm.evaluate(float(temp_C)), flagged


def _check_over_range(tm: TemperatureModel, scale_of, matrix_of) -> None:
    """Every temperature of the range (and the reference) must give a valid model whose
    scale factors and matrix determinant keep one sign: a model that passes through a
    zero scale or a singular matrix inside its range is refused (ValueError)."""
    temps = [tm.reference_C]
    if tm.range_C is not None and _depends_on_temperature(tm):
        temps += list(np.linspace(tm.range_C[0], tm.range_C[1], 41))
    P = tm.evaluate(np.array(temps))
    dets = [np.linalg.det(matrix_of(p)) for p in P]  # constructors raise on a bad one
    if min(dets) * max(dets) <= 0:
        raise ValueError("the model's matrix becomes singular inside its temperature range")
    if scale_of is not None:
        S = np.array([scale_of(p) for p in P])
        if np.any(S.min(axis=0) * S.max(axis=0) <= 0):
            raise ValueError("a scale factor passes through zero inside the model's temperature range")


@dataclass(frozen=True)
class SensorModel:
    """A gyroscope's or accelerometer's linear model, its 12 parameters (in the order of
    :meth:`LinearSensorModel.params`) each a cubic in temperature.

    Attributes:
        temperature_model: 12 parameters x 4 coefficients; a constant model (c1..c3 = 0)
            for a calibration without temperature dependence.
    """

    temperature_model: TemperatureModel

    def __post_init__(self) -> None:
        if not isinstance(self.temperature_model, TemperatureModel):
            raise ValueError("temperature_model must be a TemperatureModel")
        if self.temperature_model.n_params != 12:
            raise ValueError(f"a sensor model has 12 parameters, this one {self.temperature_model.n_params}")
        _check_over_range(self.temperature_model, lambda p: LinearSensorModel.from_params(p).scale,
                          lambda p: LinearSensorModel.from_params(p).misalignment)

    @classmethod
    def constant(cls, linear: LinearSensorModel) -> "SensorModel":
        return cls(TemperatureModel.constant(linear.params()))

    @classmethod
    def identity(cls) -> "SensorModel":
        return cls.constant(LinearSensorModel.identity())

    @property
    def depends_on_temperature(self) -> bool:
        return _depends_on_temperature(self.temperature_model)

    @property
    def range_C(self) -> tuple[float, float] | None:
        return self.temperature_model.range_C

    def at(self, temp_C: float | None) -> LinearSensorModel:
        """The linear model at ``temp_C`` (held at the range's ends; 25 C when None)."""
        return LinearSensorModel.from_params(_at(self.temperature_model, temp_C)[0])

    def apply(self, reading: np.ndarray, temp_C: float | None) -> tuple[np.ndarray, bool]:
        """(corrected reading, flagged)."""
        p, flagged = _at(self.temperature_model, temp_C)
        return LinearSensorModel.from_params(p).apply(reading), flagged


@dataclass(frozen=True)
class MagModel:
    """The magnetometer's ``M = C (H - b)``, its 12 parameters (C row-major, then b) each
    a cubic in temperature."""

    temperature_model: TemperatureModel

    def __post_init__(self) -> None:
        if not isinstance(self.temperature_model, TemperatureModel):
            raise ValueError("temperature_model must be a TemperatureModel")
        if self.temperature_model.n_params != 12:
            raise ValueError(f"a magnetometer model has 12 parameters, this one {self.temperature_model.n_params}")
        _check_over_range(self.temperature_model, None, lambda p: HardSoftIron.from_params(p).C)

    @classmethod
    def constant(cls, cal: HardSoftIron) -> "MagModel":
        return cls(TemperatureModel.constant(cal.params()))

    @property
    def depends_on_temperature(self) -> bool:
        return _depends_on_temperature(self.temperature_model)

    @property
    def range_C(self) -> tuple[float, float] | None:
        return self.temperature_model.range_C

    @property
    def reference(self) -> HardSoftIron:
        """The calibration at the reference temperature (25 C)."""
        return self.at(self.temperature_model.reference_C)

    def at(self, temp_C: float | None) -> HardSoftIron:
        return HardSoftIron.from_params(_at(self.temperature_model, temp_C)[0])

    def apply(self, H: np.ndarray, temp_C: float | None) -> tuple[np.ndarray, bool]:
        """(compensated field ``C(T) (H - b(T))``, flagged)."""
        p, flagged = _at(self.temperature_model, temp_C)
        return HardSoftIron.from_params(p).apply(H), flagged

    def to_reference(self, H: np.ndarray, temp_C: float | None) -> tuple[np.ndarray, bool]:
        """The raw reading this sensor would give at the reference temperature:
        ``b(Tr) + C(Tr)^-1 C(T) (H - b(T))``, so that the reference calibration applied to
        it equals the full model at ``T``. The online calibration learns on these."""
        p, flagged = _at(self.temperature_model, temp_C)
        cal_T = HardSoftIron.from_params(p)
        ref = self.reference
        M = cal_T.apply(H)
        return ref.b_uT + np.linalg.solve(ref.C, np.asarray(M, dtype=float).T).T, flagged


@dataclass(frozen=True)
class Corrected:
    """Readings after the sensor models, with what was flagged."""

    gyro_rad_s: np.ndarray | None
    accel_m_s2: np.ndarray | None
    mag_uT: np.ndarray | None
    out_of_range: frozenset[str]  # sensors whose temperature was outside (or absent from) their model's range


@dataclass(frozen=True)
class ImuCalibration:
    """The sensor models of one IMU; ``None`` for a sensor without one (its readings pass
    unchanged)."""

    gyro: SensorModel | None = None
    accel: SensorModel | None = None
    mag: MagModel | None = None

    def __post_init__(self) -> None:
        for name, typ in (("gyro", SensorModel), ("accel", SensorModel), ("mag", MagModel)):
            v = getattr(self, name)
            if v is not None and not isinstance(v, typ):
                raise ValueError(f"{name} must be a {typ.__name__} or None")

    @property
    def empty(self) -> bool:
        return self.gyro is None and self.accel is None and self.mag is None


def correct_readings(
    cal: ImuCalibration,
    gyro_rad_s: np.ndarray | None,
    accel_m_s2: np.ndarray | None,
    mag_uT: np.ndarray | None,
    temp_C: float | None,
    mag_to_reference: bool = True,
) -> Corrected:
    """Apply the IMU's sensor models to one sample's readings at its temperature.

    The gyroscope and accelerometer get their full models. The magnetometer, when
    ``mag_to_reference`` (the filter calibrates it, online or from the loaded reference
    calibration), is mapped to its reference temperature (:meth:`MagModel.to_reference`);
    otherwise it is fully compensated (:meth:`MagModel.apply`).
    """
    flagged: set[str] = set()
    g, a, m = gyro_rad_s, accel_m_s2, mag_uT
    if cal.gyro is not None and g is not None:
        g, f = cal.gyro.apply(g, temp_C)
        if f:
            flagged.add("gyro")
    if cal.accel is not None and a is not None:
        a, f = cal.accel.apply(a, temp_C)
        if f:
            flagged.add("accel")
    if cal.mag is not None and m is not None:
        m, f = (cal.mag.to_reference if mag_to_reference else cal.mag.apply)(m, temp_C)
        if f:
            flagged.add("mag")
    return Corrected(g, a, m, frozenset(flagged))


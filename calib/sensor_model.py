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

import math
from dataclasses import dataclass

import numpy as np

from calib.linear import LinearSensorModel
from calib.model import HardSoftIron
from calib.temperature import REFERENCE_TEMPERATURE_C, TemperatureModel, fit_temperature_model

__all__ = ["SensorModel", "MagModel", "ImuCalibration", "Corrected", "correct_readings", "refine_mag_model",
           "ImuCorrector"]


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


def _check_model(tm: TemperatureModel, what: str, scale_of, matrix_of) -> None:
    """A 12-parameter temperature model valid over its range (ValueError otherwise)."""
    if not isinstance(tm, TemperatureModel):
        raise ValueError("temperature_model must be a TemperatureModel")
    if tm.n_params != 12:
        raise ValueError(f"a {what} model has 12 parameters, this one {tm.n_params}")
    _check_over_range(tm, scale_of, matrix_of)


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


class _TemperatureDependent:
    """What both models say of their temperature model (``self.temperature_model``)."""

    temperature_model: TemperatureModel

    @property
    def depends_on_temperature(self) -> bool:
        return _depends_on_temperature(self.temperature_model)

    @property
    def range_C(self) -> tuple[float, float] | None:
        return self.temperature_model.range_C


@dataclass(frozen=True)
class SensorModel(_TemperatureDependent):
    """A gyroscope's or accelerometer's linear model, its 12 parameters (in the order of
    :meth:`LinearSensorModel.params`) each a cubic in temperature.

    Attributes:
        temperature_model: 12 parameters x 4 coefficients; a constant model (c1..c3 = 0)
            for a calibration without temperature dependence.
    """

    temperature_model: TemperatureModel

    def __post_init__(self) -> None:
        _check_model(self.temperature_model, "sensor", lambda p: LinearSensorModel.from_params(p).scale,
                     lambda p: LinearSensorModel.from_params(p).misalignment)

    @classmethod
    def constant(cls, linear: LinearSensorModel) -> "SensorModel":
        return cls(TemperatureModel.constant(linear.params()))

    @classmethod
    def identity(cls) -> "SensorModel":
        return cls.constant(LinearSensorModel.identity())

    def at(self, temp_C: float | None) -> LinearSensorModel:
        """The linear model at ``temp_C`` (held at the range's ends; 25 C when None)."""
        return LinearSensorModel.from_params(_at(self.temperature_model, temp_C)[0])

    @property
    def removes_bias(self) -> bool:
        """Whether the model takes a bias off the readings (any bias coefficient non-zero;
        parameters 9-11 are the bias): a scale-only model leaves the raw bias to the filter."""
        return bool(np.any(np.asarray(self.temperature_model.coeffs)[9:12] != 0.0))

    def apply(self, reading: np.ndarray, temp_C: float | None) -> tuple[np.ndarray, bool]:
        """(corrected reading, flagged)."""
        p, flagged = _at(self.temperature_model, temp_C)
        return LinearSensorModel.from_params(p).apply(reading), flagged


@dataclass(frozen=True)
class MagModel(_TemperatureDependent):
    """The magnetometer's ``M = C (H - b)``, its 12 parameters (C row-major, then b) each
    a cubic in temperature."""

    temperature_model: TemperatureModel

    def __post_init__(self) -> None:
        _check_model(self.temperature_model, "magnetometer", None, lambda p: HardSoftIron.from_params(p).C)

    @classmethod
    def constant(cls, cal: HardSoftIron) -> "MagModel":
        return cls(TemperatureModel.constant(cal.params()))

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



#: Temperatures at which the refined hard iron is sampled for its cubic fit.
_REFINE_GRID_POINTS = 81
#: The span fitted about the reference when a temperature-dependent C has no range.
_REFINE_DEFAULT_HALF_SPAN_C = 20.0


def refine_mag_model(
    model: MagModel | None,
    learned: HardSoftIron,
    hard_iron_slope_uT_per_C: np.ndarray | None = None,
    range_C: tuple[float, float] | None = None,
) -> MagModel:
    """The whole magnetometer model after a filter refined ``model`` online.

    The filter saw the readings mapped to the reference temperature,
    ``H_ref(T) = b_r + C_r^-1 C(T) (H - b(T))`` (:meth:`MagModel.to_reference`; the
    identity when ``model`` is None), and learned on them ``learned`` = ``C_L``, ``b_L``
    and a residual hard-iron slope ``k`` (uT/C, None for none), so that at ``T``

        M = C_L (H_ref(T) - b_L - k (T - 25))
          = C_tot(T) (H - b_tot(T)),
        C_tot(T) = C_L C_r^-1 C(T)                           (a cubic, exactly)
        b_tot(T) = b(T) + C(T)^-1 C_r (b_L - b_r + k (T - 25))

    ``C_tot`` is linear in the entries of ``C(T)``, so its coefficients follow exactly.
    ``b_tot`` holds ``C(T)^-1``: when ``C`` does not depend on temperature (``model`` None
    included) it is exactly a cubic, else it is fitted as one (least squares on 81
    temperatures over the range; ``tests/test_calib_refine.py`` measures the worst error).

    ``b_L`` is the hard iron at 25 C: a filter whose ``b`` moves with the temperature by
    ``k`` (``ahrs.filter``) holds ``b(T_now) = b_L + k (T_now - 25)``, so pass
    ``b(T_now) - k (T_now - 25)``.

    Range of the result: the model's; for a model without one (or ``model`` None),
    ``range_C`` (None: unknown, no clamp). A temperature-dependent ``C`` without any range
    is fitted over reference +- 20 C. A pure function.
    """
    if not isinstance(learned, HardSoftIron):
        raise ValueError("learned must be a HardSoftIron")
    if model is not None and not isinstance(model, MagModel):
        raise ValueError("model must be a MagModel or None")
    k = np.zeros(3)
    if hard_iron_slope_uT_per_C is not None:
        k = np.array(hard_iron_slope_uT_per_C, dtype=float).reshape(-1)
        if k.shape != (3,) or not np.all(np.isfinite(k)):
            raise ValueError(f"hard_iron_slope_uT_per_C must be 3 finite values, got {hard_iron_slope_uT_per_C!r}")
    if range_C is not None:
        lo, hi = (float(v) for v in range_C)
        if not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi):
            raise ValueError(f"range_C must be finite with low <= high, got {range_C!r}")
        range_C = (lo, hi)
    if model is None:
        tm = TemperatureModel.constant(HardSoftIron.identity().params())
    else:
        tm = model.temperature_model
    ref_C = tm.reference_C
    rng = tm.range_C if tm.range_C is not None else range_C
    ref = HardSoftIron.from_params(tm.evaluate(ref_C))  # C_r, b_r
    G = learned.C @ np.linalg.inv(ref.C)  # C_tot(T) = G C(T)
    cC = tm.coeffs[:9].reshape(3, 3, 4)  # C(T)[i, j] = sum_p cC[i, j, p] dT^p
    C_coeffs = np.einsum("ik,kjp->ijp", G, cC).reshape(9, 4)
    if not np.any(tm.coeffs[:9, 1:] != 0.0):
        # C(T) = C_r: b_tot(T) = b(T) + b_L - b_r + k (T - 25), the coefficients about ref_C
        b_coeffs = tm.coeffs[9:].copy()
        b_coeffs[:, 0] += learned.b_uT - ref.b_uT + k * (ref_C - REFERENCE_TEMPERATURE_C)
        b_coeffs[:, 1] += k
        return MagModel(TemperatureModel(np.vstack([C_coeffs, b_coeffs]), ref_C, rng))
    lo, hi = rng if rng is not None else (ref_C - _REFINE_DEFAULT_HALF_SPAN_C, ref_C + _REFINE_DEFAULT_HALF_SPAN_C)
    temps = np.linspace(lo, hi, _REFINE_GRID_POINTS) if hi > lo else np.array([lo])
    P = tm.evaluate(temps)  # (K, 12)
    b_tot = np.empty((temps.size, 3))
    for i, (T, p) in enumerate(zip(temps, P)):
        b_tot[i] = p[9:] + np.linalg.solve(p[:9].reshape(3, 3),
                                           ref.C @ (learned.b_uT - ref.b_uT + k * (T - REFERENCE_TEMPERATURE_C)))
    fit = fit_temperature_model(temps, b_tot, degree=min(3, temps.size - 1), reference_C=ref_C)
    return MagModel(TemperatureModel(np.vstack([C_coeffs, fit.coeffs]), ref_C, rng))


class _Compiled:
    """One sensor's model with its constants computed once, for the per-sample path."""

    __slots__ = ("kind", "dependent", "coeffs", "ref_C", "lo", "hi", "M", "bias", "Cr_inv", "b_r", "identity")

    def __init__(self, tm: TemperatureModel, kind: str) -> None:
        self.kind = kind  # "linear", "mag_apply" or "mag_to_reference"
        self.dependent = _depends_on_temperature(tm)
        self.coeffs = np.array(tm.coeffs, dtype=float)
        self.ref_C = tm.reference_C
        self.lo, self.hi = tm.range_C if tm.range_C is not None else (-np.inf, np.inf)
        p_ref = tm.evaluate(tm.reference_C)
        self.M, self.bias = self._affine(p_ref)
        ref = HardSoftIron.from_params(p_ref) if kind != "linear" else None
        self.Cr_inv = None if ref is None else np.linalg.inv(ref.C)
        self.b_r = None if ref is None else ref.b_uT
        # a constant model mapped to its own reference temperature changes nothing
        self.identity = kind == "mag_to_reference" and not self.dependent

    def _affine(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(matrix, offset) of the correction ``matrix @ (reading - offset)`` at parameters ``p``."""
        if self.kind == "linear":
            A = np.eye(3)
            A[0, 1], A[0, 2], A[1, 0], A[1, 2], A[2, 0], A[2, 1] = p[:6]
            return A / p[6:9][None, :], p[9:12]
        return p[:9].reshape(3, 3), p[9:12]

    def apply(self, r: np.ndarray, temp_C: float | None) -> tuple[np.ndarray, bool]:
        if self.identity:
            return np.array(r, dtype=float), False
        if not self.dependent:
            return self.M @ (r - self.bias), False
        flagged = False
        if temp_C is None or not math.isfinite(temp_C):
            t, flagged = self.ref_C, True
        else:
            t = float(temp_C)
            if not self.lo <= t <= self.hi:
                flagged = True
        t = min(max(t, self.lo), self.hi)
        dT = t - self.ref_C
        # the 12 parameters at T, then the 3x3 products in plain floats (numpy's per-call
        # cost dominates at this size)
        p = (self.coeffs @ (1.0, dT, dT * dT, dT * dT * dT)).tolist()
        x, y, z = r.tolist()
        x, y, z = x - p[9], y - p[10], z - p[11]
        if self.kind == "linear":
            x, y, z = x / p[6], y / p[7], z / p[8]
            return np.array((x + p[0] * y + p[1] * z, p[2] * x + y + p[3] * z, p[4] * x + p[5] * y + z)), flagged
        u = p[0] * x + p[1] * y + p[2] * z
        v = p[3] * x + p[4] * y + p[5] * z
        w = p[6] * x + p[7] * y + p[8] * z
        if self.kind == "mag_apply":
            return np.array((u, v, w)), flagged
        return self.b_r + self.Cr_inv @ np.array((u, v, w)), flagged


class ImuCorrector:
    """:func:`correct_readings` for one :class:`ImuCalibration`, its constants computed
    once: what the daemon and ``ahrs-replay`` run on every sample (a constant model costs
    one matrix product, a constant magnetometer model mapped to its reference nothing).
    Its results equal :func:`correct_readings` (``tests/test_service_edge.py``)."""

    def __init__(self, cal: ImuCalibration, mag_to_reference: bool = True) -> None:
        if not isinstance(cal, ImuCalibration):
            raise ValueError("cal must be an ImuCalibration")
        self.cal = cal
        self.mag_to_reference = bool(mag_to_reference)
        self._gyro = None if cal.gyro is None else _Compiled(cal.gyro.temperature_model, "linear")
        self._accel = None if cal.accel is None else _Compiled(cal.accel.temperature_model, "linear")
        self._mag = None if cal.mag is None else _Compiled(
            cal.mag.temperature_model, "mag_to_reference" if mag_to_reference else "mag_apply")

    def correct(self, gyro_rad_s: np.ndarray | None, accel_m_s2: np.ndarray | None, mag_uT: np.ndarray | None,
                temp_C: float | None) -> Corrected:
        flagged: list[str] = []
        g, a, m = gyro_rad_s, accel_m_s2, mag_uT
        if self._gyro is not None and g is not None:
            g, f = self._gyro.apply(np.asarray(g, dtype=float), temp_C)
            if f:
                flagged.append("gyro")
        if self._accel is not None and a is not None:
            a, f = self._accel.apply(np.asarray(a, dtype=float), temp_C)
            if f:
                flagged.append("accel")
        if self._mag is not None and m is not None:
            m, f = self._mag.apply(np.asarray(m, dtype=float), temp_C)
            if f:
                flagged.append("mag")
        return Corrected(g, a, m, frozenset(flagged))

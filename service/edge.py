"""The sensor models applied at the edge, once: every sample, before the filter.

The daemon (:mod:`service.device_worker`) and ``ahrs-replay`` (:mod:`service.replay_cli`)
hand each :class:`~drivers.sample.Sample` to :meth:`EdgeCorrection.apply`, which corrects
its gyroscope and accelerometer with their full models at the sample's temperature and maps
its magnetometer to the reference temperature (:meth:`calib.sensor_model.MagModel.to_reference`),
where the filter calibrates it (online, or from ``MagModel.reference`` loaded into it).
The corrected sample is what the filter and every output see.

Samples the models flag are counted per sensor: ``out_of_range`` (a temperature outside
the range the model was fitted over: the end values held) and ``no_temperature`` (a model
that depends on temperature, a sample without one: corrected at 25 C). The first of each
is logged once.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from typing import Any

import numpy as np

from ahrs.types import CalibrationEstimate
from calib.model import HardSoftIron
from calib.sensor_model import ImuCalibration, ImuCorrector, MagModel, refine_mag_model
from calib.temperature import REFERENCE_TEMPERATURE_C
from drivers.sample import Sample

__all__ = ["EdgeCorrection", "SENSORS"]

SENSORS = ("gyro", "accel", "mag")


class EdgeCorrection:
    """One device's sensor models and what they flagged.

    Args:
        cal: the models (an empty :class:`ImuCalibration` passes samples unchanged).
        name: the device, for the log.
        log: where the first flag of each kind goes.
    """

    def __init__(self, cal: ImuCalibration | None = None, name: str = "", log: logging.Logger | None = None):
        self.name = name
        self.log = log or logging.getLogger("ahrsd.device")
        self.out_of_range = dict.fromkeys(SENSORS, 0)
        self.no_temperature = dict.fromkeys(SENSORS, 0)
        self._logged: set[tuple[str, str]] = set()
        self._t_lo = math.inf
        self._t_hi = -math.inf
        self.set(cal if cal is not None else ImuCalibration())

    @property
    def temperature_range_C(self) -> tuple[float, float] | None:
        """(lowest, highest) sample temperature seen, deg C, or None before one: the range
        a temperature slope learned online holds over (``refine_mag_model(range_C=...)``)."""
        return None if self._t_lo > self._t_hi else (self._t_lo, self._t_hi)

    def mag_learned(self, est: CalibrationEstimate) -> tuple[HardSoftIron, np.ndarray | None,
                                                            tuple[float, float] | None]:
        """What the filter learned, as :func:`calib.sensor_model.refine_mag_model` takes it:
        its calibration at 25 C (its ``b`` holds at the latest sample's temperature and
        moves by the learned slope ``k``: at 25 C it is ``b - k (T - 25)``), the slope, and
        the range it holds over (the temperatures seen, for a model that had none: the slope
        is not extrapolated beyond them; None: the loaded model's own)."""
        k = est.hard_iron_tempco_uT_per_C
        b25 = est.b_uT if k is None or est.temp_C is None else est.b_uT - k * (est.temp_C - REFERENCE_TEMPERATURE_C)
        loaded = self.cal.mag
        rng = self.temperature_range_C if loaded is None or loaded.range_C is None else None
        return HardSoftIron(est.C, b25), k, rng

    def refined_mag_model(self, est: CalibrationEstimate) -> MagModel:
        """The loaded magnetometer model (None: none) refined by what the filter learned."""
        learned, k, rng = self.mag_learned(est)
        return refine_mag_model(self.cal.mag, learned, k, range_C=rng)

    def set(self, cal: ImuCalibration) -> None:
        """Use ``cal`` from the next sample on (a ``load`` command); the counts go on."""
        self.cal = cal
        self._corrector = None if cal.empty else ImuCorrector(cal, mag_to_reference=True)

    @property
    def gyro_bias_removed(self) -> bool:
        """Whether the gyro's model takes its bias off every reading (the filter then starts
        its bias estimate from the tighter prior: :meth:`AhrsFilter.set_gyro_modelled`)."""
        return self.cal.gyro is not None and self.cal.gyro.removes_bias

    @property
    def active(self) -> dict[str, bool]:
        """Which sensors have a model."""
        return {s: getattr(self.cal, s) is not None for s in SENSORS}

    def describe(self) -> str:
        parts = []
        for s in SENSORS:
            m = getattr(self.cal, s)
            if m is None:
                continue
            rng = m.range_C
            if not m.depends_on_temperature:
                parts.append(f"{s} (constant)")
            else:
                parts.append(f"{s} (temperature model" + (f" {rng[0]:g}-{rng[1]:g} C)" if rng else ", no range)"))
        return ", ".join(parts) if parts else "none"

    def apply(self, s: Sample) -> Sample:
        """The corrected sample (``s`` itself without models). Raises ValueError when a
        model cannot be applied (the caller counts and drops the sample)."""
        t = s.temp_C
        if t is not None and math.isfinite(t):
            if t < self._t_lo:
                self._t_lo = t
            if t > self._t_hi:
                self._t_hi = t
        if self._corrector is None:
            return s
        c = self._corrector.correct(s.gyro_rad_s, s.accel_m_s2, s.mag_uT, s.temp_C)
        for v in (c.gyro_rad_s, c.accel_m_s2, c.mag_uT):
            # a NaN or infinity in any component makes the sum non-finite
            if v is not None and not math.isfinite(v[0] + v[1] + v[2]):
                raise ValueError("a sensor model gave a non-finite reading")
        if c.out_of_range:
            no_temp = s.temp_C is None or not math.isfinite(s.temp_C)
            counts, kind = (self.no_temperature, "no_temperature") if no_temp else (self.out_of_range, "out_of_range")
            for sensor in c.out_of_range:
                counts[sensor] += 1
                if (sensor, kind) not in self._logged:
                    self._logged.add((sensor, kind))
                    model = getattr(self.cal, sensor)
                    if no_temp:
                        self.log.warning("%s: samples without a temperature: the %s model depends on temperature; "
                                         "corrected at 25 C (counted in status sensor_models.no_temperature)",
                                         self.name, sensor)
                    else:
                        lo, hi = model.range_C
                        self.log.warning("%s: temperature %.2f C is outside the %s model's range %g-%g C: its end "
                                         "values are held (counted in status sensor_models.out_of_range)",
                                         self.name, s.temp_C, sensor, lo, hi)
        return dataclasses.replace(s, gyro_rad_s=c.gyro_rad_s, accel_m_s2=c.accel_m_s2, mag_uT=c.mag_uT)

    def status(self) -> dict[str, Any]:
        """``status.sensor_models``: which models are active and the flagged counts."""
        return {"active": self.active, "out_of_range": dict(self.out_of_range),
                "no_temperature": dict(self.no_temperature)}

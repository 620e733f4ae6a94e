"""Background batch calibration that seeds and re-seeds the EKF's calibration states.

A hard iron of hundreds of uT is far outside an EKF's linear range. As ArduPilot's
``CompassCalibrator``, NXP's sensor-fusion library and MotionCal do, raw samples are kept
balanced over direction bins and batch fits (sphere, then ellipsoid) run now and then; a
fit is accepted only within limits (:func:`calib.fit.fit_acceptable`). The EKF then refines
continuously.

This module is also the one place that decides the calibration state machine
(ArduPilot's habit: every transition through one setter):

* ``collecting``: no accepted calibration yet, filling the direction buffer.
* ``learning``: an accepted (or loaded) calibration; the EKF refines it while the motion
  excites it.
* ``frozen``: learning switched off by the user or settings; the calibration is used only.

A second buffer watches for a *sensor-fixed* change (a magnet clipped on): while the
field strength is off, samples are collected there; if they fit a sphere of the reference
radius around a *new* centre, it is a new hard iron and the EKF is re-seeded. An external
(world-fixed) disturbance instead changes the radius around the same centre and is
rejected, not learned.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from calib.buffer import DirectionBuffer
from calib.fit import FitError, FitLimits, FitResult, fit_acceptable, fit_ellipsoid, fit_sphere
from calib.model import HardSoftIron
from calib.quality import STATUS_POLICY

__all__ = ["CalibratorState", "CalibratorSettings", "SeedDecision", "MagCalibrator"]


class CalibratorState(enum.StrEnum):
    """The calibration state machine's states (str-valued: payloads and CSV text carry the
    value, e.g. ``"learning"``)."""

    COLLECTING = "collecting"  # no accepted calibration yet, filling the direction buffer
    LEARNING = "learning"  # an accepted or loaded calibration; the EKF refines it
    FROZEN = "frozen"  # learning switched off; the calibration is used only


# the states as module constants for the per-sample checks (looking a member up on the
# enum class costs five times a global)
_COLLECTING, _FROZEN = CalibratorState.COLLECTING, CalibratorState.FROZEN
_SQRT2 = math.sqrt(2.0)


@dataclass(frozen=True)
class CalibratorSettings:
    fit_interval_s: float = 2.0  # how often a background fit is tried while collecting
    sphere_min_coverage: float = 0.25  # share of direction bins for a sphere fit
    ellipsoid_min_coverage: float = 0.45  # share of direction bins for an ellipsoid fit
    ellipsoid_fallback_coverage: float = 0.35  # ... or this much when a sphere cannot explain the data
    min_samples: int = 60
    n_bins: int = 100
    per_bin: int = 6
    refit_interval_s: float = 20.0  # re-check the EKF's estimate against a fresh fit
    refit_disagreement_uT: float = 8.0  # re-seed when a fresh fit's b differs this much
    sensor_fixed_window_s: float = 6.0  # disturbed this long while rotating: test for a new hard iron
    sensor_fixed_min_coverage: float = 0.15
    min_radius_uT: float = 12.0  # readings nearer the bin centre are not binned
    # a fit replaces the calibration in use only when the spread of the field strength under
    # it is at most this share of the spread under the calibration in use (a marginal gain
    # is within what a room's field variation does to a fit of partial coverage)
    fit_improvement_ratio: float = 0.85


@dataclass(frozen=True)
class SeedDecision:
    """A calibration to load into the EKF's calibration states: a fit, or the readings
    as they come (``as_is``)."""

    fit: FitResult | None
    calibration: HardSoftIron  # normalised to the reference field
    reason: str
    # the readings as they come (the calibration in use: the identity) kept as the first
    # calibration: they already lie on a sphere and no fit removes more of their spread than
    # it leaves (``fit`` is then the fit they were weighed against, None if none was acceptable)
    as_is: bool = False
    field_uT: float | None = None  # as_is: the mean strength of the readings as they come


def _strengths(raw_uT: np.ndarray, cal: HardSoftIron) -> tuple[float, float]:
    """Mean of ``|C (H - b)|`` over the readings, and its standard deviation in percent of
    that mean: how well a calibration makes the readings a sphere (whatever its radius)."""
    F = np.linalg.norm(cal.apply(raw_uT), axis=1)
    m = float(np.mean(F))
    return m, (100.0 * float(np.std(F)) / m if m > 0.0 else float("inf"))


def _strength_spread_pct(raw_uT: np.ndarray, cal: HardSoftIron) -> float:
    """The spread of :func:`_strengths`."""
    return _strengths(raw_uT, cal)[1]


class MagCalibrator:
    """Owns the direction buffers and decides when a batch fit seeds the EKF."""

    def __init__(self, settings: CalibratorSettings = CalibratorSettings(),
                 limits: FitLimits = FitLimits(hard_iron_max_uT=1000.0)) -> None:
        self.settings = settings
        self.limits = limits
        self.buffer = DirectionBuffer(settings.n_bins, settings.per_bin)
        self.disturbed_buffer = DirectionBuffer(settings.n_bins, 3)
        self.state = CalibratorState.COLLECTING
        self.last_reason = "collecting samples"
        self.fits_tried = 0
        self.fits_accepted = 0
        self._next_fit_t: float | None = None
        self._disturbed_since: float | None = None
        self._loaded = False
        self._lo: np.ndarray | None = None
        self._hi: np.ndarray | None = None
        self._bin_centre: np.ndarray | None = None

    # -- one setter for every transition -----------------------------------------------
    def _set_state(self, state: CalibratorState, reason: str) -> None:
        self.state = state
        self.last_reason = reason

    def mark_loaded(self, reason: str = "calibration loaded") -> None:
        self._loaded = True
        self._set_state(CalibratorState.LEARNING, reason)

    def freeze(self, frozen: bool) -> None:
        if frozen:
            self._set_state(CalibratorState.FROZEN, "learning frozen")
        elif self.state is CalibratorState.FROZEN:
            resumed = CalibratorState.LEARNING if self.fits_accepted or self._loaded else CalibratorState.COLLECTING
            self._set_state(resumed, "learning resumed")

    def restored(self, reason: str) -> None:
        """A stored calibration was made active again: learn on from it with fresh buffers
        (the ones held readings it does not explain)."""
        self.buffer.clear()
        self.disturbed_buffer.clear()
        self._disturbed_since = None
        self._next_fit_t = None
        if self.state is not CalibratorState.FROZEN:
            self._set_state(CalibratorState.LEARNING, reason)

    def reset(self) -> None:
        self.buffer.clear()
        self.disturbed_buffer.clear()
        self._loaded = False
        self.fits_accepted = 0
        self._next_fit_t = None
        self._disturbed_since = None
        self._lo = self._hi = self._bin_centre = None
        self._set_state(CalibratorState.COLLECTING, "calibration reset")

    def coverage(self) -> float:
        return self.buffer.coverage()

    def _binning_centre(self, raw_uT: np.ndarray, b_uT: np.ndarray) -> np.ndarray:
        """Centre the direction bins are taken around.

        Before any calibration the current ``b`` may be hundreds of uT off, and every
        reading would fall into the same few bins; the mid-range of the raw readings per
        axis, (max + min) / 2, is then a robust first estimate of the hard iron.
        """
        if self.state is not _COLLECTING or self._loaded:
            return b_uT
        if self._lo is None:
            self._lo = raw_uT.copy()
            self._hi = raw_uT.copy()
        else:
            np.minimum(self._lo, raw_uT, out=self._lo)
            np.maximum(self._hi, raw_uT, out=self._hi)
        mid = 0.5 * (self._lo + self._hi)
        if self._bin_centre is None or float(np.abs(mid - self._bin_centre).max()) > 5.0:
            self._bin_centre = mid
            self.buffer.rebin(mid)
        return self._bin_centre

    # -- per mag sample ------------------------------------------------------------------
    def add(
        self,
        t_s: float,
        raw_uT: np.ndarray,
        C: np.ndarray,
        b_uT: np.ndarray,
        disturbed: bool,
        rotating: bool,
        field_uT: float | None,
        as_is: bool = False,
    ) -> SeedDecision | None:
        """Feed one raw sample with the current calibration (``C``, ``b_uT``).

        ``field_uT`` is the reference strength fits are normalised to, None while it is
        still to be learned. ``as_is``: the filter finds the raw readings of this
        uncalibrated sensor on a sphere (their strengths agree), so the first decision may
        keep them as they are (:meth:`_try_fit`). Returns a seed for the EKF when a fit is
        accepted.
        """
        if self.state is _FROZEN:
            return None
        if disturbed:
            return self._watch_sensor_fixed(t_s, raw_uT, C, b_uT, rotating, field_uT)
        self._disturbed_since = None
        if self.disturbed_buffer.count:
            self.disturbed_buffer.clear()
        centre = self._binning_centre(raw_uT, b_uT)
        d = raw_uT - centre
        # a reading closer to the centre than any Earth field (>= 22 uT) says the centre
        # is still wrong, or the body has not turned yet: it has no useful direction
        if float(d @ d) >= self.settings.min_radius_uT**2:
            self.buffer.add(raw_uT, centre)
        if self._next_fit_t is None:
            self._next_fit_t = t_s + self.settings.fit_interval_s
            return None
        if t_s < self._next_fit_t:
            return None
        collecting = self.state is CalibratorState.COLLECTING
        interval = self.settings.fit_interval_s if collecting else self.settings.refit_interval_s
        self._next_fit_t = t_s + interval
        return self._try_fit(C, b_uT, field_uT, as_is)

    def _try_fit(self, current_C: np.ndarray, current_b_uT: np.ndarray, field_uT: float | None,
                 as_is: bool = False) -> SeedDecision | None:
        s = self.settings
        cov = self.buffer.coverage()
        if self.buffer.count < s.min_samples or cov < s.sphere_min_coverage:
            self.last_reason = f"collecting: coverage {cov:.0%}, {self.buffer.count} samples"
            return None
        raw = self.buffer.samples()
        self.fits_tried += 1
        fit, why = None, ""
        # sphere first; the ellipsoid when coverage allows (or when a sphere cannot
        # explain the data: strong soft iron)
        if cov >= s.ellipsoid_min_coverage:
            models: tuple[str, ...] = ("ellipsoid",)
        elif cov >= s.ellipsoid_fallback_coverage:
            models = ("sphere", "ellipsoid")
        else:
            models = ("sphere",)
        for model in models:
            try:
                cand, raw_used = self._robust_fit(model, raw, field_uT)
            except FitError as e:
                why = f"fit failed: {e}"
                continue
            ok, reason = fit_acceptable(cand, self.limits)
            if ok:
                fit = cand
                break
            why = f"{model} fit refused: {reason}"
        collecting = self.state is CalibratorState.COLLECTING
        if fit is None:
            if as_is and collecting:
                return self._keep_as_is(raw, current_C, current_b_uT, cov, None, why)
            self.last_reason = why
            return None
        raw = raw_used
        # the first fit, or one that would re-seed, must explain the readings clearly better
        # than the calibration in use (the first ellipsoid fit after a sphere seed, which
        # fixes the scale while no field strength is known, replaces a sphere whatever)
        fixes_scale = not collecting and field_uT is None and fit.model == "ellipsoid"
        spread_now = _strength_spread_pct(raw, HardSoftIron(current_C, current_b_uT))
        spread_fit = _strength_spread_pct(raw, fit.calibration)
        clearly_better = fixes_scale or spread_fit <= s.fit_improvement_ratio * spread_now
        # readings that already lie on a sphere: the fit replaces them only when what it
        # removes from their spread is more than what it leaves (spread_now^2 - spread_fit^2 >
        # spread_fit^2: a hard iron above the room's own variation, which a fit of partial
        # coverage follows)
        if as_is and collecting and not spread_fit * _SQRT2 < spread_now:
            return self._keep_as_is(raw, current_C, current_b_uT, cov, fit,
                                    f"{fit.model} fit: field-strength spread {spread_fit:.2f} % against "
                                    f"{spread_now:.2f} % as they come")
        if not clearly_better:
            self.last_reason = (f"{fit.model} fit refused: field-strength spread {spread_fit:.2f} % against "
                                f"{spread_now:.2f} % with the calibration in use (not clearly better)")
            return None
        cal = fit.calibration if field_uT is None else fit.calibration.normalized("field", raw=raw, field_uT=field_uT)
        if collecting or (field_uT is None and fit.model == "ellipsoid"):
            # the first fit seeds the EKF; the first ellipsoid fit also fixes the scale
            # (field strength) while no reference strength is known
            self.fits_accepted += 1
            self._set_state(CalibratorState.LEARNING,
                            f"{fit.model} fit accepted ({fit.residual_pct:.1f} % residual, coverage {cov:.0%})")
            self.buffer.rebin(cal.b_uT)
            return SeedDecision(fit, cal, self.last_reason)
        # learning: only re-seed when the EKF has clearly wandered away from the data
        moved = float(np.linalg.norm(cal.b_uT - current_b_uT))
        if fit.model == "ellipsoid" and moved > s.refit_disagreement_uT:
            self.fits_accepted += 1
            self._set_state(CalibratorState.LEARNING, f"re-seeded: fresh {fit.model} fit differs by {moved:.1f} uT")
            self.buffer.rebin(cal.b_uT)
            return SeedDecision(fit, cal, self.last_reason)
        self.last_reason = f"fresh {fit.model} fit agrees with the online estimate"
        return None

    def _keep_as_is(self, raw: np.ndarray, C: np.ndarray, b_uT: np.ndarray, cov: float, fit: FitResult | None,
                    why: str) -> SeedDecision | None:
        """The first decision for a sensor whose raw readings already lie on a sphere (the
        filter's as-is test): keep them as they come, to be refined by the EKF, unless
        their strengths spread more than a good calibration's residual. A fit of partial
        coverage (a quarter of the directions) is pulled by a room's field variation a few
        uT off a factory calibration (BROAD's trials: 1-3 uT), and no fit improves on
        readings that are calibrated already; a fit that removes more of their spread than
        it leaves is taken instead (:meth:`_try_fit`)."""
        kept = HardSoftIron(C.copy(), b_uT.copy())
        # the reference strength is theirs (a sphere fit of yaw-only readings is a circle's
        # radius, the horizontal field's)
        field, spread = _strengths(raw, kept)
        if spread > STATUS_POLICY.good_max_residual_pct:
            self.last_reason = f"{why}; the readings as they come spread {spread:.1f} %: not kept as they are"
            return None
        self.fits_accepted += 1
        self._set_state(CalibratorState.LEARNING, f"readings kept as they come ({why}; coverage {cov:.0%})")
        self.buffer.rebin(b_uT)
        return SeedDecision(fit, kept, self.last_reason, as_is=True, field_uT=field)

    @staticmethod
    def _fit(model: str, raw: np.ndarray, field_uT: float | None) -> FitResult:
        if model == "ellipsoid":
            return fit_ellipsoid(raw, normalize=field_uT if field_uT else "field")
        return fit_sphere(raw)

    def _robust_fit(self, model: str, raw: np.ndarray, field_uT: float | None) -> tuple[FitResult, np.ndarray]:
        """Fit, drop the samples far off the fitted surface (a magnet that passed while
        they were collected), fit again on the rest."""
        fit = self._fit(model, raw, field_uT)
        r = np.linalg.norm(fit.calibration.apply(raw), axis=1) - fit.field_uT
        limit = max(3.0 * fit.residual_uT_rms, 0.02 * fit.field_uT)
        keep = np.abs(r) <= limit
        if keep.all() or keep.sum() < max(self.settings.min_samples, 0.8 * len(raw)):
            return fit, raw
        raw = raw[keep]
        return self._fit(model, raw, field_uT), raw

    def _watch_sensor_fixed(
        self, t_s: float, raw_uT: np.ndarray, C: np.ndarray, b_uT: np.ndarray, rotating: bool, field_uT: float | None
    ) -> SeedDecision | None:
        if self._disturbed_since is None:
            self._disturbed_since = t_s
            self.disturbed_buffer.clear()
        if rotating:
            self.disturbed_buffer.add(raw_uT, b_uT)
        s = self.settings
        if t_s - self._disturbed_since < s.sensor_fixed_window_s or field_uT is None:
            return None
        if self.disturbed_buffer.coverage() < s.sensor_fixed_min_coverage or self.disturbed_buffer.count < s.min_samples:
            return None
        raw = self.disturbed_buffer.samples()
        # A sensor-fixed change keeps the soft iron: fit a sphere to the readings
        # compensated for the current soft iron only (centre removed after).
        try:
            pre = raw @ C.T
            fit = fit_sphere(pre)
        except FitError:
            self._disturbed_since = t_s  # try again on the next window
            self.disturbed_buffer.clear()
            return None
        radius_ok = abs(fit.field_uT - field_uT) < 0.1 * field_uT
        # sphere centre c of C H is C b_new
        new_b = np.linalg.solve(C, fit.calibration.b_uT)
        moved = float(np.linalg.norm(new_b - b_uT))
        if radius_ok and fit.residual_pct < 3.0 and moved > 3.0:
            cal = HardSoftIron(C, new_b)
            fit = FitResult(cal, "sphere", fit.field_uT, fit.residual_uT_rms, fit.b_sigma_uT, fit.n_samples)
            self.fits_accepted += 1
            self._set_state(CalibratorState.LEARNING, f"sensor-fixed hard-iron change of {moved:.1f} uT re-learned")
            self.buffer.clear()
            self.disturbed_buffer.clear()
            self._disturbed_since = None
            return SeedDecision(fit, cal, self.last_reason)
        # an external disturbance (or a moving one): keep rejecting, start a new window
        self._disturbed_since = t_s
        self.disturbed_buffer.clear()
        return None

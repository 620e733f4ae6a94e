"""Magnetometer control: when and how the magnetometer is fused, and why not.

After PX4 EKF2's ``aid_sources/magnetometer/mag_control.cpp``. In the order the filter
asks:

1. Held readings: a reading equal to the previous one to the last bit is a held value
   (sensor slower than the output rate), not a new measurement (``REPEATED``).
2. Scheduling: a reading forces a measurement update when none was fused for an update
   period, so slow magnetometers lose nothing.
3. Field tests (with a calibration): the calibrated strength within
   ``mag_strength_tolerance`` of the reference (tightened towards
   ``mag_strength_tolerance_min`` as the calibration's own residual shrinks: a good
   calibration in a clean field sees small disturbances that a coarse one must let
   through) and the dip within ``mag_dip_tolerance_deg``. Failing either is a disturbance
   (``STRENGTH``/``DIP``): not fused, and nothing is learned from it. Its first such
   reading sets ``onset``: the readings since the last one that looked as usual
   (``normal``: within :data:`_NORMAL_SIGMAS` of the calibration's residual) were its
   approach; the filter undoes what they taught (heading and calibration) and, when there
   was one, takes the residual they added back out of the tolerance
   (:meth:`MagControl.undo_approach_residual`). Disturbed for
   ``mag_disturbance_timeout_s`` (a new place, not a passing magnet): fused again for
   heading, with 9 times the variance, still learning nothing.
4. Innovation gate (with a calibration): NIS above ``mag_gate_nis`` is rejected
   (``GATE``); rejected by the gate alone for ``mag_gate_timeout_s`` while strength and
   dip look right, the heading has drifted: the filter re-acquires it (opens the heading
   covariance, ``TIMEOUT``) and fuses the next reading.
5. Calibration estimated or used as known: a good calibration that this update does
   not estimate (no rotation excites it, learning off, or the field disturbed) is used as
   known (its Jacobian columns zeroed; its error is in ``mag_noise_uT``), so its prior
   uncertainty, through correlations, does not cap how far the heading is corrected.
6. Gain mask: which states the update may move (Schmidt consider states otherwise).
7. No calibration yet: the readings are used as they are (the identity) while most of
   their strengths agree with their running mean (:meth:`MagControl.uncalibrated_strength`),
   tested against that strength, as known, moving the attitude only; otherwise the
   calibration states are considered with their wide prior and nothing is learned until
   the first batch fit.
"""

from __future__ import annotations

import math

import numpy as np

from ahrs.aiding.mag_fuse import dip_deg
from ahrs.aiding.record import AidSourceRecord, RejectReason, idle_record
from ahrs.index import IDX
from ahrs.types import FilterSettings

__all__ = ["MagControl", "ATTITUDE_BIAS_MASK", "ATTITUDE_MASK", "ALL_BUT_GYRO_BIAS_MASK"]

_NAME = "mag"
_TIMED_OUT_VAR_SCALE = 9.0  # variance factor of a field disturbed for longer than its timeout
_UNCALIBRATED_WINDOW_S = 10.0  # uncalibrated: the strengths' agreement is judged over about this long
_MAX_TIMER_STEP_S = 0.5  # a longer silence of the magnetometer counts as this much towards the timeouts
_RESID_EWMA_KEEP, _RESID_EWMA_NEW = 0.995, 0.005  # EWMA of the calibration residual, per accepted reading
_NORMAL_SIGMAS = 2.0  # a reading within this many of the calibration's residual RMS looks as usual

#: Only attitude and gyro bias move; the calibration is considered (Schmidt).
ATTITUDE_BIAS_MASK = np.zeros(IDX.dim)
ATTITUDE_BIAS_MASK[IDX.attitude] = 1.0
ATTITUDE_BIAS_MASK[IDX.gyro_bias] = 1.0
ATTITUDE_BIAS_MASK.setflags(write=False)
#: An uncalibrated sensor's readings used as they are: the attitude only.
ATTITUDE_MASK = np.zeros(IDX.dim)
ATTITUDE_MASK[IDX.attitude] = 1.0
ATTITUDE_MASK.setflags(write=False)
ALL_BUT_GYRO_BIAS_MASK = np.ones(IDX.dim)
ALL_BUT_GYRO_BIAS_MASK[IDX.gyro_bias] = 0.0
ALL_BUT_GYRO_BIAS_MASK.setflags(write=False)


class MagControl:
    """Decisions and timers of the magnetometer source.

    Per reading the filter calls :meth:`begin`, :meth:`field_test`,
    :meth:`calibration_known`, :meth:`gate` (which gives the record) and
    :meth:`gain_mask`; ``disturbed`` is latched between readings.
    """

    __slots__ = ("_s", "bad_s", "nis_bad_s", "learn_ok", "resid_ewma", "disturbed", "last_update_t", "_last",
                 "_reason", "_usable", "_idle", "_unc_mean", "_unc_share", "_unc_t", "_dt", "normal", "onset",
                 "_resid_usual")

    def __init__(self, settings: FilterSettings) -> None:
        self._s = settings
        self.bad_s = 0.0  # how long strength/dip have been off, s
        self.nis_bad_s = 0.0  # how long the innovation gate alone has rejected, s
        self.learn_ok = False  # this reading may teach the calibration
        self.resid_ewma: float | None = None  # EWMA of (|M| / F - 1)^2 over accepted readings
        self.disturbed = False  # the last reading was flagged disturbed
        self.last_update_t = -math.inf  # time of the last update with a reading
        self._last: tuple[float, float, float] | None = None
        self._reason: RejectReason | None = None
        self._usable = False
        self._idle = {r: idle_record(_NAME, r) for r in RejectReason}
        self._unc_mean: float | None = None  # uncalibrated: running strength of the agreeing readings
        self._unc_share = settings.uncalibrated_inlier_share  # ... and the share of readings that agree with it
        self._unc_t = 0.0
        self._dt = 0.0  # time since the previous reading that took part in an update, s (the timers' step)
        self.normal = False  # this reading passed the field tests within the calibration's usual residual
        self.onset = False  # this reading is the first off in strength or dip after one that passed
        self._resid_usual: float | None = None  # resid_ewma as of the last reading that looked as usual

    def idle(self, reason: RejectReason) -> AidSourceRecord:
        return self._idle[reason]

    # -- before the update ------------------------------------------------------------
    def is_repeat(self, mag) -> bool:
        """The reading (3 floats) repeats the previous one bit for bit (a held value)."""
        last = self._last
        m = self._last = tuple(mag)
        return last == m

    def forces_update(self, t_s: float, period_s: float) -> bool:
        """A reading at ``t_s`` forces a measurement update (none for a period)."""
        return t_s - self.last_update_t >= period_s * 0.999

    def begin(self, t_s: float) -> None:
        """A reading takes part in the update at ``t_s``. The timers step by the time since
        the previous such reading (a magnetometer slower than the IMU, or updates at
        ``update_rate_hz``, must not stretch the timeouts), at most ``_MAX_TIMER_STEP_S``
        (a gap in the data is not time spent disturbed)."""
        prev = self.last_update_t
        self._dt = min(max(t_s - prev, 0.0), _MAX_TIMER_STEP_S) if prev > -math.inf else 0.0
        self.last_update_t = t_s
        self.learn_ok = True
        self.onset = False
        self.disturbed = False
        self.normal = False

    def reset_residual(self) -> None:
        """A new calibration: its residual is yet unknown."""
        self.resid_ewma = self._resid_usual = None
        self._unc_mean = None
        self._unc_share = self._s.uncalibrated_inlier_share  # agreement is to be shown, not assumed

    def uncalibrated_strength(self, t_s: float, F: float) -> float | None:
        """No calibration yet: may the readings be used as they are (the identity, as a
        pre-calibrated sensor's are)? Yes while at least ``uncalibrated_inlier_share`` of
        the strengths of the last ~10 s agree (within ``mag_strength_tolerance``) with
        their running mean: readings on a sphere about the current centre. A large hard
        iron spreads the strengths as soon as the body turns, and then they wait for the
        first fit. Returns that running strength (the reference of the field tests
        meanwhile), or None."""
        s = self._s
        if self._unc_mean is None:
            self._unc_mean, self._unc_t = F, t_s
            return F
        a = min(1.0, max(0.0, t_s - self._unc_t) / _UNCALIBRATED_WINDOW_S)
        self._unc_t = t_s
        agrees = abs(F / self._unc_mean - 1.0) < s.mag_strength_tolerance
        if agrees:
            self._unc_mean += a * (F - self._unc_mean)
        self._unc_share += a * ((1.0 if agrees else 0.0) - self._unc_share)
        return self._unc_mean if self._unc_share >= s.uncalibrated_inlier_share else None

    # -- the update ---------------------------------------------------------------------
    def field_test(self, M: np.ndarray, F: float, down_body: np.ndarray, strength_uT: float, dip_rad: float,
                   calibrated: bool) -> float:
        """Strength and dip of the calibrated field ``M`` (magnitude ``F``) against the
        reference field (``strength_uT``, ``dip_rad``; ``calibrated``: a calibration
        exists, else no test). Sets ``disturbed``, keeps whether the reading is usable
        (:meth:`gate` decides on fusing) and returns the factor on its variance."""
        s = self._s
        self._usable, self._reason = True, None
        if not calibrated or F <= 0.0:
            return 1.0
        r = F / strength_uT - 1.0
        dip = dip_deg(M, F, down_body)
        tol = s.mag_strength_tolerance
        if self.resid_ewma is not None:
            tol = min(tol, max(s.mag_strength_tolerance_min, 4.0 * math.sqrt(self.resid_ewma)))
        strength_off = abs(r) > tol
        dip_err = abs(dip - math.degrees(dip_rad))
        if strength_off or dip_err > s.mag_dip_tolerance_deg:
            self.onset = self.bad_s == 0.0  # the first reading off after one that passed
            self.bad_s += self._dt
            self.learn_ok = False
            self.disturbed = True
            if self.bad_s < s.mag_disturbance_timeout_s:
                self._usable = False
                self._reason = RejectReason.STRENGTH if strength_off else RejectReason.DIP
                return 1.0
            # disturbed for long (a new place, not a passing magnet): lean on the
            # magnetometer again for heading, with less weight, but learn nothing from it
            return _TIMED_OUT_VAR_SCALE
        self.bad_s = 0.0
        e = self.resid_ewma
        self.normal = (e is not None and r * r <= _NORMAL_SIGMAS**2 * e
                       and dip_err <= 0.5 * s.mag_dip_tolerance_deg)
        self.resid_ewma = r * r if e is None else _RESID_EWMA_KEEP * e + _RESID_EWMA_NEW * r * r
        if self.normal or e is None:
            self._resid_usual = self.resid_ewma
        return 1.0

    def undo_approach_residual(self) -> None:
        """A disturbance was detected after an approach (fused readings that did not look
        as usual): the residual those readings added is not the calibration's, and it would
        widen the tolerance that is to tell when the disturbance is gone; it is set back to
        its value at the last usual reading."""
        if self._resid_usual is not None:
            self.resid_ewma = self._resid_usual

    def calibration_known(self, good: bool, estimating: bool) -> bool:
        """Use the calibration as known in this update (zero its Jacobian columns): it is
        ``good`` (an accepted or given calibration, or an uncalibrated sensor's readings
        used as they are) and this reading is not ``estimating`` it (it may learn,
        :attr:`learn_ok`, and the motion excites the calibration)."""
        return good and not estimating

    def gate(self, innovation: np.ndarray, innovation_variance: np.ndarray, nis: float,
             calibrated: bool) -> AidSourceRecord:
        """The innovation gate on a usable reading (``calibrated``: a calibration exists,
        else no gate); the record of the reading (``TIMEOUT``: the filter re-acquires the
        heading). Sets ``disturbed`` for the step."""
        s = self._s
        gate = s.mag_gate_nis
        reason = self._reason
        if self._usable and calibrated and nis > gate:
            self.nis_bad_s += self._dt
            if self.nis_bad_s < s.mag_gate_timeout_s:
                reason = RejectReason.GATE
                self.disturbed = True
            else:
                # rejected for long by the innovation test alone while strength and dip
                # look right: the heading has drifted; re-acquire it
                self.nis_bad_s = 0.0
                reason = RejectReason.TIMEOUT
        else:
            self.nis_bad_s = 0.0
        return AidSourceRecord(_NAME, innovation, innovation_variance, nis, nis / gate, reason is None, reason)

    @staticmethod
    def gain_mask(estimating: bool, as_is: bool, gyro_bias: bool = True) -> np.ndarray | None:
        """Which states this update may move (None: all; read-only arrays).

        A fused reading ``estimating`` the calibration (an accepted one, while the motion
        excites it): everything. An uncalibrated sensor's readings used ``as_is``: the
        attitude only (an unproven calibration must not teach the gyro bias). Otherwise
        attitude and gyro bias. Nothing is learned while collecting for the first batch
        fit: a hard iron the EKF learns from partial motion trades against the heading.
        ``gyro_bias`` False (a fused accelerometer reading off gravity,
        :meth:`ahrs.aiding.accel_control.AccelControl.teaches_bias`): the same without the
        gyro bias.
        """
        if as_is:
            return ATTITUDE_MASK
        if estimating:
            return None if gyro_bias else ALL_BUT_GYRO_BIAS_MASK
        return ATTITUDE_BIAS_MASK if gyro_bias else ATTITUDE_MASK

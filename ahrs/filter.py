"""Multiplicative (error-state) EKF for attitude with online magnetometer calibration.

Nominal state: unit quaternion ``q`` (body FRD to world NED, world north = magnetic north
inside the filter), gyro bias, hard iron ``b`` and the symmetric soft-iron distortion
``D = C^-1`` of the VectorNav model ``M = C (H - b)``. The covariance lives on the error
state of :mod:`ahrs.index`. The update is filterpy's Joseph form (its
``ExtendedKalmanFilter.update``, against which ``tests/test_ahrs_filter.py`` checks it;
the same ``x``, ``P`` and diagnostics ``y``, ``S``, ``SI``, ``K``), extended with a gain mask
so that calibration states which the motion does not excite are *considered* but not
moved (Schmidt-Kalman filter). The dense arithmetic of the prediction, the rows and the
update is :mod:`ahrs.kernel`'s (a numpy reference and its C twin, the same output to
float rounding). filterpy itself is not imported here: importing it takes
over a second (it loads scipy.stats), a third of what a replay of a minute costs.

The measurements come from aiding sources (:mod:`ahrs.aiding`, after PX4 EKF2's
``aid_sources/``): accelerometer, magnetometer and rest (zero-rate). Each source's control
part decides whether and how its reading is fused (and why not), its fuse part builds the
rows; the filter stacks the rows of one update, runs one masked Joseph update and reports
one :class:`ahrs.aiding.AidSourceRecord` per source in :attr:`AhrsOutput.aiding`.

References:
  * J. Sola, "Quaternion kinematics for the error-state Kalman filter", arXiv:1711.02508.
  * F. L. Markley, "Attitude error representations for Kalman filtering", JGCD 26(2), 2003.
  * S. F. Schmidt, "Application of state-space methods to navigation problems", 1966
    (consider states); see also filterpy's book, chapter on the EKF.
  * VectorNav, "Magnetometer hard and soft iron calibration" (application note).
"""

from __future__ import annotations

import math

import numpy as np

from ahrs import kernel
from ahrs.aiding import accel_fuse, mag_fuse
from ahrs.aiding.accel_control import AccelControl
from ahrs.aiding.accel_fuse import AccelLowPass
from ahrs.aiding.mag_approach import ApproachLog
from ahrs.aiding.mag_control import MagControl
from ahrs.aiding.mag_delay import MagDelayEstimator
from ahrs.aiding.record import AidSourceRecord, RejectReason, idle_record
from ahrs.aiding.rest import REST_GAIN_MASK, RestControl, zaru_rows
from ahrs.calhealth import BankMatch, CalibrationHealth, CalibrationMemory
from ahrs.calibrator import CalibratorSettings, CalibratorState, MagCalibrator, SeedDecision
from ahrs.field import FieldReference, FieldSource, wmm_reference
from ahrs.index import IDX
from ahrs.quat import (
    heading_deg,
    quat_mul_exp_floats,
    quat_mul_floats,
    quat_normalize_floats,
    quat_to_euler_deg_floats,
    quat_to_rotmat,
    quat_to_rotmat_floats,
    rotmat_floats_to_euler_deg,
    rotmat_to_quat,
)
from ahrs.types import AhrsOutput, CalibrationEstimate, CalStatus, FilterSettings
from calib.bank import StoredCalibration
from calib.model import PLAUSIBLE_FIELD_UT, SYM6_INDEX, HardSoftIron, sym6_to_mat
from calib.quality import STATUS_POLICY

__all__ = ["AhrsFilter"]

_RAD2DEG = 180.0 / math.pi
# the body counts as rotating (the motion excites the calibration) while its decaying
# rotation integral (time constant _MOTION_TAU_S) exceeds this
_ROTATING_DEG = 20.0
_MOTION_TAU_S = 2.0  # time constant of that decaying rotation integral
_REF_AVERAGE_S = 2.0  # a given calibration's reference field: averaged this long
_UNKNOWN_HEADING_SIGMA_DEG = 360.0 / math.sqrt(12.0)  # std of a heading uniform over the circle
_MIN_COS_DIP = 0.2  # the heading-sigma allowance for field variation is capped near the magnetic poles
_BANK_MISFIT_S = 0.5  # the active calibration misfits this long: test the stored ones
_BANK_CHECK_S = 0.25  # ... at most this often
_INIT_ATTITUDE_SIGMA_RAD = math.radians(10.0)  # attitude sigma at (re-)initialisation from accel/mag
_REACQUIRE_HEADING_SIGMA_RAD = math.radians(20.0)  # heading sigma added when the mag must pull it back
_SNAP_HEADING_SIGMA_RAD = math.radians(5.0)  # heading sigma added after a snap to the magnetometer
_DEFAULT_DIP_DEG = 60.0  # the dip assumed until one is known (mid-latitudes, northern hemisphere)
_DIP_SIGMA_KNOWN_DEG = 0.5  # dip sigma at a new calibration with the dip from the WMM
_DIP_SIGMA_UNKNOWN_DEG = 3.0  # ... and without
_LOADED_SOFT_IRON_SIGMA = 0.02  # soft-iron (D entries) sigma of a given or loaded calibration
_UNCALIBRATED_SOFT_IRON_SIGMA = 0.1  # ... of the identity while uncalibrated
_SEED_SOFT_IRON_SIGMA = 0.01  # ... of a batch-fit seed
_SEED_MIN_HARD_IRON_SIGMA_UT = 0.3  # a seed's hard-iron sigma: the fit's, at least this ...
_SEED_HARD_IRON_SIGMA_FACTOR = 2.0  # ... times this margin
_RESTORED_HARD_IRON_SIGMA_UT = 0.5  # hard-iron sigma of a calibration switched back to from the bank
_RESTORED_SOFT_IRON_SIGMA = 0.005  # ... and its soft-iron sigma
_MIN_ACCEL_NORM_M_S2 = 1e-3  # an accelerometer reading shorter than this gives no vertical
_MIN_HORIZONTAL_UT = 1e-6  # a field this close to vertical gives no heading
_NEAR_AXIS_COS = 0.9  # no heading at all: body x is north unless the vertical is this near it (then y)
_REF_AVERAGE_TOLERANCE = 0.1  # averaged readings: within this share of the reference strength
_REF_AVERAGE_MIN_READINGS = 10  # ... at least this many
_SCALE_CHECK_S = 5.0  # a learned reference's scale convention (det C = 1) checked this often ...
_SCALE_TOLERANCE = 0.02  # ... and C rescaled when det(C)^(1/3) is further than this from 1
_ESTIMATE_CACHE_S = 0.1  # the calibration estimate in the output is recomputed at most this often
_DUE_TOLERANCE = 0.999  # an update is due after this share of its period (timestamps jitter)
_LEARNING = CalibratorState.LEARNING  # for the per-update checks (a global is cheaper than the enum's attribute)
_ATT = IDX.attitude
_GYRO0 = IDX.gyro_bias.start
_CAL = IDX.calibration
_F64 = np.dtype(np.float64)
_ABSENT = (None, None)  # _vec of an absent or non-finite reading
_INIT_RECORDS = tuple(idle_record(n, RejectReason.NOT_INITIALISED) for n in ("accel", "mag", "rest"))
# records of a step without a measurement update (not due): accel by "sampled", mag by
# "sampled", "repeated", "not sampled"
_ACCEL_NOT_DUE = (idle_record("accel", RejectReason.NOT_DUE), idle_record("accel", RejectReason.NOT_SAMPLED))
_MAG_NOT_DUE = (idle_record("mag", RejectReason.NOT_DUE), idle_record("mag", RejectReason.REPEATED),
                idle_record("mag", RejectReason.NOT_SAMPLED))


def _inv3(A: np.ndarray) -> np.ndarray:
    """Inverse of a 3x3 matrix by cofactors (cheaper than LAPACK for one small matrix)."""
    a, b, c = float(A[0, 0]), float(A[0, 1]), float(A[0, 2])
    d, e, f = float(A[1, 0]), float(A[1, 1]), float(A[1, 2])
    g, h, i = float(A[2, 0]), float(A[2, 1]), float(A[2, 2])
    co0, co1, co2 = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * co0 + b * co1 + c * co2
    if det == 0.0 or not math.isfinite(det):
        raise np.linalg.LinAlgError("singular 3x3 matrix")
    return np.array(
        [
            [co0, c * h - b * i, b * f - c * e],
            [co1, a * i - c * g, c * d - a * f],
            [co2, b * g - a * h, a * e - b * d],
        ]
    ) / det


def _nis3(S: np.ndarray, y: np.ndarray) -> float:
    """``y^T S^-1 y`` for a symmetric 3x3 ``S`` (cofactors; no LAPACK call on the hot path)."""
    a, b, c = float(S[0, 0]), float(S[0, 1]), float(S[0, 2])
    d, e, f = float(S[1, 1]), float(S[1, 2]), float(S[2, 2])
    A, B, Cc = d * f - e * e, c * e - b * f, b * e - c * d
    D, E, F = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * A + b * B + c * Cc
    if not det > 0.0:
        return math.inf
    y0, y1, y2 = float(y[0]), float(y[1]), float(y[2])
    return (y0 * (A * y0 + B * y1 + Cc * y2) + y1 * (B * y0 + D * y1 + E * y2) + y2 * (Cc * y0 + E * y1 + F * y2)) / det


class _ErrorStateEKF:
    """The error state and its covariance, with filterpy's Joseph-form update extended by
    a gain mask; the last update's diagnostics as filterpy keeps them."""

    def __init__(self) -> None:
        self.x = np.zeros(IDX.dim)
        self.P = np.eye(IDX.dim)
        self.y = np.zeros(3)
        self.S = np.zeros((3, 3))
        self.SI = np.zeros((3, 3))
        self.K = np.zeros((IDX.dim, 3))
        self.nis = 0.0

    def innovation_cov(self, H: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``P H^T`` and ``H P H^T + R`` for a diagonal ``R`` given as its (m,) diagonal."""
        m = H.shape[0]
        PHT = np.empty((IDX.dim, m))
        S = np.empty((m, m))
        kernel.innovation(self.P, H, R, PHT, S)
        return PHT, S

    def update_masked(
        self, y: np.ndarray, H: np.ndarray, R: np.ndarray, PHT: np.ndarray, S: np.ndarray, mask: np.ndarray | None,
        tilt_only_rows: int = 0, down_body: np.ndarray | None = None,
    ) -> None:
        """Joseph-form update ``P = (I-KH) P (I-KH)^T + K R K^T`` valid for any gain
        (:func:`ahrs.kernel.joseph_update`; ``S`` already holds ``R``).

        ``mask`` (dim,) of 0/1 zeroes the gain rows of considered states. The first
        ``tilt_only_rows`` measurement rows (the accelerometer) may not turn the heading:
        their attitude gain is projected off ``down_body`` (the world vertical in the body).
        """
        m = y.shape[0]
        x = np.empty(IDX.dim)
        SI = np.empty((m, m))
        K = np.empty((IDX.dim, m))
        self.nis = kernel.joseph_update(self.P, PHT, S, y, mask, tilt_only_rows, down_body, x, SI, K)
        self.x, self.y, self.S, self.SI, self.K = x, y, S, SI, K


class AhrsFilter:
    """Attitude and heading with online hard/soft-iron calibration.

    Feed samples with :meth:`step`; each sensor may be absent (``None``) in any step.
    """

    def __init__(
        self,
        settings: FilterSettings = FilterSettings(),
        calibration: HardSoftIron | None = None,
        calibrator_settings: CalibratorSettings = CalibratorSettings(),
        gyro_modelled: bool = False,
    ) -> None:
        """``gyro_modelled``: a sensor model removes the gyro's bias before the filter (see
        :meth:`set_gyro_modelled`)."""
        self.settings = settings
        self._gyro_modelled = bool(gyro_modelled)
        self._ekf = _ErrorStateEKF()
        self._cal = MagCalibrator(calibrator_settings)
        # Field reference: fixed ("final") when it comes from the WMM, the settings, or a
        # loaded calibration; otherwise provisional until the first accepted fit, then held.
        self._ref: FieldReference | None = None
        self._ref_final = False
        self._dip_rad = 0.0
        base = wmm_reference(settings.location) if settings.location is not None else None
        if base is not None:
            self._set_reference(base.strength_uT, base.dip_deg, base.declination_deg, FieldSource.WMM, final=True)
        if settings.field_strength_uT is not None:
            self._set_reference(settings.field_strength_uT, base.dip_deg if base else _DEFAULT_DIP_DEG,
                                base.declination_deg if base else None, FieldSource.SETTINGS, final=True)
        self._dip_known = base is not None
        self._base_ref = (self._ref, self._ref_final)
        self._learning_enabled = settings.online_calibration
        self._update_period = 1.0 / settings.update_rate_hz
        # the per-sample path's settings and constants, looked up once
        self._due_dt = self._update_period * _DUE_TOLERANCE
        self._point_sampled = settings.gyro_point_sampled
        self._max_dt = settings.max_dt_s
        self._accel_lp_on = settings.accel_lp_tau_s > 0.0
        qd = np.zeros(IDX.dim)
        qd[IDX.attitude] = settings.gyro_noise_rad_s_sqrt_hz**2
        qd[IDX.gyro_bias] = settings.gyro_bias_walk_rad_s2_sqrt_hz**2
        self._q_diag_fixed = qd.copy()
        qd[IDX.hard_iron] = settings.hard_iron_walk_uT_sqrt_s**2
        qd[IDX.soft_iron] = settings.soft_iron_walk_per_sqrt_s**2
        qd[IDX.field_dip] = math.radians(settings.field_dip_walk_deg_sqrt_s) ** 2
        qd[IDX.hard_iron_tempco] = settings.hard_iron_tempco_walk_uT_per_C_sqrt_s**2
        self._q_diag_learning = qd
        self.stats = {"steps": 0, "nonfinite_inputs": 0, "gaps": 0, "time_backwards": 0,
                      "accel_rejected": 0, "mag_rejected": 0, "mag_reacquired": 0,
                      "mag_repeats": 0, "seeds": 0, "bank_switches": 0, "temp_jumps": 0, "rescales": 0,
                      "mag_rollbacks": 0}
        self._next_scale_check_t = -math.inf
        self._mag_fused_t = -math.inf  # the last magnetometer reading fused ...
        self._undisturbed_t = -math.inf  # ... and the last one not disturbed (sample times)
        # what the fused magnetometer readings since the last one that looked as usual did:
        # undone when a disturbance is detected
        self._approach = ApproachLog()
        self._ref_rescaled: FieldReference | None = None  # the reference a rescale made (one per learned reference)
        self.calibration_revision = 0
        self._health = CalibrationHealth()
        self._memory = CalibrationMemory()
        self._active_source = "loaded" if calibration is not None else "none"
        self._active_proven = calibration is not None  # given, or accepted with coverage before
        self._as_is = False  # the last reading of an uncalibrated sensor was used as it came
        self._accepted_t: float | None = None
        self._misfit_since: float | None = None
        self._next_bank_check_t = -math.inf
        self._reset_state(calibration)

    # ------------------------------------------------------------------ state handling
    def _reset_state(self, calibration: HardSoftIron | None) -> None:
        # The per-sample state is kept in floats (tuples): on the path of a sample without
        # a measurement update, building 3- and 4-element arrays would cost more than the
        # arithmetic. ``_q`` and ``_bg`` are the array views of ``_qt`` and ``_bgt``.
        self._qt: tuple[float, float, float, float] | None = None  # nominal quaternion
        self._bg = np.zeros(3)
        self._t: float | None = None
        self._gyro: list[float] | None = None  # the last gyro reading
        self._gyro_interval: list[float] | None = None  # the mean rate over the last interval
        self._yaw_from_mag = False
        self._reinit_attitude = False
        self._pend_dt = 0.0
        self._pend_w = (0.0, 0.0, 0.0)  # rotation (rad, body) since the last covariance prediction
        # the output of the last sample advanced: built on demand (output())
        self._out: AhrsOutput | None = None
        self._out_t = 0.0
        self._out_aiding: tuple[AidSourceRecord, AidSourceRecord, AidSourceRecord] | None = None
        # the aiding sources, each with its own timers and low-pass states
        self._accel = AccelControl(self.settings)
        self._accel_lp = AccelLowPass(self.settings)
        self._mag = MagControl(self.settings)
        self._rest = RestControl(self.settings)
        self._mag_delay = MagDelayEstimator(self.settings.mag_delay_window_s)
        self._motion_deg = 0.0  # decaying integral of rotation: "is the body moving?"
        self._ref_sum = np.zeros(3)  # strength, dip (deg), count: averaged reference for a given calibration
        self._ref_t0: float | None = None
        self._estimate_cache: CalibrationEstimate | None = None
        self._estimate_t = -math.inf
        # temperature: the latest reading, and its change not yet applied to b (k dT)
        self._temp: float | None = None
        self._pend_dT = 0.0
        self._kT = np.zeros(3)  # the hard iron's temperature slope, uT/C
        P = np.zeros((IDX.dim, IDX.dim))
        P[IDX.attitude, IDX.attitude] = np.eye(3) * _INIT_ATTITUDE_SIGMA_RAD**2
        P[IDX.gyro_bias, IDX.gyro_bias] = np.eye(3) * self._gyro_bias_init_sigma() ** 2
        self._ekf.P = P
        self._ekf.x = np.zeros(IDX.dim)
        self._set_calibration(calibration, loaded=calibration is not None)

    def _gyro_bias_init_sigma(self) -> float:
        s = self.settings
        return s.gyro_bias_init_sigma_modelled_rad_s if self._gyro_modelled else s.gyro_bias_init_sigma_rad_s

    @property
    def gyro_modelled(self) -> bool:
        return self._gyro_modelled

    def set_gyro_modelled(self, modelled: bool) -> None:
        """Whether a sensor model now removes the gyro's bias before the filter (a gyro
        model loaded, or removed). The readings change by what the model removes, so the
        bias learned so far no longer applies: it restarts at zero, uncorrelated, with the
        prior of ``gyro_bias_init_sigma_modelled_rad_s`` (a fitted model leaves only the
        bias's run-to-run change) or ``gyro_bias_init_sigma_rad_s``."""
        self._settle_output()
        self._gyro_modelled = bool(modelled)
        g = IDX.gyro_bias
        self._bg = np.zeros(3)
        P = self._ekf.P
        P[g, :] = 0.0
        P[:, g] = 0.0
        P[g, g] = np.eye(3) * self._gyro_bias_init_sigma() ** 2

    def _set_calibration(self, cal: HardSoftIron | None, loaded: bool, b_sigma_uT: float | None = None,
                         D_sigma: float = _LOADED_SOFT_IRON_SIGMA) -> None:
        if b_sigma_uT is None:
            b_sigma_uT = self.settings.loaded_hard_iron_sigma_uT
        if loaded or cal is None:
            self._cal_given = loaded
            self._ref_sum = np.zeros(3)
            self._ref_t0 = None
        if cal is None:
            self._b = np.zeros(3)
            self._D = np.eye(3)
            b_sigma_uT, D_sigma = self.settings.uncalibrated_hard_iron_sigma_uT, _UNCALIBRATED_SOFT_IRON_SIGMA
            self._status = CalStatus.UNCALIBRATED
        else:
            self._b = np.array(cal.b_uT, dtype=float)
            self._D = np.linalg.inv(cal.C)
            self._D = 0.5 * (self._D + self._D.T)
            self._status = CalStatus.GOOD if loaded else CalStatus.COARSE
        self._C = np.linalg.inv(self._D)
        P = self._ekf.P
        k = IDX.hard_iron_tempco
        # the slope is the sensor's: a new fit keeps it; a reset or a loaded calibration
        # (whose own temperature model the daemon applies before the filter) starts anew
        Pkk = P[k, k].copy()
        P[IDX.calibration, :] = 0.0
        P[:, IDX.calibration] = 0.0
        if loaded or cal is None or not Pkk.any():
            self._kT = np.zeros(3)
            Pkk = np.eye(3) * self.settings.hard_iron_tempco_sigma_uT_per_C**2
        P[k, k] = Pkk
        P[IDX.hard_iron, IDX.hard_iron] = np.eye(3) * b_sigma_uT**2
        P[IDX.soft_iron, IDX.soft_iron] = np.eye(6) * D_sigma**2
        dip_sigma_deg = _DIP_SIGMA_KNOWN_DEG if self._dip_known else _DIP_SIGMA_UNKNOWN_DEG
        P[IDX.field_dip, IDX.field_dip] = math.radians(dip_sigma_deg) ** 2
        if loaded:
            self._cal.mark_loaded()
        if not self._learning_enabled:
            self._cal.freeze(True)
        self.calibration_revision += 1
        self._estimate_cache = None
        self._mag.reset_residual()
        self._approach.clear()  # what readings taught the previous calibration is not this one's to undo
        self._health.reset()
        self._misfit_since = None

    @property
    def _q(self) -> np.ndarray | None:
        """The nominal quaternion as an array (None before initialisation)."""
        return None if self._qt is None else np.array(self._qt)

    @_q.setter
    def _q(self, q) -> None:
        self._qt = None if q is None else (float(q[0]), float(q[1]), float(q[2]), float(q[3]))

    @property
    def _bg(self) -> np.ndarray:
        """The gyro bias estimate (rad/s); ``_bgt`` holds it in floats."""
        return self._bga

    @_bg.setter
    def _bg(self, bg: np.ndarray) -> None:
        self._set_bias_floats(tuple(np.asarray(bg, dtype=float).tolist()))

    def _set_bias_floats(self, bgt: tuple[float, float, float]) -> None:
        """The gyro bias from three floats: ``_bgt`` and the array ``_bga`` kept together."""
        self._bgt = bgt
        self._bga = np.array(bgt)

    @property
    def learning_enabled(self) -> bool:
        return self._learning_enabled

    def set_learning(self, enabled: bool) -> None:
        """Freeze (False) or resume (True) online calibration learning."""
        self._settle_output()
        self._learning_enabled = bool(enabled)
        self._cal.freeze(not self._learning_enabled)
        self._estimate_cache = None

    def reset_calibration(self) -> None:
        """Forget the magnetometer calibration (identity, large uncertainty, collect anew)."""
        self._settle_output()
        self._cal.reset()
        if not self._learning_enabled:
            self._cal.freeze(True)
        self._set_calibration(None, loaded=False)
        self._ref, self._ref_final = self._base_ref
        if self._ref is not None:
            self._dip_rad = math.radians(self._ref.dip_deg)

    def load_calibration(self, cal: HardSoftIron, field_uT: float | None = None,
                         bank: tuple[StoredCalibration, ...] | None = None) -> None:
        """Start from a saved calibration (e.g. loaded from a file), with the bank of
        earlier calibrations saved beside it (None keeps the bank the filter has).

        ``field_uT`` (the strength C is scaled to) is the reference strength until the first
        readings are averaged; the file holds no dip, so without a known field (WMM) the dip
        comes from the first reading and then from the same average (held after it): a
        default dip held fixed would tilt every heading while learning is off."""
        self._settle_output()
        if field_uT is not None and not self._ref_final:
            dip = self._dip_deg() if self._ref is not None else _DEFAULT_DIP_DEG
            self._set_reference(float(field_uT), dip, None, FieldSource.LOADED, final=False)
        self._set_calibration(cal, loaded=True)
        self._active_source, self._accepted_t = "loaded", None
        self._active_proven = True
        if bank is not None:
            self._memory.set_entries(bank)
        self._yaw_from_mag = False

    @property
    def calibration_bank(self) -> tuple[StoredCalibration, ...]:
        """The earlier accepted calibrations the filter keeps (most recent first), to switch
        back to when the active one stops explaining the readings and a stored one does."""
        return self._memory.entries

    def _active_stored(self) -> StoredCalibration | None:
        """The active calibration as a bank entry (None while uncalibrated)."""
        if self._status < CalStatus.COARSE:
            return None
        resid = self._mag.resid_ewma
        return StoredCalibration(HardSoftIron(self._C.copy(), self._b.copy()),
                                 self._ref.strength_uT if self._ref is not None else None,
                                 None if resid is None else 100.0 * math.sqrt(resid), self._accepted_t,
                                 self._active_source)

    def _switch_to(self, match: BankMatch) -> None:
        """Make a stored calibration active again; the active one takes its place in the bank."""
        old = self._active_stored()
        self._memory.forget(match.index)
        if old is not None:
            self._memory.remember(old)
        e = match.entry
        self._set_calibration(e.calibration, loaded=False, b_sigma_uT=_RESTORED_HARD_IRON_SIGMA_UT,
                              D_sigma=_RESTORED_SOFT_IRON_SIGMA)
        self._status = CalStatus.GOOD
        self._active_source, self._accepted_t = e.source, e.accepted_s
        self._active_proven = True  # it was accepted with coverage before
        self._cal.restored(f"switched back to a stored calibration (field-norm residual {match.resid_pct:.1f} %)")
        self._mag.bad_s = self._mag.nis_bad_s = 0.0
        self.stats["bank_switches"] += 1

    def _watch_calibration(self, t_s: float, mag: np.ndarray, M: np.ndarray, F: float, down: np.ndarray,
                           nis: float | None) -> None:
        """Feed the calibration health and the bank's window; switch back to a stored
        calibration when the active one has not fitted the readings for half a second and
        a stored one explains them."""
        self._memory.push(t_s, mag, down)
        if self._status < CalStatus.COARSE or F <= 0.0 or self._ref is None:
            return
        ref = self._ref
        self._health.update(t_s, F / ref.strength_uT - 1.0, mag_fuse.dip_deg(M, F, down) - self._dip_deg(), nis)
        if not self._health.misfit():
            self._misfit_since = None
            return
        if self._misfit_since is None:
            self._misfit_since = t_s
        if (t_s - self._misfit_since < _BANK_MISFIT_S or t_s < self._next_bank_check_t
                or not self._memory.entries or not self._learning_enabled):
            return
        self._next_bank_check_t = t_s + _BANK_CHECK_S
        match = self._memory.best_match(ref.strength_uT, self._dip_deg())
        if match is not None:
            self._switch_to(match)

    def _set_reference(self, strength_uT: float, dip_deg: float, declination_deg: float | None, source: FieldSource,
                       final: bool | None = None) -> None:
        self._ref = FieldReference(strength_uT, dip_deg, declination_deg, source)
        self._dip_rad = math.radians(dip_deg)
        if final is not None:
            self._ref_final = final

    def _field_world(self) -> np.ndarray:
        """The reference field in magnetic-north NED, uT."""
        F, dip = self._ref.strength_uT, self._dip_rad
        return np.array([F * math.cos(dip), 0.0, F * math.sin(dip)])

    @property
    def mag_delay_s(self) -> float:
        """The magnetometer's lag behind the gyro in use: the setting, or the online estimate."""
        return self.settings.mag_delay_s if self.settings.mag_delay_s is not None else self._mag_delay.delay_s

    def _dip_deg(self) -> float:
        return math.degrees(self._dip_rad)

    @property
    def calibration(self) -> HardSoftIron:
        return HardSoftIron(self._C, self._b)

    @property
    def field_reference(self) -> FieldReference | None:
        """The reference field, with the dip as currently estimated."""
        if self._ref is None:
            return None
        r = self._ref
        return FieldReference(r.strength_uT, self._dip_deg(), r.declination_deg, r.source)

    @property
    def calibrator(self) -> MagCalibrator:
        return self._cal

    # ------------------------------------------------------------------ helpers
    def _vec(self, v) -> tuple[np.ndarray, list[float]] | tuple[None, None]:
        """Boundary check of one sensor vector: 3 values; NaN/inf count as not sampled.
        The reading as an array and as a list of floats, or ``(None, None)``."""
        if v is None:
            return _ABSENT
        if type(v) is np.ndarray and v.dtype is _F64 and v.shape == (3,):
            a = v  # the common case, without asarray's and reshape's cost
        else:
            a = np.asarray(v, dtype=float).reshape(-1)
            if a.shape != (3,):
                raise ValueError(f"sensor vectors must have 3 values, got shape {np.shape(v)}")
        f = a.tolist()
        if not math.isfinite(f[0] + f[1] + f[2]):
            self.stats["nonfinite_inputs"] += 1
            return _ABSENT
        return a, f

    def _initialise(self, accel: np.ndarray, mag: np.ndarray | None) -> bool:
        na = float(np.linalg.norm(accel))
        if not na > _MIN_ACCEL_NORM_M_S2:
            return False
        down = -accel / na  # world z (down) seen in the body
        ref = None
        if mag is not None:
            M = self._C @ (mag - self._b)
            ref = M - (M @ down) * down
        if ref is None or float(np.linalg.norm(ref)) < _MIN_HORIZONTAL_UT:
            ex = np.array([1.0, 0.0, 0.0]) if abs(down[0]) < _NEAR_AXIS_COS else np.array([0.0, 1.0, 0.0])
            ref = ex - (ex @ down) * down
        north = ref / np.linalg.norm(ref)
        east = np.cross(down, north)
        # rows of R (body to world) are the world axes seen in the body
        self._q = rotmat_to_quat(np.vstack([north, east, down]))
        self._yaw_from_mag = mag is not None
        if mag is not None and self._ref is None:
            self._learn_reference_from(mag, down)
        return True

    def _learn_reference_from(self, mag: np.ndarray, down_body: np.ndarray) -> None:
        M = self._C @ (mag - self._b)
        F = float(np.linalg.norm(M))
        if not PLAUSIBLE_FIELD_UT[0] <= F <= PLAUSIBLE_FIELD_UT[1]:
            return
        self._set_reference(F, mag_fuse.dip_deg(M, F, down_body), None, FieldSource.PROVISIONAL, final=False)

    def _average_reference(self, F: float, sin_dip: float) -> None:
        """A given calibration and no known field: the reference strength and dip are the
        mean of the first ``_REF_AVERAGE_S`` of readings (within 10 % of the first), then
        held, so that the given calibration's scale stands (no fit replaces it to fix it)."""
        if self._ref is not None and abs(F / self._ref.strength_uT - 1.0) > _REF_AVERAGE_TOLERANCE:
            return
        dip_deg = math.degrees(math.asin(max(-1.0, min(1.0, sin_dip))))
        self._ref_sum += (F, dip_deg, 1.0)
        if self._ref_t0 is None:
            self._ref_t0 = self._t
            if self._ref is not None and self._ref.source is FieldSource.LOADED:
                # the loaded strength holds until the average; the dip, which no file has,
                # is this reading's meanwhile
                self._set_reference(self._ref.strength_uT, dip_deg, self._ref.declination_deg, FieldSource.LOADED)
        if self._t - self._ref_t0 >= _REF_AVERAGE_S and self._ref_sum[2] >= _REF_AVERAGE_MIN_READINGS:
            n = self._ref_sum[2]
            self._set_reference(self._ref_sum[0] / n, self._ref_sum[1] / n, None, FieldSource.LEARNED, final=True)

    def _heading_sigma_rad(self) -> float:
        """The EKF's 1-sigma heading (about world down), rad."""
        down = quat_to_rotmat(self._qt)[2, :]
        v = float(down @ self._ekf.P[IDX.attitude, IDX.attitude] @ down)
        return math.sqrt(v) if v > 0.0 else 0.0

    def _snap_yaw_to_mag(self, mag: np.ndarray) -> None:
        """Set the heading directly from the magnetometer (first fix, or after a re-seed)."""
        R = quat_to_rotmat(self._qt)
        down = R[2, :]  # world z in body
        M = self._C @ (mag - self._b)
        h = M - (M @ down) * down
        if float(np.linalg.norm(h)) < _MIN_HORIZONTAL_UT:
            return
        north = h / np.linalg.norm(h)
        east = np.cross(down, north)
        self._q = rotmat_to_quat(np.vstack([north, east, down]))
        P = self._ekf.P
        # heading uncertainty after a snap: a few degrees about world down, in body axes
        Pd = _SNAP_HEADING_SIGMA_RAD**2 * np.outer(down, down)
        P[IDX.attitude, IDX.attitude] += Pd
        self._yaw_from_mag = True

    # ------------------------------------------------------------------ the step
    def step(
        self,
        t_s: float,
        gyro_rad_s=None,
        accel_m_s2=None,
        mag_uT=None,
        temp_C: float | None = None,
    ) -> AhrsOutput | None:
        """Process one sample (any sensor may be None). Returns None until initialised.

        Non-finite sensor vectors count as "not sampled". ``t_s`` must be finite.
        ``temp_C`` (the sensor's temperature, deg C, or None): its changes move the hard
        iron by the learned slope (a non-finite one, or a jump beyond
        ``max_temp_step_C``, moves nothing).

        Integrate the gyro; run the rest source (its own zero-rate update); when an update
        is due, predict the covariance, stack the rows of the accelerometer and
        magnetometer as their controls allow, run one masked Joseph update and inject it;
        feed the batch-fit seeding; output. The same as :meth:`advance` then :meth:`output`.
        """
        if not self.advance(t_s, gyro_rad_s, accel_m_s2, mag_uT, temp_C):
            return None
        return self.output()

    def advance(
        self,
        t_s: float,
        gyro_rad_s=None,
        accel_m_s2=None,
        mag_uT=None,
        temp_C: float | None = None,
    ) -> bool:
        """:meth:`step` without building its output: True once initialised (when
        :meth:`step` would return an output), False before. :meth:`output` builds the
        output of the sample advanced last, for the samples that are published."""
        if not math.isfinite(t_s):
            raise ValueError(f"time must be finite, got {t_s!r}")
        self._out = self._out_aiding = None
        gyro, gyro_f = self._vec(gyro_rad_s)
        accel, accel_f = self._vec(accel_m_s2)
        mag, mag_f = self._vec(mag_uT)
        self.stats["steps"] += 1
        if temp_C is not None:
            self._temperature(temp_C)
        mag_repeated = False
        if mag is not None and self._mag.is_repeat(mag_f):
            self.stats["mag_repeats"] += 1
            mag, mag_repeated = None, True
        if gyro is not None:
            # the rate over the interval ending now: this reading (IMUs deliver the mean
            # rate over the sample interval), or, for point-sampled rates, the mean of the
            # previous and this reading (trapezoid)
            prev = self._gyro
            if self._point_sampled and prev is not None:
                self._gyro_interval = [0.5 * (gyro_f[0] + prev[0]), 0.5 * (gyro_f[1] + prev[1]),
                                       0.5 * (gyro_f[2] + prev[2])]
            else:
                self._gyro_interval = gyro_f
            self._gyro = gyro_f

        if self._qt is None:
            if accel is None or not self._initialise(accel, mag):
                return False
            self._t = t_s
            self._done(t_s, _INIT_RECORDS)
            return True

        dt = t_s - self._t
        if dt < 0.0:
            self.stats["time_backwards"] += 1
            dt = 0.0
        elif dt > self._max_dt:
            self.stats["gaps"] += 1
            self._gap()
            self._t = t_s
            dt = 0.0
        elif dt > 0.0:
            self._integrate(dt)
            self._t = t_s
        if self._reinit_attitude and accel is not None:
            self._reinit_attitude = not self._initialise(accel, mag)
            P = self._ekf.P
            P[IDX.attitude, :] = 0.0
            P[:, IDX.attitude] = 0.0
            P[IDX.attitude, IDX.attitude] = np.eye(3) * _INIT_ATTITUDE_SIGMA_RAD**2

        # ---- rest source: every sample, with its own zero-rate update of the gyro bias
        zaru = self._rest.control(gyro_f, accel_f, dt, t_s, self._bgt)
        if zaru is not None:
            self._zero_rate_update(*zaru)

        # the accel low-pass runs at every sample (decimating first would alias vibration)
        accel_lp_on = accel is not None and self._accel_lp_on
        if accel_lp_on:
            self._accel_lp.feed(accel_f, t_s)
        # Covariance prediction and measurement updates run at most at update_rate_hz (as
        # PX4's EKF2 runs on a down-sampled IMU); the quaternion is integrated every sample.
        due = self._pend_dt >= self._due_dt or (mag is not None and self._mag.forces_update(t_s, self._update_period))
        if not due and self._yaw_from_mag:
            self._done(t_s, (_ACCEL_NOT_DUE[accel is None],
                             _MAG_NOT_DUE[0 if mag is not None else 1 if mag_repeated else 2],
                             self._rest.record))
            return True
        if self._pend_dt > 0.0:
            self._predict(self._pend_dt, np.array(self._pend_w))
            self._pend_dt = 0.0
            self._pend_w = (0.0, 0.0, 0.0)
        if mag is not None:
            self._mag.begin(t_s)
            if not self._yaw_from_mag:
                self._snap_yaw_to_mag(mag)

        # ---- measurement update: accel and mag rows stacked, one masked update
        accel_lp = self._accel_lp.value() if accel_lp_on else accel
        accel_rec, mag_rec = self._update(accel, accel_lp, mag, mag_repeated)
        if mag is not None:
            if self._mag.onset:
                self._undo_approach()
            if mag_rec.fused:
                self._mag_fused_t = t_s
            if not self._mag.disturbed:
                self._undisturbed_t = t_s

        # ---- calibration seeding (background batch fits)
        if mag is not None:
            decision = self._cal.add(t_s, mag, self._C, self._b, self._mag.disturbed, self._motion_deg > _ROTATING_DEG,
                                     self._ref.strength_uT if self._ref_final else None, self._as_is)
            if decision is not None:
                self._apply_seed(decision, mag)
            elif t_s >= self._next_scale_check_t:
                self._next_scale_check_t = t_s + _SCALE_CHECK_S
                self._keep_scale_convention()
        self._done(t_s, (accel_rec, mag_rec, self._rest.record))
        return True

    def _done(self, t_s: float, aiding: tuple[AidSourceRecord, AidSourceRecord, AidSourceRecord]) -> None:
        """The sample is advanced: keep what its output is built from (on demand), and
        refresh the calibration estimate of the outputs (at most every _ESTIMATE_CACHE_S,
        at the samples where step() has always refreshed it, whichever are output)."""
        self._out_t = t_s
        self._out_aiding = aiding
        if self._estimate_cache is None or t_s - self._estimate_t >= _ESTIMATE_CACHE_S or t_s < self._estimate_t:
            self._estimate_cache = self.calibration_estimate()
            self._estimate_t = t_s

    def output(self) -> AhrsOutput | None:
        """The output of the sample advanced last (what :meth:`step` returned or would have
        returned for it), built on the first call and the same object on the next ones;
        None before initialisation (or when the last :meth:`advance` returned False)."""
        out = self._out
        if out is None and self._out_aiding is not None:
            out = self._out = self._output(self._out_t, self._out_aiding)
        return out

    def _settle_output(self) -> None:
        """Build the pending output before a call that changes the state it is built from
        (set_learning, reset_calibration, load_calibration, set_gyro_modelled), so that output() still gives
        the advanced sample's."""
        self.output()

    def _update(self, accel: np.ndarray | None, accel_lp: np.ndarray | None, mag: np.ndarray | None,
                mag_repeated: bool) -> tuple[AidSourceRecord, AidSourceRecord]:
        """Stack the rows of the sampled sources (accel first, then mag), gate each, fuse
        the kept rows in one masked Joseph update and inject it; the two records."""
        s = self.settings
        ekf = self._ekf
        acc_ctl, mag_ctl = self._accel, self._mag
        Rt = np.ascontiguousarray(quat_to_rotmat(self._qt).T)  # the kernel's rows take C-contiguous arrays
        down = Rt[:, 2].copy()  # the world vertical in the body (C-contiguous, for the kernel too)
        mag_obs = self._mag_observation(mag, Rt) if mag is not None else None
        n_rows = (3 if accel is not None else 0) + (3 if mag_obs is not None else 0)
        accel_rec = mag_rec = None
        mag_watch = None
        if accel is None:
            accel_rec = acc_ctl.idle(RejectReason.NOT_SAMPLED)
        if mag_obs is None:
            mag_rec = mag_ctl.idle(RejectReason.NO_REFERENCE if mag is not None else
                                   RejectReason.REPEATED if mag_repeated else RejectReason.NOT_SAMPLED)
        if not n_rows:
            return accel_rec, mag_rec

        # ---- rows from the sources' fuse parts
        H = np.zeros((n_rows, IDX.dim))
        y = np.empty(n_rows)
        Rd = np.empty(n_rows)
        r = 0
        if accel is not None:
            acc_y = accel_fuse.fill_rows(accel_lp, Rt, s.gravity_m_s2, H[0:3], y[0:3])
            Rd[0:3] = acc_ctl.noise_var(accel, self._rest.rest_s)
            r = 3
        estimating = as_is = False
        if mag_obs is not None:
            mag_c, M, F = mag_obs
            ref = self._ref
            Hm = H[r:r + 3]
            mag_fuse.fill_rows(mag_c, Rt, self._D, self._b, ref.strength_uT, self._dip_rad, s.mag_tilt_coupling, Hm,
                               y[r:r + 3])
            calibrated = self._status >= CalStatus.COARSE
            strength = ref.strength_uT
            # no calibration yet: the readings as they are, while their strengths agree
            if not calibrated and F > 0.0:
                unc = mag_ctl.uncalibrated_strength(self._t, F)
                if unc is not None:
                    as_is, strength = True, unc
            if self._as_is and not as_is and not calibrated:
                # the readings stopped agreeing: the heading they gave is unproven
                self._reacquire_heading(Rt)
            self._as_is = as_is
            tested = calibrated or as_is
            var_scale = mag_ctl.field_test(M, F, down, strength, self._dip_rad, tested)
            # this reading estimates the calibration: it may learn, and the motion excites it
            estimating = mag_ctl.learn_ok and self._learning_active()
            if mag_ctl.calibration_known(calibrated or as_is, estimating):
                Hm[:, IDX.calibration] = 0.0
            mag_y = y[r:r + 3].copy()
            Rd[r:r + 3] = mag_fuse.noise_var(s, calibrated, ref.strength_uT, var_scale)
        PHT, S = ekf.innovation_cov(H, Rd)
        S_diag = S.diagonal()  # read-only view: the records' innovation variances

        # ---- the controls' gates
        keep = []
        accel_fused = mag_fused = False
        if accel is not None:
            accel_rec = acc_ctl.gate(acc_y, S_diag[0:3], _nis3(S[0:3, 0:3], acc_y))
            accel_fused = accel_rec.fused
            if accel_fused:
                keep.extend((0, 1, 2))
            else:
                self.stats["accel_rejected"] += 1
        if mag_obs is not None:
            mag_rec = mag_ctl.gate(mag_y, S_diag[r:r + 3], _nis3(S[r:r + 3, r:r + 3], mag_y), tested)
            mag_watch = (mag, M, F, down, mag_rec.nis)
            if s.mag_delay_s is None and calibrated and mag_ctl.learn_ok and self._gyro_interval is not None:
                # the lag estimated online from an accepted calibration's undisturbed readings:
                # the innovation of the reading as it came (not brought forward)
                M0, _ = mag_fuse.calibrated_field(mag, self._C, self._b)
                self._mag_delay.update(self._t, np.array(self._gyro_interval) - self._bg, M0,
                                       M0 - Rt @ self._field_world())
            mag_fused = mag_rec.fused
            if mag_fused:
                keep.extend((r, r + 1, r + 2))
            elif mag_rec.rejected_reason is RejectReason.TIMEOUT:
                self.stats["mag_reacquired"] += 1
                self._reacquire_heading(Rt)
            else:  # strength, dip or gate
                self.stats["mag_rejected"] += 1

        # ---- one masked Joseph update of the kept rows
        if keep:
            if len(keep) != n_rows:
                H, y, Rd = H[keep], y[keep], Rd[keep]
                PHT = np.ascontiguousarray(PHT[:, keep])  # the kernel takes C-contiguous arrays
                S = np.ascontiguousarray(S[np.ix_(keep, keep)])
            # (a fused accelerometer reading off gravity, a sustained acceleration, does not
            # teach the gyro bias: ahrs.aiding.accel_control)
            mask = mag_ctl.gain_mask(mag_fused and estimating, mag_fused and as_is,
                                     not accel_fused or acc_ctl.teaches_bias(accel_rec))
            ekf.update_masked(y, H, Rd, PHT, S, mask, acc_ctl.TILT_ONLY_ROWS if accel_fused else 0, down)
            if mag_fused:
                # the heading corrections since the last usual reading: a disturbance's approach, if one follows
                # (with an accepted calibration: before it, readings off the running strength
                # are an uncalibrated sensor's hard iron as often as a magnet's approach)
                if not mag_ctl.normal and calibrated:
                    self._approach.note(self._t, float(down @ ekf.x[_ATT]),
                                        ekf.x[_CAL].copy() if estimating else None)
                else:
                    self._approach.clear()
            self._inject(ekf.x)
        if mag_watch is not None:
            self._watch_calibration(self._t, *mag_watch)
        return accel_rec, mag_rec

    def _undo_approach(self) -> None:
        """A disturbance is detected (its first reading off in strength or dip): its
        approach was fused before the tests could tell, the readings since the last usual
        one (:class:`ahrs.aiding.mag_approach.ApproachLog`). What they taught is undone:
        the heading is turned back about world down, and the calibration (hard and soft iron,
        dip, the hard iron's slope) moved back by what they moved it. The covariance keeps
        what those readings took off it (slightly optimistic; a few tenths of a second of
        readings)."""
        taken = self._approach.take()
        if taken is None:
            return
        total, moved = taken
        self.stats["mag_rollbacks"] += 1
        self._mag.undo_approach_residual()
        if moved is not None:
            dx = np.zeros(IDX.dim)
            dx[_CAL] = -moved
            self._move_calibration(dx)
        h = -0.5 * total
        # q <- exp(-total e_down) (x) q: a turn about the world vertical, in the world frame
        self._qt = quat_mul_floats((math.cos(h), 0.0, 0.0, math.sin(h)), self._qt)

    def _mag_observation(self, mag: np.ndarray, Rt: np.ndarray) -> tuple[np.ndarray, np.ndarray, float] | None:
        """The reading (delay-compensated), its calibrated field and magnitude; None while
        no plausible reference field exists (e.g. a hard iron of hundreds of uT: then the
        reading only feeds the batch fit). Learns or averages the reference on the way."""
        delay = self.mag_delay_s
        if delay and self._gyro_interval is not None:
            mag = mag_fuse.compensate_delay(mag, np.array(self._gyro_interval) - self._bg, self._b, self._C, self._D,
                                            delay)
        M, F = mag_fuse.calibrated_field(mag, self._C, self._b)
        if self._ref is None:
            self._learn_reference_from(mag, Rt[:, 2])
            if self._ref is None:
                return None
        if not self._ref_final and self._cal_given and F > 0.0:
            self._average_reference(F, float(M @ Rt[:, 2]) / F)
        return mag, M, F

    def _zero_rate_update(self, mean_rate: np.ndarray, span_s: float) -> None:
        """At rest the mean gyro reading observes the gyro bias (ZARU): an update of its
        own that moves the gyro bias only."""
        y, H, R = zaru_rows(mean_rate, self._bg, span_s, self.settings)
        ekf = self._ekf
        PHT, S = ekf.innovation_cov(H, R)
        ekf.update_masked(y, H, R, PHT, S, REST_GAIN_MASK)
        self._inject(ekf.x)
        self._rest.fused(y, S, ekf.nis)

    # ------------------------------------------------------------------ pieces
    def _temperature(self, temp_C: float) -> None:
        try:
            T = float(temp_C)
        except (TypeError, ValueError):
            T = math.nan
        if not math.isfinite(T):
            self.stats["nonfinite_inputs"] += 1
            return
        if self._temp is not None:
            d = T - self._temp
            if abs(d) <= self.settings.max_temp_step_C:
                self._pend_dT += d
            else:
                self.stats["temp_jumps"] += 1
        self._temp = T

    def _integrate(self, dt: float) -> None:
        """Nominal attitude over one sample interval; the rotation is kept for the next
        covariance prediction (in floats: this runs at every sample)."""
        gi = self._gyro_interval
        if gi is not None:
            bg = self._bgt
            wx, wy, wz = (gi[0] - bg[0]) * dt, (gi[1] - bg[1]) * dt, (gi[2] - bg[2]) * dt
            self._qt = quat_mul_exp_floats(self._qt, wx, wy, wz)
            self._accel_lp.rotate(wx, wy, wz)
            self._motion_deg = (self._motion_deg * math.exp(-dt / _MOTION_TAU_S)
                                + math.sqrt(wx * wx + wy * wy + wz * wz) * _RAD2DEG)
            pw = self._pend_w
            self._pend_w = (pw[0] + wx, pw[1] + wy, pw[2] + wz)
        self._pend_dt += dt

    def _predict(self, dt: float, wdt: np.ndarray) -> None:
        """Covariance over ``dt`` during which the body turned by ``wdt`` (rad, body)
        (:func:`ahrs.kernel.predict_cov`); the hard iron moved by its temperature slope."""
        dT = self._pend_dT
        if dT:
            # b moves with the temperature by its slope: F = I + dT E(hard iron, slope)
            self._pend_dT = 0.0
            self._b = self._b + self._kT * dT
        learning = self._learning_enabled and self._cal.state is _LEARNING
        qd = self._q_diag_learning if learning else self._q_diag_fixed
        kernel.predict_cov(self._ekf.P, wdt, dt, dT, qd, self.settings.gyro_scale_noise_sqrt_s)

    def _learning_active(self) -> bool:
        """Calibration states move only while learning an accepted calibration, and while
        the body rotates (the motion excites them); otherwise they are considered states.
        Before the first accepted fit nothing is learned by the EKF (the batch fit decides)."""
        if not (self._learning_enabled and self._cal.state is _LEARNING):
            return False
        return self._motion_deg > _ROTATING_DEG

    def _reacquire_heading(self, Rt: np.ndarray) -> None:
        """Open the heading uncertainty (about world down) so the magnetometer pulls it back."""
        down = Rt[:, 2]
        P = self._ekf.P
        P[IDX.attitude, IDX.attitude] += _REACQUIRE_HEADING_SIGMA_RAD**2 * np.outer(down, down)

    def _gap(self) -> None:
        """No integration across a gap: the motion during it is unknown, so the attitude
        is re-initialised from the next accelerometer (and magnetometer) reading; gyro
        bias and calibration are kept."""
        self._reinit_attitude = True
        self._accel_lp.reset()
        self._pend_dt = 0.0
        self._pend_w = (0.0, 0.0, 0.0)
        self._gyro = None
        self._gyro_interval = None
        self._rest.interrupt()

    def _inject(self, dx: np.ndarray) -> None:
        """Fold the error state into the nominal state and reset it (the attitude, gyro
        bias and the test for a calibration change on the floats of one ``tolist``: the
        same sums as the array slices, at a fraction of their calls)."""
        d = dx.tolist()
        a, g = _ATT.start, _GYRO0
        self._qt = quat_mul_exp_floats(self._qt, d[a], d[a + 1], d[a + 2])
        bg = self._bgt
        self._set_bias_floats((bg[0] + d[g], bg[1] + d[g + 1], bg[2] + d[g + 2]))
        if any(d[_CAL]):
            self._move_calibration(dx)
        self._ekf.x = np.zeros(IDX.dim)

    def _move_calibration(self, dx: np.ndarray) -> None:
        """Add the calibration part of the error state ``dx`` (dim,) to the nominal one."""
        ddip = float(dx[IDX.field_dip.start])
        if ddip:
            self._dip_rad = min(max(self._dip_rad + ddip, -0.5 * math.pi), 0.5 * math.pi)
        self._b = self._b + dx[IDX.hard_iron]
        self._kT = self._kT + dx[IDX.hard_iron_tempco]
        D = self._D + sym6_to_mat(dx[IDX.soft_iron])
        self._D = D
        self._C = _inv3(D)

    def _apply_seed(self, decision: SeedDecision, mag: np.ndarray) -> None:
        if decision.as_is:
            self._keep_as_is(decision)
            return
        cal = decision.calibration
        old = self._active_stored()
        if old is not None:
            self._memory.remember(old)
        sensor_fixed = decision.reason.startswith("sensor-fixed")
        soft_iron_known = sensor_fixed and self._status >= CalStatus.GOOD
        b_sig = float(max(np.max(decision.fit.b_sigma_uT), _SEED_MIN_HARD_IRON_SIGMA_UT)) * _SEED_HARD_IRON_SIGMA_FACTOR
        self._set_calibration(cal, loaded=False, b_sigma_uT=b_sig, D_sigma=_SEED_SOFT_IRON_SIGMA)
        # a sensor-fixed change re-learns the hard iron with the soft iron it had
        self._status = CalStatus.GOOD if decision.fit.model == "ellipsoid" or soft_iron_known else CalStatus.COARSE
        self._accepted_now("sensor_fixed" if sensor_fixed else "fit")
        if not self._ref_final:
            # Soft-iron scale is only observable relative to the field: learn the strength
            # once, from the first ellipsoid fit (det C = 1 convention), and hold it.
            dip = self._dip_deg() if self._ref else _DEFAULT_DIP_DEG
            self._set_reference(decision.fit.field_uT, dip, None, FieldSource.LEARNED,
                                final=decision.fit.model == "ellipsoid")
        held = self._mag_fused_t <= self._undisturbed_t  # nothing fused since the disturbance began
        if not (sensor_fixed and held and self._heading_sigma_rad() < _SNAP_HEADING_SIGMA_RAD):
            # a sensor-fixed change (a magnet clipped on) seen with every reading rejected
            # since it began: the heading is the gyro's; while that is still better known
            # than a snap would make it, the EKF takes the new calibration's readings from
            # there (a disturbance long enough to be fused again, weakly, pulled it: snap)
            self._snap_yaw_to_mag(mag)
        if not self._dip_known:
            # a first dip from the seed's calibrated buffer and the current tilt; the EKF
            # refines it as a state
            down = quat_to_rotmat(self._q)[2, :]
            M, F = mag_fuse.calibrated_field(mag, self._C, self._b)
            self._set_reference(self._ref.strength_uT, mag_fuse.dip_deg(M, F, down), self._ref.declination_deg,
                                self._ref.source)

    def _keep_scale_convention(self) -> None:
        """Hold a learned reference strength to the convention it was learned by.

        Without a known field the scale of ``C`` is not observable: only ``C`` and the
        reference strength together are. The reference is learned once, from the first
        ellipsoid fit's ``det C = 1`` (the field strength of the raw readings), or from the
        readings kept as they come (``C = I``). When that fit was pulled by a disturbance
        (a magnet passing while its readings were collected: 6 % in the simulator's
        ``magnet`` scenario), the EKF, holding ``|C (H - b)|`` to the wrong strength while it
        corrects ``b``, grows ``C`` by the same share. So once the calibration is trusted
        (published status GOOD or better, the field undisturbed), ``C`` is divided by
        ``s = det(C)^(1/3)`` when ``s`` is more than :data:`_SCALE_TOLERANCE` from 1, and
        the reference strength with it: the field's direction, so the heading, is
        unchanged. Once per learned reference: after it, what moves ``det C`` is the EKF
        following a room whose field strength varies, not the convention (a new fit that
        learns the reference anew allows one more). Not with a given calibration (its scale
        stands) or a known field (WMM, settings), which fix the scale."""
        ref = self._ref
        est = self._estimate_cache
        if (ref is None or ref is self._ref_rescaled or ref.source is not FieldSource.LEARNED or not self._ref_final
                or self._cal_given
                or est is None or est.status < CalStatus.GOOD or self._mag.disturbed or not self._learning_enabled):
            return
        det = float(np.linalg.det(self._C))
        if not det > 0.0:
            return
        sc = det ** (1.0 / 3.0)
        if abs(sc - 1.0) <= _SCALE_TOLERANCE:
            return
        # C -> C / s is D -> s D: the soft-iron error states scale by s, their variances by s^2
        self._D = self._D * sc
        self._C = self._C / sc
        P = self._ekf.P
        P[IDX.soft_iron, :] *= sc
        P[:, IDX.soft_iron] *= sc
        old = ref.strength_uT
        self._set_reference(old / sc, self._dip_deg(), ref.declination_deg, FieldSource.LEARNED)
        self._ref_rescaled = self._ref
        self._memory.rescale(old, sc)
        self.stats["rescales"] += 1
        self.calibration_revision += 1
        self._estimate_cache = None

    def _accepted_now(self, source: str) -> None:
        """A calibration accepted from this sample's decision (``source``: how it came
        about, as the bank keeps it): not yet proven by coverage of its own."""
        self._active_source = source
        self._active_proven = False
        self._accepted_t = self._t
        self.stats["seeds"] += 1

    def _keep_as_is(self, decision: SeedDecision) -> None:
        """The first calibration of a sensor whose readings already lie on a sphere: the
        readings as they come (:meth:`ahrs.calibrator.MagCalibrator._keep_as_is`), learned on
        by the EKF from a loaded calibration's priors (they are a factory's calibration,
        or near one), with the strength of the readings as the reference field. The
        heading the readings gave is kept (it came from these same readings)."""
        self._set_calibration(decision.calibration, loaded=False, b_sigma_uT=self.settings.loaded_hard_iron_sigma_uT,
                              D_sigma=_LOADED_SOFT_IRON_SIGMA)
        self._status = CalStatus.GOOD
        self._accepted_now("as_is")
        if not self._ref_final and decision.field_uT is not None:
            dip = self._dip_deg() if self._ref else _DEFAULT_DIP_DEG
            self._set_reference(decision.field_uT, dip, None, FieldSource.LEARNED, final=True)

    # ------------------------------------------------------------------ outputs
    def calibration_estimate(self) -> CalibrationEstimate:
        P = self._ekf.P
        b_sig = np.sqrt(np.maximum(np.diag(P)[IDX.hard_iron], 0.0))
        Dvar = np.diag(P)[IDX.soft_iron]
        Dsig = np.zeros((3, 3))
        for k, (i, j) in enumerate(SYM6_INDEX):
            Dsig[i, j] = Dsig[j, i] = math.sqrt(max(Dvar[k], 0.0))
        # first order: dC = -C dD C; entry-wise sigma bound from |C| |dD| |C|
        Csig = np.abs(self._C) @ Dsig @ np.abs(self._C)
        resid_ewma = self._mag.resid_ewma
        resid = None if resid_ewma is None else 100.0 * math.sqrt(resid_ewma)
        status = self._status
        cov = self._cal.coverage()
        if status == CalStatus.UNCALIBRATED:
            why = f"no calibration yet ({self._cal.last_reason})"
        elif status == CalStatus.COARSE:
            why = f"coarse: a sphere fit only ({self._cal.last_reason})"
        else:
            explains, why = self._health.verdict(cov, self._active_proven)
            if not explains:
                status = CalStatus.COARSE
            elif resid is not None and not STATUS_POLICY.residual_good(resid):
                status, why = CalStatus.COARSE, f"residual {resid:.1f} % of the field"
            elif (resid is not None and STATUS_POLICY.excellent(resid, cov)
                  and float(np.max(b_sig)) < STATUS_POLICY.excellent_max_hard_iron_sigma_uT
                  and self._health.explains_closely()):
                status = CalStatus.EXCELLENT
        learning = self._cal.state
        seen = self._temp is not None
        k_sig = np.sqrt(np.maximum(np.diag(P)[IDX.hard_iron_tempco], 0.0)) if seen else None
        return CalibrationEstimate(
            C=self._C.copy(), b_uT=self._b.copy(), b_sigma_uT=b_sig, C_sigma=Csig, status=status,
            learning=learning, field_uT=self._ref.strength_uT if self._ref else None,
            dip_deg=self._dip_deg() if self._ref else None, coverage=cov, residual_pct=resid, status_reason=why,
            temp_C=self._temp, hard_iron_tempco_uT_per_C=self._kT.copy() if seen else None,
            hard_iron_tempco_sigma_uT_per_C=k_sig,
        )

    def _output(self, t_s: float, aiding: tuple[AidSourceRecord, AidSourceRecord, AidSourceRecord]) -> AhrsOutput:
        """The output of the sample advanced last; the flat accel/mag fields are read off
        the records. Float arithmetic, four small arrays: the quaternion, the sigmas, the
        gyro bias (a copy) and the calibration estimate's (refreshed by _done)."""
        ref = self._ref
        dec = ref.declination_deg if ref is not None else None
        q_mag = self._qt
        r = quat_to_rotmat_floats(q_mag)
        if dec is not None:
            half = math.radians(dec) * 0.5
            q_out = quat_normalize_floats(quat_mul_floats((math.cos(half), 0.0, 0.0, math.sin(half)), q_mag))
            yaw, pitch, roll = quat_to_euler_deg_floats(q_out)
        else:
            q_out = q_mag
            yaw, pitch, roll = rotmat_floats_to_euler_deg(r)  # quat_to_euler_deg_floats(q_mag), cheaper
        acc_rec, mag_rec, _ = aiding
        yaw_mag = yaw - dec if dec is not None else yaw  # ZYX yaw of Rz(dec) q is yaw(q) + dec
        # attitude sigma about world north, east, down: sqrt(diag(R P_att R^T))
        # (written out: a loop, max() and a list cost more than the arithmetic; "0 if v < 0
        # else v" is max(v, 0) to the NaN)
        (p00, p01, p02), (p10, p11, p12), (p20, p21, p22) = self._ekf.P[_ATT, _ATT].tolist()
        a, b, c, d, e, f, g, h, k = r
        v = (a * p00 + b * p10 + c * p20) * a + (a * p01 + b * p11 + c * p21) * b + (a * p02 + b * p12 + c * p22) * c
        sig_n = math.sqrt(0.0 if v < 0.0 else v) * _RAD2DEG
        v = (d * p00 + e * p10 + f * p20) * d + (d * p01 + e * p11 + f * p21) * e + (d * p02 + e * p12 + f * p22) * f
        sig_e = math.sqrt(0.0 if v < 0.0 else v) * _RAD2DEG
        v = (g * p00 + h * p10 + k * p20) * g + (g * p01 + h * p11 + k * p21) * h + (g * p02 + h * p12 + k * p22) * k
        sig_d = math.sqrt(0.0 if v < 0.0 else v) * _RAD2DEG
        mag_ctl = self._mag
        if self._status == CalStatus.UNCALIBRATED and not self._as_is:
            # no calibration, and the readings cannot be used as they are: the heading is
            # the gyro's from an unproven start, i.e. unknown (uniform over 360 deg)
            if _UNKNOWN_HEADING_SIGMA_DEG > sig_d:
                sig_d = _UNKNOWN_HEADING_SIGMA_DEG
        elif mag_ctl.resid_ewma is not None and ref is not None:
            # the published heading sigma also holds what the filter does not model: a field
            # whose strength varies by r (RMS, relative; an indoor field, a residual
            # calibration error) varies in direction by about as much, which turns the
            # heading by r / cos(dip)
            floor = math.sqrt(mag_ctl.resid_ewma) / max(math.cos(self._dip_rad), _MIN_COS_DIP) * _RAD2DEG
            sig_d = math.sqrt(sig_d * sig_d + floor * floor)
        return AhrsOutput(
            t_s, np.array(q_out), yaw, pitch, roll, heading_deg(yaw_mag),
            None if dec is None else heading_deg(yaw_mag + dec), dec, np.array((sig_n, sig_e, sig_d)),
            self._bga.copy(),
            self._estimate_cache, mag_ctl.disturbed, self._accel.disturbed, mag_rec.fused, acc_rec.fused,
            mag_rec.nis, acc_rec.nis, mag_rec.innovation, acc_rec.innovation, self._rest.at_rest, aiding,
        )

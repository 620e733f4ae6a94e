"""Sensor-model fits from recordings: the gyro bias, the accelerometer's bias, scale and
misalignment, and the magnetometer's temperature model, each with the cubic temperature
dependence of the VectorNav notes (``c = c0 + c1 dT + c2 dT^2 + c3 dT^3``, ``dT = T - 25
C``) where the recording spans temperatures.

* :func:`find_static_segments`: where the device held still (every sensor's spread over
  a sliding window below a threshold), trimmed at both ends.
* :func:`fit_gyro`: the mean rate of each static segment is the bias at that segment's
  temperature; a polynomial through them (degree by :func:`supported_degree`). Scale
  factors and misalignment stay the identity: a recording without a known rotation rate
  (a rate table) cannot observe them.
* :func:`fit_accel`: the mean specific force of each static segment is a pose; at rest
  ``|A diag(1/s) (a - bias)| = g`` (the gravity ellipsoid, D. Tedaldi, A. Pretto,
  E. Menegatti, "A robust and easy to implement method for IMU calibration without
  external equipments", ICRA 2014). Every coefficient a polynomial in ``dT``, all fitted
  at once over all poses (Levenberg-Marquardt). At least 6 distinct, well-spread
  orientations (every axis within 60 deg of up and of down at some pose), else refused;
  with 6-8 only bias and scale are fitted (misalignment identity), from 9 on misalignment
  too. **Convention** removing the rotation the data cannot see (``|R x| = |x|``): ``A``
  is lower triangular (``A01 = A02 = A12 = 0``), i.e. the corrected x axis is the
  accelerometer's x sensing axis and the corrected y axis lies in the plane of its x and
  y sensing axes; the rotation to the vehicle is the mounting's, not the sensor's.
* :func:`fit_mag_temperature`: the recording split into temperature bins, an ellipsoid
  fit (:func:`calib.fit.fit_ellipsoid`) per bin with enough samples and direction
  coverage, all bins sharing one normalisation (each bin's C maps its data to the unit
  sphere, then one factor for all: the raw field strength of the bin nearest 25 C, or a
  given field strength), then a polynomial per coefficient. Two passes: the second maps
  every sample to its bin's mean temperature with the first model before fitting, so
  that a hard iron moving inside a bin does not blur it. Refused under 10 C of range or
  with fewer than two covered bins.

Degree (:func:`supported_degree`): a cubic needs 4 occupied temperature bins and 20 C of
range, a parabola 3 bins and 10 C, a line 2 bins and 2 C; otherwise the next lower.

Pure numpy: arrays in, typed results out; no clock, no I/O. Every refusal is a
:class:`SensorFitError` (a ValueError) with the reason.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ahrs.quat import quat_exp_array, quat_mul_array, quat_to_rotmat_array
from calib.fit import FitError, fit_ellipsoid
from calib.linear import OFFDIAG_INDEX, LinearSensorModel
from calib.model import HardSoftIron
from calib.quality import STATUS_POLICY, Quality, quality_report, status_of
from calib.sensor_model import MagModel, SensorModel
from calib.temperature import REFERENCE_TEMPERATURE_C, TemperatureFitError, TemperatureModel, fit_temperature_model

__all__ = [
    "SensorFitError",
    "StaticSettings",
    "StaticSegment",
    "find_static_segments",
    "supported_degree",
    "GyroFit",
    "fit_gyro",
    "AccelFit",
    "fit_accel",
    "MagBin",
    "MagTemperatureFit",
    "fit_mag_temperature",
    "STANDARD_GRAVITY_M_S2",
]

STANDARD_GRAVITY_M_S2 = 9.80665
_DT_SCALE = 10.0  # dT / 10 inside the least squares, as calib.temperature
_ORIENTATION_SEPARATION_DEG = 20.0  # poses closer than this count as one orientation
_SPREAD_COMPONENT = 0.5  # every axis within 60 deg of up and of down at some pose
_MIN_ORIENTATIONS = 6
_MIN_ORIENTATIONS_MISALIGNMENT = 9
_MIN_MAG_SPAN_C = 10.0


class SensorFitError(ValueError):
    """The recording cannot support the requested fit; the message says why."""


# -- static segments -------------------------------------------------------------------


@dataclass(frozen=True)
class StaticSettings:
    """How still is still (units in the names).

    Attributes:
        window_s: sliding window over which each sensor's spread is measured.
        gyro_std_max_rad_s: largest per-axis standard deviation of the gyro in a window.
        accel_std_max_m_s2: same, accelerometer.
        mag_std_max_uT: same, magnetometer (used when every row has one).
        trim_s: cut from both ends of a still run (the window smears its edges).
        min_duration_s: shortest segment kept, after trimming.
    """

    window_s: float = 1.0
    gyro_std_max_rad_s: float = 0.01
    accel_std_max_m_s2: float = 0.08
    mag_std_max_uT: float = 1.0
    trim_s: float = 0.5
    min_duration_s: float = 1.0

    def __post_init__(self) -> None:
        for name in ("window_s", "gyro_std_max_rad_s", "accel_std_max_m_s2", "mag_std_max_uT", "min_duration_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v <= 0:
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        if isinstance(self.trim_s, bool) or not isinstance(self.trim_s, (int, float)) or not (
                np.isfinite(self.trim_s) and self.trim_s >= 0):
            raise ValueError(f"trim_s must be a non-negative number, got {self.trim_s!r}")


@dataclass(frozen=True)
class StaticSegment:
    """One stretch of stillness.

    Attributes:
        start_s, end_s: time of its first and last sample, s.
        n_samples: samples in it.
        gyro_rad_s: (3,) mean gyro reading.
        accel_m_s2: (3,) mean specific force.
        temp_C: mean temperature, or None when the rows carry none.
        gyro_std_rad_s: (3,) standard deviation of the gyro over the segment.
    """

    start_s: float
    end_s: float
    n_samples: int
    gyro_rad_s: np.ndarray
    accel_m_s2: np.ndarray
    temp_C: float | None
    gyro_std_rad_s: np.ndarray


def _rolling_std(x: np.ndarray, w: int) -> np.ndarray:
    """Standard deviation (n, k) of x (n, k) over centred windows of w samples (shorter at the ends)."""
    n = x.shape[0]
    c1 = np.concatenate([np.zeros((1, x.shape[1])), np.cumsum(x, axis=0)])
    c2 = np.concatenate([np.zeros((1, x.shape[1])), np.cumsum(x * x, axis=0)])
    lo = np.clip(np.arange(n) - w // 2, 0, n)
    hi = np.clip(np.arange(n) + (w - w // 2), 0, n)
    m = (hi - lo)[:, None]
    mean = (c1[hi] - c1[lo]) / m
    var = (c2[hi] - c2[lo]) / m - mean * mean
    return np.sqrt(np.clip(var, 0.0, None))


def _as_array(name: str, v, n: int | None, cols: int | None) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    if cols is None:
        if a.ndim != 1 or (n is not None and a.shape[0] != n):
            raise SensorFitError(f"{name} must have shape ({n},), got {a.shape}")
    elif a.ndim != 2 or a.shape[1] != cols or (n is not None and a.shape[0] != n):
        raise SensorFitError(f"{name} must have shape ({n}, {cols}), got {a.shape}")
    return a


def find_static_segments(t_s, gyro_rad_s, accel_m_s2, temp_C=None, mag_uT=None,
                         settings: StaticSettings = StaticSettings()) -> list[StaticSegment]:
    """Stretches where the device held still, in time order.

    Rows with a non-finite gyro or accelerometer reading end a segment. The magnetometer
    joins the test only when every row has a finite reading. Window, trim and minimum
    duration are counted in samples of the median sample interval.
    """
    t = _as_array("t_s", t_s, None, None)
    n = t.shape[0]
    g = _as_array("gyro_rad_s", gyro_rad_s, n, 3)
    a = _as_array("accel_m_s2", accel_m_s2, n, 3)
    T = None if temp_C is None else _as_array("temp_C", temp_C, n, None)
    if n < 2:
        return []
    dt = np.diff(t)
    dt = dt[np.isfinite(dt) & (dt > 0)]
    if dt.size == 0:
        raise SensorFitError("time stamps do not increase")
    step = float(np.median(dt))
    w = max(3, int(round(settings.window_s / step)))
    ok = np.all(np.isfinite(g), axis=1) & np.all(np.isfinite(a), axis=1) & np.isfinite(t)
    g0, a0 = np.where(ok[:, None], g, 0.0), np.where(ok[:, None], a, 0.0)
    still = ok & np.all(_rolling_std(g0, w) <= settings.gyro_std_max_rad_s, axis=1)
    still &= np.all(_rolling_std(a0, w) <= settings.accel_std_max_m_s2, axis=1)
    if mag_uT is not None:
        m = _as_array("mag_uT", mag_uT, n, 3)
        if np.all(np.isfinite(m)):
            still &= np.all(_rolling_std(m, w) <= settings.mag_std_max_uT, axis=1)
    # a window touching a bad row is not still either
    bad = np.convolve((~ok).astype(float), np.ones(w), mode="same") > 0
    still &= ~bad
    edges = np.flatnonzero(np.diff(np.concatenate([[0], still.astype(np.int8), [0]])))
    trim = int(round(settings.trim_s / step))
    min_n = max(2, int(round(settings.min_duration_s / step)) + 1)
    out = []
    for i0, i1 in zip(edges[0::2], edges[1::2]):  # [i0, i1), trimmed by sample counts (time may jump)
        j0, j1 = int(i0) + trim, int(i1) - trim
        if j1 - j0 < min_n:
            continue
        sl = slice(j0, j1)
        temp = None
        if T is not None:
            tt = T[sl][np.isfinite(T[sl])]
            temp = float(tt.mean()) if tt.size else None
        out.append(StaticSegment(float(t[j0]), float(t[j1 - 1]), j1 - j0, g[sl].mean(axis=0), a[sl].mean(axis=0),
                                 temp, g[sl].std(axis=0)))
    return out


# -- degree ----------------------------------------------------------------------------


def supported_degree(n_bins: int, span_C: float) -> int:
    """Polynomial degree that ``n_bins`` occupied temperature bins over ``span_C`` support:
    3 from 4 bins and 20 C, 2 from 3 bins and 10 C, 1 from 2 bins and 2 C, else 0."""
    by_bins = max(0, min(3, int(n_bins) - 1))
    by_span = 3 if span_C >= 20.0 else 2 if span_C >= 10.0 else 1 if span_C >= 2.0 else 0
    return min(by_bins, by_span)


def _bins(temps: np.ndarray, width_C: float) -> np.ndarray:
    """Bin index of each temperature, bins of ``width_C`` from the lowest."""
    if not (np.isfinite(width_C) and width_C > 0):
        raise SensorFitError(f"bin width must be a positive number of C, got {width_C!r}")
    return np.floor((temps - temps.min()) / width_C).astype(int)


def _polyfit_coeffs(temps: np.ndarray, values: np.ndarray, degree: int) -> np.ndarray:
    """(P, 4) cubic coefficients of a least-squares polynomial of ``degree`` in T - 25."""
    try:
        return fit_temperature_model(temps, values, degree).coeffs
    except TemperatureFitError as e:
        raise SensorFitError(str(e)) from None


def _temps_of(segments: list[StaticSegment]) -> np.ndarray | None:
    if all(s.temp_C is not None for s in segments):
        return np.array([s.temp_C for s in segments])
    return None


# -- gyro ------------------------------------------------------------------------------


@dataclass(frozen=True)
class GyroFit:
    """The gyro's bias model from static segments.

    Attributes:
        model: the :class:`SensorModel`: misalignment and scale the identity (not
            observable without a known rate), the bias a polynomial in ``dT``.
        segments: the static segments used.
        degree: of the bias polynomial (0: no temperature dependence fitted).
        n_bins: occupied temperature bins.
        range_C: temperatures of the segments (low, high), or None without temperature.
        residual_rad_s_rms: RMS over segments and axes of segment mean minus model.
        residual_rad_s_max: largest of them.
    """

    model: SensorModel
    segments: tuple[StaticSegment, ...]
    degree: int
    n_bins: int
    range_C: tuple[float, float] | None
    residual_rad_s_rms: float
    residual_rad_s_max: float
    response_pairs: int | None = None  # pose pairs the scale/misalignment came from (None: not fitted)
    response_residual_deg: float | None = None  # RMS misfit of the gravity directions after that fit

    def rows(self) -> list[tuple[str, str]]:
        deg = 180.0 / np.pi
        rng = "-" if self.range_C is None else f"{self.range_C[0]:.2f} to {self.range_C[1]:.2f} degC"
        b25 = self.model.at(REFERENCE_TEMPERATURE_C).bias * deg
        return [
            ("static segments", f"{len(self.segments)} ({sum(s.end_s - s.start_s for s in self.segments):.1f} s)"),
            ("temperatures", rng + f", {self.n_bins} bins"),
            ("bias degree", f"{self.degree}" + (" (no temperature dependence)" if self.degree == 0 else "")),
            ("bias at 25 C", "[" + ", ".join(f"{v:.5f}" for v in b25) + "] deg/s"),
            ("residual RMS", f"{self.residual_rad_s_rms * deg:.5f} deg/s (max {self.residual_rad_s_max * deg:.5f})"),
            ("scale, misalign.", "identity (needs the accelerometer's model and at least "
             f"{GYRO_RESPONSE_MIN_PAIRS} pairs of still poses with a turn of {_PAIR_MIN_TURN_DEG:g} deg or more "
             "between them)" if self.response_pairs is None else
             f"from {self.response_pairs} pairs of still poses (gravity directions matched through the "
             f"integrated gyro, residual {self.response_residual_deg:.3f} deg); scale "
             "[" + ", ".join(f"{v:.5f}" for v in self.model.at(REFERENCE_TEMPERATURE_C).scale) + "]"),
        ]


#: The response fit needs this many pairs of consecutive poses with a rotation between them.
GYRO_RESPONSE_MIN_PAIRS = 8
_PAIR_MAX_GAP_S = 120.0  # a longer motion between two poses integrates too much noise
_PAIR_MIN_TURN_DEG = 20.0  # gravity must turn this much between the two poses


def _integrate_pairs(T: np.ndarray, w: list[np.ndarray], dt: list[np.ndarray]) -> np.ndarray:
    """The rotation matrices (P, 3, 3) of each pair's motion, the rates ``w`` corrected by
    pair p's matrix ``T[p]`` (``q <- q exp(T w dt)``, body increments as in the filter), all
    pairs at once, one step of time at a time (padding steps are the identity; a prefix scan
    over time, :func:`ahrs.quat.quat_prefix_mul`, was 5x slower here: it keeps every prefix)."""
    P = len(w)
    L = max(x.shape[0] for x in w)
    W = np.zeros((P, L, 3))
    D = np.zeros((P, L))
    for k, (wk, dk) in enumerate(zip(w, dt)):
        W[k, : wk.shape[0]] = wk
        D[k, : dk.shape[0]] = dk
    V = np.einsum("pij,plj->pli", T, W) * D[:, :, None]  # rotation vectors per step, each pair its own T
    E = quat_exp_array(V)  # (P, L, 4)
    q = E[:, 0]
    for i in range(1, L):
        q = quat_mul_array(q, E[:, i])
    return quat_to_rotmat_array(q / np.linalg.norm(q, axis=1, keepdims=True))


def fit_gyro_response(t_s, gyro_rad_s, segments: list[StaticSegment], bias_model: SensorModel,
                      temp_C=None, accel_model: SensorModel | None = None,
                      degree: int = 0) -> tuple[TemperatureModel, float, int] | None:
    """The gyro's response matrix ``A diag(1/s)``, a polynomial of ``degree`` in ``dT``, from
    the motion between static poses.

    Between two consecutive still poses the body turns; the gravity directions measured
    at the two poses (accelerometer, through ``accel_model`` when given) must agree with
    the rotation the corrected gyro integrates to: ``u_next = R^T u``. With enough pairs
    turning about different axes this fixes all 9 entries (D. Tedaldi, A. Pretto, E.
    Menegatti, ICRA 2014, the gyroscope part), each pair at its mean temperature;
    Gauss-Newton from the identity. The frame is the accelerometer's. Returns (the 9
    entries' temperature model, row-major; RMS of the direction misfit in deg; pairs), or
    None when fewer than :data:`GYRO_RESPONSE_MIN_PAIRS` pairs are usable.
    """
    t = np.asarray(t_s, dtype=float)
    g = np.asarray(gyro_rad_s, dtype=float)
    T = None if temp_C is None else np.asarray(temp_C, dtype=float)
    bias = bias_model.temperature_model.evaluate(np.where(np.isfinite(T), T, 25.0))[:, 9:12] if T is not None \
        else np.tile(bias_model.at(None).bias, (t.size, 1))
    dirs = []
    for sgm in segments:
        a = sgm.accel_m_s2
        if accel_model is not None:
            a = accel_model.apply(a, sgm.temp_C)[0]
        dirs.append(a / np.linalg.norm(a))
    w_list, dt_list, u0, u1, temps = [], [], [], [], []
    for k in range(len(segments) - 1):
        s0, s1 = segments[k], segments[k + 1]
        if s1.start_s - s0.end_s > _PAIR_MAX_GAP_S:
            continue
        if math.degrees(math.acos(max(-1.0, min(1.0, float(dirs[k] @ dirs[k + 1]))))) < _PAIR_MIN_TURN_DEG:
            continue
        i0 = int(np.searchsorted(t, s0.end_s))
        i1 = int(np.searchsorted(t, s1.start_s))
        if i1 - i0 < 2:
            continue
        sl = slice(i0 + 1, i1 + 1)
        w = g[sl] - bias[sl]
        d = np.diff(t[i0:i1 + 1])
        if not (np.all(np.isfinite(w)) and np.all(np.isfinite(d)) and np.all(d > 0)):
            continue
        w_list.append(w)
        dt_list.append(d)
        u0.append(dirs[k])
        u1.append(dirs[k + 1])
        tp = T[sl][np.isfinite(T[sl])] if T is not None else np.zeros(0)
        temps.append(float(tp.mean()) if tp.size else REFERENCE_TEMPERATURE_C)
    if len(w_list) < GYRO_RESPONSE_MIN_PAIRS:
        return None
    U0, U1 = np.array(u0), np.array(u1)
    P = len(w_list)
    x = (np.array(temps) - REFERENCE_TEMPERATURE_C) / _TEMP_SCALE_C
    V = np.stack([x**k for k in range(degree + 1)], axis=1)  # (P, degree + 1)

    def matrices(theta: np.ndarray) -> np.ndarray:  # theta (degree + 1, 9) -> (P, 3, 3)
        return np.eye(3) + (V @ theta).reshape(P, 3, 3)

    def residual_of(Tm: np.ndarray) -> np.ndarray:
        R = _integrate_pairs(Tm, w_list, dt_list)
        return np.einsum("pji,pj->pi", R, U0) - U1  # R^T u - u_next, (P, 3)

    theta = np.zeros((degree + 1, 9))
    h = 1e-6
    for _ in range(8):
        Tm = matrices(theta)
        r = residual_of(Tm)
        # each pair's residual depends on its own matrix only: one perturbed integration per
        # entry gives every pair's derivative; the polynomial's columns scale it by x^k
        J9 = np.empty((P, 3, 9))
        for j in range(9):
            E = np.zeros(9)
            E[j] = h
            J9[:, :, j] = (residual_of(Tm + E.reshape(3, 3)) - r) / h
        J = (J9[:, :, None, :] * V[:, None, :, None]).reshape(P * 3, (degree + 1) * 9)
        step, *_ = np.linalg.lstsq(J, -r.reshape(-1), rcond=None)
        theta = theta + step.reshape(degree + 1, 9)
        if float(np.max(np.abs(step))) < 1e-9:
            break
    r = residual_of(matrices(theta))
    rms_deg = math.degrees(float(np.sqrt(np.mean(np.sum(r * r, axis=1)))))
    coeffs = np.zeros((9, 4))
    coeffs[:, 0] = np.eye(3).reshape(-1)
    coeffs[:, : degree + 1] += (theta / (_TEMP_SCALE_C ** np.arange(degree + 1))[:, None]).T
    lo_hi = (float(min(temps)), float(max(temps))) if T is not None else None
    return TemperatureModel(coeffs, REFERENCE_TEMPERATURE_C, lo_hi), rms_deg, P


_TEMP_SCALE_C = 10.0  # dT divided by this inside the response fit, for conditioning


def _linear_coeffs(matrix_tm: TemperatureModel, bias_c: np.ndarray) -> np.ndarray:
    """A :class:`SensorModel`'s (12, 4) coefficients from a cubic of the 9 entries of
    ``A diag(1/s)`` (row-major) and the bias cubic (3, 4): ``A`` and ``s`` factored at
    every temperature of a grid over the range (unit diagonal), then fitted again as
    polynomials of the same degree."""
    lo, hi = matrix_tm.range_C if matrix_tm.range_C is not None else (REFERENCE_TEMPERATURE_C,) * 2
    grid = np.linspace(lo, hi, 21) if hi > lo else np.array([REFERENCE_TEMPERATURE_C])
    params = []
    for Tg in grid:
        lin = LinearSensorModel.from_hard_soft_iron(HardSoftIron(matrix_tm.evaluate(float(Tg)).reshape(3, 3),
                                                                 np.zeros(3)))
        params.append(lin.params()[0:9])
    degree = int(np.max(np.nonzero(np.any(matrix_tm.coeffs != 0.0, axis=0))[0])) if grid.size > 1 else 0
    out = np.zeros((12, 4))
    out[9:12] = bias_c
    if grid.size == 1 or degree == 0:
        out[0:9, 0] = params[0]
        return out
    fitted = fit_temperature_model(grid, np.array(params), degree=degree)
    out[0:9] = fitted.coeffs
    return out


def fit_gyro(t_s, gyro_rad_s, accel_m_s2, temp_C=None, mag_uT=None, static: StaticSettings = StaticSettings(),
             bin_width_C: float = 2.5, accel_model: SensorModel | None = None, response: bool = True) -> GyroFit:
    """Gyro bias (and its temperature polynomial) from the static segments of a recording;
    given the accelerometer's model, with ``response`` and enough poses with motion between
    them, also its scale and misalignment (:func:`fit_gyro_response`, in the frame of the
    corrected accelerometer), polynomials of the bias's degree in temperature.

    Raises :class:`SensorFitError` when no static segment is found.
    """
    segs = find_static_segments(t_s, gyro_rad_s, accel_m_s2, temp_C, mag_uT, static)
    if not segs:
        raise SensorFitError(f"no static segment of at least {static.min_duration_s:g} s (after trimming "
                             f"{static.trim_s:g} s at each end) found: hold the device still for a few seconds")
    bias = np.stack([s.gyro_rad_s for s in segs])
    temps = _temps_of(segs)
    if temps is None:
        degree, n_bins, rng = 0, 0, None
        c = np.zeros((3, 4))
        w = np.array([s.n_samples for s in segs], float)
        c[:, 0] = (bias * w[:, None]).sum(axis=0) / w.sum()
        fitted = np.tile(c[:, 0], (len(segs), 1))
    else:
        n_bins = int(np.unique(_bins(temps, bin_width_C)).size)
        rng = (float(temps.min()), float(temps.max()))
        degree = supported_degree(n_bins, rng[1] - rng[0])
        c = _polyfit_coeffs(temps, bias, degree)
        fitted = TemperatureModel(c).evaluate(temps)
    coeffs = np.zeros((12, 4))
    coeffs[6:9, 0] = 1.0
    coeffs[9:12] = c
    try:
        model = SensorModel(TemperatureModel(coeffs, REFERENCE_TEMPERATURE_C, rng))
    except ValueError as e:
        raise SensorFitError(f"gyro fit: {e}") from None
    resp = None
    # through the raw accelerometer the gravity directions carry its scale errors (0.5 %
    # of them moved the fitted gyro scale by 1 %): the response only with its model
    if response and accel_model is not None:
        resp = fit_gyro_response(t_s, gyro_rad_s, segs, model, temp_C, accel_model, degree)
        if resp is not None:
            try:
                model = SensorModel(TemperatureModel(_linear_coeffs(resp[0], c), REFERENCE_TEMPERATURE_C, rng))
            except ValueError:
                resp = None  # a degenerate matrix: keep the identity
    res = bias - fitted
    return GyroFit(model, tuple(segs), degree, n_bins, rng, float(np.sqrt(np.mean(res**2))), float(np.abs(res).max()),
                   None if resp is None else resp[2], None if resp is None else resp[1])


# -- accelerometer ---------------------------------------------------------------------


def _orientations(directions: np.ndarray) -> np.ndarray:
    """Representative unit directions of the distinct orientations (greedy clustering)."""
    cos_sep = np.cos(np.radians(_ORIENTATION_SEPARATION_DEG))
    reps: list[np.ndarray] = []
    for d in directions:
        if all(float(d @ r) < cos_sep for r in reps):
            reps.append(d)
    return np.array(reps) if reps else np.zeros((0, 3))


def _missing_spread(reps: np.ndarray) -> list[str]:
    """Axis directions (e.g. '-y') no pose comes within 60 deg of."""
    out = []
    for k, ax in enumerate("xyz"):
        if reps.size == 0 or reps[:, k].max() < _SPREAD_COMPONENT:
            out.append(f"+{ax}")
        if reps.size == 0 or reps[:, k].min() > -_SPREAD_COMPONENT:
            out.append(f"-{ax}")
    return out


#: Free parameters of the accelerometer fit, indices into LinearSensorModel.params():
#: the lower off-diagonals A10, A20, A21, the scale factors, the biases.
_LOWER = tuple(k for k, (i, j) in enumerate(OFFDIAG_INDEX) if i > j)
_FREE_FULL = _LOWER + (6, 7, 8, 9, 10, 11)
_FREE_DIAG = (6, 7, 8, 9, 10, 11)


def _accel_residual(theta: np.ndarray, free: tuple[int, ...], degree: int, a: np.ndarray, x: np.ndarray,
                    g: float) -> np.ndarray:
    P = _params_at(theta, free, degree, x)  # (K, 12)
    A = np.tile(np.eye(3), (a.shape[0], 1, 1))
    for k, (i, j) in enumerate(OFFDIAG_INDEX):
        A[:, i, j] = P[:, k]
    v = (a - P[:, 9:12]) / P[:, 6:9]
    return np.linalg.norm(np.einsum("nij,nj->ni", A, v), axis=1) - g


def _params_at(theta: np.ndarray, free: tuple[int, ...], degree: int, x: np.ndarray) -> np.ndarray:
    """(K, 12) parameters at scaled temperatures x = dT / 10 from theta (len(free) x (degree+1))."""
    th = theta.reshape(len(free), degree + 1)
    V = np.stack([x**k for k in range(degree + 1)], axis=1)  # (K, d+1)
    P = np.zeros((x.shape[0], 12))
    P[:, 6:9] = 1.0
    P[:, list(free)] = V @ th.T
    return P


def _levenberg_marquardt(fun, theta0: np.ndarray, iters: int = 50) -> np.ndarray:
    """Minimise |fun(theta)|^2 (forward-difference Jacobian, Marquardt damping)."""
    theta, lam = theta0.copy(), 1e-3
    r = fun(theta)
    cost = float(r @ r)
    for _ in range(iters):
        J = np.empty((r.size, theta.size))
        for k in range(theta.size):
            h = 1e-7 * max(1.0, abs(theta[k]))
            tk = theta.copy()
            tk[k] += h
            J[:, k] = (fun(tk) - r) / h
        JTJ, JTr = J.T @ J, J.T @ r
        improved = False
        for _ in range(10):
            try:
                step = np.linalg.solve(JTJ + lam * np.diag(np.diag(JTJ) + 1e-12), -JTr)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            cand = theta + step
            rc = fun(cand)
            c = float(rc @ rc)
            if c < cost:
                theta, r, lam, improved = cand, rc, max(lam / 10.0, 1e-12), True
                done = cost - c <= 1e-15 * max(cost, 1e-30) or np.max(np.abs(step)) < 1e-12
                cost = c
                break
            lam *= 10.0
        if not improved or done:
            break
    return theta


@dataclass(frozen=True)
class AccelFit:
    """The accelerometer's model from static poses.

    Attributes:
        model: :class:`SensorModel` (``A`` lower triangular, see the module docstring).
        poses: the static segments used as poses.
        n_orientations: distinct orientations among them (20 deg apart).
        misalignment_fitted: False with fewer than 9 orientations (``A`` the identity).
        degree: of every coefficient's polynomial (0: no temperature dependence).
        n_bins: temperature bins with at least 6 orientations.
        range_C: temperatures of the poses, or None without temperature.
        gravity_m_s2: the magnitude fitted to.
        residual_m_s2_rms, residual_m_s2_max: of ``|corrected| - g`` over the poses.
    """

    model: SensorModel
    poses: tuple[StaticSegment, ...]
    n_orientations: int
    misalignment_fitted: bool
    degree: int
    n_bins: int
    range_C: tuple[float, float] | None
    gravity_m_s2: float
    residual_m_s2_rms: float
    residual_m_s2_max: float

    def rows(self) -> list[tuple[str, str]]:
        lin = self.model.at(REFERENCE_TEMPERATURE_C)
        rng = "-" if self.range_C is None else f"{self.range_C[0]:.2f} to {self.range_C[1]:.2f} degC"
        off = [f"A{i}{j} {lin.misalignment[i, j]:+.5f}" for i, j in OFFDIAG_INDEX if i > j]
        return [
            ("poses", f"{len(self.poses)} static, {self.n_orientations} distinct orientations"),
            ("temperatures", rng + f", {self.n_bins} bins with >= {_MIN_ORIENTATIONS} orientations"),
            ("degree", f"{self.degree}" + (" (no temperature dependence)" if self.degree == 0 else "")),
            ("bias at 25 C", "[" + ", ".join(f"{v:.5f}" for v in lin.bias) + "] m/s^2"),
            ("scale at 25 C", "[" + ", ".join(f"{v:.6f}" for v in lin.scale) + "]"),
            ("misalignment", ", ".join(off) + " (lower triangular)" if self.misalignment_fitted
             else f"identity (needs {_MIN_ORIENTATIONS_MISALIGNMENT} orientations)"),
            ("residual RMS", f"{self.residual_m_s2_rms:.5f} m/s^2 (max {self.residual_m_s2_max:.5f}) of g = "
                             f"{self.gravity_m_s2:g}"),
        ]


def fit_accel(t_s, gyro_rad_s, accel_m_s2, temp_C=None, mag_uT=None, gravity_m_s2: float = STANDARD_GRAVITY_M_S2,
              static: StaticSettings = StaticSettings(), bin_width_C: float = 5.0) -> AccelFit:
    """Accelerometer bias, scale and misalignment (and their temperature polynomials) from
    the static poses of a recording (see the module docstring for the convention).

    Raises :class:`SensorFitError` with fewer than 6 distinct well-spread orientations.
    """
    if isinstance(gravity_m_s2, bool) or not (np.isfinite(gravity_m_s2) and 1.0 < gravity_m_s2 < 100.0):
        raise SensorFitError(f"gravity must be a number of m/s^2 within 1-100, got {gravity_m_s2!r}")
    segs = find_static_segments(t_s, gyro_rad_s, accel_m_s2, temp_C, mag_uT, static)
    a = np.stack([s.accel_m_s2 for s in segs]) if segs else np.zeros((0, 3))
    dirs = a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)
    reps = _orientations(dirs)
    missing = _missing_spread(reps)
    if len(reps) < _MIN_ORIENTATIONS or missing:
        why = [f"{len(reps)} distinct static orientations found ({len(segs)} static segments), "
               f"{_MIN_ORIENTATIONS} well-spread ones needed"]
        if missing:
            why.append("no pose with the specific force within 60 deg of " + ", ".join(missing))
        raise SensorFitError("; ".join(why) + ": hold the device still in more orientations (each face up and down)")
    full = len(reps) >= _MIN_ORIENTATIONS_MISALIGNMENT
    free = _FREE_FULL if full else _FREE_DIAG
    temps = _temps_of(segs)
    if temps is None:
        degree, n_bins, rng, x = 0, 0, None, np.zeros(len(segs))
    else:
        b = _bins(temps, bin_width_C)
        n_bins = sum(1 for k in np.unique(b) if len(_orientations(dirs[b == k])) >= _MIN_ORIENTATIONS)
        rng = (float(temps.min()), float(temps.max()))
        degree = supported_degree(n_bins, rng[1] - rng[0])
        x = (temps - REFERENCE_TEMPERATURE_C) / _DT_SCALE
    theta0 = np.zeros((len(free), degree + 1))
    theta0[[free.index(k) for k in (6, 7, 8)], 0] = 1.0
    g = float(gravity_m_s2)
    fun = lambda th: _accel_residual(th, free, degree, a, x, g)  # noqa: E731
    theta = _levenberg_marquardt(fun, theta0.reshape(-1))
    res = fun(theta)
    coeffs = np.zeros((12, 4))
    coeffs[6:9, 0] = 1.0
    th = theta.reshape(len(free), degree + 1)
    for row, k in enumerate(free):
        coeffs[k, : degree + 1] = th[row] / _DT_SCALE ** np.arange(degree + 1)
    try:
        model = SensorModel(TemperatureModel(coeffs, REFERENCE_TEMPERATURE_C, rng))
    except ValueError as e:
        raise SensorFitError(f"accelerometer fit: {e}") from None
    lin = model.at(REFERENCE_TEMPERATURE_C)
    if np.any(np.abs(lin.scale - 1.0) > 0.5):
        raise SensorFitError(f"accelerometer fit: scale factors {np.round(lin.scale, 4).tolist()} far from 1: "
                             f"is the gravity {g:g} m/s^2 in the recording's units?")
    return AccelFit(model, tuple(segs), len(reps), full, degree, n_bins, rng, g, float(np.sqrt(np.mean(res**2))),
                    float(np.abs(res).max()))


# -- magnetometer ----------------------------------------------------------------------


@dataclass(frozen=True)
class MagBin:
    """One temperature bin of :func:`fit_mag_temperature`.

    Attributes:
        low_C, high_C: the bin's edges.
        temp_C: mean temperature of its samples (None when empty).
        n_samples: samples in it.
        used: whether its fit entered the temperature model.
        reason: why not (empty when used).
        quality: the final model's quality on its samples (None when empty); coverage is
            the share of direction bins its samples visit.
    """

    low_C: float
    high_C: float
    temp_C: float | None
    n_samples: int
    used: bool
    reason: str
    quality: Quality | None


@dataclass(frozen=True)
class MagTemperatureFit:
    """The magnetometer's temperature model.

    Attributes:
        model: :class:`MagModel` of ``M = C(T) (H - b(T))``.
        bins: every temperature bin, used or not.
        degree: of every coefficient's polynomial.
        field_uT: the field strength all bins are normalised to.
        quality: the full model's quality on all samples (coverage over all of them).
    """

    model: MagModel
    bins: tuple[MagBin, ...]
    degree: int
    field_uT: float
    quality: Quality

    @property
    def reference(self) -> HardSoftIron:
        return self.model.reference

    def rows(self) -> list[tuple[str, str]]:
        tm = self.model.temperature_model
        used = [b for b in self.bins if b.used]
        mid = 0.5 * (tm.range_C[0] + tm.range_C[1])
        d = mid - tm.reference_C
        slope = tm.coeffs[9:12, 1] + 2.0 * tm.coeffs[9:12, 2] * d + 3.0 * tm.coeffs[9:12, 3] * d * d
        return [
            ("temperatures", f"{tm.range_C[0]:.2f} to {tm.range_C[1]:.2f} degC, {len(used)} of {len(self.bins)} bins used"),
            ("degree", f"{self.degree}"),
            ("field", f"{self.field_uT:.3f} uT (one normalisation for all bins)"),
            ("hard iron slope", "[" + ", ".join(f"{v:+.4f}" for v in slope) + f"] uT/C at {mid:.1f} C"),
            ("residual RMS", f"{self.quality.residual_pct:.3f} % of field"),
            ("coverage", f"{100 * self.quality.coverage:.0f} % of direction bins"),
            ("status", f"{self.quality.status}"),
        ]


def _apply_at(tm: TemperatureModel, H: np.ndarray, T: np.ndarray) -> np.ndarray:
    """``C(T_i) (H_i - b(T_i))`` per row."""
    P = tm.evaluate(T)
    return np.einsum("nij,nj->ni", P[:, :9].reshape(-1, 3, 3), H - P[:, 9:12])


def _to_temperature(tm: TemperatureModel, H: np.ndarray, T: np.ndarray, Tc: float) -> np.ndarray:
    """The readings H (taken at T) as the sensor would give them at Tc under ``tm``."""
    M = _apply_at(tm, H, T)
    ref = HardSoftIron.from_params(tm.evaluate(Tc))
    return ref.b_uT + np.linalg.solve(ref.C, M.T).T


def _bin_fits(H: np.ndarray, T: np.ndarray, idx: np.ndarray, n_bins: int, min_samples: int, min_coverage: float):
    """Per bin: (mean T, unit-normalised calibration) or the reason it was left out."""
    out = []
    for k in range(n_bins):
        sel = idx == k
        n = int(sel.sum())
        if n < min_samples:
            out.append((None, f"{n} samples (needs {min_samples})"))
            continue
        try:
            res = fit_ellipsoid(H[sel], normalize="unit")
        except FitError as e:
            out.append((None, f"ellipsoid fit failed: {e}"))
            continue
        cov = quality_report(res.calibration, H[sel]).coverage
        if cov < min_coverage:
            out.append((None, f"coverage {100 * cov:.0f} % of direction bins (needs {100 * min_coverage:.0f} %)"))
            continue
        out.append(((float(T[sel].mean()), res.calibration), ""))
    return out


def fit_mag_temperature(raw_uT, temp_C, bin_width_C: float = 5.0, normalize: str | float = "field",
                        min_bin_samples: int = 200, min_coverage: float = STATUS_POLICY.good_min_coverage) -> MagTemperatureFit:
    """Magnetometer hard and soft iron as polynomials in temperature (see the module docstring).

    ``normalize``: ``"field"`` (the raw field strength of the bin nearest 25 C is kept),
    ``"unit"`` or a field strength in uT. Rows without a finite reading or temperature
    are left out. Raises :class:`SensorFitError` for a range under 10 C or fewer than two
    bins with ``min_bin_samples`` samples and ``min_coverage`` direction coverage.
    """
    H_all = np.asarray(raw_uT, dtype=float)
    T_all = np.asarray(temp_C, dtype=float).reshape(-1)
    if H_all.ndim != 2 or H_all.shape[1] != 3 or T_all.shape[0] != H_all.shape[0]:
        raise SensorFitError(f"need (N, 3) readings and N temperatures, got {H_all.shape} and {T_all.shape}")
    keep = np.all(np.isfinite(H_all), axis=1) & np.isfinite(T_all)
    H, T = H_all[keep], T_all[keep]
    if H.shape[0] == 0:
        raise SensorFitError("no rows with both a magnetometer reading and a temperature")
    span = float(T.max() - T.min())
    if span < _MIN_MAG_SPAN_C:
        raise SensorFitError(f"temperature range {T.min():.2f} to {T.max():.2f} degC is {span:.2f} C, under the "
                             f"{_MIN_MAG_SPAN_C:g} C a temperature model needs")
    if isinstance(normalize, str):
        if normalize not in ("field", "unit"):
            raise SensorFitError(f"normalize must be 'field', 'unit' or a field strength, got {normalize!r}")
    elif not (np.isfinite(float(normalize)) and float(normalize) > 0):
        raise SensorFitError(f"normalisation field strength must be positive, got {normalize!r}")
    idx = _bins(T, bin_width_C)
    idx = np.minimum(idx, int(np.floor(span / bin_width_C - 1e-9)) if span > 0 else 0)  # the top edge in the last bin
    n_bins = int(idx.max()) + 1
    H_fit = H
    tm = None
    for _pass in range(2):
        fits = _bin_fits(H_fit, T, idx, n_bins, min_bin_samples, min_coverage)
        good = [(k, f[0]) for k, f in enumerate(fits) if f[0] is not None]
        reasons = "; ".join(f"{T.min() + k * bin_width_C:.1f}-{T.min() + (k + 1) * bin_width_C:.1f} C: {f[1]}"
                            for k, f in enumerate(fits) if f[0] is None)
        if len(good) < 2:
            raise SensorFitError(f"{len(good)} of {n_bins} temperature bins of {bin_width_C:g} C have enough samples "
                                 f"and coverage (2 needed; {reasons}): rotate through all directions at every temperature")
        t_bins = np.array([g[1][0] for g in good])
        used_span = float(T[np.isin(idx, [g[0] for g in good])].max() - T[np.isin(idx, [g[0] for g in good])].min())
        if used_span < _MIN_MAG_SPAN_C:
            raise SensorFitError(f"the bins with enough samples and coverage span {used_span:.2f} C, under "
                                 f"{_MIN_MAG_SPAN_C:g} C ({reasons})")
        if normalize == "unit":
            F = 1.0
        elif normalize == "field":
            ref_cal = good[int(np.argmin(np.abs(t_bins - REFERENCE_TEMPERATURE_C)))][1][1]
            F = float(abs(np.linalg.det(ref_cal.C))) ** (-1.0 / 3.0)
        else:
            F = float(normalize)
        cals = [HardSoftIron(g[1][1].C * F, g[1][1].b_uT) for g in good]
        degree = supported_degree(len(good), used_span)
        coeffs = _polyfit_coeffs(t_bins, np.stack([c.params() for c in cals]), degree)
        tm = TemperatureModel(coeffs, REFERENCE_TEMPERATURE_C, (float(T.min()), float(T.max())))
        if _pass == 0:  # map every sample to its bin's mean temperature, then fit again
            H_fit = H.copy()
            for k in range(n_bins):
                sel = idx == k
                if sel.any():
                    H_fit[sel] = _to_temperature(tm, H[sel], T[sel], float(T[sel].mean()))
    try:
        model = MagModel(tm)
    except ValueError as e:
        raise SensorFitError(f"magnetometer temperature fit: {e}") from None
    M = _apply_at(tm, H, T)
    field = F if normalize != "unit" else 1.0
    used_bins = {g[0] for g in good}
    bins = []
    for k in range(n_bins):
        sel = idx == k
        n = int(sel.sum())
        lo, hi = float(T.min() + k * bin_width_C), float(T.min() + (k + 1) * bin_width_C)
        q = _quality(M[sel], tm, T[sel], field) if n else None
        bins.append(MagBin(lo, hi, float(T[sel].mean()) if n else None, n, k in used_bins,
                           "" if k in used_bins else fits[k][1], q))
    return MagTemperatureFit(model, tuple(bins), degree, float(field), _quality(M, tm, T, field))


def _quality(M: np.ndarray, tm: TemperatureModel, T: np.ndarray, field: float) -> Quality:
    """Quality of the full model on compensated readings M (taken at temperatures T)."""
    r = np.linalg.norm(M, axis=1)
    residual_pct = 100.0 * float(np.sqrt(np.mean((r - field) ** 2))) / field
    # coverage of the compensated directions (identity calibration on M)
    coverage = quality_report(HardSoftIron.identity(), M).coverage if np.any(r > 0) else 0.0
    conds = [float(np.linalg.cond(HardSoftIron.from_params(p).C)) for p in tm.evaluate(np.array([T.min(), T.max()]))]
    cond = max(conds + [float(np.linalg.cond(HardSoftIron.from_params(tm.evaluate(REFERENCE_TEMPERATURE_C)).C))])
    return Quality(residual_pct, coverage, cond, status_of(residual_pct, coverage, cond, len(M)), int(len(M)), field)


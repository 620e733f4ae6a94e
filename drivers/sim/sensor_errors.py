"""The simulator's sensor errors: how true motion and field become readings.

* Gyro: ``omega_true + b_g(T) + noise`` with ``b_g(T) = b_g0 + k_T (T - 25) + walk``; the
  walk is a rate random walk of density ``q`` (rad/s^2/sqrt(Hz)), step std
  ``q * sqrt(dt)`` (IEEE Std 952-1997, Annex C).
* Magnetometer (VectorNav hard/soft-iron model ``M = C (H - b)`` inverted, see
  :mod:`calib.model`): ``H = C^-1 (R^T m_world + d_body) + b(T) + noise`` with
  ``b(T) = b0 + k_b (T - 25) (+ a sensor-fixed magnet)`` (the fields are in
  :mod:`drivers.sim.disturbances`).  The ``strong_iron`` scenario replaces ``b0`` and
  ``C``.  With ``mag_rate_hz`` below ``rate_hz`` only every ``round(rate_hz /
  mag_rate_hz)``-th sample has a reading (NaN rows otherwise).
* Temperature: ``T = temp_start_C + ramp t`` (``temp_ramp``: 0.05 C/s unless set,
  ``temp_sweep``: 0.02 C/s unless set).
* White noise per sample: ``density * sqrt(rate_hz)`` (for the magnetometer, the rate
  of its own samples ``rate_hz / decimation``).  Zero densities switch noise off
  (:meth:`SimSettings.without_noise`).

Realism terms (each off by default; :meth:`SimSettings.with_realism` switches all on):

* Scale factor and misalignment (gyro and accelerometer alike): the reading is
  ``K x + ...`` with ``K = diag(1 + e) A^-1``, ``e`` the scale errors and ``A`` the
  unit-diagonal misalignment matrix, so that the VectorNav / Tedaldi model of
  :class:`calib.linear.LinearSensorModel`, ``corrected = A diag(1/s) (reading - bias)``
  with ``s = 1 + e``, undoes it exactly (truth: ``SimChunk.gyro_response_true``).
* Bias instability: a first-order Gauss-Markov term added to ``b_g``,
  ``b_k = phi b_(k-1) + sigma sqrt(1 - phi^2) w_k``, ``phi = exp(-dt / tau)``, started in
  its stationary distribution (std ``sigma``).  Its Allan variance is
  ``(2 sigma^2 tau / T) (1 - tau / (2 T) (3 - 4 exp(-T/tau) + exp(-2T/tau)))``
  (correlated noise, IEEE Std 952-1997 Annex C; El-Sheimy, Hou, Niu, IEEE Trans.
  Instrum. Meas. 57(1), 2008), whose square root peaks at ``0.618 sigma`` at
  ``T = 1.89 tau``: the "bias instability" floor.
* Magnetometer delay ``d``: ``H(t) = C^-1 R(t - d)^T (m_world(p(t - d)) + dist(t - d)) +
  b(t) + noise``; ``R(t - d)`` is the slerp of the true attitude between the two samples
  around ``t - d`` (before t = 0: the initial attitude; error below 1e-5 rad at 200 Hz).
  The hard iron, the noise and the ``SimChunk`` truth are those at t.  Works with any
  ``mag_rate_hz``.
* Accelerometer bias: ``K f + bias_a + noise`` (``accel_bias_m_s2``, 0 by default).
* Temperature dependence of every coefficient (``gyro_tempco``, ``accel_tempco``,
  ``mag_tempco``; off by default): each parameter ``p`` of a sensor's model (gyro and
  accelerometer: :class:`calib.linear.LinearSensorModel`'s 12, misalignment
  off-diagonals, scale factors ``s = 1 + e``, bias; magnetometer: the 12 of ``M = C (H -
  b)``) is ``p(T) = p0 + c1 dT + c2 dT^2 + c3 dT^3``, ``dT = T - 25 C``, with T clamped to
  :data:`TEMPCO_RANGE_C` for a sensor whose table is set (its linear tempco, for the gyro
  bias and the hard iron, adds to ``c1``). The readings are ``K(T) omega + b_g(T)``,
  ``K(T) f + b_a(T)`` with ``K(T) = diag(s(T)) A(T)^-1``, and ``C(T)^-1 field + b(T)``;
  the exact truth is :class:`TrueModels` (``SimChunk.true_models``), evaluated at any
  temperature.
* Quantisation: ``reading = lsb * round(reading / lsb)`` (after clipping, for the gyro at
  ``+-gyro_range_rad_s`` per axis).

Random numbers are drawn per block of :data:`NOISE_BLOCK` samples from a generator
seeded by ``(seed, block)`` (:class:`Noise`), so they do not depend on how generation is
chunked.  The realism terms draw theirs from a second per-block generator, so the first
one's draws (and everything with the options off) are unchanged bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from calib.linear import OFFDIAG_INDEX
from calib.model import HardSoftIron
from calib.sensor_model import MagModel, SensorModel
from calib.temperature import REFERENCE_TEMPERATURE_C, TemperatureModel
from ahrs.quat import (
    euler_deg_to_quat,
    quat_conj_array,
    quat_exp_array,
    quat_log_array,
    quat_mul_array,
    quat_normalize_array,
    quat_to_rotmat,
)

if TYPE_CHECKING:
    from drivers.sim.settings import SimSettings

__all__ = ["NOISE_BLOCK", "Noise", "SensorErrors", "response", "TEMPCO_RANGE_C", "TempcoTables", "TrueModels",
           "iron_base"]

#: Temperatures (deg C) over which the simulator's cubic temperature coefficients act;
#: outside it they hold their end values (the industrial range of MEMS IMUs).
TEMPCO_RANGE_C = (-40.0, 85.0)
_MAG_SYMMETRIC_PAIRS = ((1, 3), (2, 6), (5, 7))  # C01 = C10, C02 = C20, C12 = C21 in params order

_STRONG_HARD_IRON_UT = (250.0, -120.0, 80.0)
_STRONG_SOFT_AXES = (1.2, 1.0, 0.8)  # eigenvalues of C (axis ratio 1.5)
_STRONG_SOFT_FRAME_DEG = (30.0, 20.0, -15.0)  # eigenvector frame of C as yaw, pitch, roll
_TEMP_RAMP_DEFAULT_C_PER_S = {"temp_ramp": 0.05, "temp_sweep": 0.02}  # the scenarios' ramp unless set
_GM_MAX_DECAY = 50.0  # AR(1) evaluated in runs over which the decay is at most e^50
NOISE_BLOCK = 1024
_N_STREAMS = 15  # gyro 0-2, accel 3-5, mag 6-8, bias walk 9-11, vibration 12-14
_N_STREAMS_REALISM = 9  # second generator: gyro bias instability 0-2, vibration accel 3-5, gyro 6-8


def response(scale_error, misalignment) -> np.ndarray:
    """``diag(1 + e) A^-1``: the inverse of :class:`calib.linear.LinearSensorModel`'s
    correction ``A diag(1/s)`` with unit-diagonal ``A`` (off-diagonals in OFFDIAG_INDEX order)."""
    A = np.eye(3)
    for (r, c), a in zip(OFFDIAG_INDEX, misalignment):
        A[r, c] = a
    return (1.0 + np.asarray(scale_error, dtype=float))[:, None] * np.linalg.inv(A)


def iron_base(settings: "SimSettings") -> tuple[np.ndarray, np.ndarray]:
    """The soft iron C and hard iron b at 25 C (the ``strong_iron`` scenario's own, else the settings')."""
    if settings.scenario == "strong_iron":
        Q = quat_to_rotmat(euler_deg_to_quat(*_STRONG_SOFT_FRAME_DEG))
        C = Q @ np.diag(_STRONG_SOFT_AXES) @ Q.T
        return 0.5 * (C + C.T), np.array(_STRONG_HARD_IRON_UT)
    return np.array(settings.soft_iron_C, dtype=float), np.array(settings.hard_iron_uT, dtype=float)


@dataclass(frozen=True)
class TrueModels:
    """The simulator's true sensor models as functions of temperature (the calibration
    that undoes each sensor's deterministic errors exactly): the gyro's and the
    accelerometer's :class:`calib.sensor_model.SensorModel` (``A diag(1/s) (reading -
    bias)``; the gyro bias without its random walk and Gauss-Markov terms) and the
    magnetometer's :class:`calib.sensor_model.MagModel` (without sensor-fixed magnets).
    A sensor with a temperature table has ``range_C`` = :data:`TEMPCO_RANGE_C` (the
    simulator holds the end values outside it too), one without has no range (its
    linear tempco, if any, is not clamped)."""

    gyro: SensorModel
    accel: SensorModel
    mag: MagModel


class TempcoTables:
    """The cubic temperature tables of a :class:`SimSettings`, as (12, 4) coefficient arrays
    ``[p0, c1, c2, c3]`` per parameter (the linear tempcos folded into ``c1``)."""

    def __init__(self, s: "SimSettings") -> None:
        C0, b0 = iron_base(s)
        self.tables = {"gyro": s.gyro_tempco, "accel": s.accel_tempco, "mag": s.mag_tempco}
        self.coeffs = {
            "gyro": self._coeffs(self._linear_base(s.gyro_misalignment_rad, s.gyro_scale_error, s.gyro_bias_rad_s),
                                 s.gyro_tempco, s.gyro_bias_tempco_rad_s_per_C),
            "accel": self._coeffs(self._linear_base(s.accel_misalignment_rad, s.accel_scale_error, s.accel_bias_m_s2),
                                  s.accel_tempco, None),
            "mag": self._coeffs(HardSoftIron(C0, b0).params(), s.mag_tempco, s.hard_iron_tempco_uT_per_C),
        }

    @staticmethod
    def _linear_base(mis, scale_error, bias) -> np.ndarray:
        return np.concatenate([np.asarray(mis, float), 1.0 + np.asarray(scale_error, float), np.asarray(bias, float)])

    @staticmethod
    def _coeffs(base: np.ndarray, table, bias_tempco) -> np.ndarray:
        c = np.zeros((12, 4))
        c[:, 0] = base
        if table is not None:
            c[:, 1:] = np.asarray(table, float)
        if bias_tempco is not None:
            c[9:12, 1] += np.asarray(bias_tempco, float)
        return c

    def has(self, sensor: str) -> bool:
        return self.tables[sensor] is not None

    def model(self, sensor: str) -> TemperatureModel:
        return TemperatureModel(self.coeffs[sensor], REFERENCE_TEMPERATURE_C, TEMPCO_RANGE_C if self.has(sensor) else None)

    def evaluate(self, sensor: str, temp_C: np.ndarray) -> np.ndarray:
        """(n, 12) parameters at temperatures (n,) (clamped to :data:`TEMPCO_RANGE_C`)."""
        return self.model(sensor).evaluate(np.asarray(temp_C, float))

    def true_models(self) -> TrueModels:
        return TrueModels(SensorModel(self.model("gyro")), SensorModel(self.model("accel")), MagModel(self.model("mag")))

    def check(self, s: "SimSettings") -> None:
        """ValueError unless every table gives a valid model over :data:`TEMPCO_RANGE_C`."""
        temps = np.linspace(TEMPCO_RANGE_C[0], TEMPCO_RANGE_C[1], 126)
        for sensor in ("gyro", "accel"):
            if not self.has(sensor):
                continue
            P = self.evaluate(sensor, temps)
            if np.any(np.abs(P[:, 0:6]) > 0.1):
                raise ValueError(f"{sensor}_tempco takes a misalignment beyond +-0.1 rad within {TEMPCO_RANGE_C} C")
            if np.any(P[:, 6:9] < 0.5) or np.any(P[:, 6:9] > 1.5):
                raise ValueError(f"{sensor}_tempco takes a scale factor outside 0.5-1.5 within {TEMPCO_RANGE_C} C")
        if self.has("mag"):
            t = np.asarray(s.mag_tempco, float)
            for i, j in _MAG_SYMMETRIC_PAIRS:
                if not np.array_equal(t[i], t[j]):
                    raise ValueError(f"mag_tempco must keep C symmetric: rows {i} and {j} (C{i // 3}{i % 3}, "
                                     f"C{j // 3}{j % 3}) differ")
            P = self.evaluate("mag", temps)
            eig = np.linalg.eigvalsh(P[:, :9].reshape(-1, 3, 3))
            if not np.all(eig[:, 0] > 1e-3 * np.maximum(1.0, eig[:, -1])):
                raise ValueError(f"mag_tempco makes C lose positive definiteness within {TEMPCO_RANGE_C} C")


def _response_rows(P: np.ndarray) -> np.ndarray:
    """(n, 3, 3) ``K = diag(s) A^-1`` from (n, 12) linear-model parameters."""
    n = P.shape[0]
    A = np.tile(np.eye(3), (n, 1, 1))
    for k, (r, c) in enumerate(OFFDIAG_INDEX):
        A[:, r, c] = P[:, k]
    return P[:, 6:9, None] * np.linalg.inv(A)


def quantise(x: np.ndarray, lsb: float) -> np.ndarray:
    """``x`` rounded to multiples of ``lsb`` (0: unchanged; NaN stays NaN)."""
    return x if lsb == 0.0 else lsb * np.round(x / lsb)


def _ar1(y_prev: np.ndarray, phi: float, u: np.ndarray) -> np.ndarray:
    """``y_k = phi y_(k-1) + u_k`` over the rows of u (N, 3) from ``y_prev`` (3,), vectorised as
    ``y_j = phi^(j+1) (y_prev + sum_(i<=j) phi^-(i+1) u_i)`` in runs short enough that
    ``phi^-run`` stays below e^50."""
    run = max(1, int(_GM_MAX_DECAY / max(-math.log(phi), 1e-300)))
    out = np.empty_like(u)
    y = y_prev
    for a in range(0, u.shape[0], run):
        part = u[a : a + run]
        pk = phi ** np.arange(1, part.shape[0] + 1)[:, None]
        out[a : a + part.shape[0]] = pk * (y + np.cumsum(part / pk, axis=0))
        y = out[a + part.shape[0] - 1]
    return out


class Noise:
    """Standard normal draws per sample, independent of chunking: the main streams (gyro
    0-2, accel 3-5, mag 6-8, bias walk 9-11, drive vibration 12-14) and the realism streams
    (gyro bias instability 0-2, vibration accel 3-5, gyro 6-8) from a second generator."""

    def __init__(self, seed: int):
        self._seed = seed
        self._cache: dict[int, tuple[int, np.ndarray]] = {}

    def draws(self, i0: int, n: int, realism: bool = False) -> np.ndarray:
        """Standard normal draws (n, streams) for samples i0..i0+n-1."""
        streams, tag = (_N_STREAMS_REALISM, 0xB10D) if realism else (_N_STREAMS, 0xB10C)
        out = np.empty((n, streams))
        b0, b1 = i0 // NOISE_BLOCK, (i0 + n - 1) // NOISE_BLOCK
        for b in range(b0, b1 + 1):
            cached = self._cache.get(tag)
            if cached is not None and cached[0] == b:
                z = cached[1]
            else:
                z = np.random.default_rng([self._seed, tag, b]).standard_normal((NOISE_BLOCK, streams))
                self._cache[tag] = (b, z)
            lo, hi = max(i0, b * NOISE_BLOCK), min(i0 + n, (b + 1) * NOISE_BLOCK)
            out[lo - i0 : hi - i0] = z[lo - b * NOISE_BLOCK : hi - b * NOISE_BLOCK]
        return out


class SensorErrors:
    """The errors of the gyro, accelerometer and magnetometer of one simulation (stateful:
    the bias walk, the Gauss-Markov bias and the attitude history of the magnetometer
    delay continue from block to block)."""

    def __init__(self, settings: "SimSettings"):
        s, r = settings, float(settings.rate_hz)
        self._s = s
        self._rate = r
        #: magnetometer decimation (1: a reading in every sample)
        self.dec = s.mag_decimation
        #: soft iron C of ``M = C (H - b)`` (at 25 C)
        self.C, self._b0 = iron_base(s)
        #: the temperature tables and the exact truth they give
        self.tempco = TempcoTables(s)
        self.true_models = self.tempco.true_models()
        self._accel_bias = np.array(s.accel_bias_m_s2) if any(s.accel_bias_m_s2) else None
        self._Cinv = np.linalg.inv(self.C)
        self._ramp_C_per_s = float(s.temp_ramp_C_per_s)
        if s.scenario in _TEMP_RAMP_DEFAULT_C_PER_S and self._ramp_C_per_s == 0.0:
            self._ramp_C_per_s = _TEMP_RAMP_DEFAULT_C_PER_S[s.scenario]
        sr = math.sqrt(r)
        self._sig_gyro = s.gyro_noise_rad_s_sqrt_hz * sr
        self._sig_acc = s.accel_noise_m_s2_sqrt_hz * sr
        self._sig_mag = s.mag_noise_uT_sqrt_hz * math.sqrt(r / self.dec)
        self._sig_walk = s.gyro_bias_walk_rad_s2_sqrt_hz / sr
        self._walk = np.zeros(3)
        # realism
        #: scale-factor and misalignment responses K
        self.K_gyro = s.gyro_response
        self.K_acc = s.accel_response
        self._scaled_gyro = any(s.gyro_scale_error) or any(s.gyro_misalignment_rad)
        self._scaled_acc = any(s.accel_scale_error) or any(s.accel_misalignment_rad)
        # first-order Gauss-Markov bias: b_k = phi b_(k-1) + sigma sqrt(1 - phi^2) w_k
        self._gm_sigma = float(s.gyro_bias_instability_rad_s)
        self._gm_phi = math.exp(-1.0 / (r * s.gyro_bias_corr_time_s))
        self._gm = np.zeros(3)
        self._delay = float(s.mag_delay_s) * r  # in samples
        self._q_hist = np.zeros((0, 4))  # the last sample attitudes before the block (mag delay)

    @property
    def uses_realism_noise(self) -> bool:
        """The Gauss-Markov bias draws from the realism streams."""
        return self._gm_sigma > 0.0

    @property
    def mag_delayed(self) -> bool:
        return self._delay > 0.0

    def temperature(self, t: np.ndarray) -> np.ndarray:
        """Temperature (n,), deg C, at times t."""
        return self._s.temp_start_C + self._ramp_C_per_s * t

    def gyro_bias(self, i0: int, dT: np.ndarray, z: np.ndarray, zr: np.ndarray | None) -> np.ndarray:
        """True gyro bias (n, 3) of samples i0.. at temperatures 25 C + dT (n, 1): the
        temperature model, the random walk (draws z) and the Gauss-Markov term (draws zr)."""
        s = self._s
        walk = self._walk + np.cumsum(self._sig_walk * z[:, 9:12], axis=0)
        self._walk = walk[-1].copy()
        if self.tempco.has("gyro"):
            bias = self.tempco.evaluate("gyro", 25.0 + dT[:, 0])[:, 9:12] + walk
        else:
            bias = np.array(s.gyro_bias_rad_s) + np.array(s.gyro_bias_tempco_rad_s_per_C) * dT + walk
        if self._gm_sigma > 0.0:
            u = self._gm_sigma * math.sqrt(1.0 - self._gm_phi**2) * zr[:, 0:3]
            if i0 == 0:
                u[0] = self._gm_sigma * zr[0, 0:3]  # start in the stationary distribution
            gm = _ar1(self._gm, self._gm_phi, u)
            self._gm = gm[-1].copy()
            bias = bias + gm
        return bias

    def gyro(self, omega: np.ndarray, bias: np.ndarray, z: np.ndarray, dT: np.ndarray) -> np.ndarray:
        """Gyro reading before vibration, taps, clipping and quantisation: ``K(T) omega + bias + noise``."""
        if self.tempco.has("gyro"):
            K = _response_rows(self.tempco.evaluate("gyro", 25.0 + dT[:, 0]))
            return np.einsum("nij,nj->ni", K, omega) + bias + self._sig_gyro * z[:, 0:3]
        return (omega @ self.K_gyro.T if self._scaled_gyro else omega) + bias + self._sig_gyro * z[:, 0:3]

    def accel(self, f_true: np.ndarray, z: np.ndarray, dT: np.ndarray) -> np.ndarray:
        """Accelerometer reading before quantisation: ``K(T) f + bias(T) + noise``."""
        if self.tempco.has("accel"):
            P = self.tempco.evaluate("accel", 25.0 + dT[:, 0])
            return np.einsum("nij,nj->ni", _response_rows(P), f_true) + P[:, 9:12] + self._sig_acc * z[:, 3:6]
        a = (f_true @ self.K_acc.T if self._scaled_acc else f_true) + self._sig_acc * z[:, 3:6]
        return a if self._accel_bias is None else a + self._accel_bias

    def hard_iron(self, dT: np.ndarray) -> np.ndarray:
        """Hard iron b (n, 3) at temperatures 25 C + dT (n, 1), without sensor-fixed magnets."""
        if self.tempco.has("mag"):
            return self.tempco.evaluate("mag", 25.0 + dT[:, 0])[:, 9:12]
        return self._b0 + np.array(self._s.hard_iron_tempco_uT_per_C) * dT

    def soft_iron(self, dT: np.ndarray) -> np.ndarray | None:
        """Soft iron C (n, 3, 3) at temperatures 25 C + dT (n, 1); None when it does not
        depend on temperature (:attr:`C` then)."""
        if not self.tempco.has("mag"):
            return None
        return self.tempco.evaluate("mag", 25.0 + dT[:, 0])[:, :9].reshape(-1, 3, 3)

    def mag(self, field_body: np.ndarray, hard: np.ndarray, z: np.ndarray, idx: np.ndarray,
            dT: np.ndarray | None = None) -> np.ndarray:
        """Magnetometer reading before quantisation, ``C(T)^-1 field + b + noise``, NaN rows
        where the magnetometer does not sample."""
        C = None if dT is None else self.soft_iron(dT)
        if C is None:
            mag = field_body @ self._Cinv.T + hard + self._sig_mag * z[:, 6:9]
        else:
            mag = np.linalg.solve(C, field_body[:, :, None])[:, :, 0] + hard + self._sig_mag * z[:, 6:9]
        if self.dec > 1:
            mag[idx % self.dec != 0] = np.nan
        return mag

    def delayed_attitude(self, idx: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Attitude at t - mag_delay_s for samples idx (attitudes q), by slerp between the
        bracketing samples (before t = 0: the initial attitude)."""
        d = self._delay
        Q = np.concatenate([self._q_hist, q])
        base = int(idx[0]) - self._q_hist.shape[0]
        u = np.maximum(idx - d, 0.0)
        j = np.floor(u).astype(np.int64)
        frac = u - j
        qa, qb = Q[j - base], Q[np.minimum(j + 1, idx) - base]
        rel = quat_log_array(quat_mul_array(quat_conj_array(qa), qb))
        self._q_hist = Q[-(math.ceil(d) + 1) :].copy()
        return quat_normalize_array(quat_mul_array(qa, quat_exp_array(frac[:, None] * rel)))

    def digitise(self, gyro: np.ndarray, accel: np.ndarray, mag: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The gyro clipped to its range, then all three quantised."""
        s = self._s
        if s.gyro_range_rad_s is not None:
            gyro = np.clip(gyro, -s.gyro_range_rad_s, s.gyro_range_rad_s)
        return quantise(gyro, s.gyro_lsb_rad_s), quantise(accel, s.accel_lsb_m_s2), quantise(mag, s.mag_lsb_uT)

"""IMU simulator with known ground truth (gyro, accel, magnetometer, temperature).

Pure numpy: no clock, no I/O.  The trajectory is a deterministic function of the seed
and the sample index, so ``generate(a)`` followed by ``generate(b)`` gives the same
samples as ``generate(a + b)`` (to floating-point rounding of the attitude integration)
and a :class:`Simulator` can stream forever (the ``sim://`` device).

Model
-----
* Attitude: body (FRD) to true-north NED, Hamilton ``[w, x, y, z]`` (see
  :mod:`ahrs.quat`).  The body angular rate ``omega(t)`` of every scenario is a smooth
  function of time (sums of sinusoids with seeded random phases, faded in and out with
  a C2 smootherstep envelope); the attitude is its exact integral by the exponential
  map at a fine step ``h <= 1 ms`` with the rate taken at the midpoint of each step:
  ``q(t + h) = q(t) * exp(omega(t + h/2) h)`` (Sola 2017, arXiv:1711.02508, sec. 4.6).
  The products are evaluated as a vectorised prefix product (Hillis-Steele scan).
* Specific force (accelerometer truth): ``f_body = R^T (a_world - g_world)`` with
  ``g_world = [0, 0, +g]`` (gravity points down in NED); at rest ``f = R^T [0, 0, -g]``.
* Gyro: ``omega_true + b_g(T) + noise`` where ``omega_true`` of sample i is the mean rate
  over the interval ending at it, ``log(q_{i-1}^-1 q_i) * rate_hz`` (what an IMU with
  internal filtering and decimation delivers; sample 0 has no interval and reads
  ``omega(0)``), ``b_g(T) = b_g0 + k_T (T - 25) + walk``; the
  walk is a rate random walk of density ``q`` (rad/s^2/sqrt(Hz)), step std
  ``q * sqrt(dt)`` (IEEE Std 952-1997, Annex C).
* Magnetometer (VectorNav hard/soft-iron model ``M = C (H - b)`` inverted, see
  :mod:`calib.model`): ``H = C^-1 (R^T m_world + d_body) + b(T) + noise`` with
  ``b(T) = b0 + k_b (T - 25) (+ a sensor-fixed magnet)``, ``d_body = R^T d_world`` an
  external world-fixed disturbance (a point dipole, Jackson, Classical
  Electrodynamics, eq. 5.56: ``B = k (3 (m.r) r - m) / |r|^3``).
* Earth field: ``m_world = F [cos I cos D, cos I sin D, sin I]`` (NED; I = dip,
  positive down; D = declination, positive east).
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
* Quantisation: ``reading = lsb * round(reading / lsb)`` (after clipping, for the gyro at
  ``+-gyro_range_rad_s`` per axis).
* Position ``p(t)`` (truth ``SimChunk.position_m``, metres NED), used only by the
  magnetic field (its accelerations, below 0.05 m/s^2, are not in the specific force):
  the room wander ``p_i = sum_j a_j sin(2 pi k_ij m / 600 s + phi_ij)``, ``a = (0.3,
  0.2) m``, seeded ``k`` in 10..30 (periods 20-60 s, about 1 m extent, repeats every
  600 s), or the ``carried_past_magnet`` path ``p = (2 sin(2 pi (m - 20) / 80), 0.55 -
  0.2 cos(2 pi (m - 20) / 160), 0.1 sin(2 pi m / 200 + phi))`` m.  ``m`` is the motion
  clock: time spent outside "rest" segments (the position holds still at rest).
* Room field: ``m_world(p) = F (1 + v s_0(p)) exp([delta(p)]x) m_hat`` with ``delta(p)
  = theta (s_1(p) u_1 + s_2(p) u_2) / max|(s_1, s_2)|`` (``u_1, u_2`` perpendicular to
  ``m_hat``, so the direction is off by ``|delta|``), where each ``s_i`` is a sum of
  three plane waves ``sin(k . p + phi)`` of wavelength 4 m, centred and scaled over the
  path (sampled every 0.25 s over 2400 s) so that the strength spans ``F (1 +- v)``
  (``v = room_field_variation``) and the direction up to ``theta =
  room_field_direction_deg`` along it.  Not a Maxwell field (a low-order smooth model
  of a room's distortion); truth ``SimChunk.ambient_field_world_uT``.
* ``carried_past_magnet``: a world-fixed point dipole (Jackson eq. 5.56) at the origin,
  its moment scaled to 30 uT at the closest point of the path; truth
  ``SimChunk.disturbance_world_uT``, flagged above 2 uT.
* Vibration ``V`` (rms per axis) at ``f``: ``f_body += V sin(2 pi f t + phi_i) +
  (V / sqrt 2) w`` (half the power in the line, half white, point-sampled; part of the
  true specific force) and ``gyro += k_v (V sin(2 pi f t + phi_i) + (V / sqrt 2) w')``
  (a measurement error, not integrated into the attitude: its angle is ``~k_v V / (2 pi
  f)``, microradians).
* Taps: one per ``tap_interval_s`` slot at a seeded time within +-25 % of the slot's
  middle: ``f_body += P u sin(pi tau / 10 ms)`` for ``0 <= tau <= 10 ms`` (``u`` a seeded
  body-frame unit vector, ``P = tap_peak_m_s2``) and the gyro reads the same pulse times
  ``tap_gyro_kick_rad_s`` along another seeded direction (a shock transient of the
  sensor, not a rotation); truth ``SimChunk.tap_true``.
* Gyro readings in order: ``clip(K omega + b_g + b_GM + noise + vibration + kick)``, then
  quantised; accelerometer: ``K f + noise``, quantised; magnetometer: as above,
  quantised.  The realism terms draw their random numbers from a second per-block
  generator, so the first one's draws (and everything with the options off) are
  unchanged bit for bit.

Random numbers are drawn per block of :data:`_NOISE_BLOCK` samples from a generator
seeded by ``(seed, block)``, so they do not depend on how generation is chunked.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace

import numpy as np

from ahrs.quat import euler_deg_to_quat, quat_conj, quat_mul, quat_normalize, quat_to_euler_deg, quat_to_rotmat, quat_to_rotvec
from calib.linear import OFFDIAG_INDEX
from calib.model import HardSoftIron

__all__ = ["SimSettings", "SimChunk", "Simulator", "simulate", "PHASES", "SCENARIOS"]

#: Phase codes of :attr:`SimChunk.phase`.
PHASES: dict[int, str] = {
    0: "rest",  # still, at a fixed orientation
    1: "tumble",  # rotation about all axes, small translations (tumble, fast_tumble)
    2: "drive",  # vehicle-like: mostly yaw, pitch/roll within +-5 deg, linear accelerations
    3: "yaw_only",  # level platform yawing only
    4: "transition",  # smooth re-orientation between phases (to level, or to the rest pose)
    5: "magnet_pass",  # tumble near an external world-fixed magnet (magnet, mixed: +-5 s around closest approach;
    #                    carried_past_magnet: while its field at the sensor exceeds 2 uT)
}

#: Accepted scenario names and what they do.
SCENARIOS: dict[str, str] = {
    "tumble": "rotation covering the whole sphere (all axes, ~0.5-2 rad/s), small translations",
    "drive": "vehicle: mostly yaw (turns both ways), pitch/roll within +-5 deg, forward/centripetal accelerations, vibration",
    "yaw_only": "level platform only yawing (2-D ellipse case), no tilt at all",
    "rest": "still at yaw 40, pitch -5, roll 10 deg",
    "magnet": "tumble; a world-fixed dipole magnet passes every 40 s (first at 20 s), ~40 uT peak, >2 uT for ~5 s",
    "attached_magnet": "tumble; at t = 60 s a sensor-fixed extra hard iron of (25, -15, 10) uT appears and stays",
    "strong_iron": "tumble with hard iron (250, -120, 80) uT and soft iron of axis ratio 1.5 (overrides the settings' b and C)",
    "temp_ramp": "tumble with temperature rising 0.05 C/s from temp_start_C (unless temp_ramp_C_per_s is set)",
    "mixed": "repeating 130 s program: 60 s tumble, 30 s drive, 20 s rest, 20 s tumble with a passing magnet",
    "fast_tumble": "tumble at high rates: about 5-10 rad/s typical, peaks near 1000 deg/s (17 rad/s)",
    "clip_magnet": "tumble; a sensor-fixed extra hard iron of (25, -15, 10) uT appears at t = 60 s and is removed at t = 120 s",
    "carried_past_magnet": "tumble while carried back and forth past a world-fixed dipole (closest every 40 s from 20 s, a few to ~30 uT)",
}

_PHASE_CODE = {"rest": 0, "tumble": 1, "fast_tumble": 1, "drive": 2, "yaw": 3, "level": 4, "to_rest": 4}

_REST_POSE_DEG = (40.0, -5.0, 10.0)  # yaw, pitch, roll of the "rest" scenario
_ATTACHED_MAGNET_UT = (25.0, -15.0, 10.0)
_ATTACHED_MAGNET_AT_S = 60.0
_STRONG_HARD_IRON_UT = (250.0, -120.0, 80.0)
_STRONG_SOFT_AXES = (1.2, 1.0, 0.8)  # eigenvalues of C (axis ratio 1.5)
_STRONG_SOFT_FRAME_DEG = (30.0, 20.0, -15.0)  # eigenvector frame of C as yaw, pitch, roll
_TEMP_RAMP_DEFAULT_C_PER_S = 0.05
_MAGNET_PEAK_UT = 40.0
_MAGNET_FULL_S = 3.0  # the dipole is fully present within +-3 s of closest approach
_MAGNET_HALF_WINDOW_S = 5.0  # ... and tapered to zero at +-5 s
_DISTURBED_THRESHOLD_UT = 2.0
_CLIP_MAGNET_S = (60.0, 120.0)  # the clip_magnet scenario's sensor-fixed magnet: on, off
_FAST_TUMBLE_RATE_SCALE = 7.0  # fast_tumble: rate amplitudes of tumble times this ...
_FAST_TUMBLE_FREQ_SCALE = 1.5  # ... at frequencies times this
# carried_past_magnet: the sensor is carried along x (2 m either side, x = 0 every 40 s
# from 20 s) past a world-fixed dipole at the origin, passing it at y = 0.35, 0.55, 0.75,
# 0.55 m in turn (z wanders +-0.1 m; the path repeats every 800 s)
_CARRIED_X_M, _CARRIED_X_PERIOD_S, _CARRIED_FIRST_S = 2.0, 80.0, 20.0
_CARRIED_Y_M, _CARRIED_Y_SWING_M, _CARRIED_Y_PERIOD_S = 0.55, 0.2, 160.0
_CARRIED_Z_SWING_M, _CARRIED_Z_PERIOD_S = 0.1, 200.0
_CARRIED_PEAK_UT = 30.0  # the dipole's moment is scaled to this peak along the path
_CARRIED_PATH_S, _CARRIED_PATH_STEP_S = 800.0, 0.02  # one repeat of the path, sampled for that
# room field: the sensor's position wanders (sum of sinusoids of periods 600 s / k, so the
# path repeats every 600 s, about 1 m extent) and the field is a smooth function of it
_WANDER_PERIOD_S = 600.0
_WANDER_AMP_M = (0.3, 0.2)  # per axis: two sinusoids
_WANDER_HARMONICS = (10, 30)  # k drawn from this range: periods 20-60 s
_ROOM_WAVELENGTH_M = 4.0  # spatial wavelength of the room field's variation
_ROOM_NORM_SPAN_S = 2400.0  # the room field is normalised over this much of the path (repeats) ...
_ROOM_NORM_STEP_S = 0.25  # ... sampled at this step
_TAP_DURATION_S = 0.01  # half-sine pulse
_GM_MAX_DECAY = 50.0  # AR(1) evaluated in runs over which the decay is at most e^50
_MAX_STEP_S = 1e-3  # integration step bound
_NOISE_BLOCK = 1024
_MAX_SUBSTEPS_PER_BLOCK = 1 << 16
_N_STREAMS = 15  # gyro 0-2, accel 3-5, mag 6-8, bias walk 9-11, vibration 12-14
_N_STREAMS_REALISM = 9  # second generator: gyro bias instability 0-2, vibration accel 3-5, gyro 6-8

# Program of each scenario: (motion cycle of (kind, duration_s); inf = forever),
# first magnet pass (s) and period (s), initial attitude.
_MIXED_CYCLE = (("tumble", 60.0), ("level", 4.0), ("drive", 26.0), ("to_rest", 3.0), ("rest", 17.0), ("tumble", 20.0))


@dataclass(frozen=True)
class _Program:
    cycle: tuple[tuple[str, float], ...]
    initial: str  # "random", "level", "rest"
    magnet_first_s: float | None = None
    magnet_period_s: float | None = None
    attached_at_s: float | None = None
    attached_until_s: float | None = None  # None: stays
    carried: bool = False  # carried past a world-fixed dipole (carried_past_magnet)


_PROGRAMS: dict[str, _Program] = {
    "tumble": _Program((("tumble", math.inf),), "random"),
    "drive": _Program((("drive", math.inf),), "level"),
    "yaw_only": _Program((("yaw", math.inf),), "level"),
    "rest": _Program((("rest", math.inf),), "rest"),
    "magnet": _Program((("tumble", math.inf),), "random", magnet_first_s=20.0, magnet_period_s=40.0),
    "attached_magnet": _Program((("tumble", math.inf),), "random", attached_at_s=_ATTACHED_MAGNET_AT_S),
    "strong_iron": _Program((("tumble", math.inf),), "random"),
    "temp_ramp": _Program((("tumble", math.inf),), "random"),
    "mixed": _Program(_MIXED_CYCLE, "random", magnet_first_s=120.0, magnet_period_s=130.0),
    "fast_tumble": _Program((("fast_tumble", math.inf),), "random"),
    "clip_magnet": _Program((("tumble", math.inf),), "random", attached_at_s=_CLIP_MAGNET_S[0], attached_until_s=_CLIP_MAGNET_S[1]),
    "carried_past_magnet": _Program((("tumble", math.inf),), "random", carried=True),
}


def _vec3(name: str, v) -> tuple[float, float, float]:
    return _vecn(name, v, 3)  # type: ignore[return-value]


def _vecn(name: str, v, n: int, bound: float | None = None) -> tuple[float, ...]:
    try:
        a = np.asarray(v, dtype=float).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be {n} numbers, got {v!r}") from exc
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be {n} finite numbers, got {v!r}")
    if bound is not None and np.any(np.abs(a) > bound):
        raise ValueError(f"{name} must be within +-{bound}, got {v!r}")
    return tuple(float(x) for x in a)


def _finite(name: str, x, lo: float | None = None, hi: float | None = None, lo_open: bool = False) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a number, got {x!r}")
    x = float(x)
    if not math.isfinite(x):
        raise ValueError(f"{name} must be finite, got {x!r}")
    if lo is not None and (x < lo or (lo_open and x == lo)):
        raise ValueError(f"{name} must be {'>' if lo_open else '>='} {lo}, got {x!r}")
    if hi is not None and x > hi:
        raise ValueError(f"{name} must be <= {hi}, got {x!r}")
    return x


def _check_spd(name: str, C) -> np.ndarray:
    try:
        M = np.asarray(C, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a 3x3 matrix, got {C!r}") from exc
    if M.shape != (3, 3) or not np.all(np.isfinite(M)):
        raise ValueError(f"{name} must be a finite 3x3 matrix, got {C!r}")
    if not np.allclose(M, M.T, rtol=0.0, atol=1e-9 * max(1.0, float(np.abs(M).max()))):
        raise ValueError(f"{name} must be symmetric, got {C!r}")
    eig = np.linalg.eigvalsh(M)
    if not eig[0] > 1e-6 * max(1.0, eig[-1]):
        raise ValueError(f"{name} must be positive definite (eigenvalues {eig.tolist()})")
    return M


def _response(scale_error, misalignment) -> np.ndarray:
    """``diag(1 + e) A^-1``: the inverse of :class:`calib.linear.LinearSensorModel`'s
    correction ``A diag(1/s)`` with unit-diagonal ``A`` (off-diagonals in OFFDIAG_INDEX order)."""
    A = np.eye(3)
    for (r, c), a in zip(OFFDIAG_INDEX, misalignment):
        A[r, c] = a
    return (1.0 + np.asarray(scale_error, dtype=float))[:, None] * np.linalg.inv(A)


@dataclass(frozen=True)
class SimSettings:
    """Settings of the simulator (units in the names).

    Attributes:
        rate_hz: IMU sample rate, Hz (1 to 10 000).
        mag_rate_hz: None: a magnetometer reading in every sample; else one every
            ``round(rate_hz / mag_rate_hz)`` samples (sample indices multiple of it),
            NaN rows otherwise.
        seed: non-negative integer; same seed, same data.
        scenario: one of :data:`SCENARIOS`.
        hard_iron_uT: hard-iron offset b at 25 C, uT, sensor frame.
        soft_iron_C: compensation matrix C of ``M = C (H - b)``, symmetric positive definite.
        field_strength_uT: Earth field magnitude, uT.
        dip_deg: inclination, positive = field points down.
        declination_deg: magnetic north east of true north (the truth is true-north NED).
        gyro_bias_rad_s: gyro bias at 25 C, rad/s.
        gyro_noise_rad_s_sqrt_hz: gyro white noise density.
        gyro_bias_walk_rad_s2_sqrt_hz: gyro bias random walk density.
        accel_noise_m_s2_sqrt_hz: accelerometer white noise density.
        mag_noise_uT_sqrt_hz: magnetometer white noise density.
        temp_start_C: temperature at t = 0.
        temp_ramp_C_per_s: linear temperature ramp (the "temp_ramp" scenario uses
            0.05 C/s when this is 0).
        hard_iron_tempco_uT_per_C: ``b(T) = b + tempco (T - 25)``.
        gyro_bias_tempco_rad_s_per_C: ``b_g(T) = b_g + tempco (T - 25)``.
        gravity_m_s2: gravity magnitude.
        drive_vibration_m_s2: rms of the white vibration added to the specific force
            while driving (part of the true motion; 0 switches it off).

    Realism options (all off by default; :meth:`with_realism` switches them on at typical
    MEMS values; formulas in the module docstring):

    Attributes:
        gyro_scale_error: per-axis scale-factor errors ``s - 1`` of the gyro (fractions,
            0.005 = 0.5 %), within +-0.5.
        gyro_misalignment_rad: the 6 off-diagonal entries of the gyro's unit-diagonal
            misalignment matrix ``A`` (small angles, rad, within +-0.1), in the order of
            :data:`calib.linear.OFFDIAG_INDEX` (A01, A02, A10, A12, A20, A21).
        accel_scale_error: as ``gyro_scale_error``, accelerometer.
        accel_misalignment_rad: as ``gyro_misalignment_rad``, accelerometer.
        gyro_bias_instability_rad_s: stationary standard deviation of a first-order
            Gauss-Markov gyro bias term (0: off); its Allan deviation peaks at 0.62 times
            this at an averaging time of 1.9 ``gyro_bias_corr_time_s``.
        gyro_bias_corr_time_s: its correlation time, s.
        mag_delay_s: the magnetometer reading at t shows the field as the body was at
            ``t - mag_delay_s`` (0 to 1 s).
        gyro_lsb_rad_s, accel_lsb_m_s2, mag_lsb_uT: quantisation steps; readings are
            rounded to multiples of them (0: off).
        gyro_range_rad_s: None, or the gyro's full scale: readings clipped to +-it per axis.
        room_field_variation: the undisturbed field varies in strength by +- this
            fraction (0 to 0.5) along the sensor's path through the room ...
        room_field_direction_deg: ... and in direction by up to this angle (0 to 45 deg).
            The position is a slow wander of about 1 m (see the module docstring).
        vibration_m_s2: rms per axis of a vibration in the specific force (half of its
            power a sinusoid at ``vibration_hz``, half white), any scenario (0: off).
        vibration_hz: its frequency, Hz (point-sampled: above Nyquist it aliases).
        vibration_gyro_rad_s_per_m_s2: the gyro reads the vibration times this (rad/s per
            m/s^2), on top of the true rate.
        tap_interval_s: None, or taps about every this many s (each at a seeded time
            within +-25 % of its slot): 10 ms half-sine pulses in the specific force.
        tap_peak_m_s2: their peak, m/s^2 (seeded body-frame direction).
        tap_gyro_kick_rad_s: the gyro's peak transient during a tap (same pulse, seeded
            direction), rad/s.
    """

    rate_hz: float = 200.0
    mag_rate_hz: float | None = None
    seed: int = 1
    scenario: str = "mixed"
    hard_iron_uT: tuple[float, float, float] = (18.0, -9.0, 6.0)
    soft_iron_C: tuple[tuple[float, ...], ...] = ((1.05, 0.03, -0.02), (0.03, 0.95, 0.01), (-0.02, 0.01, 1.0))
    field_strength_uT: float = 50.0
    dip_deg: float = 66.0
    declination_deg: float = 0.0
    gyro_bias_rad_s: tuple[float, float, float] = (0.004, -0.003, 0.002)
    gyro_noise_rad_s_sqrt_hz: float = 6.1e-5
    gyro_bias_walk_rad_s2_sqrt_hz: float = 1e-6
    accel_noise_m_s2_sqrt_hz: float = 1.4e-3
    mag_noise_uT_sqrt_hz: float = 0.02
    temp_start_C: float = 25.0
    temp_ramp_C_per_s: float = 0.0
    hard_iron_tempco_uT_per_C: tuple[float, float, float] = (0.05, -0.03, 0.02)
    gyro_bias_tempco_rad_s_per_C: tuple[float, float, float] = (2e-5, -1e-5, 1e-5)
    gravity_m_s2: float = 9.80665
    drive_vibration_m_s2: float = 0.3
    # realism (off by default, see with_realism)
    gyro_scale_error: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gyro_misalignment_rad: tuple[float, ...] = (0.0,) * 6
    accel_scale_error: tuple[float, float, float] = (0.0, 0.0, 0.0)
    accel_misalignment_rad: tuple[float, ...] = (0.0,) * 6
    gyro_bias_instability_rad_s: float = 0.0
    gyro_bias_corr_time_s: float = 200.0
    mag_delay_s: float = 0.0
    gyro_lsb_rad_s: float = 0.0
    accel_lsb_m_s2: float = 0.0
    mag_lsb_uT: float = 0.0
    gyro_range_rad_s: float | None = None
    room_field_variation: float = 0.0
    room_field_direction_deg: float = 0.0
    vibration_m_s2: float = 0.0
    vibration_hz: float = 37.0
    vibration_gyro_rad_s_per_m_s2: float = 0.005
    tap_interval_s: float | None = None
    tap_peak_m_s2: float = 30.0
    tap_gyro_kick_rad_s: float = 0.05

    def __post_init__(self) -> None:
        _finite("rate_hz", self.rate_hz, 1.0, 10_000.0)
        if self.mag_rate_hz is not None:
            _finite("mag_rate_hz", self.mag_rate_hz, 0.0, float(self.rate_hz), lo_open=True)
            if round(self.rate_hz / self.mag_rate_hz) < 1:
                raise ValueError("mag_rate_hz gives a decimation below 1")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        if self.scenario not in SCENARIOS:
            raise ValueError(f"unknown scenario {self.scenario!r}; accepted: {', '.join(SCENARIOS)}")
        for name in ("hard_iron_uT", "gyro_bias_rad_s", "hard_iron_tempco_uT_per_C", "gyro_bias_tempco_rad_s_per_C"):
            object.__setattr__(self, name, _vec3(name, getattr(self, name)))
        C = _check_spd("soft_iron_C", self.soft_iron_C)
        object.__setattr__(self, "soft_iron_C", tuple(tuple(float(c) for c in row) for row in C))
        _finite("field_strength_uT", self.field_strength_uT, 0.0, 1000.0, lo_open=True)
        _finite("dip_deg", self.dip_deg, -90.0, 90.0)
        _finite("declination_deg", self.declination_deg, -180.0, 180.0)
        for name in (
            "gyro_noise_rad_s_sqrt_hz",
            "gyro_bias_walk_rad_s2_sqrt_hz",
            "accel_noise_m_s2_sqrt_hz",
            "mag_noise_uT_sqrt_hz",
            "drive_vibration_m_s2",
        ):
            _finite(name, getattr(self, name), 0.0)
        _finite("temp_start_C", self.temp_start_C, -100.0, 200.0)
        _finite("temp_ramp_C_per_s", self.temp_ramp_C_per_s, -10.0, 10.0)
        _finite("gravity_m_s2", self.gravity_m_s2, 0.0, 100.0, lo_open=True)
        for name in ("gyro_scale_error", "accel_scale_error"):
            object.__setattr__(self, name, _vecn(name, getattr(self, name), 3, bound=0.5))
        for name in ("gyro_misalignment_rad", "accel_misalignment_rad"):
            object.__setattr__(self, name, _vecn(name, getattr(self, name), 6, bound=0.1))
        _finite("gyro_bias_instability_rad_s", self.gyro_bias_instability_rad_s, 0.0, 1.0)
        _finite("gyro_bias_corr_time_s", self.gyro_bias_corr_time_s, 0.0, 1e7, lo_open=True)
        _finite("mag_delay_s", self.mag_delay_s, 0.0, 1.0)
        for name in ("gyro_lsb_rad_s", "accel_lsb_m_s2", "mag_lsb_uT"):
            _finite(name, getattr(self, name), 0.0, 100.0)
        if self.gyro_range_rad_s is not None:
            _finite("gyro_range_rad_s", self.gyro_range_rad_s, 0.0, 1000.0, lo_open=True)
        _finite("room_field_variation", self.room_field_variation, 0.0, 0.5)
        _finite("room_field_direction_deg", self.room_field_direction_deg, 0.0, 45.0)
        _finite("vibration_m_s2", self.vibration_m_s2, 0.0, 100.0)
        _finite("vibration_hz", self.vibration_hz, 0.0, 100_000.0, lo_open=True)
        _finite("vibration_gyro_rad_s_per_m_s2", self.vibration_gyro_rad_s_per_m_s2, 0.0, 1.0)
        if self.tap_interval_s is not None:
            _finite("tap_interval_s", self.tap_interval_s, 0.1, 1e6)
        _finite("tap_peak_m_s2", self.tap_peak_m_s2, 0.0, 2000.0)
        _finite("tap_gyro_kick_rad_s", self.tap_gyro_kick_rad_s, 0.0, 100.0)

    def without_noise(self) -> "SimSettings":
        """The same settings with every noise density, the bias walk, the bias instability
        and vibration at 0 (the deterministic realism terms, taps included, stay)."""
        return replace(
            self,
            gyro_noise_rad_s_sqrt_hz=0.0,
            gyro_bias_walk_rad_s2_sqrt_hz=0.0,
            accel_noise_m_s2_sqrt_hz=0.0,
            mag_noise_uT_sqrt_hz=0.0,
            drive_vibration_m_s2=0.0,
            gyro_bias_instability_rad_s=0.0,
            vibration_m_s2=0.0,
        )

    def with_realism(self, taps: bool = False) -> "SimSettings":
        """The same settings with every realism option on at typical consumer-MEMS values.

        Gyro scale errors (+0.5, -0.4, +0.6) %, misalignment 0.1-0.2 deg; accelerometer
        scale errors (+0.3, -0.2, +0.4) %, misalignment 0.05-0.1 deg; gyro bias
        instability 5e-5 rad/s (Allan floor ~6 deg/h) with a 200 s correlation time;
        magnetometer 10 ms late and at half the IMU rate (unless ``mag_rate_hz`` is set
        already); quantisation of a 16-bit +-2000 deg/s gyro (1/16.4 deg/s), a 16-bit
        +-8 g accelerometer (g/4096) and an AK09916 magnetometer (0.15 uT); gyro full
        scale +-2000 deg/s; room field +-10 % in strength and 5 deg in direction; light
        vibration 0.05 m/s^2 rms at 37 Hz.  Taps (30 m/s^2 about every 20 s) only with
        ``taps=True``.  Every other field (scenario, seed, noise, iron) is kept.
        """
        deg = math.pi / 180.0
        return replace(
            self,
            gyro_scale_error=(0.005, -0.004, 0.006),
            gyro_misalignment_rad=tuple(a * deg for a in (0.2, -0.15, 0.1, 0.2, -0.2, 0.12)),
            accel_scale_error=(0.003, -0.002, 0.004),
            accel_misalignment_rad=tuple(a * deg for a in (0.1, -0.05, 0.08, 0.05, -0.1, 0.06)),
            gyro_bias_instability_rad_s=5e-5,
            gyro_bias_corr_time_s=200.0,
            mag_delay_s=0.01,
            mag_rate_hz=self.mag_rate_hz if self.mag_rate_hz is not None else self.rate_hz / 2.0,
            gyro_lsb_rad_s=deg / 16.4,
            accel_lsb_m_s2=9.80665 / 4096.0,
            mag_lsb_uT=0.15,
            gyro_range_rad_s=2000.0 * deg,
            room_field_variation=0.10,
            room_field_direction_deg=5.0,
            vibration_m_s2=0.05,
            vibration_hz=37.0,
            tap_interval_s=20.0 if taps else None,
            tap_peak_m_s2=30.0,
        )

    @property
    def gyro_response(self) -> np.ndarray:
        """(3, 3) ``K`` of the gyro reading ``K omega + bias``: ``diag(1 + scale error) A^-1``."""
        return _response(self.gyro_scale_error, self.gyro_misalignment_rad)

    @property
    def accel_response(self) -> np.ndarray:
        """(3, 3) ``K`` of the accelerometer reading ``K f``, as :attr:`gyro_response`."""
        return _response(self.accel_scale_error, self.accel_misalignment_rad)

    @property
    def mag_decimation(self) -> int:
        """1 when every sample has a magnetometer reading, else the sample interval."""
        return 1 if self.mag_rate_hz is None else int(round(self.rate_hz / self.mag_rate_hz))


@dataclass(frozen=True)
class SimChunk:
    """N simulated samples with their ground truth (arrays, first axis = sample).

    Attributes:
        t_s: (N,) sample times, s (sample i at i / rate_hz).
        gyro_rad_s: (N, 3) measured angular rate, FRD.
        accel_m_s2: (N, 3) measured specific force, FRD (level at rest: [0, 0, -g]).
        mag_uT: (N, 3) raw measured field ``H``, NaN rows where not sampled.
        temp_C: (N,) temperature.
        quat_true: (N, 4) attitude body -> true-north NED.
        gyro_bias_true: (N, 3) gyro bias including temperature and walk.
        hard_iron_true_uT: (N, 3) hard iron b (temperature, sensor-fixed magnets).
        soft_iron_C_true: (3, 3) compensation matrix C.
        field_world_uT: (3,) undisturbed Earth field, true-north NED.
        mag_disturbed_true: (N,) an external disturbance exceeds 2 uT.
        phase: (N,) phase code, see :data:`PHASES`.
        gyro_true_rad_s: (N, 3) true body angular rate, mean over the interval ending at each sample (no bias, no noise).
        accel_true_m_s2: (N, 3) true specific force (with drive vibration, vibration and taps, no sensor errors).
        position_m: (N, 3) the sensor's position in NED that the magnetic field depends on (the
            room wander, or the carried_past_magnet path; zero when neither is on).
        ambient_field_world_uT: (N, 3) undisturbed field at the sensor, true-north NED: the Earth
            field, varied by the room (every row ``field_world_uT`` without a room field).
        disturbance_world_uT: (N, 3) field of the external magnets at the sensor (world-fixed
            dipoles), true-north NED; the reading sees ``ambient + disturbance``.
        tap_true: (N,) a tap pulse is under way.
        gyro_response_true: (3, 3) ``K`` of ``gyro = K omega + bias + ...`` (identity without
            scale and misalignment errors); ``accel_response_true`` likewise for the specific force.
    """

    t_s: np.ndarray
    gyro_rad_s: np.ndarray
    accel_m_s2: np.ndarray
    mag_uT: np.ndarray
    temp_C: np.ndarray
    quat_true: np.ndarray
    gyro_bias_true: np.ndarray
    hard_iron_true_uT: np.ndarray
    soft_iron_C_true: np.ndarray
    field_world_uT: np.ndarray
    mag_disturbed_true: np.ndarray
    phase: np.ndarray
    gyro_true_rad_s: np.ndarray
    accel_true_m_s2: np.ndarray
    position_m: np.ndarray
    ambient_field_world_uT: np.ndarray
    disturbance_world_uT: np.ndarray
    tap_true: np.ndarray
    gyro_response_true: np.ndarray
    accel_response_true: np.ndarray

    def __len__(self) -> int:
        return int(self.t_s.shape[0])

    def true_calibration(self, i: int) -> HardSoftIron:
        """The true ``M = C (H - b)`` calibration at sample ``i``."""
        return HardSoftIron(self.soft_iron_C_true, self.hard_iron_true_uT[i])

    @staticmethod
    def concatenate(chunks: "list[SimChunk]") -> "SimChunk":
        """One chunk from consecutive chunks of the same simulator."""
        if not chunks:
            raise ValueError("nothing to concatenate")
        per_chunk = {"soft_iron_C_true", "field_world_uT", "gyro_response_true", "accel_response_true"}
        kw = {}
        for f in fields(SimChunk):
            if f.name in per_chunk:
                kw[f.name] = getattr(chunks[0], f.name)
            else:
                kw[f.name] = np.concatenate([getattr(c, f.name) for c in chunks], axis=0)
        return SimChunk(**kw)


# -- vectorised quaternion helpers (same conventions as ahrs.quat) ----------------------


def _qmul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product of (..., 4) arrays (broadcasting)."""
    pw, px, py, pz = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    qw, qx, qy, qz = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        axis=-1,
    )


_CONJ = np.array([1.0, -1.0, -1.0, -1.0])


def _qexp(theta: np.ndarray) -> np.ndarray:
    """Exponential map of (N, 3) rotation vectors to unit quaternions (N, 4)."""
    angle = np.linalg.norm(theta, axis=-1)
    half = 0.5 * angle
    small = angle < 1e-6
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.where(small, 0.5 - angle * angle / 48.0, np.sin(half) / np.where(small, 1.0, angle))
    return np.concatenate([np.cos(half)[:, None], s[:, None] * theta], axis=1)


def _qlog(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (N, 3) of unit quaternions (N, 4), the shorter way round."""
    q = q * np.where(q[:, :1] < 0.0, -1.0, 1.0)
    vn = np.linalg.norm(q[:, 1:], axis=1)
    small = vn < 1e-9
    with np.errstate(invalid="ignore", divide="ignore"):
        k = np.where(small, 2.0 / np.maximum(q[:, 0], 1e-300), 2.0 * np.arctan2(vn, q[:, 0]) / np.where(small, 1.0, vn))
    return k[:, None] * q[:, 1:]


def _prefix_qmul(dq: np.ndarray) -> np.ndarray:
    """Inclusive prefix products ``P[k] = dq[0] * dq[1] * ... * dq[k]`` (Hillis-Steele scan)."""
    P = dq.copy()
    off = 1
    while off < P.shape[0]:
        P[off:] = _qmul(P[:-off], P[off:])
        off *= 2
    return P


def _qnormalize(q: np.ndarray) -> np.ndarray:
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0.0, -q, q)


def _rotmats(q: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotation matrices of (N, 4) body-to-world quaternions."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    R = np.empty((q.shape[0], 3, 3))
    R[:, 0, 0] = 1 - 2 * (y * y + z * z)
    R[:, 0, 1] = 2 * (x * y - w * z)
    R[:, 0, 2] = 2 * (x * z + w * y)
    R[:, 1, 0] = 2 * (x * y + w * z)
    R[:, 1, 1] = 1 - 2 * (x * x + z * z)
    R[:, 1, 2] = 2 * (y * z - w * x)
    R[:, 2, 0] = 2 * (x * z - w * y)
    R[:, 2, 1] = 2 * (y * z + w * x)
    R[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def _to_body(R: np.ndarray, v_world: np.ndarray) -> np.ndarray:
    """``R^T v`` for (N, 3, 3) R and (N, 3) or (3,) v."""
    if v_world.ndim == 1:
        return np.einsum("nji,j->ni", R, v_world)
    return np.einsum("nji,nj->ni", R, v_world)


def _dipole_field(m: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Field (N, 3) of a point dipole ``m`` at the offsets ``r`` (N, 3) from it (Jackson eq. 5.56,
    ``(3 (m.r^) r^ - m) / |r|^3``, the constant in m)."""
    d = np.linalg.norm(r, axis=1)
    rh = r / d[:, None]
    return (3.0 * (rh @ m)[:, None] * rh - m[None, :]) / (d**3)[:, None]


def _quantise(x: np.ndarray, lsb: float) -> np.ndarray:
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


def _yaw(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


# -- smooth envelopes ---------------------------------------------------------------------


def _smoother(s: np.ndarray) -> np.ndarray:
    """C2 smootherstep 6s^5 - 15s^4 + 10s^3, clipped to [0, 1]."""
    s = np.clip(s, 0.0, 1.0)
    return s * s * s * (s * (6.0 * s - 15.0) + 10.0)


def _smoother_d(s: np.ndarray) -> np.ndarray:
    """d/ds of :func:`_smoother` (0 outside [0, 1])."""
    inside = (s > 0.0) & (s < 1.0)
    sc = np.clip(s, 0.0, 1.0)
    return np.where(inside, 30.0 * sc * sc * (sc - 1.0) ** 2, 0.0)


def _envelope(tau: np.ndarray, dur: float, ramp: float) -> tuple[np.ndarray, np.ndarray]:
    """Fade-in over ``ramp`` s at the start and fade-out before ``dur`` (inf: none); value, d/dt."""
    if math.isinf(dur):
        return _smoother(tau / ramp), _smoother_d(tau / ramp) / ramp
    r = min(ramp, 0.5 * dur) if dur > 0 else ramp
    a, da = _smoother(tau / r), _smoother_d(tau / r) / r
    b, db = _smoother((dur - tau) / r), -_smoother_d((dur - tau) / r) / r
    return a * b, da * b + a * db


def _sines(tau: np.ndarray, amp: np.ndarray, freq_hz: np.ndarray, phase: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sum of sinusoids and its time derivative; amp/freq/phase (..., K) broadcast over tau."""
    arg = 2.0 * math.pi * freq_hz * tau[:, None] + phase
    return np.sum(amp * np.sin(arg), axis=-1), np.sum(amp * 2.0 * math.pi * freq_hz * np.cos(arg), axis=-1)


# -- segments of the motion program -------------------------------------------------------


@dataclass(frozen=True)
class _Segment:
    kind: str
    start: int  # first sample index
    end: float  # one past the last sample index (inf: forever)
    seg_id: int
    dur_s: float  # duration in seconds (inf: forever)


@dataclass
class _SegParams:
    """Seeded parameters of one motion segment."""

    omega_amp: np.ndarray = field(default_factory=lambda: np.zeros((3, 0)))
    omega_freq: np.ndarray = field(default_factory=lambda: np.zeros((3, 0)))
    omega_phase: np.ndarray = field(default_factory=lambda: np.zeros((3, 0)))
    acc_amp: np.ndarray = field(default_factory=lambda: np.zeros((3, 0)))
    acc_freq: np.ndarray = field(default_factory=lambda: np.zeros((3, 0)))
    acc_phase: np.ndarray = field(default_factory=lambda: np.zeros((3, 0)))
    rotvec: np.ndarray = field(default_factory=lambda: np.zeros(3))  # transitions


def _segment_params(seed: int, seg: _Segment) -> _SegParams:
    rng = np.random.default_rng([seed, 2, seg.seg_id])
    p = _SegParams()
    if seg.kind in ("tumble", "fast_tumble"):
        base_f = np.array([0.037, 0.081, 0.173, 0.29])
        p.omega_amp = np.tile([0.6, 0.5, 0.4, 0.3], (3, 1))
        p.omega_freq = base_f * rng.uniform(0.8, 1.25, size=(3, 4))
        p.omega_phase = rng.uniform(0, 2 * math.pi, size=(3, 4))
        p.acc_amp = np.full((3, 2), 0.25)
        p.acc_freq = rng.uniform(0.3, 1.1, size=(3, 2))
        p.acc_phase = rng.uniform(0, 2 * math.pi, size=(3, 2))
        if seg.kind == "fast_tumble":
            p.omega_amp = p.omega_amp * _FAST_TUMBLE_RATE_SCALE
            p.omega_freq = p.omega_freq * _FAST_TUMBLE_FREQ_SCALE
    elif seg.kind == "yaw":
        # rows: yaw rate terms (a constant 0.25 rad/s as a zero-frequency term, cos(pi/2)=0 -> sin)
        p.omega_amp = np.array([[0.25, 0.5, 0.3, 0.15]])
        p.omega_freq = np.array([[0.0, 0.03, 0.07, 0.19]]) * np.concatenate([[1.0], rng.uniform(0.8, 1.25, 3)])
        p.omega_phase = np.concatenate([[math.pi / 2], rng.uniform(0, 2 * math.pi, 3)])[None, :]
    elif seg.kind == "drive":
        # rows: yaw rate (rad/s), pitch (rad), roll (rad)
        deg = math.pi / 180.0
        # the slow yaw term turns ~8 rad one way in 50 s, then back
        p.omega_amp = np.array([[0.25, 0.06, 0.03], [2.0 * deg, 1.2 * deg, 0.5 * deg], [2.0 * deg, 1.2 * deg, 0.5 * deg]])
        p.omega_freq = np.array([[1 / 100, 1 / 23, 1 / 7], [0.05, 0.23, 1.1], [0.04, 0.19, 1.3]]) * rng.uniform(0.85, 1.15, (3, 3))
        p.omega_phase = rng.uniform(0, 2 * math.pi, size=(3, 3))
        # speed, m/s: 6 mean (a zero-frequency term) + 3 sin + 1 sin: 2..10 m/s, |dv/dt| < ~2.5 m/s^2
        p.acc_amp = np.array([[6.0, 3.0, 1.0]])
        p.acc_freq = np.array([[0.0, 1 / 14, 1 / 6]])
        p.acc_phase = np.concatenate([[math.pi / 2], rng.uniform(0, 2 * math.pi, 2)])[None, :]
    return p


class Simulator:
    """Streaming IMU simulator; :meth:`generate` continues where the last call stopped."""

    def __init__(self, settings: SimSettings):
        if not isinstance(settings, SimSettings):
            raise TypeError(f"settings must be SimSettings, got {type(settings).__name__}")
        s = settings
        self.settings = s
        self._prog = _PROGRAMS[s.scenario]
        # coefficients, computed once
        self._rate = float(s.rate_hz)
        self._sub = max(1, math.ceil(1.0 / (_MAX_STEP_S * self._rate) - 1e-9))
        self._dec = s.mag_decimation
        if s.scenario == "strong_iron":
            Q = quat_to_rotmat(euler_deg_to_quat(*_STRONG_SOFT_FRAME_DEG))
            C = Q @ np.diag(_STRONG_SOFT_AXES) @ Q.T
            self._C = 0.5 * (C + C.T)
            self._b0 = np.array(_STRONG_HARD_IRON_UT)
        else:
            self._C = np.array(s.soft_iron_C, dtype=float)
            self._b0 = np.array(s.hard_iron_uT)
        self._Cinv = np.linalg.inv(self._C)
        self._ramp_C_per_s = float(s.temp_ramp_C_per_s)
        if s.scenario == "temp_ramp" and self._ramp_C_per_s == 0.0:
            self._ramp_C_per_s = _TEMP_RAMP_DEFAULT_C_PER_S
        dip, dec = math.radians(s.dip_deg), math.radians(s.declination_deg)
        F = float(s.field_strength_uT)
        self._m_world = F * np.array([math.cos(dip) * math.cos(dec), math.cos(dip) * math.sin(dec), math.sin(dip)])
        self._g_world = np.array([0.0, 0.0, float(s.gravity_m_s2)])
        sr = math.sqrt(self._rate)
        self._sig_gyro = s.gyro_noise_rad_s_sqrt_hz * sr
        self._sig_acc = s.accel_noise_m_s2_sqrt_hz * sr
        self._sig_mag = s.mag_noise_uT_sqrt_hz * math.sqrt(self._rate / self._dec)
        self._sig_walk = s.gyro_bias_walk_rad_s2_sqrt_hz / sr
        cyc = self._prog.cycle
        self._cum = np.concatenate([[0.0], np.cumsum([d for _, d in cyc])])
        self._cycle_s = float(self._cum[-1])
        # state
        self._i = 0
        self._q = self._initial_attitude()
        self._q_prev_sample: np.ndarray | None = None
        self._walk = np.zeros(3)
        self._seg: _Segment | None = None
        self._seg_params: _SegParams | None = None
        self._seg_q0 = self._q.copy()
        self._noise_cache: dict[int, tuple[int, np.ndarray]] = {}
        self._magnet_cache: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray, float]] = {}
        self._init_realism()

    def _init_realism(self) -> None:
        """Coefficients and state of the realism options (all inactive by default)."""
        s, r = self.settings, self._rate
        self._K_gyro = s.gyro_response
        self._K_acc = s.accel_response
        self._scaled_gyro = any(s.gyro_scale_error) or any(s.gyro_misalignment_rad)
        self._scaled_acc = any(s.accel_scale_error) or any(s.accel_misalignment_rad)
        # first-order Gauss-Markov bias: b_k = phi b_(k-1) + sigma sqrt(1 - phi^2) w_k
        self._gm_sigma = float(s.gyro_bias_instability_rad_s)
        self._gm_phi = math.exp(-1.0 / (r * s.gyro_bias_corr_time_s))
        self._gm = np.zeros(3)
        self._delay = float(s.mag_delay_s) * r  # in samples
        self._q_hist = np.zeros((0, 4))  # the last sample attitudes before the block (mag delay)
        self._room = s.room_field_variation > 0.0 or s.room_field_direction_deg > 0.0
        self._has_position = self._room or self._prog.carried
        self._vibrating = s.vibration_m_s2 > 0.0
        self._realism_noise = self._gm_sigma > 0.0 or self._vibrating
        self._tap_cache: dict[int, tuple[float, np.ndarray, np.ndarray]] = {}
        rng = np.random.default_rng([s.seed, 5001])
        self._vib_phase = rng.uniform(0.0, 2.0 * math.pi, 3)
        # the position's path (as a function of the motion clock, see _motion_time)
        cyc = self._prog.cycle
        self._moving_per_cycle = sum(d for kind, d in cyc if kind != "rest")
        if self._prog.carried:
            self._carried_phase = float(rng.uniform(0.0, 2.0 * math.pi))
            m = rng.standard_normal(3)
            path = self._path(np.arange(0.0, _CARRIED_PATH_S, _CARRIED_PATH_STEP_S))
            self._carried_moment = m * (_CARRIED_PEAK_UT / float(np.max(np.linalg.norm(_dipole_field(m, path), axis=1))))
        else:
            # per axis two sinusoids of periods 600 s / k
            self._wander_k = rng.integers(_WANDER_HARMONICS[0], _WANDER_HARMONICS[1] + 1, size=(3, 2))
            self._wander_phase = rng.uniform(0.0, 2.0 * math.pi, size=(3, 2))
        if self._room:
            self._init_room(rng)

    def _init_room(self, rng: np.random.Generator) -> None:
        """Room field: three smooth scalar fields of position (sums of three plane waves of
        wavelength 4 m), normalised over the path: one scales the strength, two tilt it."""
        kv = rng.standard_normal((3, 3, 3))  # field, term, axis
        self._room_kv = (2.0 * math.pi / _ROOM_WAVELENGTH_M) * kv / np.linalg.norm(kv, axis=2, keepdims=True)
        self._room_phase = rng.uniform(0.0, 2.0 * math.pi, (3, 3))
        m_hat = self._m_world / np.linalg.norm(self._m_world)
        e = np.eye(3)[int(np.argmin(np.abs(m_hat)))]
        u1 = np.cross(m_hat, e)
        u1 /= np.linalg.norm(u1)
        self._room_axes = np.stack([u1, np.cross(m_hat, u1)])  # (2, 3), both perpendicular to m_hat
        self._m_hat = m_hat
        raw = self._room_raw(self._path(np.arange(0.0, _ROOM_NORM_SPAN_S, _ROOM_NORM_STEP_S)))
        lo, hi = raw.min(axis=0), raw.max(axis=0)
        self._room_mid = 0.5 * (lo + hi)
        self._room_half = max(0.5 * float(hi[0] - lo[0]), 1e-12)
        self._room_tilt = max(float(np.max(np.linalg.norm(raw[:, 1:] - self._room_mid[1:], axis=1))), 1e-12)

    # -- public --------------------------------------------------------------------------
    @property
    def t_s(self) -> float:
        """Time of the next sample, s."""
        return self._i / self._rate

    @property
    def n_generated(self) -> int:
        """Index of the next sample."""
        return self._i

    def generate(self, n: int) -> SimChunk:
        """The next ``n`` samples."""
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
            raise ValueError(f"n must be a non-negative integer, got {n!r}")
        n = int(n)
        parts: list[dict[str, np.ndarray]] = []
        end = self._i + n
        max_block = max(1, _MAX_SUBSTEPS_PER_BLOCK // self._sub)
        while self._i < end:
            seg = self._segment_at(self._i)
            if self._seg is None or seg.seg_id != self._seg.seg_id:
                self._enter(seg)
            stop = int(min(end, seg.end, self._i + max_block))
            parts.append(self._block(self._i, stop - self._i))
            self._i = stop
        if parts:
            arrays = {k: np.concatenate([p[k] for p in parts], axis=0) for k in parts[0]}
        else:
            arrays = self._empty()
        return SimChunk(soft_iron_C_true=self._C.copy(), field_world_uT=self._m_world.copy(),
                        gyro_response_true=self._K_gyro.copy(), accel_response_true=self._K_acc.copy(), **arrays)

    # -- program -------------------------------------------------------------------------
    def _initial_attitude(self) -> np.ndarray:
        rng = np.random.default_rng([self.settings.seed, 3])
        if self._prog.initial == "rest":
            return euler_deg_to_quat(*_REST_POSE_DEG)
        if self._prog.initial == "level":
            return euler_deg_to_quat(float(rng.uniform(-180.0, 180.0)), 0.0, 0.0)
        return quat_normalize(rng.standard_normal(4))

    def _segment_at(self, i: int) -> _Segment:
        cyc = self._prog.cycle
        if math.isinf(self._cycle_s):
            return _Segment(cyc[0][0], 0, math.inf, 0, math.inf)
        c0 = int(i / (self._cycle_s * self._rate))
        for c in (c0 - 1, c0, c0 + 1):
            if c < 0:
                continue
            for j, (kind, _) in enumerate(cyc):
                start, stop = self._boundary(c, j), self._boundary(c, j + 1)
                if start <= i < stop:
                    return _Segment(kind, start, stop, c * len(cyc) + j, (stop - start) / self._rate)
        raise RuntimeError(f"no motion segment for sample {i}")  # unreachable

    def _boundary(self, c: int, j: int) -> int:
        """First sample index of segment j of cycle c (j == len(cycle): next cycle's first)."""
        n = len(self._prog.cycle)
        c, j = c + j // n, j % n
        return round((c * self._cycle_s + float(self._cum[j])) * self._rate)

    def _enter(self, seg: _Segment) -> None:
        self._seg = seg
        self._seg_q0 = self._q.copy()
        p = _segment_params(self.settings.seed, seg)
        if seg.kind in ("level", "to_rest"):
            yaw = quat_to_euler_deg(self._q)[0]
            target = euler_deg_to_quat(yaw, 0.0, 0.0) if seg.kind == "level" else euler_deg_to_quat(yaw, _REST_POSE_DEG[1], _REST_POSE_DEG[2])
            p.rotvec = quat_to_rotvec(quat_mul(quat_conj(self._q), target))
        self._seg_params = p

    # -- motion --------------------------------------------------------------------------
    def _omega(self, tau: np.ndarray) -> np.ndarray:
        """True body rate (len(tau), 3) in the current segment at segment time tau."""
        seg, p = self._seg, self._seg_params
        out = np.zeros((tau.shape[0], 3))
        if seg.kind in ("tumble", "fast_tumble"):
            env, _ = _envelope(tau, seg.dur_s, 2.0)
            for ax in range(3):
                out[:, ax] = env * _sines(tau, p.omega_amp[ax], p.omega_freq[ax], p.omega_phase[ax])[0]
        elif seg.kind == "yaw":
            env, _ = _envelope(tau, seg.dur_s, 2.0)
            out[:, 2] = env * _sines(tau, p.omega_amp[0], p.omega_freq[0], p.omega_phase[0])[0]
        elif seg.kind == "drive":
            yaw_rate, th, th_d, ph, ph_d = self._drive_angles(tau)
            # ZYX Euler rates to body rates
            out[:, 0] = ph_d - yaw_rate * np.sin(th)
            out[:, 1] = th_d * np.cos(ph) + yaw_rate * np.cos(th) * np.sin(ph)
            out[:, 2] = -th_d * np.sin(ph) + yaw_rate * np.cos(th) * np.cos(ph)
        elif seg.kind in ("level", "to_rest"):
            rate = _smoother_d(tau / seg.dur_s) / seg.dur_s
            out[:] = rate[:, None] * p.rotvec[None, :]
        return out

    def _drive_angles(self, tau: np.ndarray):
        seg, p = self._seg, self._seg_params
        env, env_d = _envelope(tau, seg.dur_s, 5.0)
        r_raw = _sines(tau, p.omega_amp[0], p.omega_freq[0], p.omega_phase[0])[0]
        T, T_d = _sines(tau, p.omega_amp[1], p.omega_freq[1], p.omega_phase[1])
        P, P_d = _sines(tau, p.omega_amp[2], p.omega_freq[2], p.omega_phase[2])
        return env * r_raw, env * T, env_d * T + env * T_d, env * P, env_d * P + env * P_d

    def _accel_world(self, tau: np.ndarray, q: np.ndarray) -> np.ndarray:
        """True linear acceleration in NED (len(tau), 3)."""
        seg, p = self._seg, self._seg_params
        out = np.zeros((tau.shape[0], 3))
        if seg.kind in ("tumble", "fast_tumble"):
            env, _ = _envelope(tau, seg.dur_s, 2.0)
            for ax in range(3):
                out[:, ax] = env * _sines(tau, p.acc_amp[ax], p.acc_freq[ax], p.acc_phase[ax])[0]
        elif seg.kind == "drive":
            yaw_rate = self._drive_angles(tau)[0]
            envv, envv_d = _envelope(tau, seg.dur_s, 8.0)
            v_raw, v_raw_d = _sines(tau, p.acc_amp[0], p.acc_freq[0], p.acc_phase[0])
            v = envv * v_raw
            a_fwd = envv_d * v_raw + envv * v_raw_d
            a_lat = v * yaw_rate  # centripetal, to the right for a right turn
            psi = _yaw(q)
            c, s = np.cos(psi), np.sin(psi)
            out[:, 0] = c * a_fwd - s * a_lat
            out[:, 1] = s * a_fwd + c * a_lat
        return out

    def _vibration_scale(self, tau: np.ndarray) -> np.ndarray:
        seg = self._seg
        if seg.kind != "drive" or self.settings.drive_vibration_m_s2 == 0.0:
            return np.zeros(tau.shape[0])
        return self.settings.drive_vibration_m_s2 * _envelope(tau, seg.dur_s, 8.0)[0]

    # -- magnet passes -------------------------------------------------------------------
    def _magnet(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """Pass k: closest-approach offset n, direction e, moment m (unit), scale."""
        if k not in self._magnet_cache:
            rng = np.random.default_rng([self.settings.seed, 1001, k])
            e = rng.standard_normal(3)
            e /= np.linalg.norm(e)
            n = rng.standard_normal(3)
            n -= (n @ e) * e
            n /= np.linalg.norm(n)
            m = rng.standard_normal(3)
            m /= np.linalg.norm(m)
            grid = np.linspace(-1.5, 1.5, 301)
            peak = float(np.max(np.linalg.norm(self._dipole_shape(n, e, m, grid), axis=1)))
            if len(self._magnet_cache) > 64:
                self._magnet_cache.clear()
            self._magnet_cache[k] = (n, e, m, _MAGNET_PEAK_UT / peak)
        return self._magnet_cache[k]

    @staticmethod
    def _dipole_shape(n: np.ndarray, e: np.ndarray, m: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """Field shape at the sensor (origin) of a unit dipole m at n + tau e (1 length unit per s)."""
        return _dipole_field(m, -(n[None, :] + tau[:, None] * e[None, :]))  # magnet -> sensor

    def _disturbance_world(self, t: np.ndarray, pos: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """World-frame disturbance field (N, 3) at times t (and positions pos) and the
        magnet-window mask (N,)."""
        out = np.zeros((t.shape[0], 3))
        window = np.zeros(t.shape[0], dtype=bool)
        if self._prog.carried and t.shape[0]:
            out = _dipole_field(self._carried_moment, pos)  # the dipole sits at the world origin
            window = np.linalg.norm(out, axis=1) > _DISTURBED_THRESHOLD_UT
        first, period = self._prog.magnet_first_s, self._prog.magnet_period_s
        if first is None or t.shape[0] == 0:
            return out, window
        hw = _MAGNET_HALF_WINDOW_S
        k0 = max(0, math.ceil((t[0] - hw - first) / period))
        k1 = math.floor((t[-1] + hw - first) / period)
        for k in range(k0, k1 + 1):
            tau = t - (first + k * period)
            sel = np.abs(tau) < hw
            if not np.any(sel):
                continue
            n, e, m, scale = self._magnet(k)
            taper = _smoother((hw - np.abs(tau[sel])) / (hw - _MAGNET_FULL_S))
            out[sel] += scale * taper[:, None] * self._dipole_shape(n, e, m, tau[sel])
            window |= sel
        return out, window

    # -- position and the room field ------------------------------------------------------
    def _motion_time(self, t: np.ndarray) -> np.ndarray:
        """The clock the position moves by: time outside "rest" segments (t clamped at 0)."""
        t = np.maximum(t, 0.0)
        cyc = self._prog.cycle
        if math.isinf(self._cycle_s):
            return np.zeros_like(t) if cyc[0][0] == "rest" else t
        c = np.floor(t / self._cycle_s)
        w = t - c * self._cycle_s
        m = c * self._moving_per_cycle
        for j, (kind, dur) in enumerate(cyc):
            if kind != "rest":
                m = m + np.clip(w - self._cum[j], 0.0, dur)
        return m

    def _path(self, m: np.ndarray) -> np.ndarray:
        """Position (N, 3), m, NED, at motion time m."""
        out = np.empty((m.shape[0], 3))
        if self._prog.carried:
            tp = m - _CARRIED_FIRST_S  # 0 at the first pass
            out[:, 0] = _CARRIED_X_M * np.sin(2.0 * math.pi * tp / _CARRIED_X_PERIOD_S)
            out[:, 1] = _CARRIED_Y_M - _CARRIED_Y_SWING_M * np.cos(2.0 * math.pi * tp / _CARRIED_Y_PERIOD_S)
            out[:, 2] = _CARRIED_Z_SWING_M * np.sin(2.0 * math.pi * m / _CARRIED_Z_PERIOD_S + self._carried_phase)
            return out
        for ax in range(3):
            out[:, ax] = _sines(m, np.array(_WANDER_AMP_M), self._wander_k[ax] / _WANDER_PERIOD_S, self._wander_phase[ax])[0]
        return out

    def _position(self, t: np.ndarray) -> np.ndarray:
        if not self._has_position:
            return np.zeros((t.shape[0], 3))
        return self._path(self._motion_time(t))

    def _room_raw(self, pos: np.ndarray) -> np.ndarray:
        """The room's three smooth scalar fields (N, 3) at positions pos."""
        arg = np.einsum("ftk,nk->nft", self._room_kv, pos) + self._room_phase[None, :, :]
        return np.sin(arg).sum(axis=2)

    def _ambient_world(self, pos: np.ndarray) -> np.ndarray:
        """Undisturbed field (N, 3) at positions pos: the Earth field, varied by the room."""
        if not self._room:
            return np.broadcast_to(self._m_world, (pos.shape[0], 3))
        s = self.settings
        raw = self._room_raw(pos) - self._room_mid
        strength = float(s.field_strength_uT) * (1.0 + s.room_field_variation * raw[:, 0] / self._room_half)
        tilt = math.radians(s.room_field_direction_deg) / self._room_tilt * (raw[:, 1:] @ self._room_axes)  # (N, 3)
        a = np.linalg.norm(tilt, axis=1)
        # rotation of m_hat by the rotation vector tilt (perpendicular to it): Rodrigues
        direction = np.cos(a)[:, None] * self._m_hat + np.sinc(a / math.pi)[:, None] * np.cross(tilt, self._m_hat)
        return strength[:, None] * direction

    # -- magnetometer delay ------------------------------------------------------------------
    def _delayed_attitude(self, idx: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Attitude at t - mag_delay_s for samples idx (attitudes q), by slerp between the
        bracketing samples (before t = 0: the initial attitude)."""
        d = self._delay
        Q = np.concatenate([self._q_hist, q])
        base = int(idx[0]) - self._q_hist.shape[0]
        u = np.maximum(idx - d, 0.0)
        j = np.floor(u).astype(np.int64)
        frac = u - j
        qa, qb = Q[j - base], Q[np.minimum(j + 1, idx) - base]
        rel = _qlog(_qmul(qa * _CONJ, qb))
        self._q_hist = Q[-(math.ceil(d) + 1) :].copy()
        return _qnormalize(_qmul(qa, _qexp(frac[:, None] * rel)))

    # -- taps --------------------------------------------------------------------------------
    def _tap(self, k: int) -> tuple[float, np.ndarray, np.ndarray]:
        """Tap k: start time, specific-force peak vector (body), gyro kick peak vector."""
        if k not in self._tap_cache:
            s = self.settings
            rng = np.random.default_rng([s.seed, 6001, k])
            start = (k + 0.5 + rng.uniform(-0.25, 0.25)) * float(s.tap_interval_s)
            a, g = rng.standard_normal(3), rng.standard_normal(3)
            if len(self._tap_cache) > 64:
                self._tap_cache.clear()
            self._tap_cache[k] = (start, s.tap_peak_m_s2 * a / np.linalg.norm(a), s.tap_gyro_kick_rad_s * g / np.linalg.norm(g))
        return self._tap_cache[k]

    def _taps(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Tap specific force (N, 3), gyro kick (N, 3) and the in-a-tap mask (N,)."""
        acc, kick = np.zeros((t.shape[0], 3)), np.zeros((t.shape[0], 3))
        on = np.zeros(t.shape[0], dtype=bool)
        T = self.settings.tap_interval_s
        if T is None or t.shape[0] == 0:
            return acc, kick, on
        for k in range(max(0, math.floor(t[0] / T) - 1), math.floor(t[-1] / T) + 1):
            start, a, g = self._tap(k)
            tau = t - start
            sel = (tau >= 0.0) & (tau <= _TAP_DURATION_S)
            if np.any(sel):
                pulse = np.sin(math.pi * tau[sel] / _TAP_DURATION_S)[:, None]
                acc[sel] += pulse * a
                kick[sel] += pulse * g
                on |= sel
        return acc, kick, on

    # -- noise ---------------------------------------------------------------------------
    def _noise(self, i0: int, n: int, realism: bool = False) -> np.ndarray:
        """Standard normal draws (n, streams) for samples i0..i0+n-1, independent of chunking
        (the realism terms draw from a second generator so the first is unchanged by them)."""
        streams, tag = (_N_STREAMS_REALISM, 0xB10D) if realism else (_N_STREAMS, 0xB10C)
        out = np.empty((n, streams))
        b0, b1 = i0 // _NOISE_BLOCK, (i0 + n - 1) // _NOISE_BLOCK
        for b in range(b0, b1 + 1):
            cached = self._noise_cache.get(tag)
            if cached is not None and cached[0] == b:
                z = cached[1]
            else:
                z = np.random.default_rng([self.settings.seed, tag, b]).standard_normal((_NOISE_BLOCK, streams))
                self._noise_cache[tag] = (b, z)
            lo, hi = max(i0, b * _NOISE_BLOCK), min(i0 + n, (b + 1) * _NOISE_BLOCK)
            out[lo - i0 : hi - i0] = z[lo - b * _NOISE_BLOCK : hi - b * _NOISE_BLOCK]
        return out

    # -- one block inside one segment ----------------------------------------------------
    def _block(self, i0: int, n: int) -> dict[str, np.ndarray]:
        s, r, S, seg = self.settings, self._rate, self._sub, self._seg
        t0_seg = seg.start / r
        # attitude: exact exponential-map integration at h = 1 / (rate S), midpoint rate
        k = np.arange(n * S)
        tau_mid = (i0 + (k + 0.5) / S) / r - t0_seg
        idx = np.arange(i0, i0 + n)
        t = idx / r
        tau = t - t0_seg
        w_all = self._omega(np.concatenate([tau_mid, tau]))  # one evaluation: midpoints, then samples
        dq = _qexp(w_all[: n * S] * (1.0 / (r * S)))
        P = _prefix_qmul(dq)
        q0 = self._q
        q = np.empty((n, 4))
        q[0] = q0
        if n > 1:
            q[1:] = _qmul(q0[None, :], P[S - 1 : (n - 1) * S : S])
        q = _qnormalize(q)
        self._q = _qnormalize(_qmul(q0, P[-1]))
        # the gyro measures the mean rate over the sample interval ending at each sample
        # (as IMUs with internal filtering and decimation do): the rotation vector of the
        # attitude change over that interval times the rate
        prev = np.empty((n, 4))
        prev[0] = self._q_prev_sample if self._q_prev_sample is not None else q0
        prev[1:] = q[:-1]
        omega = _qlog(_qmul(prev * _CONJ, q)) * r
        if self._q_prev_sample is None:
            omega[0] = w_all[n * S]  # the very first sample: no interval before it
        self._q_prev_sample = q[-1].copy()

        R = _rotmats(q)
        z = self._noise(i0, n)

        temp = s.temp_start_C + self._ramp_C_per_s * t
        dT = (temp - 25.0)[:, None]
        walk = self._walk + np.cumsum(self._sig_walk * z[:, 9:12], axis=0)
        self._walk = walk[-1].copy()
        bias = np.array(s.gyro_bias_rad_s) + np.array(s.gyro_bias_tempco_rad_s_per_C) * dT + walk
        zr = self._noise(i0, n, realism=True) if self._realism_noise else None
        if self._gm_sigma > 0.0:
            u = self._gm_sigma * math.sqrt(1.0 - self._gm_phi**2) * zr[:, 0:3]
            if i0 == 0:
                u[0] = self._gm_sigma * zr[0, 0:3]  # start in the stationary distribution
            gm = _ar1(self._gm, self._gm_phi, u)
            self._gm = gm[-1].copy()
            bias = bias + gm
        gyro = (omega @ self._K_gyro.T if self._scaled_gyro else omega) + bias + self._sig_gyro * z[:, 0:3]

        a_world = self._accel_world(tau, q)
        f_true = _to_body(R, a_world - self._g_world) + self._vibration_scale(tau)[:, None] * z[:, 12:15]
        if self._vibrating:
            amp = float(s.vibration_m_s2)
            sine = amp * np.sin(2.0 * math.pi * s.vibration_hz * t[:, None] + self._vib_phase)
            f_true = f_true + sine + (amp / math.sqrt(2.0)) * zr[:, 3:6]
            gyro = gyro + s.vibration_gyro_rad_s_per_m_s2 * (sine + (amp / math.sqrt(2.0)) * zr[:, 6:9])
        tap_acc, tap_kick, tapping = self._taps(t)
        if s.tap_interval_s is not None:
            f_true = f_true + tap_acc
            gyro = gyro + tap_kick
        accel = (f_true @ self._K_acc.T if self._scaled_acc else f_true) + self._sig_acc * z[:, 3:6]

        hard = self._b0 + np.array(s.hard_iron_tempco_uT_per_C) * dT
        if self._prog.attached_at_s is not None:
            on = idx >= round(self._prog.attached_at_s * r)
            if self._prog.attached_until_s is not None:
                on &= idx < round(self._prog.attached_until_s * r)
            hard = hard + on[:, None] * np.array(_ATTACHED_MAGNET_UT)
        pos = self._position(t)
        ambient = self._ambient_world(pos)
        dist_w, window = self._disturbance_world(t, pos)
        if self._delay > 0.0:
            # the reading shows the field as the body was mag_delay_s ago (attitude and place)
            t_d = t - s.mag_delay_s
            pos_d = self._position(t_d)
            field_body = _to_body(_rotmats(self._delayed_attitude(idx, q)), self._ambient_world(pos_d) + self._disturbance_world(t_d, pos_d)[0])
        else:
            field_body = _to_body(R, ambient + dist_w)
        mag = field_body @ self._Cinv.T + hard + self._sig_mag * z[:, 6:9]
        if self._dec > 1:
            mag[idx % self._dec != 0] = np.nan
        disturbed = np.linalg.norm(dist_w, axis=1) > _DISTURBED_THRESHOLD_UT
        if s.gyro_range_rad_s is not None:
            gyro = np.clip(gyro, -s.gyro_range_rad_s, s.gyro_range_rad_s)
        gyro = _quantise(gyro, s.gyro_lsb_rad_s)
        accel = _quantise(accel, s.accel_lsb_m_s2)
        mag = _quantise(mag, s.mag_lsb_uT)

        phase = np.full(n, _PHASE_CODE[seg.kind], dtype=np.int8)
        if seg.kind == "tumble":
            phase[window] = 5
        return {
            "t_s": t,
            "gyro_rad_s": gyro,
            "accel_m_s2": accel,
            "mag_uT": mag,
            "temp_C": temp,
            "quat_true": q,
            "gyro_bias_true": bias,
            "hard_iron_true_uT": hard,
            "mag_disturbed_true": disturbed,
            "phase": phase,
            "gyro_true_rad_s": omega,
            "accel_true_m_s2": f_true,
            "position_m": pos,
            "ambient_field_world_uT": np.array(ambient),
            "disturbance_world_uT": dist_w,
            "tap_true": tapping,
        }

    @staticmethod
    def _empty() -> dict[str, np.ndarray]:
        v3 = np.zeros((0, 3))
        return {
            "t_s": np.zeros(0),
            "gyro_rad_s": v3,
            "accel_m_s2": v3.copy(),
            "mag_uT": v3.copy(),
            "temp_C": np.zeros(0),
            "quat_true": np.zeros((0, 4)),
            "gyro_bias_true": v3.copy(),
            "hard_iron_true_uT": v3.copy(),
            "mag_disturbed_true": np.zeros(0, dtype=bool),
            "phase": np.zeros(0, dtype=np.int8),
            "gyro_true_rad_s": v3.copy(),
            "accel_true_m_s2": v3.copy(),
            "position_m": v3.copy(),
            "ambient_field_world_uT": v3.copy(),
            "disturbance_world_uT": v3.copy(),
            "tap_true": np.zeros(0, dtype=bool),
        }


def simulate(settings: SimSettings, duration_s: float) -> SimChunk:
    """``round(duration_s * rate_hz)`` samples from a fresh :class:`Simulator`."""
    d = _finite("duration_s", duration_s, 0.0)
    return Simulator(settings).generate(int(round(d * settings.rate_hz)))

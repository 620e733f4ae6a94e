"""The simulator's settings (units in the names), validated on construction.

The model the fields parametrise is described in :mod:`drivers.sim.trajectory` (motion),
:mod:`drivers.sim.sensor_errors` (readings) and :mod:`drivers.sim.disturbances` (field,
magnets, vibration, taps).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from drivers.sim.sensor_errors import TEMPCO_RANGE_C, TempcoTables, response
from drivers.sim.trajectory import SCENARIOS

__all__ = ["SimSettings", "TEMPCO_RANGE_C"]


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


def _tempco_table(name: str, v) -> tuple[tuple[float, float, float], ...]:
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be 12 rows of 3 numbers (c1, c2, c3), got {v!r}") from exc
    if a.shape != (12, 3) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be 12 rows of 3 finite numbers (c1, c2, c3), got shape {a.shape}")
    return tuple(tuple(float(x) for x in row) for row in a)  # type: ignore[misc]


def finite(name: str, x, lo: float | None = None, hi: float | None = None, lo_open: bool = False) -> float:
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
            0.05 C/s when this is 0, "temp_sweep" 0.02 C/s).
        hard_iron_tempco_uT_per_C: ``b(T) = b + tempco (T - 25)``.
        gyro_bias_tempco_rad_s_per_C: ``b_g(T) = b_g + tempco (T - 25)``.
        gravity_m_s2: gravity magnitude.
        drive_vibration_m_s2: rms of the white vibration added to the specific force
            while driving (part of the true motion; 0 switches it off).

    Realism options (all off by default; :meth:`with_realism` switches them on at typical
    MEMS values; formulas in :mod:`drivers.sim.sensor_errors` and
    :mod:`drivers.sim.disturbances`):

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
            The position is a slow wander of about 1 m (:class:`drivers.sim.trajectory.Path`).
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

    Temperature dependence of every coefficient (all off by default;
    :meth:`with_temperature_dependence` switches it on at typical MEMS values; formulas in
    :mod:`drivers.sim.sensor_errors`):

    Attributes:
        accel_bias_m_s2: accelerometer bias at 25 C, m/s^2 (reading ``K f + bias``).
        gyro_tempco: None, or 12 rows ``(c1, c2, c3)``, one per parameter of the gyro's
            :class:`calib.linear.LinearSensorModel` in its :meth:`params` order (the 6
            off-diagonals of ``A`` in :data:`calib.linear.OFFDIAG_INDEX` order, rad; the 3
            scale factors ``s``; the 3 biases, rad/s): the parameter is
            ``p(T) = p0 + c1 dT + c2 dT^2 + c3 dT^3``, ``dT = T - 25 C``, units of the
            parameter per C, C^2, C^3. ``p0`` is the value set by the other fields
            (misalignment, ``1 +`` scale error, ``gyro_bias_rad_s``); the bias keeps
            ``gyro_bias_tempco_rad_s_per_C`` too (the two slopes add).
        accel_tempco: as ``gyro_tempco``, accelerometer (biases in m/s^2).
        mag_tempco: None, or 12 rows ``(c1, c2, c3)`` for the parameters of ``M = C (H - b)``
            in :meth:`calib.model.HardSoftIron.params` order (C row-major, then b in uT);
            the C rows must keep C symmetric (entry ij equal to ji). The hard iron keeps
            ``hard_iron_tempco_uT_per_C`` too (the slopes add).

    The cubic terms are evaluated with ``T`` clamped to :data:`TEMPCO_RANGE_C` (-40 to
    85 C: outside it they hold their end values), and must give a valid model over it
    (scale factors above 0.5, misalignment within +-0.1 rad, C positive definite);
    otherwise ValueError.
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
    # temperature dependence of every coefficient (off by default, see with_temperature_dependence)
    accel_bias_m_s2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gyro_tempco: tuple[tuple[float, float, float], ...] | None = None
    accel_tempco: tuple[tuple[float, float, float], ...] | None = None
    mag_tempco: tuple[tuple[float, float, float], ...] | None = None

    def __post_init__(self) -> None:
        finite("rate_hz", self.rate_hz, 1.0, 10_000.0)
        if self.mag_rate_hz is not None:
            finite("mag_rate_hz", self.mag_rate_hz, 0.0, float(self.rate_hz), lo_open=True)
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
        finite("field_strength_uT", self.field_strength_uT, 0.0, 1000.0, lo_open=True)
        finite("dip_deg", self.dip_deg, -90.0, 90.0)
        finite("declination_deg", self.declination_deg, -180.0, 180.0)
        for name in (
            "gyro_noise_rad_s_sqrt_hz",
            "gyro_bias_walk_rad_s2_sqrt_hz",
            "accel_noise_m_s2_sqrt_hz",
            "mag_noise_uT_sqrt_hz",
            "drive_vibration_m_s2",
        ):
            finite(name, getattr(self, name), 0.0)
        finite("temp_start_C", self.temp_start_C, -100.0, 200.0)
        finite("temp_ramp_C_per_s", self.temp_ramp_C_per_s, -10.0, 10.0)
        finite("gravity_m_s2", self.gravity_m_s2, 0.0, 100.0, lo_open=True)
        for name in ("gyro_scale_error", "accel_scale_error"):
            object.__setattr__(self, name, _vecn(name, getattr(self, name), 3, bound=0.5))
        for name in ("gyro_misalignment_rad", "accel_misalignment_rad"):
            object.__setattr__(self, name, _vecn(name, getattr(self, name), 6, bound=0.1))
        finite("gyro_bias_instability_rad_s", self.gyro_bias_instability_rad_s, 0.0, 1.0)
        finite("gyro_bias_corr_time_s", self.gyro_bias_corr_time_s, 0.0, 1e7, lo_open=True)
        finite("mag_delay_s", self.mag_delay_s, 0.0, 1.0)
        for name in ("gyro_lsb_rad_s", "accel_lsb_m_s2", "mag_lsb_uT"):
            finite(name, getattr(self, name), 0.0, 100.0)
        if self.gyro_range_rad_s is not None:
            finite("gyro_range_rad_s", self.gyro_range_rad_s, 0.0, 1000.0, lo_open=True)
        finite("room_field_variation", self.room_field_variation, 0.0, 0.5)
        finite("room_field_direction_deg", self.room_field_direction_deg, 0.0, 45.0)
        finite("vibration_m_s2", self.vibration_m_s2, 0.0, 100.0)
        finite("vibration_hz", self.vibration_hz, 0.0, 100_000.0, lo_open=True)
        finite("vibration_gyro_rad_s_per_m_s2", self.vibration_gyro_rad_s_per_m_s2, 0.0, 1.0)
        if self.tap_interval_s is not None:
            finite("tap_interval_s", self.tap_interval_s, 0.1, 1e6)
        finite("tap_peak_m_s2", self.tap_peak_m_s2, 0.0, 2000.0)
        finite("tap_gyro_kick_rad_s", self.tap_gyro_kick_rad_s, 0.0, 100.0)
        object.__setattr__(self, "accel_bias_m_s2", _vecn("accel_bias_m_s2", self.accel_bias_m_s2, 3, bound=100.0))
        for name in ("gyro_tempco", "accel_tempco", "mag_tempco"):
            v = getattr(self, name)
            if v is not None:
                object.__setattr__(self, name, _tempco_table(name, v))
        if any(getattr(self, n) is not None for n in ("gyro_tempco", "accel_tempco", "mag_tempco")):
            TempcoTables(self).check(self)  # valid models over TEMPCO_RANGE_C (ValueError)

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

    def with_temperature_dependence(self) -> "SimSettings":
        """The same settings with a cubic temperature dependence of every coefficient of
        every sensor, at typical consumer-MEMS magnitudes (over 5-45 C):

        * gyro: bias slopes (3, -2, 1.5) x 1e-5 rad/s/C (0.1-0.2 deg/s over 20 C) with
          curvature; scale factors 80-120 ppm/C; misalignment 1-2e-5 rad/C;
        * accelerometer: bias 0.6-1 mm/s^2/C with curvature (about 0.02-0.04 m/s^2 over
          20 C); scale factors 40-60 ppm/C; misalignment 1e-5 rad/C;
        * magnetometer: hard iron 0.2-0.4 uT/C in total (with the default linear
          tempco) plus curvature; soft iron diagonal 3-5e-4 /C, off-diagonals 1e-4 /C.

        Every other field is kept (the base values at 25 C come from them).
        """
        gyro = ((2e-5, 1e-7, -2e-9), (-1e-5, 0.0, 1e-9), (1.5e-5, -1e-7, 0.0), (1e-5, 1e-7, 0.0), (-1e-5, 0.0, 0.0),
                (2e-5, -1e-7, 1e-9),  # misalignment, rad
                (1e-4, 2e-6, -2e-8), (-8e-5, 1e-6, 1e-8), (1.2e-4, -1e-6, -1e-8),  # scale
                (3e-5, 4e-7, -1e-8), (-2e-5, -3e-7, 8e-9), (1.5e-5, 5e-7, -5e-9))  # bias, rad/s
        accel = ((1e-5, 0.0, 0.0), (-1e-5, 1e-7, 0.0), (1e-5, 0.0, -1e-9), (-1e-5, 0.0, 0.0), (1e-5, -1e-7, 0.0),
                 (1e-5, 0.0, 1e-9),
                 (5e-5, 1e-6, -1e-8), (-4e-5, -1e-6, 1e-8), (6e-5, 5e-7, -5e-9),
                 (1e-3, 2e-5, -5e-7), (-6e-4, -2e-5, 4e-7), (8e-4, 1.5e-5, -3e-7))  # m/s^2
        c_diag, c_off = (5e-4, 5e-6, -1e-7), (1e-4, -2e-6, 0.0)
        c_diag2, c_off2 = (-3e-4, 4e-6, 1e-7), (-1e-4, 1e-6, 0.0)
        mag = (c_diag, c_off, c_off2,
               c_off, c_diag2, (5e-5, 0.0, 0.0),
               c_off2, (5e-5, 0.0, 0.0), (4e-4, -3e-6, 0.0),
               (0.25, 4e-3, -1e-4), (-0.3, -3e-3, 8e-5), (0.2, 5e-3, -5e-5))  # uT
        return replace(self, accel_bias_m_s2=(0.05, -0.08, 0.12) if not any(self.accel_bias_m_s2) else self.accel_bias_m_s2,
                       gyro_tempco=gyro, accel_tempco=accel, mag_tempco=mag)

    @property
    def gyro_response(self) -> np.ndarray:
        """(3, 3) ``K`` of the gyro reading ``K omega + bias``: ``diag(1 + scale error) A^-1``."""
        return response(self.gyro_scale_error, self.gyro_misalignment_rad)

    @property
    def accel_response(self) -> np.ndarray:
        """(3, 3) ``K`` of the accelerometer reading ``K f``, as :attr:`gyro_response`."""
        return response(self.accel_scale_error, self.accel_misalignment_rad)

    @property
    def mag_decimation(self) -> int:
        """1 when every sample has a magnetometer reading, else the sample interval."""
        return 1 if self.mag_rate_hz is None else int(round(self.rate_hz / self.mag_rate_hz))

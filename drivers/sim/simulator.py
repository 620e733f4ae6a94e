"""IMU simulator with known ground truth (gyro, accel, magnetometer, temperature).

Pure numpy: no clock, no I/O.  The trajectory is a deterministic function of the seed
and the sample index, so ``generate(a)`` followed by ``generate(b)`` gives the same
samples as ``generate(a + b)`` (to floating-point rounding of the attitude integration)
and a :class:`Simulator` can stream forever (the ``sim://`` device).

The model, one module per part (formulas in their docstrings):

* :mod:`drivers.sim.trajectory`: the scenarios, the true attitude and rate (exact
  exponential-map integration of a smooth rate), the specific force, the position.
* :mod:`drivers.sim.sensor_errors`: biases, temperature, noise, hard/soft iron, scale
  and misalignment, Gauss-Markov bias instability, magnetometer delay and rate,
  clipping and quantisation; the per-block random numbers.
* :mod:`drivers.sim.disturbances`: the Earth and room field, world-fixed and
  sensor-fixed magnets, vibration, taps.
* :mod:`drivers.sim.settings`: :class:`SimSettings`.

Gyro readings in order: ``clip(K omega + b_g + b_GM + noise + vibration + kick)``, then
quantised; accelerometer: ``K f + noise``, quantised; magnetometer:
``C^-1 R^T (ambient + disturbance) + b + noise``, quantised.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from calib.model import HardSoftIron
from ahrs.quat import quat_to_rotmat_array, rotmat_transpose_apply
from drivers.sim.disturbances import DISTURBED_THRESHOLD_UT, Magnets, RoomField, Taps, Vibration, earth_field_world, room_field_on
from drivers.sim.sensor_errors import Noise, SensorErrors, TrueModels
from drivers.sim.settings import SimSettings, finite
from drivers.sim.trajectory import PHASE_CODE, PHASES, PROGRAMS, SCENARIOS, Path, Trajectory

__all__ = ["SimSettings", "SimChunk", "Simulator", "simulate", "PHASES", "SCENARIOS"]

_MAX_SUBSTEPS_PER_BLOCK = 1 << 16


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
        soft_iron_C_true: (3, 3) compensation matrix C at 25 C (with ``mag_tempco``, C at
            temperature T is ``true_models.mag.at(T).C``; :meth:`true_calibration` uses it).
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
            scale and misalignment errors) at 25 C; ``accel_response_true`` likewise for the
            specific force.
        true_models: the exact sensor models as functions of temperature
            (:class:`drivers.sim.sensor_errors.TrueModels`: gyro, accelerometer and
            magnetometer; evaluate them at ``temp_C[i]`` for sample i's truth).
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
    true_models: TrueModels

    def __len__(self) -> int:
        return int(self.t_s.shape[0])

    def true_calibration(self, i: int) -> HardSoftIron:
        """The true ``M = C (H - b)`` calibration at sample ``i`` (C at its temperature)."""
        mag = self.true_models.mag
        C = mag.at(float(self.temp_C[i])).C if mag.depends_on_temperature else self.soft_iron_C_true
        return HardSoftIron(C, self.hard_iron_true_uT[i])

    @staticmethod
    def concatenate(chunks: "list[SimChunk]") -> "SimChunk":
        """One chunk from consecutive chunks of the same simulator."""
        if not chunks:
            raise ValueError("nothing to concatenate")
        per_chunk = {"soft_iron_C_true", "field_world_uT", "gyro_response_true", "accel_response_true", "true_models"}
        kw = {}
        for f in fields(SimChunk):
            if f.name in per_chunk:
                kw[f.name] = getattr(chunks[0], f.name)
            else:
                kw[f.name] = np.concatenate([getattr(c, f.name) for c in chunks], axis=0)
        return SimChunk(**kw)


class Simulator:
    """Streaming IMU simulator; :meth:`generate` continues where the last call stopped."""

    def __init__(self, settings: SimSettings):
        if not isinstance(settings, SimSettings):
            raise TypeError(f"settings must be SimSettings, got {type(settings).__name__}")
        s = settings
        self.settings = s
        prog = PROGRAMS[s.scenario]
        self._rate = float(s.rate_hz)
        self._traj = Trajectory(prog, s.seed, self._rate, s.gravity_m_s2, s.drive_vibration_m_s2)
        self._sub = self._traj.sub
        self._errors = SensorErrors(s)
        self._noise = Noise(s.seed)
        self._m_world = earth_field_world(s)
        # one generator, drawn from in this order: vibration phases, path, carried dipole, room field
        rng = np.random.default_rng([s.seed, 5001])
        self._vibration = Vibration(s, rng)
        self._path = Path(prog, rng, active=room_field_on(s) or prog.carried)
        self._magnets = Magnets(prog, s.seed, self._rate, rng, self._path)
        self._room = RoomField(s, self._m_world, rng, self._path)
        self._taps = Taps(s)
        self._realism_noise = self._errors.uses_realism_noise or self._vibration.active
        self._i = 0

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
            seg = self._traj.segment_at(self._i)
            if self._traj.seg is None or seg.seg_id != self._traj.seg.seg_id:
                self._traj.enter(seg)
            stop = int(min(end, seg.end, self._i + max_block))
            parts.append(self._block(self._i, stop - self._i))
            self._i = stop
        if parts:
            arrays = {k: np.concatenate([p[k] for p in parts], axis=0) for k in parts[0]}
        else:
            arrays = self._empty()
        e = self._errors
        return SimChunk(soft_iron_C_true=e.C.copy(), field_world_uT=self._m_world.copy(),
                        gyro_response_true=e.K_gyro.copy(), accel_response_true=e.K_acc.copy(),
                        true_models=e.true_models, **arrays)

    # -- one block inside one segment ----------------------------------------------------
    def _block(self, i0: int, n: int) -> dict[str, np.ndarray]:
        s, e, seg = self.settings, self._errors, self._traj.seg
        idx, t, tau, q, omega = self._traj.attitude(i0, n)
        R = quat_to_rotmat_array(q)
        z = self._noise.draws(i0, n)

        temp = e.temperature(t)
        dT = (temp - 25.0)[:, None]
        zr = self._noise.draws(i0, n, realism=True) if self._realism_noise else None
        bias = e.gyro_bias(i0, dT, z, zr)
        gyro = e.gyro(omega, bias, z, dT)

        f_true = self._traj.specific_force(tau, q, R, z[:, 12:15])
        f_true, gyro = self._vibration.apply(t, f_true, gyro, zr)
        tap_acc, tap_kick, tapping = self._taps(t)
        if s.tap_interval_s is not None:
            f_true = f_true + tap_acc
            gyro = gyro + tap_kick
        accel = e.accel(f_true, z, dT)

        hard = self._magnets.sensor_fixed(e.hard_iron(dT), idx)
        pos = self._path.position(t)
        ambient = self._room.ambient(pos)
        dist_w, window = self._magnets.world(t, pos)
        if e.mag_delayed:
            # the reading shows the field as the body was mag_delay_s ago (attitude and place)
            t_d = t - s.mag_delay_s
            pos_d = self._path.position(t_d)
            R_d = quat_to_rotmat_array(e.delayed_attitude(idx, q))
            field_body = rotmat_transpose_apply(R_d, self._room.ambient(pos_d) + self._magnets.world(t_d, pos_d)[0])
        else:
            field_body = rotmat_transpose_apply(R, ambient + dist_w)
        mag = e.mag(field_body, hard, z, idx, dT)
        disturbed = np.linalg.norm(dist_w, axis=1) > DISTURBED_THRESHOLD_UT
        gyro, accel, mag = e.digitise(gyro, accel, mag)

        phase = np.full(n, PHASE_CODE[seg.kind], dtype=np.int8)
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
    d = finite("duration_s", duration_s, 0.0)
    return Simulator(settings).generate(int(round(d * settings.rate_hz)))

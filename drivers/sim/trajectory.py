"""The simulator's scenarios and motion: attitude, angular rate, specific force, position.

* Attitude: body (FRD) to true-north NED, Hamilton ``[w, x, y, z]`` (see
  :mod:`ahrs.quat`).  The body angular rate ``omega(t)`` of every scenario is a smooth
  function of time (sums of sinusoids with seeded random phases, faded in and out with
  a C2 smootherstep envelope); the attitude is its exact integral by the exponential
  map at a fine step ``h <= 1 ms`` with the rate taken at the midpoint of each step:
  ``q(t + h) = q(t) * exp(omega(t + h/2) h)`` (Sola 2017, arXiv:1711.02508, sec. 4.6).
  The products are evaluated as a vectorised prefix product (Hillis-Steele scan).
* True rate of sample i: the mean rate over the interval ending at it,
  ``log(q_{i-1}^-1 q_i) * rate_hz`` (what an IMU with internal filtering and decimation
  delivers; sample 0 has no interval and reads ``omega(0)``).
* Specific force (accelerometer truth): ``f_body = R^T (a_world - g_world)`` with
  ``g_world = [0, 0, +g]`` (gravity points down in NED); at rest ``f = R^T [0, 0, -g]``;
  while driving plus white vibration of rms ``drive_vibration_m_s2`` (part of the true
  motion).
* Position ``p(t)`` (truth ``SimChunk.position_m``, metres NED), used only by the
  magnetic field (its accelerations, below 0.05 m/s^2, are not in the specific force):
  the room wander ``p_i = sum_j a_j sin(2 pi k_ij m / 600 s + phi_ij)``, ``a = (0.3,
  0.2) m``, seeded ``k`` in 10..30 (periods 20-60 s, about 1 m extent, repeats every
  600 s), or the ``carried_past_magnet`` path ``p = (2 sin(2 pi (m - 20) / 80), 0.55 -
  0.2 cos(2 pi (m - 20) / 160), 0.1 sin(2 pi m / 200 + phi))`` m.  ``m`` is the motion
  clock: time spent outside "rest" segments (the position holds still at rest).

Each scenario is a :class:`Program`: a cycle of motion segments, the initial attitude and
the scenario's magnets (their fields are in :mod:`drivers.sim.disturbances`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ahrs.quat import (
    euler_deg_to_quat,
    quat_conj,
    quat_conj_array,
    quat_exp_array,
    quat_log_array,
    quat_mul,
    quat_mul_array,
    quat_normalize,
    quat_normalize_array,
    quat_prefix_mul,
    quat_to_euler_deg,
    quat_to_rotvec,
    quat_yaw_array,
    rotmat_transpose_apply,
)

__all__ = ["PHASES", "SCENARIOS", "PHASE_CODE", "Program", "PROGRAMS", "Trajectory", "Path", "smoother", "sines"]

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
    "tumble_then_drive": "60 s tumble (a calibration dance), then drive (mostly yaw) for the rest of the run",
    "carried_past_magnet": "tumble while carried back and forth past a world-fixed dipole (closest every 40 s from 20 s, a few to ~30 uT)",
    "temp_sweep": "calibration sweep, a repeating 108 s program: 12 well-spread static poses (2.5 s turn, 4 s still, "
                  "each) then 30 s of tumble, with temperature rising 0.02 C/s from temp_start_C (unless "
                  "temp_ramp_C_per_s is set): static segments for the gyro, poses for the accelerometer, "
                  "rotation for the magnetometer, at every temperature",
}

#: Phase code of each kind of motion segment.
PHASE_CODE = {"rest": 0, "tumble": 1, "fast_tumble": 1, "drive": 2, "yaw": 3, "level": 4, "to_rest": 4, "to_pose": 4}

_REST_POSE_DEG = (40.0, -5.0, 10.0)  # yaw, pitch, roll of the "rest" scenario
_ATTACHED_MAGNET_AT_S = 60.0
_CLIP_MAGNET_S = (60.0, 120.0)  # the clip_magnet scenario's sensor-fixed magnet: on, off
_FAST_TUMBLE_RATE_SCALE = 7.0  # fast_tumble: rate amplitudes of tumble times this ...
_FAST_TUMBLE_FREQ_SCALE = 1.5  # ... at frequencies times this
# carried_past_magnet: the sensor is carried along x (2 m either side, x = 0 every 40 s
# from 20 s) past a world-fixed dipole at the origin, passing it at y = 0.35, 0.55, 0.75,
# 0.55 m in turn (z wanders +-0.1 m; the path repeats every 800 s)
_CARRIED_X_M, _CARRIED_X_PERIOD_S, _CARRIED_FIRST_S = 2.0, 80.0, 20.0
_CARRIED_Y_M, _CARRIED_Y_SWING_M, _CARRIED_Y_PERIOD_S = 0.55, 0.2, 160.0
_CARRIED_Z_SWING_M, _CARRIED_Z_PERIOD_S = 0.1, 200.0
# room field: the sensor's position wanders (sum of sinusoids of periods 600 s / k, so the
# path repeats every 600 s, about 1 m extent) and the field is a smooth function of it
_WANDER_PERIOD_S = 600.0
_WANDER_AMP_M = (0.3, 0.2)  # per axis: two sinusoids
_WANDER_HARMONICS = (10, 30)  # k drawn from this range: periods 20-60 s
_MAX_STEP_S = 1e-3  # integration step bound

# Program of each scenario: (motion cycle of (kind, duration_s); inf = forever),
# first magnet pass (s) and period (s), initial attitude.
_MIXED_CYCLE = (("tumble", 60.0), ("level", 4.0), ("drive", 26.0), ("to_rest", 3.0), ("rest", 17.0), ("tumble", 20.0))
# temp_sweep: (yaw, pitch, roll) deg of its 12 static poses: the six faces up and down (the
# specific force along +-x, +-y, +-z) and six tilts between them, at varied yaw
SWEEP_POSES_DEG = ((0.0, 0.0, 0.0), (30.0, 0.0, 180.0), (60.0, 0.0, 90.0), (90.0, 0.0, -90.0), (120.0, 90.0, 0.0),
                   (150.0, -90.0, 0.0), (200.0, 45.0, 45.0), (250.0, -45.0, 135.0), (300.0, 35.0, -60.0),
                   (340.0, -30.0, -130.0), (20.0, 60.0, 160.0), (70.0, -55.0, 30.0))
_SWEEP_TURN_S, _SWEEP_HOLD_S, _SWEEP_TUMBLE_S = 2.5, 4.0, 30.0
_SWEEP_CYCLE = tuple(seg for _ in SWEEP_POSES_DEG for seg in (("to_pose", _SWEEP_TURN_S), ("rest", _SWEEP_HOLD_S))) + (
    ("tumble", _SWEEP_TUMBLE_S),)
_SWEEP_POSES = tuple(p for pose in SWEEP_POSES_DEG for p in (pose, None)) + (None,)


@dataclass(frozen=True)
class Program:
    """What a scenario does: its motion cycle, initial attitude and magnets."""

    cycle: tuple[tuple[str, float], ...]
    initial: str  # "random", "level", "rest"
    magnet_first_s: float | None = None
    magnet_period_s: float | None = None
    attached_at_s: float | None = None
    attached_until_s: float | None = None  # None: stays
    carried: bool = False  # carried past a world-fixed dipole (carried_past_magnet)
    poses: tuple = ()  # per cycle entry: the (yaw, pitch, roll) deg a "to_pose" segment turns to, else None

    def cumulative_s(self) -> tuple[np.ndarray, float]:
        """Start of each segment within the cycle, s (one more: the cycle's end), and the
        cycle's length (inf: one segment forever)."""
        cum = np.concatenate([[0.0], np.cumsum([d for _, d in self.cycle])])
        return cum, float(cum[-1])


PROGRAMS: dict[str, Program] = {
    "tumble": Program((("tumble", math.inf),), "random"),
    "drive": Program((("drive", math.inf),), "level"),
    "yaw_only": Program((("yaw", math.inf),), "level"),
    "rest": Program((("rest", math.inf),), "rest"),
    "magnet": Program((("tumble", math.inf),), "random", magnet_first_s=20.0, magnet_period_s=40.0),
    "attached_magnet": Program((("tumble", math.inf),), "random", attached_at_s=_ATTACHED_MAGNET_AT_S),
    "strong_iron": Program((("tumble", math.inf),), "random"),
    "temp_ramp": Program((("tumble", math.inf),), "random"),
    "mixed": Program(_MIXED_CYCLE, "random", magnet_first_s=120.0, magnet_period_s=130.0),
    "fast_tumble": Program((("fast_tumble", math.inf),), "random"),
    "clip_magnet": Program((("tumble", math.inf),), "random", attached_at_s=_CLIP_MAGNET_S[0], attached_until_s=_CLIP_MAGNET_S[1]),
    "carried_past_magnet": Program((("tumble", math.inf),), "random", carried=True),
    "temp_sweep": Program(_SWEEP_CYCLE, "level", poses=_SWEEP_POSES),
    "tumble_then_drive": Program((("tumble", 60.0), ("level", 4.0), ("drive", math.inf)), "random"),
}


# -- smooth envelopes ---------------------------------------------------------------------


def smoother(s: np.ndarray) -> np.ndarray:
    """C2 smootherstep 6s^5 - 15s^4 + 10s^3, clipped to [0, 1]."""
    s = np.clip(s, 0.0, 1.0)
    return s * s * s * (s * (6.0 * s - 15.0) + 10.0)


def smoother_d(s: np.ndarray) -> np.ndarray:
    """d/ds of :func:`smoother` (0 outside [0, 1])."""
    inside = (s > 0.0) & (s < 1.0)
    sc = np.clip(s, 0.0, 1.0)
    return np.where(inside, 30.0 * sc * sc * (sc - 1.0) ** 2, 0.0)


def _envelope(tau: np.ndarray, dur: float, ramp: float) -> tuple[np.ndarray, np.ndarray]:
    """Fade-in over ``ramp`` s at the start and fade-out before ``dur`` (inf: none); value, d/dt."""
    if math.isinf(dur):
        return smoother(tau / ramp), smoother_d(tau / ramp) / ramp
    r = min(ramp, 0.5 * dur) if dur > 0 else ramp
    a, da = smoother(tau / r), smoother_d(tau / r) / r
    b, db = smoother((dur - tau) / r), -smoother_d((dur - tau) / r) / r
    return a * b, da * b + a * db


def sines(tau: np.ndarray, amp: np.ndarray, freq_hz: np.ndarray, phase: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sum of sinusoids and its time derivative; amp/freq/phase (..., K) broadcast over tau."""
    arg = 2.0 * math.pi * freq_hz * tau[:, None] + phase
    return np.sum(amp * np.sin(arg), axis=-1), np.sum(amp * 2.0 * math.pi * freq_hz * np.cos(arg), axis=-1)


# -- segments of the motion program -------------------------------------------------------


@dataclass(frozen=True)
class Segment:
    """One motion segment of the program."""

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


def _segment_params(seed: int, seg: Segment) -> _SegParams:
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


class Trajectory:
    """The true motion of one scenario, sample by sample (stateful: blocks in order)."""

    def __init__(self, program: Program, seed: int, rate_hz: float, gravity_m_s2: float, drive_vibration_m_s2: float):
        self._prog = program
        self._seed = seed
        self._rate = rate_hz
        #: integration substeps per sample
        self.sub = max(1, math.ceil(1.0 / (_MAX_STEP_S * self._rate) - 1e-9))
        self._g_world = np.array([0.0, 0.0, float(gravity_m_s2)])
        self._drive_vibration = drive_vibration_m_s2
        self._cum, self._cycle_s = program.cumulative_s()
        self._q = self._initial_attitude()
        self._q_prev_sample: np.ndarray | None = None
        #: the current segment (None before the first block)
        self.seg: Segment | None = None
        self._seg_params: _SegParams | None = None
        self._seg_q0 = self._q.copy()

    def _initial_attitude(self) -> np.ndarray:
        rng = np.random.default_rng([self._seed, 3])
        if self._prog.initial == "rest":
            return euler_deg_to_quat(*_REST_POSE_DEG)
        if self._prog.initial == "level":
            return euler_deg_to_quat(float(rng.uniform(-180.0, 180.0)), 0.0, 0.0)
        return quat_normalize(rng.standard_normal(4))

    # -- program -------------------------------------------------------------------------
    def segment_at(self, i: int) -> Segment:
        """The motion segment sample ``i`` belongs to."""
        cyc = self._prog.cycle
        if math.isinf(self._cycle_s):
            return Segment(cyc[0][0], 0, math.inf, 0, math.inf)
        c0 = int(i / (self._cycle_s * self._rate))
        for c in (c0 - 1, c0, c0 + 1):
            if c < 0:
                continue
            for j, (kind, _) in enumerate(cyc):
                start, stop = self._boundary(c, j), self._boundary(c, j + 1)
                if start <= i < stop:
                    return Segment(kind, start, stop, c * len(cyc) + j, (stop - start) / self._rate)
        raise RuntimeError(f"no motion segment for sample {i}")  # unreachable

    def _boundary(self, c: int, j: int) -> int:
        """First sample index of segment j of cycle c (j == len(cycle): next cycle's first)."""
        n = len(self._prog.cycle)
        c, j = c + j // n, j % n
        return round((c * self._cycle_s + float(self._cum[j])) * self._rate)

    def enter(self, seg: Segment) -> None:
        """Start segment ``seg`` at the current attitude."""
        self.seg = seg
        self._seg_q0 = self._q.copy()
        p = _segment_params(self._seed, seg)
        if seg.kind in ("level", "to_rest"):
            yaw_deg = quat_to_euler_deg(self._q)[0]
            target = euler_deg_to_quat(yaw_deg, 0.0, 0.0) if seg.kind == "level" else euler_deg_to_quat(yaw_deg, _REST_POSE_DEG[1], _REST_POSE_DEG[2])
            p.rotvec = quat_to_rotvec(quat_mul(quat_conj(self._q), target))
        elif seg.kind == "to_pose":
            target = euler_deg_to_quat(*self._prog.poses[seg.seg_id % len(self._prog.cycle)])
            p.rotvec = quat_to_rotvec(quat_mul(quat_conj(self._q), target))
        self._seg_params = p

    # -- motion --------------------------------------------------------------------------
    def attitude(self, i0: int, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Samples ``i0 .. i0 + n - 1`` of the current segment: their indices, times (s),
        segment times tau (s), true attitudes (n, 4) and true rates (n, 3), the mean over
        the interval ending at each sample; continues the attitude where the last call stopped."""
        r, S, seg = self._rate, self.sub, self.seg
        t0_seg = seg.start / r
        # attitude: exact exponential-map integration at h = 1 / (rate S), midpoint rate
        k = np.arange(n * S)
        tau_mid = (i0 + (k + 0.5) / S) / r - t0_seg
        idx = np.arange(i0, i0 + n)
        t = idx / r
        tau = t - t0_seg
        w_all = self._omega(np.concatenate([tau_mid, tau]))  # one evaluation: midpoints, then samples
        dq = quat_exp_array(w_all[: n * S] * (1.0 / (r * S)))
        P = quat_prefix_mul(dq)
        q0 = self._q
        q = np.empty((n, 4))
        q[0] = q0
        if n > 1:
            q[1:] = quat_mul_array(q0[None, :], P[S - 1 : (n - 1) * S : S])
        q = quat_normalize_array(q)
        self._q = quat_normalize_array(quat_mul_array(q0, P[-1]))
        # the gyro measures the mean rate over the sample interval ending at each sample
        # (as IMUs with internal filtering and decimation do): the rotation vector of the
        # attitude change over that interval times the rate
        prev = np.empty((n, 4))
        prev[0] = self._q_prev_sample if self._q_prev_sample is not None else q0
        prev[1:] = q[:-1]
        omega = quat_log_array(quat_mul_array(quat_conj_array(prev), q)) * r
        if self._q_prev_sample is None:
            omega[0] = w_all[n * S]  # the very first sample: no interval before it
        self._q_prev_sample = q[-1].copy()
        return idx, t, tau, q, omega

    def specific_force(self, tau: np.ndarray, q: np.ndarray, R: np.ndarray, z_vibration: np.ndarray) -> np.ndarray:
        """True specific force (n, 3) in the body at segment times tau (attitudes q, their
        rotation matrices R), with the drive vibration from the standard normals z_vibration (n, 3)."""
        specific_force = rotmat_transpose_apply(R, self._accel_world(tau, q) - self._g_world)
        return specific_force + self._vibration_scale(tau)[:, None] * z_vibration

    def _omega(self, tau: np.ndarray) -> np.ndarray:
        """True body rate (len(tau), 3) in the current segment at segment time tau."""
        seg, p = self.seg, self._seg_params
        out = np.zeros((tau.shape[0], 3))
        if seg.kind in ("tumble", "fast_tumble"):
            env, _ = _envelope(tau, seg.dur_s, 2.0)
            for ax in range(3):
                out[:, ax] = env * sines(tau, p.omega_amp[ax], p.omega_freq[ax], p.omega_phase[ax])[0]
        elif seg.kind == "yaw":
            env, _ = _envelope(tau, seg.dur_s, 2.0)
            out[:, 2] = env * sines(tau, p.omega_amp[0], p.omega_freq[0], p.omega_phase[0])[0]
        elif seg.kind == "drive":
            yaw_rate, th, th_d, ph, ph_d = self._drive_angles(tau)
            # ZYX Euler rates to body rates
            out[:, 0] = ph_d - yaw_rate * np.sin(th)
            out[:, 1] = th_d * np.cos(ph) + yaw_rate * np.cos(th) * np.sin(ph)
            out[:, 2] = -th_d * np.sin(ph) + yaw_rate * np.cos(th) * np.cos(ph)
        elif seg.kind in ("level", "to_rest", "to_pose"):
            rate = smoother_d(tau / seg.dur_s) / seg.dur_s
            out[:] = rate[:, None] * p.rotvec[None, :]
        return out

    def _drive_angles(self, tau: np.ndarray):
        seg, p = self.seg, self._seg_params
        env, env_d = _envelope(tau, seg.dur_s, 5.0)
        r_raw = sines(tau, p.omega_amp[0], p.omega_freq[0], p.omega_phase[0])[0]
        T, T_d = sines(tau, p.omega_amp[1], p.omega_freq[1], p.omega_phase[1])
        P, P_d = sines(tau, p.omega_amp[2], p.omega_freq[2], p.omega_phase[2])
        return env * r_raw, env * T, env_d * T + env * T_d, env * P, env_d * P + env * P_d

    def _accel_world(self, tau: np.ndarray, q: np.ndarray) -> np.ndarray:
        """True linear acceleration in NED (len(tau), 3)."""
        seg, p = self.seg, self._seg_params
        out = np.zeros((tau.shape[0], 3))
        if seg.kind in ("tumble", "fast_tumble"):
            env, _ = _envelope(tau, seg.dur_s, 2.0)
            for ax in range(3):
                out[:, ax] = env * sines(tau, p.acc_amp[ax], p.acc_freq[ax], p.acc_phase[ax])[0]
        elif seg.kind == "drive":
            yaw_rate = self._drive_angles(tau)[0]
            envv, envv_d = _envelope(tau, seg.dur_s, 8.0)
            v_raw, v_raw_d = sines(tau, p.acc_amp[0], p.acc_freq[0], p.acc_phase[0])
            v = envv * v_raw
            a_fwd = envv_d * v_raw + envv * v_raw_d
            a_lat = v * yaw_rate  # centripetal, to the right for a right turn
            psi = quat_yaw_array(q)
            c, s = np.cos(psi), np.sin(psi)
            out[:, 0] = c * a_fwd - s * a_lat
            out[:, 1] = s * a_fwd + c * a_lat
        return out

    def _vibration_scale(self, tau: np.ndarray) -> np.ndarray:
        seg = self.seg
        if seg.kind != "drive" or self._drive_vibration == 0.0:
            return np.zeros(tau.shape[0])
        return self._drive_vibration * _envelope(tau, seg.dur_s, 8.0)[0]


class Path:
    """The sensor's position (m, NED) that the magnetic field depends on: the room wander,
    or the ``carried_past_magnet`` path, as a function of the motion clock.

    Draws its seeded parameters from ``rng`` (the carried path's phase, or the wander's
    harmonics and phases)."""

    def __init__(self, program: Program, rng: np.random.Generator, active: bool):
        self._prog = program
        #: False: :meth:`position` is zero (neither a room field nor the carried path)
        self.active = active
        self._cum, self._cycle_s = program.cumulative_s()
        self._moving_per_cycle = sum(d for kind, d in program.cycle if kind != "rest")
        if program.carried:
            self._carried_phase = float(rng.uniform(0.0, 2.0 * math.pi))
        else:
            # per axis two sinusoids of periods 600 s / k
            self._wander_k = rng.integers(_WANDER_HARMONICS[0], _WANDER_HARMONICS[1] + 1, size=(3, 2))
            self._wander_phase = rng.uniform(0.0, 2.0 * math.pi, size=(3, 2))

    def motion_time(self, t: np.ndarray) -> np.ndarray:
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

    def at(self, m: np.ndarray) -> np.ndarray:
        """Position (N, 3), m, NED, at motion time m."""
        out = np.empty((m.shape[0], 3))
        if self._prog.carried:
            tp = m - _CARRIED_FIRST_S  # 0 at the first pass
            out[:, 0] = _CARRIED_X_M * np.sin(2.0 * math.pi * tp / _CARRIED_X_PERIOD_S)
            out[:, 1] = _CARRIED_Y_M - _CARRIED_Y_SWING_M * np.cos(2.0 * math.pi * tp / _CARRIED_Y_PERIOD_S)
            out[:, 2] = _CARRIED_Z_SWING_M * np.sin(2.0 * math.pi * m / _CARRIED_Z_PERIOD_S + self._carried_phase)
            return out
        for ax in range(3):
            out[:, ax] = sines(m, np.array(_WANDER_AMP_M), self._wander_k[ax] / _WANDER_PERIOD_S, self._wander_phase[ax])[0]
        return out

    def position(self, t: np.ndarray) -> np.ndarray:
        """Position (N, 3) at times t (zero when not :attr:`active`)."""
        if not self.active:
            return np.zeros((t.shape[0], 3))
        return self.at(self.motion_time(t))

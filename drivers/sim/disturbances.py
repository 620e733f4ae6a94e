"""The simulator's environment: the Earth and room field, magnets, vibration and taps.

* Earth field: ``m_world = F [cos I cos D, cos I sin D, sin I]`` (NED; I = dip,
  positive down; D = declination, positive east).
* Room field: ``m_world(p) = F (1 + v s_0(p)) exp([delta(p)]x) m_hat`` with ``delta(p)
  = theta (s_1(p) u_1 + s_2(p) u_2) / max|(s_1, s_2)|`` (``u_1, u_2`` perpendicular to
  ``m_hat``, so the direction is off by ``|delta|``), where each ``s_i`` is a sum of
  three plane waves ``sin(k . p + phi)`` of wavelength 4 m, centred and scaled over the
  path (sampled every 0.25 s over 2400 s) so that the strength spans ``F (1 +- v)``
  (``v = room_field_variation``) and the direction up to ``theta =
  room_field_direction_deg`` along it.  Not a Maxwell field (a low-order smooth model
  of a room's distortion); truth ``SimChunk.ambient_field_world_uT``.  The position
  ``p`` is :class:`drivers.sim.trajectory.Path`.
* External world-fixed disturbance ``d_body = R^T d_world``: a point dipole (Jackson,
  Classical Electrodynamics, eq. 5.56: ``B = k (3 (m.r) r - m) / |r|^3``).  ``magnet``,
  ``mixed``: seeded passes (~40 uT peak, tapered to zero at +-5 s of closest approach);
  ``carried_past_magnet``: a dipole at the origin, its moment scaled to 30 uT at the
  closest point of the path.  Truth ``SimChunk.disturbance_world_uT``, flagged above 2 uT.
* Sensor-fixed magnets (``attached_magnet``, ``clip_magnet``): an extra hard iron of
  (25, -15, 10) uT while on.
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
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from drivers.sim.trajectory import Path, Program, smoother

if TYPE_CHECKING:
    from drivers.sim.settings import SimSettings

__all__ = ["DISTURBED_THRESHOLD_UT", "earth_field_world", "room_field_on", "RoomField", "Magnets", "Vibration", "Taps", "dipole_field"]

#: an external field above this (uT) at the sensor counts as disturbed
DISTURBED_THRESHOLD_UT = 2.0
_ATTACHED_MAGNET_UT = (25.0, -15.0, 10.0)
_MAGNET_PEAK_UT = 40.0
_MAGNET_FULL_S = 3.0  # the dipole is fully present within +-3 s of closest approach
_MAGNET_HALF_WINDOW_S = 5.0  # ... and tapered to zero at +-5 s
_CARRIED_PEAK_UT = 30.0  # the dipole's moment is scaled to this peak along the path
_CARRIED_PATH_S, _CARRIED_PATH_STEP_S = 800.0, 0.02  # one repeat of the path, sampled for that
_ROOM_WAVELENGTH_M = 4.0  # spatial wavelength of the room field's variation
_ROOM_NORM_SPAN_S = 2400.0  # the room field is normalised over this much of the path (repeats) ...
_ROOM_NORM_STEP_S = 0.25  # ... sampled at this step
_TAP_DURATION_S = 0.01  # half-sine pulse


def earth_field_world(settings: "SimSettings") -> np.ndarray:
    """The undisturbed Earth field (3,), uT, true-north NED."""
    dip, dec = math.radians(settings.dip_deg), math.radians(settings.declination_deg)
    F = float(settings.field_strength_uT)
    return F * np.array([math.cos(dip) * math.cos(dec), math.cos(dip) * math.sin(dec), math.sin(dip)])


def room_field_on(settings: "SimSettings") -> bool:
    """The room varies the field (``room_field_variation`` or ``room_field_direction_deg`` set)."""
    return settings.room_field_variation > 0.0 or settings.room_field_direction_deg > 0.0


def dipole_field(m: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Field (N, 3) of a point dipole ``m`` at the offsets ``r`` (N, 3) from it (Jackson eq. 5.56,
    ``(3 (m.r^) r^ - m) / |r|^3``, the constant in m)."""
    d = np.linalg.norm(r, axis=1)
    rh = r / d[:, None]
    return (3.0 * (rh @ m)[:, None] * rh - m[None, :]) / (d**3)[:, None]


class RoomField:
    """The undisturbed field at the sensor's position: the Earth field, varied by the room
    (three smooth scalar fields of position, sums of three plane waves of wavelength 4 m,
    normalised over the path: one scales the strength, two tilt it).  Draws its seeded
    parameters from ``rng`` only when on."""

    def __init__(self, settings: "SimSettings", m_world: np.ndarray, rng: np.random.Generator, path: Path):
        self._s = settings
        self._m_world = m_world
        #: the room varies the field (else the Earth field everywhere)
        self.active = room_field_on(settings)
        if not self.active:
            return
        kv = rng.standard_normal((3, 3, 3))  # field, term, axis
        self._room_kv = (2.0 * math.pi / _ROOM_WAVELENGTH_M) * kv / np.linalg.norm(kv, axis=2, keepdims=True)
        self._room_phase = rng.uniform(0.0, 2.0 * math.pi, (3, 3))
        m_hat = self._m_world / np.linalg.norm(self._m_world)
        e = np.eye(3)[int(np.argmin(np.abs(m_hat)))]
        u1 = np.cross(m_hat, e)
        u1 /= np.linalg.norm(u1)
        self._room_axes = np.stack([u1, np.cross(m_hat, u1)])  # (2, 3), both perpendicular to m_hat
        self._m_hat = m_hat
        raw = self._room_raw(path.at(np.arange(0.0, _ROOM_NORM_SPAN_S, _ROOM_NORM_STEP_S)))
        lo, hi = raw.min(axis=0), raw.max(axis=0)
        self._room_mid = 0.5 * (lo + hi)
        self._room_half = max(0.5 * float(hi[0] - lo[0]), 1e-12)
        self._room_tilt = max(float(np.max(np.linalg.norm(raw[:, 1:] - self._room_mid[1:], axis=1))), 1e-12)

    def _room_raw(self, pos: np.ndarray) -> np.ndarray:
        """The room's three smooth scalar fields (N, 3) at positions pos."""
        arg = np.einsum("ftk,nk->nft", self._room_kv, pos) + self._room_phase[None, :, :]
        return np.sin(arg).sum(axis=2)

    def ambient(self, pos: np.ndarray) -> np.ndarray:
        """Undisturbed field (N, 3) at positions pos: the Earth field, varied by the room."""
        if not self.active:
            return np.broadcast_to(self._m_world, (pos.shape[0], 3))
        s = self._s
        raw = self._room_raw(pos) - self._room_mid
        strength = float(s.field_strength_uT) * (1.0 + s.room_field_variation * raw[:, 0] / self._room_half)
        tilt = math.radians(s.room_field_direction_deg) / self._room_tilt * (raw[:, 1:] @ self._room_axes)  # (N, 3)
        a = np.linalg.norm(tilt, axis=1)
        # rotation of m_hat by the rotation vector tilt (perpendicular to it): Rodrigues
        direction = np.cos(a)[:, None] * self._m_hat + np.sinc(a / math.pi)[:, None] * np.cross(tilt, self._m_hat)
        return strength[:, None] * direction


class Magnets:
    """The scenario's magnets: world-fixed dipoles passing by or carried past, and
    sensor-fixed ones.  The carried dipole's moment is drawn from ``rng``."""

    def __init__(self, program: Program, seed: int, rate_hz: float, rng: np.random.Generator, path: Path):
        self._prog = program
        self._seed = seed
        self._rate = rate_hz
        self._cache: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray, float]] = {}
        if program.carried:
            m = rng.standard_normal(3)
            pos = path.at(np.arange(0.0, _CARRIED_PATH_S, _CARRIED_PATH_STEP_S))
            self._carried_moment = m * (_CARRIED_PEAK_UT / float(np.max(np.linalg.norm(dipole_field(m, pos), axis=1))))

    def _magnet(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """Pass k: closest-approach offset n, direction e, moment m (unit), scale."""
        if k not in self._cache:
            rng = np.random.default_rng([self._seed, 1001, k])
            e = rng.standard_normal(3)
            e /= np.linalg.norm(e)
            n = rng.standard_normal(3)
            n -= (n @ e) * e
            n /= np.linalg.norm(n)
            m = rng.standard_normal(3)
            m /= np.linalg.norm(m)
            grid = np.linspace(-1.5, 1.5, 301)
            peak = float(np.max(np.linalg.norm(self._dipole_shape(n, e, m, grid), axis=1)))
            if len(self._cache) > 64:
                self._cache.clear()
            self._cache[k] = (n, e, m, _MAGNET_PEAK_UT / peak)
        return self._cache[k]

    @staticmethod
    def _dipole_shape(n: np.ndarray, e: np.ndarray, m: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """Field shape at the sensor (origin) of a unit dipole m at n + tau e (1 length unit per s)."""
        return dipole_field(m, -(n[None, :] + tau[:, None] * e[None, :]))  # magnet -> sensor

    def world(self, t: np.ndarray, pos: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """World-frame disturbance field (N, 3) at times t (and positions pos) and the
        magnet-window mask (N,)."""
        out = np.zeros((t.shape[0], 3))
        window = np.zeros(t.shape[0], dtype=bool)
        if self._prog.carried and t.shape[0]:
            out = dipole_field(self._carried_moment, pos)  # the dipole sits at the world origin
            window = np.linalg.norm(out, axis=1) > DISTURBED_THRESHOLD_UT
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
            taper = smoother((hw - np.abs(tau[sel])) / (hw - _MAGNET_FULL_S))
            out[sel] += scale * taper[:, None] * self._dipole_shape(n, e, m, tau[sel])
            window |= sel
        return out, window

    def sensor_fixed(self, hard: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """The hard iron (n, 3) of samples idx with the sensor-fixed magnet added while it is on."""
        if self._prog.attached_at_s is not None:
            on = idx >= round(self._prog.attached_at_s * self._rate)
            if self._prog.attached_until_s is not None:
                on &= idx < round(self._prog.attached_until_s * self._rate)
            hard = hard + on[:, None] * np.array(_ATTACHED_MAGNET_UT)
        return hard


class Vibration:
    """Vibration of the realism options (``vibration_m_s2``): a line plus white noise in
    the specific force, read by the gyro too.  Draws its seeded phases from ``rng``."""

    def __init__(self, settings: "SimSettings", rng: np.random.Generator):
        self._s = settings
        #: vibration is on (it then draws from the realism noise streams)
        self.active = settings.vibration_m_s2 > 0.0
        self._vib_phase = rng.uniform(0.0, 2.0 * math.pi, 3)

    def apply(self, t: np.ndarray, f_true: np.ndarray, gyro: np.ndarray, zr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The true specific force and the gyro reading with the vibration at times t added
        (zr: the realism standard normals); unchanged when off."""
        if not self.active:
            return f_true, gyro
        s = self._s
        amp = float(s.vibration_m_s2)
        sine = amp * np.sin(2.0 * math.pi * s.vibration_hz * t[:, None] + self._vib_phase)
        f_true = f_true + sine + (amp / math.sqrt(2.0)) * zr[:, 3:6]
        gyro = gyro + s.vibration_gyro_rad_s_per_m_s2 * (sine + (amp / math.sqrt(2.0)) * zr[:, 6:9])
        return f_true, gyro


class Taps:
    """Taps (``tap_interval_s``): 10 ms half-sine pulses in the specific force and the gyro."""

    def __init__(self, settings: "SimSettings"):
        self._s = settings
        self._cache: dict[int, tuple[float, np.ndarray, np.ndarray]] = {}

    def _tap(self, k: int) -> tuple[float, np.ndarray, np.ndarray]:
        """Tap k: start time, specific-force peak vector (body), gyro kick peak vector."""
        if k not in self._cache:
            s = self._s
            rng = np.random.default_rng([s.seed, 6001, k])
            start = (k + 0.5 + rng.uniform(-0.25, 0.25)) * float(s.tap_interval_s)
            a, g = rng.standard_normal(3), rng.standard_normal(3)
            if len(self._cache) > 64:
                self._cache.clear()
            self._cache[k] = (start, s.tap_peak_m_s2 * a / np.linalg.norm(a), s.tap_gyro_kick_rad_s * g / np.linalg.norm(g))
        return self._cache[k]

    def __call__(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Tap specific force (N, 3), gyro kick (N, 3) and the in-a-tap mask (N,)."""
        acc, kick = np.zeros((t.shape[0], 3)), np.zeros((t.shape[0], 3))
        on = np.zeros(t.shape[0], dtype=bool)
        T = self._s.tap_interval_s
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

"""One output pipeline: what every sink (Zenoh, Rerun, the ``ahrs-replay`` CSV) is given.

The filter runs in the sensor frame and returns an :class:`ahrs.types.AhrsOutput` per
step. :class:`OutputPipeline` turns it, with the :class:`drivers.sample.Sample` it came
from, into one :class:`OutputRecord`, once, before any sink sees it:

* the **mounting** (:class:`Mounting`, sensor-to-body rotation of the device's config) is
  applied: body attitude, Euler angles, headings, gyro bias and the sample's vectors are
  the body's;
* the **compensated field** ``M = C (H - b)`` (:mod:`calib.model`) is computed, in the
  sensor frame (where the calibration lives) and in the body frame;
* the **change events** (:class:`Event`: calibration status or learning state changed,
  magnetic / acceleration disturbance started or ended) are found by comparing with the
  previous step.

Every sink implements :class:`Sink` (``write(record)``, ``close()``) and only formats
what the record holds; none imports the filter (``tests/test_architecture.py``).

Frames: the attitude sigma is about the world's north, east and down axes, so the
mounting (a body-side rotation) leaves it unchanged; the calibration (C, b, their sigmas)
and the filter's innovations stay in the sensor frame, matching the device's registers.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from ahrs.quat import quat_conj, quat_mul, quat_normalize, quat_to_euler_deg, quat_to_rotmat
from ahrs.types import AhrsOutput, CalStatus
from drivers.sample import Sample

__all__ = ["Mounting", "EventKind", "Event", "OutputRecord", "OutputPipeline", "Sink"]


class Mounting:
    """Sensor-to-body rotation applied to the filter's output.

    ``q_bs`` rotates sensor vectors into the body frame (``v_b = R(q_bs) v_s``). The filter
    estimates ``q_ws`` (sensor to world); the body's attitude is ``q_wb = q_ws * conj(q_bs)``
    (Sola 2017, eq. 13 composition of rotations).
    """

    def __init__(self, q_bs: tuple[float, float, float, float] | np.ndarray = (1.0, 0.0, 0.0, 0.0)):
        q = quat_normalize(np.asarray(q_bs, dtype=float))
        self.identity = bool(abs(q[0]) >= 1.0 - 1e-12)
        self.q_bs = q
        self.q_bs_conj = quat_conj(q)
        self.R_bs = quat_to_rotmat(q)

    def quat(self, q_ws: np.ndarray) -> np.ndarray:
        return np.asarray(q_ws, dtype=float) if self.identity else quat_normalize(quat_mul(q_ws, self.q_bs_conj))

    def vec(self, v: np.ndarray | None) -> np.ndarray | None:
        if v is None:
            return None
        return np.asarray(v, dtype=float) if self.identity else self.R_bs @ np.asarray(v, dtype=float)


class EventKind(enum.Enum):
    """What changed between two steps."""

    CALIBRATION = "calibration"  # calibration status or learning state
    MAG_DISTURBANCE_START = "mag_disturbance_start"
    MAG_DISTURBANCE_END = "mag_disturbance_end"
    ACCEL_DISTURBANCE_START = "accel_disturbance_start"
    ACCEL_DISTURBANCE_END = "accel_disturbance_end"


MAG_EVENTS = frozenset((EventKind.MAG_DISTURBANCE_START, EventKind.MAG_DISTURBANCE_END))
ACCEL_EVENTS = frozenset((EventKind.ACCEL_DISTURBANCE_START, EventKind.ACCEL_DISTURBANCE_END))


@dataclass(frozen=True, slots=True)
class Event:
    """A change found at sample time ``t_s``; ``message`` is the one line sinks show.

    ``warning`` marks the start of a disturbance. For :attr:`EventKind.CALIBRATION`,
    ``status_before`` is the previous status (None at the first output) and ``status`` the
    new one.
    """

    kind: EventKind
    t_s: float
    message: str
    warning: bool = False
    status_before: CalStatus | None = None
    status: CalStatus | None = None


@dataclass(frozen=True, slots=True)
class OutputRecord:
    """One step of one device, as published: the body frame, mounting applied.

    Attributes:
        device: device name.
        t_s: sample time, s.
        host_mono_s, host_unix_s: host clocks right after the read that returned the sample
            (None in offline replays).
        sample: the sample as read (sensor frame, raw).
        out: the filter's output (sensor frame: calibration, innovations, aiding records),
            None before the filter is initialised.
        quat_wxyz: body (FRD) to world (NED); None before initialisation, as every
            attitude field.
        yaw_deg, pitch_deg, roll_deg: ZYX angles of ``quat_wxyz``, deg.
        heading_mag_deg, heading_true_deg: the body's heading from magnetic / true north,
            0-360 (true: None without a location).
        gyro_bias_rad_s: estimated gyro bias, body frame.
        gyro_rad_s: the sample's rate minus the estimated bias (raw before
            initialisation), body frame; None without a gyro reading.
        accel_m_s2: the sample's specific force, body frame.
        mag_uT: ``M = C (H - b)`` rotated into the body (the raw reading, rotated, before
            initialisation); None without a reading.
        mag_sensor_uT: ``M = C (H - b)`` in the sensor frame; None before initialisation
            or without a reading.
        events: the changes at this step (:class:`Event`), usually none.
    """

    device: str
    t_s: float
    host_mono_s: float | None
    host_unix_s: float | None
    sample: Sample
    out: AhrsOutput | None
    quat_wxyz: np.ndarray | None
    yaw_deg: float | None
    pitch_deg: float | None
    roll_deg: float | None
    heading_mag_deg: float | None
    heading_true_deg: float | None
    gyro_bias_rad_s: np.ndarray | None
    gyro_rad_s: np.ndarray | None
    accel_m_s2: np.ndarray | None
    mag_uT: np.ndarray | None
    mag_sensor_uT: np.ndarray | None
    events: tuple[Event, ...] = ()

    @property
    def initialised(self) -> bool:
        """The filter gave an output at this step (the attitude fields are set)."""
        return self.out is not None


def _wrap360(a: float) -> float:
    a = math.fmod(a, 360.0)
    return a + 360.0 if a < 0.0 else a


def _fmt(x: object, spec: str, unit: str = "") -> str:
    try:
        return format(float(x), spec) + unit
    except (TypeError, ValueError):
        return "n/a"


class OutputPipeline:
    """The filter's output of one device to :class:`OutputRecord` s (see the module doc).

    Holds the previous step's calibration status, learning state and disturbance flags
    (for the events); one instance per device, called from one thread.
    """

    def __init__(self, device: str, mounting: Mounting | None = None):
        self.device = str(device)
        self.mounting = Mounting() if mounting is None else mounting
        self._status: CalStatus | None = None
        self._learning: str | None = None
        self._mag_dist = False
        self._accel_dist = False

    def step(self, sample: Sample, out: AhrsOutput | None, host_mono_s: float | None = None,
             host_unix_s: float | None = None) -> OutputRecord:
        mount = self.mounting
        gyro = sample.gyro_rad_s
        mag = sample.mag_uT
        if out is None:
            return OutputRecord(
                self.device, float(sample.t_s), host_mono_s, host_unix_s, sample, None,
                None, None, None, None, None, None, None,
                mount.vec(gyro), mount.vec(sample.accel_m_s2), mount.vec(mag), None)
        if gyro is not None:
            gyro = np.asarray(gyro, dtype=float) - np.asarray(out.gyro_bias_rad_s, dtype=float)
        cal = out.calibration
        m_sensor = None
        if mag is not None:
            m_sensor = np.asarray(cal.C, dtype=float) @ (np.asarray(mag, dtype=float) - np.asarray(cal.b_uT, dtype=float))
        if mount.identity:
            q = np.asarray(out.quat, dtype=float)
            yaw, pitch, roll = float(out.yaw_deg), float(out.pitch_deg), float(out.roll_deg)
            hmag = float(out.heading_mag_deg)
            htrue = None if out.heading_true_deg is None else float(out.heading_true_deg)
        else:
            q = mount.quat(out.quat)
            yaw, pitch, roll = quat_to_euler_deg(q)
            # the heading keeps its offset from the yaw (declination, wrap to 0-360)
            hmag = _wrap360(yaw + (float(out.heading_mag_deg) - float(out.yaw_deg)))
            htrue = (None if out.heading_true_deg is None
                     else _wrap360(yaw + (float(out.heading_true_deg) - float(out.yaw_deg))))
        status = cal.status
        if (status != self._status or cal.learning != self._learning or out.mag_disturbed != self._mag_dist
                or out.accel_disturbed != self._accel_dist):
            events = self._events(out)
        else:
            events = ()
        return OutputRecord(
            self.device, float(sample.t_s), host_mono_s, host_unix_s, sample, out,
            q, yaw, pitch, roll, hmag, htrue, mount.vec(out.gyro_bias_rad_s),
            mount.vec(gyro), mount.vec(sample.accel_m_s2), mount.vec(m_sensor), m_sensor, events)

    def _events(self, out: AhrsOutput) -> tuple[Event, ...]:
        t = float(out.t_s)
        cal = out.calibration
        events = []
        try:
            status = CalStatus(int(cal.status))
        except (TypeError, ValueError):
            status = None
        if status != self._status or cal.learning != self._learning:
            before = "none" if self._status is None else f"{self._status.name} ({self._learning})"
            name = "unknown" if status is None else status.name
            events.append(Event(EventKind.CALIBRATION, t,
                                f"calibration {before} -> {name} ({cal.learning}); coverage "
                                f"{_fmt(cal.coverage, '.2f')}, residual {_fmt(cal.residual_pct, '.1f', ' %')}",
                                status_before=self._status, status=status))
            self._status, self._learning = status, cal.learning
        mag_dist = bool(out.mag_disturbed)
        if mag_dist != self._mag_dist:
            events.append(Event(EventKind.MAG_DISTURBANCE_START, t, "magnetic disturbance flagged (mag_disturbed)",
                                warning=True) if mag_dist else
                          Event(EventKind.MAG_DISTURBANCE_END, t, "magnetic disturbance cleared"))
            self._mag_dist = mag_dist
        accel_dist = bool(out.accel_disturbed)
        if accel_dist != self._accel_dist:
            events.append(Event(EventKind.ACCEL_DISTURBANCE_START, t,
                                "acceleration disturbance flagged (accel_disturbed)", warning=True) if accel_dist else
                          Event(EventKind.ACCEL_DISTURBANCE_END, t, "acceleration disturbance cleared"))
            self._accel_dist = accel_dist
        return tuple(events)


@runtime_checkable
class Sink(Protocol):
    """Where records go: the Zenoh publisher (:class:`service.zenoh_io.DeviceChannel`), the
    Rerun sink (:class:`service.rerun_sink.RerunSink`) and the ``ahrs-replay`` CSV writer
    (:class:`service.csv_sink.ReplayCsvWriter`).

    ``write`` is called on the device's thread for every record and must not block (queue
    or buffer what is slow); ``close`` sends what is buffered and releases the sink.
    """

    def write(self, record: OutputRecord) -> None: ...

    def close(self) -> None: ...

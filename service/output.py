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
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from ahrs.quat import heading_deg, quat_conj, quat_mul, quat_normalize, quat_to_euler_deg, quat_to_rotmat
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
        self._q_bs_conj = tuple(float(c) for c in self.q_bs_conj)  # float arithmetic in quat_mul
        self.R_bs = quat_to_rotmat(q)

    def quat(self, q_ws: np.ndarray) -> np.ndarray:
        if self.identity:
            return np.asarray(q_ws, dtype=float)
        return quat_normalize(quat_mul(np.asarray(q_ws, dtype=float).tolist(), self._q_bs_conj))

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


_UNSET = object()


class OutputRecord:
    """One step of one device, as published: the body frame, mounting applied.

    Read-only by convention (plain slots: a frozen dataclass costs microseconds per step).
    The sample's vectors (``gyro_rad_s``, ``accel_m_s2``, ``mag_uT``, ``mag_sensor_uT``)
    are computed on first use and kept, so a record nobody asks them of (the default
    daemon publishes the attitude only) costs nothing for them, and the sinks that do ask
    share one computation (two sinks asking at the same moment from two threads both get
    the same value: the inputs are the record's own).

    Attributes:
        device: device name.
        t_s: sample time, s.
        host_mono_s, host_unix_s: host clocks right after the read that returned the sample
            (None in offline replays).
        sample: the sample as read (sensor frame, raw).
        out: the filter's output (sensor frame: calibration, innovations, aiding records),
            None before the filter is initialised.
        quat_wxyz: body (FRD) to world (NED), scalar part >= 0; None before
            initialisation, as every attitude field.
        yaw_deg, pitch_deg, roll_deg: ZYX angles of ``quat_wxyz``, deg.
        heading_mag_deg, heading_true_deg: the body's heading from magnetic / true north,
            0-360 (true: None without a location).
        gyro_bias_rad_s: estimated gyro bias, body frame.
        events: the changes at this step (:class:`Event`), usually none.
        gyro_rad_s: the sample's rate minus the estimated bias (raw before
            initialisation), body frame; None without a gyro reading.
        accel_m_s2: the sample's specific force, body frame.
        mag_uT: ``M = C (H - b)`` rotated into the body (the raw reading, rotated, before
            initialisation); None without a reading.
        mag_sensor_uT: ``M = C (H - b)`` in the sensor frame; None before initialisation
            or without a reading.
    """

    __slots__ = ("device", "t_s", "host_mono_s", "host_unix_s", "sample", "out", "quat_wxyz", "yaw_deg",
                 "pitch_deg", "roll_deg", "heading_mag_deg", "heading_true_deg", "gyro_bias_rad_s", "events",
                 "_mounting", "_gyro", "_accel", "_mag", "_mag_sensor")

    def __init__(self, device: str, t_s: float, host_mono_s: float | None, host_unix_s: float | None,
                 sample: Sample, out: AhrsOutput | None, mounting: Mounting, quat_wxyz: np.ndarray | None = None,
                 yaw_deg: float | None = None, pitch_deg: float | None = None, roll_deg: float | None = None,
                 heading_mag_deg: float | None = None, heading_true_deg: float | None = None,
                 gyro_bias_rad_s: np.ndarray | None = None, events: tuple[Event, ...] = ()):
        self.device = device
        self.t_s = t_s
        self.host_mono_s = host_mono_s
        self.host_unix_s = host_unix_s
        self.sample = sample
        self.out = out
        self.quat_wxyz = quat_wxyz
        self.yaw_deg = yaw_deg
        self.pitch_deg = pitch_deg
        self.roll_deg = roll_deg
        self.heading_mag_deg = heading_mag_deg
        self.heading_true_deg = heading_true_deg
        self.gyro_bias_rad_s = gyro_bias_rad_s
        self.events = events
        self._mounting = mounting
        self._gyro = self._accel = self._mag = self._mag_sensor = _UNSET

    def __repr__(self) -> str:
        return (f"OutputRecord(device={self.device!r}, t_s={self.t_s!r}, initialised={self.initialised}, "
                f"yaw_deg={self.yaw_deg!r}, events={len(self.events)})")

    @property
    def initialised(self) -> bool:
        """The filter gave an output at this step (the attitude fields are set)."""
        return self.out is not None

    @property
    def mounting(self) -> Mounting:
        """The body-from-sensor mounting the record's body vectors are rotated by."""
        return self._mounting

    @property
    def gyro_rad_s(self) -> np.ndarray | None:
        v = self._gyro
        if v is _UNSET:
            g = self.sample.gyro_rad_s
            if g is not None and self.out is not None:
                g = np.asarray(g, dtype=float) - np.asarray(self.out.gyro_bias_rad_s, dtype=float)
            v = self._gyro = self._mounting.vec(g)
        return v

    @property
    def accel_m_s2(self) -> np.ndarray | None:
        v = self._accel
        if v is _UNSET:
            v = self._accel = self._mounting.vec(self.sample.accel_m_s2)
        return v

    @property
    def mag_sensor_uT(self) -> np.ndarray | None:
        v = self._mag_sensor
        if v is _UNSET:
            H = self.sample.mag_uT
            if H is None or self.out is None:
                v = None
            else:  # calib.model's M = C (H - b), with the filter's current C and b
                cal = self.out.calibration
                v = np.asarray(cal.C, dtype=float) @ (np.asarray(H, dtype=float) - np.asarray(cal.b_uT, dtype=float))
            self._mag_sensor = v
        return v

    @property
    def mag_uT(self) -> np.ndarray | None:
        v = self._mag
        if v is _UNSET:
            v = self._mag = self._mounting.vec(self.sample.mag_uT if self.out is None else self.mag_sensor_uT)
        return v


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
        if out is None:
            return OutputRecord(self.device, float(sample.t_s), host_mono_s, host_unix_s, sample, None, mount)
        if mount.identity:
            q = np.asarray(out.quat, dtype=float)
            yaw, pitch, roll = float(out.yaw_deg), float(out.pitch_deg), float(out.roll_deg)
            hmag = float(out.heading_mag_deg)
            htrue = None if out.heading_true_deg is None else float(out.heading_true_deg)
        else:
            q = mount.quat(out.quat)
            yaw, pitch, roll = quat_to_euler_deg(q)
            # the heading keeps its offset from the yaw (declination, wrap to 0-360)
            hmag = heading_deg(yaw + (float(out.heading_mag_deg) - float(out.yaw_deg)))
            htrue = (None if out.heading_true_deg is None
                     else heading_deg(yaw + (float(out.heading_true_deg) - float(out.yaw_deg))))
        cal = out.calibration
        if (cal.status != self._status or cal.learning != self._learning or out.mag_disturbed != self._mag_dist
                or out.accel_disturbed != self._accel_dist):
            events = self._events(out)
        else:
            events = ()
        return OutputRecord(self.device, float(sample.t_s), host_mono_s, host_unix_s, sample, out, mount,
                            q, yaw, pitch, roll, hmag, htrue, mount.vec(out.gyro_bias_rad_s), events)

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
    or buffer what is slow); ``close`` sends what is buffered and releases the sink. A sink
    may also have ``write_many(records)``: the daemon then hands it each read batch's
    records in one call, in order, instead of one ``write`` per record (the Zenoh channel
    queues a batch under one lock).
    """

    def write(self, record: OutputRecord) -> None: ...

    def close(self) -> None: ...

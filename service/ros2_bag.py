"""rosbag2 recordings in and out, with ``rosbags`` (no ROS installation needed).

Input (:class:`BagSampleReader`): a rosbag2 directory (``metadata.yaml`` with MCAP or
sqlite3 storage) or a bare ``.mcap`` / ``.db3`` file. ``sensor_msgs/msg/Imu`` messages
give the gyro and accelerometer, ``sensor_msgs/msg/MagneticField`` the magnetometer; each
is converted back to this project's frames and units (FLU -> FRD, tesla -> uT, see
:mod:`service.ros2_msgs`). The sample time is ``header.stamp`` (the bag's log time when the
stamp is zero). An Imu and a MagneticField message with the same stamp (within 1 us) make
one sample; otherwise each message is a sample of its own. A quantity whose covariance has
``-1`` in element 0 is "not provided" (None), and so is a non-finite or absurd reading
(the drivers' :data:`drivers.base.DEFAULT_LIMITS`), counted in :attr:`BagSampleReader.stats`.

Output (:class:`BagWriter`): a bare ``.mcap`` file (``PATH.mcap``) or a rosbag2 directory
(any other path: MCAP storage and ``metadata.yaml``), with the message definitions and
RIHS01 hashes in it, so ``ros2 bag play``/``info`` and Foxglove read it. rosbags writes MCAP
only inside a rosbag2 directory: a bare ``.mcap`` is written that way in a temporary
directory beside the target, and its one MCAP file is renamed onto the target (atomic;
an MCAP file is self-contained: schemas, channels, messages, index). A failed write leaves
no partial output.
"""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import functools

import numpy as np

from drivers.base import DEFAULT_LIMITS, SanityLimits
from drivers.sample import Sample
from ahrs.types import FilterSettings
from service.output import OutputRecord
from service.ros2_msgs import IMU_TYPE, MAG_TYPE, ImuPacker, MagPacker

__all__ = ["BagError", "BagStats", "BagSampleReader", "BagWriter", "RecordBagSink", "SampleBagWriter", "is_bag_path",
           "is_bag_output", "bag_topics"]

SAME_STAMP_S = 1e-6


@functools.cache
def typestore():
    """rosbags' ROS 2 Jazzy type store (imported on first use: rosbags takes about a second
    to import, which a CSV replay does not pay)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def _reader_errors() -> tuple[type[BaseException], ...]:
    from rosbags.rosbag2 import ReaderError

    return (ReaderError, FileNotFoundError, OSError)


class BagError(ValueError):
    """A bag that cannot be read or written as asked; the message names the path."""


def is_bag_output(path: str) -> bool:
    """An output path meaning a bag: ``X.mcap`` (one MCAP file) or ``X/`` (a rosbag2
    directory); any other path is a CSV."""
    return path.endswith(".mcap") or path.endswith("/") or path.endswith(os.sep)


def is_bag_path(path: str | os.PathLike) -> bool:
    """A rosbag2 input: a directory, or a ``.mcap`` / ``.db3`` file."""
    p = Path(path)
    return p.is_dir() or p.suffix in (".mcap", ".db3")


@dataclass
class BagStats:
    imu_messages: int = 0
    mag_messages: int = 0
    samples: int = 0
    not_provided: int = 0  # quantities flagged -1 (not provided) by their covariance
    nonfinite_triples: int = 0
    absurd_triples: int = 0
    undecodable: int = 0  # messages rosbags could not decode


def _open(path: str | os.PathLike):
    from rosbags.rosbag2 import Reader

    try:
        r = Reader(Path(path))
        r.open()
    except _reader_errors() as e:
        raise BagError(f"{path}: not a readable rosbag2 recording: {e}") from None
    except Exception as e:  # noqa: BLE001 - a damaged file: one clear error, not a traceback
        raise BagError(f"{path}: not a readable rosbag2 recording: {type(e).__name__}: {e}") from None
    return r


def bag_topics(path: str | os.PathLike) -> dict[str, str]:
    """Topic -> message type of a bag."""
    r = _open(path)
    try:
        return {c.topic: c.msgtype for c in r.connections}
    finally:
        r.close()


def _pick(topics: dict[str, str], wanted: str | None, msgtype: str, flag: str, path, required: bool) -> str | None:
    if wanted is not None:
        if wanted not in topics:
            raise BagError(f"{path}: no topic {wanted!r} ({flag}); topics: "
                           f"{', '.join(f'{t} ({m})' for t, m in sorted(topics.items())) or 'none'}")
        if topics[wanted] != msgtype:
            raise BagError(f"{path}: {flag} {wanted!r} holds {topics[wanted]}, not {msgtype}")
        return wanted
    found = sorted(t for t, m in topics.items() if m == msgtype)
    if len(found) == 1:
        return found[0]
    if not found:
        if required:
            raise BagError(f"{path}: no {msgtype} topic")
        return None
    raise BagError(f"{path}: several {msgtype} topics ({', '.join(found)}): choose one with {flag}")


class BagSampleReader:
    """Iterate a bag's Imu / MagneticField messages as :class:`Sample` s (see the module doc)."""

    def __init__(self, path: str | os.PathLike, imu_topic: str | None = None, mag_topic: str | None = None,
                 limits: SanityLimits | None = DEFAULT_LIMITS):
        self.path = str(path)
        self.limits = limits
        self.stats = BagStats()
        topics = bag_topics(path)
        self.imu_topic = _pick(topics, imu_topic, IMU_TYPE, "--imu-topic", path, required=True)
        self.mag_topic = _pick(topics, mag_topic, MAG_TYPE, "--mag-topic", path, required=False)

    def _vec(self, v, attr: str, scale: float, cov) -> np.ndarray | None:
        if cov[0] == -1.0:
            self.stats.not_provided += 1
            return None
        x = np.array([v.x * scale, -v.y * scale, -v.z * scale])  # FLU -> FRD
        if not np.all(np.isfinite(x)):
            self.stats.nonfinite_triples += 1
            return None
        if self.limits is not None and float(np.linalg.norm(x)) > self.limits.max_norm(attr):
            self.stats.absurd_triples += 1
            return None
        return x

    def _messages(self) -> Iterator[tuple[float, dict]]:
        r = _open(self.path)
        ts = typestore()
        try:
            conns = [c for c in r.connections if c.topic in (self.imu_topic, self.mag_topic)]
            for conn, log_ns, raw in r.messages(connections=conns):
                try:
                    m = ts.deserialize_cdr(raw, conn.msgtype)
                except Exception:  # noqa: BLE001 - a damaged message is a counted drop
                    self.stats.undecodable += 1
                    continue
                st = m.header.stamp
                t = st.sec + st.nanosec * 1e-9 if (st.sec or st.nanosec) else log_ns * 1e-9
                if conn.msgtype == IMU_TYPE:
                    self.stats.imu_messages += 1
                    yield t, {"gyro_rad_s": self._vec(m.angular_velocity, "gyro_rad_s", 1.0,
                                                      m.angular_velocity_covariance),
                              "accel_m_s2": self._vec(m.linear_acceleration, "accel_m_s2", 1.0,
                                                      m.linear_acceleration_covariance)}
                else:
                    self.stats.mag_messages += 1
                    yield t, {"mag_uT": self._vec(m.magnetic_field, "mag_uT", 1e6, m.magnetic_field_covariance)}
        except _reader_errors() as e:
            raise BagError(f"{self.path}: {e}") from None
        finally:
            r.close()

    def __iter__(self) -> Iterator[Sample]:
        pending: tuple[float, dict] | None = None
        for t, fields in self._messages():
            if pending is not None:
                pt, pf = pending
                if abs(t - pt) <= SAME_STAMP_S and not (set(fields) & set(pf)):
                    pending = (pt, {**pf, **fields})
                    continue
                yield self._sample(*pending)
            pending = (t, fields)
        if pending is not None:
            yield self._sample(*pending)

    def _sample(self, t: float, fields: dict) -> Sample:
        self.stats.samples += 1
        return Sample(t_s=t, device_time=True, source="rosbag2", **fields)


class BagWriter:
    """Write Imu and MagneticField CDR messages (already packed) into a new bag."""

    def __init__(self, path: str | os.PathLike, imu_topic: str = "/imu/data", mag_topic: str | None = "/imu/mag"):
        from rosbags.rosbag2 import StoragePlugin, Writer, WriterError

        self._writer_error = WriterError
        self.target = Path(path)
        if self.target.exists():
            raise BagError(f"{path}: exists; a bag is never overwritten")
        self.single_file = self.target.suffix == ".mcap"
        parent = self.target.resolve().parent
        if not parent.is_dir():
            raise BagError(f"{path}: directory {parent} does not exist")
        self._tmp: str | None = None
        if self.single_file:
            self._tmp = tempfile.mkdtemp(prefix=f".{self.target.name}.", dir=parent)
            bag_dir = Path(self._tmp) / "bag"
        else:
            bag_dir = self.target
        try:
            self.writer = Writer(bag_dir, version=9, storage_plugin=StoragePlugin.MCAP)
            self.writer.open()
            self.imu = self.writer.add_connection(imu_topic, IMU_TYPE, typestore=typestore())
            self.mag = (self.writer.add_connection(mag_topic, MAG_TYPE, typestore=typestore())
                        if mag_topic is not None else None)
        except (WriterError, OSError) as e:
            self._cleanup()
            raise BagError(f"{path}: cannot write a bag: {e}") from None
        self._bag_dir = bag_dir
        self.messages = 0

    @staticmethod
    def _ns(stamp_s: float) -> int:
        return max(0, int(round(stamp_s * 1e9))) if math.isfinite(stamp_s) else 0

    def write_imu(self, stamp_s: float, cdr: bytes) -> None:
        self.writer.write(self.imu, self._ns(stamp_s), cdr)
        self.messages += 1

    def write_mag(self, stamp_s: float, cdr: bytes) -> None:
        if self.mag is not None:
            self.writer.write(self.mag, self._ns(stamp_s), cdr)
            self.messages += 1

    def close(self) -> None:
        """Finish the bag (index, metadata); a bare .mcap is then renamed onto the target."""
        try:
            self.writer.close()
            if self.single_file:
                inner = self._bag_dir / f"{self._bag_dir.name}.mcap"
                os.replace(inner, self.target)
        except (self._writer_error, OSError) as e:
            self._cleanup()
            raise BagError(f"{self.target}: cannot write a bag: {e}") from None
        finally:
            if self._tmp is not None:
                shutil.rmtree(self._tmp, ignore_errors=True)

    def abort(self) -> None:
        """Leave nothing behind (a failed replay or recording)."""
        with contextlib.suppress(Exception):
            if self.writer.storage is not None:
                self.writer.storage.abort()
        self._cleanup()

    def _cleanup(self) -> None:
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)
        elif self.target.exists():
            shutil.rmtree(self.target, ignore_errors=True)


class RecordBagSink:
    """A :class:`service.output.Sink` for ``ahrs-replay -o X.mcap``: each initialised record
    as an ``Imu`` (the filter's attitude, ENU/FLU, its covariance; gyro with the bias
    removed; specific force) and, when the sample holds a magnetometer reading, a
    ``MagneticField`` (compensated, tesla), both stamped with the sample time. Records
    before the filter's initialisation are not written (the CSV has an empty row)."""

    def __init__(self, writer: BagWriter, frame_id: str = "imu", settings: FilterSettings | None = None):
        self.writer = writer
        accel_var = None if settings is None else settings.accel_noise_m_s2 ** 2
        mag_var = None if settings is None else (settings.mag_noise_uT * 1e-6) ** 2
        self.imu = ImuPacker(frame_id, None, accel_var)
        self.mag = MagPacker(frame_id, mag_var)
        self.rows = 0

    def write(self, record: OutputRecord) -> None:
        self.rows += 1
        if record.out is None:
            return
        t = record.t_s
        self.writer.write_imu(t, self.imu.pack(t, record.quat_wxyz, record.out.attitude_sigma_deg, record.gyro_rad_s,
                                               record.accel_m_s2))
        m = record.mag_uT
        if m is not None:
            self.writer.write_mag(t, self.mag.pack(t, m))

    def close(self) -> None:
        self.writer.close()


class SampleBagWriter:
    """``ahrs-record -o X.mcap``: each sample as it came, an ``Imu`` without orientation
    (element 0 of its covariance -1) when it holds a gyro or accelerometer reading, a
    ``MagneticField`` (raw, tesla) when it holds a magnetometer reading, stamped ``stamp_s``."""

    def __init__(self, writer: BagWriter, frame_id: str = "imu"):
        self.writer = writer
        self.imu = ImuPacker(frame_id)
        self.mag = MagPacker(frame_id)
        self.rows = 0

    def write(self, s: Sample, stamp_s: float) -> None:
        if s.gyro_rad_s is not None or s.accel_m_s2 is not None:
            self.writer.write_imu(stamp_s, self.imu.pack(stamp_s, None, None, s.gyro_rad_s, s.accel_m_s2))
        if s.mag_uT is not None:
            self.writer.write_mag(stamp_s, self.mag.pack(stamp_s, s.mag_uT))
        self.rows += 1

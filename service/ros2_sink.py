"""The ROS 2 output: every device's records as ``sensor_msgs`` topics over Zenoh.

Mounted by the daemon when ``[ros2] enabled`` (:mod:`service.config`): one
:class:`Ros2Node` on the daemon's Zenoh session, and per device a
:class:`Ros2DeviceSink`, a :class:`service.output.Sink` like the Zenoh channel and the
Rerun sink, fed by the device's one output pipeline.

* ``rmw_zenoh`` mode: data keys, liveliness tokens and attachments as rmw_zenoh writes them
  (:mod:`service.ros2_graph`), so ROS 2 nodes running ``rmw_zenoh_cpp`` see a node
  ``<namespace>/<node_name>`` publishing ``sensor_msgs/msg/Imu`` on ``topic`` and
  ``sensor_msgs/msg/MagneticField`` on ``mag_topic``. The node token lives as long as the
  sink; a device's publisher tokens are declared when its records flow and undeclared
  after :data:`STALL_S` without one (the device stopped streaming) or at close.
* ``bridge`` mode: the same CDR payloads on the topic's name without its leading ``/``,
  no attachment, no token (zenoh-bridge-ros2dds routes them to DDS).

The device thread only enqueues (``write``: a decimation test and a queue put); encoding
(:mod:`service.ros2_msgs`) and putting run on the sink's own thread, through a bounded
drop-oldest queue (drops counted in :attr:`Ros2DeviceSink.stats`), so ROS 2 never blocks
the filter. Only initialised records (the filter gave an attitude) are published; a
``MagneticField`` only for a sample holding a magnetometer reading.
"""

from __future__ import annotations

import logging
import math
import queue
import struct
import threading
import time
from typing import Any

import zenoh

from ahrs.types import FilterSettings
from drivers.base import RateLimitedLog
from drivers.threadname import name_os_thread
from service.config import DeviceRos2Config, Ros2Config
from service.output import OutputRecord
from service.ros2_graph import (
    DURABILITY,
    HISTORY,
    RELIABILITY,
    RmwQos,
    attachment,
    bridge_keyexpr,
    fully_qualified_name,
    gid_of,
    liveliness_token,
    topic_keyexpr,
)
from service.ros2_msgs import (
    IMU_TYPE,
    IMU_TYPE_HASH,
    MAG_TYPE,
    MAG_TYPE_HASH,
    ImuPacker,
    MagPacker,
    RecordEncoder,
    StampMapper,
    dds_type_name,
)

__all__ = ["Ros2Node", "Ros2DeviceSink", "Ros2Topic", "STALL_S", "rmw_qos"]

log = logging.getLogger("ahrsd.ros2")

STALL_S = 1.0  # no record for this long: the device stopped streaming (as the worker's stall)
RATE_SAMPLES = 50  # records over which the sample interval is measured for the gyro covariance
_ATT = struct.Struct("<qq17s")  # ros2_graph.ATTACHMENT with the GID's length byte and the GID as one constant
_STOP = object()  # close(): wakes the sink's thread


def rmw_qos(cfg: Ros2Config) -> RmwQos:
    return RmwQos(reliability=RELIABILITY[cfg.qos.reliability], durability=DURABILITY[cfg.qos.durability],
                  history=HISTORY["keep_last"], depth=cfg.qos.depth)


class Ros2Node:
    """The daemon's ROS 2 node on a Zenoh session: its identity, its token, entity ids."""

    def __init__(self, session: zenoh.Session, cfg: Ros2Config):
        self.session = session
        self.cfg = cfg
        self.zid = str(session.zid())
        self.node_id = 0
        self.qos = rmw_qos(cfg)
        self.rmw = cfg.mode in ("rmw_zenoh", "both")
        self.bridge = cfg.mode in ("bridge", "both")
        self._next_id = 1
        self._lock = threading.Lock()
        self.token_key = liveliness_token(cfg.domain_id, self.zid, self.node_id, self.node_id, "NN", "/",
                                          cfg.namespace or "/", cfg.node_name)
        self._token = session.liveliness().declare_token(self.token_key) if self.rmw else None

    def entity_id(self) -> int:
        with self._lock:
            eid = self._next_id
            self._next_id += 1
        return eid

    def close(self) -> None:
        tok, self._token = self._token, None
        if tok is not None:
            try:
                tok.undeclare()
            except Exception:  # noqa: BLE001
                pass


class Ros2Topic:
    """One ROS 2 publisher: its keys, its token, its GID and sequence number."""

    def __init__(self, node: Ros2Node, name: str, ros_type: str, type_hash: str):
        cfg = node.cfg
        self.node = node
        self.name = fully_qualified_name(cfg.namespace, name)
        self.type_name = dds_type_name(ros_type)
        self.entity_id = node.entity_id()
        self.key = topic_keyexpr(cfg.domain_id, self.name, self.type_name, type_hash)
        self.bridge_key = bridge_keyexpr(self.name)
        self.token_key = liveliness_token(cfg.domain_id, node.zid, node.node_id, self.entity_id, "MP", "/",
                                          cfg.namespace or "/", cfg.node_name, self.name, self.type_name, type_hash,
                                          node.qos)
        self.gid = gid_of(self.token_key)
        self._gid_field = attachment(0, 0, self.gid)[16:]  # its last two fields (length byte, GID), packed once
        self.seq = 0
        # as rmw_zenoh maps the QoS: keep-last history drops under congestion (never blocks),
        # best effort uses Zenoh's best-effort reliability (a reliable link still delivers)
        opts = {"congestion_control": zenoh.CongestionControl.DROP,
                "reliability": (zenoh.Reliability.BEST_EFFORT if node.cfg.qos.reliability == "best_effort"
                                else zenoh.Reliability.RELIABLE)}
        s = node.session
        self.pub = s.declare_publisher(self.key, **opts) if node.rmw else None
        self.bridge_pub = s.declare_publisher(self.bridge_key, **opts) if node.bridge else None
        self.token: Any = None

    def put(self, payload: bytes) -> None:
        self.send(payload, self.next_attachment())

    def next_attachment(self) -> bytes | None:
        """The next sample's rmw_zenoh attachment (:func:`service.ros2_graph.attachment`: the
        sequence number counted here, the wall clock now), None without an rmw_zenoh publisher."""
        if self.pub is None:
            return None
        self.seq += 1
        return _ATT.pack(self.seq, time.time_ns(), self._gid_field)

    def send(self, payload: bytes, att: bytes | None) -> None:
        """``payload`` on the rmw_zenoh key with ``att``, and/or on the bridge's key without."""
        pub = self.pub
        if pub is not None:
            pub.put(payload, attachment=att)
        pub = self.bridge_pub
        if pub is not None:
            pub.put(payload)

    def set_alive(self, alive: bool) -> None:
        if not self.node.rmw:
            return
        if alive and self.token is None:
            self.token = self.node.session.liveliness().declare_token(self.token_key)
        elif not alive and self.token is not None:
            tok, self.token = self.token, None
            tok.undeclare()

    def close(self) -> None:
        for ent in (self.token, self.pub, self.bridge_pub):
            if ent is not None:
                try:
                    ent.undeclare()
                except Exception:  # noqa: BLE001
                    pass
        self.token = self.pub = self.bridge_pub = None


class Ros2DeviceSink:
    """One device's ``Imu`` and ``MagneticField`` publishers: a :class:`service.output.Sink`.

    ``settings`` (the device's filter settings) give the covariances that are not the
    filter's state: the gyro's white noise over the measured sample interval
    (``gyro_noise_rad_s_sqrt_hz^2 / (2 dt)``), ``accel_noise_m_s2^2`` and
    ``(mag_noise_uT * 1e-6)^2``; None leaves them unknown (zeros).

    The hand-off to the sink's thread is a ``queue.SimpleQueue`` (C: a put is one call
    without a Python lock, and wakes the thread only when it waits), bounded to
    ``queue_size`` records by dropping the oldest (counted in :attr:`stats`).
    """

    def __init__(self, node: Ros2Node, device: str, dcfg: DeviceRos2Config, *, settings: FilterSettings | None = None,
                 queue_size: int = 512, stall_s: float = STALL_S):
        if int(queue_size) != queue_size or queue_size <= 0:
            raise ValueError(f"queue_size must be a positive integer, got {queue_size!r}")
        self.node = node
        self.device = device
        self.cfg = dcfg
        self.stall_s = float(stall_s)
        self._settings = settings
        accel_var = None if settings is None else settings.accel_noise_m_s2 ** 2
        mag_var = None if settings is None else (settings.mag_noise_uT * 1e-6) ** 2
        self.encoder = RecordEncoder(ImuPacker(dcfg.frame_id, None, accel_var), MagPacker(dcfg.frame_id, mag_var))
        self.imu = Ros2Topic(node, dcfg.topic, IMU_TYPE, IMU_TYPE_HASH)
        self.mag = Ros2Topic(node, dcfg.mag_topic, MAG_TYPE, MAG_TYPE_HASH)
        self._rmw = self.imu.pub is not None  # attachments for rmw_zenoh's keys (both topics alike)
        self._period = None if dcfg.rate_hz is None else 1.0 / float(dcfg.rate_hz)
        self._next_t: float | None = None
        self._next_mag_t: float | None = None
        self._rate_t0: float | None = None
        self._rate_n = 0
        # the measurement of the sample interval still to make (device thread)
        self._measuring = settings is not None
        self.queue_size = int(queue_size)
        self._q: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self.dropped = 0  # written by the device thread only
        self.published = {"imu": 0, "mag": 0}
        self.errors = 0
        self._errlog = RateLimitedLog(log)
        self._alive = False
        self._last_mono = 0.0
        self._closing = False
        self._thread = threading.Thread(target=self._run, name=f"ahrsd-ros2-{device}", daemon=True)
        self._thread.start()

    @property
    def imu_packer(self) -> ImuPacker:
        return self.encoder.imu_packer

    @property
    def mag_packer(self) -> MagPacker:
        return self.encoder.mag_packer

    @property
    def stamps(self) -> StampMapper:
        return self.encoder.stamps

    @property
    def backlog(self) -> int:
        """Records queued for the sink's thread."""
        return self._q.qsize()

    @property
    def stats(self) -> dict[str, Any]:
        return {"published": dict(self.published), "dropped_oldest": self.dropped, "errors": self.errors,
                "alive": self._alive}

    # -- the device thread ---------------------------------------------------------------
    def _due(self, t: float, nxt: float | None) -> tuple[bool, float | None]:
        """Decimation on sample time, as the attitude's (resync after a gap or a reset)."""
        period = self._period
        if period is None:
            return True, None
        if nxt is None or t >= nxt - 1e-3 * period or t < nxt - 2.0 * period:
            if nxt is None or t - nxt > period or t < nxt - 2.0 * period:
                nxt = t
            return True, nxt + period
        return False, nxt

    def write(self, record: OutputRecord) -> None:
        if record.out is None:
            return
        if self._measuring:
            self._gyro_rate(record.t_s)
        if self._period is None:  # every record: the fast path
            item = (record, True, True)  # the sink's thread skips the MagneticField of a sample without a reading
        else:
            t = record.t_s
            due, self._next_t = self._due(t, self._next_t)
            mag_due = False
            if record.sample.mag_uT is not None:
                mag_due, self._next_mag_t = self._due(t, self._next_mag_t)
            if not (due or mag_due):
                return
            item = (record, due, mag_due)
        q = self._q
        q.put(item)
        if q.qsize() > self.queue_size:
            self._drop_oldest()

    def _drop_oldest(self) -> None:
        try:
            self._q.get_nowait()  # the sink's thread may have taken it meanwhile: nothing to drop then
        except queue.Empty:
            return
        self.dropped += 1

    # -- the sink's thread ---------------------------------------------------------------
    def _run(self) -> None:
        name_os_thread()
        get = self._q.get
        encode, send = self._encode, self._send  # _publish, one call fewer
        monotonic = time.monotonic
        while True:
            try:
                item = get(True, 0.1)
            except queue.Empty:
                if self._alive and monotonic() - self._last_mono > self.stall_s:
                    self._set_alive(False)
                if self._closing:
                    return
                continue
            if self._closing:
                return
            self._last_mono = monotonic()
            if not self._alive:
                self._set_alive(True)
            try:
                send(*encode(*item))
            except Exception as e:  # noqa: BLE001 - counted and logged, the thread goes on
                self.errors += 1
                self._errlog.warning("ros2", "%s: ROS 2 publishing failed (%d so far): %s", self.device, self.errors, e)

    def _set_alive(self, alive: bool) -> None:
        self._alive = alive
        for topic in (self.imu, self.mag):
            try:
                topic.set_alive(alive)
            except Exception as e:  # noqa: BLE001
                self.errors += 1
                self._errlog.warning("ros2-token", "%s: ROS 2 liveliness token failed: %s", self.device, e)
        log.debug("%s: ROS 2 publisher tokens %s", self.device, "declared" if alive else "undeclared")

    def _gyro_rate(self, t: float) -> None:
        """Measure the sample interval over the first records (device thread); then the
        gyro covariance (the packer is replaced whole: one attribute write)."""
        if self._rate_t0 is None:
            self._rate_t0 = t
            return
        self._rate_n += 1
        if self._rate_n == RATE_SAMPLES:
            self._measuring = False
            dt = (t - self._rate_t0) / RATE_SAMPLES
            if dt > 0 and math.isfinite(dt):
                var = self._settings.gyro_noise_rad_s_sqrt_hz ** 2 / (2.0 * dt)
                self.encoder.imu_packer = ImuPacker(self.cfg.frame_id, var, self._settings.accel_noise_m_s2 ** 2)

    def _encode(self, rec: OutputRecord, imu: bool, mag: bool) -> tuple[bytes | None, bytes | None,
                                                                          bytes | None, bytes | None]:
        """The messages of a record and their attachments: ``(Imu, its attachment,
        MagneticField, its attachment)``, None for what is not sent."""
        imu_b, mag_b = self.encoder.encode(rec, imu, mag)
        imu_att = mag_att = None
        if self._rmw:  # Ros2Topic.next_attachment, inline; one source timestamp for both
            now_ns = time.time_ns()
            if imu_b is not None:
                t = self.imu
                t.seq += 1
                imu_att = _ATT.pack(t.seq, now_ns, t._gid_field)
            if mag_b is not None:
                t = self.mag
                t.seq += 1
                mag_att = _ATT.pack(t.seq, now_ns, t._gid_field)
        return imu_b, imu_att, mag_b, mag_att

    def _send(self, imu_b: bytes | None, imu_att: bytes | None, mag_b: bytes | None, mag_att: bytes | None) -> None:
        if imu_b is not None:
            self.imu.send(imu_b, imu_att)
            self.published["imu"] += 1
        if mag_b is not None:
            self.mag.send(mag_b, mag_att)
            self.published["mag"] += 1

    def _publish(self, rec: OutputRecord, imu: bool, mag: bool) -> None:
        self._send(*self._encode(rec, imu, mag))

    def _stop_thread(self, timeout_s: float) -> None:
        """The sink's thread ends after the record it is publishing (what is queued is not sent)."""
        self._closing = True
        self._q.put(_STOP)
        self._thread.join(timeout_s)

    def close(self, timeout_s: float = 0.5) -> None:
        """Stop the thread (what is still queued is not sent), undeclare tokens and publishers."""
        self._stop_thread(timeout_s)
        for topic in (self.imu, self.mag):
            topic.close()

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
import threading
import time
from typing import Any

import zenoh

from ahrs.types import FilterSettings
from drivers.base import RateLimitedLog
from drivers.flow import DropOldestQueue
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
    StampMapper,
    dds_type_name,
)

__all__ = ["Ros2Node", "Ros2DeviceSink", "Ros2Topic", "STALL_S", "rmw_qos"]

log = logging.getLogger("ahrsd.ros2")

STALL_S = 1.0  # no record for this long: the device stopped streaming (as the worker's stall)
RATE_SAMPLES = 50  # records over which the sample interval is measured for the gyro covariance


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
        if self.pub is not None:
            self.seq += 1
            self.pub.put(payload, attachment=attachment(self.seq, time.time_ns(), self.gid))
        if self.bridge_pub is not None:
            self.bridge_pub.put(payload)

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
    """

    def __init__(self, node: Ros2Node, device: str, dcfg: DeviceRos2Config, *, settings: FilterSettings | None = None,
                 queue_size: int = 512, stall_s: float = STALL_S):
        self.node = node
        self.device = device
        self.cfg = dcfg
        self.stall_s = float(stall_s)
        self._settings = settings
        accel_var = None if settings is None else settings.accel_noise_m_s2 ** 2
        mag_var = None if settings is None else (settings.mag_noise_uT * 1e-6) ** 2
        self.imu_packer = ImuPacker(dcfg.frame_id, None, accel_var)
        self.mag_packer = MagPacker(dcfg.frame_id, mag_var)
        self.imu = Ros2Topic(node, dcfg.topic, IMU_TYPE, IMU_TYPE_HASH)
        self.mag = Ros2Topic(node, dcfg.mag_topic, MAG_TYPE, MAG_TYPE_HASH)
        self.stamps = StampMapper()
        self._period = None if dcfg.rate_hz is None else 1.0 / float(dcfg.rate_hz)
        self._next_t: float | None = None
        self._next_mag_t: float | None = None
        self._rate_t0: float | None = None
        self._rate_n = 0
        self.dropped = 0
        self.published = {"imu": 0, "mag": 0}
        self.errors = 0
        self._errlog = RateLimitedLog(log)
        self.queue: DropOldestQueue[Any] = DropOldestQueue(queue_size, on_drop=self._on_drop)
        self._alive = False
        self._last_mono = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"ahrsd-ros2-{device}", daemon=True)
        self._thread.start()

    def _on_drop(self, gone: list) -> None:
        self.dropped += len(gone)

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
        t = record.t_s
        if self._rate_n < RATE_SAMPLES and self._settings is not None:
            self._gyro_rate(t)
        if self._period is None:  # every record: the fast path
            self.queue.put((record, True, record.sample.mag_uT is not None))
            return
        due, self._next_t = self._due(t, self._next_t)
        mag_due = False
        if record.sample.mag_uT is not None:
            mag_due, self._next_mag_t = self._due(t, self._next_mag_t)
        if due or mag_due:
            self.queue.put((record, due, mag_due))

    # -- the sink's thread ---------------------------------------------------------------
    def _run(self) -> None:
        while True:
            item = self.queue.get(0.1)
            now = time.monotonic()
            if item is None:
                if self._alive and now - self._last_mono > self.stall_s:
                    self._set_alive(False)
                if self._stop.is_set():
                    return
                continue
            if item == "stop":
                return
            self._last_mono = now
            if not self._alive:
                self._set_alive(True)
            try:
                self._publish(*item)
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
            dt = (t - self._rate_t0) / RATE_SAMPLES
            if dt > 0 and math.isfinite(dt):
                var = self._settings.gyro_noise_rad_s_sqrt_hz ** 2 / (2.0 * dt)
                self.imu_packer = ImuPacker(self.cfg.frame_id, var, self._settings.accel_noise_m_s2 ** 2)

    def _publish(self, rec: OutputRecord, imu: bool, mag: bool) -> None:
        stamp = self.stamps.stamp(rec.t_s, rec.host_unix_s)
        if imu:
            self.imu.put(self.imu_packer.pack(stamp, rec.quat_wxyz, rec.out.attitude_sigma_deg, rec.gyro_rad_s,
                                              rec.accel_m_s2))
            self.published["imu"] += 1
        if mag:
            m = rec.mag_uT
            if m is not None:
                self.mag.put(self.mag_packer.pack(stamp, m))
                self.published["mag"] += 1

    def close(self, timeout_s: float = 0.5) -> None:
        """Stop the thread (what is still queued is not sent), undeclare tokens and publishers."""
        self._stop.set()
        self.queue.put_priority("stop")
        self._thread.join(timeout_s)
        for topic in (self.imu, self.mag):
            topic.close()

"""Zenoh, the product's interface: session, per-device publishers, queryables, liveliness.

* :func:`build_zenoh_config`: ``zenoh.Config`` from :class:`service.config.ZenohConfig`
  (optional passthrough file, then mode / listen / connect / multicast scouting, then the
  ``json5`` key/value pairs).
* :class:`DeviceChannel`: everything one device has on Zenoh, and its
  :class:`service.output.Sink`. The device thread only *enqueues* (``write(record)``,
  ``publish_*``): a bounded queue with drop-oldest feeds a publisher thread that encodes
  and puts, so publishing never blocks the filter (the queue is
  :class:`drivers.flow.DropOldestQueue`). Drops are counted per kind (``stats``, published
  in ``status``). Replies to commands, the liveliness token, and the ``status`` and
  ``calibration`` publications go through the queue's priority lane on the same thread,
  never dropped (a pending status or calibration is replaced by a newer one of its kind).

Keys under ``<prefix>`` (default ``ahrs/<device>``): publications ``attitude``, ``imu``,
``calibration``, ``status``; queryables ``calibration``, ``status``, ``config`` and
``cmd/<name>``; liveliness token ``alive``. The payload schemas are in
:mod:`service.payloads`.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from typing import Any, Callable, Sequence

import zenoh

from drivers.base import RateLimitedLog
from drivers.flow import DropOldestQueue
from drivers.threadname import name_os_thread
from service.config import ConfigError, ZenohConfig
from service.output import OutputRecord
from service.payloads import attitude_dict, encode_attitude, encode_imu, imu_dict, to_json

__all__ = ["ZenohOpenError", "build_zenoh_config", "open_session", "DeviceChannel", "JSON", "BINARY"]

log = logging.getLogger("ahrsd.zenoh")

JSON = zenoh.Encoding.APPLICATION_JSON
BINARY = zenoh.Encoding.APPLICATION_OCTET_STREAM


class ZenohOpenError(RuntimeError):
    """The Zenoh session could not be opened (port in use, bad endpoint...)."""


def build_zenoh_config(zc: ZenohConfig) -> zenoh.Config:
    """The session config; raises :class:`ConfigError` naming the offending ``zenoh`` key."""
    if zc.config_file is not None:
        try:
            conf = zenoh.Config.from_file(str(zc.config_file))
        except Exception as e:  # zenoh.ZError and OSError
            raise ConfigError(f"cannot load the Zenoh config file {zc.config_file}: {e}", key="zenoh.config_file") from None
    else:
        conf = zenoh.Config()
    eff = zc.effective()
    items: list[tuple[str, str, str]] = []
    if eff["mode"] is not None:
        items.append(("zenoh.mode", "mode", json.dumps(eff["mode"])))
    if eff["listen"] is not None:
        items.append(("zenoh.listen", "listen/endpoints", json.dumps(eff["listen"])))
    if eff["connect"] is not None:
        items.append(("zenoh.connect", "connect/endpoints", json.dumps(eff["connect"])))
    if eff["scouting"] is not None:
        items.append(("zenoh.scouting", "scouting/multicast/enabled", json.dumps(bool(eff["scouting"]))))
    for k, v in zc.json5:
        items.append((f"zenoh.json5.{k}", k, v))
    for name, key, value in items:
        try:
            conf.insert_json5(key, value)
        except Exception as e:  # zenoh.ZError
            raise ConfigError(f"Zenoh rejected {key} = {value}: {e}", key=name) from None
    return conf


def open_session(zc: ZenohConfig) -> zenoh.Session:
    conf = build_zenoh_config(zc)
    try:
        return zenoh.open(conf)
    except Exception as e:  # zenoh.ZError
        raise ZenohOpenError(f"cannot open the Zenoh session: {e}") from None


Item = tuple[str, Any]  # (kind, payload) on the publisher queue
PUBLISH_BATCH = 64  # most items the publisher thread takes from its queue at once


class _KindCounter:
    """``on_drop`` of the publisher queue: counts the dropped items per kind."""

    def __init__(self) -> None:
        self.dropped: dict[str, int] = {}

    def __call__(self, gone: list[Item]) -> None:  # under the queue's lock: cheap
        for kind, _ in gone:
            self.dropped[kind] = self.dropped.get(kind, 0) + 1


# Called by the queryable callbacks (Zenoh threads); all must be cheap and thread-safe.
SnapshotFn = Callable[[], dict[str, Any]]
CommandFn = Callable[[str, dict[str, Any], Any], None]  # (name, args, reply handle)


def _of_kind(kind: str) -> Callable[[Any], bool]:
    return lambda item: item[0] == kind


class DeviceChannel:
    """One device's Zenoh entities and its publisher thread; the Zenoh :class:`~service.output.Sink`.

    ``attitude_rate_hz`` decimates ``<prefix>/attitude`` on sample time (None: every
    initialised record); ``publish_imu`` publishes every record on ``<prefix>/imu``.
    """

    def __init__(self, session: zenoh.Session, device: str, prefix: str, *, binary: bool, queue_size: int,
                 publish_imu: bool, status_fn: SnapshotFn, calibration_fn: SnapshotFn, config_fn: SnapshotFn,
                 command_fn: CommandFn, attitude_rate_hz: float | None = None):
        self.session = session
        self.device = device
        self.prefix = prefix
        self.binary = binary
        self._period = None if attitude_rate_hz is None else 1.0 / float(attitude_rate_hz)
        self._next_pub_t: float | None = None
        self._status_fn, self._calibration_fn, self._config_fn, self._command_fn = (
            status_fn, calibration_fn, config_fn, command_fn)
        # data in the normal lane (drop-oldest when full, drops counted per kind); replies,
        # liveliness and stop in the priority lane (never dropped, served first)
        self._drops = _KindCounter()
        self.queue: DropOldestQueue[Item] = DropOldestQueue(queue_size, on_drop=self._drops)
        self.published: dict[str, int] = {}
        self.errors: dict[str, int] = {}
        self._errlog = RateLimitedLog(log)  # one line per kind every 5 s
        self._seq: dict[str, int] = {"attitude": 0, "imu": 0, "status": 0, "calibration": 0}
        self._token: Any = None
        self._stop = threading.Event()
        self.ros2_stats: SnapshotFn | None = None  # set by the daemon: shown under status.publish.ros2
        data_enc = BINARY if binary else JSON
        cc = zenoh.CongestionControl.DROP
        # status and calibration: Zenoh's default (DROP) let the transport discard a put
        # when its queue was full of attitude behind a slow subscriber, after it was counted
        # as published (bench_soak lost 1 in ~1,800). BLOCK waits for room instead (Zenoh
        # closes a link blocked for 5 s), and DATA_HIGH gives them their own transmit queue,
        # served before the attitude's, so the wait is short.
        ctl = {"encoding": JSON, "congestion_control": zenoh.CongestionControl.BLOCK,
               "priority": zenoh.Priority.DATA_HIGH, "reliability": zenoh.Reliability.RELIABLE}
        self._pubs: dict[str, Any] = {
            "attitude": session.declare_publisher(f"{prefix}/attitude", encoding=data_enc, congestion_control=cc),
            "calibration": session.declare_publisher(f"{prefix}/calibration", **ctl),
            "status": session.declare_publisher(f"{prefix}/status", **ctl),
        }
        if publish_imu:
            self._pubs["imu"] = session.declare_publisher(f"{prefix}/imu", encoding=data_enc, congestion_control=cc)
        self._queryables = [
            session.declare_queryable(f"{prefix}/status", self._answer(self._status_fn, f"{prefix}/status")),
            session.declare_queryable(f"{prefix}/calibration",
                                      self._answer(self._calibration_fn, f"{prefix}/calibration")),
            session.declare_queryable(f"{prefix}/config", self._answer(self._config_fn, f"{prefix}/config")),
            session.declare_queryable(f"{prefix}/cmd/*", self._on_command),
        ]
        self._thread = threading.Thread(target=self._run, name=f"ahrsd-pub-{device}", daemon=True)
        self._thread.start()

    # -- from the device thread: enqueue only ------------------------------------------
    def write(self, record: OutputRecord) -> None:
        """The sink: queue the record's ``attitude`` (when due) and ``imu`` messages."""
        self.write_many((record,))

    def write_many(self, records: Sequence[OutputRecord]) -> None:
        """:meth:`write` for each record of one read batch, in order, in one queue put
        (one lock and one wake-up of the publisher per batch instead of per sample)."""
        items: list[Item] = []
        period = self._period
        imu = "imu" in self._pubs
        for record in records:
            if record.out is not None:
                if period is None:
                    items.append(("attitude", record))
                else:
                    # decimation on sample time: publish when due; resync after a gap or a
                    # time reset so that no burst follows
                    t = record.t_s
                    nxt = self._next_pub_t
                    if nxt is None or t >= nxt - 1e-3 * period or t < nxt - 2.0 * period:
                        items.append(("attitude", record))
                        if nxt is None or t - nxt > period or t < nxt - 2.0 * period:
                            nxt = t
                        self._next_pub_t = nxt + period
            if imu:
                items.append(("imu", record))
        if items:
            self.queue.put_many(items)

    def publish_calibration(self, d: dict[str, Any]) -> None:
        """Priority lane, latest wins: never dropped behind attitude under load."""
        self.queue.put_priority(("calibration", d), replaces=_of_kind("calibration"))

    def publish_status(self, d: dict[str, Any]) -> None:
        """Priority lane, latest wins: never dropped behind attitude under load."""
        self.queue.put_priority(("status", d), replaces=_of_kind("status"))

    def set_alive(self, alive: bool) -> None:
        self.queue.put_priority(("alive", bool(alive)))

    def reply(self, query: Any, d: dict[str, Any]) -> None:
        """Answer a query (from any thread): queued to the publisher thread."""
        self.queue.put_priority(("reply", (query, d)))

    @property
    def stats(self) -> dict[str, Any]:
        st = {
            "queue_len": len(self.queue),
            "queue_size": self.queue.maxlen,
            "queue_high_water": self.queue.high_water,
            "dropped_oldest": dict(self._drops.dropped),
            "published": dict(self.published),
            "errors": dict(self.errors),
        }
        if self.ros2_stats is not None:  # the device's ROS 2 sink, when [ros2] is on
            st["ros2"] = self.ros2_stats()
        return st

    # -- Zenoh callbacks (Zenoh's threads) ----------------------------------------------
    def _answer(self, fn: SnapshotFn, key: str) -> Callable[[Any], None]:
        # reply on the concrete key: the query's may be a wildcard (ahrs/*/status)
        def cb(query: Any) -> None:
            try:
                payload = to_json(fn())
                query.reply(key, payload, encoding=JSON)
            except Exception as e:  # noqa: BLE001 - a failing answer must not kill Zenoh's thread
                log.exception("answering %s failed", query.key_expr)
                try:
                    query.reply_err(to_json({"ok": False, "error": str(e)}), encoding=JSON)
                except Exception:  # noqa: BLE001
                    pass

        return cb

    def _on_command(self, query: Any) -> None:
        key = str(query.key_expr)
        name = key.rsplit("/", 1)[-1]
        if "*" in name or "$" in name:
            self.reply(query, {"ok": False, "command": name, "refused": "name one command: <prefix>/cmd/<name>"})
            return
        args: dict[str, Any] = {}
        try:
            for k, v in query.parameters:
                args[k] = v
            if query.payload is not None:
                raw = query.payload.to_bytes()
                if raw.strip():
                    try:
                        body = json.loads(raw)
                    except ValueError:
                        body = raw.decode("utf-8", "replace").strip()
                    if isinstance(body, dict):
                        args.update(body)
                    else:
                        args["value"] = body
        except Exception as e:  # noqa: BLE001
            self.reply(query, {"ok": False, "command": name, "error": f"cannot read the query: {e}"})
            return
        try:
            self._command_fn(name, args, query)
        except Exception as e:  # noqa: BLE001
            log.exception("command %s failed", name)
            self.reply(query, {"ok": False, "command": name, "error": str(e)})

    # -- the publisher thread -------------------------------------------------------------
    def _count(self, table: dict[str, int], kind: str) -> None:
        table[kind] = table.get(kind, 0) + 1

    def _run(self) -> None:
        name_os_thread()
        # the items waiting, up to PUBLISH_BATCH at once (priority lane first, as one get()
        # after another would give them): one lock and one wake-up per batch the device
        # thread put; a status put meanwhile waits at most one such batch
        while True:
            items = self.queue.get_many(0.2, PUBLISH_BATCH)
            if not items:
                if self._stop.is_set():
                    return
                continue
            for k, (kind, payload) in enumerate(items):
                if kind == "stop":
                    deadline = time.monotonic() + float(payload or 0.2)
                    for item in items[k + 1:]:  # taken from the queue already: published first
                        if time.monotonic() >= deadline:
                            break
                        self._handle_counted(*item)
                    self._drain(deadline=deadline)
                    return
                try:
                    self._handle(kind, payload)
                except Exception as e:  # noqa: BLE001 - counted and logged, the thread goes on
                    self._count(self.errors, kind)
                    self._errlog.warning(kind, "%s: publishing %s failed (%d so far): %s", self.device, kind,
                                         self.errors[kind], e)

    def _handle_counted(self, kind: str, payload: Any) -> None:
        try:
            self._handle(kind, payload)
        except Exception:  # noqa: BLE001
            self._count(self.errors, kind)

    def _drain(self, deadline: float) -> None:
        """At close: publish what is still queued (last status...) until ``deadline``."""
        while time.monotonic() < deadline:
            item = self.queue.get(0.0)
            if item is None or item[0] == "stop":
                return
            self._handle_counted(*item)

    def _handle(self, kind: str, payload: Any) -> None:
        if kind == "attitude":
            seq = self._seq["attitude"]
            self._seq["attitude"] = seq + 1
            self._pubs["attitude"].put(encode_attitude(attitude_dict(payload, seq), self.binary))
        elif kind == "imu":
            seq = self._seq["imu"]
            self._seq["imu"] = seq + 1
            self._pubs["imu"].put(encode_imu(imu_dict(payload, seq), self.binary))
        elif kind in ("calibration", "status"):
            # numbered when put (a replaced pending one takes no number): a gap is a loss
            seq = self._seq[kind]
            self._seq[kind] = seq + 1
            self._pubs[kind].put(to_json(dict(payload, seq=seq)))
        elif kind == "alive":
            if payload and self._token is None:
                self._token = self.session.liveliness().declare_token(f"{self.prefix}/alive")
                log.debug("%s: streaming (liveliness %s/alive declared)", self.device, self.prefix)
            elif not payload and self._token is not None:
                tok, self._token = self._token, None
                tok.undeclare()
                log.debug("%s: not streaming (liveliness %s/alive undeclared)", self.device, self.prefix)
        elif kind == "reply":
            query, d = payload
            query.reply(query.key_expr, to_json(d), encoding=JSON)
            query.drop()
        else:
            raise ValueError(f"unknown queue item {kind!r}")
        self._count(self.published, kind)

    def close(self, timeout_s: float = 0.5) -> None:
        """Flush the control queue (replies, liveliness), stop the thread, undeclare all."""
        self.set_alive(False)
        self.queue.put_priority(("stop", min(0.2, timeout_s / 2)))
        self._stop.set()
        self._thread.join(timeout_s)
        if self._token is not None:
            try:
                self._token.undeclare()
            except Exception:  # noqa: BLE001
                pass
            self._token = None
        for q in self._queryables:
            try:
                q.undeclare()
            except Exception:  # noqa: BLE001
                pass
        for p in self._pubs.values():
            try:
                p.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self._queryables = []
        self._pubs = {}


def now_pair() -> tuple[float, float]:
    """(host monotonic s, host unix s) taken together."""
    return time.monotonic(), time.time()

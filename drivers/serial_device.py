"""A device on a serial port, built from a link and a protocol.

* The :class:`~drivers.serial_link.SerialLink` is the port (open, read, write, close).
* The :class:`Protocol` turns bytes into :class:`~drivers.sample.Sample` objects and knows
  the device's commands; it declares its counters up front.
* The :class:`SerialDevice` owns the link, the reader thread, the reconnect back-off, the
  sample queue, the time line and the counters, and hands the protocol a
  :class:`ProtocolContext` (counters, the drop helper, a way to write).

A new serial protocol is one class (a :class:`Protocol` subclass implementing ``feed``)
and one registration (:func:`drivers.registry.register_serial_protocol`).

Life cycle:

* The constructor attaches the protocol, opens the port; failing that is the only error
  raised (:class:`~drivers.base.DeviceOpenError`).  Then ``protocol.on_connect()`` runs
  and the reader thread starts.
* The reader thread reads whatever bytes are waiting (``read(in_waiting or 1)`` with a
  short timeout, so latency stays low and ``close()`` is noticed quickly), hands them to
  ``protocol.feed`` and queues the samples (bounded; the oldest are dropped when the
  consumer falls behind, ``drops_queue_full``).
* A read error (unplugged USB adapter, pty whose writer went away, socket closed) marks
  the device disconnected (``connected`` False, ``disconnects`` counted, logged) and the
  thread retries opening the same port after 0.1 s, doubling up to 2 s between attempts
  (:class:`~drivers.flow.Backoff`); on success ``reconnects`` is counted,
  ``protocol.reset()`` forgets partial frames and ``protocol.on_connect()`` runs again.
* ``close()`` cancels a blocking read, stops the thread and returns within ~0.5 s.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import threading
import time
from dataclasses import dataclass
from typing import Callable

from drivers.base import (
    BASE_COUNTERS,
    Counters,
    Device,
    DeviceClosed,
    DeviceNotConnected,
    DeviceOpenError,
    Drops,
    RateLimitedLog,
    SampleQueue,
    Timeline,
    count_flags,
)
from drivers.flow import Backoff
from drivers.sample import Sample
from drivers.serial_link import OPEN_ERRORS, SerialLink
from drivers.threadname import name_os_thread

__all__ = ["SerialDevice", "Protocol", "ProtocolContext", "SERIAL_COUNTERS", "BACKOFF_MIN_S", "BACKOFF_MAX_S"]

log = logging.getLogger(__name__)

BACKOFF_MIN_S = 0.1
BACKOFF_MAX_S = 2.0
_CLOSE_JOIN_S = 0.4

# Counters of every serial device, besides BASE_COUNTERS and the protocol's own.
SERIAL_COUNTERS: tuple[str, ...] = ("bytes", "internal_errors")


@dataclass(frozen=True)
class ProtocolContext:
    """What a protocol gets from its device (:meth:`Protocol.attach`).

    Attributes:
        name: the device name, for log lines.
        counters: the device's counters (the protocol's declared ones among them).
        drops: count-and-log for dropped input (:class:`~drivers.base.Drops`).
        rlog: rate-limited log for anything else worth a line.
        write: send bytes to the device; raises :class:`~drivers.base.DeviceNotConnected`
            while the port is lost and :class:`~drivers.base.DeviceClosed` after close.
        is_closed: True once the device is closed.
    """

    name: str
    counters: Counters
    drops: Drops
    rlog: RateLimitedLog
    write: Callable[[bytes], None]
    is_closed: Callable[[], bool]


class Protocol:
    """A serial protocol: bytes in, samples out (and commands, if the device takes any).

    Subclasses set :attr:`name` and :attr:`counters` and implement :meth:`feed`; the other
    methods have do-nothing defaults.  The device calls :meth:`attach` once, before the
    port opens, then :meth:`feed` from its reader thread.

    Attributes:
        name: short device name for logs and threads (e.g. ``vn100``).
        counters: the protocol's own counter names (besides ``BASE_COUNTERS``, which
            include every ``drops_<reason>`` of :data:`~drivers.base.DROP_REASONS`).
        rate_hz: nominal sample rate if known (time-gap detection), else None (learned).
    """

    name: str = "serial"
    counters: tuple[str, ...] = ()
    rate_hz: float | None = None
    ctx: ProtocolContext

    def attach(self, ctx: ProtocolContext) -> None:
        """Receive the device's counters, drop helper and writer (before the port opens)."""
        self.ctx = ctx

    def feed(self, data: bytes, t_arrival: float) -> list[Sample]:
        """Turn received bytes into samples.

        Samples with ``device_time`` False are re-stamped by the device with host arrival
        times spread over the burst; bad input is dropped with ``self.ctx.drops``.
        """
        raise NotImplementedError

    def reset(self) -> None:
        """Forget partial lines/packets (after a reconnect)."""

    def on_connect(self) -> None:
        """After every successful (re)open, before reading resumes (e.g. configure)."""

    def on_close(self) -> None:
        """The device is closing: wake anything waiting (e.g. a command's reply)."""


class SerialDevice(Device):
    """A serial-port device: a :class:`SerialLink` read by a thread through a :class:`Protocol`.

    Args:
        url: the device URL (for logs and ``Device.url``).
        link: the port.
        protocol: the protocol (a fresh object, attached to this device only).
    """

    def __init__(self, url: str, link: SerialLink, protocol: Protocol) -> None:
        self.url = url
        # log lines name the device (its port), not only the protocol: two VN-100s differ
        self.name = f"{protocol.name} {link.port}"
        self.link = link
        self.protocol = protocol
        self._counters = Counters((*BASE_COUNTERS, *SERIAL_COUNTERS,
                                   *(c for c in protocol.counters if c not in BASE_COUNTERS + SERIAL_COUNTERS)))
        self._queue = SampleQueue(self._counters)
        self._timeline = Timeline(protocol.rate_hz)
        self._stop = threading.Event()
        self._closed = False
        self._close_lock = threading.Lock()
        self._rlog = RateLimitedLog(logging.getLogger(f"drivers.{protocol.name}"))
        self._drops = Drops(self._counters, self._rlog, self.name)
        protocol.attach(ProtocolContext(self.name, self._counters, self._drops, self._rlog, self.write,
                                        lambda: self._closed))
        try:
            link.open()
        except OPEN_ERRORS as e:
            raise DeviceOpenError(f"{protocol.name}: cannot open {link.port!r} ({url}): {e}") from e
        log.info("%s: opened (%s)", self.name, url)
        self._thread = threading.Thread(target=self._run, name=f"{self.name}-reader", daemon=True)
        protocol.on_connect()
        self._thread.start()

    @property
    def port(self) -> str:
        return self.link.port

    # -- Device ------------------------------------------------------------------------
    def read(self, timeout_s: float) -> list[Sample]:
        return self._queue.get(timeout_s)

    def close(self) -> None:
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
        self._stop.set()
        self._queue.close()
        self.protocol.on_close()
        self.link.cancel_read()
        if threading.current_thread() is not self._thread:
            self._thread.join(_CLOSE_JOIN_S)
        if self._thread.is_alive():
            self.link.close()  # the reader is stuck somewhere: pull the port from under it
        log.info("%s: closed", self.name)

    @property
    def stats(self) -> dict[str, int]:
        return self._counters.snapshot()

    @property
    def connected(self) -> bool:
        return self.link.is_open and not self._closed

    def write(self, data: bytes) -> None:
        """Send bytes to the device; raises DeviceNotConnected while it is lost, DeviceClosed after close."""
        if self._closed:
            raise DeviceClosed(f"{self.name} is closed")
        try:
            self.link.write(data)
        except DeviceNotConnected as e:
            raise DeviceNotConnected(f"{self.name}: {e}") from e.__cause__

    send = write  # raw bytes, e.g. a hand-made command ending in CR LF; replies are not awaited

    # -- reader thread -------------------------------------------------------------------
    def _run(self) -> None:
        name_os_thread("rd-" + (os.path.basename(self.link.port.rstrip("/")) or self.link.port))  # rd-ttyUSB0
        backoff = Backoff(BACKOFF_MIN_S, BACKOFF_MAX_S)
        try:
            while not self._stop.is_set():
                try:
                    data = self.link.read()
                except Exception as e:  # noqa: BLE001 (SerialException, OSError, or a port closed under us)
                    if self._stop.is_set():
                        break
                    self._lost(e)
                    continue
                if data is None:  # lost: wait, then try to reopen
                    if self._stop.wait(backoff.next_delay()):
                        break
                    if self._try_reopen():
                        backoff.reset()
                    continue
                if data:
                    self._handle(data, time.monotonic())
        finally:
            self.link.close()

    def _handle(self, data: bytes, t_arrival: float) -> None:
        self._counters.inc("bytes", len(data))
        try:
            samples = self.protocol.feed(data, t_arrival)
        except Exception:  # noqa: BLE001 (a parser bug must not kill the reader thread)
            self._counters.inc("internal_errors")
            self._rlog.log(logging.ERROR, "internal", "%s: error processing %r", self.name, data[:64], exc_info=True)
            return
        if not samples:
            return
        n_host = sum(1 for s in samples if not s.device_time)
        host_t = iter(self._timeline.host_times(n_host, t_arrival)) if n_host else None
        out = []
        check = self._timeline.check
        counters = self._counters
        for s in samples:
            t = s.t_s if s.device_time else next(host_t)  # type: ignore[arg-type]
            flags = check(t, host_time=not s.device_time)
            count_flags(counters, flags)
            # a device-time sample with nothing flagged is kept as it is (replace() costs
            # more than the rest of this loop)
            same = t == s.t_s and (flags is s.time_flags or flags == s.time_flags)
            out.append(s if same else dataclasses.replace(s, t_s=t, time_flags=flags))
        self._counters.inc("samples", len(out))
        self._queue.put_many(out)

    def _lost(self, err: BaseException) -> None:
        self.link.close()
        self._counters.inc("disconnects")
        log.warning("%s: lost %s (%s); retrying every %.1f-%.1f s", self.name, self.link.port, err,
                    BACKOFF_MIN_S, BACKOFF_MAX_S)

    def _try_reopen(self) -> bool:
        try:
            self.link.open()
        except OPEN_ERRORS as e:
            self._rlog.warning("reopen", "%s: cannot reopen %s yet: %s", self.name, self.link.port, e)
            return False
        if self._stop.is_set():
            self.link.close()
            return False
        self._counters.inc("reconnects")
        self.protocol.reset()  # the time line is kept: the silence shows as a gap (or backwards)
        log.warning("%s: reconnected to %s", self.name, self.link.port)
        self.protocol.on_connect()
        return True

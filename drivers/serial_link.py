"""A device on a serial port: background reader thread, reconnect with backoff.

The port is anything pyserial's ``serial_for_url`` opens: a device path
(``/dev/ttyUSB0``, a udev ``/dev/serial/by-id/...`` symlink, a pty), ``socket://host:port``,
``rfc2217://host:port`` or ``loop://``.

Life cycle:

* The constructor opens the port; failing that is the only error raised
  (:class:`~drivers.base.DeviceOpenError`).
* A daemon thread reads whatever bytes are waiting (``read(in_waiting or 1)`` with a short
  timeout, so latency stays low and ``close()`` is noticed quickly), hands them to the
  subclass's ``_process`` and queues the samples (bounded; the oldest are dropped when
  the consumer falls behind, ``drops_queue_full``).
* A read error (unplugged USB adapter, pty whose writer went away, socket closed) marks
  the device disconnected (``connected`` False, ``disconnects`` counted, logged) and the
  thread retries opening the same port after 0.1 s, doubling up to 2 s between attempts;
  on success ``reconnects`` is counted and the subclass's ``_on_connect`` runs again.
* ``close()`` cancels a blocking read, stops the thread and returns within ~0.5 s.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time

import serial

from drivers.base import (
    BASE_COUNTERS,
    Counters,
    Device,
    DeviceClosed,
    DeviceNotConnected,
    DeviceOpenError,
    RateLimitedLog,
    SampleQueue,
    Timeline,
    count_flags,
)
from drivers.sample import Sample

__all__ = ["SerialDevice", "BACKOFF_MIN_S", "BACKOFF_MAX_S"]

log = logging.getLogger(__name__)

BACKOFF_MIN_S = 0.1
BACKOFF_MAX_S = 2.0
_READ_TIMEOUT_S = 0.05
_CLOSE_JOIN_S = 0.4


class SerialDevice(Device):
    """Base of the serial-port devices; subclasses implement ``_process``.

    Args:
        url: the device URL (for logs and ``Device.url``).
        name: short name for logs.
        port: what pyserial opens (path or pyserial URL).
        baud: baud rate (ignored by ``socket://`` and ``loop://``).
        rate_hz: nominal sample rate if known (time-gap detection), else learned.
        extra_counters: counter names of the subclass, present from the start.
    """

    def __init__(
        self,
        url: str,
        name: str,
        port: str,
        baud: int,
        rate_hz: float | None = None,
        extra_counters: tuple[str, ...] = (),
    ) -> None:
        self.url = url
        self.name = name
        self.port = port
        self.baud = baud
        self._counters = Counters((*BASE_COUNTERS, "bytes", *extra_counters))
        self._queue = SampleQueue(self._counters)
        self._timeline = Timeline(rate_hz)
        self._stop = threading.Event()
        self._closed = False
        self._close_lock = threading.Lock()
        self._ser_lock = threading.Lock()
        self._rlog = RateLimitedLog(logging.getLogger(f"drivers.{name}"))
        self._init_parsers()
        try:
            self._ser: serial.SerialBase | None = self._open_port()
        except (serial.SerialException, OSError, ValueError) as e:
            raise DeviceOpenError(f"{name}: cannot open {port!r} ({url}): {e}") from e
        log.info("%s: opened %s", name, port)
        self._thread = threading.Thread(target=self._run, name=f"{name}-reader", daemon=True)
        self._on_connect()
        self._thread.start()

    # -- subclass hooks ----------------------------------------------------------------
    def _init_parsers(self) -> None:
        """Create the framers/parsers (``self._counters`` exists; the port is not open yet)."""

    def _process(self, data: bytes, t_arrival: float) -> list[Sample]:
        """Turn received bytes into samples (host-timed ones are re-stamped by the base)."""
        raise NotImplementedError

    def _on_connect(self) -> None:
        """Called after every successful (re)open, before reading resumes."""

    def _reset_parser(self) -> None:
        """Forget partial lines/packets (called after a reconnect)."""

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
        self._on_close()
        ser = self._ser
        if ser is not None and hasattr(ser, "cancel_read"):
            try:
                ser.cancel_read()
            except Exception:  # noqa: BLE001 (a lost port may refuse; the timeout covers it)
                pass
        if threading.current_thread() is not self._thread:
            self._thread.join(_CLOSE_JOIN_S)
        if self._thread.is_alive():
            self._close_port()  # the reader is stuck somewhere: pull the port from under it
        log.info("%s: closed", self.name)

    def _on_close(self) -> None:
        """Subclass hook: wake anything waiting on the device."""

    @property
    def stats(self) -> dict[str, int]:
        return self._counters.snapshot()

    @property
    def connected(self) -> bool:
        return self._ser is not None and not self._closed

    # -- port ----------------------------------------------------------------------------
    def _open_port(self) -> serial.SerialBase:
        kwargs: dict[str, object] = {"baudrate": self.baud, "timeout": _READ_TIMEOUT_S, "write_timeout": 0.5}
        if "://" not in self.port:
            kwargs["exclusive"] = True  # a second reader on the same tty would steal bytes
        return serial.serial_for_url(self.port, **kwargs)

    def _close_port(self) -> None:
        with self._ser_lock:
            ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.close()
            except Exception:  # noqa: BLE001 (closing a vanished port)
                pass

    def _write(self, data: bytes) -> None:
        """Send bytes to the device (commands); raises DeviceNotConnected while it is lost."""
        if self._closed:
            raise DeviceClosed(f"{self.name} is closed")
        with self._ser_lock:
            ser = self._ser
            if ser is None:
                raise DeviceNotConnected(f"{self.name}: port {self.port!r} is not connected (retrying)")
            try:
                ser.write(data)
                ser.flush()
            except (serial.SerialException, OSError) as e:
                raise DeviceNotConnected(f"{self.name}: write to {self.port!r} failed: {e}") from e

    # -- reader thread -------------------------------------------------------------------
    def _run(self) -> None:
        backoff = BACKOFF_MIN_S
        try:
            while not self._stop.is_set():
                ser = self._ser
                if ser is None:
                    if self._stop.wait(backoff):
                        break
                    if self._try_reopen():
                        backoff = BACKOFF_MIN_S
                    else:
                        backoff = min(2.0 * backoff, BACKOFF_MAX_S)
                    continue
                try:
                    data = ser.read(ser.in_waiting or 1)
                except Exception as e:  # noqa: BLE001 (SerialException, OSError, or a port closed under us)
                    if self._stop.is_set():
                        break
                    self._lost(e)
                    continue
                if data:
                    self._handle(data, time.monotonic())
        finally:
            self._close_port()

    def _handle(self, data: bytes, t_arrival: float) -> None:
        self._counters.inc("bytes", len(data))
        try:
            samples = self._process(data, t_arrival)
        except Exception:  # noqa: BLE001 (a parser bug must not kill the reader thread)
            self._counters.inc("internal_errors")
            self._rlog.log(logging.ERROR, "internal", "%s: error processing %r", self.name, data[:64], exc_info=True)
            return
        if not samples:
            return
        n_host = sum(1 for s in samples if not s.device_time)
        host_t = iter(self._timeline.host_times(n_host, t_arrival)) if n_host else None
        out = []
        for s in samples:
            t = s.t_s if s.device_time else next(host_t)  # type: ignore[arg-type]
            flags = self._timeline.check(t, host_time=not s.device_time)
            count_flags(self._counters, flags)
            out.append(dataclasses.replace(s, t_s=t, time_flags=flags))
        self._counters.inc("samples", len(out))
        self._queue.put_many(out)

    def _lost(self, err: BaseException) -> None:
        self._close_port()
        self._counters.inc("disconnects")
        log.warning("%s: lost %s (%s); retrying every %.1f-%.1f s", self.name, self.port, err,
                    BACKOFF_MIN_S, BACKOFF_MAX_S)

    def _try_reopen(self) -> bool:
        try:
            ser = self._open_port()
        except (serial.SerialException, OSError, ValueError) as e:
            self._rlog.warning("reopen", "%s: cannot reopen %s yet: %s", self.name, self.port, e)
            return False
        if self._stop.is_set():
            ser.close()
            return False
        with self._ser_lock:
            self._ser = ser
        self._counters.inc("reconnects")
        self._reset_parser()  # the time line is kept: the silence shows as a gap (or backwards)
        log.warning("%s: reconnected to %s", self.name, self.port)
        self._on_connect()
        return True

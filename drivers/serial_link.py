"""One serial port: open, read what is waiting, write, close, open again.

The port is anything pyserial's ``serial_for_url`` opens: a device path
(``/dev/ttyUSB0``, a udev ``/dev/serial/by-id/...`` symlink, a pty), ``socket://host:port``,
``rfc2217://host:port`` or ``loop://``.  A local path is opened exclusively (a second
reader on the same tty would steal bytes).  The link knows nothing of protocols or threads;
:class:`~drivers.serial_device.SerialDevice` owns the reading loop.
"""

from __future__ import annotations

import threading

import serial

from drivers.base import DeviceNotConnected

__all__ = ["SerialLink", "OPEN_ERRORS"]

# What opening a port raises when it cannot (absent, busy, refused, a bad pyserial URL).
OPEN_ERRORS = (serial.SerialException, OSError, ValueError)

READ_TIMEOUT_S = 0.05  # a read returns within this, so a stop is noticed quickly
WRITE_TIMEOUT_S = 0.5


class SerialLink:
    """A reopenable pyserial port.

    Args:
        port: what pyserial opens (path or pyserial URL).
        baud: baud rate (ignored by ``socket://`` and ``loop://``).
    """

    def __init__(self, port: str, baud: int = 115200) -> None:
        self.port = port
        self.baud = baud
        self._ser: serial.SerialBase | None = None
        self._lock = threading.Lock()

    @property
    def is_open(self) -> bool:
        return self._ser is not None

    def open(self) -> None:
        """Open the port (closing a previous one); raises one of :data:`OPEN_ERRORS`."""
        kwargs: dict[str, object] = {"baudrate": self.baud, "timeout": READ_TIMEOUT_S,
                                     "write_timeout": WRITE_TIMEOUT_S}
        if "://" not in self.port:
            kwargs["exclusive"] = True
        ser = serial.serial_for_url(self.port, **kwargs)
        with self._lock:
            old, self._ser = self._ser, ser
        if old is not None:
            _quiet_close(old)

    def read(self) -> bytes | None:
        """The bytes waiting (``b""`` after the read timeout); None while the port is closed.

        Raises whatever pyserial raises when the port is lost (SerialException, OSError).
        """
        ser = self._ser
        if ser is None:
            return None
        n = ser.in_waiting
        if n:
            return ser.read(n)
        data = ser.read(1)  # waits for the first byte (up to the timeout)
        if data:  # and takes the rest of what came with it: one hand-off per burst, not two
            n = ser.in_waiting
            if n:
                data += ser.read(n)
        return data

    def write(self, data: bytes) -> None:
        """Send bytes; raises :class:`~drivers.base.DeviceNotConnected` while the port is closed or lost."""
        with self._lock:
            ser = self._ser
            if ser is None:
                raise DeviceNotConnected(f"port {self.port!r} is not connected (retrying)")
            try:
                ser.write(data)
                ser.flush()
            except (serial.SerialException, OSError) as e:
                raise DeviceNotConnected(f"write to {self.port!r} failed: {e}") from e

    def cancel_read(self) -> None:
        """Make a blocking read return now (where pyserial can)."""
        ser = self._ser
        if ser is not None and hasattr(ser, "cancel_read"):
            try:
                ser.cancel_read()
            except Exception:  # noqa: BLE001 (a lost port may refuse; the read timeout covers it)
                pass

    def close(self) -> None:
        """Close the port (idempotent)."""
        with self._lock:
            ser, self._ser = self._ser, None
        if ser is not None:
            _quiet_close(ser)


def _quiet_close(ser: serial.SerialBase) -> None:
    try:
        ser.close()
    except Exception:  # noqa: BLE001 (closing a vanished port)
        pass

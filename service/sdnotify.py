"""systemd's notification protocol (sd_notify(3)) with a plain AF_UNIX datagram socket.

No dependency: the daemon sends ``READY=1``, ``WATCHDOG=1``, ``STATUS=...`` and
``STOPPING=1`` to ``$NOTIFY_SOCKET`` (a path, or an abstract socket written ``@name``).
Without ``$NOTIFY_SOCKET`` every call is a no-op, so the daemon runs the same outside
systemd. Reference: systemd's sd_notify(3) and sd_watchdog_enabled(3) manual pages.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
from typing import Mapping

__all__ = ["Notifier", "watchdog_interval_s"]

log = logging.getLogger("ahrsd.sdnotify")


def watchdog_interval_s(env: Mapping[str, str] | None = None, pid: int | None = None) -> float | None:
    """The watchdog timeout systemd expects pings within (``$WATCHDOG_USEC``), or None.

    ``$WATCHDOG_PID``, when set, must be this process (sd_watchdog_enabled(3)).
    """
    env = os.environ if env is None else env
    usec = env.get("WATCHDOG_USEC")
    if not usec:
        return None
    wpid = env.get("WATCHDOG_PID")
    if wpid:
        try:
            if int(wpid) != (os.getpid() if pid is None else pid):
                return None
        except ValueError:
            return None
    try:
        v = int(usec)
    except ValueError:
        return None
    return v / 1e6 if v > 0 else None


class Notifier:
    """Sends notifications to ``$NOTIFY_SOCKET``; failures are logged once, never raised."""

    def __init__(self, address: str | None = None, env: Mapping[str, str] | None = None):
        env = os.environ if env is None else env
        addr = address if address is not None else env.get("NOTIFY_SOCKET")
        self._addr: str | bytes | None = None
        self._sock: socket.socket | None = None
        self._lock = threading.Lock()
        self._warned = False
        if not addr:
            return
        if addr.startswith("@"):
            self._addr = "\0" + addr[1:]  # abstract namespace
        elif addr.startswith("/"):
            self._addr = addr
        else:
            log.warning("NOTIFY_SOCKET %r is neither a path nor an abstract socket; not notifying", addr)
            return
        try:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        except OSError as e:
            log.warning("cannot create the notify socket: %s", e)
            self._sock = None

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def notify(self, message: str) -> bool:
        """Send one notification (e.g. ``"READY=1"``); True when it went out."""
        if self._sock is None or self._addr is None:
            return False
        with self._lock:
            try:
                self._sock.sendto(message.encode(), self._addr)
                return True
            except OSError as e:
                if not self._warned:
                    log.warning("sd_notify to %r failed: %s", self._addr, e)
                    self._warned = True
                return False

    def ready(self, status: str | None = None) -> bool:
        return self.notify("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def status(self, text: str) -> bool:
        return self.notify(f"STATUS={text}")

    def stopping(self) -> bool:
        return self.notify("STOPPING=1")

    def close(self) -> None:
        with self._lock:
            if self._sock is not None:
                self._sock.close()
                self._sock = None

"""sd_notify over a real AF_UNIX datagram socket (path and abstract), watchdog settings."""

from __future__ import annotations

import os
import socket

import pytest

from service.sdnotify import Notifier, watchdog_interval_s


def _recv_all(sock: socket.socket) -> list[str]:
    out = []
    sock.settimeout(0.5)
    while True:
        try:
            out.append(sock.recv(4096).decode())
        except (socket.timeout, BlockingIOError):
            return out
        sock.settimeout(0.05)


@pytest.mark.parametrize("abstract", [False, True])
def test_messages_reach_the_socket(tmp_path, abstract):
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    if abstract:
        name = f"ahrsd-test-{os.getpid()}-{id(srv)}"
        srv.bind("\0" + name)
        addr = "@" + name
    else:
        addr = str(tmp_path / "notify.sock")
        srv.bind(addr)
    try:
        n = Notifier(env={"NOTIFY_SOCKET": addr})
        assert n.enabled
        assert n.ready(status="running 1 device(s)") and n.watchdog() and n.stopping()
        msgs = _recv_all(srv)
        assert msgs == ["READY=1\nSTATUS=running 1 device(s)", "WATCHDOG=1", "STOPPING=1"]
        n.close()
    finally:
        srv.close()


def test_without_notify_socket_nothing_happens():
    n = Notifier(env={})
    assert not n.enabled and n.ready() is False and n.watchdog() is False


def test_a_vanished_socket_is_logged_not_raised(tmp_path):
    n = Notifier(env={"NOTIFY_SOCKET": str(tmp_path / "gone.sock")})
    assert n.notify("READY=1") is False


def test_watchdog_interval():
    assert watchdog_interval_s({}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "10000000"}) == 10.0
    assert watchdog_interval_s({"WATCHDOG_USEC": "4000000", "WATCHDOG_PID": "1"}, pid=2) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "4000000", "WATCHDOG_PID": "7"}, pid=7) == 4.0
    assert watchdog_interval_s({"WATCHDOG_USEC": "junk"}) is None

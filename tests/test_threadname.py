"""The daemon's threads carry their names to the OS (``top -H``, ``/proc/PID/task/TID/comm``),
so a busy device thread can be told from a publisher or Zenoh's own threads."""

from __future__ import annotations

import sys
import threading
from pathlib import Path

import pytest

from drivers.threadname import name_os_thread, os_thread_name
from service.config import load_config
from service.testing import daemon_config_text, free_port, running_daemon, wait_until

linux = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="thread names through /proc are Linux's")


def _comm(native_id: int) -> str:
    return Path(f"/proc/self/task/{native_id}/comm").read_text().rstrip("\n")


def _os_names() -> set[str]:
    return {p.read_text().rstrip("\n") for p in Path("/proc/self/task").glob("*/comm")}


def test_the_name_is_cut_to_the_kernels_15_bytes_at_a_character():
    assert os_thread_name("ahrsd-dev-imu0") == b"ahrsd-dev-imu0"
    assert os_thread_name("ahrsd-pub-a-very-long-device") == b"ahrsd-pub-a-ver"
    # a two-byte character across the 15th byte is dropped whole, not cut in half
    assert os_thread_name("ahrsd-dev-imu0" + "\u00e9") == b"ahrsd-dev-imu0"
    assert len(os_thread_name("\u00e9" * 20)) == 14


@linux
def test_a_thread_named_for_the_os_shows_its_python_name_in_proc():
    seen = {}

    def body():
        seen["done"] = name_os_thread()
        seen["comm"] = _comm(threading.get_native_id())

    t = threading.Thread(target=body, name="ahrsd-test-name")
    t.start()
    t.join(5)
    assert seen == {"done": True, "comm": "ahrsd-test-name"}
    # and an explicit name
    name_os_thread_result = {}

    def body2():
        name_os_thread_result["done"] = name_os_thread("other-name")
        name_os_thread_result["comm"] = _comm(threading.get_native_id())

    t = threading.Thread(target=body2)
    t.start()
    t.join(5)
    assert name_os_thread_result == {"done": True, "comm": "other-name"}


@linux
def test_the_daemons_device_and_publisher_threads_are_named(tmp_path):
    port = free_port()
    p = tmp_path / "ahrs.toml"
    p.write_text(daemon_config_text(port, str(tmp_path / "state"),
                                    [{"name": "imu7", "url": "sim://?rate=100&seed=1&realtime=1"}]))
    with running_daemon(load_config(p)):
        want = {"ahrsd-dev-imu7", "ahrsd-pub-imu7"}
        assert wait_until(lambda: want <= _os_names(), 5.0), sorted(_os_names())


@linux
def test_a_serial_devices_reader_thread_is_named_after_its_port():
    from drivers import open_device
    from service.testing import pty_pair

    with pty_pair() as (_master, path):
        dev = open_device(f"vn100+binary://{path}?rate=800")
        try:
            want = "rd-" + path.rsplit("/", 1)[-1]
            assert wait_until(lambda: want in _os_names(), 5.0), sorted(_os_names())
        finally:
            dev.close()

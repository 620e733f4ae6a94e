"""The shared flow helpers where service/ and the drivers use them: the reopen back-off of a
device worker, drops counted and logged rate-limited, the virtual clock of paced sources."""

from __future__ import annotations

import logging
import re
import threading

import numpy as np
import pytest

from drivers.base import DeviceClosed
from drivers.flow import REAL_CLOCK, VirtualClock
from drivers.sim import SimSettings
from drivers.sim_device import SimDevice
from service.config import load_config
from service.daemon import ExitCode, run
from service.testing import daemon_config_text, free_port


class _VanishingPort:
    """A device whose first read fails as a pulled cable does (OSError)."""

    url = "vanish://"
    name = "vanish"
    connected = True
    stats: dict[str, int] = {}

    def read(self, timeout_s):
        raise OSError("the port vanished")

    def close(self):
        pass


def test_reopen_delays_double_up_to_the_cap_and_restart_after_an_open(tmp_path, caplog):
    caplog.set_level(logging.WARNING, logger="ahrsd.device")
    p = tmp_path / "ahrs.toml"
    p.write_text(daemon_config_text(free_port(), str(tmp_path / "state"), [
        {"name": "d", "url": "vn100:///dev/ahrsd-test-vanish", "retry_delay_s": 0.1, "retry_max_delay_s": 0.4, "retry_max_attempts": 7}]))
    calls = []

    def opener(url):
        calls.append(url)
        if len(calls) == 3:
            return _VanishingPort()  # opens, then fails at once: the back-off starts again
        raise OSError(f"no port (attempt {len(calls)})")

    assert run(load_config(p), opener=opener, duration_s=20) == ExitCode.ALL_DEVICES_FAILED
    delays = [float(m) for r in caplog.records
              for m in re.findall(r"(?:retrying|reopening) in ([0-9.]+) s", r.getMessage())]
    # attempts 1, 2 fail; 3 opens (reset) and its read fails; 4, 5, 6 fail; 7 fails: give up
    assert delays == [0.1, 0.2, 0.1, 0.2, 0.4, 0.4]
    assert len(calls) == 7


def test_sim_drops_are_counted_and_logged_rate_limited(caplog):
    caplog.set_level(logging.WARNING, logger="drivers.sim_device")
    # a hard iron beyond the sanity limit (2000 uT): every sample is absurd
    dev = SimDevice("sim://", SimSettings(rate_hz=100.0, hard_iron_uT=(3000.0, 0.0, 0.0)), realtime=False,
                    duration_s=3.0, chunk=100)
    with pytest.raises(DeviceClosed):
        while True:
            assert dev.read(0.1) == []
    assert dev.stats["drops_absurd"] == 300 and dev.stats["samples"] == 0
    lines = [r.getMessage() for r in caplog.records if r.name == "drivers.sim_device"]
    assert len(lines) == 1 and lines[0].startswith("sim: dropped (absurd: sample at t=0.000000: |mag|")


def test_virtual_clock_waits_advance_it_and_a_set_event_does_not():
    clock = VirtualClock(start_s=5.0)
    ev = threading.Event()
    assert clock.now() == 5.0
    assert clock.wait(ev, 0.25) is False and clock.now() == pytest.approx(5.25)
    assert clock.wait(ev, 0.0) is False and clock.now() > 5.25  # a zero wait still ticks on
    ev.set()
    t = clock.now()
    assert clock.wait(ev, 10.0) is True and clock.now() == t
    clock.advance(1.0)
    assert clock.now() == pytest.approx(t + 1.0) and clock.waits == 2
    with pytest.raises(ValueError):
        clock.advance(-1.0)
    assert REAL_CLOCK.wait(ev, 5.0) is True  # the real clock's wait ends on the event too


def test_sim_on_a_virtual_clock_equals_the_fast_run():
    """Pacing changes when samples come out, never what they are."""
    paced = SimDevice("sim://", SimSettings(rate_hz=200.0, seed=9), realtime=True, duration_s=1.0,
                      clock=VirtualClock())
    fast = SimDevice("sim://", SimSettings(rate_hz=200.0, seed=9), realtime=False, duration_s=1.0)
    got = {}
    for name, dev in (("paced", paced), ("fast", fast)):
        out = []
        with pytest.raises(DeviceClosed):
            while True:
                out += dev.read(0.5)
        got[name] = out
    assert len(got["paced"]) == len(got["fast"]) == 200
    np.testing.assert_array_equal([s.t_s for s in got["paced"]], [s.t_s for s in got["fast"]])
    np.testing.assert_allclose([s.mag_uT for s in got["paced"]], [s.mag_uT for s in got["fast"]], rtol=1e-12)


def test_priority_items_of_a_kind_replace_the_pending_one_and_are_never_dropped():
    from drivers.flow import DropOldestQueue

    q = DropOldestQueue(2)
    for i in range(100):
        q.put(("attitude", i))
        q.put_priority(("status", i), replaces=lambda it: it[0] == "status")
    q.put_priority(("reply", "r"))
    q.put_priority(("status", 100), replaces=lambda it: it[0] == "status")
    got = q.get_many(0.0)
    assert got[:2] == [("status", 100), ("reply", "r")]  # one status, the latest, in its place
    assert got[2:] == [("attitude", 98), ("attitude", 99)] and q.dropped == 98

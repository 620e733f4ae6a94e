"""The driver registry: a new serial protocol is one class and one registration; counters
are declared up front; the shared drop helper, drop-oldest queue and back-off."""

from __future__ import annotations

import contextlib
import logging
import os
import pathlib
import re
import time

import numpy as np
import pytest

from drivers import DeviceUrlError, open_device, parse_device_url, registry
from drivers.base import BASE_COUNTERS, Counters, Drops, ParseError, RateLimitedLog, UndeclaredCounter
from drivers.flow import Backoff, DropOldestQueue, QueueClosed
from drivers.framing import LineFramer
from drivers.registry import Param, float_range, register_serial_protocol
from drivers.sample import Sample
from service.testing import collect_samples, pty_pair
from drivers.serial_device import Protocol, ProtocolContext, SerialDevice

ROOT = pathlib.Path(__file__).resolve().parents[1]
PAYLOAD = b"$TOY,100,-200,300\r\n$TOY,1,2\r\n$TOY,x,1,2\r\nnoise\r\n$TOY,0,0,50\r\n"


class ToyProtocol(Protocol):
    """``$TOY,gx,gy,gz`` lines in integer counts; ``scale`` counts per rad/s; no time sent."""

    name = "toy"
    counters = ("toy_lines",)

    def __init__(self, scale: float) -> None:
        self.scale = scale

    def attach(self, ctx: ProtocolContext) -> None:
        super().attach(ctx)
        self._framer = LineFramer(64, ctx.counters)

    def reset(self) -> None:
        self._framer.reset()

    def feed(self, data: bytes, t_arrival: float) -> list[Sample]:
        out = []
        for line in self._framer.feed(data):
            self.ctx.counters.inc("toy_lines")
            head, *cells = line.split(b",")
            try:
                if head != b"$TOY" or len(cells) != 3:
                    raise ParseError("malformed", "expected $TOY,gx,gy,gz")
                g = np.array([int(c) for c in cells], dtype=float) / self.scale
            except ValueError:
                self.ctx.drops.drop("malformed", "not an integer", line)
                continue
            except ParseError as e:
                self.ctx.drops.parse_error(e, line)
                continue
            out.append(Sample(t_s=t_arrival, gyro_rad_s=g, source="toy"))
        return out


@contextlib.contextmanager
def toy_registered():
    register_serial_protocol(
        "toy", lambda spec: ToyProtocol(spec.value("scale")),  # type: ignore[arg-type]
        params=(Param("scale", float_range(0.0, 1e9, lo_open=True), "counts per rad/s", default=1000.0),),
        example="toy:///dev/ttyUSB0?scale=1000",
    )
    try:
        yield
    finally:
        registry.unregister("toy")


def collect(dev, n: int, timeout_s: float = 5.0) -> list[Sample]:
    return collect_samples(dev, n, timeout_s)


def test_a_new_protocol_is_one_class_and_one_registration_over_a_pty():
    with toy_registered(), pty_pair() as (master, path):
        spec = parse_device_url(f"toy://{path}?scale=100")
        assert (spec.kind, spec.port, spec.params) == ("toy", path, {"scale": 100.0})
        assert spec.value("baud") == 115200  # every serial protocol gets a baud parameter
        dev = open_device(f"toy://{path}?scale=100")
        try:
            # named by protocol and port, so log lines tell two devices of a protocol apart
            assert isinstance(dev, SerialDevice) and dev.name == f"toy {path}"
            os.write(master, PAYLOAD)
            got = collect(dev, 2)
            assert dev.connected
            st = dev.stats
        finally:
            dev.close()
    assert len(got) == 2 and all(s.source == "toy" and not s.device_time for s in got)
    np.testing.assert_allclose(got[0].gyro_rad_s, [1.0, -2.0, 3.0])
    np.testing.assert_allclose(got[1].gyro_rad_s, [0.0, 0.0, 0.5])
    assert got[1].t_s > got[0].t_s  # host arrival times, spread and increasing
    assert st["toy_lines"] == 5 and st["drops_malformed"] == 3 and st["samples"] == 2
    assert st["bytes"] == len(PAYLOAD)


def test_the_new_protocol_gets_every_serial_url_form_and_clear_errors():
    with toy_registered():
        assert parse_device_url("toy+socket://127.0.0.1:5000").port == "socket://127.0.0.1:5000"
        assert parse_device_url("toy:loop://").port == "loop://"
        assert parse_device_url("toy+rfc2217://10.0.0.2:4000").port == "rfc2217://10.0.0.2:4000"
        with pytest.raises(DeviceUrlError, match=r"unknown parameter 'rate' for toy; accepted: baud .*scale"):
            parse_device_url("toy:///dev/x?rate=1")
        with pytest.raises(DeviceUrlError, match=r"bad scale='0'.*counts per rad/s \(default 1000\)"):
            parse_device_url("toy:///dev/x?scale=0")
        with pytest.raises(DeviceUrlError, match="toy:///dev/ttyUSB0"):
            parse_device_url("toy2:///dev/x")  # the accepted list names the new scheme
        # through loop:// the bytes written come straight back
        dev = open_device("toy:loop://?scale=10")
        try:
            dev.write(b"$TOY,10,20,30\n")
            (s,) = collect(dev, 1)
        finally:
            dev.close()
        np.testing.assert_allclose(s.gyro_rad_s, [1.0, 2.0, 3.0])
    with pytest.raises(DeviceUrlError, match="unknown device scheme 'toy'"):
        parse_device_url("toy:loop://")


def test_registration_refuses_taken_or_bad_names():
    with toy_registered():
        with pytest.raises(ValueError, match="already registered"):
            register_serial_protocol("toy", lambda spec: ToyProtocol(1.0))
    with pytest.raises(ValueError, match="already registered"):
        register_serial_protocol("vn100+ascii", lambda spec: ToyProtocol(1.0))  # an alias of vn100
    with pytest.raises(ValueError, match="pyserial transport"):
        register_serial_protocol("toy+socket", lambda spec: ToyProtocol(1.0))
    with pytest.raises(ValueError, match="bad scheme name"):
        register_serial_protocol("Toy Two", lambda spec: ToyProtocol(1.0))
    with pytest.raises(ValueError, match="declared twice"):
        register_serial_protocol("toy3", lambda spec: ToyProtocol(1.0),
                                 params=(Param("x", float, "x"), Param("x", float, "x again")))
    assert registry.lookup("toy") is None and registry.lookup("toy3") is None


def test_builtin_schemes_and_their_defaults_come_from_the_table():
    names = [s.name for s in registry.schemes()]
    assert names[:5] == ["vn100", "vn100+binary", "csv+serial", "sim", "file"]
    spec = parse_device_url("vn100:///dev/ttyUSB0")
    assert spec.params == {}
    assert (spec.value("baud"), spec.value("timeout"), spec.value("checksum"), spec.value("rate")) == \
        (115200, 1.0, "8", None)
    assert parse_device_url("file://x.csv").value("speed") == 1.0
    with pytest.raises(KeyError, match="no parameter 'bogus'"):
        spec.value("bogus")


def test_readme_device_table_names_every_scheme_and_key():
    text = (ROOT / "README.md").read_text()
    section = text[text.index("## Devices"):text.index("### Drop counters")]
    rows = {m.group(1): m.group(0) for m in re.finditer(r"^\| `([a-z0-9+.\-]+):[^`]*` \|.*$", section, re.M)}
    for s in registry.schemes():
        assert s.name in rows, f"README Devices table has no row for {s.name}"
        for p in s.params:
            assert f"`{p.name}`" in rows[s.name], f"README row of {s.name} does not name `{p.name}`"


# -- counters --------------------------------------------------------------------------------
def test_an_undeclared_counter_raises():
    c = Counters(("samples", "drops_malformed"))
    c.inc("samples")
    c.inc("drops_malformed", 3)
    with pytest.raises(UndeclaredCounter, match="'drops_malfromed' was not declared"):
        c.inc("drops_malfromed")  # a typo no longer starts a new counter
    with pytest.raises(UndeclaredCounter):
        c.add({"samples": 1, "bogus": 1})
    with pytest.raises(UndeclaredCounter):
        c.get("bogus")
    assert c.snapshot() == {"samples": 1, "drops_malformed": 3}  # add() is all or nothing


class _TypoProtocol(Protocol):
    name = "typo"
    counters = ("lines",)

    def feed(self, data: bytes, t_arrival: float) -> list[Sample]:
        self.ctx.counters.inc("lienz")  # not declared
        return []


def test_an_undeclared_counter_in_a_protocol_is_an_internal_error_not_a_new_counter():
    from drivers.serial_link import SerialLink

    dev = SerialDevice("typo:loop://", SerialLink("loop://"), _TypoProtocol())
    try:
        st = dev.stats
        assert st["lines"] == 0 and set(BASE_COUNTERS) <= set(st)  # declared ones exist from the start
        dev.write(b"x\n")
        end = time.monotonic() + 5.0
        while dev.stats["internal_errors"] == 0 and time.monotonic() < end:
            time.sleep(0.01)
        st = dev.stats
    finally:
        dev.close()
    assert st["internal_errors"] >= 1 and "lienz" not in st


# -- the drop helper ----------------------------------------------------------------------------
def test_drops_counts_every_drop_and_logs_once_per_reason_and_interval(caplog):
    c = Counters(BASE_COUNTERS)
    drops = Drops(c, RateLimitedLog(logging.getLogger("test.drops"), interval_s=60.0), "dev")
    with caplog.at_level(logging.WARNING, logger="test.drops"):
        for _ in range(5):
            drops.drop("checksum", "sent 00, computed 7F", b"$VNIMU,1,2*00" + b"x" * 1000)
        drops.parse_error(ParseError("malformed", "2 cells"), b"1,2")
        drops.drop("queue_full", "consumer behind", n=7)
    assert c.get("drops_checksum") == 5 and c.get("drops_malformed") == 1 and c.get("drops_queue_full") == 7
    msgs = [r.getMessage() for r in caplog.records]
    assert len(msgs) == 3
    assert msgs[0].startswith("dev: dropped (checksum: sent 00, computed 7F): b'$VNIMU,1,2*00xxx")
    assert len(msgs[0]) < 400  # the raw bytes are cut
    assert msgs[1] == "dev: dropped (malformed: 2 cells): b'1,2'"
    with pytest.raises(UndeclaredCounter):
        drops.drop("bogus_reason")


# -- drop-oldest queue and back-off ----------------------------------------------------------
def test_drop_oldest_queue_keeps_the_newest_and_reports_the_dropped():
    gone: list[int] = []
    q: DropOldestQueue[int] = DropOldestQueue(3, on_drop=gone.extend)
    assert q.put_many([1, 2]) == 0
    assert q.put_many([3, 4, 5]) == 2
    assert q.put(6) == 1
    assert gone == [1, 2, 3] and q.dropped == 3 and q.enqueued == 6 and q.high_water == 3 and len(q) == 3
    q.put_priority(100)  # never dropped, served first
    assert q.get_many(0.0) == [100, 4, 5, 6]
    assert q.get(0.01) is None and q.get_many(0.0) == []
    q.put(7)
    q.finish()
    assert q.get(0.0) == 7
    with pytest.raises(QueueClosed) as e:
        q.get(0.0)
    assert e.value.finished
    q2: DropOldestQueue[int] = DropOldestQueue(2)
    q2.put(1)
    q2.close()
    with pytest.raises(QueueClosed) as e:
        q2.get(0.0)
    assert not e.value.finished
    with pytest.raises(ValueError):
        DropOldestQueue(0)


def test_backoff_doubles_to_the_cap_and_resets():
    b = Backoff(0.1, 2.0)
    assert [b.next_delay() for _ in range(7)] == pytest.approx([0.1, 0.2, 0.4, 0.8, 1.6, 2.0, 2.0])
    b.reset()
    assert b.next_delay() == 0.1 and b.delay_s == pytest.approx(0.2)
    for bad in ((0.0, 1.0), (2.0, 1.0), (0.1, float("inf")), (0.1, 1.0, 0.5)):
        with pytest.raises(ValueError):
            Backoff(*bad)

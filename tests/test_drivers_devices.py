"""Devices over real bytes: csv+serial on a pty, vn100 on loop:// and socket://, file://, sim://,
time stamping and flags, close() promptness."""

from __future__ import annotations

import contextlib
import math
import os
import socket
import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.sim import SimSettings, Simulator
from drivers import DeviceClosed, open_device
from drivers.base import DeviceUrlError, ParseError, Timeline
from drivers.csv_serial import CsvLineParser
from drivers.file_device import FileDevice
from drivers.flow import VirtualClock
from drivers.checksum import append_checksum
from drivers.recording import RecordingWriter
from drivers.sample import Sample
from drivers.sim_device import SimDevice
from drivers.vn100_ascii import format_vnimu
from service.testing import collect_samples, pty_pair, wait_until


def collect(dev, n: int, timeout_s: float = 3.0) -> list[Sample]:
    return collect_samples(dev, n, timeout_s)


def wait_for(cond, timeout_s: float = 3.0) -> bool:
    return bool(wait_until(cond, timeout_s, interval_s=0.01))


# -- time line ---------------------------------------------------------------------------
def test_timeline_flags_gap_duplicate_backwards():
    tl = Timeline(rate_hz=100.0)
    flags = [tl.check(t) for t in (0.00, 0.01, 0.02, 0.02, 0.05, 0.04, 0.05)]
    assert [f.duplicate for f in flags] == [False, False, False, True, False, False, False]
    assert [f.gap for f in flags] == [False, False, False, False, True, False, False]
    assert [f.backwards for f in flags] == [False, False, False, False, False, True, False]


def test_timeline_learns_the_period_when_not_given():
    tl = Timeline()
    ts = [i * 0.005 for i in range(40)] + [0.5]
    flags = [tl.check(t) for t in ts]
    assert tl.period_s == pytest.approx(0.005)
    assert flags[-1].gap and not any(f.gap for f in flags[:-1])


def test_host_time_steps_within_usb_jitter_are_not_gaps():
    tl = Timeline(rate_hz=200.0)
    tl.check(0.0, host_time=True)
    assert not tl.check(0.03, host_time=True).gap  # 30 ms: a USB latency timer, not lost data
    assert tl.check(0.2, host_time=True).gap
    dev_time = Timeline(rate_hz=200.0)
    dev_time.check(0.0)
    assert dev_time.check(0.03).gap  # device time: 5 samples missing


def test_host_times_spread_bursts_and_stay_increasing():
    tl = Timeline(rate_hz=200.0)
    a = tl.host_times(3, 10.0)
    assert a == pytest.approx([9.99, 9.995, 10.0])
    b = tl.host_times(4, 10.016)  # a USB burst: 4 samples in 16 ms
    assert b == pytest.approx([10.004, 10.008, 10.012, 10.016])
    c = tl.host_times(2, 11.0)  # after a silence: the first of the burst shows the gap
    assert c == pytest.approx([10.995, 11.0])
    d = tl.host_times(2, 11.0)  # same arrival time (coarse clock): still increasing
    assert d[0] > c[-1] and d[1] > d[0]


# -- csv+serial over a pty ---------------------------------------------------------------
def test_csv_serial_over_a_pty_with_url_columns_and_bad_lines():
    with pty_pair() as (master, path):
        dev = open_device(f"csv+serial://{path}?columns=t,gx,gy,gz,ax,ay,az,mx,my,mz,temp&rate=100")
        try:
            lines = [
                b"t,gx,gy,gz,ax,ay,az,mx,my,mz,temp",  # header matching the URL: skipped
                b"0.00,0.01,0.02,0.03,0.1,0.2,-9.8,20,-5,40,25.0",
                b"0.01,0.01,0.02,0.03,0.1,0.2,-9.8,,,,25.0",  # no magnetometer this sample
                b"0.02,0.01,abc,0.03,0.1,0.2,-9.8,20,-5,40,25.0",  # malformed
                b"0.03,0.01,0.02,0.03,0.1,0.2,-9.8,20,-5,40",  # wrong cell count
                b"0.04,99,0.02,0.03,0.1,0.2,-9.8,20,-5,40,25.0",  # absurd gyro
                b"0.05,nan,0.02,0.03,0.1,0.2,-9.8,20,-5,40,25.0",  # nonfinite
                b"0.06,0.01,0.02,0.03,0.1,0.2,-9.8,20,-5,40,25.0*7F",  # wrong checksum (00 would be right)
                b"\xff\xfe0.07,0.01",  # non-ASCII
                b"9" * 2000,  # overlong
                append_checksum("0.08,0.01,0.02,0.03,0.1,0.2,-9.8,20,-5,40,25.0")[1:-2],  # valid *HH
                b"0.08,0.01,0.02,0.03,0.1,0.2,-9.8,20,-5,40,25.0",  # duplicate time
                b"0.07,0.01,0.02,0.03,0.1,0.2,-9.8,20,-5,40,25.0",  # backwards
            ]
            os.write(master, b"\r\n".join(lines) + b"\r\n")
            got = collect(dev, 5)
            st = dev.stats
        finally:
            dev.close()
    assert [s.t_s for s in got] == pytest.approx([0.0, 0.01, 0.08, 0.08, 0.07])
    assert all(s.device_time and s.source == "csv" for s in got)
    np.testing.assert_allclose(got[0].mag_uT, [20, -5, 40])
    np.testing.assert_allclose(got[0].accel_m_s2, [0.1, 0.2, -9.8])
    assert got[1].mag_uT is None and got[1].gyro_rad_s is not None
    assert got[2].time_flags.gap  # 0.01 -> 0.08 at 100 Hz
    assert got[3].time_flags.duplicate and got[4].time_flags.backwards
    assert st["samples"] == 5 and st["header_lines"] == 1
    assert st["drops_malformed"] == 2 and st["drops_absurd"] == 1 and st["drops_nonfinite"] == 1
    assert st["drops_checksum"] == 1 and st["drops_non_ascii"] == 1 and st["drops_overlong"] == 1
    assert st["time_gaps"] == 1 and st["time_duplicates"] == 1 and st["time_backwards"] == 1


def test_csv_serial_columns_from_a_header_and_host_time():
    with pty_pair() as (master, path):
        dev = open_device(f"csv+serial://{path}")
        try:
            os.write(master, b"1,2,3,0,0,-9.8\n")  # before any header: dropped, counted
            t0 = time.monotonic()
            os.write(master, b"ax,ay,az,gx,gy,gz\n0.5,0,-9.8,0.1,0.2,0.3\n0.4,0,-9.8,0.1,0.2,0.3\n")
            got = collect(dev, 2)
            t1 = time.monotonic()
            st = dev.stats
        finally:
            dev.close()
    assert len(got) == 2 and st["drops_no_columns"] == 1
    np.testing.assert_allclose(got[0].accel_m_s2, [0.5, 0, -9.8])
    np.testing.assert_allclose(got[0].gyro_rad_s, [0.1, 0.2, 0.3])
    assert not got[0].device_time and t0 <= got[0].t_s < got[1].t_s <= t1  # host arrival times


# -- vn100 over loop:// and socket:// -------------------------------------------------------
def test_vn100_over_loop_matches_replies_and_parses_sentences():
    dev = open_device("vn100:loop://?timeout=0.5")
    try:
        # loop:// sends every command straight back: an echoing "device" (what VN-100 does for WRG)
        assert dev.write_register(6, ["19"]) == ("19",)
        dev.send(format_vnimu([20, -5, 40], [0, 0, -9.8], [0.01, 0, 0], 25.0, 101.3))
        dev.send(b"$VNIMU,garbage*00\r\n")
        (s,) = collect(dev, 1)
        assert s.source == "VNIMU" and not s.device_time
        np.testing.assert_allclose(s.mag_uT, [20, -5, 40], atol=0.01)
        assert wait_for(lambda: dev.stats["drops_checksum"] == 1)
    finally:
        dev.close()


@pytest.fixture(scope="module")
def loop_vn100():
    dev = open_device("vn100:loop://")
    yield dev
    dev.close()


@settings(max_examples=60, deadline=None)
@given(junk=st.binary(max_size=400))
def test_fuzz_vn100_stream_recovers_after_any_junk(loop_vn100, junk):
    dev = loop_vn100
    dev.read(0.0)
    good = format_vnimu([20, -5, 40], [0, 0, -9.8], [0.01, 0, 0], 25.0, 101.3)
    dev.send(junk + b"\n" + good)
    got = collect(dev, 1, 2.0)
    assert len(got) == 1 and got[0].source == "VNIMU"
    assert dev.stats["internal_errors"] == 0


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=200))
def test_fuzz_csv_line_parser(line):
    p = CsvLineParser(("t", "gx", "gy", "gz", "ax", "ay", "az", "mx", "my", "mz"))
    try:
        s = p.parse(line, 0.0)
    except ParseError as e:
        assert e.reason in ("checksum", "malformed", "overlong", "non_ascii", "nonfinite", "absurd", "no_columns")
        return
    assert s is None or isinstance(s, Sample)


class _Server:
    """A TCP server on 127.0.0.1 streaming VNIMU sentences to one client at a time."""

    def __init__(self) -> None:
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(1)
        self.port = self.sock.getsockname()[1]
        self.stop = threading.Event()
        self.drop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        self.sock.settimeout(0.1)
        line = format_vnimu([20, -5, 40], [0, 0, -9.8], [0.01, 0, 0], 25.0, 101.3)
        while not self.stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except OSError:
                continue
            with conn:
                while not self.stop.is_set() and not self.drop.is_set():
                    try:
                        conn.sendall(line)
                    except OSError:
                        break
                    time.sleep(0.005)
            self.drop.clear()

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2)
        self.sock.close()


def test_vn100_over_socket_reconnects_after_the_server_drops_the_connection():
    srv = _Server()
    dev = open_device(f"vn100+socket://127.0.0.1:{srv.port}")
    try:
        assert len(collect(dev, 20)) >= 20
        srv.drop.set()  # server closes this connection, then accepts again
        assert wait_for(lambda: dev.stats["reconnects"] >= 1, 5.0)
        assert dev.stats["disconnects"] >= 1
        assert len(collect(dev, 20)) >= 20 and dev.connected
    finally:
        dev.close()
        srv.close()


# -- file:// -------------------------------------------------------------------------------
def _write_recording(path, n=50, rate=100.0, bad_row_at=None):
    sim = Simulator(SimSettings(rate_hz=rate, seed=2, scenario="tumble"))
    c = sim.generate(n)
    samples = [Sample(t_s=float(c.t_s[i]), gyro_rad_s=c.gyro_rad_s[i], accel_m_s2=c.accel_m_s2[i],
                      mag_uT=c.mag_uT[i], temp_C=float(c.temp_C[i])) for i in range(n)]
    with open(path, "w", newline="") as f:
        w = RecordingWriter(f)
        for i, s in enumerate(samples):
            if i == bad_row_at:
                f.write("0.5,not-a-number,,,,,,,,,\n")
            w.write(s)
    return samples


def test_file_replays_everything_then_closes(tmp_path):
    path = tmp_path / "rec.csv"
    want = _write_recording(path, n=120, bad_row_at=30)
    dev = open_device(f"file://{path}")
    got: list[Sample] = []
    with pytest.raises(DeviceClosed, match="end of file"):
        while True:
            got += dev.read(1.0)
    assert len(got) == 120 and dev.stats["drops_malformed"] == 1 and dev.stats["samples"] == 120
    for a, b in zip(got, want):
        assert a.t_s == b.t_s and a.device_time
        np.testing.assert_array_equal(a.gyro_rad_s, b.gyro_rad_s)
        np.testing.assert_array_equal(a.mag_uT, b.mag_uT)
    assert not dev.connected
    dev.close()


def _read_to_end(dev, clock=None, timeout_s: float = 1.0) -> list[tuple[float, Sample]]:
    """Every sample of a finite device, each with the clock's time when ``read()`` returned it."""
    out: list[tuple[float, Sample]] = []
    with pytest.raises(DeviceClosed):
        while True:
            got = dev.read(timeout_s)
            now = clock.now() if clock is not None else time.monotonic()
            out += [(now, s) for s in got]
    return out


@pytest.mark.parametrize("speed", [1.0, 10.0])
def test_file_realtime_releases_each_sample_at_its_time(tmp_path, speed):
    """On a virtual clock: sample k comes out exactly (t_k - t_0) / speed after the first, not
    before and not later, one per read as it falls due; the whole run takes no wall time."""
    path = tmp_path / "rec.csv"
    want = _write_recording(path, n=31, rate=100.0)  # 0.30 s of data
    clock = VirtualClock()
    dev = FileDevice(f"file://{path}?realtime=1", str(path), realtime=True, speed=speed, clock=clock)
    start = clock.now()
    got = _read_to_end(dev, clock)
    assert [s.t_s for _, s in got] == [s.t_s for s in want]
    released = np.array([t - start for t, _ in got])
    due = np.array([(s.t_s - want[0].t_s) / speed for s in want])
    np.testing.assert_allclose(released, due, atol=1e-6)
    assert dev.stats["samples"] == 31 and dev.stats["time_gaps"] == 0


def test_file_realtime_hands_a_late_consumer_the_backlog(tmp_path):
    path = tmp_path / "rec.csv"
    want = _write_recording(path, n=31, rate=100.0)
    clock = VirtualClock()
    dev = FileDevice(f"file://{path}", str(path), realtime=True, clock=clock)
    assert len(dev.read(0.0)) == 1  # the first sample is due at once
    clock.advance(0.1049)  # samples 1..10 are now due, 11 is not
    assert [s.t_s for s in dev.read(0.0)] == [s.t_s for s in want[1:11]]
    assert dev.read(0.0) == []  # timeout 0: nothing due, nothing waited for
    assert [s.t_s for s in dev.read(1.0)] == [want[11].t_s]


def test_file_not_realtime_never_waits(tmp_path):
    path = tmp_path / "rec.csv"
    _write_recording(path, n=31, rate=100.0)
    clock = VirtualClock()
    dev = FileDevice(f"file://{path}", str(path), realtime=False, clock=clock)
    got = _read_to_end(dev, clock)
    assert len(got) == 31 and clock.waits == 0


def test_file_realtime_on_the_host_clock_is_never_early(tmp_path):
    """The default clock is the host's: a sample cannot come out before its time has passed
    (a bound that holds however loaded the machine is)."""
    path = tmp_path / "rec.csv"
    want = _write_recording(path, n=31, rate=100.0)
    t0 = time.monotonic()
    got = _read_to_end(open_device(f"file://{path}?realtime=1&speed=2"))
    assert len(got) == 31
    for t, s in got:
        assert t - t0 >= (s.t_s - want[0].t_s) / 2.0 - 1e-3


# -- sim:// -----------------------------------------------------------------------------------
def test_sim_fast_equals_the_simulator():
    dev = open_device("sim://?realtime=0&rate=200&seed=5&scenario=tumble&hard_iron=10,-5,3&duration=2")
    got: list[Sample] = []
    with pytest.raises(DeviceClosed, match="end of simulation"):
        while True:
            got += dev.read(1.0)
    c = Simulator(SimSettings(rate_hz=200, seed=5, scenario="tumble", hard_iron_uT=(10, -5, 3))).generate(400)
    assert len(got) == 400
    np.testing.assert_array_equal([s.t_s for s in got], c.t_s)
    np.testing.assert_allclose(np.array([s.mag_uT for s in got]), c.mag_uT, rtol=1e-12)
    # the rate is the rotation over each sample interval: a chunked run rounds differently
    np.testing.assert_allclose(np.array([s.gyro_rad_s for s in got]), c.gyro_rad_s, rtol=1e-12, atol=1e-12)
    assert all(s.device_time and s.source == "sim" and not s.time_flags.gap for s in got)


def test_sim_magnetometer_at_a_lower_rate_gives_none():
    dev = open_device("sim://?realtime=0&rate=100&mag_rate=25&duration=0.2")
    got = dev.read(1.0)
    assert [s.mag_uT is not None for s in got[:8]] == [True, False, False, False] * 2


@pytest.mark.parametrize("scenario", ["clip_magnet", "carried_past_magnet", "fast_tumble"])
def test_sim_realism_and_new_scenarios(scenario):
    dev = open_device(f"sim://?realtime=0&rate=200&seed=3&scenario={scenario}&realism=1&duration=1")
    got: list[Sample] = []
    with pytest.raises(DeviceClosed):
        while True:
            got += dev.read(1.0)
    c = Simulator(SimSettings(rate_hz=200, seed=3, scenario=scenario).with_realism()).generate(200)
    assert len(got) == 200
    # the magnetometer at half the rate, quantised to 0.15 uT, like the simulator's
    assert [s.mag_uT is not None for s in got] == [i % 2 == 0 for i in range(200)]
    mag = np.array([s.mag_uT for s in got[::2]])
    np.testing.assert_allclose(mag, c.mag_uT[::2], atol=1e-9)
    np.testing.assert_allclose(mag / 0.15, np.round(mag / 0.15), atol=1e-6)
    np.testing.assert_allclose(np.array([s.gyro_rad_s for s in got]), c.gyro_rad_s, atol=1e-9)
    plain = open_device(f"sim://?realtime=0&rate=200&seed=3&scenario={scenario}&duration=1").read(1.0)
    assert all(s.mag_uT is not None for s in plain)


def _sim(clock, rate=200.0, **kw) -> SimDevice:
    return SimDevice("sim://", SimSettings(rate_hz=rate, seed=1), realtime=True, clock=clock, **kw)


def test_sim_realtime_releases_each_sample_at_its_time():
    """On a virtual clock: sample i (t_s = i / rate) is released at start + t_s, one per read
    as it falls due; after 0.5 s of device time exactly floor(0.5 * 200) + 1 were given."""
    clock = VirtualClock()
    dev = _sim(clock)
    start = clock.now()
    got: list[tuple[float, Sample]] = []
    while clock.now() - start < 0.5:
        got += [(clock.now(), s) for s in dev.read(0.1)]
    elapsed = clock.now() - start
    assert len(got) == math.floor(elapsed * 200.0 + 1e-6) + 1 == 101
    t = np.array([s.t_s for _, s in got])
    np.testing.assert_allclose(t, np.arange(101) / 200.0, atol=1e-12)
    np.testing.assert_allclose([r - start for r, _ in got], t, atol=1e-6)  # neither early nor late
    assert dev.stats["samples"] == 101 and dev.n_generated == 101
    dev.close()
    with pytest.raises(DeviceClosed):
        dev.read(0.1)


def test_sim_realtime_timeout_and_backlog():
    clock = VirtualClock()
    dev = _sim(clock, rate=100.0)
    assert len(dev.read(0.0)) == 1  # sample 0 is due at start
    t = clock.now()
    assert dev.read(0.004) == []  # sample 1 is 10 ms away: the read times out empty
    assert clock.now() - t == pytest.approx(0.004, abs=1e-6)
    clock.advance(0.2)  # a consumer 0.2 s late gets the backlog at once, in order
    back = dev.read(0.0)
    assert [round(s.t_s * 100) for s in back] == list(range(1, 21))
    clock.advance(30.0)  # a very late one gets it in reads of at most 1000
    assert len(dev.read(0.0)) == 1000 and len(dev.read(0.0)) == 1000 and len(dev.read(0.0)) == 1000
    assert dev.stats["time_gaps"] == 0


def test_sim_realtime_releases_the_samples_due_together_every_release_period():
    """release_s = 20 ms at 200 Hz: after sample 0 (due at start), the samples come four at a
    time at multiples of 20 ms, none before its own time and none more than 20 ms after it;
    the same samples in the same order as without the grouping."""
    clock = VirtualClock()
    dev = _sim(clock, release_s=0.02)
    start = clock.now()
    reads: list[tuple[float, list[Sample]]] = []
    while clock.now() - start < 0.5:
        got = dev.read(0.1)
        if got:
            reads.append((clock.now() - start, got))
    sizes = [len(b) for _, b in reads]
    assert sizes[0] == 1 and set(sizes[1:]) == {4} and sum(sizes) == 101
    for when, batch in reads:
        assert when == pytest.approx(round(when / 0.02) * 0.02, abs=1e-9)  # at a multiple of 20 ms
        for s in batch:
            assert s.t_s - 1e-9 <= when <= s.t_s + 0.02 + 1e-9
    t = np.array([s.t_s for _, b in reads for s in b])
    np.testing.assert_allclose(t, np.arange(101) / 200.0, atol=1e-12)
    plain = _sim(VirtualClock())
    ref = []
    while len(ref) < 101:
        ref += plain.read(0.1)
    np.testing.assert_array_equal(np.array([s.gyro_rad_s for _, b in reads for s in b]),
                                  np.array([s.gyro_rad_s for s in ref[:101]]))


@pytest.mark.parametrize("rate, release_s", [(286.0, 0.02), (300.0, 0.02), (800.0, 0.005), (100.0, 0.013)])
def test_sim_release_at_rates_that_do_not_divide_the_period(rate, release_s):
    """Whatever the rate and period: every sample, in order, none early, none later than one
    period after its time, in reads at multiples of the period; the loop always ends."""
    clock = VirtualClock()
    dev = _sim(clock, rate=rate, release_s=release_s)
    start = clock.now()
    got: list[tuple[float, Sample]] = []
    while clock.now() - start < 1.0:
        got += [(clock.now() - start, s) for s in dev.read(0.1)]
    n = len(got)
    assert n >= math.floor(1.0 * rate) - math.ceil(release_s * rate)
    np.testing.assert_allclose([s.t_s for _, s in got], np.arange(n) / rate, atol=1e-12)
    for when, s in got:
        assert s.t_s - 1e-9 <= when <= s.t_s + release_s + 1e-9
        assert when == pytest.approx(round(when / release_s) * release_s, abs=1e-9)


def test_sim_release_period_in_the_url():
    assert open_device("sim://?rate=200")._release == pytest.approx(0.020)  # the default: 20 ms
    assert open_device("sim://?rate=200&release=0")._release == 0.0
    assert open_device("sim://?rate=200&release=5")._release == pytest.approx(0.005)
    for bad in ("-1", "2000", "nan", "x"):
        with pytest.raises(DeviceUrlError):
            open_device(f"sim://?rate=200&release={bad}")
    with pytest.raises(ValueError):
        SimDevice("sim://", SimSettings(), release_s=-0.1)


def test_sim_duration_ends_on_device_time():
    clock = VirtualClock()
    dev = _sim(clock, duration_s=1.5)
    start = clock.now()
    got = _read_to_end(dev, clock)
    assert len(got) == 300 and got[-1][1].t_s == pytest.approx(1.495)
    assert clock.now() - start == pytest.approx(1.495, abs=1e-6)


def test_sim_realtime_on_the_host_clock_is_never_ahead():
    """The default clock is the host's: no sample comes out before its time (a bound that
    holds however loaded the machine is), and samples do come."""
    t0 = time.monotonic()
    dev = open_device("sim://?rate=200&seed=1")
    got: list[tuple[float, Sample]] = []
    while time.monotonic() - t0 < 0.3:
        got += [(time.monotonic(), s) for s in dev.read(0.1)]
    dev.close()
    assert got
    assert all(t - t0 >= s.t_s for t, s in got)
    assert len(got) <= (time.monotonic() - t0) * 200.0 + 1


# -- close() -----------------------------------------------------------------------------
def _assert_close_is_prompt(dev) -> None:
    result: list[object] = []

    def reader():
        try:
            while True:
                dev.read(10.0)
        except DeviceClosed as e:
            result.append(e)

    th = threading.Thread(target=reader, daemon=True)
    th.start()
    time.sleep(0.15)  # the reader is now blocked inside read()
    t0 = time.monotonic()
    dev.close()
    dev.close()  # idempotent
    th.join(1.0)
    assert time.monotonic() - t0 < 0.5
    assert not th.is_alive() and isinstance(result[0], DeviceClosed)


@pytest.mark.parametrize("kind", ["vn100-pty", "vn100-binary-pty", "csv-pty", "loop", "socket", "sim", "file"])
def test_close_returns_promptly_while_read_blocks(kind, tmp_path):
    with contextlib.ExitStack() as stack:
        if kind.endswith("pty"):
            _, path = stack.enter_context(pty_pair())
            scheme = {"vn100-pty": "vn100", "vn100-binary-pty": "vn100+binary", "csv-pty": "csv+serial"}[kind]
            dev = open_device(f"{scheme}://{path}?rate=10" if scheme == "csv+serial" else f"{scheme}://{path}")
        elif kind == "loop":
            dev = open_device("vn100:loop://")
        elif kind == "socket":
            srv = socket.socket()
            srv.bind(("127.0.0.1", 0))
            srv.listen(1)
            stack.callback(srv.close)
            dev = open_device(f"vn100+socket://127.0.0.1:{srv.getsockname()[1]}")
        elif kind == "sim":
            dev = open_device("sim://?rate=1")
            dev.read(0.01)  # the next sample is 1 s away
        else:
            path = tmp_path / "gap.csv"
            path.write_text("t,gx,gy,gz\n0,0,0,0\n100,0,0,0\n")
            dev = open_device(f"file://{path}?realtime=1")
            assert len(dev.read(1.0)) == 1  # the second row is 100 s away
        _assert_close_is_prompt(dev)
        assert not dev.connected


def test_a_burst_that_arrives_while_the_link_waits_is_read_in_one_piece():
    """The read that waited for the first byte takes the rest of the burst with it (one
    hand-off to the parser per burst, not one for the first byte and one for the rest)."""
    from drivers.serial_link import SerialLink

    burst = bytes(range(256)) * 2
    with pty_pair() as (master, path):
        link = SerialLink(path)
        link.open()
        try:
            assert link.read() == b""  # nothing yet: the timeout
            got: list[bytes] = []
            t = threading.Thread(target=lambda: got.append(link.read()))
            t.start()
            time.sleep(0.01)  # the read is waiting for its first byte
            os.write(master, burst)
            t.join(2.0)
            assert got == [burst]
            os.write(master, b"abc")  # already waiting: read at once, whole
            assert wait_until(lambda: link._ser.in_waiting == 3, 2.0)
            assert link.read() == b"abc"
        finally:
            link.close()

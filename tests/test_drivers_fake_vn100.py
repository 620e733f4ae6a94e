"""The fake VN-100 in a pty and the VN-100 driver: streaming, configuration, commands,
magnetometer calibration, listen-only taps, unplug/replug with backoff, the CLI."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from calib.model import HardSoftIron
from drivers import DeviceClosed, DeviceNotConnected, open_device
from drivers.fake_vn100 import FakeVn100
from drivers.vn100_binary import IMU_RATE_HZ
from drivers.sample import Sample
from drivers.sim import Simulator
from drivers.vn100 import HsiControl, VnCommandError, VnCommandTimeout
from service.testing import wait_until

ROOT = Path(__file__).resolve().parents[1]


def collect_for(dev, seconds: float) -> list[Sample]:
    """Whatever comes within ``seconds`` (to drain a stream; no count is asserted on it)."""
    out: list[Sample] = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        out += dev.read(0.05)
    return out


def collect_n(dev, n: int, timeout_s: float = 15.0) -> list[Sample]:
    """The next ``n`` samples; fewer only if they did not come within ``timeout_s`` (the
    timeout only bounds a failing test: counts are asserted on what came, not on time)."""
    out: list[Sample] = []
    end = time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < end:
        out += dev.read(0.1)
    return out[:n]


def internal_indices(fake: FakeVn100, got: list[Sample], horizon_s: float = 60.0) -> np.ndarray:
    """The fake's internal sample index (its 800 Hz device time) of each ASCII sample.

    ASCII sentences carry no time, but the simulated readings identify the sample: the gyro
    (6 decimals) and the accelerometer (3 decimals) are matched against the fake's own
    simulator run again from the start."""
    truth = Simulator(fake.settings).generate(int(horizon_s * IMU_RATE_HZ))
    out = []
    for s in got:
        err = np.maximum(np.max(np.abs(truth.gyro_rad_s - s.gyro_rad_s), axis=1) / 1e-6,
                         np.max(np.abs(truth.accel_m_s2 - s.accel_m_s2), axis=1) / 1e-3)
        k = int(np.argmin(err))
        assert err[k] <= 1.0, f"sample at t={s.t_s} matches no simulated reading (best {err[k]:.3g})"
        out.append(k)
    return np.array(out)


def assert_device_rate(fake: FakeVn100, got: list[Sample], rate_hz: int) -> None:
    """Consecutive samples are exactly ``IMU_RATE_HZ / rate_hz`` internal samples apart: the
    stream's rate on device time, with nothing lost (unless the fake had to drop bytes)."""
    steps = np.diff(internal_indices(fake, got))
    div = IMU_RATE_HZ // rate_hz
    if fake.bytes_dropped == 0:
        assert set(steps.tolist()) == {div}, steps
    else:
        assert np.all(steps % div == 0) and np.all(steps > 0), steps


def wait_for(cond, timeout_s: float = 3.0) -> bool:
    return bool(wait_until(cond, timeout_s, interval_s=0.01))


@pytest.fixture
def fake():
    f = FakeVn100(rate_hz=200, scenario="tumble", seed=3, hard_iron_uT=(12.0, -7.0, 4.0)).start()
    yield f
    f.stop()


def test_ascii_stream_rate_and_values(fake):
    with open_device(f"vn100://{fake.port_path}") as dev:
        dev.read(1.0)  # first bytes in
        got = collect_n(dev, 200)
        st = dev.stats
    assert len(got) == 200
    assert_device_rate(fake, got, 200)  # 200 Hz
    assert all(s.source == "VNIMU" and not s.device_time for s in got)
    t = np.array([s.t_s for s in got])
    assert np.all(np.diff(t) > 0)
    acc = np.array([np.linalg.norm(s.accel_m_s2) for s in got])
    mag = np.array([np.linalg.norm(s.mag_uT) for s in got])
    assert 7.0 < np.median(acc) < 13.0  # tumbling: gravity plus a little motion
    assert 30.0 < np.median(mag) < 80.0  # 50 uT Earth field, hard iron included (raw)
    assert all(s.temp_C is not None and s.pressure_kPa == pytest.approx(101.325, abs=1e-3) for s in got)
    assert st["drops_checksum"] == 0 and st["drops_malformed"] == 0 and st["config_no_response"] == 0


def test_configuration_only_when_asked_and_replies_matched(fake):
    with open_device(f"vn100://{fake.port_path}") as dev:
        collect_for(dev, 0.2)
        assert fake.commands == []  # nothing sent without rate=/output=
    with open_device(f"vn100://{fake.port_path}?rate=50&output=ymr") as dev:
        assert wait_for(lambda: fake.registers[6] == ["14"] and fake.registers[7] == ["50"])
        dev.read(0.5)
        time.sleep(0.1)
        dev.read(0.1)  # flush what was sent before the change
        got = collect_n(dev, 50)
    assert len(got) == 50
    assert all(s.source == "VNYMR" and s.quat_device is not None for s in got)
    assert_device_rate(fake, got, 50)


def test_registers_and_magnetometer_calibration(fake):
    with open_device(f"vn100://{fake.port_path}?timeout=0.5") as dev:
        assert dev.read_register(1) == ("VN-100T-FAKE",)
        cal = HardSoftIron(np.array([[1.02, 0.01, 0.0], [0.01, 0.98, 0.0], [0.0, 0.0, 1.0]]), [12.0, -7.0, 4.0])
        summary = dev.write_mag_calibration(cal, save=False)
        assert "register 23 written" in summary and "echoed the values written" in summary
        assert "not saved" in summary and fake.saves == 0
        back = dev.read_mag_compensation()
        np.testing.assert_allclose(back.C, cal.C, atol=1e-6)
        np.testing.assert_allclose(back.b_uT, cal.b_uT, atol=1e-4)  # written in Gauss, read back in uT
        assert fake.registers[23][9:] == ["+0.120000", "-0.070000", "+0.040000"]
        summary = dev.write_mag_calibration(cal, save=True)
        assert "saved to flash" in summary and fake.saves == 1 and fake.flash[23] == fake.registers[23]

        assert dev.read_hsi_control() == HsiControl(0, 1, 5)
        assert dev.write_hsi_control(HsiControl(1, 3, 3)) == HsiControl(1, 3, 3)
        est = dev.read_hsi_estimate()  # the fake's onboard HSI "converges" on the truth at once
        np.testing.assert_allclose(est.b_uT, [12.0, -7.0, 4.0], atol=1e-4)
        with pytest.raises(ValueError):
            dev.write_hsi_control(HsiControl(1, 2, 3))

        with pytest.raises(VnCommandError) as e:
            dev.read_register(99)
        assert e.value.code == 8 and "invalid register" in str(e.value)
        with pytest.raises(VnCommandError) as e:
            dev.write_register(47, ["1"] * 12)
        assert e.value.code == 9  # read-only
        with pytest.raises(VnCommandError) as e:
            dev.write_register(7, ["33"])
        assert e.value.code == 7
        dev.send(b"$VNRRG,01*00\r\n")  # wrong checksum: the device says so
        assert wait_for(lambda: dev.stats["device_errors"] >= 4)


def test_listen_only_device_still_streams(fake):
    fake.answer_commands = False
    with open_device(f"vn100://{fake.port_path}?rate=100&output=imu&timeout=0.3") as dev:
        got = collect_n(dev, 150)
        assert wait_for(lambda: dev.stats["config_no_response"] == 1)
        with pytest.raises(VnCommandTimeout):
            dev.read_register(1, timeout_s=0.2)
        got += collect_n(dev, 10)
    assert len(got) == 160 and fake.registers[7] == ["200"]  # nothing changed, stream goes on
    assert_device_rate(fake, got[-10:], 200)  # still 200 Hz, not the 100 Hz asked for


def test_garbage_in_the_stream_is_counted_not_fatal(fake):
    with open_device(f"vn100://{fake.port_path}") as dev:
        dev.read(1.0)
        fake.inject(b"\x00\x01noise\r\n$VNIMU,+1,2*00\r\n$GPGGA,1,2,3*00\r\n$VNIMU,+04.57$VNIMU,trunc\r\n")
        fake.inject(b"\xfa\xfb" * 300 + b"\r\n")
        got = collect_n(dev, 60)
        st = dev.stats
    assert len(got) == 60
    assert st["drops_non_ascii"] >= 1 and st["drops_checksum"] + st["drops_malformed"] >= 2
    assert st["drops_overlong"] >= 1


def test_binary_stream_with_device_time(tmp_path):
    with FakeVn100(binary=True, rate_hz=200, seed=4) as fake:
        with open_device(f"vn100+binary://{fake.port_path}?output=imu_quat&rate=100") as dev:
            assert wait_for(lambda: fake.registers[75][:3] == ["3", "8", "15"])
            dev.read(0.5)
            time.sleep(0.05)
            dev.read(0.05)
            got = collect_n(dev, 100)
            st = dev.stats
            # commands work in binary mode too: replies are ASCII lines between the packets
            summary = dev.write_mag_calibration(HardSoftIron(np.eye(3), [1.0, 2.0, 3.0]), save=True)
            assert "echoed the values written" in summary and fake.saves == 1
    assert len(got) == 100
    assert all(s.device_time and s.source == "VNBIN" and s.quat_device is not None for s in got)
    dt = np.diff([s.t_s for s in got])
    np.testing.assert_allclose(dt, 0.01, atol=1e-6)  # TimeStartup from the device: exact steps
    assert st["crc_failures"] == 0 and st["packets"] >= len(got) and st["text_lines"] >= 2  # replies


def test_faster_than_real_time_binary_keeps_device_time():
    soft = ((1.1, 0.05, 0.0), (0.05, 0.9, 0.02), (0.0, 0.02, 1.0))
    with FakeVn100(binary=True, rate_hz=200, seed=8, speed=5.0, hard_iron_uT=(30.0, -20.0, 10.0),
                   soft_iron_C=soft) as fake:
        with open_device(f"vn100+binary://{fake.port_path}") as dev:
            dev.read(1.0)
            got = collect_n(dev, 500)
        truth = fake.true_calibration()
    assert len(got) == 500
    # device time at the device's 200 Hz, whatever pace the bytes arrive at: no gap, no repeat
    span = got[-1].t_s - got[0].t_s
    assert span == pytest.approx(499 * 0.005, abs=1e-6)
    np.testing.assert_allclose(np.diff([s.t_s for s in got]), 0.005, atol=1e-6)
    np.testing.assert_allclose(truth.b_uT, [30.0, -20.0, 10.0])
    np.testing.assert_allclose(truth.C, soft)
    # the raw field, compensated with the truth, has the Earth field's strength (50 uT)
    m = truth.apply(np.array([s.mag_uT for s in got]))
    assert np.median(np.linalg.norm(m, axis=1)) == pytest.approx(50.0, abs=1.0)


def test_unplug_replug_resumes_with_backoff_and_reconfigures():
    with FakeVn100(rate_hz=200, seed=5) as fake:
        dev = open_device(f"vn100://{fake.port_path}?rate=100")
        try:
            assert wait_for(lambda: fake.registers[7] == ["100"])
            assert len(collect_n(dev, 20)) == 20
            fake.unplug()
            assert wait_for(lambda: not dev.connected, 2.0)
            time.sleep(0.4)  # a few failed reopen attempts (the link is gone)
            with pytest.raises(DeviceNotConnected):
                dev.read_register(1)
            assert dev.stats["reconnects"] == 0
            fake.replug()  # boots from flash: rate back to 200 Hz until the driver re-applies it
            assert wait_for(lambda: dev.connected, 3.0)
            assert wait_for(lambda: fake.registers[7] == ["100"], 2.0)
            got = collect_n(dev, 30)
            st = dev.stats
        finally:
            t0 = time.monotonic()
            dev.close()
            assert time.monotonic() - t0 < 0.5
    assert len(got) == 30
    # the rate re-applied after the replug (the first few may still be from before)
    assert_device_rate(fake, got[-20:], 100)
    assert st["disconnects"] == 1 and st["reconnects"] == 1 and st["time_gaps"] >= 1
    with pytest.raises(DeviceClosed):
        dev.read(0.1)


def test_binary_replug_device_time_restarts_flagged_backwards():
    with FakeVn100(binary=True, rate_hz=100, seed=6) as fake:
        with open_device(f"vn100+binary://{fake.port_path}") as dev:
            assert len(collect_n(dev, 60)) == 60
            fake.unplug()
            assert wait_for(lambda: not dev.connected, 2.0)
            fake.replug()
            assert wait_for(lambda: dev.connected, 3.0)
            assert len(collect_n(dev, 10)) == 10
            st = dev.stats
    assert st["reconnects"] == 1 and st["time_backwards"] == 1


def test_sim_device_cli_prints_the_path_and_stops_on_sigterm(tmp_path):
    link = tmp_path / "ttyFAKE"
    proc = subprocess.Popen([sys.executable, "-m", "service.sim_device_cli", "--rate", "100", "--link", str(link),
                             "--scenario", "rest"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        path = proc.stdout.readline().strip()
        assert path == str(link) and os.path.islink(path)
        with open_device(f"vn100://{path}") as dev:
            got = collect_n(dev, 30)
        assert len(got) == 30
        # at rest: gravity on a tilted but still body
        assert np.median(np.linalg.norm([s.accel_m_s2 for s in got], axis=1)) == pytest.approx(9.81, abs=0.1)
    finally:
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(5)
    assert rc == 0 and not os.path.lexists(link)


def test_the_fake_never_replaces_or_deletes_a_users_file(tmp_path, capsys):
    """Issue 10, item 7: `ahrs-sim-device --link EXISTING_FILE` replaced the file with a
    symlink and deleted it on exit."""
    from service import sim_device_cli

    precious = tmp_path / "notes.txt"
    precious.write_text("mine")
    with pytest.raises(FileExistsError):
        FakeVn100(link_path=str(precious))
    assert sim_device_cli.main(["--link", str(precious)]) == 2
    assert "is not a symlink" in capsys.readouterr().err
    assert precious.read_text() == "mine"
    # a link path that is free (or an old link of ours) is used and removed on close
    link = tmp_path / "ttyFAKE"
    fake = FakeVn100(link_path=str(link))
    fake.start()
    try:
        assert link.is_symlink()
    finally:
        fake.stop()
    assert not os.path.lexists(link)


def test_gyro_and_accelerometer_compensation_registers_written_and_applied(fake):
    """Registers 25 (accelerometer) and 84 (gyro) through the pty: written with the
    model's C = A diag(1/s) and B = bias, echoed, read back, saved, and applied by the fake
    to its compensated output ($VNMAR): each reading is C (raw - B) of a simulated one."""
    from calib.linear import LinearSensorModel
    from drivers.vn100 import REG

    accel = LinearSensorModel(np.array([[1, 0.01, 0], [-0.005, 1, 0.002], [0.003, 0, 1]]), [1.01, 0.99, 1.002],
                              [0.15, -0.2, 0.3])
    gyro = LinearSensorModel(np.array([[1, 0.004, 0], [0, 1, -0.003], [0.002, 0, 1]]), [1.003, 0.997, 1.0],
                             [0.01, -0.02, 0.015])
    mag = HardSoftIron(np.eye(3), [12.0, -7.0, 4.0])
    with open_device(f"vn100://{fake.port_path}?timeout=0.5&output=mar") as dev:
        assert wait_for(lambda: fake.registers[6] == ["13"])
        summary = dev.write_imu_calibration(mag, gyro=gyro, accel=accel, save=True)
        assert "register 23 written" in summary and "register 84 (gyro) written" in summary
        assert "register 25 (accelerometer) written" in summary and summary.count("echoed the values written") == 3
        assert "saved to flash" in summary and fake.saves == 1 and fake.flash[25] == fake.registers[25]
        C, B = dev.read_compensation(REG.ACCEL_COMPENSATION)
        np.testing.assert_allclose(C, accel.matrix, atol=1e-6)
        np.testing.assert_allclose(B, accel.bias, atol=1e-6)
        C, B = dev.read_compensation(REG.GYRO_COMPENSATION)
        np.testing.assert_allclose(C, gyro.matrix, atol=1e-6)
        np.testing.assert_allclose(B, gyro.bias, atol=1e-6)
        dev.read(0.3)
        time.sleep(0.05)
        dev.read(0.05)  # what was sent before the write
        got = collect_n(dev, 40)
        with pytest.raises(VnCommandError) as e:
            dev.write_register(84, ["1"] * 11)
        assert e.value.code == 5
    assert len(got) == 40 and all(s.source == "VNMAR" for s in got)
    truth = Simulator(fake.settings).generate(60 * IMU_RATE_HZ)
    Ca, Ba = np.array([float(v) for v in fake.registers[25][:9]]).reshape(3, 3), accel.bias
    Cg, Bg = np.array([float(v) for v in fake.registers[84][:9]]).reshape(3, 3), gyro.bias
    for s in got:
        # the simulated reading each one came from: undo the compensation, match
        raw_g = np.linalg.solve(Cg, s.gyro_rad_s) + Bg
        k = int(np.argmin(np.max(np.abs(truth.gyro_rad_s - raw_g), axis=1)))
        np.testing.assert_allclose(s.gyro_rad_s, Cg @ (truth.gyro_rad_s[k] - Bg), atol=1.5e-6)
        np.testing.assert_allclose(s.accel_m_s2, Ca @ (truth.accel_m_s2[k] - Ba), atol=1.5e-3)
        assert np.max(np.abs(s.accel_m_s2 - truth.accel_m_s2[k])) > 0.1  # not the raw reading


def test_uncompensated_output_ignores_the_compensation_registers(fake):
    from calib.linear import LinearSensorModel

    with open_device(f"vn100://{fake.port_path}?timeout=0.5") as dev:
        model = LinearSensorModel(np.eye(3), np.ones(3), [0.5, 0.5, 0.5])
        dev.write_imu_calibration(None, gyro=model, accel=model)
        dev.read(0.3)
        got = collect_n(dev, 20)
    assert len(got) == 20 and all(s.source == "VNIMU" for s in got)
    internal_indices(fake, got)  # each one a simulated reading as it is

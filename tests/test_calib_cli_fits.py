"""ahrs-calib fit-temperature / fit-accel / fit-gyro on a recording made by ahrs-record
from the simulator (sim://?scenario=temp_sweep&tempco=1), through main([...])."""

from __future__ import annotations

import json

import numpy as np
import pytest

from calib.persistence import load_calibration
from drivers.sim import SimSettings, simulate
from service import record_cli
from service.calib_cli import main

URL = "sim://?realtime=0&scenario=temp_sweep&tempco=1&temp=5&temp_ramp=0.05&rate=50&seed=3&duration=600"


@pytest.fixture(scope="module")
def sweep_csv(tmp_path_factory):
    p = tmp_path_factory.mktemp("rec") / "sweep.csv"
    assert record_cli.main([URL, "-o", str(p)]) == 0
    return p


@pytest.fixture(scope="module")
def truth():
    s = SimSettings(scenario="temp_sweep", rate_hz=50.0, seed=3, temp_start_C=5.0, temp_ramp_C_per_s=0.05)
    return simulate(s.with_temperature_dependence(), 0.1).true_models


def _one_line(err: str, *words: str) -> None:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    for w in words:
        assert w in lines[0], lines[0]


def test_three_fits_build_one_file_against_the_truth(sweep_csv, truth, tmp_path, capsys):
    cal = tmp_path / "imu.json"
    assert main(["fit-temperature", str(sweep_csv), "-o", str(cal), "--normalize", "field=50", "--device", "sim-1"]) == 0
    out = capsys.readouterr().out
    for word in ("bins:", "used", "degree", "residual", "coverage", "saved"):
        assert word in out
    rec = load_calibration(cal)
    assert rec.gyro is None and rec.accel is None and rec.device == "sim-1" and rec.source == "fit:temperature"
    mag = rec.mag_model
    assert mag.depends_on_temperature and mag.range_C[1] - mag.range_C[0] > 29.0
    for T in (6.0, 20.0, 34.0):
        assert np.linalg.norm(mag.at(T).b_uT - truth.mag.at(T).b_uT) < 0.5
    mag_before = json.loads(cal.read_text())["temperature_model"]

    assert main(["fit-accel", str(sweep_csv), "-o", str(cal)]) == 0
    out = capsys.readouterr().out
    assert "12 distinct orientations" in out and "lower triangular" in out and "accel model replaced" in out
    assert main(["fit-gyro", str(sweep_csv), "-o", str(cal)]) == 0
    out = capsys.readouterr().out
    # the scale and misalignment from the turns between the poses, through the file's accel model
    assert "through the accelerometer model in" in out and "pairs of still poses" in out
    rec = load_calibration(cal)
    d = json.loads(cal.read_text())
    assert d["temperature_model"] == mag_before  # the magnetometer kept
    assert rec.device == "sim-1" and rec.source == "fit:temperature"
    for T in (6.0, 20.0, 34.0):
        assert np.abs(rec.accel.at(T).bias - truth.accel.at(T).bias).max() < 0.02
        assert np.abs(rec.accel.at(T).scale / truth.accel.at(T).scale - 1.0).max() < 1e-3
        assert np.abs(rec.gyro.at(T).bias - truth.gyro.at(T).bias).max() < 0.01 * np.pi / 180.0
        assert np.abs(rec.gyro.at(T).scale / truth.gyro.at(T).scale - 1.0).max() < 1e-3
    imu = rec.imu_calibration()
    assert imu.gyro is not None and imu.accel is not None and imu.mag is not None


def test_an_accelerometer_only_file(sweep_csv, tmp_path, capsys):
    cal = tmp_path / "acc.json"
    assert main(["fit-accel", str(sweep_csv), "-o", str(cal), "--gravity", "9.80665"]) == 0
    rec = load_calibration(cal)
    assert rec.calibration is None and rec.accel is not None and rec.gyro is None and rec.source == "fit:accel"
    # apply needs a magnetometer calibration: refused in one line, nothing written
    assert main(["apply", str(cal), str(sweep_csv), "-o", str(tmp_path / "out.csv")]) == 2
    _one_line(capsys.readouterr().err, "acc.json", "no magnetometer calibration")
    assert not (tmp_path / "out.csv").exists()


def test_a_range_that_excludes_25_C_round_trips(tmp_path, capsys):
    """The file stores C, b (and the gyro/accel values) at 25 C as the cubics' c0, not
    clamped to a fitted range of 30-50 C, so that it loads back and the next fit-* can
    update it."""
    hot = tmp_path / "hot.csv"
    assert record_cli.main(["sim://?realtime=0&scenario=temp_sweep&tempco=1&temp=30&temp_ramp=0.05&rate=50&duration=400",
                            "-o", str(hot)]) == 0
    cal = tmp_path / "hot.json"
    assert main(["fit-temperature", str(hot), "-o", str(cal)]) == 0
    assert "extrapolated: fitted 30.0-50.0 C" in capsys.readouterr().out
    assert main(["fit-accel", str(hot), "-o", str(cal)]) == 0
    assert main(["fit-gyro", str(hot), "-o", str(cal)]) == 0
    rec = load_calibration(cal)
    assert rec.temperature_model.range_C[0] == pytest.approx(30.0) and rec.accel.range_C[0] > 30.0
    np.testing.assert_allclose(rec.calibration.params(), rec.temperature_model.coeffs[:, 0])
    d = json.loads(cal.read_text())
    np.testing.assert_allclose(d["accel"]["bias"], rec.accel.temperature_model.coeffs[9:12, 0])
    np.testing.assert_allclose(d["gyro"]["bias"], rec.gyro.temperature_model.coeffs[9:12, 0])


def test_refusals_exit_2_with_the_reason(sweep_csv, tmp_path, capsys):
    # too short a temperature range for the magnetometer; no stillness for gyro and accel
    short = tmp_path / "short.csv"
    assert record_cli.main(["sim://?realtime=0&scenario=tumble&rate=50&duration=60", "-o", str(short)]) == 0
    capsys.readouterr()
    out = tmp_path / "never.json"
    assert main(["fit-temperature", str(short), "-o", str(out)]) == 2
    _one_line(capsys.readouterr().err, "refused", "short.csv", "under the 10 C")
    assert main(["fit-gyro", str(short), "-o", str(out)]) == 2
    _one_line(capsys.readouterr().err, "refused", "no static segment")
    assert main(["fit-accel", str(short), "-o", str(out)]) == 2
    _one_line(capsys.readouterr().err, "refused", "orientations")
    assert not out.exists()


def test_the_input_and_a_foreign_output_are_never_overwritten(sweep_csv, tmp_path, capsys):
    before = sweep_csv.read_bytes()
    assert main(["fit-gyro", str(sweep_csv), "-o", str(sweep_csv)]) == 2
    _one_line(capsys.readouterr().err, "input file")
    assert sweep_csv.read_bytes() == before
    foreign = tmp_path / "notes.json"
    foreign.write_text('{"hello": 1}\n')
    assert main(["fit-accel", str(sweep_csv), "-o", str(foreign)]) == 2
    _one_line(capsys.readouterr().err, "notes.json", "not a calibration")
    assert foreign.read_text() == '{"hello": 1}\n'


def test_bad_usage_and_inputs(sweep_csv, tmp_path, capsys):
    out = str(tmp_path / "x.json")
    assert main(["fit-temperature", str(sweep_csv), "-o", out, "--normalize", "unit"]) == 2
    _one_line(capsys.readouterr().err, "field or field=UT")
    assert main(["fit-temperature", str(tmp_path / "missing.csv"), "-o", out]) == 2
    _one_line(capsys.readouterr().err, "missing.csv")
    no_temp = tmp_path / "notemp.csv"
    no_temp.write_text("t,mx,my,mz\n0,1,2,3\n0.1,1,2,3\n")
    assert main(["fit-temperature", str(no_temp), "-o", out]) == 2
    _one_line(capsys.readouterr().err, "notemp.csv", "temp")
    assert main(["fit-gyro", str(no_temp), "-o", out]) == 2
    _one_line(capsys.readouterr().err, "gx,gy,gz")

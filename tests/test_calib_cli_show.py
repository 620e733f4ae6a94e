"""``ahrs-calib show`` on schema-3 files: every sensor's model at 25 C, the temperature
coefficients of each parameter that has them, the range; an accelerometer-only file; and
``apply`` refusing a file without a magnetometer calibration. The ``sensor_models`` of the
calibration message."""

from __future__ import annotations

import json

import numpy as np

from calib.linear import LinearSensorModel
from calib.persistence import CalibrationRecord, save_calibration
from calib.sensor_model import ImuCalibration, SensorModel
from service.calib_cli import main
from service.payloads import sensor_models_dict
from test_calib_persistence_schema3 import accel_model, full_record, gyro_model, mag_model


def test_show_prints_every_sensor_model(tmp_path, capsys):
    p = tmp_path / "imu.json"
    save_calibration(p, full_record())
    assert main(["show", str(p)]) == 0
    out = capsys.readouterr().out
    assert "gyroscope (corrected = A diag(1/s) (reading - bias), rad/s), at 25 degC:" in out
    assert "accelerometer (corrected = A diag(1/s) (reading - bias), m/s^2), at 25 degC:" in out
    assert "bias:         [0.002, -0.003, 0.0015] rad/s" in out
    assert "scale s:      [1.010000, 0.995000, 1.003000]" in out
    assert out.count("fitted 5 to 45 degC (end values held outside)") == 2  # gyro and magnetometer
    assert "fitted 0 to 50 degC (end values held outside)" in out  # accelerometer
    # one row per parameter that depends on temperature: the gyro's z bias has c1 and c3
    row = next(ln for ln in out.splitlines() if ln.strip().startswith("bias z") and "0.0015" in ln)
    assert row.split()[2:] == ["0.0015", "3e-05", "0", "-2e-09"]
    assert "b x                  12          0.3            0       0.0001" in out  # magnetometer hard iron
    assert "hard iron b:  [12.0000, -7.0000, 30.0000] uT" in out


def test_show_and_apply_an_accelerometer_only_file(tmp_path, capsys):
    p = tmp_path / "accel.json"
    save_calibration(p, CalibrationRecord(None, accel=SensorModel.constant(LinearSensorModel.identity()),
                                          source="fit-accel"))
    assert main(["show", str(p)]) == 0
    out = capsys.readouterr().out
    assert "magnetometer: (no calibration in this file)" in out and "gyroscope: (no model)" in out
    assert "temperature model: none (constant)" in out
    rec = tmp_path / "rec.csv"
    rec.write_text("t,gx,gy,gz,ax,ay,az,mx,my,mz\n0.0,0,0,0,0,0,-9.8,20,0,40\n")
    assert main(["apply", str(p), str(rec), "-o", str(tmp_path / "out.csv")]) == 2
    err = capsys.readouterr().err
    assert "holds no magnetometer calibration" in err and "accel.json" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "out.csv").exists()


def test_sensor_models_of_the_calibration_message():
    assert sensor_models_dict(None) == {"gyro": None, "accel": None, "mag": None}
    d = sensor_models_dict(ImuCalibration(gyro_model(), accel_model(), mag_model()))
    json.dumps(d)
    assert d["gyro"]["units"]["bias"] == "rad/s" and d["accel"]["temperature_model"]["range_C"] == [0.0, 50.0]
    np.testing.assert_allclose(d["mag"]["b_uT"], [12.0, -7.0, 30.0])
    assert np.array(d["mag"]["temperature_model"]["coeffs"]).shape == (12, 4)

"""The daemon with a whole-IMU calibration file, over REAL Zenoh sessions on 127.0.0.1
(multicast scouting off): the models are applied at the edge and counted in status,
published in <prefix>/calibration, kept by a save, replaced per sensor by ``load``, and
written into a VN-100 (through a pty) only when the registers can hold them."""

from __future__ import annotations

import time

import numpy as np

from calib.linear import LinearSensorModel
from calib.model import HardSoftIron
from calib.persistence import CalibrationRecord, load_calibration, save_calibration
from calib.sensor_model import ImuCalibration, MagModel, SensorModel
from calib.temperature import TemperatureModel
from service.config import load_config
from service.testing import client_session, daemon_config_text, free_port, query_json, running_daemon, wait_until


def _config(tmp_path, devices, commands=True):
    port = free_port()
    p = tmp_path / "ahrs.toml"
    p.write_text(daemon_config_text(port, str(tmp_path / "state"), devices, commands=commands))
    return load_config(p), port




def _temperature_model(params, slopes: dict[int, float], range_C) -> TemperatureModel:
    c = np.zeros((12, 4))
    c[:, 0] = params
    for i, v in slopes.items():
        c[i, 1] = v
    return TemperatureModel(c, range_C=range_C)


# the simulator reads 25 C: outside the gyro model's 30-40 C, inside the magnetometer's 5-45 C
GYRO_LIN = LinearSensorModel(np.array([[1, 0.002, 0], [0, 1, -0.001], [0.001, 0, 1]]), [1.001, 0.999, 1.0],
                             [0.002, -0.001, 0.0005])
GYRO = SensorModel(_temperature_model(GYRO_LIN.params(), {9: 1e-5, 10: -2e-5}, (30.0, 40.0)))
ACCEL = SensorModel.constant(LinearSensorModel(np.eye(3), [1.002, 0.998, 1.0], [0.02, -0.03, 0.01]))
MAG_REF = HardSoftIron(np.eye(3), [18.0, -9.0, 6.0])  # the simulator's default hard iron
MAG = MagModel(_temperature_model(MAG_REF.params(), {9: 0.2, 10: -0.1, 11: 0.3}, (5.0, 45.0)))


def test_the_daemon_applies_publishes_saves_and_reloads_the_sensor_models(tmp_path):
    cfg, port = _config(tmp_path, [{"name": "imu0", "url": "sim://?rate=200&seed=3&realtime=1"}])
    state = tmp_path / "state"
    state.mkdir()
    save_calibration(state / "imu0.calibration.json",
                     CalibrationRecord.from_models(ImuCalibration(GYRO, ACCEL, MAG), field_uT=50.0, source="test"))
    accel_only = tmp_path / "accel.json"
    new_accel = SensorModel.constant(LinearSensorModel(np.eye(3), [1.0, 1.0, 1.0], [0.1, 0.1, 0.1]))
    save_calibration(accel_only, CalibrationRecord(None, accel=new_accel, source="fit-accel"))
    sess = client_session(port)
    try:
        with running_daemon(cfg) as d:
            w = d.workers["imu0"]
            assert wait_until(lambda: w.edge.out_of_range["gyro"] > 50, 10.0), w.edge.status()
            assert w.filter.gyro_modelled  # the file's gyro model removes the bias
            time.sleep(1.2)  # a status period: the published counters include them
            st = query_json(sess, "ahrs/imu0/status", timeout_s=10.0)
            sm = st[0]["sensor_models"]
            assert sm["out_of_range"]["gyro"] > 50
            assert sm["active"] == {"gyro": True, "accel": True, "mag": True}
            assert sm["out_of_range"]["accel"] == 0 and sm["out_of_range"]["mag"] == 0
            assert sm["no_temperature"] == {"gyro": 0, "accel": 0, "mag": 0}
            assert st[0]["drops"]["sensor_model_error"] == 0

            (cal,) = query_json(sess, "ahrs/imu0/calibration", timeout_s=10.0)
            models = cal["sensor_models"]
            assert models["gyro"]["temperature_model"]["range_C"] == [30.0, 40.0]
            assert models["gyro"]["units"]["bias"] == "rad/s" and models["accel"]["temperature_model"] is None
            np.testing.assert_allclose(models["accel"]["bias"], [0.02, -0.03, 0.01])
            mag = models["mag"]
            assert mag["temperature_model"]["range_C"] == [5.0, 45.0]
            np.testing.assert_allclose(mag["C"], cal["C"], atol=1e-9)  # the filter's, at 25 C
            np.testing.assert_allclose(mag["b_uT"], cal["b_uT"], atol=1e-9)
            np.testing.assert_allclose(cal["b_uT"], MAG_REF.b_uT, atol=2.0)  # started from the reference
            slope = np.array(mag["temperature_model"]["coeffs"])[9:12, 1]
            np.testing.assert_allclose(slope, [0.2, -0.1, 0.3], atol=1e-9)  # refined, not dropped

            (r,) = query_json(sess, "ahrs/imu0/cmd/write_device", timeout_s=10.0)
            assert r["ok"] is False and "gyro, mag models depend on temperature" in r["refused"], r

            (r,) = query_json(sess, "ahrs/imu0/cmd/save", timeout_s=10.0)
            assert r["ok"], r
            saved = load_calibration(r["file"])
            np.testing.assert_array_equal(saved.gyro.temperature_model.coeffs, GYRO.temperature_model.coeffs)
            assert saved.gyro.range_C == (30.0, 40.0)
            np.testing.assert_array_equal(saved.accel.at(None).bias, ACCEL.at(None).bias)
            assert saved.temperature_model is not None and saved.temperature_model.range_C == (5.0, 45.0)
            np.testing.assert_allclose(saved.temperature_model.coeffs[9:12, 1], [0.2, -0.1, 0.3], atol=1e-9)

            (r,) = query_json(sess, f"ahrs/imu0/cmd/load?path={accel_only}", timeout_s=10.0)
            assert r["ok"] and r["mag_loaded"] is False
            assert r["sensor_models"] == {"gyro": True, "accel": True, "mag": True}
            (cal,) = query_json(sess, "ahrs/imu0/calibration", timeout_s=10.0)
            np.testing.assert_allclose(cal["sensor_models"]["accel"]["bias"], [0.1, 0.1, 0.1])
            assert cal["sensor_models"]["gyro"]["temperature_model"]["range_C"] == [30.0, 40.0]  # kept
            assert cal["sensor_models"]["mag"]["temperature_model"] is not None  # kept
            assert w.filter.gyro_modelled  # the gyro's model kept: its bias estimate too

            # a scale-only gyro model leaves the raw bias to the filter: the wide prior again
            scale_only = tmp_path / "gyro.json"
            save_calibration(scale_only, CalibrationRecord(None, gyro=SensorModel.constant(
                LinearSensorModel(np.eye(3), [1.001, 1.0, 1.0], [0.0, 0.0, 0.0])), source="test"))
            (r,) = query_json(sess, f"ahrs/imu0/cmd/load?path={scale_only}", timeout_s=10.0)
            assert r["ok"], r
            assert not w.filter.gyro_modelled
    finally:
        sess.close()


def test_an_accelerometer_only_state_file_starts_the_magnetometer_uncalibrated(tmp_path):
    cfg, port = _config(tmp_path, [{"name": "imu0", "url": "sim://?rate=200&seed=3&realtime=1"}])
    state = tmp_path / "state"
    state.mkdir()
    save_calibration(state / "imu0.calibration.json", CalibrationRecord(None, accel=ACCEL, source="fit-accel"))
    sess = client_session(port)
    try:
        with running_daemon(cfg) as d:
            assert wait_until(lambda: d.workers["imu0"].samples > 20, 10.0)
            (cal,) = query_json(sess, "ahrs/imu0/calibration", timeout_s=10.0)
            (st,) = query_json(sess, "ahrs/imu0/status", timeout_s=10.0)
    finally:
        sess.close()
    assert st["sensor_models"]["active"] == {"gyro": False, "accel": True, "mag": False}
    assert cal["sensor_models"]["gyro"] is None and cal["sensor_models"]["accel"] is not None
    assert cal["sensor_models"]["mag"]["temperature_model"] is None  # the filter's own, constant
    assert cal["status"] <= 1  # nothing loaded for the magnetometer: learning from nothing


def test_write_device_puts_the_gyro_and_accelerometer_models_into_a_vn100(tmp_path):
    from drivers.fake_vn100 import FakeVn100

    with FakeVn100(binary=True, rate_hz=200, seed=4) as fake:
        cfg, port = _config(tmp_path, [{"name": "vn", "url": f"vn100+binary://{fake.port_path}"}])
        state = tmp_path / "state"
        state.mkdir()
        gyro = SensorModel.constant(GYRO_LIN)
        save_calibration(state / "vn.calibration.json",
                         CalibrationRecord.from_models(ImuCalibration(gyro, ACCEL, MagModel.constant(MAG_REF)),
                                                       field_uT=50.0, source="test"))
        sess = client_session(port)
        try:
            with running_daemon(cfg) as d:
                assert wait_until(lambda: d.workers["vn"].samples > 20, 8.0)
                (r,) = query_json(sess, "ahrs/vn/cmd/write_device", timeout_s=10.0)
        finally:
            sess.close()
    assert r["ok"] is True and r["saved_in_device"] is False, r
    assert "register 84 (gyro) written" in r["message"] and "register 25 (accelerometer) written" in r["message"]
    np.testing.assert_allclose(np.array([float(v) for v in fake.registers[84]]),
                               np.concatenate([GYRO_LIN.matrix.reshape(-1), GYRO_LIN.bias]), atol=1e-6)
    np.testing.assert_allclose(np.array([float(v) for v in fake.registers[25]]),
                               np.concatenate([ACCEL.at(None).matrix.reshape(-1), ACCEL.at(None).bias]), atol=1e-6)
    np.testing.assert_allclose(r["gyro"]["bias"], GYRO_LIN.bias)

"""The sensor models at the edge (service.edge, calib.sensor_model.ImuCorrector) and
through ``ahrs-replay``: the per-sample corrector equals correct_readings, flags are
counted, and a recording distorted by known temperature-dependent gyro, accelerometer and
magnetometer models replays, with those models loaded, exactly as the undistorted one."""

from __future__ import annotations

import csv
import json
import logging

import numpy as np
import pytest

from ahrs.types import FilterSettings
from calib.linear import LinearSensorModel
from calib.model import HardSoftIron
from calib.persistence import CalibrationRecord, load_calibration, save_calibration
from calib.sensor_model import ImuCalibration, ImuCorrector, MagModel, SensorModel, correct_readings
from calib.temperature import TemperatureModel
from drivers.recording import RecordingWriter
from drivers.sample import Sample
from drivers.sim import SimSettings, simulate
from service.edge import EdgeCorrection
from service.replay_cli import main

RANGE_C = (5.0, 45.0)


def _linear(A, s, b, bias_slope, scale_curve=0.0) -> SensorModel:
    lin = LinearSensorModel(np.array(A, dtype=float), s, b)
    c = np.zeros((12, 4))
    c[:, 0] = lin.params()
    c[9:12, 1] = bias_slope
    c[9:12, 3] = np.asarray(bias_slope) * 1e-3
    c[6:9, 2] = scale_curve
    c[0, 1] = 1e-5  # A01 per C
    return SensorModel(TemperatureModel(c, range_C=RANGE_C))


GYRO = _linear([[1, 0.004, -0.002], [0.001, 1, 0.003], [-0.001, 0.002, 1]], [1.002, 0.998, 1.001],
               [0.01, -0.015, 0.008], [2e-4, -1e-4, 3e-4], 2e-7)
ACCEL = _linear([[1, 0.01, 0.0], [-0.005, 1, 0.002], [0.003, -0.004, 1]], [1.01, 0.995, 1.003],
                [0.15, -0.2, 0.3], [3e-3, -2e-3, 4e-3], 1e-6)
MAG_REF = HardSoftIron(np.array([[1.02, 0.01, 0.0], [0.01, 0.97, 0.005], [0.0, 0.005, 1.01]]), [18.0, -9.0, 6.0])


def _mag_model() -> MagModel:
    c = np.zeros((12, 4))
    c[:, 0] = MAG_REF.params()
    c[9:12, 1] = [0.3, -0.25, 0.4]  # hard iron, uT per C
    c[9:12, 2] = [2e-3, 1e-3, -1e-3]
    c[0, 1], c[4, 1], c[8, 2] = 6e-4, -4e-4, 1e-6  # soft iron
    return MagModel(TemperatureModel(c, range_C=RANGE_C))


MAG = _mag_model()


def test_the_per_sample_corrector_equals_correct_readings():
    rng = np.random.default_rng(3)
    cals = [ImuCalibration(GYRO, ACCEL, MAG), ImuCalibration(gyro=GYRO),
            ImuCalibration(SensorModel.constant(GYRO.at(30.0)), SensorModel.constant(ACCEL.at(10.0)),
                           MagModel.constant(MAG_REF)), ImuCalibration(mag=MAG)]
    for cal in cals:
        for to_ref in (True, False):
            k = ImuCorrector(cal, mag_to_reference=to_ref)
            for T in (None, float("nan"), -20.0, 5.0, 17.3, 25.0, 44.99, 45.0, 80.0):
                g, a, m = rng.normal(size=3), rng.normal(size=3) * 9.0, rng.normal(size=3) * 50.0
                want = correct_readings(cal, g, a, m, T, mag_to_reference=to_ref)
                got = k.correct(g, a, m, T)
                for x, y in zip((got.gyro_rad_s, got.accel_m_s2, got.mag_uT),
                                (want.gyro_rad_s, want.accel_m_s2, want.mag_uT)):
                    np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-12)
                assert got.out_of_range == want.out_of_range
    none = ImuCorrector(ImuCalibration(gyro=GYRO)).correct(None, None, None, 20.0)
    assert none.gyro_rad_s is None and not none.out_of_range


def test_edge_counts_flags_per_sensor_and_logs_each_kind_once(caplog):
    caplog.set_level(logging.WARNING, logger="test.edge")
    edge = EdgeCorrection(ImuCalibration(GYRO, SensorModel.constant(LinearSensorModel.identity()), MAG), "imu9",
                          logging.getLogger("test.edge"))
    g, a, m = np.array([0.1, 0.0, 0.0]), np.array([0.0, 0.0, -9.8]), np.array([20.0, 0.0, 40.0])
    s = Sample(1.0, g, a, m, temp_C=30.0, source="x")
    out = edge.apply(s)
    assert out.source == "x" and out.t_s == 1.0 and out.temp_C == 30.0
    np.testing.assert_allclose(out.gyro_rad_s, GYRO.apply(g, 30.0)[0])
    np.testing.assert_allclose(out.mag_uT, MAG.to_reference(m, 30.0)[0])
    for T in (60.0, 61.0, None, None, None):
        edge.apply(Sample(2.0, g, a, m, temp_C=T))
    edge.apply(Sample(3.0, None, a, None, temp_C=70.0))  # no gyro, no mag: the accel's model is constant
    st = edge.status()
    assert st["active"] == {"gyro": True, "accel": True, "mag": True}
    assert st["out_of_range"] == {"gyro": 2, "accel": 0, "mag": 2}
    assert st["no_temperature"] == {"gyro": 3, "accel": 0, "mag": 3}
    msgs = [r.getMessage() for r in caplog.records]
    assert len(msgs) == 4 and sum("outside the gyro model's range 5-45 C" in x for x in msgs) == 1
    assert sum("without a temperature" in x for x in msgs) == 2
    assert edge.temperature_range_C == (30.0, 70.0)  # every finite temperature seen
    nothing = EdgeCorrection()
    assert nothing.temperature_range_C is None
    assert nothing.apply(s) is s  # no models: the sample itself
    assert nothing.temperature_range_C == (30.0, 30.0)
    assert json.dumps(st)  # status-ready


def _chunk():
    # a 5 -> 45 C ramp over the minute, tumbling: every coefficient exercised
    return simulate(SimSettings(scenario="tumble", seed=21, rate_hz=50.0, mag_rate_hz=25.0, temp_start_C=5.0,
                                temp_ramp_C_per_s=40.0 / 60.0), 60.0)


def _write(path, ch, distort: bool) -> None:
    with open(path, "w", newline="") as f:
        w = RecordingWriter(f)
        for i in range(len(ch.t_s)):
            T = float(ch.temp_C[i])
            g, a, m = ch.gyro_rad_s[i], ch.accel_m_s2[i], ch.mag_uT[i]
            m = None if np.isnan(m[0]) else m
            if distort:  # the readings a sensor with these models gives
                g = GYRO.at(T).invert(g)
                a = ACCEL.at(T).invert(a)
                if m is not None:  # to_reference(H, T) = m
                    cT = MAG.at(T)
                    m = cT.b_uT + np.linalg.solve(cT.C, MAG_REF.C @ (m - MAG_REF.b_uT))
            w.write(Sample(float(ch.t_s[i]), g, a, m, temp_C=T))


def _rows(path):
    return [r for r in csv.reader(open(path))][1:]


def test_replay_with_the_models_equals_the_undistorted_recording(tmp_path, capsys):
    ch = _chunk()
    assert ch.temp_C[0] == pytest.approx(5.0) and ch.temp_C[-1] > 44.0
    clean, bent = tmp_path / "clean.csv", tmp_path / "bent.csv"
    _write(clean, ch, distort=False)
    _write(bent, ch, distort=True)
    ref_file, model_file = tmp_path / "ref.json", tmp_path / "models.json"
    save_calibration(ref_file, CalibrationRecord(MAG_REF, field_uT=50.0, source="test"))
    save_calibration(model_file, CalibrationRecord.from_models(ImuCalibration(GYRO, ACCEL, MAG), field_uT=50.0,
                                                               source="test"))
    outs = {}
    # the file's gyro model removes the bias, so that replay starts its bias estimate from
    # the modelled prior; the clean replay is given the same prior
    modelled = f"gyro_bias_init_sigma_rad_s={FilterSettings().gyro_bias_init_sigma_modelled_rad_s!r}"
    for name, rec, cal, extra in (("clean", clean, ref_file, ["--set", modelled]), ("bent", bent, model_file, []),
                                  ("bent_raw", bent, ref_file, [])):
        outs[name] = tmp_path / f"{name}.out.csv"
        assert main([str(rec), "-o", str(outs[name]), "--calibration-in", str(cal), "--no-online-calibration",
                     *extra]) == 0
    err = capsys.readouterr().err
    assert "sensor models applied to every sample: gyro (temperature model 5-45 C), accel (temperature model " \
           "5-45 C), mag (temperature model 5-45 C)" in err
    assert "samples outside a model's temperature range {'gyro': 0, 'accel': 0, 'mag': 0}" in err
    a, b, raw = _rows(outs["clean"]), _rows(outs["bent"]), _rows(outs["bent_raw"])
    assert len(a) == len(b) == len(ch.t_s)
    qa = np.array([[float(x) for x in r[1:5]] for r in a if r[1]])
    qb = np.array([[float(x) for x in r[1:5]] for r in b if r[1]])
    qr = np.array([[float(x) for x in r[1:5]] for r in raw if r[1]])
    assert qa.shape == qb.shape and len(qa) > 0.9 * len(a)
    dq = np.min([np.max(np.abs(qa - qb)), np.max(np.abs(qa + qb))])
    assert dq < 1e-6, dq  # the corrected readings are the clean ones, to rounding
    # without the models the same recording gives a different attitude
    n = min(len(qa), len(qr))
    assert np.max(np.minimum(np.abs(qa[:n] - qr[:n]), np.abs(qa[:n] + qr[:n]))) > 1e-3


def test_replay_calibration_out_keeps_every_model(tmp_path):
    ch = _chunk()
    bent = tmp_path / "bent.csv"
    _write(bent, ch, distort=True)
    model_file, out_cal = tmp_path / "models.json", tmp_path / "learned.json"
    save_calibration(model_file, CalibrationRecord.from_models(ImuCalibration(GYRO, ACCEL, MAG), field_uT=50.0,
                                                               source="test"))
    assert main([str(bent), "-o", str(tmp_path / "o.csv"), "--calibration-in", str(model_file),
                 "--calibration-out", str(out_cal)]) == 0
    got = load_calibration(out_cal)
    np.testing.assert_array_equal(got.gyro.temperature_model.coeffs, GYRO.temperature_model.coeffs)
    np.testing.assert_array_equal(got.accel.temperature_model.coeffs, ACCEL.temperature_model.coeffs)
    assert got.temperature_model is not None and got.temperature_model.range_C == RANGE_C
    # the refined model still carries the hard iron's temperature slope (learned ~ reference here)
    slope = (got.mag_model.at(35.0).b_uT - got.mag_model.at(15.0).b_uT) / 20.0
    np.testing.assert_allclose(slope, (MAG.at(35.0).b_uT - MAG.at(15.0).b_uT) / 20.0, atol=0.05)


def test_replay_with_an_accelerometer_only_file_starts_the_magnetometer_uncalibrated(tmp_path, capsys):
    ch = _chunk()
    rec = tmp_path / "rec.csv"
    _write(rec, ch, distort=False)
    f = tmp_path / "accel.json"
    save_calibration(f, CalibrationRecord(None, accel=SensorModel.constant(LinearSensorModel.identity()),
                                          source="fit-accel"))
    out_a, out_b = tmp_path / "a.csv", tmp_path / "b.csv"
    assert main([str(rec), "-o", str(out_a), "--calibration-in", str(f)]) == 0
    assert main([str(rec), "-o", str(out_b)]) == 0  # nothing loaded
    assert "sensor models applied to every sample: accel (constant)" in capsys.readouterr().err
    assert _rows(out_a) == _rows(out_b)  # an identity accelerometer model and no mag calibration: as nothing


def test_a_reading_the_models_cannot_correct_is_an_error_the_caller_counts():
    huge = SensorModel.constant(LinearSensorModel(np.eye(3), np.ones(3), [-1.7e308, 0.0, 0.0]))
    edge = EdgeCorrection(ImuCalibration(gyro=huge))
    with np.errstate(over="ignore", invalid="ignore"), pytest.raises(ValueError, match="non-finite"):
        edge.apply(Sample(0.0, np.array([1.7e308, 0.0, 0.0]), None, None, temp_C=25.0))
    assert edge.apply(Sample(0.0, np.array([-1.7e308, 1.0, 0.0]), None, None)).gyro_rad_s.tolist() == [0.0, 1.0, 0.0]

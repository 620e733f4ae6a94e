"""Calibration files, schema 3: the gyroscope's and accelerometer's models beside the
magnetometer's, each with its temperature model; a file with only an accelerometer model;
schema-2 files as the schema-2 writer wrote them still load; every defect of the new
objects is a CalibrationFileError naming the file."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

from calib.linear import LinearSensorModel
from calib.model import HardSoftIron
from calib.persistence import (
    SCHEMA_VERSION,
    CalibrationFileError,
    CalibrationRecord,
    load_calibration,
    loads_calibration,
    record_to_dict,
    save_calibration,
)
from calib.sensor_model import ImuCalibration, MagModel, SensorModel
from calib.temperature import TemperatureModel


def gyro_model() -> SensorModel:
    lin = LinearSensorModel(np.array([[1, 0.004, -0.002], [0.001, 1, 0.003], [-0.001, 0.002, 1]]),
                            [1.002, 0.998, 1.001], [0.002, -0.003, 0.0015])
    c = np.zeros((12, 4))
    c[:, 0] = lin.params()
    c[9:12, 1] = [2e-5, -1e-5, 3e-5]  # bias, rad/s per C
    c[9, 2] = 1e-7
    c[11, 3] = -2e-9
    c[6, 1] = 1e-5  # x scale per C
    return SensorModel(TemperatureModel(c, range_C=(5.0, 45.0)))


def accel_model(temperature: bool = True) -> SensorModel:
    lin = LinearSensorModel(np.array([[1, 0.01, 0.0], [-0.005, 1, 0.002], [0.003, -0.004, 1]]),
                            [1.01, 0.995, 1.003], [0.05, -0.08, 0.12])
    if not temperature:
        return SensorModel.constant(lin)
    c = np.zeros((12, 4))
    c[:, 0] = lin.params()
    c[9:12, 1] = [1e-3, -5e-4, 2e-3]  # bias, m/s^2 per C
    c[8, 2] = 2e-7  # z scale, quadratic
    return SensorModel(TemperatureModel(c, range_C=(0.0, 50.0)))


def mag_model() -> MagModel:
    ref = HardSoftIron(np.array([[1.05, 0.02, 0.0], [0.02, 0.96, 0.01], [0.0, 0.01, 1.0]]), [12.0, -7.0, 30.0])
    c = np.zeros((12, 4))
    c[:, 0] = ref.params()
    c[9:12, 1] = [0.3, -0.2, 0.25]  # hard iron, uT per C
    c[9, 3] = 1e-4
    c[0, 1] = 5e-4
    return MagModel(TemperatureModel(c, range_C=(5.0, 45.0)))


def full_record() -> CalibrationRecord:
    return CalibrationRecord.from_models(ImuCalibration(gyro_model(), accel_model(), mag_model()),
                                         field_uT=49.5, source="fit-temperature", device="imu0")


def _same_model(a, b) -> None:
    np.testing.assert_allclose(a.temperature_model.coeffs, b.temperature_model.coeffs, rtol=0, atol=0)
    assert a.temperature_model.range_C == b.temperature_model.range_C
    assert a.temperature_model.reference_C == b.temperature_model.reference_C


def test_schema_3_round_trip_of_every_sensor_model(tmp_path):
    p = tmp_path / "imu.json"
    rec = full_record()
    save_calibration(p, rec)
    got = load_calibration(p)
    _same_model(rec.gyro, got.gyro)
    _same_model(rec.accel, got.accel)
    assert got.temperature_model is not None
    np.testing.assert_array_equal(got.temperature_model.coeffs, mag_model().temperature_model.coeffs)
    np.testing.assert_array_equal(got.calibration.C, mag_model().reference.C)
    cal = got.imu_calibration()
    for T in (5.0, 17.0, 25.0, 40.0):  # the loaded models correct exactly as the originals
        g = np.array([0.3, -0.1, 0.2])
        np.testing.assert_allclose(cal.gyro.apply(g, T)[0], gyro_model().apply(g, T)[0], rtol=1e-15)
        np.testing.assert_allclose(cal.mag.apply(np.array([20.0, 5.0, -40.0]), T)[0],
                                   mag_model().apply(np.array([20.0, 5.0, -40.0]), T)[0], rtol=1e-15)

    d = json.loads(p.read_text())
    assert d["schema_version"] == SCHEMA_VERSION == 3
    g = d["gyro"]
    assert g["units"] == {"bias": "rad/s", "scale": "1", "misalignment": "1", "temperature": "degC"}
    assert d["accel"]["units"]["bias"] == "m/s^2"
    assert [g["misalignment"][i][i] for i in range(3)] == [1.0, 1.0, 1.0]
    assert g["misalignment"][0][1] == 0.004 and g["scale"] == [1.002, 0.998, 1.001]
    assert g["bias"] == [0.002, -0.003, 0.0015]  # the values at 25 C
    assert g["temperature_model"]["range_C"] == [5.0, 45.0]
    assert g["temperature_model"]["coeffs"][9] == [0.002, 2e-5, 1e-7, 0.0]
    assert d["C"] == mag_model().reference.C.tolist() and d["b"] == [12.0, -7.0, 30.0]


def test_a_constant_model_is_written_without_temperature_model(tmp_path):
    p = tmp_path / "a.json"
    save_calibration(p, CalibrationRecord(None, accel=accel_model(temperature=False), source="fit-accel"))
    d = json.loads(p.read_text())
    assert d["accel"]["temperature_model"] is None and d["gyro"] is None
    got = load_calibration(p)
    assert not got.accel.depends_on_temperature
    np.testing.assert_allclose(got.accel.at(None).bias, [0.05, -0.08, 0.12])


def test_an_accelerometer_only_file_has_no_magnetometer_calibration(tmp_path):
    p = tmp_path / "accel.json"
    save_calibration(p, CalibrationRecord(None, accel=accel_model(), source="fit-accel"))
    d = json.loads(p.read_text())
    assert d["C"] is None and d["b"] is None and d["temperature_model"] is None
    got = load_calibration(p)
    assert got.calibration is None and got.mag_model is None and got.gyro is None
    cal = got.imu_calibration()
    assert cal.mag is None and cal.gyro is None and cal.accel is not None
    # C and b absent altogether: the same
    del d["C"], d["b"]
    p.write_text(json.dumps(d))
    assert load_calibration(p).calibration is None


# Written by the schema-2 writer (main at c11d97c, calib/persistence.py): json.dumps(record_to_dict(record)).
SCHEMA_2_FILE = (
    '{"schema_version": 2, "units": {"b": "uT", "C": "1", "temperature": "degC"}, "C": [[0.98, 0.02, -0.01], '
    '[0.02, 1.03, 0.015], [-0.01, 0.015, 0.99]], "b": [12.5, -3.25, 40.0], "quality": {"residual_pct": 0.8, '
    '"coverage": 0.92, "condition_number": 1.06, "status": 3, "n_samples": 800, "field_uT": 49.7}, "device": '
    '"vn100-0123", "created_utc": "2025-03-01T10:00:00+00:00", "source": "online", "field_uT": 49.7, '
    '"b_sigma_uT": [0.02, 0.03, 0.025], "temperature_C": 31.5, "temperature_model": {"reference_C": 25.0, '
    '"coeffs": [[0.98, 0.0, 0.0, 0.0], [0.02, 0.0, 0.0, 0.0], [-0.01, 0.0, 0.0, 0.0], [0.02, 0.0, 0.0, 0.0], '
    '[1.03, 0.0, 0.0, 0.0], [0.015, 0.0, 0.0, 0.0], [-0.01, 0.0, 0.0, 0.0], [0.015, 0.0, 0.0, 0.0], '
    '[0.99, 0.0, 0.0, 0.0], [12.5, 0.05, 0.0, 0.0], [-3.25, 0.0, 0.0, 0.0], [40.0, 0.0, 0.0, 0.0]], '
    '"range_C": [-10.0, 60.0]}, "bank": [{"C": [[1.01, -0.03, 0.0], [-0.03, 0.97, 0.02], [0.0, 0.02, 1.04]], '
    '"b_uT": [30.25, 8.5, -11.0], "field_uT": 50.1, "residual_pct": 1.25, "accepted_s": 1834.5, "source": "fit"}]}'
)


def test_schema_2_file_still_loads_with_its_temperature_model(tmp_path):
    p = tmp_path / "v2.json"
    p.write_text(SCHEMA_2_FILE)
    got = load_calibration(p)
    np.testing.assert_array_equal(got.calibration.b_uT, [12.5, -3.25, 40.0])
    assert got.gyro is None and got.accel is None and len(got.bank) == 1 and got.bank[0].source == "fit"
    mag = got.imu_calibration().mag
    assert mag.depends_on_temperature and mag.range_C == (-10.0, 60.0)
    np.testing.assert_allclose(mag.at(35.0).b_uT, [13.0, -3.25, 40.0])
    # gyro/accel keys in a schema-2 file are not schema 2: ignored, as the schema-2 reader did
    d = json.loads(SCHEMA_2_FILE)
    d["gyro"] = "anything"
    p.write_text(json.dumps(d))
    assert load_calibration(p).gyro is None
    # saved again: schema 3, the same content
    save_calibration(p, got)
    again = load_calibration(p)
    assert json.loads(p.read_text())["schema_version"] == 3
    np.testing.assert_array_equal(again.temperature_model.coeffs, got.temperature_model.coeffs)


def test_record_validation_of_the_new_fields():
    with pytest.raises(ValueError, match="holds no calibration"):
        CalibrationRecord(None)
    with pytest.raises(ValueError, match="needs the calibration"):
        CalibrationRecord(None, temperature_model=mag_model().temperature_model, accel=accel_model())
    with pytest.raises(ValueError, match="gyro must be a SensorModel"):
        CalibrationRecord(HardSoftIron.identity(), gyro=LinearSensorModel.identity())
    rec = CalibrationRecord.from_models(ImuCalibration(mag=MagModel.constant(HardSoftIron.identity())))
    assert rec.temperature_model is None and rec.calibration is not None


def _good() -> dict:
    return json.loads(json.dumps(record_to_dict(full_record())))


def _corruptions():
    def mod(path, value):
        d = _good()
        node = d
        for k in path[:-1]:
            node = node[k]
        if value is KeyError:
            del node[path[-1]]
        else:
            node[path[-1]] = value
        return json.dumps(d).encode()

    eye = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]
    yield "gyro list", mod(["gyro"], [1, 2]), "gyro: expected an object"
    yield "gyro units", mod(["gyro", "units", "bias"], "deg/s"), "gyro: units of 'bias' are 'deg/s'"
    yield "accel units", mod(["accel", "units"], "SI"), "accel: 'units' must be an object"
    yield "no bias", mod(["gyro", "bias"], KeyError), "gyro: missing 'bias'"
    yield "no scale", mod(["accel", "scale"], KeyError), "accel: missing 'scale'"
    yield "A 2x3", mod(["gyro", "misalignment"], eye[:2]), "'misalignment'"
    yield "A diag", mod(["gyro", "misalignment"], [[1.1, 0, 0], [0, 1, 0], [0, 0, 1]]), "unit diagonal"
    yield "A singular", mod(["gyro", "misalignment"], [[1, 1, 0], [1, 1, 0], [0, 0, 1]]), "singular"
    yield "scale zero", mod(["accel", "scale"], [1, 0, 1]), "non-zero"
    yield "scale str", mod(["accel", "scale"], [1, "1", 1]), "'scale'"
    yield "bias bool", mod(["gyro", "bias"], [0, True, 0]), "'bias'"
    yield "bias huge int", mod(["gyro", "bias"], [10 ** 400, 0, 0]), "'bias'"
    yield "bias huge", mod(["gyro", "bias"], [1e300, 0, 0]), "beyond"
    yield "tm not object", mod(["gyro", "temperature_model"], [1, 2]), "'temperature_model' must be an object"
    yield "tm no coeffs", mod(["gyro", "temperature_model", "coeffs"], KeyError), "lacks 'coeffs'"
    yield "tm 11 rows", mod(["gyro", "temperature_model", "coeffs"], [[0, 0, 0, 0]] * 11), "12 rows"
    yield "tm row 3", mod(["accel", "temperature_model", "coeffs"], [[0, 0, 0]] * 12), "coeffs"
    yield "tm huge coeff", mod(["accel", "temperature_model", "coeffs", 3, 3], 1e200), "beyond"
    yield "tm huge int", mod(["accel", "temperature_model", "coeffs", 3, 3], 10 ** 400), "coeffs"
    yield "tm range reversed", mod(["gyro", "temperature_model", "range_C"], [45, 5]), "range_C"
    yield "tm range absurd", mod(["gyro", "temperature_model", "range_C"], [-500, 5]), "range_C"
    yield "tm range short", mod(["gyro", "temperature_model", "range_C"], [5]), "range_C"
    yield "tm reference", mod(["gyro", "temperature_model", "reference_C"], "25"), "reference_C"
    yield "tm c0", mod(["gyro", "bias", 0], 0.5), "gyro: 'temperature_model' disagrees with misalignment"
    # the x scale 1.01 - 0.05/C reaches zero at 45.2 C, inside 0..50 C
    yield "scale crosses zero", mod(["accel", "temperature_model", "coeffs", 6, 1], -0.05), "passes through zero"
    yield "mag c0", mod(["b", 0], 11.0), "disagrees with C and b"
    yield "mag C without b", mod(["b"], None), "missing 'b'"
    yield "mag tm without C", json.dumps({**_good(), "C": None, "b": None}).encode(), "needs 'C' and 'b'"
    yield "nothing", json.dumps({"schema_version": 3, "C": None, "b": None}).encode(), "holds no calibration"
    yield "mag singular over range", mod(["temperature_model", "coeffs", 4, 1], -0.1), "singular inside"


@pytest.mark.parametrize("label,content,why", list(_corruptions()), ids=[c[0] for c in _corruptions()])
def test_corrupt_schema_3_objects_raise_named_error(tmp_path, label, content, why):
    p = tmp_path / "broken3.json"
    p.write_bytes(content)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no overflow on the way to the refusal
        with pytest.raises(CalibrationFileError) as ei:
            load_calibration(p)
    msg = str(ei.value)
    assert str(p) in msg, msg
    assert why in msg, msg


def test_the_good_schema_3_seed_loads():
    assert loads_calibration(json.dumps(_good()).encode(), "good").gyro is not None


def test_a_range_that_excludes_25_C_round_trips(tmp_path):
    """The stored values are the polynomials at 25 C (c0), not the values held at the
    range's end: found by the daemon test with a gyro model fitted over 30-40 C."""
    c = gyro_model().temperature_model.coeffs.copy()
    g = SensorModel(TemperatureModel(c, range_C=(30.0, 40.0)))
    m = MagModel(TemperatureModel(mag_model().temperature_model.coeffs, range_C=(30.0, 40.0)))
    p = tmp_path / "hot.json"
    save_calibration(p, CalibrationRecord.from_models(ImuCalibration(g, None, m), source="t"))
    got = load_calibration(p)
    np.testing.assert_array_equal(got.gyro.temperature_model.coeffs, c)
    np.testing.assert_array_equal(got.temperature_model.coeffs, m.temperature_model.coeffs)
    assert json.loads(p.read_text())["gyro"]["bias"] == c[9:12, 0].tolist()

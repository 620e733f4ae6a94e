"""Calibration files: round trip, atomic writes, every corruption gives a named error."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from calib.model import HardSoftIron
from calib.persistence import (
    CalibrationFileError,
    CalibrationRecord,
    load_calibration,
    record_from_dict,
    record_to_dict,
    save_calibration,
)
from calib.quality import Quality
from calib.temperature import TemperatureModel


def _record(**kw) -> CalibrationRecord:
    C = np.array([[0.98, 0.02, -0.01], [0.02, 1.03, 0.015], [-0.01, 0.015, 0.99]])
    coeffs = np.zeros((12, 4))
    coeffs[:, 0] = np.concatenate([C.reshape(-1), [12.5, -3.25, 40.0]])
    coeffs[9, 1] = 0.05
    base = dict(
        calibration=HardSoftIron(C, np.array([12.5, -3.25, 40.0])),
        quality=Quality(0.8, 0.92, 1.06, 3, 800, 49.7),
        field_uT=49.7,
        b_sigma_uT=np.array([0.02, 0.03, 0.025]),
        device="vn100-0123",
        created_utc="2025-03-01T10:00:00+00:00",
        source="fit:ellipsoid",
        temperature_C=31.5,
        temperature_model=TemperatureModel(coeffs, range_C=(-10.0, 60.0)),
    )
    base.update(kw)
    return CalibrationRecord(**base)


def _same(a: CalibrationRecord, b: CalibrationRecord) -> None:
    np.testing.assert_array_equal(a.calibration.C, b.calibration.C)
    np.testing.assert_array_equal(a.calibration.b_uT, b.calibration.b_uT)
    assert a.quality == b.quality
    assert a.field_uT == b.field_uT and a.device == b.device and a.created_utc == b.created_utc
    assert a.source == b.source and a.temperature_C == b.temperature_C
    if a.b_sigma_uT is None:
        assert b.b_sigma_uT is None
    else:
        np.testing.assert_array_equal(a.b_sigma_uT, b.b_sigma_uT)
    if a.temperature_model is None:
        assert b.temperature_model is None
    else:
        np.testing.assert_array_equal(a.temperature_model.coeffs, b.temperature_model.coeffs)
        assert a.temperature_model.range_C == b.temperature_model.range_C


def test_round_trip_full_and_minimal(tmp_path):
    p = tmp_path / "cal.json"
    rec = _record()
    save_calibration(p, rec)
    _same(rec, load_calibration(p))
    d = json.loads(p.read_text())
    assert d["schema_version"] == 1
    assert d["units"] == {"b": "uT", "C": "1", "temperature": "degC"}
    assert len(d["C"]) == 3 and all(len(r) == 3 for r in d["C"]) and len(d["b"]) == 3
    minimal = CalibrationRecord(HardSoftIron.identity())
    save_calibration(p, minimal)
    _same(minimal, load_calibration(p))
    # optional keys may be absent altogether
    p.write_text(json.dumps({"schema_version": 1, "C": np.eye(3).tolist(), "b": [1, 2, 3]}))
    got = load_calibration(p)
    np.testing.assert_array_equal(got.calibration.b_uT, [1, 2, 3])
    assert got.quality is None and got.source == "unknown"


def test_dict_round_trip():
    rec = _record()
    _same(rec, record_from_dict(json.loads(json.dumps(record_to_dict(rec)))))


def test_atomic_write_leaves_no_temp_file(tmp_path):
    p = tmp_path / "cal.json"
    save_calibration(p, _record())
    save_calibration(p, _record(source="online"))
    assert sorted(os.listdir(tmp_path)) == ["cal.json"]
    assert load_calibration(p).source == "online"


def test_failed_serialisation_keeps_old_file(tmp_path):
    p = tmp_path / "cal.json"
    save_calibration(p, _record())
    before = p.read_bytes()
    bad = _record(quality=Quality(float("nan"), 0.5, 1.0, 1, 10, 50.0))  # NaN only caught at write
    with pytest.raises(CalibrationFileError, match="cal.json"):
        save_calibration(p, bad)
    assert p.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["cal.json"]


def test_failed_rename_keeps_old_file_and_removes_temp(tmp_path, monkeypatch):
    p = tmp_path / "cal.json"
    save_calibration(p, _record())
    before = p.read_bytes()

    def no_space(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", no_space)  # failure injection at the rename step
    with pytest.raises(CalibrationFileError, match="cal.json.*No space"):
        save_calibration(p, _record(source="online"))
    monkeypatch.undo()
    assert p.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["cal.json"]


def test_write_into_missing_dir_or_onto_directory(tmp_path):
    with pytest.raises(CalibrationFileError, match="nodir"):
        save_calibration(tmp_path / "nodir" / "cal.json", _record())
    target = tmp_path / "adir"
    target.mkdir()
    (target / "x").write_text("keep")
    with pytest.raises(CalibrationFileError, match="adir"):
        save_calibration(target, _record())
    assert (target / "x").read_text() == "keep"
    assert sorted(os.listdir(tmp_path)) == ["adir"]


def _good_dict() -> dict:
    return json.loads(json.dumps(record_to_dict(_record())))


def _corruptions():
    yield "not json", b"{ this is not json", "not valid JSON"
    yield "truncated", json.dumps(_good_dict())[:40].encode(), "not valid JSON"
    yield "binary", b"\xff\xfe\x00garbage", "UTF-8"
    yield "list", b"[1, 2, 3]", "JSON object"
    yield "empty", b"", "not valid JSON"

    def mod(**changes):
        d = _good_dict()
        for k, v in changes.items():
            if v is KeyError:
                del d[k]
            else:
                d[k] = v
        return json.dumps(d).encode()

    yield "no version", mod(schema_version=KeyError), "schema_version"
    yield "version 2", mod(schema_version=2), "schema_version"
    yield "version str", mod(schema_version="1"), "schema_version"
    yield "gauss", mod(units={"b": "Gauss", "C": "1", "temperature": "degC"}), "units"
    yield "no C", mod(C=KeyError), "'C'"
    yield "C 2x3", mod(C=[[1, 0, 0], [0, 1, 0]]), "'C'"
    yield "C row short", mod(C=[[1, 0], [0, 1, 0], [0, 0, 1]]), "'C'"
    yield "b short", mod(b=[1, 2]), "'b'"
    yield "b str", mod(b=[1, "2", 3]), "'b'"
    yield "b bool", mod(b=[1, True, 3]), "'b'"
    yield "singular", mod(C=[[1, 0, 0], [0, 0, 0], [0, 0, 1]]), "singular"
    yield "NaN", json.dumps(_good_dict()).replace("12.5", "NaN").encode(), "NaN"
    yield "Infinity", json.dumps(_good_dict()).replace("-3.25", "-Infinity").encode(), "Infinity"
    yield "quality", mod(quality={"status": 9}), "quality"
    yield "sigma", mod(b_sigma_uT=[0.1, -0.2, 0.1]), "b_sigma_uT"
    yield "field", mod(field_uT=-5), "field_uT"
    yield "temp str", mod(temperature_C="warm"), "temperature_C"
    yield "tmodel", mod(temperature_model={"coeffs": [[1, 2, 3, 4]]}), "12"
    yield "device", mod(device=7), "device"


@pytest.mark.parametrize("label,content,why", list(_corruptions()), ids=[c[0] for c in _corruptions()])
def test_corrupt_files_raise_named_error(tmp_path, label, content, why):
    p = tmp_path / "broken_cal.json"
    p.write_bytes(content)
    with pytest.raises(CalibrationFileError) as ei:
        load_calibration(p)
    msg = str(ei.value)
    assert str(p) in msg, msg
    assert why in msg, msg


def test_missing_file_raises_named_error(tmp_path):
    p = tmp_path / "nope.json"
    with pytest.raises(CalibrationFileError, match="nope.json"):
        load_calibration(p)


def test_record_from_dict_names_the_payload():
    with pytest.raises(CalibrationFileError, match="^zenoh:ahrs/calib"):
        record_from_dict({"schema_version": 1}, name="zenoh:ahrs/calib")


def test_record_validation():
    with pytest.raises(ValueError):
        _record(field_uT=float("nan"))
    with pytest.raises(ValueError):
        _record(b_sigma_uT=np.ones(2))
    with pytest.raises(ValueError):
        _record(source="")
    with pytest.raises(ValueError):
        _record(temperature_model=TemperatureModel(np.zeros((3, 4))))

"""Calibration files: round trip, atomic writes, every corruption gives a named error;
schema 3 with the gyroscope and accelerometer models beside the magnetometer's, schema-1
and schema-2 files still read."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from calib.bank import BANK_MAX_ENTRIES, StoredCalibration
from calib.model import HardSoftIron
from calib.persistence import (
    SCHEMA_VERSION,
    CalibrationFileError,
    CalibrationRecord,
    load_calibration,
    record_from_dict,
    record_to_dict,
    save_calibration,
)
from calib.quality import Quality
from calib.temperature import TemperatureModel


def _bank() -> tuple[StoredCalibration, ...]:
    """Two stored calibrations, most recent first; the second with every optional value absent."""
    C1 = np.array([[1.01, -0.03, 0.0], [-0.03, 0.97, 0.02], [0.0, 0.02, 1.04]])
    return (
        StoredCalibration(HardSoftIron(C1, np.array([30.25, 8.5, -11.0])), field_uT=50.1, residual_pct=1.25,
                          accepted_s=1834.5, source="fit"),
        StoredCalibration(HardSoftIron(np.eye(3) * 0.99, np.array([12.0, -3.0, 41.0])), field_uT=None,
                          residual_pct=None, accepted_s=None, source="loaded"),
    )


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
        bank=_bank(),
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
    assert isinstance(b.bank, tuple) and len(a.bank) == len(b.bank)
    for ea, eb in zip(a.bank, b.bank):
        np.testing.assert_array_equal(ea.calibration.C, eb.calibration.C)
        np.testing.assert_array_equal(ea.calibration.b_uT, eb.calibration.b_uT)
        assert (ea.field_uT, ea.residual_pct, ea.accepted_s, ea.source) == \
            (eb.field_uT, eb.residual_pct, eb.accepted_s, eb.source)


def test_round_trip_full_and_minimal(tmp_path):
    p = tmp_path / "cal.json"
    rec = _record()
    save_calibration(p, rec)
    _same(rec, load_calibration(p))
    d = json.loads(p.read_text())
    assert d["schema_version"] == SCHEMA_VERSION == 3
    assert d["units"] == {"b": "uT", "C": "1", "temperature": "degC"}
    assert len(d["C"]) == 3 and all(len(r) == 3 for r in d["C"]) and len(d["b"]) == 3
    assert d["bank"] == [
        {"C": [[1.01, -0.03, 0.0], [-0.03, 0.97, 0.02], [0.0, 0.02, 1.04]], "b_uT": [30.25, 8.5, -11.0],
         "field_uT": 50.1, "residual_pct": 1.25, "accepted_s": 1834.5, "source": "fit"},
        {"C": (np.eye(3) * 0.99).tolist(), "b_uT": [12.0, -3.0, 41.0],
         "field_uT": None, "residual_pct": None, "accepted_s": None, "source": "loaded"},
    ]
    minimal = CalibrationRecord(HardSoftIron.identity())
    save_calibration(p, minimal)
    _same(minimal, load_calibration(p))
    assert json.loads(p.read_text())["bank"] == []
    # optional keys may be absent altogether, in every schema
    for ver in (1, 2, 3):
        p.write_text(json.dumps({"schema_version": ver, "C": np.eye(3).tolist(), "b": [1, 2, 3]}))
        got = load_calibration(p)
        np.testing.assert_array_equal(got.calibration.b_uT, [1, 2, 3])
        assert got.quality is None and got.source == "unknown" and got.bank == ()
    p.write_text(json.dumps({"schema_version": 2, "C": np.eye(3).tolist(), "b": [1, 2, 3], "bank": None}))
    assert load_calibration(p).bank == ()
    # a full bank of the most entries allowed
    full = _record(bank=_bank() * (BANK_MAX_ENTRIES // 2))
    save_calibration(p, full)
    _same(full, load_calibration(p))


# A schema-1 file exactly as the schema-1 writer (commit d16cb34, calib/persistence.py)
# wrote it: json.dumps(record_to_dict(record), indent=2) + newline.
SCHEMA_1_FILE = """{
  "schema_version": 1,
  "units": {
    "b": "uT",
    "C": "1",
    "temperature": "degC"
  },
  "C": [
    [
      0.98,
      0.02,
      -0.01
    ],
    [
      0.02,
      1.03,
      0.015
    ],
    [
      -0.01,
      0.015,
      0.99
    ]
  ],
  "b": [
    12.5,
    -3.25,
    40.0
  ],
  "quality": {
    "residual_pct": 0.8,
    "coverage": 0.92,
    "condition_number": 1.06,
    "status": 3,
    "n_samples": 800,
    "field_uT": 49.7
  },
  "device": "vn100-0123",
  "created_utc": "2025-03-01T10:00:00+00:00",
  "source": "online",
  "field_uT": 49.7,
  "b_sigma_uT": [
    0.02,
    0.03,
    0.025
  ],
  "temperature_C": 31.5,
  "temperature_model": null
}
"""


def test_schema_1_file_still_loads_with_an_empty_bank(tmp_path):
    p = tmp_path / "old.calibration.json"
    p.write_text(SCHEMA_1_FILE)
    got = load_calibration(p)
    _same(_record(source="online", temperature_model=None, bank=()), got)
    assert got.bank == ()
    # saved again, it becomes a schema-3 file with the same content and an empty bank
    save_calibration(p, got)
    d = json.loads(p.read_text())
    assert d["schema_version"] == 3 and d["bank"] == [] and d["gyro"] is None and d["accel"] is None
    _same(got, load_calibration(p))


def test_schema_1_ignores_a_bank_key_as_the_schema_1_reader_did(tmp_path):
    p = tmp_path / "old.calibration.json"
    d = json.loads(SCHEMA_1_FILE)
    d["bank"] = "whatever a schema-1 file carried"
    p.write_text(json.dumps(d))
    assert load_calibration(p).bank == ()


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
    yield "version 4", mod(schema_version=4), "schema_version 4 (this version reads 1, 2 and 3)"
    yield "version 0", mod(schema_version=0), "schema_version"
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


    # the bank: the error names the entry (the second one is broken: index 1)
    def bank(entry_changes=None, entries=None):
        d = _good_dict()
        if entries is not None:
            d["bank"] = entries
        else:
            for k, v in entry_changes.items():
                if v is KeyError:
                    del d["bank"][1][k]
                else:
                    d["bank"][1][k] = v
        return json.dumps(d).encode()

    good_entry = _good_dict()["bank"][0]
    yield "bank object", bank(entries={"C": good_entry["C"]}), "'bank' must be a list"
    yield "bank str", bank(entries="fit"), "'bank' must be a list"
    yield "bank 9", bank(entries=[good_entry] * 9), "'bank' holds 9 calibrations, at most 8"
    yield "bank entry list", bank(entries=[good_entry, [1, 2, 3]]), "bank entry 1: expected an object"
    yield "bank entry null", bank(entries=[good_entry, None]), "bank entry 1: expected an object"
    yield "bank no C", bank({"C": KeyError}), "bank entry 1: missing 'C'"
    yield "bank no b", bank({"b_uT": KeyError}), "bank entry 1: missing 'b_uT'"
    yield "bank no source", bank({"source": KeyError}), "bank entry 1: missing 'source'"
    yield "bank C 2x3", bank({"C": [[1, 0, 0], [0, 1, 0]]}), "bank entry 1: 'C'"
    yield "bank singular", bank({"C": [[1, 0, 0], [0, 0, 0], [0, 0, 1]]}), "bank entry 1: soft-iron matrix C is singular"
    yield "bank b short", bank({"b_uT": [1, 2]}), "bank entry 1: 'b_uT'"
    yield "bank b bool", bank({"b_uT": [1, False, 3]}), "bank entry 1: 'b_uT'"
    yield "bank field low", bank({"field_uT": 0.5}), "bank entry 1: field_uT must be between 1 and 1000"
    yield "bank field high", bank({"field_uT": 5000}), "bank entry 1: field_uT must be between 1 and 1000"
    yield "bank field str", bank({"field_uT": "50"}), "bank entry 1: 'field_uT'"
    yield "bank residual", bank({"residual_pct": -0.1}), "bank entry 1: residual_pct must be >= 0"
    yield "bank accepted", bank({"accepted_s": [1]}), "bank entry 1: 'accepted_s'"
    yield "bank accepted bool", bank({"accepted_s": True}), "bank entry 1: 'accepted_s'"
    yield "bank source empty", bank({"source": ""}), "bank entry 1: 'source'"
    yield "bank source int", bank({"source": 3}), "bank entry 1: 'source'"
    yield "bank NaN", json.dumps(_good_dict()).replace("30.25", "NaN").encode(), "NaN"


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


def test_record_bank_validation():
    listed = _record(bank=list(_bank())).bank  # a list is stored as a tuple of the same entries
    assert isinstance(listed, tuple) and [e.source for e in listed] == ["fit", "loaded"]
    assert CalibrationRecord(HardSoftIron.identity()).bank == ()
    with pytest.raises(ValueError, match="at most 8"):
        _record(bank=_bank() * 4 + _bank()[:1])
    with pytest.raises(ValueError, match="bank entry 1 must be a StoredCalibration"):
        _record(bank=(_bank()[0], HardSoftIron.identity()))
    with pytest.raises(ValueError, match="bank must be a sequence"):
        _record(bank=None)
    with pytest.raises(ValueError, match="bank must be a sequence"):
        _record(bank=_bank()[0])


def _stored(**kw) -> StoredCalibration:
    base = dict(calibration=HardSoftIron.identity(), field_uT=49.0, residual_pct=0.5, accepted_s=12.0, source="fit")
    base.update(kw)
    return StoredCalibration(**base)


def test_stored_calibration_validation():
    s = _stored(field_uT=np.float32(49.5), residual_pct=0, accepted_s=-3)
    assert type(s.field_uT) is float and s.residual_pct == 0.0 and s.accepted_s == -3.0
    for v in (1.0, 1000.0, None):
        assert _stored(field_uT=v).field_uT == v
    _stored(residual_pct=None, accepted_s=None)
    bad = [
        dict(calibration=np.eye(3)),
        dict(field_uT=0.99), dict(field_uT=1000.5), dict(field_uT=0.0), dict(field_uT=float("nan")),
        dict(field_uT=float("inf")), dict(field_uT="49"), dict(field_uT=True),
        dict(residual_pct=-1e-9), dict(residual_pct=float("nan")), dict(residual_pct="1"),
        dict(accepted_s=float("inf")), dict(accepted_s="now"), dict(accepted_s=False),
        dict(source=""), dict(source=None), dict(source=7),
    ]
    for kw in bad:
        with pytest.raises(ValueError):
            _stored(**kw)
    with pytest.raises(ValueError, match="singular"):  # C invertible, through HardSoftIron
        _stored(calibration=HardSoftIron(np.diag([1.0, 0.0, 1.0]), np.zeros(3)))
    with pytest.raises(Exception):  # frozen
        s.source = "other"  # type: ignore[misc]


def test_a_huge_integer_in_a_calibration_file_is_a_clear_error(tmp_path):
    """Found by tests/bench/bench_fuzz.py: a 400-digit integer where a number belongs
    raised OverflowError out of the loader."""
    import json as _json

    from calib.persistence import CalibrationFileError, loads_calibration

    good = _good_dict()
    loads_calibration(_json.dumps(good).encode(), "good.json")  # the seed itself loads
    for key in ("b", "field_uT"):
        d = dict(good)
        d[key] = [10 ** 400, 0, 0] if key == "b" else 10 ** 400
        with pytest.raises(CalibrationFileError):
            loads_calibration(_json.dumps(d).encode(), "huge.json")


def test_a_soft_iron_matrix_of_huge_entries_is_refused_without_overflow_warnings():
    """Found by bench_fuzz: C entries of 1e300 made det() overflow (a RuntimeWarning)
    before the file was refused."""
    import json as _json
    import warnings

    from calib.persistence import CalibrationFileError, loads_calibration

    d = _good_dict()
    d["C"] = [[1e300, 0, 0], [0, 1e300, 0], [0, 0, 1e300]]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(CalibrationFileError, match="beyond"):
            loads_calibration(_json.dumps(d).encode(), "huge-C.json")

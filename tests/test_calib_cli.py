"""ahrs-calib: fit / show / apply through main([...]) on temporary files."""

from __future__ import annotations

import csv
import json
import logging

import numpy as np
import pytest

from calib.bank import StoredCalibration
from calib.model import HardSoftIron
from calib.persistence import CalibrationRecord, load_calibration, save_calibration
from drivers.recording import RecordingWriter
from drivers.sample import Sample
from service.calib_cli import main

A_TRUE = np.array([[1.2, 0.1, 0.0], [0.1, 0.9, 0.05], [0.0, 0.05, 1.0]])
B_TRUE = np.array([15.0, -8.0, 20.0])


def _write_recording(path, H, every_third_without_mag=True, temp=30.0):
    with open(path, "w", newline="") as f:
        w = RecordingWriter(f)
        for i, h in enumerate(H):
            no_mag = every_third_without_mag and i % 3 == 0
            w.write(
                Sample(
                    t_s=0.01 * i,
                    gyro_rad_s=np.array([0.01, -0.02, 0.03]),
                    accel_m_s2=np.array([0.0, 0.0, -9.81]) if i % 2 else None,
                    mag_uT=None if no_mag else h,
                    temp_C=temp,
                )
            )


def _sphere_data(n=450, seed=0):
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    return (50.0 * u) @ A_TRUE.T + B_TRUE + rng.normal(scale=0.3, size=(n, 3))


@pytest.fixture()
def recording(tmp_path):
    p = tmp_path / "rec.csv"
    _write_recording(p, _sphere_data())
    return p


def _one_line_error(capsys, *words):
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]


def test_fit_ellipsoid_saves_calibration_with_provenance(recording, tmp_path, capsys):
    out = tmp_path / "cal.json"
    rc = main(["fit", str(recording), "--model", "ellipsoid", "--normalize", "field=50", "-o", str(out), "--device", "vn100-7"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "residual RMS" in text and "coverage" in text and "status" in text and "saved" in text
    rec = load_calibration(out)
    assert rec.source == "fit:ellipsoid" and rec.device == "vn100-7"
    assert rec.created_utc is not None and rec.created_utc.endswith("+00:00")
    assert rec.temperature_C == pytest.approx(30.0)
    assert rec.quality is not None and rec.quality.status >= 2 and rec.quality.n_samples == 300
    np.testing.assert_allclose(rec.calibration.b_uT, B_TRUE, atol=0.2)
    np.testing.assert_allclose(rec.calibration.C, np.linalg.inv(A_TRUE), atol=0.01)
    assert rec.field_uT == pytest.approx(50.0, rel=1e-3)


def test_fit_sphere_and_ellipse2d(tmp_path, capsys):
    rng = np.random.default_rng(1)
    u = rng.normal(size=(300, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    rec_path = tmp_path / "sphere.csv"
    _write_recording(rec_path, 45.0 * u + B_TRUE)
    assert main(["fit", str(rec_path), "--model", "sphere", "-o", str(tmp_path / "s.json")]) == 0
    s = load_calibration(tmp_path / "s.json")
    np.testing.assert_array_equal(s.calibration.C, np.eye(3))
    np.testing.assert_allclose(s.calibration.b_uT, B_TRUE, atol=1e-6)
    t = rng.uniform(0, 2 * np.pi, 300)
    H2 = np.column_stack([30 * np.cos(t) + 5, 20 * np.sin(t) - 3, np.full(300, 40.0)])
    p2 = tmp_path / "yaw.csv"
    _write_recording(p2, H2)
    assert main(["fit", str(p2), "--model", "ellipse2d", "-o", str(tmp_path / "e.json")]) == 0
    e = load_calibration(tmp_path / "e.json")
    assert e.source == "fit:ellipse2d"
    np.testing.assert_allclose(e.calibration.b_uT, [5.0, -3.0, 40.0], atol=1e-6)
    assert np.linalg.svd(e.calibration.C[:2, :2], compute_uv=False)[0] == pytest.approx(1.0)


def test_fit_degenerate_data_exit_3(tmp_path, capsys):
    p = tmp_path / "few.csv"
    _write_recording(p, _sphere_data(n=5), every_third_without_mag=False)
    out = tmp_path / "cal.json"
    assert main(["fit", str(p), "--model", "ellipsoid", "-o", str(out)]) == 3
    _one_line_error(capsys, "fit failed", "few.csv", "at least")
    assert not out.exists()
    # coplanar data for a 3-D fit
    t = np.linspace(0, 2 * np.pi, 100, endpoint=False)
    _write_recording(p, np.column_stack([40 * np.cos(t), 40 * np.sin(t), np.full(100, 10.0)]))
    assert main(["fit", str(p), "--model", "sphere", "-o", str(out)]) == 3
    _one_line_error(capsys, "coplanar")


def test_fit_strict_refuses_outside_limits(recording, tmp_path, capsys):
    out = tmp_path / "cal.json"
    assert main(["fit", str(recording), "--model", "ellipsoid", "--normalize", "field=250", "-o", str(out),
                 "--strict"]) == 3
    assert "REFUSED" in capsys.readouterr().out
    assert not out.exists()
    # unit normalisation can never pass --strict: said at once, as a usage error
    assert main(["fit", str(recording), "--model", "ellipsoid", "--normalize", "unit", "-o", str(out), "--strict"]) == 2
    _one_line_error(capsys, "--normalize unit", "--strict")
    assert not out.exists()


@pytest.mark.parametrize("normalize", ["unit", "field=250"])
def test_a_fit_the_daemon_cannot_use_warns_and_never_stops_the_daemon(recording, tmp_path, capsys, normalize):
    """Issue 10, item 1: a unit-normalised (or 250 uT) fit saved as a device's calibration
    file used to stop ahrsd at start-up (exit 2, file not named). Now ahrs-calib warns,
    ahrsd starts, names the file and moves it aside, and ahrs-replay refuses it with a
    one-line error."""
    from service import daemon_cli, replay_cli
    from service.testing import free_port

    state = tmp_path / "state"
    state.mkdir()
    cal = state / "imu0.calibration.json"
    assert main(["fit", str(recording), "--model", "ellipsoid", "--normalize", normalize, "-o", str(cal)]) == 0
    err = capsys.readouterr().err
    assert "warning: ahrsd and ahrs-replay will refuse this file" in err and "not an Earth field" in err
    good = cal.read_bytes()

    out_csv = tmp_path / "out.csv"
    assert replay_cli.main([str(recording), "-o", str(out_csv), "--calibration-in", str(cal)]) == 3
    err = capsys.readouterr().err
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert str(cal) in last and "not an Earth field" in last

    root = logging.getLogger()
    level, handlers = root.level, list(root.handlers)
    try:
        rc = daemon_cli.main(["--device", "sim://?rate=100&realtime=1", "--state-dir", str(state), "--zenoh-listen",
                              f"tcp/127.0.0.1:{free_port()}", "--duration", "0.5", "--log-level", "error"])
    finally:  # main() sets up the process's logging; leave it as the other tests expect
        root.setLevel(level)
        root.handlers[:] = handlers
    assert rc == 0
    aside = list(state.glob("imu0.calibration.json.corrupt-*"))
    assert len(aside) == 1 and aside[0].read_bytes() == good  # kept, byte for byte


def test_strict_refuses_a_fit_whose_quality_status_is_0(tmp_path, capsys):
    """--strict used to save a fit whose own quality table said status 0 (here: a small cap
    of directions, which the acceptance limits alone let through)."""
    from calib.fit import FitLimits, fit_acceptable, fit_sphere
    from calib.quality import quality_report

    rng = np.random.default_rng(3)
    u = rng.normal(size=(6000, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    H = 50.0 * u[u[:, 2] > 0.93] + B_TRUE
    res = fit_sphere(H)
    assert fit_acceptable(res, FitLimits())[0] and quality_report(res.calibration, H).status == 0  # the premise
    p = tmp_path / "cap.csv"
    _write_recording(p, H, every_third_without_mag=False)
    out = tmp_path / "cal.json"
    assert main(["fit", str(p), "--model", "sphere", "-o", str(out), "--strict"]) == 3
    assert "REFUSED: its quality status is 0" in capsys.readouterr().out
    assert not out.exists()


def test_malformed_csv_line_exit_2(recording, tmp_path, capsys):
    lines = recording.read_text().splitlines()
    lines[7] = "0.07,0.01,-0.02,0.03,,,,12.x,2.0,3.0,30.0"  # line 8 of the file
    recording.write_text("\n".join(lines) + "\n")
    out = tmp_path / "cal.json"
    assert main(["fit", str(recording), "--model", "ellipsoid", "-o", str(out)]) == 2
    _one_line_error(capsys, f"{recording}:8", "not a number")
    assert not out.exists()


def test_bad_inputs_exit_2(tmp_path, capsys):
    out = str(tmp_path / "cal.json")
    assert main(["fit", str(tmp_path / "missing.csv"), "--model", "sphere", "-o", out]) == 2
    _one_line_error(capsys, "missing.csv")
    nomag = tmp_path / "nomag.csv"
    nomag.write_text("t,gx,gy,gz\n0.0,1,2,3\n0.1,1,2,3\n")
    assert main(["fit", str(nomag), "--model", "sphere", "-o", out]) == 2
    _one_line_error(capsys, "nomag.csv", "mx")
    assert main(["fit", str(nomag), "--model", "ellipsoid", "--normalize", "field=-3", "-o", out]) == 2
    _one_line_error(capsys, "--normalize")
    assert main(["fit", str(nomag), "--model", "sphere", "--normalize", "unit", "-o", out]) == 2
    _one_line_error(capsys, "sphere")
    assert main(["fit", str(nomag), "--model", "cube", "-o", out]) == 2
    _one_line_error(capsys, "cube")
    assert main([]) == 2
    _one_line_error(capsys, "required")
    assert main(["--help"]) == 0


def test_show_prints_calibration(recording, tmp_path, capsys):
    cal = tmp_path / "cal.json"
    assert main(["fit", str(recording), "--model", "ellipsoid", "-o", str(cal), "--device", "unit-9"]) == 0
    capsys.readouterr()
    assert main(["show", str(cal)]) == 0
    text = capsys.readouterr().out
    rec = load_calibration(cal)
    for word in ("soft iron C", "hard iron b", "quality", "provenance", "fit:ellipsoid", "unit-9", rec.created_utc):
        assert word in text
    assert f"{rec.calibration.b_uT[0]:.4f}" in text
    # fit writes a schema-3 file with an empty bank
    assert rec.bank == ()
    d = json.loads(cal.read_text())
    assert d["schema_version"] == 3 and d["bank"] == []
    assert "bank:         (empty)" in text


def _banked_file(path) -> CalibrationRecord:
    C = np.array([[1.02, 0.01, 0.0], [0.01, 0.97, -0.04], [0.0, -0.04, 1.0]])
    rec = CalibrationRecord(
        HardSoftIron(np.eye(3), np.array([1.0, 2.0, 3.0])), field_uT=50.0, source="online",
        bank=(
            StoredCalibration(HardSoftIron(C, np.array([30.5, -8.25, 11.0])), field_uT=49.8, residual_pct=0.73,
                              accepted_s=1234.56, source="fit"),
            StoredCalibration(HardSoftIron.identity(), field_uT=None, residual_pct=None, accepted_s=None,
                              source="file"),
        ),
    )
    save_calibration(path, rec)
    return rec


def test_show_prints_the_bank(tmp_path, capsys):
    cal = tmp_path / "banked.json"
    _banked_file(cal)
    assert main(["show", str(cal)]) == 0
    lines = capsys.readouterr().out.splitlines()
    i = next(k for k, line in enumerate(lines) if line.startswith("bank:"))
    assert "2 stored calibrations, most recent first" in lines[i]
    first, second = lines[i + 1], lines[i + 2]
    for word in ("[0]", "30.500, -8.250, 11.000", "diag(1.020, 0.970, 1.000) off 0.040", "field 49.80 uT",
                 "residual 0.73 %", "source fit", "accepted at 1234.6 s"):
        assert word in first, (word, first)
    for word in ("[1]", "0.000, 0.000, 0.000", "diag(1.000, 1.000, 1.000) off 0.000", "field -", "residual -",
                 "source file"):
        assert word in second, (word, second)
    assert "accepted" not in second
    assert len(lines) == i + 3


def test_apply_reads_schema_1_and_banked_files(recording, tmp_path, capsys):
    banked, old = tmp_path / "banked.json", tmp_path / "old.json"
    rec = _banked_file(banked)
    old.write_text(json.dumps({"schema_version": 1, "C": np.eye(3).tolist(), "b": [1.0, 2.0, 3.0]}, indent=2))
    for cal in (banked, old):
        out = tmp_path / f"out-{cal.stem}.csv"
        assert main(["apply", str(cal), str(recording), "-o", str(out)]) == 0
        assert "calibrated 300 magnetometer rows" in capsys.readouterr().out
        with open(out, newline="") as f:
            rows = list(csv.DictReader(f))
        with open(recording, newline="") as f:
            raw = next(r for r in csv.DictReader(f) if r["mx"])
        got = next(r for r in rows if r["mx"])
        np.testing.assert_allclose([float(got[c]) for c in ("mx", "my", "mz")],
                                   rec.calibration.apply(np.array([float(raw[c]) for c in ("mx", "my", "mz")])),
                                   rtol=1e-12)
        assert main(["show", str(cal)]) == 0
        capsys.readouterr()


@pytest.mark.parametrize(
    "content",
    [b"{not json", b'{"schema_version": 4, "C": [[1,0,0],[0,1,0],[0,0,1]], "b": [0,0,0]}', b'{"schema_version": 1, "C": [[1,0,0]], "b": [0,0,0]}'],
    ids=["syntax", "version", "shape"],
)
def test_corrupt_cal_json_exit_2(tmp_path, recording, capsys, content):
    cal = tmp_path / "bad_cal.json"
    cal.write_bytes(content)
    assert main(["show", str(cal)]) == 2
    _one_line_error(capsys, "bad_cal.json")
    out = tmp_path / "out.csv"
    assert main(["apply", str(cal), str(recording), "-o", str(out)]) == 2
    _one_line_error(capsys, "bad_cal.json")
    assert not out.exists()


def test_apply_calibrates_mag_only(recording, tmp_path, capsys):
    cal = tmp_path / "cal.json"
    assert main(["fit", str(recording), "--model", "ellipsoid", "--normalize", "field=50", "-o", str(cal)]) == 0
    out = tmp_path / "out.csv"
    assert main(["apply", str(cal), str(recording), "-o", str(out)]) == 0
    assert "calibrated 300 magnetometer rows" in capsys.readouterr().out
    rec = load_calibration(cal)
    with open(recording, newline="") as f:
        rin = list(csv.reader(f))
    with open(out, newline="") as f:
        rout = list(csv.reader(f))
    assert rin[0] == rout[0] and len(rin) == len(rout)
    mcols = [rin[0].index(c) for c in ("mx", "my", "mz")]
    others = [i for i in range(len(rin[0])) if i not in mcols]
    norms = []
    for a, b in zip(rin[1:], rout[1:]):
        assert [a[i] for i in others] == [b[i] for i in others]
        if a[mcols[0]] == "":
            assert [b[i] for i in mcols] == ["", "", ""]  # empty stays empty
        else:
            raw = np.array([float(a[i]) for i in mcols])
            got = np.array([float(b[i]) for i in mcols])
            np.testing.assert_allclose(got, rec.calibration.apply(raw), rtol=1e-12)
            norms.append(np.linalg.norm(got))
    assert np.mean(norms) == pytest.approx(50.0, rel=0.01)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cal.json", "out.csv", "rec.csv"]


def test_apply_malformed_recording_exit_2_and_no_output(recording, tmp_path, capsys):
    cal = tmp_path / "cal.json"
    assert main(["fit", str(recording), "--model", "ellipsoid", "-o", str(cal)]) == 0
    capsys.readouterr()
    with open(recording, "a") as f:
        f.write("9.0,1,2,3,4,5,6,7,8,9,10,11,12,13\n")  # too many cells
    out = tmp_path / "out.csv"
    assert main(["apply", str(cal), str(recording), "-o", str(out)]) == 2
    _one_line_error(capsys, "rec.csv:", "cells")
    assert not out.exists()
    json.loads(cal.read_text())  # the calibration file is untouched


def test_fit_and_apply_never_overwrite_their_input(recording, tmp_path, capsys):
    before = recording.read_bytes()
    assert main(["fit", str(recording), "--model", "ellipsoid", "-o", str(recording)]) == 2
    _one_line_error(capsys, "is the input file")
    cal = tmp_path / "cal.json"
    assert main(["fit", str(recording), "--model", "ellipsoid", "-o", str(cal)]) == 0
    capsys.readouterr()
    assert main(["apply", str(cal), str(recording), "-o", str(recording)]) == 2
    _one_line_error(capsys, "is the input file")
    assert recording.read_bytes() == before

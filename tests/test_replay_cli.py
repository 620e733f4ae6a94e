"""ahrs-replay end to end on a recording written by the recording writer."""

from __future__ import annotations

import csv
import math

import numpy as np

from ahrs.sim import SimSettings, simulate
from calib.persistence import load_calibration
from drivers.recording import RecordingWriter
from drivers.sample import Sample
from service.replay_cli import OUTPUT_COLUMNS, main


def _write_recording(path, ch, nan_rows=()):
    with open(path, "w", newline="") as f:
        w = RecordingWriter(f)
        for i in range(len(ch.t_s)):
            m = ch.mag_uT[i]
            g = ch.gyro_rad_s[i]
            if i in nan_rows:
                g = np.array([np.nan, 0.0, 0.0])
            w.write(Sample(t_s=float(ch.t_s[i]), gyro_rad_s=g, accel_m_s2=ch.accel_m_s2[i],
                           mag_uT=None if math.isnan(m[0]) else m, temp_C=float(ch.temp_C[i])))


def test_replay_writes_one_row_per_input_row_and_the_calibration(tmp_path, capsys):
    ch = simulate(SimSettings(scenario="tumble", seed=11, rate_hz=50.0, mag_rate_hz=25.0), 60.0)
    rec = tmp_path / "rec.csv"
    _write_recording(rec, ch, nan_rows={5, 6, 700})
    out = tmp_path / "out.csv"
    cal = tmp_path / "cal.json"
    assert main([str(rec), "-o", str(out), "--calibration-out", str(cal)]) == 0
    rows = list(csv.reader(open(out)))
    assert tuple(rows[0]) == OUTPUT_COLUMNS
    assert len(rows) - 1 == len(ch.t_s)
    last = rows[-1]
    assert 0.0 <= float(last[8]) < 360.0 and int(last[9]) >= 2
    saved = load_calibration(cal)
    assert np.linalg.norm(saved.calibration.b_uT - ch.hard_iron_true_uT[-1]) < 1.0
    err = capsys.readouterr().err
    assert "non-finite cells treated as not sampled: 3" in err
    # start from the saved calibration with learning off: heading right from the start
    out2 = tmp_path / "out2.csv"
    assert main([str(rec), "-o", str(out2), "--calibration-in", str(cal), "--no-online-calibration",
                 "--location", "52.5,13.4,40", "--date", "2026-06-01"]) == 0
    rows2 = list(csv.reader(open(out2)))
    assert len(rows2) == len(rows)


def test_replay_reports_the_bad_line_and_keeps_no_partial_output(tmp_path, capsys):
    rec = tmp_path / "bad.csv"
    rec.write_text("t,gx,gy,gz,ax,ay,az,mx,my,mz\n0,0,0,0,0,0,-9.8,20,0,40\n0.01,0,0,zero,0,0,-9.8,20,0,40\n")
    out = tmp_path / "out.csv"
    assert main([str(rec), "-o", str(out)]) == 2
    assert "bad.csv:3" in capsys.readouterr().err
    assert not out.exists()
    assert main([str(rec), "-o", str(out), "--location", "1,2"]) == 2
    assert main([str(tmp_path / "missing.csv"), "-o", str(out)]) == 2
    bad_cal = tmp_path / "cal.json"
    bad_cal.write_text("{not json")
    assert main([str(rec), "-o", str(out), "--calibration-in", str(bad_cal)]) == 3
    assert "cal.json" in capsys.readouterr().err

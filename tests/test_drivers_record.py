"""ahrs-record: round trips through drivers.recording, clean stop on SIGTERM, errors."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from drivers.sim import SimSettings, Simulator
from drivers.fake_vn100 import FakeVn100
from drivers.recording import read_recording
from service.record_cli import main, record

ROOT = Path(__file__).resolve().parents[1]


def test_record_sim_round_trip_is_exact(tmp_path):
    out = tmp_path / "sim.csv"
    summary = record("sim://?realtime=0&rate=100&seed=9&scenario=tumble&temp=30", str(out), duration_s=2.0)
    assert summary.rows == 200 and summary.ended_by == "duration"
    got = list(read_recording(out))
    c = Simulator(SimSettings(rate_hz=100, seed=9, scenario="tumble", temp_start_C=30.0)).generate(200)
    assert len(got) == 200
    np.testing.assert_array_equal([s.t_s for s in got], c.t_s)
    np.testing.assert_array_equal(np.array([s.gyro_rad_s for s in got]), c.gyro_rad_s)
    np.testing.assert_array_equal(np.array([s.accel_m_s2 for s in got]), c.accel_m_s2)
    np.testing.assert_array_equal(np.array([s.mag_uT for s in got]), c.mag_uT)
    np.testing.assert_array_equal([s.temp_C for s in got], c.temp_C)


def test_record_then_replay_through_file_device(tmp_path, capsys):
    out = tmp_path / "rec.csv"
    assert main(["sim://?realtime=0&rate=50&mag_rate=10&duration=3", "-o", str(out)]) == 0
    err = capsys.readouterr().err
    assert "150 rows" in err and "ended by end of data" in err and "drops by reason: none" in err
    again = tmp_path / "again.csv"
    assert main([f"file://{out}", "-o", str(again)]) == 0
    assert again.read_text() == out.read_text()  # replay of a recording records the same file
    rows = list(read_recording(out))
    assert sum(r.mag_uT is not None for r in rows) == 30  # magnetometer at 10 Hz: empty cells elsewhere


def test_record_from_the_fake_vn100(tmp_path):
    out = tmp_path / "vn.csv"
    with FakeVn100(rate_hz=100, seed=2) as fake:
        summary = record(f"vn100://{fake.port_path}", str(out), duration_s=0.5)
    rows = list(read_recording(out))
    assert summary.rows == len(rows) and 30 <= len(rows) <= 60
    assert all(r.mag_uT is not None and r.temp_C is not None for r in rows)
    assert rows[-1].t_s - rows[0].t_s < 0.5


def test_errors_and_exit_codes(tmp_path, capsys):
    assert main(["nope://x", "-o", str(tmp_path / "a.csv")]) == 2
    assert "unknown device scheme" in capsys.readouterr().err
    assert main([f"vn100://{tmp_path}/no-tty", "-o", str(tmp_path / "a.csv")]) == 1
    assert "cannot open" in capsys.readouterr().err
    existing = tmp_path / "exists.csv"
    existing.write_text("keep me\n")
    assert main(["sim://?realtime=0&duration=0.1", "-o", str(existing)]) == 1
    assert existing.read_text() == "keep me\n"
    assert main(["sim://?realtime=0&duration=0.1", "-o", str(existing), "--force"]) == 0
    with pytest.raises(SystemExit):
        main(["sim://", "-o", str(tmp_path / "b.csv"), "--duration", "-1"])


def test_sigterm_ends_cleanly_with_a_complete_file(tmp_path):
    out = tmp_path / "live.csv"
    proc = subprocess.Popen([sys.executable, "-m", "service.record_cli", "sim://?rate=200&realtime=1", "-o", str(out)],
                            cwd=ROOT, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and (not out.exists() or out.stat().st_size < 20_000):
            time.sleep(0.05)
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    text = out.read_text()
    assert text.endswith("\n")
    lines = text.splitlines()
    assert lines[0] == "t,gx,gy,gz,ax,ay,az,mx,my,mz,temp"
    assert all(len(line.split(",")) == 11 for line in lines)
    rows = list(read_recording(out))
    assert len(rows) == len(lines) - 1 > 50
    assert f"{len(rows)} rows" in err and "stop (signal)" in err


def test_the_fast_row_reader_gives_the_cell_by_cell_samples_and_counts():
    """RecordingReader reads the usual row (every cell a finite number or empty) in one
    go; the reference is the cell-by-cell reader (``fast_path=False``): the same samples
    bit for bit and the same counts, for rows with empty, blank, NaN, infinite, absurd,
    partial, short and padded cells, with and without the screen, with and without a
    temperature column."""
    import io
    import random

    from drivers.base import DEFAULT_LIMITS
    from drivers.recording import RecordingReader

    rng = random.Random(13)
    cells = ["", " ", "nan", "inf", "-inf", "1e400", " 2.5 ", "1_000", "3000", "-0.0"]
    for header in ("t,gx,gy,gz,ax,ay,az,mx,my,mz,temp", "t,gx,gy,gz,ax,ay,az,mx,my,mz", "mx,my,mz,t,temp,extra,gx,gy,gz"):
        n = header.count(",") + 1
        it = header.split(",").index("t")
        lines = [header]
        for _ in range(600):
            row = [repr(rng.uniform(-20, 20)) for _ in range(n)]
            for _ in range(rng.choice([0, 0, 0, 1, 2])):
                k = rng.randrange(n)
                if k != it:  # (a bad time ends the file: tested once, at the end)
                    row[k] = rng.choice(cells)
            if rng.random() < 0.05:
                row = row[:rng.randrange(it + 1, n)]
            if rng.random() < 0.02:
                row = [""] * n  # a blank row is skipped
            lines.append(",".join(row))
        lines.append(",".join(["1.0"] * (n - 1) + ["abc"]))  # not a number: the same error, same line
        text = "\n".join(lines) + "\n"
        for limits in (None, DEFAULT_LIMITS):
            got, ref = [], []
            for fast, out in ((True, got), (False, ref)):
                r = RecordingReader(io.BytesIO(text.encode()), name="x.csv", limits=limits, fast_path=fast)
                try:
                    out.extend(r)
                except Exception as e:  # noqa: BLE001 - the same error, at the same line, both ways
                    out.append(f"{type(e).__name__}: {e}")
                out.append(r.stats)
            assert len(got) == len(ref) > 500 and got[-2].startswith("RecordingError: x.csv:")
            for a, b in zip(got, ref):
                if not hasattr(a, "t_s"):
                    assert a == b
                    continue
                assert (a.t_s, a.temp_C, a.device_time, a.source) == (b.t_s, b.temp_C, b.device_time, b.source)
                for name in ("gyro_rad_s", "accel_m_s2", "mag_uT"):
                    va, vb = getattr(a, name), getattr(b, name)
                    assert (va is None) == (vb is None)
                    if va is not None:
                        np.testing.assert_array_equal(va, vb)

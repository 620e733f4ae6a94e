"""Calibration files that survive: backup of the previous good file, corrupt files moved aside,
atomic writes even when the process is killed mid-save."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np

from calib.bank import StoredCalibration
from calib.model import HardSoftIron
from calib.persistence import CalibrationRecord, load_calibration
from service.calstore import BackgroundSaver, CalibrationStore

REPO = Path(__file__).resolve().parents[1]


def _rec(b0: float) -> CalibrationRecord:
    return CalibrationRecord(HardSoftIron(np.eye(3) * 1.01, np.array([b0, 2.0, 3.0])), field_uT=50.0, source="online")


def test_save_keeps_the_previous_good_file_as_bak(tmp_path):
    store = CalibrationStore(tmp_path / "sub" / "imu0.calibration.json")
    assert store.load() is None
    store.save(_rec(1.0))
    store.save(_rec(2.0))
    assert load_calibration(store.path).calibration.b_uT[0] == 2.0
    assert load_calibration(store.bak).calibration.b_uT[0] == 1.0
    assert store.saves == 2 and store.last_saved_unix_s is not None
    assert [p.name for p in store.path.parent.iterdir() if p.name.endswith(".tmp")] == []


def _bank(b0: float) -> tuple[StoredCalibration, ...]:
    return (
        StoredCalibration(HardSoftIron(np.eye(3) * 0.98, np.array([b0, -4.0, 9.5])), field_uT=49.5, residual_pct=0.6,
                          accepted_s=812.25, source="fit"),
        StoredCalibration(HardSoftIron.identity(), field_uT=None, residual_pct=None, accepted_s=None, source="loaded"),
    )


def _bank_summary(rec: CalibrationRecord) -> list:
    return [(e.calibration.C.tolist(), e.calibration.b_uT.tolist(), e.field_uT, e.residual_pct, e.accepted_s, e.source)
            for e in rec.bank]


def test_save_and_load_carry_the_bank_through(tmp_path):
    store = CalibrationStore(tmp_path / "imu0.calibration.json")
    first = CalibrationRecord(HardSoftIron(np.eye(3), np.array([1.0, 2.0, 3.0])), source="online", bank=_bank(20.0))
    second = CalibrationRecord(HardSoftIron(np.eye(3), np.array([4.0, 5.0, 6.0])), source="online", bank=_bank(30.0))
    store.save(first)
    store.save(second)
    got = CalibrationStore(store.path).load()
    assert _bank_summary(got) == _bank_summary(second)
    assert _bank_summary(load_calibration(store.bak)) == _bank_summary(first)
    assert json.loads(store.path.read_text())["schema_version"] == 3


def test_a_schema_1_file_loads_and_survives_the_first_save_as_bak(tmp_path):
    store = CalibrationStore(tmp_path / "imu0.calibration.json")
    old = '{\n  "schema_version": 1,\n  "C": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],\n  "b": [7.0, 8.0, 9.0]\n}\n'
    store.path.write_text(old)
    rec = store.load()
    assert rec is not None and rec.bank == () and rec.calibration.b_uT.tolist() == [7.0, 8.0, 9.0]
    store.save(CalibrationRecord(rec.calibration, source="online", bank=_bank(1.0)))
    assert store.bak.read_text() == old
    assert len(load_calibration(store.path).bank) == 2


def test_a_broken_bank_entry_is_moved_aside_and_the_backup_used(tmp_path):
    store = CalibrationStore(tmp_path / "imu0.calibration.json")
    store.save(CalibrationRecord(HardSoftIron.identity(), source="online", bank=_bank(11.0)))
    store.save(CalibrationRecord(HardSoftIron.identity(), source="online", bank=_bank(12.0)))
    d = json.loads(store.path.read_text())
    d["bank"][1]["C"] = [[0, 0, 0], [0, 0, 0], [0, 0, 0]]
    store.path.write_text(json.dumps(d))
    rec = CalibrationStore(store.path).load()
    assert rec is not None and rec.bank[0].calibration.b_uT[0] == 11.0  # the .bak, bank intact
    aside = [p for p in tmp_path.iterdir() if ".corrupt-" in p.name]
    assert len(aside) == 1 and json.loads(aside[0].read_text()) == d  # the evidence kept as it was


def test_corrupt_file_is_moved_aside_and_the_backup_used(tmp_path, caplog):
    store = CalibrationStore(tmp_path / "imu0.calibration.json")
    store.save(_rec(1.0))
    store.save(_rec(2.0))
    store.path.write_text('{"schema_version": 1, "C": [[1, 0, 0], [0, 1')  # torn by hand
    rec = CalibrationStore(store.path).load()
    assert rec is not None and rec.calibration.b_uT[0] == 1.0  # the .bak
    aside = [p for p in tmp_path.iterdir() if ".corrupt-" in p.name]
    assert len(aside) == 1 and aside[0].read_text().startswith('{"schema_version": 1')
    assert not store.path.exists()
    assert any("moved aside" in r.message for r in caplog.records)


def test_an_unreadable_file_is_not_corrupt_left_in_place_and_never_overwritten(tmp_path, caplog):
    """Issue 10, item 4: an OSError on read (here a directory where the file should be,
    which even root cannot read as a file) is not corruption: nothing is renamed
    .corrupt-*, the backup is used, and saves are refused while the file stays
    unreadable, so whatever is behind the error survives."""
    import os

    import pytest

    from calib.persistence import CalibrationFileError

    store = CalibrationStore(tmp_path / "imu0.calibration.json")
    store.save(_rec(1.0))
    store.save(_rec(2.0))  # .bak holds 1.0
    os.replace(store.path, tmp_path / "kept.json")
    store.path.mkdir()  # unreadable as a file
    (store.path / "evidence").write_text("x")
    store = CalibrationStore(store.path)
    rec = store.load()
    assert rec is not None and rec.calibration.b_uT[0] == 1.0  # the backup
    assert store.unreadable is not None and "cannot read" in store.unreadable
    assert not list(tmp_path.glob("*.corrupt-*"))
    with pytest.raises(CalibrationFileError, match="not saved"):
        store.save(_rec(3.0))
    assert (store.path / "evidence").read_text() == "x" and store.save_errors == 1
    # once the user has fixed it (moved the obstacle away), saving works again
    (store.path / "evidence").unlink()
    store.path.rmdir()
    store.save(_rec(3.0))
    assert load_calibration(store.path).calibration.b_uT[0] == 3.0 and store.unreadable is None


def test_a_permission_error_is_not_corruption(tmp_path):
    import os

    import pytest

    if os.geteuid() == 0:
        pytest.skip("root reads files whatever their mode; the directory case above covers OSError as root")
    store = CalibrationStore(tmp_path / "imu0.calibration.json")
    store.save(_rec(1.0))
    good = store.path.read_bytes()
    store.path.chmod(0)
    try:
        store = CalibrationStore(store.path)
        store.load()
        assert store.unreadable is not None and not list(tmp_path.glob("*.corrupt-*"))
    finally:
        store.path.chmod(0o644)
    assert store.path.read_bytes() == good


def test_both_corrupt_means_defaults(tmp_path):
    p = tmp_path / "c.json"
    p.write_text("not json")
    (tmp_path / "c.json.bak").write_text('{"schema_version": 1, "C": [[0,0,0],[0,0,0],[0,0,0]], "b": [0,0,0]}')
    assert CalibrationStore(p).load() is None
    assert len([x for x in tmp_path.iterdir() if ".corrupt-" in x.name]) == 2


def test_background_saver_reports_completion_and_errors(tmp_path):
    saver = BackgroundSaver()
    saver.start()
    results = []
    good = CalibrationStore(tmp_path / "ok.json")
    (tmp_path / "file").write_text("x")
    bad = CalibrationStore(tmp_path / "file" / "cannot.json")  # parent is a file
    saver.submit(good, _rec(5.0), results.append)
    saver.submit(bad, _rec(5.0), results.append)
    saver.stop(timeout_s=5.0)
    assert results[0] is None and isinstance(results[1], Exception)
    assert load_calibration(good.path).calibration.b_uT[0] == 5.0


def test_kill_9_during_saves_never_leaves_a_torn_file(tmp_path):
    """A child saves in a tight loop; it is SIGKILLed at random moments; what is on disk loads."""
    path = tmp_path / "imu0.calibration.json"
    code = textwrap.dedent(
        f"""
        import sys, numpy as np
        sys.path.insert(0, {str(REPO)!r})
        from calib.model import HardSoftIron
        from calib.persistence import CalibrationRecord
        from service.calstore import CalibrationStore
        store = CalibrationStore({str(path)!r})
        i = 0
        print("ready", flush=True)
        while True:
            i += 1
            store.save(CalibrationRecord(HardSoftIron(np.eye(3), np.array([float(i), 0.0, 0.0])), source="online"))
        """
    )
    rng = np.random.default_rng(3)
    for _ in range(5):
        proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE)
        assert proc.stdout.readline().strip() == b"ready"
        time.sleep(float(rng.uniform(0.05, 0.25)))
        proc.send_signal(signal.SIGKILL)
        proc.wait(5)
        rec = CalibrationStore(path).load()
        assert rec is not None
        assert not [p for p in tmp_path.iterdir() if ".corrupt-" in p.name]


def test_temp_files_of_killed_saves_are_cleaned_up_at_load(tmp_path):
    """Issue 10, item 7: temp files a kill -9 left (`.imu0.calibration.json.*.tmp`,
    `.bak.tmp`) were never removed. Other files in the directory are left alone."""
    store = CalibrationStore(tmp_path / "imu0.calibration.json")
    store.save(_rec(1.0))
    stale = [tmp_path / ".imu0.calibration.json.abc123.tmp", tmp_path / "imu0.calibration.json.bak.tmp",
             tmp_path / ".imu0.calibration.json.bak.x9.tmp"]
    for p in stale:
        p.write_text("{half")
    other = [tmp_path / ".imu1.calibration.json.abc.tmp", tmp_path / "notes.tmp"]
    for p in other:
        p.write_text("keep")
    rec = CalibrationStore(store.path).load()
    assert rec is not None and rec.calibration.b_uT[0] == 1.0
    assert not any(p.exists() for p in stale)
    assert all(p.read_text() == "keep" for p in other)

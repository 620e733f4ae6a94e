"""Golden replay: the filter's output on fixed recordings equals the stored output.

The fixtures under ``tests/data/golden/`` are recordings in the replay CSV format (from
the simulator, with a few edits: a gap, time going backwards, a held magnetometer, a
gyro kick, a turned specific force) and the filter's per-sample output on them as it was
when they were made. A refactor must reproduce that output to float rounding
(1e-9 relative and absolute); flags, status and ``stats`` exactly. When the behaviour
changes on purpose, regenerate the fixtures with ``tests/data/golden/make_golden.py`` and
say so in the commit; never regenerate them to make a refactor pass. Each case runs on the
kernel in use (the compiled one when built) and on the numpy reference.
"""

from __future__ import annotations

import csv
import gzip
import json
import pathlib

import numpy as np
import pytest

from ahrs.filter import AhrsFilter
from ahrs.types import FilterSettings
from calib.model import HardSoftIron
from drivers.recording import RecordingReader

GOLDEN = pathlib.Path(__file__).resolve().parent / "data" / "golden"
CASES = json.loads((GOLDEN / "cases.json").read_text())
RTOL = ATOL = 1e-9
_EXACT = ("i", "status", "mag_used", "accel_used", "mag_disturbed", "accel_disturbed", "at_rest")


def _filter(case: dict) -> AhrsFilter:
    cal = case["calibration"]
    calibration = None if cal is None else HardSoftIron(np.array(cal["C"]), np.array(cal["b_uT"]))
    return AhrsFilter(FilterSettings(**case["settings"]), calibration=calibration)


def _vec(v, n: int) -> list:
    return [None] * n if v is None else [float(x) for x in v]


def _values(i: int, out) -> dict[str, float | None]:
    """The stored columns of one output (the names of make_golden.OUTPUT_COLUMNS)."""
    cal = out.calibration
    vals = [i, out.t_s, *out.quat, out.yaw_deg, out.pitch_deg, out.roll_deg, *out.attitude_sigma_deg,
            *out.gyro_bias_rad_s, *cal.b_uT, *np.reshape(cal.C, 9), int(cal.status),
            int(out.mag_used), int(out.accel_used), int(out.mag_disturbed), int(out.accel_disturbed),
            int(out.at_rest), out.mag_nis, out.accel_nis,
            *_vec(out.mag_innovation_uT, 3), *_vec(out.accel_innovation_m_s2, 3)]
    names = (["i", "t", "qw", "qx", "qy", "qz", "yaw", "pitch", "roll", "sig_n", "sig_e", "sig_d",
              "bg_x", "bg_y", "bg_z", "b_x", "b_y", "b_z"] + [f"C{r}{c}" for r in range(3) for c in range(3)]
             + ["status", "mag_used", "accel_used", "mag_disturbed", "accel_disturbed", "at_rest", "mag_nis",
                "accel_nis", "mag_y_x", "mag_y_y", "mag_y_z", "acc_y_x", "acc_y_y", "acc_y_z"])
    return dict(zip(names, vals, strict=True))


def _expected(case: dict) -> tuple[list[str], dict[int, dict[str, str]]]:
    with gzip.open(GOLDEN / case["output"], "rt", encoding="utf-8", newline="") as f:
        reader = csv.DictReader(f)
        rows = {int(r["i"]): r for r in reader}
        return list(reader.fieldnames), rows


@pytest.fixture(params=["in use", "reference"])
def kernel_choice(request, monkeypatch):
    """The kernel the filter runs on (:mod:`ahrs.kernel`): the one in use (compiled when
    built), and the numpy reference, so that both reproduce the fixtures."""
    from ahrs import kernel

    if request.param == "reference":
        for name in kernel.FUNCTIONS:
            monkeypatch.setattr(kernel, name, getattr(kernel, name + "_py"))
    return request.param


@pytest.mark.parametrize("name", sorted(CASES))
def test_replay_reproduces_the_stored_output(name, kernel_choice):
    case = CASES[name]
    columns, expected = _expected(case)
    with gzip.open(GOLDEN / case["recording"], "rt", encoding="utf-8", newline="") as f:
        samples = list(RecordingReader(f, name=case["recording"]))
    assert len(samples) == case["rows"]
    f = _filter(case)
    none_rows, mismatches, compared = [], [], 0
    for i, s in enumerate(samples):
        out = f.step(s.t_s, s.gyro_rad_s, s.accel_m_s2, s.mag_uT)
        if out is None:
            none_rows.append(i)
            continue
        row = expected.get(i)
        if row is None:
            continue
        compared += 1
        got = _values(i, out)
        assert list(got) == columns
        for k in columns:
            want, have = row[k], got[k]
            if want == "" or have is None:
                if not (want == "" and have is None):
                    mismatches.append(f"row {i} {k}: stored {want!r}, got {have!r}")
            elif k in _EXACT:
                if int(want) != int(have):
                    mismatches.append(f"row {i} {k}: stored {want}, got {have}")
            elif not np.isclose(float(have), float(want), rtol=RTOL, atol=ATOL):
                mismatches.append(f"row {i} {k}: stored {want}, got {float(have)!r}")
        if len(mismatches) > 20:
            break
    assert not mismatches, f"{name}: output differs from the golden fixture:\n" + "\n".join(mismatches[:20])
    assert compared == len(expected)
    assert none_rows == case["none_rows"]
    # counters added after the fixtures were made must read 0 on them
    assert {k: v for k, v in f.stats.items() if k in case["stats"] or v} == case["stats"]

"""Regenerate the golden-replay fixtures of ``tests/test_golden_replay.py``.

Run this ONLY when the filter's behaviour changes on purpose (a new model, new tuning):
the fixtures pin the filter's per-sample output on fixed recordings, so that refactors
can be checked to change nothing but float rounding. Regenerating them after an
accidental change hides that change. Say in the commit message why they were remade.

    .venv/bin/python tests/data/golden/make_golden.py

What it writes, per case (see ``CASES``):

* ``<case>.rec.csv.gz``: the input recording, in the replay CSV format of
  :mod:`drivers.recording` (gzip-compressed; sensor values rounded to 7 significant
  digits to keep it small). The recording, not the simulator, is the fixture: the
  simulator may change later and these files stay valid.
* ``<case>.out.csv.gz``: the filter's output on that recording (read back through
  :class:`drivers.recording.RecordingReader`, every row stepped), 12 significant
  digits, on every ``decimate``-th row and on every row where a flag changes.
* ``cases.json``: for each case the filter settings that differ from the defaults, the
  initial calibration (or null), the row count, the rows with no output (not yet
  initialised) and the filter's final ``stats``.

The gzip streams are written with mtime 0, so the same behaviour gives the same bytes.
"""

from __future__ import annotations

import gzip
import io
import json
import math
import pathlib
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT))

from ahrs.filter import AhrsFilter  # noqa: E402
from drivers.sim import SimSettings, simulate  # noqa: E402
from ahrs.types import FilterSettings  # noqa: E402
from calib.model import HardSoftIron  # noqa: E402
from drivers.recording import RecordingReader, RecordingWriter  # noqa: E402
from drivers.sample import Sample  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent

#: Output columns (the test reads the same names). Flags are 0/1, empty = None.
OUTPUT_COLUMNS = (
    ["i", "t", "qw", "qx", "qy", "qz", "yaw", "pitch", "roll", "sig_n", "sig_e", "sig_d",
     "bg_x", "bg_y", "bg_z", "b_x", "b_y", "b_z"]
    + [f"C{r}{c}" for r in range(3) for c in range(3)]
    + ["status", "mag_used", "accel_used", "mag_disturbed", "accel_disturbed", "at_rest", "mag_nis", "accel_nis",
       "mag_y_x", "mag_y_y", "mag_y_z", "acc_y_x", "acc_y_y", "acc_y_z"]
)
FLAG_COLUMNS = ("mag_used", "accel_used", "mag_disturbed", "accel_disturbed", "at_rest")
_EDGE_FLAGS = ("mag_disturbed", "accel_disturbed", "at_rest")  # rows where these change are always kept

_IDENTITY = HardSoftIron(np.eye(3), np.zeros(3))

# name: simulator settings, time window [t0, t1) (s), filter settings overrides, initial
# calibration ("truth": the simulator's at t0, "identity", None), output decimation, and
# edits of the recording (drop a time span: a gap; hold the magnetometer between its
# samples: repeated readings; add a gyro rate over a span: a heading jump the
# magnetometer must re-acquire; a row whose time goes back by 0.5 s; turn the specific
# force about body x over a span: an accelerometer the innovation gate rejects).
CASES = {
    # uncalibrated start, learning on: collecting, batch-fit seeding, online learning; time
    # going backwards once
    "mixed_s2": dict(sim=SimSettings(scenario="mixed", seed=2, rate_hz=100.0), t0=0.0, t1=40.0,
                     settings={}, calibration=None, decimate=5, backwards_at=35.0),
    # given calibration, a magnet passing at 20 s (strength/dip and innovation gates), a gap
    "magnet_s6": dict(sim=SimSettings(scenario="magnet", seed=6, rate_hz=100.0), t0=0.0, t1=40.0,
                      settings={}, calibration="truth", decimate=5, drop=(30.0, 30.6),
                      gyro_kick=(8.0, 8.5, (0.0, 0.0, 0.3))),
    # given calibration, a sensor-fixed magnet appearing at 60 s (long disturbance,
    # shortened timeout so that it is reached before the re-seeding fit)
    "attached_s7": dict(sim=SimSettings(scenario="attached_magnet", seed=7, rate_hz=100.0), t0=55.0, t1=85.0,
                        settings={"mag_disturbance_timeout_s": 3.0, "accel_lp_order": 2}, calibration="truth",
                        decimate=5),
    # a given identity calibration (right for this sensor), online calibration off; 200 Hz
    # with 100 Hz updates and a 50 Hz magnetometer held between its samples; drive, rest,
    # (with a gyro kick of 17 deg about z at 100 s), then tumbling with a magnet passing at
    # 120 s; the raw specific force (no accel low-pass), turned by 20 deg for 1 s at 106 s
    # (accel innovation gate)
    "identity_frozen": dict(
        sim=SimSettings(scenario="mixed", seed=3, rate_hz=200.0, mag_rate_hz=50.0, hard_iron_uT=(0.0, 0.0, 0.0),
                        soft_iron_C=((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))),
        t0=84.0, t1=126.0, settings={"online_calibration": False, "accel_lp_tau_s": 0.0}, calibration="identity",
        decimate=10, hold_mag=True, gyro_kick=(100.0, 100.5, (0.0, 0.0, 0.6)), accel_tilt=(106.0, 107.0, 20.0)),
}


def _g7(v: float) -> float:
    return float(f"{v:.7g}")


def _g12(v) -> str:
    return "" if v is None else f"{float(v):.12g}"


def _gz_text_writer(path: pathlib.Path):
    raw = open(path, "wb")
    gz = gzip.GzipFile(filename="", mode="wb", fileobj=raw, mtime=0, compresslevel=9)
    return raw, gz, io.TextIOWrapper(gz, encoding="utf-8", newline="")


def _close(raw, gz, text) -> None:
    text.flush()
    text.detach()
    gz.close()
    raw.close()


def make_filter(case: dict) -> AhrsFilter:
    """The filter of a case as stored in cases.json (shared with the test)."""
    cal = case["calibration"]
    calibration = None if cal is None else HardSoftIron(np.array(cal["C"]), np.array(cal["b_uT"]))
    return AhrsFilter(FilterSettings(**case["settings"]), calibration=calibration)


def read_samples(path: pathlib.Path) -> list[Sample]:
    with gzip.open(path, "rt", encoding="utf-8", newline="") as f:
        return list(RecordingReader(f, name=str(path)))


def output_row(i: int, out) -> list[str]:
    cal = out.calibration
    row = [str(i), _g12(out.t_s)]
    row += [_g12(v) for v in out.quat]
    row += [_g12(out.yaw_deg), _g12(out.pitch_deg), _g12(out.roll_deg)]
    row += [_g12(v) for v in out.attitude_sigma_deg]
    row += [_g12(v) for v in out.gyro_bias_rad_s]
    row += [_g12(v) for v in cal.b_uT]
    row += [_g12(v) for v in np.reshape(cal.C, 9)]
    row += [str(int(cal.status))]
    row += [str(int(bool(getattr(out, k)))) for k in FLAG_COLUMNS]
    row += [_g12(out.mag_nis), _g12(out.accel_nis)]
    row += [""] * 3 if out.mag_innovation_uT is None else [_g12(v) for v in out.mag_innovation_uT]
    row += [""] * 3 if out.accel_innovation_m_s2 is None else [_g12(v) for v in out.accel_innovation_m_s2]
    return row


def _write_recording(name: str, spec: dict) -> tuple[pathlib.Path, dict | None]:
    ch = simulate(spec["sim"], spec["t1"])
    i0 = int(np.searchsorted(ch.t_s, spec["t0"] - 1e-9))
    drop = spec.get("drop")
    path = HERE / f"{name}.rec.csv.gz"
    raw, gz, text = _gz_text_writer(path)
    w = RecordingWriter(text)
    last_mag = None
    for i in range(i0, len(ch.t_s)):
        t = float(ch.t_s[i])
        if drop is not None and drop[0] <= t < drop[1]:
            continue
        m = ch.mag_uT[i]
        mag = None if math.isnan(m[0]) else np.array([_g7(v) for v in m])
        if mag is None and spec.get("hold_mag"):
            mag = last_mag
        last_mag = mag if mag is not None else last_mag
        gyro = ch.gyro_rad_s[i]
        kick = spec.get("gyro_kick")
        if kick is not None and kick[0] <= t < kick[1]:
            gyro = gyro + np.array(kick[2])
        acc = ch.accel_m_s2[i]
        tilt = spec.get("accel_tilt")
        if tilt is not None and tilt[0] <= t < tilt[1]:
            c, s = math.cos(math.radians(tilt[2])), math.sin(math.radians(tilt[2]))
            acc = np.array([acc[0], c * acc[1] - s * acc[2], s * acc[1] + c * acc[2]])
        if spec.get("backwards_at") is not None and abs(t - spec["backwards_at"]) < 1e-9:
            t -= 0.5
        w.write(Sample(t_s=round(t, 6), gyro_rad_s=np.array([_g7(v) for v in gyro]),
                       accel_m_s2=np.array([_g7(v) for v in acc]), mag_uT=mag,
                       temp_C=round(float(ch.temp_C[i]), 3)))
    _close(raw, gz, text)
    cal = {"truth": ch.true_calibration(i0), "identity": _IDENTITY, None: None}[spec["calibration"]]
    cal_json = None if cal is None else {"C": np.asarray(cal.C).tolist(), "b_uT": np.asarray(cal.b_uT).tolist()}
    return path, cal_json


def main() -> int:
    manifest = {}
    for name, spec in CASES.items():
        rec_path, cal_json = _write_recording(name, spec)
        case = {"recording": rec_path.name, "output": f"{name}.out.csv.gz", "settings": spec["settings"],
                "calibration": cal_json, "decimate": spec["decimate"]}
        samples = read_samples(rec_path)
        f = make_filter(case)
        raw, gz, text = _gz_text_writer(HERE / case["output"])
        text.write(",".join(OUTPUT_COLUMNS) + "\n")
        none_rows = []
        prev_flags = None
        for i, s in enumerate(samples):
            out = f.step(s.t_s, s.gyro_rad_s, s.accel_m_s2, s.mag_uT)
            if out is None:
                none_rows.append(i)
                continue
            flags = tuple(bool(getattr(out, k)) for k in _EDGE_FLAGS)
            if i % spec["decimate"] == 0 or flags != prev_flags or i == len(samples) - 1:
                text.write(",".join(output_row(i, out)) + "\n")
            prev_flags = flags
        _close(raw, gz, text)
        case.update(rows=len(samples), none_rows=none_rows, stats=dict(f.stats))
        manifest[name] = case
        print(f"{name}: {len(samples)} rows, stats {f.stats}")
    (HERE / "cases.json").write_text(json.dumps(manifest, indent=1) + "\n")
    total = sum(p.stat().st_size for p in HERE.iterdir() if p.is_file())
    print(f"fixtures: {total / 1e6:.2f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

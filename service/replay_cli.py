"""``ahrs-replay``: run the filter offline over a recording (tune and calibrate from logs).

    ahrs-replay INPUT.csv -o OUTPUT.csv [--calibration-in F] [--calibration-out F]
                [--no-online-calibration] [--location LAT,LON,ALT_M --date YYYY-MM-DD]

INPUT is the replay format (``drivers.recording``). OUTPUT has one row per input row:
``t,qw,qx,qy,qz,yaw_deg,pitch_deg,roll_deg,heading_deg,cal_status,mag_disturbed``; the
attitude cells are empty before the filter is initialised. ``heading_deg`` is the true
heading when a location is given, else the magnetic heading. Exit codes: 0 done, 2 bad
arguments or input (the message names the file and line), 3 calibration file error.
"""

from __future__ import annotations

import argparse
import csv
import datetime as dt
import os
import sys

from ahrs.filter import AhrsFilter
from ahrs.types import FilterSettings, Location
from calib.atomicfile import atomic_text_writer
from calib.persistence import CalibrationFileError, CalibrationRecord, load_calibration, save_calibration
from drivers.recording import RecordingError, RecordingReader

OUTPUT_COLUMNS = ("t", "qw", "qx", "qy", "qz", "yaw_deg", "pitch_deg", "roll_deg", "heading_deg",
                  "cal_status", "mag_disturbed")


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:
        raise _UsageError(message)


class _UsageError(Exception):
    pass


def _parse_location(text: str | None, date: str | None) -> Location | None:
    if text is None:
        if date is not None:
            raise _UsageError("--date needs --location")
        return None
    parts = text.split(",")
    if len(parts) != 3:
        raise _UsageError(f"--location wants LAT,LON,ALT_M, got {text!r}")
    try:
        lat, lon, alt = (float(p) for p in parts)
    except ValueError:
        raise _UsageError(f"--location wants three numbers, got {text!r}") from None
    if date is None:
        raise _UsageError("--location needs --date YYYY-MM-DD (the WMM depends on it)")
    try:
        day = dt.date.fromisoformat(date)
    except ValueError:
        raise _UsageError(f"--date wants YYYY-MM-DD, got {date!r}") from None
    try:
        return Location(lat, lon, alt, day)
    except ValueError as e:
        raise _UsageError(str(e)) from None


def _fmt(v: float) -> str:
    return f"{v:.9g}"


def replay(args) -> int:
    location = _parse_location(args.location, args.date)
    settings = FilterSettings(online_calibration=not args.no_online_calibration, location=location)
    start = None
    if args.calibration_in:
        try:
            start = load_calibration(args.calibration_in)
        except CalibrationFileError as e:
            print(f"ahrs-replay: {e}", file=sys.stderr)
            return 3
    f = AhrsFilter(settings)
    if start is not None:
        f.load_calibration(start.calibration, field_uT=start.field_uT)
    rows = 0
    with open(args.input, newline="", encoding="utf-8") as fin, \
            atomic_text_writer(args.output, newline="") as fout:
        reader = RecordingReader(fin, name=args.input)
        w = csv.writer(fout, lineterminator="\n")
        w.writerow(OUTPUT_COLUMNS)
        for s in reader:
            out = f.step(s.t_s, s.gyro_rad_s, s.accel_m_s2, s.mag_uT, s.temp_C)
            rows += 1
            if out is None:
                w.writerow([_fmt(s.t_s)] + [""] * (len(OUTPUT_COLUMNS) - 1))
                continue
            heading = out.heading_true_deg if out.heading_true_deg is not None else out.heading_mag_deg
            q = out.quat
            w.writerow([_fmt(s.t_s), _fmt(q[0]), _fmt(q[1]), _fmt(q[2]), _fmt(q[3]), _fmt(out.yaw_deg),
                        _fmt(out.pitch_deg), _fmt(out.roll_deg), _fmt(heading), int(out.calibration.status),
                        int(out.mag_disturbed)])
    st = reader.stats
    est = f.calibration_estimate()
    print(f"ahrs-replay: {rows} rows -> {args.output}; non-finite cells treated as not sampled: "
          f"{st.nonfinite_cells}; partial sensor triples: {st.partial_triples}; filter: {f.stats}", file=sys.stderr)
    print(f"ahrs-replay: calibration status {est.status.name} ({est.learning}), b = "
          f"{[round(float(x), 3) for x in est.b_uT]} uT, field {est.field_uT} uT", file=sys.stderr)
    if args.calibration_out:
        record = CalibrationRecord(
            calibration=f.calibration, field_uT=est.field_uT, b_sigma_uT=est.b_sigma_uT,
            device=os.path.basename(args.input), source="replay",
            created_utc=dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        )
        save_calibration(args.calibration_out, record)
        print(f"ahrs-replay: calibration written to {args.calibration_out}", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    p = _Parser(prog="ahrs-replay", description="Run the AHRS filter offline over a recording.")
    p.add_argument("input", help="recording CSV (t,gx,gy,gz,ax,ay,az,mx,my,mz[,temp])")
    p.add_argument("-o", "--output", required=True, help="output CSV, one row per input row")
    p.add_argument("--calibration-in", help="start from this calibration file")
    p.add_argument("--calibration-out", help="write the final calibration here")
    p.add_argument("--no-online-calibration", action="store_true", help="use the calibration as it is")
    p.add_argument("--location", help="LAT,LON,ALT_M for the World Magnetic Model (true heading)")
    p.add_argument("--date", help="YYYY-MM-DD for the World Magnetic Model")
    try:
        args = p.parse_args(argv)
        return replay(args)
    except _UsageError as e:
        print(f"ahrs-replay: {e}", file=sys.stderr)
        return 2
    except RecordingError as e:
        print(f"ahrs-replay: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"ahrs-replay: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())

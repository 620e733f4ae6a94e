"""``ahrs-calib``: batch magnetometer calibration from a recording, and calibration files.

    ahrs-calib fit INPUT.csv --model sphere|ellipsoid|ellipse2d [--normalize MODE] -o CAL.json
                [--device NAME] [--strict]
    ahrs-calib fit-temperature INPUT.csv -o CAL.json [--bin-width C] [--normalize field|field=UT]
    ahrs-calib fit-accel INPUT.csv -o CAL.json [--gravity M_S2] [--bin-width C]
    ahrs-calib fit-gyro INPUT.csv -o CAL.json [--bin-width C]
    ahrs-calib show CAL.json
    ahrs-calib apply CAL.json IN.csv -o OUT.csv

Exit codes: 0 ok, 2 bad usage or bad input/output file (one-line error naming the file
and line), and for ``fit-temperature``, ``fit-accel``, ``fit-gyro`` a recording that
cannot support the fit (the reason on one line); 3 ``fit`` failed (degenerate data, or
refused by the acceptance limits with ``--strict``).

The ``fit-*`` commands (:mod:`calib.fit_sensors`) write one sensor's model into CAL.json:
when the file exists, only that sensor's model is replaced and the rest kept (a file that
is not a calibration is refused, never overwritten); the input is never overwritten.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import math
import os
import sys
from datetime import datetime, timezone

import numpy as np

from calib.atomicfile import atomic_text_writer, same_file
from calib.fit import FitError, FitLimits, fit_acceptable, fit_ellipse2d, fit_ellipsoid, fit_sphere
from calib.fit_sensors import STANDARD_GRAVITY_M_S2, SensorFitError, fit_accel, fit_gyro, fit_mag_temperature
from calib.model import HardSoftIron
from calib.persistence import CalibrationFileError, CalibrationRecord, check_usable, load_calibration, save_calibration
from calib.quality import Quality, quality_report
from drivers.recording import RecordingError, read_recording

__all__ = ["main", "parse_normalize", "EXIT_OK", "EXIT_USAGE", "EXIT_FIT"]

EXIT_OK = 0
EXIT_USAGE = 2
EXIT_FIT = 3

_STATUS_NAMES = {0: "uncalibrated/unusable", 1: "coarse", 2: "good", 3: "excellent"}
_DEFAULT_NORMALIZE = {"ellipsoid": "field", "ellipse2d": "minor-axis"}


class _UsageError(Exception):
    """Bad arguments or input file: exit code 2 with a one-line message."""


class _ArgParser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # no SystemExit from inside main()
        raise _UsageError(f"{message} (see {self.prog} --help)")


def parse_normalize(text: str) -> str | float:
    """``minor-axis``, ``unit``, ``field`` or ``field=UT`` (a field strength in uT)."""
    t = text.strip()
    if t in ("minor-axis", "unit", "field"):
        return t
    if t.startswith("field="):
        try:
            f = float(t[len("field=") :])
        except ValueError:
            f = math.nan
        if math.isfinite(f) and f > 0:
            return f
        raise _UsageError(f"--normalize {text!r}: field strength must be a positive number of uT, e.g. field=50")
    raise _UsageError(f"--normalize {text!r}: expected minor-axis, unit, field or field=UT")


def _parser() -> argparse.ArgumentParser:
    p = _ArgParser(prog="ahrs-calib", description="Magnetometer hard/soft-iron calibration (M = C (H - b)).")
    sub = p.add_subparsers(dest="command", metavar="{fit,fit-temperature,fit-accel,fit-gyro,show,apply}")
    sub.required = True
    f = sub.add_parser("fit", help="fit a calibration to the mx,my,mz columns of a recording")
    f.add_argument("input", metavar="INPUT.csv")
    f.add_argument("--model", required=True, choices=["sphere", "ellipsoid", "ellipse2d"])
    f.add_argument(
        "--normalize",
        metavar="MODE",
        help="scale of C: minor-axis | unit | field | field=UT (default: field for ellipsoid, "
        "minor-axis for ellipse2d; not for sphere)",
    )
    f.add_argument("-o", "--output", required=True, metavar="CAL.json")
    f.add_argument("--device", help="device name stored in the file")
    f.add_argument("--strict", action="store_true", help="refuse (exit 3, nothing saved) a fit outside the acceptance limits")
    ft = sub.add_parser("fit-temperature", help="fit the magnetometer's hard and soft iron as cubics in temperature "
                        "(mx,my,mz and temp columns)")
    ft.add_argument("input", metavar="INPUT.csv")
    ft.add_argument("-o", "--output", required=True, metavar="CAL.json")
    ft.add_argument("--bin-width", type=float, default=5.0, metavar="C", help="temperature bin width, deg C (default 5)")
    ft.add_argument("--normalize", default="field", metavar="MODE",
                    help="scale of C for all bins: field (the raw field strength near 25 C, default) | field=UT")
    ft.add_argument("--device", help="device name stored in the file (a new file, or replacing the stored one)")
    fa = sub.add_parser("fit-accel", help="fit the accelerometer's bias, scale and misalignment from static poses")
    fa.add_argument("input", metavar="INPUT.csv")
    fa.add_argument("-o", "--output", required=True, metavar="CAL.json")
    fa.add_argument("--gravity", type=float, default=STANDARD_GRAVITY_M_S2, metavar="M_S2",
                    help=f"local gravity, m/s^2 (default {STANDARD_GRAVITY_M_S2})")
    fa.add_argument("--bin-width", type=float, default=5.0, metavar="C", help="temperature bin width, deg C (default 5)")
    fa.add_argument("--device", help="device name stored in the file")
    fg = sub.add_parser("fit-gyro", help="fit the gyro bias (and its temperature cubic) from static segments")
    fg.add_argument("input", metavar="INPUT.csv")
    fg.add_argument("-o", "--output", required=True, metavar="CAL.json")
    fg.add_argument("--bin-width", type=float, default=2.5, metavar="C", help="temperature bin width, deg C (default 2.5)")
    fg.add_argument("--device", help="device name stored in the file")
    s = sub.add_parser("show", help="print a calibration file")
    s.add_argument("calfile", metavar="CAL.json")
    a = sub.add_parser("apply", help="write a recording with calibrated mx,my,mz")
    a.add_argument("calfile", metavar="CAL.json")
    a.add_argument("input", metavar="IN.csv")
    a.add_argument("-o", "--output", required=True, metavar="OUT.csv")
    return p


# -- formatting ------------------------------------------------------------------------------


def _vec(v: np.ndarray, fmt: str = "{:9.4f}") -> str:
    return "[" + ", ".join(fmt.format(float(x)) for x in v) + "]"


_LINEAR_PARAM_NAMES = ("A01", "A02", "A10", "A12", "A20", "A21", "scale x", "scale y", "scale z",
                       "bias x", "bias y", "bias z")
_MAG_PARAM_NAMES = ("C00", "C01", "C02", "C10", "C11", "C12", "C20", "C21", "C22", "b x", "b y", "b z")


def _print_temperature_model(tm, names: tuple[str, ...], out) -> None:
    """The temperature coefficients of every parameter that depends on temperature."""
    rng = "no range stored" if tm.range_C is None else f"fitted {tm.range_C[0]:g} to {tm.range_C[1]:g} degC"
    print(f"    temperature model: cubic in dT = T - {tm.reference_C:g} degC, {rng} (end values held outside)",
          file=out)
    rows = [(n, c) for n, c in zip(names, tm.coeffs) if np.any(c[1:] != 0.0)]
    if not rows:
        print("        (no coefficient depends on temperature)", file=out)
        return
    print(f"        {'parameter':<10} {'at ref':>12} {'c1 /C':>12} {'c2 /C^2':>12} {'c3 /C^3':>12}", file=out)
    for n, c in rows:
        print(f"        {n:<10} " + " ".join(f"{float(v):12.5g}" for v in c), file=out)


def _print_sensor_model(model, kind: str, out) -> None:
    title, unit = {"gyro": ("gyroscope", "rad/s"), "accel": ("accelerometer", "m/s^2")}[kind]
    if model is None:
        print(f"{title}: (no model)", file=out)
        return
    lin = model.at(None)
    print(f"{title} (corrected = A diag(1/s) (reading - bias), {unit}), at {model.temperature_model.reference_C:g} degC:",
          file=out)
    print("    misalignment A:", file=out)
    for row in lin.misalignment:
        print("        " + _vec(row), file=out)
    print(f"    scale s:      {_vec(lin.scale, '{:.6f}')}", file=out)
    print(f"    bias:         {_vec(lin.bias, '{:.6g}')} {unit}", file=out)
    if model.depends_on_temperature or model.range_C is not None:
        _print_temperature_model(model.temperature_model, _LINEAR_PARAM_NAMES, out)
    else:
        print("    temperature model: none (constant)", file=out)


def _print_calibration(rec: CalibrationRecord, out) -> None:
    cal = rec.calibration
    if cal is None:
        print("magnetometer: (no calibration in this file)", file=out)
        return
    print("soft iron C (M = C (H - b)):", file=out)
    for row in cal.C:
        print("    " + _vec(row), file=out)
    sig = "" if rec.b_sigma_uT is None else "  +- " + _vec(rec.b_sigma_uT, "{:.4f}")
    print(f"hard iron b:  {_vec(cal.b_uT, '{:.4f}')} uT{sig}", file=out)
    if rec.field_uT is not None:
        print(f"field:        {rec.field_uT:.3f} uT", file=out)
    if rec.temperature_model is not None:
        print("magnetometer temperature dependence (C, b above are its values at the reference):", file=out)
        _print_temperature_model(rec.temperature_model, _MAG_PARAM_NAMES, out)


def _print_quality(q: Quality | None, out) -> None:
    if q is None:
        print("quality:      (none stored)", file=out)
        return
    rows = [
        ("samples", f"{q.n_samples}"),
        ("field", f"{q.field_uT:.3f} uT"),
        ("residual RMS", f"{q.residual_pct:.3f} % of field ({q.residual_pct * q.field_uT / 100:.3f} uT)"),
        ("coverage", f"{100 * q.coverage:.0f} % of direction bins"),
        ("condition of C", f"{q.condition_number:.4f}"),
        ("status", f"{q.status} ({_STATUS_NAMES.get(q.status, '?')})"),
    ]
    print("quality:", file=out)
    for k, v in rows:
        print(f"    {k:<16} {v}", file=out)


def _print_provenance(rec: CalibrationRecord, out) -> None:
    print("provenance:", file=out)
    rows = [("source", rec.source), ("device", rec.device), ("created (UTC)", rec.created_utc)]
    if rec.temperature_C is not None:
        rows.append(("temperature", f"{rec.temperature_C:.2f} degC"))
    if rec.temperature_model is not None:
        tm = rec.temperature_model
        rng = "" if tm.range_C is None else f", fitted {tm.range_C[0]:g} to {tm.range_C[1]:g} degC"
        rows.append(("temperature model", f"cubic about {tm.reference_C:g} degC{rng}"))
    for k, v in rows:
        print(f"    {k:<16} {'-' if v is None else v}", file=out)


def _c_summary(C: np.ndarray) -> str:
    """C in a few numbers: its diagonal and its largest off-diagonal magnitude."""
    off = float(np.max(np.abs(C - np.diag(np.diag(C)))))
    return "diag(" + ", ".join(f"{float(v):.3f}" for v in np.diag(C)) + f") off {off:.3f}"


def _print_bank(rec: CalibrationRecord, out) -> None:
    if not rec.bank:
        print("bank:         (empty)", file=out)
        return
    print(f"bank:         {len(rec.bank)} stored calibration{'s' if len(rec.bank) != 1 else ''}, most recent first",
          file=out)
    for i, e in enumerate(rec.bank):
        field = "-" if e.field_uT is None else f"{e.field_uT:.2f} uT"
        residual = "-" if e.residual_pct is None else f"{e.residual_pct:.2f} %"
        accepted = "" if e.accepted_s is None else f"  accepted at {e.accepted_s:.1f} s"
        print(f"    [{i}] b {_vec(e.calibration.b_uT, '{:.3f}')} uT  C {_c_summary(e.calibration.C)}"
              f"  field {field}  residual {residual}  source {e.source}{accepted}", file=out)


# -- commands --------------------------------------------------------------------------------


def _recording(path: str):
    """The samples of a recording; what is wrong with it as a :class:`_UsageError` naming it."""
    try:
        yield from read_recording(path)
    except RecordingError as e:
        raise _UsageError(str(e)) from None
    except OSError as e:
        raise _UsageError(f"{path}: cannot read: {e.strerror or e}") from None
    except UnicodeDecodeError as e:
        raise _UsageError(f"{path}: not UTF-8 text ({e.reason})") from None


def _read_mag(path: str) -> tuple[np.ndarray, float | None]:
    """Raw mag samples of a recording (rows without mag skipped) and their mean temperature."""
    mags, temps = [], []
    for s in _recording(path):
        if s.mag_uT is not None:
            mags.append(s.mag_uT)
            if s.temp_C is not None:
                temps.append(s.temp_C)
    if not mags:
        raise _UsageError(f"{path}: no rows with all of mx, my, mz")
    return np.array(mags), (float(np.mean(temps)) if temps else None)


def _not_an_input(out: str, *inputs: str) -> None:
    """Refuse an output path that is one of the inputs: it would be overwritten."""
    for inp in inputs:
        if same_file(out, inp):
            raise _UsageError(f"-o {out}: is the input file {inp}; it would be overwritten")


def _cmd_fit(args) -> int:
    _not_an_input(args.output, args.input)
    if args.model == "sphere" and args.normalize is not None:
        raise _UsageError("--normalize does not apply to --model sphere (C = I)")
    normalize = parse_normalize(args.normalize) if args.normalize is not None else _DEFAULT_NORMALIZE.get(args.model)
    if args.strict and normalize == "unit":
        raise _UsageError("--normalize unit gives a calibration of unit field strength, which --strict (and ahrsd) "
                          "cannot accept: use minor-axis or field with --strict")
    H, temp = _read_mag(args.input)
    try:
        if args.model == "sphere":
            res = fit_sphere(H)
        elif args.model == "ellipsoid":
            res = fit_ellipsoid(H, normalize=normalize)
        else:
            res = fit_ellipse2d(H, normalize=normalize)
    except FitError as e:
        print(f"ahrs-calib: fit failed on {args.input}: {e}", file=sys.stderr)
        return EXIT_FIT
    q = quality_report(res.calibration, H)
    ok, why = fit_acceptable(res, FitLimits())
    if ok and q.status == 0:
        ok, why = False, "its quality status is 0 (unusable; see the quality table)"
    rec = CalibrationRecord(
        calibration=res.calibration,
        quality=q,
        field_uT=res.field_uT,
        b_sigma_uT=res.b_sigma_uT,
        device=args.device,
        created_utc=datetime.now(timezone.utc).isoformat(timespec="seconds"),
        source=f"fit:{res.model}",
        temperature_C=temp,
    )
    out = sys.stdout
    norm = "" if normalize is None else f", normalised {normalize if isinstance(normalize, str) else f'field={normalize:g} uT'}"
    print(f"{res.model} fit of {res.n_samples} samples from {args.input}{norm}", file=out)
    _print_calibration(rec, out)
    _print_quality(q, out)
    print(f"acceptance:   {'ok' if ok else 'REFUSED: ' + why} (ArduPilot-style limits)", file=out)
    if not ok and args.strict:
        print(f"ahrs-calib: fit refused (--strict): {why}; {args.output} not written", file=sys.stderr)
        return EXIT_FIT
    try:
        check_usable(rec, args.output)
    except CalibrationFileError as e:
        print(f"ahrs-calib: warning: ahrsd and ahrs-replay will refuse this file: {e}", file=sys.stderr)
    save_calibration(args.output, rec)
    print(f"saved {args.output}", file=out)
    return EXIT_OK


def _read_arrays(path: str) -> dict[str, np.ndarray]:
    """A recording as arrays: t (N,), gyro, accel, mag (N, 3) and temp (N,), NaN where not sampled."""
    t, cols = [], {"gyro": [], "accel": [], "mag": []}
    temp = []
    nan3 = np.full(3, np.nan)
    for s in _recording(path):
        t.append(s.t_s)
        cols["gyro"].append(nan3 if s.gyro_rad_s is None else s.gyro_rad_s)
        cols["accel"].append(nan3 if s.accel_m_s2 is None else s.accel_m_s2)
        cols["mag"].append(nan3 if s.mag_uT is None else s.mag_uT)
        temp.append(math.nan if s.temp_C is None else s.temp_C)
    if not t:
        raise _UsageError(f"{path}: no data rows")
    out = {k: np.array(v, dtype=float).reshape(-1, 3) for k, v in cols.items()}
    out["t"] = np.array(t, dtype=float)
    out["temp"] = np.array(temp, dtype=float)
    return out


def _need(arrays: dict[str, np.ndarray], path: str, *what: str) -> None:
    names = {"gyro": "gx,gy,gz", "accel": "ax,ay,az", "mag": "mx,my,mz", "temp": "temp"}
    for w in what:
        v = arrays[w]
        if not np.any(np.all(np.isfinite(v.reshape(len(v), -1)), axis=1)):
            raise _UsageError(f"{path}: no rows with {names[w]}")


def _existing(path: str) -> CalibrationRecord | None:
    """The calibration file at ``path`` (its other sensors' models are kept), or None when
    there is none; a file that is not a valid calibration is refused (never overwritten)."""
    if not os.path.lexists(path):
        return None
    try:
        return load_calibration(path)
    except CalibrationFileError as e:
        raise _UsageError(f"-o {path}: exists and is not a calibration this command can update ({e}); "
                          f"move it aside or choose another file") from None


def _save_sensor(args, sensor: str, **fields) -> None:
    """Write one sensor's fields into args.output, keeping the rest of an existing file."""
    old = _existing(args.output)
    now = datetime.now(timezone.utc).isoformat(timespec="seconds")
    if old is None:
        fields.setdefault("calibration", None)  # a gyro- or accelerometer-only file
        rec = CalibrationRecord(device=args.device, created_utc=now, source=f"fit:{sensor}", **fields)
    else:
        extra = {} if args.device is None else {"device": args.device}
        rec = dataclasses.replace(old, **fields, **extra)
    try:
        check_usable(rec, args.output)
    except CalibrationFileError as e:
        print(f"ahrs-calib: warning: ahrsd and ahrs-replay will refuse this file: {e}", file=sys.stderr)
    save_calibration(args.output, rec)
    kept = "" if old is None else f" (its {sensor} model replaced, the rest kept)"
    print(f"saved {args.output}{kept}", file=sys.stdout)


def _print_rows(title: str, rows: list[tuple[str, str]], out) -> None:
    print(title, file=out)
    for k, v in rows:
        print(f"    {k:<18} {v}", file=out)


def _refused(path: str, e: Exception) -> int:
    print(f"ahrs-calib: refused: {path}: {e}", file=sys.stderr)
    return EXIT_USAGE


def _cmd_fit_temperature(args) -> int:
    _not_an_input(args.output, args.input)
    normalize = parse_normalize(args.normalize)
    if isinstance(normalize, str) and normalize != "field":
        raise _UsageError(f"--normalize {args.normalize!r}: fit-temperature takes field or field=UT")
    arr = _read_arrays(args.input)
    _need(arr, args.input, "mag", "temp")
    try:
        res = fit_mag_temperature(arr["mag"], arr["temp"], bin_width_C=args.bin_width, normalize=normalize)
    except SensorFitError as e:
        return _refused(args.input, e)
    out = sys.stdout
    print(f"magnetometer temperature fit of {res.quality.n_samples} samples from {args.input}", file=out)
    _print_rows("model:", res.rows(), out)
    print("bins:", file=out)
    for b in res.bins:
        q = "" if b.quality is None else (f"residual {b.quality.residual_pct:.3f} %  coverage "
                                          f"{100 * b.quality.coverage:.0f} %  status {b.quality.status}")
        mean = "-" if b.temp_C is None else f"{b.temp_C:6.2f}"
        print(f"    {b.low_C:6.2f}-{b.high_C:6.2f} C  mean {mean}  {b.n_samples:7d} samples  "
              f"{'used' if b.used else 'left out: ' + b.reason}  {q}", file=out)
    ref = HardSoftIron.from_params(res.model.temperature_model.coeffs[:, 0])
    rng = res.model.range_C
    beyond = "" if rng[0] <= 25.0 <= rng[1] else f" (extrapolated: fitted {rng[0]:.1f}-{rng[1]:.1f} C)"
    print(f"at 25 C{beyond}:", file=out)
    for row in ref.C:
        print("    C " + _vec(row), file=out)
    print(f"    b {_vec(ref.b_uT, '{:.4f}')} uT", file=out)
    tm = res.model.temperature_model
    c0 = HardSoftIron.from_params(tm.coeffs[:, 0])  # the cubic at 25 C (not clamped to the fitted range)
    _save_sensor(args, "temperature", calibration=c0, temperature_model=tm if res.model.depends_on_temperature else None,
                 quality=res.quality, field_uT=res.field_uT, b_sigma_uT=None, temperature_C=None)
    return EXIT_OK


def _cmd_fit_accel(args) -> int:
    _not_an_input(args.output, args.input)
    arr = _read_arrays(args.input)
    _need(arr, args.input, "gyro", "accel")
    temp = arr["temp"] if np.any(np.isfinite(arr["temp"])) else None
    try:
        res = fit_accel(arr["t"], arr["gyro"], arr["accel"], temp, arr["mag"], gravity_m_s2=args.gravity,
                        bin_width_C=args.bin_width)
    except SensorFitError as e:
        return _refused(args.input, e)
    _print_rows(f"accelerometer fit from {args.input}:", res.rows(), sys.stdout)
    _save_sensor(args, "accel", accel=res.model)
    return EXIT_OK


def _cmd_fit_gyro(args) -> int:
    _not_an_input(args.output, args.input)
    arr = _read_arrays(args.input)
    _need(arr, args.input, "gyro", "accel")
    temp = arr["temp"] if np.any(np.isfinite(arr["temp"])) else None
    # the scale and misalignment are fitted in the accelerometer's frame: its model from the
    # output file when it has one (run fit-accel first), else the raw readings
    old = _existing(args.output)
    accel_model = None if old is None else old.accel
    if accel_model is not None:
        print(f"fit-gyro: gravity directions through the accelerometer model in {args.output}", file=sys.stdout)
    else:
        try:  # the same recording's static poses, for the gravity directions only (not saved)
            accel_model = fit_accel(arr["t"], arr["gyro"], arr["accel"], temp, arr["mag"]).model
            print("fit-gyro: gravity directions through an accelerometer fit of the same recording (not saved; "
                  "run fit-accel into the same file to keep one)", file=sys.stdout)
        except SensorFitError as e:
            print(f"fit-gyro: no accelerometer model ({e}): scale and misalignment left at identity",
                  file=sys.stdout)
    try:
        res = fit_gyro(arr["t"], arr["gyro"], arr["accel"], temp, arr["mag"], bin_width_C=args.bin_width,
                       accel_model=accel_model)
    except SensorFitError as e:
        return _refused(args.input, e)
    _print_rows(f"gyro fit from {args.input}:", res.rows(), sys.stdout)
    _save_sensor(args, "gyro", gyro=res.model)
    return EXIT_OK


def _cmd_show(args) -> int:
    rec = load_calibration(args.calfile)
    print(f"calibration file {args.calfile}", file=sys.stdout)
    _print_calibration(rec, sys.stdout)
    _print_sensor_model(rec.gyro, "gyro", sys.stdout)
    _print_sensor_model(rec.accel, "accel", sys.stdout)
    _print_quality(rec.quality, sys.stdout)
    _print_provenance(rec, sys.stdout)
    _print_bank(rec, sys.stdout)
    return EXIT_OK


def _finite_cell(text: str) -> float | None:
    t = text.strip()
    if not t:
        return None
    v = float(t)  # validated beforehand by the recording reader
    return v if math.isfinite(v) else None


def _cmd_apply(args) -> int:
    _not_an_input(args.output, args.input, args.calfile)
    rec = load_calibration(args.calfile)
    if rec.calibration is None:
        raise _UsageError(f"{args.calfile}: holds no magnetometer calibration (C, b) to apply")
    # First pass: validate the whole recording with the shared reader (errors name file:line).
    _read_all(args.input)
    n_cal = 0
    try:
        with open(args.input, newline="", encoding="utf-8") as fin, \
                atomic_text_writer(args.output, newline="") as fout:
            reader = csv.reader(fin)
            header = next(reader)
            cols = {name.strip(): i for i, name in enumerate(header)}
            idx = [cols.get(c) for c in ("mx", "my", "mz")]
            writer = csv.writer(fout, lineterminator="\n")
            writer.writerow(header)
            for row in reader:
                if None not in idx and all(i < len(row) for i in idx):
                    vals = [_finite_cell(row[i]) for i in idx]
                    if None not in vals:
                        m = rec.calibration.apply(np.array(vals))
                        for i, v in zip(idx, m):
                            row[i] = repr(float(v))
                        n_cal += 1
                writer.writerow(row)
    except OSError as e:
        raise _UsageError(f"{getattr(e, 'filename', None) or args.output}: {e.strerror or e}") from None
    print(f"calibrated {n_cal} magnetometer rows of {args.input} -> {args.output}", file=sys.stdout)
    return EXIT_OK


def _read_all(path: str) -> None:
    for _ in _recording(path):
        pass


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ahrs-calib``; returns the exit code."""
    parser = _parser()
    try:
        args = parser.parse_args(argv)
    except _UsageError as e:
        print(f"ahrs-calib: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except SystemExit as e:  # --help
        return int(e.code or 0) if isinstance(e.code, int) else EXIT_USAGE
    try:
        return {"fit": _cmd_fit, "fit-temperature": _cmd_fit_temperature, "fit-accel": _cmd_fit_accel,
                "fit-gyro": _cmd_fit_gyro, "show": _cmd_show, "apply": _cmd_apply}[args.command](args)
    except (_UsageError, CalibrationFileError) as e:
        print(f"ahrs-calib: error: {e}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())

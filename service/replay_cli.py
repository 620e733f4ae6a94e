"""``ahrs-replay``: run the filter offline over a recording (tune and calibrate from logs).

    ahrs-replay INPUT.csv -o OUTPUT.csv [--config FILE [--device-name NAME]]
                [--profile NAME] [--set FIELD=VALUE ...] [--no-online-calibration]
                [--calibration-in F] [--calibration-out F]
                [--location LAT,LON,ALT_M] [--date YYYY-MM-DD]
    ahrs-replay --list-profiles

INPUT is the replay format (``drivers.recording``), or a rosbag2 recording (a directory,
or a ``.mcap`` / ``.db3`` file) whose ``sensor_msgs/Imu`` and ``sensor_msgs/MagneticField``
topics are read (``--imu-topic``, ``--mag-topic``; by default the bag's only topic of each
type), converted from ENU/FLU and tesla (:mod:`service.ros2_bag`). OUTPUT ``X.mcap`` (one
MCAP file) or ``X/`` (a rosbag2 directory) is a bag with the filter's output as ``Imu`` on
``/imu/data`` and the compensated field on ``/imu/mag`` (:class:`service.ros2_bag.RecordBagSink`);
any other OUTPUT is a CSV with one row per input row:
``t,qw,qx,qy,qz,yaw_deg,pitch_deg,roll_deg,heading_deg,cal_status,mag_disturbed,
sigma_n_deg,sigma_e_deg,sigma_d_deg``; the attitude cells are empty before the filter is
initialised. ``heading_deg`` is the true heading when a location is known, else the
magnetic heading; ``sigma_*_deg`` is the filter's 1-sigma attitude uncertainty about the
world's north, east and down axes.

Filter settings, each layer over the one before: the ``FilterSettings`` defaults < the
profile (``--profile``, else the config device's ``profile``, else ``default``) < the
config device's explicit ``[devices.filter]`` keys < ``--set`` < ``--no-online-calibration``.
With ``--config`` the device (``--device-name``, default the first) also gives the location
(``--location``/``--date`` win; ``--date`` alone re-dates the config's location) and the
start calibration: its calibration file when it exists (``--calibration-in`` wins). The
file's sensor models are applied to every sample before the filter, as ``ahrsd`` does
(:mod:`service.edge`: gyro and accelerometer corrected at the sample's temperature, the
magnetometer mapped to the reference temperature, the filter started from the reference
calibration); ``--calibration-out`` keeps the gyro and accelerometer models and the
magnetometer's temperature model, refined by what the filter learned. The
device's mounting is applied as in ``ahrsd`` (one output pipeline, :mod:`service.output`):
the output is the body's attitude, the one ``ahrsd`` publishes and shows in Rerun.

Exit codes: 0 done, 2 bad arguments, configuration or input (the message names the file and
line), 3 calibration file error.

:func:`main` is the whole command, callable in-process (the BROAD benchmark runs through
it).
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import os
import sys
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from ahrs.profiles import DEFAULT_PROFILE, PROFILES, get_profile, parse_setting, profile_settings
from ahrs.types import FilterSettings, Location
from service.csv_sink import OUTPUT_COLUMNS

if TYPE_CHECKING:
    from service.config import DeviceConfig

# The filter, the calibration files, the config loader, the readers and the writers are
# imported once the arguments are parsed, in the functions that use them: --help,
# --list-profiles and a usage error answer without them (about half of the start-up).

__all__ = ["OUTPUT_COLUMNS", "ReplaySetup", "build_parser", "resolve_setup", "replay", "main"]


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:
        raise _UsageError(message)


class _UsageError(Exception):
    pass


@dataclass(frozen=True)
class ReplaySetup:
    """What a replay runs with, resolved from the arguments (and the config file).

    Attributes:
        settings: the filter settings, every layer applied.
        profile: the profile's name.
        config_keys: the config device's explicit filter keys (field -> value).
        set_keys: the ``--set`` values (field -> value, ``--no-online-calibration`` included).
        device: the config device, or None without ``--config``.
        calibration_in: the start calibration file, or None (learn from nothing).
        calibration_from: where that path came from (``"--calibration-in"``, ``"config"``).
    """

    settings: FilterSettings
    profile: str = DEFAULT_PROFILE
    config_keys: tuple[tuple[str, Any], ...] = ()
    set_keys: tuple[tuple[str, Any], ...] = ()
    device: DeviceConfig | None = None
    config_source: str | None = None
    calibration_in: str | None = None
    calibration_from: str | None = None

    def describe(self) -> str:
        def kv(pairs) -> str:
            return ", ".join(f"{k}={v}" for k, v in pairs)

        parts = [f"profile {self.profile}"]
        if self.device is not None:
            parts.append(f"config {self.config_source} device {self.device.name}"
                         + (f": {kv(self.config_keys)}" if self.config_keys else ""))
        if self.set_keys:
            parts.append(f"set: {kv(self.set_keys)}")
        loc = self.settings.location
        parts.append(f"location {loc.lat_deg},{loc.lon_deg},{loc.alt_m} on {loc.date.isoformat()}"
                     if loc is not None else "no location")
        parts.append(f"calibration in: {self.calibration_in} ({self.calibration_from})"
                     if self.calibration_in else "no start calibration")
        return "; ".join(parts)


def _parse_location(text: str, date: str | None) -> Location:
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
        return _covered(Location(lat, lon, alt, _parse_date(date)))
    except ValueError as e:
        raise _UsageError(f"--location: {e}") from None


def _covered(loc: Location) -> Location:
    """``loc``, if the World Magnetic Model covers its date (the model says which dates)."""
    from ahrs.field import wmm_reference

    try:
        wmm_reference(loc)
    except ValueError as e:
        raise _UsageError(f"--date {loc.date.isoformat()}: outside the World Magnetic Model ({e})") from None
    return loc


def check_paths(args: argparse.Namespace) -> None:
    """Refuse, before anything is written, an output that would overwrite the input (or
    the other output) and an output whose directory does not exist."""
    from calib.atomicfile import same_file

    outs = [("-o", args.output)] + ([("--calibration-out", args.calibration_out)] if args.calibration_out else [])
    for flag, path in outs:
        if same_file(path, args.input):
            raise _UsageError(f"{flag} {path}: is the input file; it would be overwritten")
        d = os.path.dirname(os.path.abspath(path))
        if not os.path.isdir(d):
            raise _UsageError(f"{flag} {path}: directory {d} does not exist")
    if args.calibration_out and same_file(args.calibration_out, args.output):
        raise _UsageError(f"--calibration-out {args.calibration_out}: is the -o output file")


def _parse_date(date: str) -> dt.date:
    try:
        return dt.date.fromisoformat(date)
    except ValueError:
        raise _UsageError(f"--date wants YYYY-MM-DD, got {date!r}") from None


def _pick_device(devices, name: str | None, source: str) -> DeviceConfig:
    if name is None:
        return devices[0]
    for d in devices:
        if d.name == name:
            return d
    raise _UsageError(f"--device-name {name!r}: no such device in {source} "
                      f"(devices: {', '.join(d.name for d in devices)})")


def resolve_setup(args: argparse.Namespace, today: dt.date | None = None) -> ReplaySetup:
    """The settings, location and start calibration of a replay (see the module docstring).

    Raises ConfigError for a bad config file and _UsageError for bad arguments.
    """
    device = None
    source = None
    state_dir = None
    if args.config is not None:
        from service.config import load_config  # only here: a fifth of the start-up without a config

        cfg = load_config(args.config)
        device = _pick_device(cfg.devices, args.device_name, cfg.source)
        source, state_dir = cfg.source, cfg.state_dir
    elif args.device_name is not None:
        raise _UsageError("--device-name needs --config")

    profile = args.profile if args.profile is not None else (device.filter_profile if device else DEFAULT_PROFILE)
    try:
        get_profile(profile)
    except ValueError as e:
        raise _UsageError(f"--profile: {e}") from None
    config_keys = tuple(device.filter_overrides) if device is not None else ()
    set_keys: dict[str, Any] = {}
    for item in args.set:
        try:
            name, value = parse_setting(item)
        except ValueError as e:
            raise _UsageError(f"--set {item}: {e}") from None
        set_keys[name] = value
    if args.no_online_calibration:
        set_keys["online_calibration"] = False

    if args.location is not None:
        location = _parse_location(args.location, args.date)
    elif device is not None and device.location is not None:
        loc = device.location
        day = _parse_date(args.date) if args.date is not None else (loc.date or today or dt.date.today())
        location = _covered(Location(loc.lat_deg, loc.lon_deg, loc.alt_m, day))
    elif args.date is not None:
        raise _UsageError("--date needs --location (or a location in the config's device)")
    else:
        location = None

    try:
        settings = profile_settings(profile, **{**dict(config_keys), **set_keys}, location=location)
    except ValueError as e:  # not expected: every layer was checked on its own
        raise _UsageError(str(e)) from None

    cal_in, cal_from = None, None
    if args.calibration_in:
        cal_in, cal_from = args.calibration_in, "--calibration-in"
    elif device is not None:
        path = device.calibration_path(state_dir)
        if path.exists():
            cal_in, cal_from = str(path), f"device {device.name}'s calibration file"
    return ReplaySetup(settings=settings, profile=profile, config_keys=config_keys, set_keys=tuple(set_keys.items()),
                       device=device, config_source=source, calibration_in=cal_in, calibration_from=cal_from)


def replay(args: argparse.Namespace) -> int:
    """Run one replay from parsed arguments (errors as exceptions; :func:`main` maps them)."""
    from ahrs.filter import AhrsFilter
    from calib.atomicfile import atomic_text_writer
    from calib.persistence import CalibrationFileError, CalibrationRecord, check_usable, load_calibration, save_calibration
    from calib.sensor_model import ImuCalibration
    from drivers.base import DEFAULT_LIMITS
    from drivers.recording import RecordingReader
    from service.csv_sink import ReplayCsvWriter
    from service.edge import EdgeCorrection
    from service.output import Mounting, OutputPipeline
    from service.ros2_bag import BagSampleReader, BagWriter, RecordBagSink, is_bag_output, is_bag_path

    check_paths(args)
    setup = resolve_setup(args)
    print(f"ahrs-replay: {setup.describe()}", file=sys.stderr)
    mounting = Mounting()
    if setup.device is not None and not setup.device.mounting.is_identity:
        mounting = Mounting(setup.device.mounting.quat_wxyz)
        print(f"ahrs-replay: device {setup.device.name}'s mounting applied: the output is the body's attitude "
              f"(sensor to body quat_wxyz {[round(float(c), 6) for c in mounting.q_bs]})", file=sys.stderr)
    start = None
    if setup.calibration_in:
        try:
            start = check_usable(load_calibration(setup.calibration_in), setup.calibration_in)
        except CalibrationFileError as e:
            print(f"ahrs-replay: {e}", file=sys.stderr)
            return 3
    f = AhrsFilter(setup.settings)
    # the file's sensor models, applied to every sample before the filter, as ahrsd does
    # (service.edge); the filter starts from the magnetometer model's reference calibration
    edge = EdgeCorrection(start.imu_calibration() if start is not None else None, "ahrs-replay")
    if edge.gyro_bias_removed:
        f.set_gyro_modelled(True)
    if start is not None and edge.cal.mag is not None:
        f.load_calibration(edge.cal.mag.reference, field_uT=start.field_uT, bank=start.bank)
    if not edge.cal.empty:
        print(f"ahrs-replay: sensor models applied to every sample: {edge.describe()}", file=sys.stderr)
    model_errors = 0
    pipeline = OutputPipeline(setup.device.name if setup.device is not None else "replay", mounting)
    with contextlib.ExitStack() as stack:
        if is_bag_path(args.input):  # rosbag2 input: Imu / MagneticField topics
            reader = BagSampleReader(args.input, imu_topic=args.imu_topic, mag_topic=args.mag_topic)
            print(f"ahrs-replay: bag {args.input}: Imu from {reader.imu_topic}, MagneticField from "
                  f"{reader.mag_topic or '(none)'}", file=sys.stderr)
        else:
            if args.imu_topic or args.mag_topic:
                raise _UsageError("--imu-topic/--mag-topic are for rosbag2 input (a directory, .mcap or .db3)")
            reader = RecordingReader(stack.enter_context(open(args.input, "rb")), name=args.input,
                                     limits=DEFAULT_LIMITS)
        bag = BagWriter(args.output) if is_bag_output(args.output) else None
        if bag is not None:
            sink = RecordBagSink(bag, settings=setup.settings)
        else:
            sink = ReplayCsvWriter(stack.enter_context(atomic_text_writer(args.output, newline="")))
        try:
            for s in reader:
                try:
                    s = edge.apply(s)
                except ValueError:  # counted; the row is written without an attitude
                    model_errors += 1
                    sink.write(pipeline.step(s, None))
                    continue
                out = f.step(s.t_s, s.gyro_rad_s, s.accel_m_s2, s.mag_uT, s.temp_C)
                sink.write(pipeline.step(s, out))
            sink.close()
        except BaseException:
            if bag is not None:
                bag.abort()  # no partial bag is left
            raise
    rows = sink.rows
    st = reader.stats
    est = f.calibration_estimate()
    if isinstance(reader, BagSampleReader):
        inputs = (f"Imu messages {st.imu_messages}, MagneticField messages {st.mag_messages}; quantities not "
                  f"provided: {st.not_provided}; non-finite readings: {st.nonfinite_triples}; absurd readings: "
                  f"{st.absurd_triples}; undecodable messages: {st.undecodable}")
    else:
        inputs = (f"non-finite cells treated as not sampled: {st.nonfinite_cells}; partial sensor triples: "
                  f"{st.partial_triples}; absurd readings treated as not sampled: {st.absurd_triples}")
    print(f"ahrs-replay: {rows} rows -> {args.output}; {inputs}; filter: {f.stats}", file=sys.stderr)
    print(f"ahrs-replay: calibration status {est.status.name} ({est.learning}: {est.status_reason}), b = "
          f"{[round(float(x), 3) for x in est.b_uT]} uT, field {est.field_uT} uT, magnetometer lag "
          f"{1000.0 * f.mag_delay_s:.1f} ms, {len(f.calibration_bank)} stored calibration(s)", file=sys.stderr)
    if not edge.cal.empty:
        flags = edge.status()
        print(f"ahrs-replay: sensor models: samples outside a model's temperature range {flags['out_of_range']}, "
              f"without a temperature {flags['no_temperature']}, not correctable {model_errors}", file=sys.stderr)
    if args.calibration_out:
        try:
            # the gyro and accelerometer models as loaded, the magnetometer's refined by the
            # filter's calibration (learned on the readings mapped to its reference temperature)
            models = ImuCalibration(edge.cal.gyro, edge.cal.accel, edge.refined_mag_model(est))
            record = CalibrationRecord.from_models(
                models, field_uT=est.field_uT, b_sigma_uT=est.b_sigma_uT,
                device=setup.device.name if setup.device is not None else os.path.basename(args.input),
                source="replay", created_utc=dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
                bank=f.calibration_bank,
            )
            save_calibration(args.calibration_out, record)
        except (CalibrationFileError, ValueError) as e:
            print(f"ahrs-replay: {args.calibration_out}: {e}" if not isinstance(e, CalibrationFileError)
                  else f"ahrs-replay: {e}", file=sys.stderr)
            return 3
        print(f"ahrs-replay: calibration written to {args.calibration_out}", file=sys.stderr)
    return 0


def _list_profiles() -> str:
    lines = []
    for p in PROFILES.values():
        lines.append(f"{p.name}: {p.description}")
        for k, v in p.overrides.items():
            lines.append(f"    {k} = {v}")
    return "\n".join(lines) + "\n"


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="ahrs-replay", description="Run the AHRS filter offline over a recording.",
                epilog="Settings: FilterSettings defaults < profile < the config device's filter keys < --set. "
                       "Exit codes: 0 done, 2 bad arguments, config or input, 3 calibration file error.")
    p.add_argument("input", nargs="?", help="recording CSV (t,gx,gy,gz,ax,ay,az,mx,my,mz[,temp]), or a rosbag2 "
                                            "directory, .mcap or .db3")
    p.add_argument("-o", "--output", help="output CSV, one row per input row (required); X.mcap or X/ writes a bag")
    p.add_argument("--imu-topic", help="rosbag2 input: the sensor_msgs/Imu topic (default: the only one)")
    p.add_argument("--mag-topic", help="rosbag2 input: the sensor_msgs/MagneticField topic (default: the only one)")
    p.add_argument("--config", help="the daemon's TOML: filter settings, location and calibration of one device")
    p.add_argument("--device-name", help="the config's device to take (default: the first)")
    p.add_argument("--profile", help=f"filter profile ({', '.join(PROFILES)}; see --list-profiles)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="a FilterSettings field (repeatable): true/false, a number, None for optional fields")
    p.add_argument("--calibration-in", help="start from this calibration file (wins over the config's)")
    p.add_argument("--calibration-out", help="write the final calibration here")
    p.add_argument("--no-online-calibration", action="store_true", help="use the calibration as it is")
    p.add_argument("--location", help="LAT,LON,ALT_M for the World Magnetic Model (true heading)")
    p.add_argument("--date", help="YYYY-MM-DD for the World Magnetic Model")
    p.add_argument("--list-profiles", action="store_true", help="print the profiles and their values, then exit")
    return p


def main(argv: list[str] | None = None) -> int:
    """The ``ahrs-replay`` command: parse ``argv``, run, return the exit code (never raises
    for bad input: the message goes to stderr)."""
    try:
        args = build_parser().parse_args(argv)
        if args.list_profiles:
            sys.stdout.write(_list_profiles())
            return 0
        if args.input is None or args.output is None:
            raise _UsageError("INPUT and -o OUTPUT are required")
    except _UsageError as e:
        print(f"ahrs-replay: {e}", file=sys.stderr)
        return 2
    from drivers.recording import RecordingError
    from service.config_error import ConfigError
    from service.ros2_bag import BagError

    try:
        return replay(args)
    except (_UsageError, ConfigError, RecordingError, BagError, OSError) as e:
        print(f"ahrs-replay: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())

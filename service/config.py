"""The daemon's configuration: TOML in, validated frozen dataclasses out.

Everything is checked up front (:func:`parse_config`): an unknown key, a wrong type or an
out-of-range value raises :class:`ConfigError`, whose message names the key and the line of
the file it sits on, and the daemon exits with code 2 before anything is opened.

The schema is the dataclasses below (and :class:`ahrs.types.FilterSettings` for the
``[devices.filter]`` table): their fields are the keys, their defaults the defaults, their
``__post_init__`` the range checks (ValueError naming the field, :class:`SettingError`).
``msgspec.convert`` decodes the document into them with strict types; a field with
``metadata={"in_file": False}`` is held but not read from the file. The few forms the file
has that the dataclasses do not hold as such ("full", "today", "off" for None, the
``json5`` table, the ``[devices.filter]`` table) are turned into held form first
(``_file_*``) and back by :func:`config_to_dict`.

Layering (as zenoh-python's examples do): the embedded default (``service/default.toml``)
or the user's file, then command-line overrides (:func:`apply_overrides`).
:func:`config_to_toml` prints the effective configuration back as TOML
(``ahrsd --print-config``).

Settings only: nothing here opens a device, a socket or a file other than the config file.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import math
import numbers
import os
import re
import tomllib
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from types import MappingProxyType
from typing import Any, Mapping

import msgspec
import tomli_w

from ahrs.field import wmm_reference
from ahrs.profiles import DEFAULT_PROFILE, get_profile, profile_settings, setting_fields
from ahrs.quat import euler_deg_to_quat, quat_normalize
from ahrs.types import FilterSettings, Location, SettingError, check_bool, check_choice, check_int, check_number
from drivers.url import DeviceUrlError, parse_device_url
from service.config_error import ConfigError
from service.ros2_graph import validate_namespace, validate_node_name, validate_topic_name

__all__ = [
    "ConfigError",
    "MountingConfig",
    "LocationConfig",
    "DeviceConfig",
    "ZenohConfig",
    "RerunConfig",
    "CommandsConfig",
    "Ros2QosConfig",
    "Ros2Config",
    "DeviceRos2Config",
    "DaemonConfig",
    "DEFAULT_DEVICE_URL",
    "DEFAULT_ZENOH_LISTEN",
    "default_state_dir",
    "load_config",
    "loads_config",
    "load_default_config",
    "parse_config",
    "apply_overrides",
    "config_to_toml",
    "config_to_dict",
]

DEFAULT_DEVICE_URL = "sim://?rate=200&seed=1&scenario=mixed&realtime=1"
DEFAULT_ZENOH_LISTEN = ("tcp/127.0.0.1:7447",)
LOG_LEVELS = ("debug", "info", "warning", "error")
ENCODINGS = ("json", "binary")
ZENOH_MODES = ("peer", "client", "router")
ROS2_MODES = ("rmw_zenoh", "bridge", "both")
ROS2_RELIABILITY = ("best_effort", "reliable")
ROS2_DURABILITY = ("volatile",)
_NAME_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}$")
_KEY_CHUNK_RE = re.compile(r"^[^*$?#/]+$")


# ---------------------------------------------------------------------------------------
# The dataclasses: defaults, types and checks (``__post_init__``) in one place
# ---------------------------------------------------------------------------------------
# A field with this metadata is not a key of the file (derived, or set by the loader).
_NOT_IN_FILE = MappingProxyType({"in_file": False})


@dataclass(frozen=True)
class MountingConfig:
    """How the sensor is mounted: the rotation from the sensor frame to the body frame.

    ``quat_wxyz`` rotates sensor vectors into the body: ``v_body = R(q) v_sensor``. Given
    as yaw/pitch/roll it is the sensor's orientation in the body frame (ZYX aerospace
    sequence, as VectorNav's reference frame rotation); angles not given are 0. Applied to
    the filter's output (see :mod:`service.device_worker`), so the magnetometer calibration
    stays in the sensor frame, matching the device's registers and calibration files.
    """

    quat_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    given_as: str = field(default="identity", metadata=_NOT_IN_FILE)  # "identity" | "euler" | "quat": for printing
    yaw_deg: float | None = None
    pitch_deg: float | None = None
    roll_deg: float | None = None

    def __post_init__(self) -> None:
        check_choice(self, "given_as", ("identity", "euler", "quat"))
        euler = any(getattr(self, k) is not None for k in ("yaw_deg", "pitch_deg", "roll_deg"))
        if euler:
            if self.given_as == "quat":
                raise SettingError("quat_wxyz", "give the mounting either as quat_wxyz or as "
                                                "yaw_deg/pitch_deg/roll_deg, not both")
            for name, lim in (("yaw_deg", 360.0), ("pitch_deg", 90.0), ("roll_deg", 360.0)):
                if getattr(self, name) is None:
                    object.__setattr__(self, name, 0.0)
                check_number(self, name, -lim, lim)
            q = euler_deg_to_quat(self.yaw_deg, self.pitch_deg, self.roll_deg)
            object.__setattr__(self, "quat_wxyz", tuple(float(x) for x in q))
            object.__setattr__(self, "given_as", "euler")
            return
        q = self.quat_wxyz
        try:
            ok = len(q) == 4 and all(isinstance(x, numbers.Real) and not isinstance(x, bool) for x in q)
        except TypeError:
            ok = False
        if not ok:
            raise SettingError("quat_wxyz", f"must be 4 numbers [w, x, y, z], got {q!r}")
        n = math.sqrt(sum(float(x) ** 2 for x in q))
        if not math.isfinite(n) or abs(n - 1.0) > 1e-3:
            raise SettingError("quat_wxyz", f"must be a unit quaternion (norm {n:.6g})")
        object.__setattr__(self, "quat_wxyz", tuple(float(x) for x in quat_normalize([float(x) for x in q])))
        if self.given_as == "identity" and not self.is_identity:
            object.__setattr__(self, "given_as", "quat")

    @property
    def is_identity(self) -> bool:
        w, x, y, z = self.quat_wxyz
        return abs(w) >= 1.0 - 1e-12 and abs(x) + abs(y) + abs(z) <= 1e-12


@dataclass(frozen=True)
class LocationConfig:
    """Where the device is, for the World Magnetic Model. ``date`` None means "today"."""

    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0
    date: _dt.date | None = None  # None: the day the daemon starts ("today" in the file)

    def __post_init__(self) -> None:
        if self.date is not None:
            if isinstance(self.date, _dt.datetime) or not isinstance(self.date, _dt.date):
                raise SettingError("date", f"must be \"today\" or a date YYYY-MM-DD, got {self.date!r}")
        loc = self.resolve(_dt.date(2026, 1, 1))  # ahrs.types.Location's checks of lat, lon, alt
        for name in ("lat_deg", "lon_deg", "alt_m"):
            object.__setattr__(self, name, getattr(loc, name))
        if self.date is not None:
            # the model itself says which dates it covers (WMM-2025: 2024-11-13 to 2030-01-01)
            try:
                wmm_reference(loc)
            except ValueError as e:
                raise SettingError("date", f"{self.date.isoformat()}: outside the World Magnetic Model ({e})") from None

    def resolve(self, today: _dt.date) -> Location:
        return Location(self.lat_deg, self.lon_deg, self.alt_m, self.date if self.date is not None else today)


def _ros_token(name: str) -> str:
    """A device name as a ROS name token: characters other than letters, digits and '_'
    become '_' (``vn100-0123`` -> ``vn100_0123``), a leading digit gets a '_' before it."""
    t = re.sub(r"[^A-Za-z0-9_]", "_", name)
    t = re.sub(r"__+", "_", t)
    return f"_{t}" if t[:1].isdigit() else t


@dataclass(frozen=True)
class DeviceRos2Config:
    """A device's ROS 2 topics (``[devices.ros2]``), used when ``[ros2] enabled``.

    None (absent) means the default derived from the device's name (made a ROS name token,
    :func:`_ros_token`): ``topic`` ``<name>/imu/data``, ``mag_topic`` ``<name>/imu/mag``,
    ``frame_id`` ``<name>_imu``. Topics are relative to ``ros2.namespace`` unless they start
    with ``/``. ``rate_hz`` decimates on sample time (None: every filter step, ``"full"``).
    """

    topic: str | None = None
    mag_topic: str | None = None
    frame_id: str | None = None
    rate_hz: float | None = None

    def __post_init__(self) -> None:
        for name in ("topic", "mag_topic"):
            v = getattr(self, name)
            if v is not None:
                try:
                    validate_topic_name(v)
                except ValueError as e:
                    raise SettingError(name, str(e)) from None
        f = self.frame_id
        if f is not None and (not isinstance(f, str) or not f or any(c.isspace() or c == "\x00" for c in f)):
            raise SettingError("frame_id", f"must be a non-empty string without spaces, got {f!r}")
        check_number(self, "rate_hz", 0.0, 10_000.0, lo_open=True, optional=True)

    def resolved(self, device_name: str) -> "DeviceRos2Config":
        t = _ros_token(device_name)
        return DeviceRos2Config(topic=self.topic if self.topic is not None else f"{t}/imu/data",
                                mag_topic=self.mag_topic if self.mag_topic is not None else f"{t}/imu/mag",
                                frame_id=self.frame_id if self.frame_id is not None else f"{t}_imu",
                                rate_hz=self.rate_hz)


@dataclass(frozen=True)
class DeviceConfig:
    """One device: where it is, what to publish, how to mount, tune and calibrate it.

    In the file, ``filter_profile`` and ``filter_overrides`` are the ``[devices.filter]``
    table (``profile`` and any :class:`ahrs.types.FilterSettings` field but ``location``).
    """

    name: str  # in the file: default imu<N>, N the device's place in the list
    url: str
    key_prefix: str | None = None  # None: "ahrs/<name>" (always set after construction)
    attitude_rate_hz: float | None = None  # None: every filter step ("full" in the file)
    publish_imu: bool = False
    encoding: str = "json"
    calibration_file: Path | None = None  # None: <state_dir>/<name>.calibration.json
    mounting: MountingConfig = field(default_factory=MountingConfig)
    location: LocationConfig | None = None
    filter_profile: str = field(default=DEFAULT_PROFILE, metadata=_NOT_IN_FILE)  # a name in ahrs.profiles.PROFILES
    # explicit keys, over the profile's values
    filter_overrides: tuple[tuple[str, Any], ...] = field(default=(), metadata=_NOT_IN_FILE)
    save_interval_s: float = 60.0
    retry_delay_s: float = 1.0
    retry_max_delay_s: float = 30.0
    retry_max_attempts: int | None = None  # None: retry forever
    status_interval_s: float = 1.0
    rerun: bool = True
    ros2: DeviceRos2Config = field(default_factory=DeviceRos2Config)  # names resolved from ``name`` below

    def __post_init__(self) -> None:
        for name in ("name", "url", "encoding"):
            if not isinstance(getattr(self, name), str):
                raise SettingError(name, f"must be a string, got {getattr(self, name)!r}")
        if not _NAME_RE.match(self.name):
            raise SettingError("name", f"{self.name!r} is not a valid device name (letters, digits, _ . -; at most 64)")
        if "://" not in self.url:
            raise SettingError("url", f"{self.url!r} is not a device URL (scheme://...)")
        try:  # the scheme, its parameters and their values, as the device would open it
            parse_device_url(self.url)
        except DeviceUrlError as e:
            raise SettingError("url", str(e)) from None
        if self.key_prefix is None:
            object.__setattr__(self, "key_prefix", f"ahrs/{self.name}")
        p = self.key_prefix
        if not isinstance(p, str) or not p or p.startswith("/") or p.endswith("/") or "//" in p or not all(
            _KEY_CHUNK_RE.match(c) for c in p.split("/")
        ):
            raise SettingError("key_prefix", f"{p!r} is not a Zenoh key prefix (no wildcards, no leading/trailing '/')")
        check_number(self, "attitude_rate_hz", 0.0, 10_000.0, lo_open=True, optional=True)
        check_bool(self, "publish_imu")
        check_choice(self, "encoding", ENCODINGS)
        if self.calibration_file is not None:
            object.__setattr__(self, "calibration_file", Path(self.calibration_file))
        if not isinstance(self.mounting, MountingConfig):
            raise SettingError("mounting", f"must be a MountingConfig, got {type(self.mounting).__name__}")
        if self.location is not None and not isinstance(self.location, LocationConfig):
            raise SettingError("location", f"must be a LocationConfig or None, got {type(self.location).__name__}")
        try:
            get_profile(self.filter_profile)
        except ValueError as e:
            raise SettingError("filter_profile", str(e)) from None
        object.__setattr__(self, "filter_overrides", tuple((str(k), v) for k, v in self.filter_overrides))
        if "location" in dict(self.filter_overrides):
            raise SettingError("filter_overrides", "the location is given as the device's location, not a filter key")
        try:
            profile_settings(self.filter_profile, **dict(self.filter_overrides))
        except ValueError as e:
            raise SettingError("filter_overrides", str(e)) from None
        check_number(self, "save_interval_s", 1.0, 86_400.0)
        check_number(self, "retry_delay_s", 0.05, 3600.0)
        check_number(self, "retry_max_delay_s", 0.05, 3600.0)
        if self.retry_max_delay_s < self.retry_delay_s:
            raise SettingError("retry_max_delay_s", f"must be >= retry_delay_s ({self.retry_delay_s})")
        check_int(self, "retry_max_attempts", 1, 10**9, optional=True)
        check_number(self, "status_interval_s", 0.05, 3600.0)
        check_bool(self, "rerun")
        if not isinstance(self.ros2, DeviceRos2Config):
            raise SettingError("ros2", f"must be a DeviceRos2Config, got {type(self.ros2).__name__}")
        object.__setattr__(self, "ros2", self.ros2.resolved(self.name))

    def filter_settings(self, today: _dt.date) -> FilterSettings:
        """Defaults < the profile's values < the explicit filter keys; the location."""
        kwargs = dict(self.filter_overrides)
        if self.location is not None:
            kwargs["location"] = self.location.resolve(today)
        return profile_settings(self.filter_profile, **kwargs)

    def calibration_path(self, state_dir: Path) -> Path:
        return self.calibration_file if self.calibration_file is not None else state_dir / f"{self.name}.calibration.json"


@dataclass(frozen=True)
class ZenohConfig:
    """Zenoh session settings. With ``config_file`` the file is the base and only the keys
    given explicitly here are laid over it; without one the defaults below apply."""

    mode: str | None = None  # default "peer"
    listen: tuple[str, ...] | None = None  # default ["tcp/127.0.0.1:7447"]; a single string in the file is a list of one
    connect: tuple[str, ...] | None = None  # default []
    scouting: bool | None = None  # multicast scouting; default false
    config_file: Path | None = None
    json5: tuple[tuple[str, str], ...] = ()  # key -> JSON5 value, inserted last (a table of strings in the file)
    queue_size: int = 512  # per-device publication queue (drop-oldest)

    def __post_init__(self) -> None:
        check_choice(self, "mode", ZENOH_MODES, optional=True)
        for name in ("listen", "connect"):
            eps = getattr(self, name)
            if eps is None:
                continue
            if isinstance(eps, str) or not all(isinstance(ep, str) for ep in eps):
                raise SettingError(name, f"must be a list of strings, got {eps!r}")
            for ep in eps:
                if "/" not in ep:
                    raise SettingError(name, f"{ep!r} is not a Zenoh endpoint (proto/address:port)")
            object.__setattr__(self, name, tuple(eps))
        check_bool(self, "scouting", optional=True)
        if self.config_file is not None:
            object.__setattr__(self, "config_file", Path(self.config_file))
        for k, v in self.json5:
            if not isinstance(v, str):
                raise SettingError("json5", f"{k}: must be a string holding a JSON5 value "
                                            "(e.g. '[\"tls/...\"]', 'true', '\"text\"')")
        check_int(self, "queue_size", 1, 1_000_000)

    def effective(self) -> dict[str, Any]:
        """The values that will be inserted into the zenoh config (None: left as the file has it)."""
        if self.config_file is None:
            return {
                "mode": self.mode or "peer",
                "listen": list(self.listen if self.listen is not None else DEFAULT_ZENOH_LISTEN),
                "connect": list(self.connect or ()),
                "scouting": bool(self.scouting) if self.scouting is not None else False,
            }
        return {
            "mode": self.mode,
            "listen": list(self.listen) if self.listen is not None else None,
            "connect": list(self.connect) if self.connect is not None else None,
            "scouting": self.scouting,
        }


@dataclass(frozen=True)
class RerunConfig:
    spec: str | None = None  # None: off ("off" in the file); "save:FILE.rrd" | "connect[:URL]" | "spawn[:PORT]"
    app_id: str = "ahrsd"
    segment_mb: float = 32.0  # save: a new file each time the current one reaches this size
    keep_segments: int = 16  # save: files kept (the current one included)

    def __post_init__(self) -> None:
        if self.spec is not None:
            if not isinstance(self.spec, str):
                raise SettingError("spec", f"must be a string, got {self.spec!r}")
            s = self.spec.strip()
            kind = s.partition(":")[0]
            if s in ("", "off", "none"):
                object.__setattr__(self, "spec", None)
            elif kind in ("spawn", "connect") or (kind == "save" and len(s) > 5):
                object.__setattr__(self, "spec", s)  # the details are checked by service.rerun_sink.parse_spec at start
            else:
                raise SettingError("spec", f"{self.spec!r} is not a Rerun spec "
                                           "(off, save:FILE.rrd, connect[:URL], spawn[:PORT])")
        if not isinstance(self.app_id, str) or not self.app_id:
            raise SettingError("app_id", f"must be a non-empty string, got {self.app_id!r}")
        check_number(self, "segment_mb", 1.0, 100_000.0)
        check_int(self, "keep_segments", 1, 10_000)


@dataclass(frozen=True)
class CommandsConfig:
    enabled: bool = False

    def __post_init__(self) -> None:
        check_bool(self, "enabled")


@dataclass(frozen=True)
class Ros2QosConfig:
    """The QoS of the ROS 2 publishers (history keep-last). Only ``volatile`` durability:
    a late subscriber gets the next sample, which at sensor rates is milliseconds away."""

    reliability: str = "best_effort"
    depth: int = 10
    durability: str = "volatile"

    def __post_init__(self) -> None:
        check_choice(self, "reliability", ROS2_RELIABILITY)
        check_int(self, "depth", 1, 10_000)
        check_choice(self, "durability", ROS2_DURABILITY)


@dataclass(frozen=True)
class Ros2Config:
    """``[ros2]``: the daemon's output as ROS 2 topics over Zenoh (:mod:`service.ros2_sink`).

    ``mode``: ``rmw_zenoh`` (keys, liveliness tokens and attachments of rmw_zenoh, so ROS 2
    nodes with ``RMW_IMPLEMENTATION=rmw_zenoh_cpp`` see the topics), ``bridge`` (plain keys
    for zenoh-bridge-ros2dds) or ``both``. One ROS node, ``node_name`` in ``namespace``
    (empty: the root), holds every device's publishers.
    """

    enabled: bool = False
    mode: str = "rmw_zenoh"
    domain_id: int = 0
    node_name: str = "ahrsd"
    namespace: str = ""
    qos: Ros2QosConfig = field(default_factory=Ros2QosConfig)

    def __post_init__(self) -> None:
        check_bool(self, "enabled")
        check_choice(self, "mode", ROS2_MODES)
        check_int(self, "domain_id", 0, 232)
        if not isinstance(self.node_name, str):
            raise SettingError("node_name", f"must be a string, got {self.node_name!r}")
        try:
            validate_node_name(self.node_name)
        except ValueError as e:
            raise SettingError("node_name", str(e)) from None
        if not isinstance(self.namespace, str):
            raise SettingError("namespace", f"must be a string, got {self.namespace!r}")
        try:
            validate_namespace(self.namespace)
        except ValueError as e:
            raise SettingError("namespace", str(e)) from None
        if self.namespace == "/":
            object.__setattr__(self, "namespace", "")
        if not isinstance(self.qos, Ros2QosConfig):
            raise SettingError("qos", f"must be a Ros2QosConfig, got {type(self.qos).__name__}")


@dataclass(frozen=True)
class DaemonConfig:
    devices: tuple[DeviceConfig, ...]
    state_dir: Path  # in the file: default $STATE_DIRECTORY, $XDG_STATE_HOME/ahrsd, ~/.local/state/ahrsd
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    rerun: RerunConfig = field(default_factory=RerunConfig)
    commands: CommandsConfig = field(default_factory=CommandsConfig)
    ros2: Ros2Config = field(default_factory=Ros2Config)
    log_level: str = "info"
    source: str = field(default="<embedded default>", metadata=_NOT_IN_FILE)

    def __post_init__(self) -> None:
        check_choice(self, "log_level", LOG_LEVELS)
        object.__setattr__(self, "devices", tuple(self.devices))
        object.__setattr__(self, "state_dir", Path(self.state_dir))
        for name, cls in (("zenoh", ZenohConfig), ("rerun", RerunConfig), ("commands", CommandsConfig),
                          ("ros2", Ros2Config)):
            if not isinstance(getattr(self, name), cls):
                raise SettingError(name, f"must be a {cls.__name__}, got {type(getattr(self, name)).__name__}")


def default_state_dir(env: Mapping[str, str] | None = None) -> Path:
    """``$STATE_DIRECTORY`` (set by systemd's ``StateDirectory=``), else
    ``$XDG_STATE_HOME/ahrsd``, else ``~/.local/state/ahrsd``."""
    env = os.environ if env is None else env
    sd = (env.get("STATE_DIRECTORY") or "").split(":")[0]
    if sd and os.path.isabs(sd):
        return Path(sd)
    xdg = env.get("XDG_STATE_HOME")
    if xdg and os.path.isabs(xdg):
        return Path(xdg) / "ahrsd"
    home = env.get("HOME") or os.path.expanduser("~")
    return Path(home) / ".local" / "state" / "ahrsd"


# ---------------------------------------------------------------------------------------
# Locating keys in the TOML text
# ---------------------------------------------------------------------------------------
_HEADER_RE = re.compile(r"^\s*(\[\[?)\s*([^\]]+?)\s*(\]\]?)\s*(#.*)?$")


def _split_dotted(s: str) -> list[str]:
    return [p.strip().strip('"').strip("'") for p in s.split(".")]


class _LineFinder:
    """Finds the line of a key path such as ``devices[1].mounting.yaw_deg`` in TOML text.

    Scans headers (``[t]``, ``[[t]]``), counting array-of-table entries, then looks for
    ``key =`` (or a dotted key, or an inline table holding the key) in the matching section.
    Good enough for error messages; returns None when unsure.
    """

    def __init__(self, text: str | None):
        self.sections: list[tuple[tuple, int, int]] = []  # (path, first line, last line)
        if not text:
            return
        lines = text.splitlines()
        self.lines = lines
        counters: dict[tuple, int] = {}
        current: tuple = ()
        start = 1
        for i, raw in enumerate(lines, start=1):
            m = _HEADER_RE.match(raw)
            if not m or raw.lstrip().startswith("#"):
                continue
            self.sections.append((current, start, i - 1))
            parts = _split_dotted(m.group(2))
            is_array = m.group(1) == "[["
            path: list = []
            for j, p in enumerate(parts):
                path.append(p)
                key = tuple(path)
                last = j == len(parts) - 1
                if is_array and last:
                    counters[key] = counters.get(key, -1) + 1
                    path.append(counters[key])
                elif key in counters:
                    path.append(counters[key])
            current = tuple(path)
            start = i + 1
        self.sections.append((current, start, len(lines)))

    def find(self, path: tuple) -> int | None:
        if not self.sections:
            return None
        *table, last = path
        table = tuple(table)
        best = None
        for sec_path, a, b in self.sections:
            if sec_path == tuple(path) and a > 1:  # a table with a header of its own: the header's line
                return a - 1
            n = len(sec_path)
            if sec_path == table[:n] or (isinstance(last, int) and sec_path == tuple(path)):
                if best is None or len(sec_path) >= len(best[0]):
                    if isinstance(last, int) and sec_path == tuple(path):
                        return max(a - 1, 1)
                    rest = [str(p) for p in table[n:] if not isinstance(p, int)] + [str(last)]
                    line = self._search(a, b, rest)
                    if line is not None:
                        best = (sec_path, line)
        if best is not None:
            return best[1]
        # fall back: any line that assigns the last key
        if not isinstance(last, int):
            return self._search(1, len(self.lines), [str(last)], loose=True)
        return None

    def _search(self, a: int, b: int, rest: list[str], loose: bool = False) -> int | None:
        dotted = r"\s*\.\s*".join(re.escape(r) for r in rest)
        pat = re.compile(r"^\s*[\"']?" + dotted + r"[\"']?\s*=")
        for i in range(a, b + 1):
            if pat.match(self.lines[i - 1]):
                return i
        # inline table: first key of the path assigned, last key inside braces
        if len(rest) > 1:
            pat0 = re.compile(r"^\s*" + re.escape(rest[0]) + r"\s*=\s*\{")
            pat1 = re.compile(r"[{,]\s*[\"']?" + re.escape(rest[-1]) + r"[\"']?\s*=")
            for i in range(a, b + 1):
                line = self.lines[i - 1]
                if pat0.match(line) and pat1.search(line):
                    return i
        if loose:
            pat = re.compile(r"(^|[\s{,.])[\"']?" + re.escape(rest[-1]) + r"[\"']?\s*=")
            for i in range(a, b + 1):
                if pat.search(self.lines[i - 1]):
                    return i
        return None


def _fmt_path(path: tuple) -> str:
    out = ""
    for p in path:
        if isinstance(p, int):
            out += f"[{p}]"
        else:
            out += ("." if out else "") + p
    return out


# ---------------------------------------------------------------------------------------
# Decoding: the TOML document into the dataclasses (msgspec), errors to keys and lines
# ---------------------------------------------------------------------------------------
class _Ctx:
    def __init__(self, text: str | None, source: str):
        self.finder = _LineFinder(text)
        self.source = source

    def error(self, path: tuple, message: str, line_of: tuple | None = None) -> ConfigError:
        """``line_of``: the path whose line to name, when not ``path`` itself (a missing key:
        its table's header)."""
        return ConfigError(message, key=_fmt_path(path), line=self.finder.find(line_of or path), source=self.source)


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _file_keys(cls: type) -> tuple[str, ...]:
    """The keys a table of ``cls`` may hold in the file."""
    keys = tuple(f.name for f in dataclasses.fields(cls) if f.metadata.get("in_file", True))
    return keys + (("filter",) if cls is DeviceConfig else ())


def _table_class(tp: Any) -> tuple[type | None, bool]:
    """The dataclass a field's type holds, and whether it is an array of them."""
    if dataclasses.is_dataclass(tp):
        return tp, False
    args = [a for a in typing.get_args(tp) if a is not type(None) and a is not Ellipsis]
    if typing.get_origin(tp) is tuple and len(args) == 1 and dataclasses.is_dataclass(args[0]):
        return args[0], True
    if len(args) == 1 and dataclasses.is_dataclass(args[0]):  # X | None
        return args[0], False
    return None, False


def _check_keys(ctx: _Ctx, path: tuple, data: Any, cls: type) -> None:
    """Unknown keys, from the dataclasses' fields (msgspec ignores them for dataclasses)."""
    if not isinstance(data, dict):
        return  # msgspec names the wrong type
    known = _file_keys(cls)
    for key in data:
        if key not in known:
            raise ctx.error(path + (key,), f"unknown key (known here: {', '.join(sorted(known))})")
    hints = _hints(cls)
    for key, value in data.items():
        if key == "filter" and cls is DeviceConfig:
            continue
        sub, array = _table_class(hints[key])
        if sub is None:
            continue
        if array and isinstance(value, list):
            for i, item in enumerate(value):
                _check_keys(ctx, path + (key, i), item, sub)
        elif not array:
            _check_keys(ctx, path + (key,), value, sub)


def _dec_hook(tp: type, obj: Any) -> Any:
    if tp is Path and isinstance(obj, str):
        return Path(os.path.expanduser(obj))
    raise TypeError(f"must be {'a path (a string)' if tp is Path else tp.__name__}, got {_tname(obj)}")


_KIND = {"float": "a number", "int": "an integer", "bool": "true or false", "str": "a string", "array": "an array",
         "object": "a table"}
_EXPECTED_RE = re.compile(r"^Expected `([^`]+)`, got `([^`]+)`$")
_MISSING_RE = re.compile(r"^Object missing required field `([^`]+)`$")
_PATH_RE = re.compile(r"\.([^.\[]+)|\[(\d+)\]")
# held fields whose errors are about another key of the file
_FILE_PATH = {"filter_profile": ("filter", "profile"), "filter_overrides": ("filter",)}


def _convert(ctx: _Ctx, path: tuple, data: Any, tp: Any) -> Any:
    """``msgspec.convert`` with strict types (no bool for a number, no 1.5 or 2.0 for an
    integer), the dataclasses' ``__post_init__`` checks, and errors as ConfigError naming
    the key (its table path) and the line."""
    try:
        return msgspec.convert(data, tp, strict=True, dec_hook=_dec_hook)
    except msgspec.ValidationError as e:
        text, at, where = str(e).rpartition(" - at `")  # "<message> - at `$.devices[0].url`"
        if not at:  # the document itself
            text, where = str(e), "$`"
        sub: list = []
        for m in _PATH_RE.finditer(where.rstrip("`")[1:]):
            sub.append(m.group(1) if m.group(1) is not None else int(m.group(2)))
        full = path + tuple(sub)
        cause = e.__cause__
        if isinstance(cause, SettingError):  # a __post_init__ check: the field it names
            raise ctx.error(full + _FILE_PATH.get(cause.field, (cause.field,)), cause.message) from None
        if isinstance(cause, (TypeError, ValueError)):
            raise ctx.error(full, str(cause)) from None
        m = _MISSING_RE.match(text)
        if m:
            raise ctx.error(full + (m.group(1),), "is required", line_of=full) from None
        m = _EXPECTED_RE.match(text)
        if m:
            want = [_KIND.get(k, k) for k in m.group(1).split(" | ") if k != "null"]
            got = {"float": "a float", "int": "an integer", "str": "a string", "bool": "a boolean",
                   "array": "an array", "object": "a table"}.get(m.group(2), m.group(2))
            value: Any = data
            try:
                for k in sub:
                    value = value[k]
                shown = ("true" if value else "false") if isinstance(value, bool) else repr(value)
                got = f"{shown} ({got})" if isinstance(value, (int, float, str)) else got
            except (KeyError, IndexError, TypeError):
                pass
            raise ctx.error(full, f"must be {' or '.join(want)}, got {got}") from None
        raise ctx.error(full, text) from None


def _tname(v: Any) -> str:
    return {dict: "a table", list: "an array", str: "a string", bool: "a boolean", int: "an integer",
            float: "a float"}.get(type(v), type(v).__name__)


# The forms the file has that the dataclasses do not hold as such, turned into held form
# before decoding (and back by config_to_dict): "full", "today", "off" for None; a single
# endpoint string; the json5 table; the mounting's form; the [devices.filter] table.
def _file_device(ctx: _Ctx, path: tuple, d: Any, index: int) -> Any:
    if not isinstance(d, dict):
        return d  # msgspec names the wrong type
    d = dict(d)
    d.setdefault("name", f"imu{index}")
    if d.get("attitude_rate_hz") == "full":
        del d["attitude_rate_hz"]
    r2 = d.get("ros2")
    if isinstance(r2, dict) and r2.get("rate_hz") == "full":
        d["ros2"] = {k: v for k, v in r2.items() if k != "rate_hz"}
    m = d.get("mounting")
    if isinstance(m, dict) and "quat_wxyz" in m:
        d["mounting"] = {**m, "given_as": "quat"}
    loc = d.get("location")
    if isinstance(loc, dict) and "date" in loc:
        loc = dict(loc)
        raw = loc.pop("date")
        if isinstance(raw, _dt.datetime):
            loc["date"] = raw.date()
        elif isinstance(raw, _dt.date):
            loc["date"] = raw
        elif isinstance(raw, str):
            if raw.strip().lower() != "today":
                try:
                    loc["date"] = _dt.date.fromisoformat(raw.strip())
                except ValueError:
                    raise ctx.error(path + ("location", "date"),
                                    f"must be \"today\" or a date YYYY-MM-DD; got {raw!r}") from None
        else:
            raise ctx.error(path + ("location", "date"), f"must be \"today\" or a date YYYY-MM-DD, got {_tname(raw)}")
        d["location"] = loc
    if "filter" in d:
        d["filter_profile"], d["filter_overrides"] = _file_filter(ctx, path + ("filter",), d.pop("filter"))
    return d


def _file_filter(ctx: _Ctx, path: tuple, t: Any) -> tuple[str, list[list[Any]]]:
    """``[devices.filter]``: ``profile`` and FilterSettings fields, each typed and checked by
    FilterSettings itself (msgspec, then ``__post_init__``)."""
    if not isinstance(t, dict):
        raise ctx.error(path, f"must be a table, got {_tname(t)}")
    t = dict(t)
    profile = t.pop("profile", DEFAULT_PROFILE)
    if not isinstance(profile, str):
        raise ctx.error(path + ("profile",), f"must be a string, got {_tname(profile)}")
    known = setting_fields()
    for key in t:
        if key not in known:
            raise ctx.error(path + (key,), f"unknown filter setting (known: profile, {', '.join(sorted(known))})")
    checked = _convert(ctx, path, t, FilterSettings)
    return profile, [[k, getattr(checked, k)] for k in t]


def _file_zenoh(ctx: _Ctx, path: tuple, z: Any) -> Any:
    if not isinstance(z, dict):
        return z
    z = dict(z)
    for key in ("listen", "connect"):
        if isinstance(z.get(key), str):
            z[key] = [z[key]]
    if "json5" in z:
        j5 = z["json5"]
        if not isinstance(j5, dict):
            raise ctx.error(path + ("json5",), f"must be a table of strings, got {_tname(j5)}")
        for k, v in j5.items():
            if not isinstance(v, str):
                raise ctx.error(path + ("json5", k), "must be a string holding a JSON5 value "
                                                     "(e.g. '[\"tls/...\"]', 'true', '\"text\"')")
        z["json5"] = [[k, v] for k, v in j5.items()]
    return z


def _decode_devices(ctx: _Ctx, raw: Any) -> tuple[DeviceConfig, ...]:
    if not isinstance(raw, list):
        raise ctx.error(("devices",), "must be an array of tables ([[devices]])")
    for i, d in enumerate(raw):
        if not isinstance(d, dict):
            raise ctx.error(("devices", i), f"must be a table, got {_tname(d)}")
        _check_keys(ctx, ("devices", i), d, DeviceConfig)
    held = [_file_device(ctx, ("devices", i), d, i) for i, d in enumerate(raw)]
    devices = _convert(ctx, ("devices",), held, tuple[DeviceConfig, ...])
    _check_unique(ctx, devices)
    return devices


def parse_config(data: Mapping[str, Any], *, text: str | None = None, source: str = "<config>",
                 env: Mapping[str, str] | None = None, default_devices: bool = False) -> DaemonConfig:
    """Validate a parsed TOML document into a :class:`DaemonConfig`.

    ``text`` (the TOML source) lets errors name the line; ``default_devices`` supplies the
    simulated device when the document declares none (the embedded default only).
    """
    ctx = _Ctx(text, source)
    doc = dict(data)
    raw_devices = doc.pop("devices", None)
    _check_keys(ctx, (), doc, DaemonConfig)
    if raw_devices is not None:
        devices = _decode_devices(ctx, raw_devices)
    else:
        devices = ()
    if not devices:
        if not default_devices:
            raise ConfigError("no device configured: add a [[devices]] table with a url, or pass --device URL",
                              key="devices", source=source)
        devices = (DeviceConfig(name="imu0", url=DEFAULT_DEVICE_URL),)
    if "zenoh" in doc:
        doc["zenoh"] = _file_zenoh(ctx, ("zenoh",), doc["zenoh"])
    if "state_dir" not in doc or doc["state_dir"] == "":
        doc["state_dir"] = str(default_state_dir(env))
    doc["devices"] = []
    cfg = _convert(ctx, (), doc, DaemonConfig)
    return dataclasses.replace(cfg, devices=devices, source=source)


def _check_unique(ctx: _Ctx, devices: tuple[DeviceConfig, ...]) -> None:
    seen: dict[str, int] = {}
    prefixes: dict[str, int] = {}
    for i, d in enumerate(devices):
        if d.name in seen:
            raise ctx.error(("devices", i, "name"), f"device name {d.name!r} is used twice (also devices[{seen[d.name]}])")
        seen[d.name] = i
        if d.key_prefix in prefixes:
            raise ctx.error(("devices", i, "key_prefix"), f"key prefix {d.key_prefix!r} is used twice")
        prefixes[d.key_prefix] = i
    topics: dict[str, tuple[int, str]] = {}
    for i, d in enumerate(devices):
        for key in ("topic", "mag_topic"):
            t = getattr(d.ros2, key)
            if t in topics:
                j, other = topics[t]
                raise ctx.error(("devices", i, "ros2", key), f"ROS 2 topic {t!r} is used twice (also devices[{j}].ros2.{other})")
            topics[t] = (i, key)


def load_config(path: str | os.PathLike, env: Mapping[str, str] | None = None) -> DaemonConfig:
    """Read and validate a TOML file; raises :class:`ConfigError` on any problem."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"cannot read config file: {e}", source=str(p)) from None
    return loads_config(text, source=str(p), env=env)


def loads_config(text: str, source: str = "<config>", env: Mapping[str, str] | None = None) -> DaemonConfig:
    """A config file's text to a validated :class:`DaemonConfig`; raises
    :class:`ConfigError` (the only exception malformed content can raise)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        m = re.search(r"line (\d+)", str(e))
        raise ConfigError(f"invalid TOML: {e}", line=int(m.group(1)) if m else None, source=source) from None
    return parse_config(data, text=text, source=source, env=env)


def load_default_config(env: Mapping[str, str] | None = None) -> DaemonConfig:
    """The embedded default (``service/default.toml``): the simulated IMU, Zenoh on loopback."""
    text = resources.files("service").joinpath("default.toml").read_text(encoding="utf-8")
    return parse_config(tomllib.loads(text), text=text, source="<embedded default>", env=env, default_devices=True)


def _split_device_arg(arg: str) -> tuple[str | None, str]:
    """``NAME=URL`` or ``URL``: a name is what stands before '=' when it holds no ':'."""
    head, sep, rest = arg.partition("=")
    if sep and ":" not in head and "/" not in head and _NAME_RE.match(head):
        return head, rest
    return None, arg


def _replace(obj: Any, flag: str, **changes: Any) -> Any:
    """``dataclasses.replace`` with the type's checks; an error names the command-line flag."""
    try:
        return dataclasses.replace(obj, **changes)
    except SettingError as e:
        raise ConfigError(e.message, key=flag) from None


def apply_overrides(cfg: DaemonConfig, *, devices: list[str] | None = None, state_dir: str | None = None,
                    zenoh_listen: list[str] | None = None, zenoh_connect: list[str] | None = None,
                    rerun: str | None = None, log_level: str | None = None,
                    commands_enabled: bool | None = None) -> DaemonConfig:
    """Command-line overrides. ``devices`` (``URL`` or ``NAME=URL``) replaces the device list."""
    changes: dict[str, Any] = {}
    if devices:
        tables = []
        for arg in devices:
            name, url = _split_device_arg(arg)
            tables.append({"url": url, **({"name": name} if name else {})})
        changes["devices"] = _decode_devices(_Ctx(None, "--device"), tables)
    if state_dir is not None:
        changes["state_dir"] = Path(os.path.expanduser(state_dir))
    zc = cfg.zenoh
    if zenoh_listen is not None:
        zc = _replace(zc, "--zenoh-listen", listen=tuple(zenoh_listen))
    if zenoh_connect is not None:
        zc = _replace(zc, "--zenoh-connect", connect=tuple(zenoh_connect))
    if zc is not cfg.zenoh:
        changes["zenoh"] = zc
    if rerun is not None:
        changes["rerun"] = _replace(cfg.rerun, "--rerun", spec=rerun)
    if log_level is not None:
        _replace(cfg, "--log-level", log_level=log_level.lower())
        changes["log_level"] = log_level.lower()
    if commands_enabled is not None:
        changes["commands"] = CommandsConfig(enabled=commands_enabled)
    return dataclasses.replace(cfg, **changes) if changes else cfg


# ---------------------------------------------------------------------------------------
# Printing
# ---------------------------------------------------------------------------------------
def config_to_dict(cfg: DaemonConfig, redact: bool = False) -> dict[str, Any]:
    """The effective configuration as plain data; ``redact`` hides the values of the
    ``zenoh.json5`` passthrough (they may hold credentials) for the ``config`` queryable."""
    z = cfg.zenoh.effective()
    zen: dict[str, Any] = {k: v for k, v in z.items() if v is not None}
    if cfg.zenoh.config_file is not None:
        zen["config_file"] = str(cfg.zenoh.config_file)
    zen["queue_size"] = cfg.zenoh.queue_size
    if cfg.zenoh.json5:
        zen["json5"] = {k: ("<redacted>" if redact else v) for k, v in cfg.zenoh.json5}
    out: dict[str, Any] = {
        "log_level": cfg.log_level,
        "state_dir": str(cfg.state_dir),
        "zenoh": zen,
        "commands": {"enabled": cfg.commands.enabled},
    }
    out["rerun"] = {"spec": cfg.rerun.spec if cfg.rerun.spec is not None else "off", "app_id": cfg.rerun.app_id,
                    "segment_mb": cfg.rerun.segment_mb, "keep_segments": cfg.rerun.keep_segments}
    r2 = cfg.ros2
    out["ros2"] = {"enabled": r2.enabled, "mode": r2.mode, "domain_id": r2.domain_id, "node_name": r2.node_name,
                   "namespace": r2.namespace, "qos": {"reliability": r2.qos.reliability, "depth": r2.qos.depth,
                                                      "durability": r2.qos.durability}}
    out["devices"] = [device_to_dict(d, cfg.state_dir) for d in cfg.devices]
    return out


def device_to_dict(d: DeviceConfig, state_dir: Path) -> dict[str, Any]:
    dev: dict[str, Any] = {
        "name": d.name,
        "url": d.url,
        "key_prefix": d.key_prefix,
        "attitude_rate_hz": d.attitude_rate_hz if d.attitude_rate_hz is not None else "full",
        "publish_imu": d.publish_imu,
        "encoding": d.encoding,
        "calibration_file": str(d.calibration_path(state_dir)),
        "save_interval_s": d.save_interval_s,
        "status_interval_s": d.status_interval_s,
        "retry_delay_s": d.retry_delay_s,
        "retry_max_delay_s": d.retry_max_delay_s,
        "rerun": d.rerun,
        "ros2": {"topic": d.ros2.topic, "mag_topic": d.ros2.mag_topic, "frame_id": d.ros2.frame_id,
                 "rate_hz": d.ros2.rate_hz if d.ros2.rate_hz is not None else "full"},
    }
    if d.retry_max_attempts is not None:
        dev["retry_max_attempts"] = d.retry_max_attempts
    m = d.mounting
    if m.given_as == "euler":
        dev["mounting"] = {"yaw_deg": m.yaw_deg, "pitch_deg": m.pitch_deg, "roll_deg": m.roll_deg}
    elif m.given_as == "quat":
        dev["mounting"] = {"quat_wxyz": list(m.quat_wxyz)}
    if d.location is not None:
        loc = d.location
        dev["location"] = {"lat_deg": loc.lat_deg, "lon_deg": loc.lon_deg, "alt_m": loc.alt_m,
                           "date": loc.date.isoformat() if loc.date is not None else "today"}
    # an override of None (possible from Python only) has no TOML form: printed as absent
    dev["filter"] = {"profile": d.filter_profile, **{k: v for k, v in d.filter_overrides if v is not None}}
    return dev


def config_to_toml(cfg: DaemonConfig) -> str:
    """The effective configuration as TOML (written by tomli-w) that :func:`load_config`
    reads back into the same settings."""
    return f"# effective ahrsd configuration (from {cfg.source})\n" + tomli_w.dumps(config_to_dict(cfg))

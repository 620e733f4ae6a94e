"""The daemon's configuration: TOML in, validated frozen dataclasses out.

Everything is checked up front (:func:`parse_config`): an unknown key, a wrong type or an
out-of-range value raises :class:`ConfigError`, whose message names the key and the line of
the file it sits on, and the daemon exits with code 2 before anything is opened.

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
import os
import re
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

from ahrs.profiles import DEFAULT_PROFILE, check_setting, get_profile, profile_settings, setting_fields
from ahrs.quat import euler_deg_to_quat, quat_normalize
from ahrs.types import FilterSettings, Location

__all__ = [
    "ConfigError",
    "MountingConfig",
    "LocationConfig",
    "DeviceConfig",
    "ZenohConfig",
    "RerunConfig",
    "CommandsConfig",
    "DaemonConfig",
    "DEFAULT_DEVICE_URL",
    "DEFAULT_ZENOH_LISTEN",
    "default_state_dir",
    "load_config",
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
_NAME_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}$")
_KEY_CHUNK_RE = re.compile(r"^[^*$?#/]+$")
_FILTER_FIELDS = {f.name: f for f in dataclasses.fields(FilterSettings) if f.name in setting_fields()}


class ConfigError(ValueError):
    """A configuration problem; ``str()`` names the key and, when known, the file line."""

    def __init__(self, message: str, key: str | None = None, line: int | None = None, source: str | None = None):
        self.message = message
        self.key = key
        self.line = line
        self.source = source
        where = ""
        if source is not None and line is not None:
            where = f"{source}:{line}: "
        elif source is not None:
            where = f"{source}: "
        elif line is not None:
            where = f"line {line}: "
        keypart = f"key '{key}': " if key else ""
        super().__init__(f"{where}{keypart}{message}")


# ---------------------------------------------------------------------------------------
# The dataclasses
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class MountingConfig:
    """How the sensor is mounted: the rotation from the sensor frame to the body frame.

    ``quat_wxyz`` rotates sensor vectors into the body: ``v_body = R(q) v_sensor``. Given
    as yaw/pitch/roll it is the sensor's orientation in the body frame (ZYX aerospace
    sequence, as VectorNav's reference frame rotation). Applied to the filter's output (see
    :mod:`service.device_worker`), so the magnetometer calibration stays in the sensor
    frame, matching the device's registers and calibration files.
    """

    quat_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    given_as: str = "identity"  # "identity" | "euler" | "quat": only for printing
    yaw_deg: float | None = None
    pitch_deg: float | None = None
    roll_deg: float | None = None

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
    date: _dt.date | None = None  # None: the day the daemon starts

    def resolve(self, today: _dt.date) -> Location:
        return Location(self.lat_deg, self.lon_deg, self.alt_m, self.date if self.date is not None else today)


@dataclass(frozen=True)
class DeviceConfig:
    """One device: where it is, what to publish, how to mount, tune and calibrate it."""

    name: str
    url: str
    key_prefix: str
    attitude_rate_hz: float | None = None  # None: every filter step
    publish_imu: bool = False
    encoding: str = "json"
    calibration_file: Path | None = None  # None: <state_dir>/<name>.calibration.json
    mounting: MountingConfig = field(default_factory=MountingConfig)
    location: LocationConfig | None = None
    filter_profile: str = DEFAULT_PROFILE  # a name in ahrs.profiles.PROFILES
    filter_overrides: tuple[tuple[str, Any], ...] = ()  # explicit keys, over the profile's values
    save_interval_s: float = 60.0
    retry_delay_s: float = 1.0
    retry_max_delay_s: float = 30.0
    retry_max_attempts: int | None = None  # None: retry forever
    status_interval_s: float = 1.0
    rerun: bool = True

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
    listen: tuple[str, ...] | None = None  # default ["tcp/127.0.0.1:7447"]
    connect: tuple[str, ...] | None = None  # default []
    scouting: bool | None = None  # multicast scouting; default false
    config_file: Path | None = None
    json5: tuple[tuple[str, str], ...] = ()  # key -> JSON5 value, inserted last
    queue_size: int = 512  # per-device publication queue (drop-oldest)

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
    spec: str | None = None  # None: off; "save:FILE.rrd" | "connect:URL" | "spawn"
    app_id: str = "ahrsd"


@dataclass(frozen=True)
class CommandsConfig:
    enabled: bool = False


@dataclass(frozen=True)
class DaemonConfig:
    devices: tuple[DeviceConfig, ...]
    state_dir: Path
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    rerun: RerunConfig = field(default_factory=RerunConfig)
    commands: CommandsConfig = field(default_factory=CommandsConfig)
    log_level: str = "info"
    source: str = "<embedded default>"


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
# Parsing
# ---------------------------------------------------------------------------------------
class _Ctx:
    def __init__(self, text: str | None, source: str):
        self.finder = _LineFinder(text)
        self.source = source

    def error(self, path: tuple, message: str) -> ConfigError:
        return ConfigError(message, key=_fmt_path(path), line=self.finder.find(path), source=self.source)


class _Table:
    """A TOML table being consumed: every key must be taken, leftovers are unknown keys."""

    def __init__(self, ctx: _Ctx, path: tuple, data: Any):
        if not isinstance(data, dict):
            raise ctx.error(path, f"must be a table, got {_tname(data)}")
        self.ctx, self.path, self.data, self.taken = ctx, path, data, set()

    def has(self, key: str) -> bool:
        return key in self.data

    def err(self, key: str, message: str) -> ConfigError:
        return self.ctx.error(self.path + (key,), message)

    def raw(self, key: str) -> Any:
        self.taken.add(key)
        return self.data.get(key)

    def get(self, key: str, kind: str, default: Any = None, *, lo: float | None = None, hi: float | None = None,
            lo_open: bool = False, choices: tuple[str, ...] | None = None) -> Any:
        self.taken.add(key)
        if key not in self.data:
            return default
        v = self.data[key]
        if kind == "str":
            if not isinstance(v, str):
                raise self.err(key, f"must be a string, got {_tname(v)}")
            if choices is not None and v not in choices:
                raise self.err(key, f"must be one of {', '.join(choices)}; got {v!r}")
            return v
        if kind == "bool":
            if not isinstance(v, bool):
                raise self.err(key, f"must be true or false, got {_tname(v)}")
            return v
        if kind == "int":
            if isinstance(v, bool) or not isinstance(v, int):
                raise self.err(key, f"must be an integer, got {_tname(v)}")
        elif kind == "float":
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise self.err(key, f"must be a number, got {_tname(v)}")
            v = float(v)
            if not math.isfinite(v):
                raise self.err(key, f"must be finite, got {v}")
        else:  # pragma: no cover - programming error
            raise TypeError(kind)
        if lo is not None and (v < lo or (lo_open and v <= lo)):
            raise self.err(key, f"must be {'>' if lo_open else '>='} {lo}; got {v}")
        if hi is not None and v > hi:
            raise self.err(key, f"must be <= {hi}; got {v}")
        return v

    def str_list(self, key: str, default: Any = None) -> tuple[str, ...] | None:
        self.taken.add(key)
        if key not in self.data:
            return default
        v = self.data[key]
        if isinstance(v, str):
            v = [v]
        if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
            raise self.err(key, f"must be a list of strings, got {_tname(v)}")
        return tuple(v)

    def sub(self, key: str) -> "_Table | None":
        self.taken.add(key)
        if key not in self.data:
            return None
        return _Table(self.ctx, self.path + (key,), self.data[key])

    def finish(self) -> None:
        extra = [k for k in self.data if k not in self.taken]
        if extra:
            k = extra[0]
            known = ", ".join(sorted(self.taken))
            raise self.err(k, f"unknown key (known here: {known})")


def _tname(v: Any) -> str:
    return {dict: "a table", list: "an array", str: "a string", bool: "a boolean", int: "an integer",
            float: "a float"}.get(type(v), type(v).__name__)


def _parse_mounting(t: _Table | None) -> MountingConfig:
    if t is None:
        return MountingConfig()
    euler_keys = [k for k in ("yaw_deg", "pitch_deg", "roll_deg") if t.has(k)]
    if t.has("quat_wxyz") and euler_keys:
        raise t.err("quat_wxyz", "give the mounting either as quat_wxyz or as yaw_deg/pitch_deg/roll_deg, not both")
    if t.has("quat_wxyz"):
        q = t.raw("quat_wxyz")
        if not (isinstance(q, list) and len(q) == 4 and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in q)):
            raise t.err("quat_wxyz", "must be 4 numbers [w, x, y, z]")
        n = math.sqrt(sum(float(x) ** 2 for x in q))
        if not math.isfinite(n) or abs(n - 1.0) > 1e-3:
            raise t.err("quat_wxyz", f"must be a unit quaternion (norm {n:.6g})")
        t.finish()
        qn = quat_normalize([float(x) for x in q])
        return MountingConfig(tuple(float(x) for x in qn), given_as="quat")
    yaw = t.get("yaw_deg", "float", 0.0, lo=-360.0, hi=360.0)
    pitch = t.get("pitch_deg", "float", 0.0, lo=-90.0, hi=90.0)
    roll = t.get("roll_deg", "float", 0.0, lo=-360.0, hi=360.0)
    t.finish()
    if not euler_keys:
        return MountingConfig()
    q = euler_deg_to_quat(yaw, pitch, roll)
    return MountingConfig(tuple(float(x) for x in q), given_as="euler", yaw_deg=yaw, pitch_deg=pitch, roll_deg=roll)


def _parse_location(t: _Table | None) -> LocationConfig | None:
    if t is None:
        return None
    for k in ("lat_deg", "lon_deg"):
        if not t.has(k):
            raise t.ctx.error(t.path + (k,), "is required in a location table")
    lat = t.get("lat_deg", "float", lo=-90.0, hi=90.0)
    lon = t.get("lon_deg", "float", lo=-180.0, hi=360.0)
    alt = t.get("alt_m", "float", 0.0, lo=-10_000.0, hi=1_000_000.0)
    date: _dt.date | None = None
    if t.has("date"):
        raw = t.raw("date")
        if isinstance(raw, _dt.datetime):
            date = raw.date()
        elif isinstance(raw, _dt.date):
            date = raw
        elif isinstance(raw, str):
            if raw.strip().lower() != "today":
                try:
                    date = _dt.date.fromisoformat(raw.strip())
                except ValueError:
                    raise t.err("date", f"must be \"today\" or a date YYYY-MM-DD; got {raw!r}") from None
        else:
            raise t.err("date", f"must be \"today\" or a date YYYY-MM-DD, got {_tname(raw)}")
        if date is not None and not 2000 <= date.year <= 2100:
            raise t.err("date", f"year {date.year} outside the World Magnetic Model's reach")
    t.finish()
    return LocationConfig(lat, lon, alt, date)


def _parse_filter(t: _Table | None) -> tuple[str, tuple[tuple[str, Any], ...]]:
    """``[devices.filter]``: ``profile`` (a name in :data:`ahrs.profiles.PROFILES`) and any
    FilterSettings field, typed from the field and range-checked by
    :func:`ahrs.profiles.check_setting`."""
    if t is None:
        return DEFAULT_PROFILE, ()
    profile = t.get("profile", "str", DEFAULT_PROFILE)
    try:
        get_profile(profile)
    except ValueError as e:
        raise t.err("profile", str(e)) from None
    out = []
    defaults = FilterSettings()
    for key in list(t.data):
        if key == "profile":
            continue
        if key not in _FILTER_FIELDS:
            raise t.err(key, f"unknown filter setting (known: profile, {', '.join(sorted(_FILTER_FIELDS))})")
        default = getattr(defaults, key)
        if isinstance(default, bool):
            v = t.get(key, "bool")
        elif isinstance(default, int):
            v = t.get(key, "int")
        else:
            v = t.get(key, "float")
        try:
            v = check_setting(key, v)
        except ValueError as e:
            raise t.err(key, str(e).removeprefix(f"{key}: ")) from None
        out.append((key, v))
    t.finish()
    try:
        profile_settings(profile, **dict(out))
    except (TypeError, ValueError) as e:  # the dataclass's own checks, if any
        raise t.ctx.error(t.path, str(e)) from None
    return profile, tuple(out)


def _parse_device(t: _Table, index: int) -> DeviceConfig:
    name = t.get("name", "str", f"imu{index}")
    if not _NAME_RE.match(name):
        raise t.err("name", f"{name!r} is not a valid device name (letters, digits, _ . -; at most 64)")
    url = t.get("url", "str", None)
    if url is None:
        raise t.ctx.error(t.path + ("url",), "is required for every device")
    if "://" not in url:
        raise t.err("url", f"{url!r} is not a device URL (scheme://...)")
    prefix = t.get("key_prefix", "str", f"ahrs/{name}")
    if not prefix or prefix.startswith("/") or prefix.endswith("/") or "//" in prefix or not all(
        _KEY_CHUNK_RE.match(c) for c in prefix.split("/")
    ):
        raise t.err("key_prefix", f"{prefix!r} is not a Zenoh key prefix (no wildcards, no leading/trailing '/')")
    rate = None
    if t.has("attitude_rate_hz"):
        raw = t.data["attitude_rate_hz"]
        if raw == "full":
            t.taken.add("attitude_rate_hz")
        else:
            rate = t.get("attitude_rate_hz", "float", lo=0.0, lo_open=True, hi=10_000.0)
    publish_imu = t.get("publish_imu", "bool", False)
    encoding = t.get("encoding", "str", "json", choices=ENCODINGS)
    cal_file = t.get("calibration_file", "str", None)
    mounting = _parse_mounting(t.sub("mounting"))
    location = _parse_location(t.sub("location"))
    profile, overrides = _parse_filter(t.sub("filter"))
    save_interval = t.get("save_interval_s", "float", 60.0, lo=1.0, hi=86_400.0)
    retry_delay = t.get("retry_delay_s", "float", 1.0, lo=0.05, hi=3600.0)
    retry_max_delay = t.get("retry_max_delay_s", "float", 30.0, lo=0.05, hi=3600.0)
    retry_max = t.get("retry_max_attempts", "int", None, lo=1, hi=10**9)
    status_interval = t.get("status_interval_s", "float", 1.0, lo=0.05, hi=3600.0)
    rerun = t.get("rerun", "bool", True)
    t.finish()
    if retry_max_delay < retry_delay:
        raise t.err("retry_max_delay_s", f"must be >= retry_delay_s ({retry_delay})")
    return DeviceConfig(
        name=name, url=url, key_prefix=prefix, attitude_rate_hz=rate, publish_imu=publish_imu, encoding=encoding,
        calibration_file=Path(os.path.expanduser(cal_file)) if cal_file else None, mounting=mounting,
        location=location, filter_profile=profile, filter_overrides=overrides, save_interval_s=save_interval, retry_delay_s=retry_delay,
        retry_max_delay_s=retry_max_delay, retry_max_attempts=retry_max, status_interval_s=status_interval, rerun=rerun,
    )


def _parse_zenoh(t: _Table | None) -> ZenohConfig:
    if t is None:
        return ZenohConfig()
    mode = t.get("mode", "str", None, choices=ZENOH_MODES)
    listen = t.str_list("listen")
    connect = t.str_list("connect")
    scouting = t.get("scouting", "bool", None)
    cfg_file = t.get("config_file", "str", None)
    queue = t.get("queue_size", "int", 512, lo=1, hi=1_000_000)
    j5 = t.sub("json5")
    pairs: list[tuple[str, str]] = []
    if j5 is not None:
        for k in list(j5.data):
            v = j5.raw(k)
            if not isinstance(v, str):
                raise j5.err(k, "must be a string holding a JSON5 value (e.g. '[\"tls/...\"]', 'true', '\"text\"')")
            pairs.append((k, v))
        j5.finish()
    t.finish()
    for key, eps in (("listen", listen), ("connect", connect)):
        for ep in eps or ():
            if "/" not in ep:
                raise t.err(key, f"{ep!r} is not a Zenoh endpoint (proto/address:port)")
    return ZenohConfig(mode=mode, listen=listen, connect=connect, scouting=scouting,
                       config_file=Path(os.path.expanduser(cfg_file)) if cfg_file else None,
                       json5=tuple(pairs), queue_size=queue)


def _check_rerun_spec(spec: str) -> str | None:
    s = spec.strip()
    if s in ("", "off", "none"):
        return None
    kind = s.partition(":")[0]
    if kind in ("spawn", "connect") or (kind == "save" and len(s) > 5):
        return s  # the details are checked by service.rerun_sink.parse_spec at start
    raise ValueError(f"{spec!r} is not a Rerun spec (off, save:FILE.rrd, connect[:URL], spawn[:PORT])")


def parse_config(data: Mapping[str, Any], *, text: str | None = None, source: str = "<config>",
                 env: Mapping[str, str] | None = None, default_devices: bool = False) -> DaemonConfig:
    """Validate a parsed TOML document into a :class:`DaemonConfig`.

    ``text`` (the TOML source) lets errors name the line; ``default_devices`` supplies the
    simulated device when the document declares none (the embedded default only).
    """
    ctx = _Ctx(text, source)
    top = _Table(ctx, (), dict(data))
    log_level = top.get("log_level", "str", "info", choices=LOG_LEVELS)
    state_dir_raw = top.get("state_dir", "str", None)
    state_dir = Path(os.path.expanduser(state_dir_raw)) if state_dir_raw else default_state_dir(env)
    zen = _parse_zenoh(top.sub("zenoh"))
    rr = top.sub("rerun")
    rerun = RerunConfig()
    if rr is not None:
        spec = rr.get("spec", "str", None)
        app_id = rr.get("app_id", "str", "ahrsd")
        rr.finish()
        try:
            spec = _check_rerun_spec(spec) if spec is not None else None
        except ValueError as e:
            raise rr.err("spec", str(e)) from None
        rerun = RerunConfig(spec, app_id)
    cm = top.sub("commands")
    commands = CommandsConfig()
    if cm is not None:
        commands = CommandsConfig(enabled=cm.get("enabled", "bool", False))
        cm.finish()
    devices: list[DeviceConfig] = []
    raw_devices = top.raw("devices")
    if raw_devices is not None:
        if not isinstance(raw_devices, list):
            raise ctx.error(("devices",), "must be an array of tables ([[devices]])")
        for i, d in enumerate(raw_devices):
            devices.append(_parse_device(_Table(ctx, ("devices", i), d), i))
    top.finish()
    if not devices:
        if default_devices:
            devices = [DeviceConfig(name="imu0", url=DEFAULT_DEVICE_URL, key_prefix="ahrs/imu0")]
        else:
            raise ConfigError("no device configured: add a [[devices]] table with a url, or pass --device URL",
                              key="devices", source=source)
    _check_unique(ctx, devices)
    return DaemonConfig(devices=tuple(devices), state_dir=state_dir, zenoh=zen, rerun=rerun, commands=commands,
                        log_level=log_level, source=source)


def _check_unique(ctx: _Ctx, devices: list[DeviceConfig]) -> None:
    seen: dict[str, int] = {}
    prefixes: dict[str, int] = {}
    for i, d in enumerate(devices):
        if d.name in seen:
            raise ctx.error(("devices", i, "name"), f"device name {d.name!r} is used twice (also devices[{seen[d.name]}])")
        seen[d.name] = i
        if d.key_prefix in prefixes:
            raise ctx.error(("devices", i, "key_prefix"), f"key prefix {d.key_prefix!r} is used twice")
        prefixes[d.key_prefix] = i


def load_config(path: str | os.PathLike, env: Mapping[str, str] | None = None) -> DaemonConfig:
    """Read and validate a TOML file; raises :class:`ConfigError` on any problem."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"cannot read config file: {e}", source=str(p)) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        m = re.search(r"line (\d+)", str(e))
        raise ConfigError(f"invalid TOML: {e}", line=int(m.group(1)) if m else None, source=str(p)) from None
    return parse_config(data, text=text, source=str(p), env=env)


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


def apply_overrides(cfg: DaemonConfig, *, devices: list[str] | None = None, state_dir: str | None = None,
                    zenoh_listen: list[str] | None = None, zenoh_connect: list[str] | None = None,
                    rerun: str | None = None, log_level: str | None = None,
                    commands_enabled: bool | None = None) -> DaemonConfig:
    """Command-line overrides. ``devices`` (``URL`` or ``NAME=URL``) replaces the device list."""
    changes: dict[str, Any] = {}
    if devices:
        devs = []
        for i, arg in enumerate(devices):
            name, url = _split_device_arg(arg)
            table = {"url": url}
            if name:
                table["name"] = name
            ctx = _Ctx(None, "--device")
            devs.append(_parse_device(_Table(ctx, ("devices", i), table), i))
        _check_unique(_Ctx(None, "--device"), devs)
        changes["devices"] = tuple(devs)
    if state_dir is not None:
        changes["state_dir"] = Path(os.path.expanduser(state_dir))
    if zenoh_listen is not None or zenoh_connect is not None:
        zc = cfg.zenoh
        if zenoh_listen is not None:
            for ep in zenoh_listen:
                if "/" not in ep:
                    raise ConfigError(f"{ep!r} is not a Zenoh endpoint (proto/address:port)", key="--zenoh-listen")
            zc = dataclasses.replace(zc, listen=tuple(zenoh_listen))
        if zenoh_connect is not None:
            for ep in zenoh_connect:
                if "/" not in ep:
                    raise ConfigError(f"{ep!r} is not a Zenoh endpoint (proto/address:port)", key="--zenoh-connect")
            zc = dataclasses.replace(zc, connect=tuple(zenoh_connect))
        changes["zenoh"] = zc
    if rerun is not None:
        try:
            changes["rerun"] = dataclasses.replace(cfg.rerun, spec=_check_rerun_spec(rerun))
        except ValueError as e:
            raise ConfigError(str(e), key="--rerun") from None
    if log_level is not None:
        if log_level.lower() not in LOG_LEVELS:
            raise ConfigError(f"must be one of {', '.join(LOG_LEVELS)}; got {log_level!r}", key="--log-level")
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
    out["rerun"] = {"spec": cfg.rerun.spec if cfg.rerun.spec is not None else "off", "app_id": cfg.rerun.app_id}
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
    dev["filter"] = {"profile": d.filter_profile, **dict(d.filter_overrides)}
    return dev


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot print {type(v).__name__} as TOML")


def _toml_key(k: str) -> str:
    return k if re.match(r"^[A-Za-z0-9_-]+$", k) else _toml_value(k)


def config_to_toml(cfg: DaemonConfig) -> str:
    """The effective configuration as TOML that :func:`load_config` reads back."""
    d = config_to_dict(cfg)
    lines = [f"# effective ahrsd configuration (from {cfg.source})"]

    def table(header: str | None, data: dict[str, Any]) -> None:
        scalars = {k: v for k, v in data.items() if not isinstance(v, dict)}
        subs = {k: v for k, v in data.items() if isinstance(v, dict)}
        if header is not None:
            lines.append("")
            lines.append(header)
        for k, v in scalars.items():
            lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
        for k, v in subs.items():
            name = header.strip("[]") if header else ""
            table(f"[{name + '.' if name else ''}{_toml_key(k)}]", v)

    devices = d.pop("devices")
    table(None, d)
    for dev in devices:
        scalars = {k: v for k, v in dev.items() if not isinstance(v, dict)}
        subs = {k: v for k, v in dev.items() if isinstance(v, dict)}
        lines.append("")
        lines.append("[[devices]]")
        for k, v in scalars.items():
            lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
        for k, v in subs.items():
            lines.append("")
            lines.append(f"[devices.{k}]")
            for kk, vv in v.items():
                lines.append(f"{_toml_key(kk)} = {_toml_value(vv)}")
    return "\n".join(lines) + "\n"

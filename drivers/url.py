"""Device URLs: one string names a device, in the config file and on the command line.

Syntax::

    PROTOCOL:///absolute/device/path[?key=value&...]     a local serial port
    PROTOCOL+TRANSPORT://host:port[?...]                 pyserial transport (socket, rfc2217, loop)
    PROTOCOL:PYSERIAL-URL[?...]                          any pyserial URL, e.g. vn100:loop://
    sim://[?...]                                         the simulator
    file://path/to/recording.csv[?...]                   a recording (relative or /absolute)

``PROTOCOL`` is ``vn100`` (ASCII), ``vn100+binary`` or ``csv+serial``.  Paths may be
percent-encoded (``%20`` for a space).  The query keys of each scheme are in
:data:`PARAMS`; an unknown scheme, transport or key, or a bad value, raises
:class:`~drivers.base.DeviceUrlError` with what is accepted.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Callable
from urllib.parse import unquote

from drivers.base import DeviceUrlError

__all__ = ["DeviceSpec", "parse_device_url", "PARAMS", "SERIAL_PROTOCOLS", "TRANSPORTS", "EXAMPLES"]

SERIAL_PROTOCOLS = ("vn100", "vn100+binary", "csv+serial")
_ALIASES = {"vn100+ascii": "vn100"}
TRANSPORTS = ("socket", "rfc2217", "loop")  # usable as PROTOCOL+TRANSPORT://
_NESTED_OK = ("socket", "rfc2217", "loop", "hwgrep", "spy", "alt")  # usable as PROTOCOL:TRANSPORT://

VN_BAUDS = (9600, 19200, 38400, 57600, 115200, 128000, 230400, 460800, 921600)

EXAMPLES = (
    "vn100:///dev/ttyUSB0?baud=115200&rate=200&output=imu",
    "vn100+binary:///dev/ttyUSB0?baud=921600",
    "csv+serial:///dev/ttyACM0?baud=115200&columns=t,gx,gy,gz,ax,ay,az,mx,my,mz",
    "sim://?rate=200&seed=1&scenario=mixed&hard_iron=10,-5,3&realtime=1",
    "file://recording.csv?realtime=1",
    "vn100+socket://127.0.0.1:5000",
    "vn100:loop://",
)


@dataclass(frozen=True)
class DeviceSpec:
    """A parsed device URL.

    Attributes:
        url: the URL as given.
        kind: ``vn100``, ``vn100+binary``, ``csv+serial``, ``sim`` or ``file``.
        port: what pyserial opens (path or pyserial URL); for ``file``, the file path;
            None for ``sim``.
        params: the query values, parsed and validated (see :data:`PARAMS`).
    """

    url: str
    kind: str
    port: str | None
    params: dict[str, object]


# -- value parsers ------------------------------------------------------------------------
def _int(lo: int, hi: int) -> Callable[[str], int]:
    def p(v: str) -> int:
        try:
            x = int(v)
        except ValueError:
            raise ValueError(f"not an integer: {v!r}") from None
        if not lo <= x <= hi:
            raise ValueError(f"{x} outside [{lo}, {hi}]")
        return x

    return p


def _float(lo: float, hi: float, lo_open: bool = False) -> Callable[[str], float]:
    def p(v: str) -> float:
        try:
            x = float(v)
        except ValueError:
            raise ValueError(f"not a number: {v!r}") from None
        if not math.isfinite(x) or x < lo or x > hi or (lo_open and x == lo):
            raise ValueError(f"{v} outside {'(' if lo_open else '['}{lo:g}, {hi:g}]")
        return x

    return p


def _choice(options: tuple) -> Callable[[str], object]:
    def p(v: str) -> object:
        for o in options:
            if v == str(o):
                return o
        raise ValueError(f"{v!r} is not one of {', '.join(str(o) for o in options)}")

    return p


def _bool(v: str) -> bool:
    t = v.strip().lower()
    if t in ("1", "true", "yes", "on"):
        return True
    if t in ("0", "false", "no", "off"):
        return False
    raise ValueError(f"{v!r} is not a boolean (1/0, true/false, yes/no)")


def _floats(n: int) -> Callable[[str], tuple[float, ...]]:
    def p(v: str) -> tuple[float, ...]:
        parts = [x for x in v.split(",")]
        if len(parts) != n:
            raise ValueError(f"expected {n} comma-separated numbers, got {len(parts)}")
        out = []
        for x in parts:
            try:
                f = float(x)
            except ValueError:
                raise ValueError(f"not a number: {x!r}") from None
            if not math.isfinite(f):
                raise ValueError(f"not finite: {x!r}")
            out.append(f)
        return tuple(out)

    return p


def _columns(v: str) -> tuple[str, ...]:
    from drivers.csv_serial import parse_columns

    return parse_columns(v)


def _vn_rate(v: str) -> int:
    from drivers.vn100_ascii import ASCII_RATES_HZ

    return _choice(ASCII_RATES_HZ)(v)  # type: ignore[return-value]


def _vn_binary_rate(v: str) -> int:
    x = _int(1, 800)(v)
    if 800 % x:
        raise ValueError(f"{x} Hz is not 800 Hz / an integer divisor (e.g. 800, 400, 200, 100, 50, 40, 25, 20, 10)")
    return x


def _scenario(v: str) -> str:
    from drivers.sim import SCENARIOS

    return _choice(tuple(SCENARIOS))(v)  # type: ignore[return-value]


# name -> (parser, help)
_VN_COMMON = {
    "baud": (_choice(VN_BAUDS), "baud rate of the port (default 115200)"),
    "timeout": (_float(0.05, 30.0), "command reply timeout, s (default 1)"),
    "checksum": (_choice(("8", "16", "none")), "checksum appended to commands: 8-bit XOR, 16-bit CRC or none (default 8)"),
}
PARAMS: dict[str, dict[str, tuple[Callable[[str], object], str]]] = {
    "vn100": {
        **_VN_COMMON,
        "rate": (_vn_rate, "configure the ASCII output rate, Hz (register 7): 1 2 4 5 10 20 25 40 50 100 200"),
        "output": (_choice(("imu", "ymr", "qmr", "mar")), "configure the ASCII output (register 6): imu (VNIMU, "
                   "uncompensated, recommended), ymr, qmr, mar"),
    },
    "vn100+binary": {
        **_VN_COMMON,
        "rate": (_vn_binary_rate, "configure the binary output rate, Hz: 800 / divisor"),
        "output": (_choice(("imu", "imu_quat")), "configure binary output 1 (register 75): imu (TimeStartup, "
                   "uncompensated mag/accel/gyro, temperature, pressure) or imu_quat (+ quaternion)"),
    },
    "csv+serial": {
        "baud": (_int(50, 4_000_000), "baud rate (default 115200)"),
        "columns": (_columns, "column names in order, e.g. t,gx,gy,gz,ax,ay,az,mx,my,mz[,temp,pres,_]"),
        "rate": (_float(0.0, 100_000.0, lo_open=True), "nominal sample rate, Hz (time-gap detection only)"),
    },
    "sim": {
        "rate": (_float(1.0, 10_000.0), "sample rate, Hz (default 200)"),
        "mag_rate": (_float(0.0, 10_000.0, lo_open=True), "magnetometer rate, Hz (default: every sample)"),
        "seed": (_int(0, 2**63 - 1), "random seed (default 1)"),
        "scenario": (_scenario, "motion scenario (default mixed)"),
        "hard_iron": (_floats(3), "hard-iron offset b, uT, as bx,by,bz"),
        "soft_iron": (_floats(9), "soft-iron matrix C of M = C (H - b), 9 numbers row-major, symmetric positive definite"),
        "field": (_float(0.0, 1000.0, lo_open=True), "Earth field strength, uT (default 50)"),
        "dip": (_float(-90.0, 90.0), "inclination, deg (default 66)"),
        "declination": (_float(-180.0, 180.0), "declination, deg (default 0)"),
        "temp": (_float(-100.0, 200.0), "start temperature, deg C (default 25)"),
        "noise": (_bool, "sensor noise on/off (default 1)"),
        "realism": (_bool, "real-sensor errors on/off (default 0): SimSettings.with_realism(), i.e. scale/misalignment, "
                    "bias instability, 10 ms magnetometer delay at half rate (unless mag_rate is given), quantisation, "
                    "room field, light vibration"),
        "realtime": (_bool, "pace samples in real time (default 1)"),
        "duration": (_float(0.0, 1e9, lo_open=True), "end of data after this many simulated seconds (default: never)"),
    },
    "file": {
        "realtime": (_bool, "pace by the recorded timestamps (default 0: as fast as possible)"),
        "speed": (_float(0.0, 1000.0, lo_open=True), "playback speed factor with realtime=1 (default 1)"),
    },
}

_SCHEME_RE = re.compile(r"^([A-Za-z][A-Za-z0-9+.\-]*):(.*)$", re.S)


def _accepted_schemes() -> str:
    return "accepted: " + "; ".join(EXAMPLES) + " (pyserial transports after a serial protocol: " + \
        ", ".join(f"PROTOCOL+{t}://" for t in TRANSPORTS) + ", or PROTOCOL:<pyserial url>)"


def _parse_query(url: str, kind: str, query: str) -> dict[str, object]:
    spec = PARAMS[kind]
    out: dict[str, object] = {}
    if not query:
        return out
    for item in query.split("&"):
        if not item:
            continue
        key, eq, value = item.partition("=")
        key = unquote(key).strip()
        value = unquote(value)
        if key not in spec:
            accepted = ", ".join(f"{k} ({h})" for k, (_, h) in spec.items())
            raise DeviceUrlError(f"{url!r}: unknown parameter {key!r} for {kind}; accepted: {accepted}")
        if not eq:
            raise DeviceUrlError(f"{url!r}: parameter {key!r} needs a value ({key}=...): {spec[key][1]}")
        if key in out:
            raise DeviceUrlError(f"{url!r}: parameter {key!r} given twice")
        try:
            out[key] = spec[key][0](value)
        except ValueError as e:
            raise DeviceUrlError(f"{url!r}: bad {key}={value!r}: {e} ({spec[key][1]})") from None
    return out


def parse_device_url(url: str) -> DeviceSpec:
    """Parse and validate a device URL (no I/O)."""
    if not isinstance(url, str) or not url.strip():
        raise DeviceUrlError(f"empty device URL; {_accepted_schemes()}")
    url = url.strip()
    m = _SCHEME_RE.match(url)
    if not m:
        raise DeviceUrlError(f"{url!r} has no scheme; {_accepted_schemes()}")
    scheme, rest = m.group(1).lower(), m.group(2)
    rest, _, query = rest.partition("?")
    scheme = _ALIASES.get(scheme, scheme)

    if scheme in ("sim", "file"):
        return _simple(url, scheme, rest, query)

    proto = next((p for p in sorted(SERIAL_PROTOCOLS, key=len, reverse=True)
                  if scheme == p or scheme.startswith(p + "+")), None)
    if proto is None:
        for a, target in _ALIASES.items():
            if scheme.startswith(a + "+"):
                proto, scheme = target, target + scheme[len(a):]
                break
    if proto is None:
        raise DeviceUrlError(f"unknown device scheme {scheme!r} in {url!r}; {_accepted_schemes()}")
    transport = scheme[len(proto) + 1 :] if scheme != proto else ""
    params = _parse_query(url, proto, query)

    if transport:
        if transport not in TRANSPORTS:
            raise DeviceUrlError(f"{url!r}: unknown transport {transport!r}; accepted: {', '.join(TRANSPORTS)} "
                                 f"(e.g. {proto}+socket://127.0.0.1:5000, {proto}+loop://)")
        if not rest.startswith("//"):
            raise DeviceUrlError(f"{url!r}: expected {proto}+{transport}://...")
        port = f"{transport}:{rest}"
    elif rest.startswith("//"):
        netloc, slash, path = rest[2:].partition("/")
        if netloc:
            raise DeviceUrlError(f"{url!r}: a local port needs an absolute path with three slashes, e.g. "
                                 f"{proto}:///dev/ttyUSB0; for a network port use {proto}+socket://host:port")
        port = unquote("/" + path)
        if port == "/":
            raise DeviceUrlError(f"{url!r}: no device path (e.g. {proto}:///dev/ttyUSB0)")
    elif rest.startswith("/"):
        port = unquote(rest)
    else:
        inner = re.match(r"^([A-Za-z][A-Za-z0-9+.\-]*)://", rest)
        if not inner or inner.group(1).lower() not in _NESTED_OK:
            raise DeviceUrlError(f"{url!r}: after {proto}: expected ///path or a pyserial URL "
                                 f"({', '.join(s + '://' for s in _NESTED_OK)}); {_accepted_schemes()}")
        port = rest
    return DeviceSpec(url, proto, port, params)


def _simple(url: str, scheme: str, rest: str, query: str) -> DeviceSpec:
    params = _parse_query(url, scheme, query)
    if scheme == "sim":
        if rest not in ("", "//", "///"):
            raise DeviceUrlError(f"{url!r}: sim takes no path; parameters go in the query, e.g. "
                                 f"sim://?rate=200&scenario=tumble")
        return DeviceSpec(url, "sim", None, params)
    path = rest[2:] if rest.startswith("//") else rest
    path = unquote(path)
    if not path or path == "/":
        raise DeviceUrlError(f"{url!r}: no file path (e.g. file://recording.csv or file:///abs/path.csv)")
    return DeviceSpec(url, "file", path, params)

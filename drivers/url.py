"""Device URLs: one string names a device, in the config file and on the command line.

Syntax::

    PROTOCOL:///absolute/device/path[?key=value&...]     a local serial port
    PROTOCOL+TRANSPORT://host:port[?...]                 pyserial transport (socket, rfc2217, loop)
    PROTOCOL:PYSERIAL-URL[?...]                          any pyserial URL, e.g. vn100:loop://
    sim://[?...]                                         the simulator
    file://path/to/recording.csv[?...]                   a recording (relative or /absolute)

``PROTOCOL`` is a registered serial protocol: ``vn100`` (ASCII), ``vn100+binary`` or
``csv+serial`` built in (:mod:`drivers.schemes`).  Paths may be percent-encoded (``%20``
for a space).  The schemes, their query keys, defaults and checks are the table of
:mod:`drivers.registry`; an unknown scheme, transport or key, or a bad value, raises
:class:`~drivers.base.DeviceUrlError` with what is accepted.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from urllib.parse import unquote

from drivers import registry
from drivers.base import DeviceUrlError
from drivers.registry import TRANSPORTS, Address, Scheme

__all__ = ["DeviceSpec", "parse_device_url", "examples", "TRANSPORTS", "EXAMPLES"]

_NESTED_OK = ("socket", "rfc2217", "loop", "hwgrep", "spy", "alt")  # usable as PROTOCOL:TRANSPORT://


@dataclass(frozen=True)
class DeviceSpec:
    """A parsed device URL.

    Attributes:
        url: the URL as given.
        kind: the scheme's canonical name (``vn100``, ``vn100+binary``, ``csv+serial``,
            ``sim``, ``file``, or a registered one).
        port: what pyserial opens (path or pyserial URL); for ``file``, the file path;
            None for ``sim``.
        params: the query values given, parsed and validated (defaults not filled in:
            see :meth:`value`).
    """

    url: str
    kind: str
    port: str | None
    params: dict[str, object]

    @property
    def scheme(self) -> Scheme:
        return registry.get(self.kind)

    def value(self, name: str) -> object:
        """A parameter's value: as given, else the scheme's declared default."""
        if name in self.params:
            return self.params[name]
        return self.scheme.param(name).default_value()


def examples() -> tuple[str, ...]:
    """Example URLs: one per registered scheme, then the serial transport forms."""
    schemes = registry.schemes()
    out = [s.example for s in schemes]
    serial = next((s.name for s in schemes if s.address is Address.SERIAL), None)
    if serial is not None:
        out += [f"{serial}+socket://127.0.0.1:5000", f"{serial}:loop://"]
    return tuple(out)


def __getattr__(name: str) -> object:  # EXAMPLES follows the registry
    if name == "EXAMPLES":
        return examples()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


_SCHEME_RE = re.compile(r"^([A-Za-z][A-Za-z0-9+.\-]*):(.*)$", re.S)


def _accepted_schemes() -> str:
    return "accepted: " + "; ".join(examples()) + " (pyserial transports after a serial protocol: " + \
        ", ".join(f"PROTOCOL+{t}://" for t in TRANSPORTS) + ", or PROTOCOL:<pyserial url>)"


def _parse_query(url: str, scheme: Scheme, query: str) -> dict[str, object]:
    out: dict[str, object] = {}
    if not query:
        return out
    for item in query.split("&"):
        if not item:
            continue
        key, eq, value = item.partition("=")
        key = unquote(key).strip()
        value = unquote(value)
        if not scheme.has_param(key):
            accepted = ", ".join(f"{p.name} ({p.description})" for p in scheme.params)
            raise DeviceUrlError(f"{url!r}: unknown parameter {key!r} for {scheme.name}; accepted: {accepted}")
        param = scheme.param(key)
        if not eq:
            raise DeviceUrlError(f"{url!r}: parameter {key!r} needs a value ({key}=...): {param.description}")
        if key in out:
            raise DeviceUrlError(f"{url!r}: parameter {key!r} given twice")
        try:
            out[key] = param.parse(value)
        except ValueError as e:
            raise DeviceUrlError(f"{url!r}: bad {key}={value!r}: {e} ({param.description})") from None
    return out


def _serial_scheme(scheme: str) -> tuple[Scheme, str] | None:
    """(protocol scheme, transport) for ``PROTOCOL`` or ``PROTOCOL+TRANSPORT``; the longest name wins."""
    names = [s.name for s in registry.schemes() if s.address is Address.SERIAL]
    names += [a for a, target in registry.aliases().items()
              if registry.get(target).address is Address.SERIAL]
    for n in sorted(names, key=len, reverse=True):
        if scheme == n or scheme.startswith(n + "+"):
            return registry.get(n), scheme[len(n) + 1 :]
    return None


def parse_device_url(url: str) -> DeviceSpec:
    """Parse and validate a device URL (no I/O)."""
    if not isinstance(url, str) or not url.strip():
        raise DeviceUrlError(f"empty device URL; {_accepted_schemes()}")
    url = url.strip()
    m = _SCHEME_RE.match(url)
    if not m:
        raise DeviceUrlError(f"{url!r} has no scheme; {_accepted_schemes()}")
    name, rest = m.group(1).lower(), m.group(2)
    rest, _, query = rest.partition("?")

    exact = registry.lookup(name)
    if exact is not None and exact.address is Address.NONE:
        return _no_address(url, exact, rest, query)
    if exact is not None and exact.address is Address.PATH:
        return _path(url, exact, rest, query)
    found = _serial_scheme(name)
    if found is None:
        raise DeviceUrlError(f"unknown device scheme {name!r} in {url!r}; {_accepted_schemes()}")
    scheme, transport = found
    proto = scheme.name
    params = _parse_query(url, scheme, query)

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


def _no_address(url: str, scheme: Scheme, rest: str, query: str) -> DeviceSpec:
    params = _parse_query(url, scheme, query)
    if rest not in ("", "//", "///"):
        raise DeviceUrlError(f"{url!r}: {scheme.name} takes no path; parameters go in the query, e.g. "
                             f"{scheme.example}")
    return DeviceSpec(url, scheme.name, None, params)


def _path(url: str, scheme: Scheme, rest: str, query: str) -> DeviceSpec:
    params = _parse_query(url, scheme, query)
    path = rest[2:] if rest.startswith("//") else rest
    path = unquote(path)
    if not path or path == "/":
        raise DeviceUrlError(f"{url!r}: no file path (e.g. {scheme.name}://recording.csv or "
                             f"{scheme.name}:///abs/path.csv)")
    return DeviceSpec(url, scheme.name, path, params)

"""The driver registry: one table from URL scheme to its parameters and its factory.

Every device URL scheme (``vn100``, ``vn100+binary``, ``csv+serial``, ``sim``, ``file``,
and any added later) is one :class:`Scheme`: its name and aliases, how its address is
written (:class:`Address`), its query parameters (:class:`Param`: name, parser with its
checks, help, default) and the factory that opens the device.  :mod:`drivers.url` parses
URLs from this table and :func:`drivers.open_device` opens devices through it; the
built-in schemes are registered in :mod:`drivers.schemes`.

A new serial protocol is one module with a :class:`~drivers.serial_device.Protocol` and
one call::

    register_serial_protocol(
        "toy", lambda spec: ToyProtocol(scale=spec.value("scale")),
        params=(Param("scale", float_range(0.0, 1e6, lo_open=True), "counts per unit", default=1.0),),
        example="toy:///dev/ttyUSB0?scale=2",
    )

after which ``toy:///dev/ttyUSB0``, ``toy+socket://host:port``, ``toy:loop://`` and the
other serial forms parse and open (a ``baud`` parameter is added unless given).
"""

from __future__ import annotations

import enum
import math
import threading
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable

from drivers.base import Device, DeviceUrlError

if TYPE_CHECKING:
    from drivers.serial_device import Protocol, SerialDevice
    from drivers.url import DeviceSpec

__all__ = [
    "Address",
    "Param",
    "Scheme",
    "register",
    "register_serial_protocol",
    "unregister",
    "lookup",
    "schemes",
    "int_range",
    "float_range",
    "choice",
    "boolean",
    "floats",
    "DEFAULT_BAUD",
]

DEFAULT_BAUD = 115200


class Address(enum.Enum):
    """How the part of a URL between the scheme and the query is read."""

    SERIAL = "serial"  # PROTOCOL:///dev/path, PROTOCOL+TRANSPORT://host:port, PROTOCOL:<pyserial URL>
    NONE = "none"  # nothing: sim:// (the parameters say everything)
    PATH = "path"  # a file path: file://relative/path.csv or file:///absolute/path.csv


# -- value parsers (each raises ValueError saying what is accepted) ------------------------
def int_range(lo: int, hi: int) -> Callable[[str], int]:
    """An integer in [lo, hi]."""

    def p(v: str) -> int:
        try:
            x = int(v)
        except ValueError:
            raise ValueError(f"not an integer: {v!r}") from None
        if not lo <= x <= hi:
            raise ValueError(f"{x} outside [{lo}, {hi}]")
        return x

    return p


def float_range(lo: float, hi: float, lo_open: bool = False) -> Callable[[str], float]:
    """A finite number in [lo, hi] (or (lo, hi] with ``lo_open``)."""

    def p(v: str) -> float:
        try:
            x = float(v)
        except ValueError:
            raise ValueError(f"not a number: {v!r}") from None
        if not math.isfinite(x) or x < lo or x > hi or (lo_open and x == lo):
            raise ValueError(f"{v} outside {'(' if lo_open else '['}{lo:g}, {hi:g}]")
        return x

    return p


def choice(options: tuple | Callable[[], tuple]) -> Callable[[str], object]:
    """One of ``options`` (compared as text); a callable is asked at parse time (lazy lists)."""

    def p(v: str) -> object:
        opts = options() if callable(options) else options
        for o in opts:
            if v == str(o):
                return o
        raise ValueError(f"{v!r} is not one of {', '.join(str(o) for o in opts)}")

    return p


def boolean(v: str) -> bool:
    """1/0, true/false, yes/no, on/off."""
    t = v.strip().lower()
    if t in ("1", "true", "yes", "on"):
        return True
    if t in ("0", "false", "no", "off"):
        return False
    raise ValueError(f"{v!r} is not a boolean (1/0, true/false, yes/no)")


def floats(n: int) -> Callable[[str], tuple[float, ...]]:
    """``n`` comma-separated finite numbers."""

    def p(v: str) -> tuple[float, ...]:
        parts = v.split(",")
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


# -- the table ----------------------------------------------------------------------------
@dataclass(frozen=True)
class Param:
    """One query parameter of a scheme.

    Attributes:
        name: the query key.
        parse: text -> value; raises ValueError (with what is accepted) for a bad value.
            Its checks are the parameter's range/type checks.
        help: what it means, with its unit.
        default: the value when absent (None: absent means "not set", e.g. leave the
            device's own setting).
        default_from: instead of ``default``, where the default lives (called when
            needed), e.g. a settings dataclass's field, so it is written once.
    """

    name: str
    parse: Callable[[str], object]
    help: str
    default: object = None
    default_from: Callable[[], object] | None = None

    def __post_init__(self) -> None:
        if self.default is not None and self.default_from is not None:
            raise ValueError(f"parameter {self.name!r}: give default or default_from, not both")

    def default_value(self) -> object:
        """The value when the parameter is absent."""
        return self.default_from() if self.default_from is not None else self.default

    @property
    def description(self) -> str:
        """``help`` with the default, as error messages and the README show it."""
        d = self.default_value()
        if d is None:
            return self.help
        shown = ("1" if d else "0") if isinstance(d, bool) else f"{d:g}" if isinstance(d, float) else str(d)
        return f"{self.help} (default {shown})"


@dataclass(frozen=True)
class Scheme:
    """A URL scheme: its parameters and how to open its device.

    Attributes:
        name: the scheme as written in URLs (lower case, e.g. ``vn100+binary``).
        address: how the URL's address part is read.
        params: the accepted query parameters, in the order help lists them.
        open: ``DeviceSpec -> Device``.
        example: a URL shown in error messages and the README.
        aliases: other names for the same scheme (e.g. ``vn100+ascii``).
        summary: one line on what the device is.
    """

    name: str
    address: Address
    params: tuple[Param, ...]
    open: Callable[["DeviceSpec"], Device]
    example: str
    aliases: tuple[str, ...] = ()
    summary: str = ""
    _by_name: dict[str, Param] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        names = [p.name for p in self.params]
        if len(set(names)) != len(names):
            raise ValueError(f"scheme {self.name!r}: a parameter is declared twice in {names}")
        object.__setattr__(self, "_by_name", {p.name: p for p in self.params})

    def param(self, name: str) -> Param:
        try:
            return self._by_name[name]
        except KeyError:
            raise KeyError(f"scheme {self.name!r} has no parameter {name!r}; "
                           f"declared: {', '.join(self._by_name)}") from None

    def has_param(self, name: str) -> bool:
        return name in self._by_name


_lock = threading.Lock()
_schemes: dict[str, Scheme] = {}  # canonical name -> scheme
_aliases: dict[str, str] = {}  # alias -> canonical name
_builtins_loaded = False

_NAME_OK = frozenset("abcdefghijklmnopqrstuvwxyz0123456789+.-")
# Pyserial transports usable as PROTOCOL+TRANSPORT://: a scheme name may not end in one.
TRANSPORTS = ("socket", "rfc2217", "loop")


def _check_name(name: str) -> None:
    if not name or not name[0].isalpha() or not set(name) <= _NAME_OK:
        raise ValueError(f"bad scheme name {name!r}: lower-case letters, digits, '+', '.', '-', starting with a letter")
    if any(name == t or name.endswith("+" + t) for t in TRANSPORTS):
        raise ValueError(f"scheme name {name!r} ends in a pyserial transport ({', '.join(TRANSPORTS)})")


def register(scheme: Scheme) -> Scheme:
    """Add a scheme; its name and aliases must be new."""
    _load_builtins()
    with _lock:
        for n in (scheme.name, *scheme.aliases):
            _check_name(n)
            if n in _schemes or n in _aliases:
                raise ValueError(f"device scheme {n!r} is already registered")
        _schemes[scheme.name] = scheme
        for a in scheme.aliases:
            _aliases[a] = scheme.name
    return scheme


def unregister(name: str) -> None:
    """Remove a scheme and its aliases (tests, plug-ins being unloaded)."""
    with _lock:
        s = _schemes.pop(name, None)
        if s is None:
            raise KeyError(f"device scheme {name!r} is not registered")
        for a in s.aliases:
            _aliases.pop(a, None)


def register_serial_protocol(
    name: str,
    protocol: Callable[["DeviceSpec"], "Protocol"],
    params: tuple[Param, ...] = (),
    example: str | None = None,
    aliases: tuple[str, ...] = (),
    summary: str = "",
    device: Callable[..., "SerialDevice"] | None = None,
) -> Scheme:
    """Register a serial protocol: the usual serial URL forms, a serial link, this protocol.

    Args:
        name: the scheme (``toy`` makes ``toy:///dev/ttyUSB0``, ``toy+socket://...``, ...).
        protocol: ``DeviceSpec -> Protocol``: a fresh protocol object from the parsed URL
            (``spec.value(key)`` gives a parameter's value or default).
        params: the protocol's query parameters; ``baud`` is added (default 115200) unless
            declared here.
        example: a URL for messages and the README (default ``NAME:///dev/ttyUSB0``).
        aliases: other scheme names.
        summary: one line on what the device is.
        device: the device class, ``(url, link, protocol) -> SerialDevice``
            (default :class:`~drivers.serial_device.SerialDevice`; a subclass may add the
            protocol's commands as methods).
    """
    if not any(p.name == "baud" for p in params):
        params = (Param("baud", int_range(50, 4_000_000), "baud rate of the port", default=DEFAULT_BAUD), *params)

    def open_serial(spec: "DeviceSpec") -> Device:
        from drivers.serial_device import SerialDevice
        from drivers.serial_link import SerialLink

        proto = protocol(spec)
        cls = device if device is not None else SerialDevice
        return cls(spec.url, SerialLink(spec.port, spec.value("baud")), proto)  # type: ignore[arg-type]

    return register(Scheme(name, Address.SERIAL, tuple(params), open_serial,
                           example or f"{name}:///dev/ttyUSB0", tuple(aliases), summary))


def lookup(name: str) -> Scheme | None:
    """The scheme of a name or alias (case-insensitive), None if unknown."""
    _load_builtins()
    n = name.lower()
    with _lock:
        return _schemes.get(_aliases.get(n, n))


def schemes() -> tuple[Scheme, ...]:
    """Every registered scheme, built-ins first, in registration order."""
    _load_builtins()
    with _lock:
        return tuple(_schemes.values())


def aliases() -> dict[str, str]:
    """alias -> canonical scheme name."""
    _load_builtins()
    with _lock:
        return dict(_aliases)


def get(name: str) -> Scheme:
    """The scheme of a name or alias; :class:`~drivers.base.DeviceUrlError` if unknown."""
    s = lookup(name)
    if s is None:
        raise DeviceUrlError(f"unknown device scheme {name!r}")
    return s


_load_lock = threading.RLock()
_loading = False


def _load_builtins() -> None:
    global _builtins_loaded, _loading
    if _builtins_loaded:
        return
    with _load_lock:  # other threads wait here until the built-ins are in
        if _builtins_loaded or _loading:  # _loading: drivers.schemes calling register() (same thread)
            return
        _loading = True
        try:
            import drivers.schemes  # noqa: F401  (registers the built-in schemes)
        finally:
            _loading = False
            _builtins_loaded = True

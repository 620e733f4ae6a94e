"""Comma-separated IMU lines on a serial port (microcontrollers, custom boards).

One line per sample, numbers in the project's units, columns named in the URL
(``&columns=t,gx,gy,gz,ax,ay,az,mx,my,mz``) or by a header line of those names::

    t,gx,gy,gz,ax,ay,az,mx,my,mz,temp
    12.005,0.0012,-0.0031,0.0007,0.02,-0.11,-9.80,21.5,-3.2,40.1,24.9

Column names (:data:`COLUMNS`): ``t`` (s, device time; without it lines are stamped with
host arrival time), ``gx gy gz`` (rad/s), ``ax ay az`` (m/s^2, specific force, FRD: level
and at rest [0, 0, -9.81]), ``mx my mz`` (uT), ``temp`` (deg C), ``pres`` (kPa), ``_``
(ignored column).  An empty cell means "not sampled" (a sensor needs its three cells);
e.g. a magnetometer at a lower rate leaves ``mx,my,mz`` empty.  A line may end in an
NMEA-style ``*HH`` (8-bit XOR of the bytes before ``*``), which is then checked.

URL columns win over a header line; a header that disagrees is logged once.  Without
either, data lines are dropped (``drops_no_columns``) with a log line saying what to do.
"""

from __future__ import annotations

import math

import numpy as np

from drivers.base import DEFAULT_LIMITS, ParseError, SanityLimits, check_values
from drivers.checksum import xor8
from drivers.framing import LineFramer
from drivers.sample import Sample
from drivers.serial_device import Protocol, ProtocolContext

__all__ = ["COLUMNS", "CsvLineParser", "CsvProtocol", "parse_columns"]

COLUMNS: tuple[str, ...] = ("t", "gx", "gy", "gz", "ax", "ay", "az", "mx", "my", "mz", "temp", "pres", "_")
_TRIPLES = (("gyro_rad_s", ("gx", "gy", "gz")), ("accel_m_s2", ("ax", "ay", "az")), ("mag_uT", ("mx", "my", "mz")))
MAX_LINE_BYTES = 512
_PRINTABLE = bytes(range(0x20, 0x7F))
_HEX = b"0123456789abcdefABCDEF"


def parse_columns(text: str) -> tuple[str, ...]:
    """Validate a column list (``"t,gx,gy,..."``); raises ValueError naming what is accepted."""
    cols = tuple(c.strip().lower() for c in text.split(","))
    bad = [c for c in cols if c not in COLUMNS]
    if bad:
        raise ValueError(f"unknown column(s) {bad}; accepted: {', '.join(COLUMNS)}")
    named = [c for c in cols if c != "_"]
    if len(set(named)) != len(named):
        raise ValueError(f"a column is named twice in {text!r}")
    if not any(c in named for _, triple in _TRIPLES for c in triple):
        raise ValueError(f"columns {text!r} name no sensor (gx.., ax.., mx..)")
    for _, triple in _TRIPLES:
        present = [c in named for c in triple]
        if any(present) and not all(present):
            raise ValueError(f"columns {text!r} name only part of {','.join(triple)}")
    return cols


class CsvLineParser:
    """Pure parser of one CSV line: returns a Sample, ``None`` for a header, or raises ParseError."""

    def __init__(self, columns: tuple[str, ...] | None = None, limits: SanityLimits = DEFAULT_LIMITS) -> None:
        self.columns = columns
        self.url_columns = columns is not None
        self.header_mismatch = False
        self.partial_triples = 0
        self._limits = limits
        self._index: dict[str, int] = {}
        if columns is not None:
            self._set(columns)

    def _set(self, columns: tuple[str, ...]) -> None:
        self.columns = columns
        self._index = {c: i for i, c in enumerate(columns) if c != "_"}

    def parse(self, line: bytes, t_arrival: float) -> Sample | None:
        if line.endswith(b"\n"):
            line = line[:-1]
        if line.endswith(b"\r"):
            line = line[:-1]
        if len(line) > MAX_LINE_BYTES:
            raise ParseError("overlong", f"{len(line)} bytes")
        if line.translate(None, _PRINTABLE):
            raise ParseError("non_ascii", "bytes outside printable ASCII")
        star = line.rfind(b"*")
        if star >= 0:
            cs = line[star + 1 :].strip()
            if len(cs) != 2 or cs.translate(None, _HEX):
                raise ParseError("malformed", f"bad checksum field {cs!r}")
            body = line[:star]
            if int(cs, 16) != xor8(body):
                raise ParseError("checksum", f"sent {cs.decode()}, computed {xor8(body):02X}")
            line = body
        cells = [c.strip() for c in line.decode("ascii").split(",")]
        if cells and all(c.lower() in COLUMNS for c in cells if c) and any(cells):
            cols = tuple(c.lower() for c in cells)
            try:
                parse_columns(",".join(cols))
            except ValueError as e:
                raise ParseError("malformed", f"header line: {e}") from None
            if not self.url_columns:
                self._set(cols)
            elif cols != self.columns:
                self.header_mismatch = True
            return None
        if self.columns is None:
            raise ParseError("no_columns", "no column names yet: add &columns=... to the URL or send a header line")
        if len(cells) != len(self.columns):
            raise ParseError("malformed", f"{len(cells)} cells, expected {len(self.columns)}")
        vals: dict[str, float] = {}
        for name, i in self._index.items():
            c = cells[i]
            if not c:
                continue
            if "_" in c or " " in c:
                raise ParseError("malformed", f"column {name}: {c!r}")
            try:
                v = float(c)
            except ValueError:
                raise ParseError("malformed", f"column {name}: not a number: {c!r}") from None
            if not math.isfinite(v):
                raise ParseError("nonfinite", f"column {name}: {c}")
            vals[name] = v
        kw: dict[str, object] = {}
        for attr, triple in _TRIPLES:
            got = [vals.get(c) for c in triple]
            if all(g is not None for g in got):
                kw[attr] = np.array(got, dtype=float)
            elif any(g is not None for g in got):
                self.partial_triples += 1
        if "t" in self._index:
            if "t" not in vals:
                raise ParseError("malformed", "empty time cell 't'")
            t, device_time = vals["t"], True
        else:
            t, device_time = t_arrival, False
        s = Sample(t_s=t, temp_C=vals.get("temp"), pressure_kPa=vals.get("pres"), device_time=device_time,
                   source="csv", **kw)  # type: ignore[arg-type]
        check_values(s, self._limits)
        return s


class CsvProtocol(Protocol):
    """``csv+serial://``: lines framed by :class:`~drivers.framing.LineFramer`, parsed by
    :class:`CsvLineParser`.

    Args:
        columns: the column names from the URL (None: wait for a header line).
        rate_hz: nominal sample rate, Hz (time-gap detection only), None to learn it.
    """

    name = "csv-serial"
    counters = ("drops_no_columns", "header_lines", "partial_triples")

    def __init__(self, columns: tuple[str, ...] | None = None, rate_hz: float | None = None) -> None:
        self._columns = columns
        self.rate_hz = rate_hz
        self._parser = CsvLineParser(columns)
        self._framer: LineFramer | None = None
        self._warned_header = False

    def attach(self, ctx: ProtocolContext) -> None:
        super().attach(ctx)
        self._framer = LineFramer(MAX_LINE_BYTES, ctx.counters)

    def reset(self) -> None:
        if self._framer is not None:
            self._framer.reset()

    def feed(self, data: bytes, t_arrival: float) -> list[Sample]:
        counters = self.ctx.counters
        out = []
        for line in self._framer.feed(data):  # type: ignore[union-attr]
            before = self._parser.partial_triples
            try:
                s = self._parser.parse(line, t_arrival)
            except ParseError as e:
                self.ctx.drops.parse_error(e, line)
                continue
            if self._parser.partial_triples != before:
                counters.inc("partial_triples")
            if s is None:
                counters.inc("header_lines")
                if self._parser.header_mismatch and not self._warned_header:
                    self._warned_header = True
                    self.ctx.rlog.warning("header", "%s: header line %r differs from the URL's columns %s; "
                                          "using the URL's", self.name, line[:200], ",".join(self._columns or ()))
                continue
            out.append(s)
        return out


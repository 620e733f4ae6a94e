"""The replay/recording CSV format shared by ``ahrs-record``, ``file://`` and ``ahrs-replay``.

Header row naming columns ``t,gx,gy,gz,ax,ay,az,mx,my,mz`` and optionally ``temp``
(units: s, rad/s, m/s^2, uT, deg C). Column order is free; unknown columns are ignored.
An empty cell means "not sampled"; a sensor is present in a row only when all three of its
cells are present. NaN or infinite cells also count as "not sampled" and are counted, and
with ``limits`` given (``ahrs-replay`` and ``ahrs-calib`` give the drivers'
:data:`drivers.base.DEFAULT_LIMITS`: |gyro| > 50 rad/s, |accel| > 200 m/s^2, |mag| > 2000
uT) so does a sensor whose reading is absurd, so a replay applies the screen a live device
does (counted in ``absurd_triples``).

Malformed input is a :class:`RecordingError` naming the file and line, never another
exception: bytes that are not UTF-8, a line longer than :data:`MAX_LINE_CHARS` (read no
further than that), a stray quote, a duplicate column, a header with no complete sensor
triple. A UTF-8 byte-order mark is accepted.
"""

from __future__ import annotations

import csv
import io
import math
import os
from dataclasses import dataclass, field
from typing import BinaryIO, Iterator, TextIO

import numpy as np

from drivers.base import DEFAULT_LIMITS, SanityLimits
from drivers.sample import Sample

__all__ = [
    "RECORDING_COLUMNS",
    "RecordingError",
    "RecordingStats",
    "RecordingReader",
    "RecordingWriter",
    "read_recording",
]

RECORDING_COLUMNS = ("t", "gx", "gy", "gz", "ax", "ay", "az", "mx", "my", "mz", "temp")
#: A recording line is about 200 characters; one longer than this is refused unread.
MAX_LINE_CHARS = 64 * 1024
_TRIPLES = {"gyro_rad_s": ("gx", "gy", "gz"), "accel_m_s2": ("ax", "ay", "az"), "mag_uT": ("mx", "my", "mz")}


class RecordingError(ValueError):
    """A malformed recording; the message names the file and line."""


@dataclass
class RecordingStats:
    rows: int = 0
    nonfinite_cells: int = 0  # NaN/inf cells treated as "not sampled"
    partial_triples: int = 0  # a sensor with only some of its 3 cells present
    absurd_triples: int = 0  # a sensor beyond the drivers' sanity limits, treated as not sampled


@dataclass
class RecordingReader:
    """Iterate a recording as :class:`Sample` objects, one per data row.

    Every row yields a sample (a row with no usable sensor yields a Sample with all
    sensors ``None``), so that output rows can match input rows one to one.
    """

    stream: TextIO | BinaryIO  # binary (``rb``) gives exact line numbers for bytes that are not UTF-8
    name: str = "<stream>"
    stats: RecordingStats = field(default_factory=RecordingStats)
    limits: SanityLimits | None = None  # None: no screen (the file device drops whole samples itself)
    fast_path: bool = True  # False: every row cell by cell (the reference the fast path is tested against)

    def _lines(self) -> Iterator[str]:
        """The stream's lines, each read no further than :data:`MAX_LINE_CHARS`; counts
        them (``self._line``) for messages, which csv's own count gets wrong on a stray
        quote."""
        readline = getattr(self.stream, "readline", None)
        if readline is None:  # a plain iterator of lines (no read limit possible)
            it = iter(self.stream)
            readline = lambda _limit: next(it, "")  # noqa: E731
        while True:
            try:
                line = readline(MAX_LINE_CHARS + 1)
            except UnicodeDecodeError as e:
                raise RecordingError(f"{self.name}:{self._line + 1}: not UTF-8 text ({e.reason})") from None
            if not line:
                return
            self._line += 1
            if isinstance(line, bytes):  # a binary stream: decoded line by line, so errors name their line
                try:
                    line = line.decode("utf-8")
                except UnicodeDecodeError as e:
                    if len(line) > MAX_LINE_CHARS and e.start >= len(line) - 4:
                        line = line[:e.start].decode("utf-8")  # a character cut by the read limit
                    else:
                        raise RecordingError(f"{self.name}:{self._line}: not UTF-8 text ({e.reason} at byte "
                                             f"{e.start + 1} of the line)") from None
            if len(line) > MAX_LINE_CHARS and not line.endswith("\n"):  # (bytes: a UTF-8 line is as long or longer)
                raise RecordingError(f"{self.name}:{self._line}: line longer than {MAX_LINE_CHARS} characters")
            yield line

    def __iter__(self) -> Iterator[Sample]:
        self._line = 0
        reader = csv.reader(self._lines())
        try:
            yield from self._rows(reader)
        except csv.Error as e:
            raise RecordingError(f"{self.name}:{self._line}: malformed CSV: {e}") from None

    def _rows(self, reader) -> Iterator[Sample]:
        try:
            header = next(reader)
        except StopIteration:
            raise RecordingError(f"{self.name}: empty file, expected a header row") from None
        if header:
            header[0] = header[0].lstrip("\ufeff")  # a UTF-8 byte-order mark
        cols: dict[str, int] = {}
        for i, name in enumerate(header):
            key = name.strip()
            if key in cols and key in RECORDING_COLUMNS:
                raise RecordingError(f"{self.name}:1: column {key!r} appears twice in the header")
            cols.setdefault(key, i)
        if "t" not in cols:
            raise RecordingError(f"{self.name}:1: header has no 't' column (got {header!r})")
        if not any(all(n in cols for n in names) for names in _TRIPLES.values()):
            raise RecordingError(f"{self.name}:1: header names no complete sensor triple "
                                 f"(gx,gy,gz / ax,ay,az / mx,my,mz; got {header!r})")
        lim = self.limits
        n_cols = len(header)
        # the fast path: the usual row (every cell a finite number or empty) read in one go;
        # any other row (a bad or blank cell, NaN, a short row, no time) goes the
        # cell-by-cell way below, which also gives every message. Both count the same.
        whole = [(attr, None if lim is None else lim.max_norm(attr))
                 for attr, names in _TRIPLES.items() if all(n in cols for n in names)]
        partial = [names for names in _TRIPLES.values()
                   if any(n in cols for n in names) and not all(n in cols for n in names)]
        i_temp = cols.get("temp")
        fast_idx = [cols["t"], *(cols[n] for attr, _ in whole for n in _TRIPLES[attr])]
        fast_idx += [] if i_temp is None else [i_temp]
        fast = self.fast_path and not partial  # (a header with a partial triple: every row the slow way)
        stats = self.stats
        for row in reader:
            if fast and len(row) <= n_cols:
                try:
                    v = [float(c) if c else None for c in map(row.__getitem__, fast_idx)]
                except (ValueError, IndexError):
                    v = None
                if v is not None and v[0] is not None and math.isfinite(sum(x for x in v if x is not None)):
                    values = {}
                    k = 1
                    for attr, max_norm in whole:
                        cells = v[k:k + 3]
                        k += 3
                        if None in cells:
                            if cells != [None, None, None]:
                                stats.partial_triples += 1
                        elif max_norm is not None and math.hypot(*cells) > max_norm:
                            stats.absurd_triples += 1
                        else:
                            values[attr] = np.array(cells, dtype=float)
                    temp = v[k] if i_temp is not None else None
                    if temp is not None and lim is not None and not lim.temp_ok(temp):
                        temp = None
                    stats.rows += 1
                    yield Sample(t_s=v[0], temp_C=temp, device_time=True, source="file", **values)
                    continue
            line = self._line
            if not row or all(not c.strip() for c in row):
                continue
            if len(row) > len(header):
                raise RecordingError(f"{self.name}:{line}: {len(row)} cells but the header has {len(header)}")
            t = self._cell(row, cols, "t", line)
            if t is None:
                raise RecordingError(f"{self.name}:{line}: missing or non-finite time 't'")
            values: dict[str, object] = {}
            for attr, names in _TRIPLES.items():
                cells = [self._cell(row, cols, n, line) for n in names]
                present = [c is not None for c in cells]
                if all(present):
                    if lim is not None and math.hypot(*cells) > lim.max_norm(attr):  # type: ignore[arg-type]
                        self.stats.absurd_triples += 1
                    else:
                        values[attr] = np.array(cells, dtype=float)
                elif any(present):
                    self.stats.partial_triples += 1
            temp = self._cell(row, cols, "temp", line)
            if temp is not None and lim is not None and not lim.temp_ok(temp):
                temp = None
            self.stats.rows += 1
            yield Sample(t_s=t, temp_C=temp, device_time=True, source="file", **values)

    def _cell(self, row: list[str], cols: dict[str, int], name: str, line: int) -> float | None:
        i = cols.get(name)
        if i is None or i >= len(row):
            return None
        text = row[i].strip()
        if not text:
            return None
        try:
            v = float(text)
        except ValueError:
            raise RecordingError(f"{self.name}:{line}: column {name!r}: not a number: {text[:40]!r}") from None
        if not math.isfinite(v):
            self.stats.nonfinite_cells += 1
            return None
        return v


def read_recording(path: str | os.PathLike, limits: SanityLimits | None = DEFAULT_LIMITS) -> Iterator[Sample]:
    """Convenience generator over a recording file's samples (absurd readings screened by
    ``limits``, as a live device's)."""
    with open(path, "rb") as f:
        yield from RecordingReader(f, name=str(path), limits=limits)


def _fmt(v: float | None) -> str:
    return "" if v is None else repr(float(v))


class RecordingWriter:
    """Write samples in the replay format; flushes every ``flush_every`` rows."""

    def __init__(self, stream: TextIO | io.TextIOBase, flush_every: int = 200) -> None:
        self._f = stream
        self._w = csv.writer(stream, lineterminator="\n")
        self._w.writerow(RECORDING_COLUMNS)
        self._n = 0
        self._flush_every = flush_every

    def write(self, s: Sample) -> None:
        row = [_fmt(s.t_s)]
        for attr in ("gyro_rad_s", "accel_m_s2", "mag_uT"):
            v = getattr(s, attr)
            row.extend(["", "", ""] if v is None else [_fmt(x) for x in v])
        row.append(_fmt(s.temp_C))
        self._w.writerow(row)
        self._n += 1
        if self._n % self._flush_every == 0:
            self._f.flush()

    @property
    def rows(self) -> int:
        return self._n

    def flush(self) -> None:
        self._f.flush()

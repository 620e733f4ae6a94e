"""The replay/recording CSV format shared by ``ahrs-record``, ``file://`` and ``ahrs-replay``.

Header row naming columns ``t,gx,gy,gz,ax,ay,az,mx,my,mz`` and optionally ``temp``
(units: s, rad/s, m/s^2, uT, deg C). Column order is free; unknown columns are ignored.
An empty cell means "not sampled"; a sensor is present in a row only when all three of its
cells are present. NaN or infinite cells also count as "not sampled" and are counted.
"""

from __future__ import annotations

import csv
import io
import math
import os
from dataclasses import dataclass, field
from typing import Iterator, TextIO

import numpy as np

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
_TRIPLES = {"gyro_rad_s": ("gx", "gy", "gz"), "accel_m_s2": ("ax", "ay", "az"), "mag_uT": ("mx", "my", "mz")}


class RecordingError(ValueError):
    """A malformed recording; the message names the file and line."""


@dataclass
class RecordingStats:
    rows: int = 0
    nonfinite_cells: int = 0  # NaN/inf cells treated as "not sampled"
    partial_triples: int = 0  # a sensor with only some of its 3 cells present


@dataclass
class RecordingReader:
    """Iterate a recording as :class:`Sample` objects, one per data row.

    Every row yields a sample (a row with no usable sensor yields a Sample with all
    sensors ``None``), so that output rows can match input rows one to one.
    """

    stream: TextIO
    name: str = "<stream>"
    stats: RecordingStats = field(default_factory=RecordingStats)

    def __iter__(self) -> Iterator[Sample]:
        reader = csv.reader(self.stream)
        try:
            header = next(reader)
        except StopIteration:
            raise RecordingError(f"{self.name}: empty file, expected a header row") from None
        cols = {name.strip(): i for i, name in enumerate(header)}
        if "t" not in cols:
            raise RecordingError(f"{self.name}:1: header has no 't' column (got {header!r})")
        missing = [c for c in RECORDING_COLUMNS[1:10] if c not in cols]
        if len(missing) == 9:
            raise RecordingError(f"{self.name}:1: header names no sensor columns ({header!r})")
        for row in reader:
            line = reader.line_num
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
                    values[attr] = np.array(cells, dtype=float)
                elif any(present):
                    self.stats.partial_triples += 1
            temp = self._cell(row, cols, "temp", line)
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
            raise RecordingError(f"{self.name}:{line}: column {name!r}: not a number: {text!r}") from None
        if not math.isfinite(v):
            self.stats.nonfinite_cells += 1
            return None
        return v


def read_recording(path: str | os.PathLike) -> Iterator[Sample]:
    """Convenience generator over a recording file's samples."""
    with open(path, newline="", encoding="utf-8") as f:
        yield from RecordingReader(f, name=str(path))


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

"""``file://``: replay a recording (the format of :mod:`drivers.recording`).

As fast as possible by default; ``realtime=True`` releases each sample when the host
clock (or the clock given) has advanced by its time since the first sample (divided by ``speed``).  A
malformed row is dropped and counted (``drops_malformed``), not fatal; a bad header is
an open error.  At the end of the file ``read()`` returns what is left, then raises
:class:`~drivers.base.DeviceClosed`.
"""

from __future__ import annotations

import io
import logging
import threading
from typing import Iterator, TextIO

from drivers.base import (
    BASE_COUNTERS,
    DEFAULT_LIMITS,
    Counters,
    Device,
    DeviceClosed,
    DeviceContentError,
    DeviceOpenError,
    Drops,
    ParseError,
    RateLimitedLog,
    Timeline,
    check_values,
    count_flags,
)
from drivers.flow import REAL_CLOCK, Clock
from drivers.recording import RecordingError, RecordingReader
from drivers.sample import Sample

__all__ = ["FileDevice"]

log = logging.getLogger(__name__)

_MAX_PER_READ = 1000


class _Lines:
    """Lines of an open file, with the header re-served first (to restart a reader)."""

    def __init__(self, f: TextIO, header: str) -> None:
        self._f = f
        self._pending = [header]

    def __iter__(self) -> "_Lines":
        return self

    def __next__(self) -> str:
        if self._pending:
            return self._pending.pop()
        line = self._f.readline()
        if not line:
            raise StopIteration
        return line


class FileDevice(Device):
    """Replay of a recording file.

    ``clock``: what ``realtime=True`` paces on (default: the host's monotonic clock; a
    :class:`~drivers.flow.VirtualClock` in tests).
    """

    def __init__(self, url: str, path: str, realtime: bool = False, speed: float = 1.0,
                 clock: Clock = REAL_CLOCK) -> None:
        self.url = url
        self.name = "file"
        self.path = path
        self._realtime = realtime
        self._speed = speed
        self._clock = clock
        self._counters = Counters((*BASE_COUNTERS, "rows", "nonfinite_cells", "partial_triples"))
        self._timeline = Timeline()
        self._drops = Drops(self._counters, RateLimitedLog(log), f"file {path}")
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._closed = False
        self._eof = False
        self._t0: tuple[float, float] | None = None  # (first sample time, host time then)
        self._next: Sample | None = None
        try:
            self._f = open(path, newline="", encoding="utf-8", errors="replace")  # noqa: SIM115 (closed in close())
        except OSError as e:
            raise DeviceOpenError(f"file: cannot open recording {path!r}: {e}") from e
        try:
            self._header = self._f.readline()
            for _ in RecordingReader(io.StringIO(self._header), name=path):  # checks the header only
                pass
        except RecordingError as e:
            self._f.close()
            raise DeviceContentError(f"file: {path!r} is not a recording: {e}") from e
        self._reader = self._new_reader()
        self._next = self._pull()

    def _new_reader(self) -> Iterator[Sample]:
        self._rec = RecordingReader(_Lines(self._f, self._header), name=self.path)  # type: ignore[arg-type]
        return iter(self._rec)

    def _pull(self) -> Sample | None:
        """The next usable sample, or None at the end of the file."""
        while True:
            try:
                before = (self._rec.stats.nonfinite_cells, self._rec.stats.partial_triples)
                s = next(self._reader)
            except StopIteration:
                return None
            except RecordingError as e:
                self._drops.drop("malformed", f"row: {e}")
                self._reader = self._new_reader()
                continue
            self._counters.inc("rows")
            st = self._rec.stats
            self._counters.inc("nonfinite_cells", st.nonfinite_cells - before[0])
            self._counters.inc("partial_triples", st.partial_triples - before[1])
            try:
                check_values(s, DEFAULT_LIMITS)
            except ParseError as e:
                self._drops.drop(e.reason, f"row at t={s.t_s:.6f}: {e.detail}")
                continue
            return s

    def read(self, timeout_s: float) -> list[Sample]:
        clock = self._clock
        deadline = clock.now() + max(0.0, timeout_s)
        out: list[Sample] = []
        while True:
            if self._closed:
                raise DeviceClosed("device is closed")
            with self._lock:
                if self._closed:
                    raise DeviceClosed("device is closed")
                wait = self._collect(out)
            if out:
                return out
            if self._next is None:
                raise DeviceClosed(f"end of file {self.path!r}")
            now = clock.now()
            if now >= deadline:
                return out
            clock.wait(self._wake, min(wait, deadline - now))

    def _collect(self, out: list[Sample]) -> float:
        """Move due samples into ``out``; return the wait until the next one is due."""
        while self._next is not None and len(out) < _MAX_PER_READ:
            s = self._next
            if self._realtime:
                now = self._clock.now()
                if self._t0 is None:
                    self._t0 = (s.t_s, now)
                due = self._t0[1] + (s.t_s - self._t0[0]) / self._speed
                if due > now:
                    return due - now
            flags = self._timeline.check(s.t_s)
            count_flags(self._counters, flags)
            out.append(Sample(t_s=s.t_s, gyro_rad_s=s.gyro_rad_s, accel_m_s2=s.accel_m_s2, mag_uT=s.mag_uT,
                              temp_C=s.temp_C, device_time=True, source="file", time_flags=flags))
            self._counters.inc("samples")
            self._next = self._pull()
        return 0.0

    def close(self) -> None:
        self._closed = True
        self._wake.set()
        if self._lock.acquire(timeout=0.4):
            try:
                self._f.close()
            finally:
                self._lock.release()

    @property
    def stats(self) -> dict[str, int]:
        return self._counters.snapshot()

    @property
    def connected(self) -> bool:
        return not self._closed and self._next is not None

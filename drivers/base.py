"""The device interface every driver implements, and the pieces drivers share.

The daemon codes against :class:`Device` only: ``read(timeout_s)`` returns a list of
:class:`~drivers.sample.Sample` (empty on timeout), ``close()`` returns promptly from any
thread, ``stats`` is a dict of integer counters, ``connected`` tells whether the port is
currently open.  Drivers never raise for bad bytes: they drop them, count them under a
``drops_<reason>`` counter and log them (rate-limited, with the raw bytes' ``repr``).

Shared helpers here:

* :class:`Counters`: thread-safe integer counters behind ``Device.stats``, declared up
  front (an undeclared name raises).
* :class:`Drops`: count a dropped input and log it, rate-limited (the one drop helper).
* :class:`SampleQueue`: the bounded queue between a reader thread and ``read()``.
* :class:`Timeline`: host arrival timestamps for devices that send no time, and the
  gap / duplicate / backwards detection of :class:`~drivers.sample.TimeFlags`.
* :func:`check_values`: the sanity screen (non-finite or physically absurd readings).
* :class:`RateLimitedLog`: at most one log line per reason and interval.
"""

from __future__ import annotations

import collections
import functools
import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Iterable

import numpy as np

from drivers.flow import DropOldestQueue, QueueClosed
from drivers.sample import NO_TIME_FLAGS, Sample, TimeFlags

if TYPE_CHECKING:
    from calib.model import HardSoftIron

__all__ = [
    "Device",
    "DeviceClosed",
    "DeviceOpenError",
    "DeviceUrlError",
    "DeviceContentError",
    "NotSupportedError",
    "DeviceNotConnected",
    "ParseError",
    "DROP_REASONS",
    "BASE_COUNTERS",
    "Counters",
    "UndeclaredCounter",
    "Drops",
    "SampleQueue",
    "Timeline",
    "SanityLimits",
    "DEFAULT_LIMITS",
    "check_values",
    "count_flags",
    "RateLimitedLog",
]


# -- exceptions --------------------------------------------------------------------------
class DeviceClosed(Exception):
    """``read()`` after ``close()``, or after the end of a finite source (file, duration)."""


class DeviceOpenError(OSError):
    """The port or file could not be opened at the very first attempt."""


class DeviceUrlError(ValueError):
    """An unknown scheme or a bad parameter in a device URL; the message lists what is accepted."""


class DeviceContentError(ValueError):
    """The source opened, but what it holds can never be read (an empty or binary file
    where a recording belongs): no retry will cure it."""


class NotSupportedError(Exception):
    """The device cannot do what was asked (e.g. write a calibration to a CSV stream)."""


class DeviceNotConnected(ConnectionError):
    """A command needs the port, which is currently lost (the driver is retrying)."""


class ParseError(ValueError):
    """A line or packet that is dropped; ``reason`` is the ``drops_<reason>`` counter name."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


# Every drop reason any driver uses; each appears in ``stats`` as ``drops_<reason>``.
DROP_REASONS: tuple[str, ...] = (
    "checksum",  # ASCII line whose 8-bit XOR or 16-bit CRC does not match
    "malformed",  # wrong number of fields, not a number, missing '*', truncated line
    "overlong",  # line longer than the limit without a terminator
    "non_ascii",  # bytes outside printable ASCII in a text line
    "nonfinite",  # NaN or infinite reading
    "absurd",  # reading beyond physical limits (see SanityLimits)
    "unknown",  # sentence type or binary field the driver does not know
    "queue_full",  # reader produced faster than the consumer read (oldest dropped)
)

# Counters present in every device's ``stats`` (zero until something happens).
BASE_COUNTERS: tuple[str, ...] = (
    "samples",
    *(f"drops_{r}" for r in DROP_REASONS),
    "time_gaps",
    "time_duplicates",
    "time_backwards",
    "reconnects",
    "disconnects",
    "crc_failures",
)


class UndeclaredCounter(KeyError):
    """A counter name that was not declared when the :class:`Counters` were made (a typo)."""


class Counters:
    """Integer counters shared between a reader thread and ``stats`` readers.

    The names are declared up front (``names``); counting one that was not declared raises
    :class:`UndeclaredCounter`, so a misspelt name fails loudly instead of quietly starting
    a new counter.
    """

    def __init__(self, names: Iterable[str] = BASE_COUNTERS) -> None:
        self._lock = threading.Lock()
        self._c: dict[str, int] = {n: 0 for n in names}

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self._c)

    def _undeclared(self, name: str) -> UndeclaredCounter:
        return UndeclaredCounter(f"counter {name!r} was not declared; declared: {', '.join(self._c)}")

    def inc(self, name: str, n: int = 1) -> None:
        with self._lock:
            if name not in self._c:
                raise self._undeclared(name)
            self._c[name] += n

    def add(self, values: dict[str, int]) -> None:
        with self._lock:
            for k in values:
                if k not in self._c:
                    raise self._undeclared(k)
            for k, v in values.items():
                self._c[k] += v

    def get(self, name: str) -> int:
        with self._lock:
            if name not in self._c:
                raise self._undeclared(name)
            return self._c[name]

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._c)


# -- sanity screen ----------------------------------------------------------------------
@dataclass(frozen=True)
class SanityLimits:
    """Readings beyond these are dropped as ``absurd`` (norms of the 3-vectors)."""

    max_gyro_rad_s: float = 50.0
    max_accel_m_s2: float = 200.0
    max_mag_uT: float = 2000.0
    min_temp_C: float = -80.0
    max_temp_C: float = 200.0

    def max_norm(self, attr: str) -> float:
        """The largest norm a reading of :class:`Sample` attribute ``attr`` (``gyro_rad_s``,
        ``accel_m_s2``, ``mag_uT``) may have."""
        return {"gyro_rad_s": self.max_gyro_rad_s, "accel_m_s2": self.max_accel_m_s2, "mag_uT": self.max_mag_uT}[attr]

    def temp_ok(self, temp_C: float) -> bool:
        return self.min_temp_C <= temp_C <= self.max_temp_C


DEFAULT_LIMITS = SanityLimits()


_VECTOR_FIELDS = (("gyro_rad_s", "gyro", "rad/s"), ("accel_m_s2", "accel", "m/s^2"), ("mag_uT", "mag", "uT"))


@functools.lru_cache(maxsize=16)
def _vector_checks(limits: SanityLimits) -> tuple[tuple[str, str, str, float], ...]:
    return tuple((attr, what, unit, limits.max_norm(attr)) for attr, what, unit in _VECTOR_FIELDS)


def check_values(s: Sample, limits: SanityLimits = DEFAULT_LIMITS) -> None:
    """Raise :class:`ParseError` (``nonfinite`` or ``absurd``) for unusable readings.

    Checks the sensor fields only; the time is the caller's business. One ``hypot`` per
    vector (no overflow for values near 1e308; NaN or infinite if any component is), the
    finiteness of the components looked at only when it fails the limit.
    """
    for attr, what, unit, lim in _vector_checks(limits):
        v = getattr(s, attr)
        if v is None:
            continue
        x, y, z = v.tolist()
        n = math.hypot(x, y, z)
        if not n <= lim:
            if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
                raise ParseError("nonfinite", f"{what} {[x, y, z]}")
            raise ParseError("absurd", f"|{what}| = {n:.4g} {unit} > {lim:g}")
    for x, what in ((s.temp_C, "temperature"), (s.pressure_kPa, "pressure")):
        if x is not None and not math.isfinite(x):
            raise ParseError("nonfinite", f"{what} {x}")
    if s.temp_C is not None and not limits.temp_ok(s.temp_C):
        raise ParseError("absurd", f"temperature {s.temp_C:.4g} C")
    if s.quat_device is not None and not np.all(np.isfinite(s.quat_device)):
        raise ParseError("nonfinite", f"quaternion {s.quat_device.tolist()}")


# -- logging ----------------------------------------------------------------------------
class RateLimitedLog:
    """Log at most one message per key every ``interval_s``; says how many were held back."""

    def __init__(self, logger: logging.Logger, interval_s: float = 5.0) -> None:
        self._log = logger
        self._interval = interval_s
        self._last: dict[str, float] = {}
        self._held: dict[str, int] = {}
        self._lock = threading.Lock()

    def log(self, level: int, key: str, msg: str, *args: object, exc_info: bool = False) -> None:
        now = time.monotonic()
        with self._lock:
            last = self._last.get(key)
            if last is not None and now - last < self._interval:
                self._held[key] = self._held.get(key, 0) + 1
                return
            held = self._held.pop(key, 0)
            self._last[key] = now
        if held:
            msg = msg + " (%d more like this in the last %.0f s)"
            args = (*args, held, self._interval)
        self._log.log(level, msg, *args, exc_info=exc_info)

    def warning(self, key: str, msg: str, *args: object) -> None:
        self.log(logging.WARNING, key, msg, *args)


class Drops:
    """The one way to drop bad input: count it under ``drops_<reason>`` and log it, rate-limited.

    At most one log line per reason every ``interval_s`` (with how many were held back),
    naming the source, the reason, the detail and the start of the raw input's ``repr``.

    Args:
        counters: where ``drops_<reason>`` is counted (the reason must be declared there).
        logger: where the lines go.
        name: the source named in each line (a device name such as ``vn100``).
        interval_s: the rate limit, per reason.
    """

    RAW_CHARS = 300  # raw bytes shown in a log line

    def __init__(self, counters: Counters, logger: logging.Logger | RateLimitedLog, name: str,
                 interval_s: float = 5.0) -> None:
        self.counters = counters
        self.log = logger if isinstance(logger, RateLimitedLog) else RateLimitedLog(logger, interval_s)
        self.name = name

    def drop(self, reason: str, detail: str = "", raw: object = None, n: int = 1) -> None:
        """Count ``n`` dropped items under ``drops_<reason>`` and log (rate-limited)."""
        self.counters.inc(f"drops_{reason}", n)
        if raw is None:
            self.log.warning(reason, "%s: dropped (%s: %s)", self.name, reason, detail)
        else:
            if isinstance(raw, (bytes, bytearray, memoryview, str)):
                raw = raw[: self.RAW_CHARS]
            self.log.warning(reason, "%s: dropped (%s: %s): %r", self.name, reason, detail, raw)

    def parse_error(self, e: ParseError, raw: object = None) -> None:
        """:meth:`drop` for a :class:`ParseError` (its reason and detail)."""
        self.drop(e.reason, e.detail, raw)


# -- timestamps -------------------------------------------------------------------------
_MIN_STEP_S = 1e-6
HOST_JITTER_S = 0.05  # arrival-time jitter tolerated before a host-timed step counts as a gap
_NO_FLAGS = NO_TIME_FLAGS
_FLAGS = {
    (g, d, b): TimeFlags(gap=g, duplicate=d, backwards=b)
    for g in (False, True)
    for d in (False, True)
    for b in (False, True)
}


class Timeline:
    """Timestamps and their checks for one stream of samples.

    *Host time.*  Devices that send no time are stamped with ``time.monotonic()`` at
    arrival.  Serial data arrives in bursts (USB latency timers hold several samples), so
    the ``n`` samples that arrive together at ``t_arrival`` are spread back over the
    interval since the previous sample, at most one nominal period apart:
    ``t_k = t_arrival - (n-1-k) * dt`` with ``dt = min(span / n, period)``.  Host times are
    therefore increasing, and a silence shows up as a gap before the first sample of the
    next burst.

    *Checks.*  A sample is a ``duplicate`` when its time equals the previous one,
    ``backwards`` when earlier, and a ``gap`` when the step exceeds ``gap_factor`` nominal
    periods (for host times, also more than the period plus :data:`HOST_JITTER_S`).  The
    nominal period is ``1 / rate_hz`` when the rate is known, else the median of recent
    steps (no gap is flagged before enough steps were seen).  Nothing is reset across a
    reconnect: the silence shows as a gap, a rebooted device's clock as ``backwards``.
    """

    def __init__(self, rate_hz: float | None = None, gap_factor: float = 1.5) -> None:
        self._fixed_period = None if rate_hz is None else 1.0 / float(rate_hz)
        self._period = self._fixed_period
        self._gap_factor = gap_factor
        self._prev: float | None = None
        self._host_prev: float | None = None
        self._steps: collections.deque[float] = collections.deque(maxlen=64)
        self._since_update = 0

    @property
    def period_s(self) -> float | None:
        """The nominal sample period in use (given or learned), s."""
        return self._period

    def host_times(self, n: int, t_arrival: float) -> list[float]:
        """Host timestamps for ``n`` samples that arrived together at ``t_arrival``."""
        if n <= 0:
            return []
        prev = self._host_prev
        if prev is None:
            dt = self._period or _MIN_STEP_S  # nothing to spread over yet
        else:
            dt = max(t_arrival - prev, 0.0) / n
            if self._period is not None:
                dt = min(dt, self._period)
        times = [t_arrival - (n - 1 - k) * dt for k in range(n)]
        last = prev
        for k, t in enumerate(times):  # strictly increasing, even with a coarse clock
            if last is not None and t <= last:
                times[k] = t = last + _MIN_STEP_S
            last = t
        self._host_prev = times[-1]
        return times

    def check(self, t: float, host_time: bool = False) -> TimeFlags:
        """Flags for a sample at ``t`` (s), compared with the previous one.

        ``host_time``: ``t`` is a host arrival time; steps up to :data:`HOST_JITTER_S`
        beyond the period are then normal (USB latency timers hold bytes ~16 ms).
        """
        prev = self._prev
        self._prev = t
        if prev is None:
            return _NO_FLAGS
        dt = t - prev
        if dt == 0.0:
            return _FLAGS[(False, True, False)]
        if dt < 0.0:
            return _FLAGS[(False, False, True)]
        if self._fixed_period is None:
            self._learn(dt)
        period = self._period
        if period is not None and dt > self._gap_factor * period:
            if not host_time or dt > period + HOST_JITTER_S:
                return _FLAGS[(True, False, False)]
        return _NO_FLAGS

    def _learn(self, dt: float) -> None:
        self._steps.append(dt)
        self._since_update += 1
        if len(self._steps) >= 8 and (self._period is None or self._since_update >= 16):
            self._since_update = 0
            s = sorted(self._steps)
            self._period = s[len(s) // 2]


def count_flags(counters: Counters, flags: TimeFlags) -> None:
    """Bump ``time_gaps`` / ``time_duplicates`` / ``time_backwards`` for ``flags``."""
    if flags is _NO_FLAGS:
        return
    if flags.gap:
        counters.inc("time_gaps")
    if flags.duplicate:
        counters.inc("time_duplicates")
    if flags.backwards:
        counters.inc("time_backwards")


# -- the queue between a reader thread and read() ---------------------------------------
class SampleQueue:
    """Bounded FIFO of samples (a :class:`~drivers.flow.DropOldestQueue`); when full the
    oldest are dropped and counted as ``drops_queue_full``.

    ``close()`` makes ``get()`` raise :class:`DeviceClosed` at once; ``finish()`` (end of
    data) lets ``get()`` return what is left, then raise.
    """

    def __init__(self, counters: Counters, maxlen: int = 20_000) -> None:
        self._q: DropOldestQueue[Sample] = DropOldestQueue(
            maxlen, on_drop=lambda gone: counters.inc("drops_queue_full", len(gone)))

    def put_many(self, samples: list[Sample]) -> None:
        if samples:
            self._q.put_many(samples)

    def get(self, timeout_s: float, max_items: int = 10_000) -> list[Sample]:
        try:
            return self._q.get_many(timeout_s, max_items)
        except QueueClosed as e:
            raise DeviceClosed("end of data" if e.finished else "device is closed") from None

    def finish(self) -> None:
        self._q.finish()

    def close(self) -> None:
        self._q.close()


# -- the interface ----------------------------------------------------------------------
class Device:
    """Base class of every device.  See the module docstring for the contract."""

    url: str = ""
    name: str = ""

    def read(self, timeout_s: float) -> list[Sample]:
        """Samples that arrived, ``[]`` after ``timeout_s`` without any.

        Raises :class:`DeviceClosed` after :meth:`close` or at the end of a finite source.
        """
        raise NotImplementedError

    def close(self) -> None:
        """Stop and release the port; prompt (< 0.5 s), idempotent, callable from any thread."""
        raise NotImplementedError

    @property
    def stats(self) -> dict[str, int]:
        """Integer counters: ``samples``, ``drops_<reason>``, ``time_*``, ``reconnects``..."""
        raise NotImplementedError

    @property
    def connected(self) -> bool:
        raise NotImplementedError

    def write_mag_calibration(self, cal: HardSoftIron, save: bool = False) -> str:
        """Write a hard/soft-iron calibration into the device (VN-100 only)."""
        raise NotSupportedError(
            f"{self.name or type(self).__name__}: writing a magnetometer calibration into the device "
            f"is supported by VN-100 devices only (vn100:// or vn100+binary://), not by {self.url!r}"
        )

    def write_imu_calibration(self, mag: HardSoftIron | None, gyro=None, accel=None, save: bool = False) -> str:
        """Write magnetometer, gyro and accelerometer compensation into the device (VN-100 only)."""
        raise NotSupportedError(
            f"{self.name or type(self).__name__}: writing a calibration into the device "
            f"is supported by VN-100 devices only (vn100:// or vn100+binary://), not by {self.url!r}"
        )

    def __enter__(self) -> "Device":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.url!r}>"

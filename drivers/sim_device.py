"""``sim://``: the IMU simulator of :mod:`drivers.sim` as a device (the embedded default).

Samples are generated in chunks on the caller's thread inside ``read()``.  With
``realtime=True`` sample ``i`` is released at ``start + i / rate_hz`` host time (on the
device's clock: the host's monotonic clock unless another is given) (a
consumer that falls behind receives the backlog in the next reads, as from a device's
buffer); with ``realtime=False`` every ``read()`` returns the next chunk at once.  Time
stamps are the simulator's (device time, starting at 0 s).  Magnetometer rows the
simulator did not sample (``mag_rate_hz`` below ``rate_hz``) have ``mag_uT = None``.

URL examples (parsed by :mod:`drivers.url`, opened by :func:`drivers.open_device`):
``sim://?scenario=fast_tumble&realism=1`` (real-sensor errors of
:meth:`drivers.sim.SimSettings.with_realism`: the magnetometer then comes at half the rate,
10 ms late), ``sim://?scenario=clip_magnet``, ``sim://?scenario=carried_past_magnet``.
"""

from __future__ import annotations

import logging
import math
import threading

from drivers.flow import REAL_CLOCK, Clock
from drivers.sim import SimChunk, SimSettings, Simulator
from drivers.base import (
    BASE_COUNTERS,
    DEFAULT_LIMITS,
    Counters,
    Device,
    DeviceClosed,
    Drops,
    ParseError,
    RateLimitedLog,
    Timeline,
    check_values,
    count_flags,
)
from drivers.sample import Sample

__all__ = ["SimDevice"]

log = logging.getLogger(__name__)

_MAX_PER_READ = 1000


class SimDevice(Device):
    """Simulated IMU.

    Args:
        url: the device URL.
        settings: the simulator settings.
        realtime: pace samples at their rate in host time.
        duration_s: end of data after this simulated time (None: forever).
        chunk: samples per ``read()`` when not real time.
        clock: the clock real time is paced on (default: the host's monotonic clock; a
            :class:`~drivers.flow.VirtualClock` in tests).
    """

    def __init__(self, url: str, settings: SimSettings, realtime: bool = True,
                 duration_s: float | None = None, chunk: int = 200, clock: Clock = REAL_CLOCK) -> None:
        self.url = url
        self.name = "sim"
        self.settings = settings
        self._sim = Simulator(settings)
        self._realtime = realtime
        self._rate = float(settings.rate_hz)
        self._end = None if duration_s is None else int(round(duration_s * self._rate))
        self._chunk = chunk
        self._counters = Counters(BASE_COUNTERS)
        self._drops = Drops(self._counters, RateLimitedLog(log), "sim")
        self._timeline = Timeline(self._rate)
        self._wake = threading.Event()
        self._closed = False
        self._clock = clock
        self._start = clock.now()

    @property
    def n_generated(self) -> int:
        return self._sim.n_generated

    def read(self, timeout_s: float) -> list[Sample]:
        clock = self._clock
        deadline = clock.now() + max(0.0, timeout_s)
        while True:
            if self._closed:
                raise DeviceClosed("device is closed")
            i = self._sim.n_generated
            if self._end is not None and i >= self._end:
                raise DeviceClosed(f"end of simulation ({self._end / self._rate:g} s)")
            if not self._realtime:
                n = self._chunk
                break
            now = clock.now()
            due = math.floor((now - self._start) * self._rate) + 1 - i
            if due > 0:
                n = min(due, _MAX_PER_READ)
                break
            wait = min(deadline, self._start + i / self._rate) - now
            if wait <= 0 and now >= deadline:
                return []
            clock.wait(self._wake, max(wait, 0.0))
        if self._end is not None:
            n = min(n, self._end - i)
        return self._to_samples(self._sim.generate(n))

    def _to_samples(self, c: SimChunk) -> list[Sample]:
        out = []
        mag_ok = ~(c.mag_uT != c.mag_uT).any(axis=1)  # rows without NaN
        for k in range(len(c)):
            t = float(c.t_s[k])
            flags = self._timeline.check(t)
            s = Sample(
                t_s=t,
                gyro_rad_s=c.gyro_rad_s[k].copy(),
                accel_m_s2=c.accel_m_s2[k].copy(),
                mag_uT=c.mag_uT[k].copy() if mag_ok[k] else None,
                temp_C=float(c.temp_C[k]),
                device_time=True,
                source="sim",
                time_flags=flags,
            )
            try:
                check_values(s, DEFAULT_LIMITS)
            except ParseError as e:
                self._drops.drop(e.reason, f"sample at t={t:.6f}: {e.detail}")
                continue
            count_flags(self._counters, flags)
            out.append(s)
        self._counters.inc("samples", len(out))
        return out

    def close(self) -> None:
        self._closed = True
        self._wake.set()

    @property
    def stats(self) -> dict[str, int]:
        return self._counters.snapshot()

    @property
    def connected(self) -> bool:
        return not self._closed

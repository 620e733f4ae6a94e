"""``sim://``: the IMU simulator of :mod:`drivers.sim` as a device (the embedded default).

Samples are generated in chunks on the caller's thread inside ``read()``.  With
``realtime=True`` sample ``i`` is released at ``start + i / rate_hz`` host time (on the
device's clock: the host's monotonic clock unless another is given) (a
consumer that falls behind receives the backlog in the next reads, as from a device's
buffer); the simulator is run :data:`AHEAD_S` ahead, in blocks, and the samples are held
until they fall due (one ``generate`` call costs about as much as a hundred samples, so
generating one sample per read cost ~0.6 ms a sample). ``release`` (ms, URL parameter;
default 20) releases the samples due together every so often, as a USB-serial adapter's
latency timer delivers a real IMU's bytes in bursts: the daemon then wakes 50 times a
second instead of once per sample, and each wake-up costs about as much as the work it
does (``tests/bench/bench_cpu.py``); ``release=0`` gives each sample at its own time. With ``realtime=False`` every
``read()`` returns the next chunk at once.  Time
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

import numpy as np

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
#: real time: how far ahead (s of device time) the simulator runs, in one ``generate`` call
AHEAD_S = 0.25
_EPS = 1e-9  # a clock's rounding, in the due count and the release instant alike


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
        release_s: real time: samples are released together every ``release_s`` of device
            time (each at the first multiple of it at or after its own time, so never
            early), as a USB-serial adapter's latency timer delivers a real IMU's bytes;
            0: each sample at its own time.
    """

    def __init__(self, url: str, settings: SimSettings, realtime: bool = True,
                 duration_s: float | None = None, chunk: int = 200, clock: Clock = REAL_CLOCK,
                 release_s: float = 0.0) -> None:
        if not (math.isfinite(release_s) and 0.0 <= release_s <= 1.0):
            raise ValueError(f"release_s must be within [0, 1] s, not {release_s!r}")
        self.url = url
        self.name = "sim"
        self.settings = settings
        self._sim = Simulator(settings)
        self._realtime = realtime
        self._rate = float(settings.rate_hz)
        self._release = float(release_s)
        self._end = None if duration_s is None else int(round(duration_s * self._rate))
        self._chunk = chunk
        self._counters = Counters(BASE_COUNTERS)
        self._drops = Drops(self._counters, RateLimitedLog(log), "sim")
        self._timeline = Timeline(self._rate)
        self._wake = threading.Event()
        self._closed = False
        self._clock = clock
        self._start = clock.now()
        self._ahead = max(1, int(math.ceil(AHEAD_S * self._rate)))
        self._block: list[Sample | tuple[float, ParseError]] = []  # generated; from _pos on not given out
        self._pos = 0
        self._given = 0  # samples given out (or dropped by the screen)
        lim = DEFAULT_LIMITS
        self._lims = (lim.max_gyro_rad_s, lim.max_accel_m_s2, lim.max_mag_uT, lim.min_temp_C, lim.max_temp_C)

    @property
    def n_generated(self) -> int:
        """Samples given out so far (those the screen dropped included)."""
        return self._given

    def read(self, timeout_s: float) -> list[Sample]:
        clock = self._clock
        deadline = clock.now() + max(0.0, timeout_s)
        while True:
            if self._closed:
                raise DeviceClosed("device is closed")
            i = self._given
            if self._end is not None and i >= self._end:
                raise DeviceClosed(f"end of simulation ({self._end / self._rate:g} s)")
            if not self._realtime:
                n = self._chunk
                break
            now = clock.now()
            release = self._release_time(i)
            due = math.floor((now - self._start) * self._rate + _EPS) + 1 - i
            if due > 0 and now >= release - _EPS:  # never a wait of nothing
                n = min(due, _MAX_PER_READ)
                break
            wait = min(deadline, release) - now
            if wait <= 0 and now >= deadline:
                return []
            clock.wait(self._wake, max(wait, 0.0))
        if self._end is not None:
            n = min(n, self._end - i)
        return self._take(n)

    def _release_time(self, i: int) -> float:
        """When sample ``i`` (device time ``i / rate``) may be given out, host time."""
        t = i / self._rate
        T = self._release
        if T > 0.0:
            t = math.ceil(t / T - _EPS) * T
        return self._start + t

    def _take(self, n: int) -> list[Sample]:
        """The next ``n`` samples: from the block generated ahead, generating the next
        block (real time: :data:`AHEAD_S` of samples, at least ``n``) when it runs out.
        Drops and counts are booked as the samples are given out."""
        out: list[Sample] = []
        counters = self._counters
        while n > 0:
            block = self._block
            if self._pos >= len(block):
                k = max(n, self._ahead) if self._realtime else n
                if self._end is not None:
                    k = min(k, self._end - self._sim.n_generated)
                block = self._block = self._screen(self._sim.generate(k))
                self._pos = 0
            a = self._pos
            b = min(len(block), a + n)
            for s in block[a:b]:
                if isinstance(s, Sample):
                    count_flags(counters, s.time_flags)
                    out.append(s)
                else:
                    t, e = s
                    self._drops.drop(e.reason, f"sample at t={t:.6f}: {e.detail}")
            self._pos = b
            self._given += b - a
            n -= b - a
        counters.inc("samples", len(out))
        return out

    def _screen(self, c: SimChunk) -> list[Sample | tuple[float, ParseError]]:
        """``c``'s rows as samples, or (time, why) for those :func:`check_values` refuses:
        the norms of the whole block at once, the rows outside the limits (or not finite)
        through :func:`check_values` itself for its verdict."""
        out: list[Sample | tuple[float, ParseError]] = []
        g, acc, m, temp = c.gyro_rad_s.copy(), c.accel_m_s2.copy(), c.mag_uT.copy(), c.temp_C
        mag_ok = ~(m != m).any(axis=1)  # rows without NaN
        g_lim, a_lim, m_lim, t_lo, t_hi = self._lims
        with np.errstate(over="ignore", invalid="ignore"):
            fine = ((np.sqrt((g * g).sum(axis=1)) <= g_lim) & (np.sqrt((acc * acc).sum(axis=1)) <= a_lim)
                    & (~mag_ok | (np.sqrt((m * m).sum(axis=1)) <= m_lim)) & (temp >= t_lo) & (temp <= t_hi))
        check = self._timeline.check
        for t, gk, ak, mk, tk, has_m, ok in zip(c.t_s.tolist(), g, acc, m, temp.tolist(), mag_ok.tolist(),
                                                fine.tolist()):
            s = Sample(t_s=t, gyro_rad_s=gk, accel_m_s2=ak, mag_uT=mk if has_m else None, temp_C=tk,
                       device_time=True, source="sim", time_flags=check(t))
            if not ok:
                try:
                    check_values(s, DEFAULT_LIMITS)
                except ParseError as e:
                    out.append((t, e))
                    continue
            out.append(s)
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

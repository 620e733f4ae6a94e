"""Flow control shared by the drivers (and meant for ``service/`` too).

* :class:`DropOldestQueue`: the bounded FIFO between a producer thread and a consumer;
  when full the oldest items are dropped (and reported), never the producer blocked.
* :class:`Backoff`: the delay between attempts to reopen something lost, doubling from a
  first delay up to a cap, back to the first delay after a success.
* :class:`Clock`: the time a paced source (``sim://``, ``file://?realtime=1``) runs on:
  :data:`REAL_CLOCK` (``time.monotonic()`` and real waits) for users, a
  :class:`VirtualClock` in tests (waits advance it at once: no wall time, deterministic).
"""

from __future__ import annotations

import collections
import math
import threading
import time
from typing import Callable, Generic, Iterable, Protocol, TypeVar

__all__ = ["DropOldestQueue", "QueueClosed", "Backoff", "Clock", "RealClock", "REAL_CLOCK", "VirtualClock"]

T = TypeVar("T")


class QueueClosed(Exception):
    """``get`` on a closed queue, or on a finished one once it is empty; ``finished`` tells which."""

    def __init__(self, message: str, finished: bool) -> None:
        super().__init__(message)
        self.finished = finished


class DropOldestQueue(Generic[T]):
    """Bounded FIFO; when full, the oldest items go to make room for the new ones.

    A second, unbounded *priority* lane (``put_priority``: control messages, replies) is
    never dropped and is served first.

    Args:
        maxlen: most items held in the normal lane (> 0).
        on_drop: called (under the queue's lock: keep it cheap) with the list of items
            dropped by a ``put``/``put_many``.

    Attributes ``enqueued`` (items put in the normal lane), ``dropped`` (items dropped) and
    ``high_water`` (most items ever held) are read without the lock (plain ints).

    ``close()`` makes ``get``/``get_many`` raise :class:`QueueClosed` at once (items
    discarded); ``finish()`` (end of data) lets them return what is left, then raise.
    """

    def __init__(self, maxlen: int, on_drop: Callable[[list[T]], None] | None = None) -> None:
        if int(maxlen) != maxlen or maxlen <= 0:
            raise ValueError(f"maxlen must be a positive integer, got {maxlen!r}")
        self.maxlen = int(maxlen)
        self._q: collections.deque[T] = collections.deque()
        self._prio: collections.deque[T] = collections.deque()
        self._cond = threading.Condition()
        self._on_drop = on_drop
        self._closed = False
        self._finished = False
        self.enqueued = 0
        self.dropped = 0
        self.high_water = 0

    def put(self, item: T) -> int:
        """Add one item; returns how many old items were dropped for it (0 or 1)."""
        return self.put_many((item,))

    def put_many(self, items: Iterable[T]) -> int:
        """Add items in order; returns how many old items were dropped for them."""
        with self._cond:
            before = len(self._q)
            self._q.extend(items)
            n = len(self._q)
            if n == before:
                return 0
            self.enqueued += n - before
            over = n - self.maxlen
            if over > 0:
                gone = [self._q.popleft() for _ in range(over)]
                self.dropped += over
                if self._on_drop is not None:
                    self._on_drop(gone)
                n = self.maxlen
            else:
                over = 0
            if n > self.high_water:
                self.high_water = n
            self._cond.notify_all()
            return over

    def put_priority(self, item: T, replaces: Callable[[T], bool] | None = None) -> None:
        """Add to the priority lane (never dropped, served before the normal lane).

        ``replaces``: a pending priority item for which it is true is replaced by ``item``
        in its place (the latest status of a kind wins, so a slow consumer holds at most
        one per kind and the lane stays bounded)."""
        with self._cond:
            if replaces is not None:
                for i, old in enumerate(self._prio):
                    if replaces(old):
                        self._prio[i] = item
                        self._cond.notify_all()
                        return
            self._prio.append(item)
            self._cond.notify_all()

    def get(self, timeout_s: float) -> T | None:
        """The next item (priority lane first), or None after ``timeout_s`` without one."""
        got = self.get_many(timeout_s, 1)
        return got[0] if got else None

    def get_many(self, timeout_s: float, max_items: int = 10_000) -> list[T]:
        """Up to ``max_items`` items (priority lane first), ``[]`` after ``timeout_s`` without any."""
        deadline = time.monotonic() + max(0.0, timeout_s)
        with self._cond:
            while True:
                if self._closed:
                    raise QueueClosed("queue is closed", finished=False)
                if self._prio or self._q:
                    out: list[T] = []
                    while self._prio and len(out) < max_items:
                        out.append(self._prio.popleft())
                    while self._q and len(out) < max_items:
                        out.append(self._q.popleft())
                    return out
                if self._finished:
                    raise QueueClosed("end of data", finished=True)
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return []
                self._cond.wait(remaining)

    def finish(self) -> None:
        """End of data: ``get`` returns what is left, then raises."""
        with self._cond:
            self._finished = True
            self._cond.notify_all()

    def close(self) -> None:
        """Discard everything; ``get`` raises from now on."""
        with self._cond:
            self._closed = True
            self._q.clear()
            self._prio.clear()
            self._cond.notify_all()

    def __len__(self) -> int:
        """Items in the normal lane."""
        with self._cond:
            return len(self._q)


class Backoff:
    """Delays between attempts: ``first_s``, doubling (``factor``) up to ``max_s``.

    ``next_delay()`` gives the delay to wait before the next attempt and lengthens the one
    after; ``reset()`` (after a success) starts again from ``first_s``::

        backoff = Backoff(0.1, 2.0)
        while not stop.wait(backoff.next_delay()):
            if try_again():
                backoff.reset()
                break
    """

    def __init__(self, first_s: float, max_s: float, factor: float = 2.0) -> None:
        for name, v in (("first_s", first_s), ("max_s", max_s), ("factor", factor)):
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ValueError(f"{name} must be a finite number, got {v!r}")
        if first_s <= 0.0 or max_s < first_s or factor < 1.0:
            raise ValueError(f"need 0 < first_s <= max_s and factor >= 1, got first_s={first_s!r}, "
                             f"max_s={max_s!r}, factor={factor!r}")
        self.first_s = float(first_s)
        self.max_s = float(max_s)
        self.factor = float(factor)
        self._delay = self.first_s

    @property
    def delay_s(self) -> float:
        """The delay ``next_delay()`` will return."""
        return self._delay

    def next_delay(self) -> float:
        d = self._delay
        self._delay = min(d * self.factor, self.max_s)
        return d

    def reset(self) -> None:
        self._delay = self.first_s


class Clock(Protocol):
    """What a paced source needs of time: a monotonic ``now()`` (s) and an interruptible wait."""

    def now(self) -> float:
        """Monotonic time, s."""
        ...

    def wait(self, event: threading.Event, timeout_s: float) -> bool:
        """Wait until ``event`` is set or ``timeout_s`` has passed on this clock; True if set."""
        ...


class RealClock:
    """The host's clock: ``time.monotonic()``, and ``event.wait`` for the waits."""

    def now(self) -> float:
        return time.monotonic()

    def wait(self, event: threading.Event, timeout_s: float) -> bool:
        return event.wait(max(0.0, timeout_s))

    def __repr__(self) -> str:
        return "RealClock()"


REAL_CLOCK = RealClock()


class VirtualClock:
    """A clock for tests: ``wait`` returns at once, having advanced the time by the timeout.

    A source paced on it runs as fast as it is read, with exactly the timing it would have
    on the host's clock (no scheduling noise).  Each wait advances by at least ``tick_s``
    so that a zero wait (a due time just past by float rounding) cannot spin forever.
    ``advance`` moves it on by hand (a consumer that is late).  Thread-safe; an event
    already set ends the wait without advancing.  ``waited_s`` totals the waits.
    """

    def __init__(self, start_s: float = 1000.0, tick_s: float = 1e-9) -> None:
        self._now = float(start_s)
        self._tick = float(tick_s)
        self._lock = threading.Lock()
        self.waits = 0
        self.waited_s = 0.0

    def now(self) -> float:
        with self._lock:
            return self._now

    def advance(self, dt_s: float) -> None:
        if not dt_s >= 0.0:
            raise ValueError(f"a clock does not go back: dt_s={dt_s!r}")
        with self._lock:
            self._now += dt_s

    def wait(self, event: threading.Event, timeout_s: float) -> bool:
        if event.is_set():
            return True
        dt = max(float(timeout_s), self._tick)
        with self._lock:
            self._now += dt
            self.waits += 1
            self.waited_s += dt
        return event.is_set()

    def __repr__(self) -> str:
        return f"VirtualClock(now={self.now()!r})"

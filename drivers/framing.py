"""Splitting a byte stream into text lines, with a length limit."""

from __future__ import annotations

from drivers.base import Counters

__all__ = ["LineFramer"]


class LineFramer:
    """Incremental line splitter: ``feed(bytes) -> [line, ...]``.

    Lines end at LF; a trailing CR is removed, empty lines are skipped.  A line longer
    than ``max_len`` bytes is dropped whole and counted once as ``drops_overlong`` (its
    bytes are discarded up to the next LF), so noise without line ends cannot grow the
    buffer.
    """

    def __init__(self, max_len: int, counters: Counters) -> None:
        self._max = max_len
        self._buf = b""
        self._discarding = False
        self._c = counters

    def reset(self) -> None:
        self._buf = b""
        self._discarding = False

    def feed(self, data: bytes) -> list[bytes]:
        if b"\n" not in data:
            if self._discarding:
                return []
            self._buf += data
            if len(self._buf) > self._max:
                self._c.inc("drops_overlong")
                self._buf = b""
                self._discarding = True
            return []
        parts = (self._buf + data).split(b"\n")
        rest = parts.pop()
        if self._discarding:
            parts[0] = b""  # the tail of an overlong line
            self._discarding = False
        out = []
        for p in parts:
            if p.endswith(b"\r"):
                p = p[:-1]
            if not p:
                continue
            if len(p) > self._max:
                self._c.inc("drops_overlong")
                continue
            out.append(p)
        if len(rest) > self._max:
            self._c.inc("drops_overlong")
            rest = b""
            self._discarding = True
        self._buf = rest
        return out

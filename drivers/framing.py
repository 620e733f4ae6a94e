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

    ``start`` (e.g. ``b"$"`` for VectorNav's ASCII sentences): a line may only begin
    with it, so an overlong run of noise is cut back to its last ``start`` byte instead of
    being discarded up to the next LF; a valid sentence that follows noise without a
    line end is kept (the caller resynchronises on the last ``start`` of a line).
    """

    def __init__(self, max_len: int, counters: Counters, start: bytes | None = None) -> None:
        if start is not None and len(start) != 1:
            raise ValueError(f"start must be one byte, got {start!r}")
        self._max = max_len
        self._buf = b""
        self._discarding = False
        self._c = counters
        self._start = start

    def reset(self) -> None:
        self._buf = b""
        self._discarding = False

    def _keepable_tail(self, line: bytes) -> bytes | None:
        """An overlong ``line``: counted; what may still be a line in it (from its last
        ``start`` on, if that fits), or None."""
        self._c.inc("drops_overlong")
        if self._start is not None:
            i = line.rfind(self._start, 1)
            if i > 0 and len(line) - i <= self._max:
                return line[i:]
        return None

    def _cut_overlong(self, rest: bytes) -> bytes:
        """``rest`` (no LF yet) grew past the limit: keep its keepable tail, else discard
        up to the next LF."""
        tail = self._keepable_tail(rest)
        if tail is None:
            self._discarding = True
            return b""
        return tail

    def feed(self, data: bytes) -> list[bytes]:
        if self._discarding:
            # the tail of an overlong line: skip to the next LF, or to a new start
            lf = data.find(b"\n")
            head = data if lf < 0 else data[:lf]
            i = head.rfind(self._start) if self._start is not None else -1
            if i >= 0:
                data = data[i:]
            elif lf < 0:
                return []
            else:
                data = data[lf + 1:]
            self._discarding = False
        if b"\n" not in data:
            self._buf += data
            if len(self._buf) > self._max:
                self._buf = self._cut_overlong(self._buf)
            return []
        parts = (self._buf + data).split(b"\n")
        rest = parts.pop()
        out = []
        for p in parts:
            if p.endswith(b"\r"):
                p = p[:-1]
            if not p:
                continue
            if len(p) > self._max:
                tail = self._keepable_tail(p)
                if tail is not None:
                    out.append(tail)  # noise, then a sentence: keep the sentence
                continue
            out.append(p)
        if len(rest) > self._max:
            rest = self._cut_overlong(rest)
        self._buf = rest
        return out

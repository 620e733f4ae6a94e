"""What a magnetic disturbance's approach taught the filter, to be undone at its detection.

A magnet coming closer is fused until its field is strong enough to fail the strength or
dip test (:class:`ahrs.aiding.mag_control.MagControl`); by then its readings have turned
the heading and moved the calibration. The filter notes here what each fused reading that
did not look as usual (``MagControl.normal``) changed, and clears the log at each one that
did: at the detection (``MagControl.onset``) the log is the approach, and its sums are what
the filter takes back. At most :data:`APPROACH_MAX_S` of it is kept.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

__all__ = ["ApproachLog", "APPROACH_MAX_S"]

#: a disturbance's approach undone at its detection: at most this long
APPROACH_MAX_S = 5.0


class ApproachLog:
    """Corrections of the readings since the last one that looked as usual."""

    __slots__ = ("_entries",)

    def __init__(self) -> None:
        # (time s, heading correction about world down rad, calibration correction or None)
        self._entries: deque[tuple[float, float, np.ndarray | None]] = deque()

    def __bool__(self) -> bool:
        return bool(self._entries)

    def clear(self) -> None:
        """A reading looked as usual: what came before it is not an approach."""
        self._entries.clear()

    def note(self, t_s: float, dpsi_rad: float, dcal: np.ndarray | None) -> None:
        """A fused reading that did not look as usual, at ``t_s``, turned the heading by
        ``dpsi_rad`` and moved the calibration by ``dcal`` (the calibration part of the
        error state; None when the calibration was not estimated)."""
        log = self._entries
        log.append((t_s, dpsi_rad, dcal))
        while t_s - log[0][0] > APPROACH_MAX_S:  # ends at the entry just appended
            log.popleft()

    def take(self) -> tuple[float, np.ndarray | None] | None:
        """The approach's total heading correction (rad) and calibration correction (None:
        none was estimated), and an empty log; None when there was no approach."""
        log = self._entries
        if not log:
            return None
        total = math.fsum(e[1] for e in log)
        moved = [e[2] for e in log if e[2] is not None]
        log.clear()
        return total, (np.sum(moved, axis=0) if moved else None)

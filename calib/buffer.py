"""A buffer of raw magnetometer samples balanced over directions.

Online calibrators keep a bounded set of samples spread over the sphere of field
directions, so that a vehicle that sits still (or keeps one heading) for an hour does not
flood the fit with one direction: ArduPilot's ``CompassCalibrator`` accepts a sample only
if it is far enough from the ones it has; NXP's sensor-fusion library and PJRC MotionCal
keep a fixed number of slots per region of the sphere. Here the sphere is cut into
``n_bins`` near-uniform cells (a Fibonacci lattice: J. H. Hannay & J. F. Nye 2004;
R. Swinbank & R. J. Purser 2006) and each cell keeps its ``per_bin`` newest samples.

The direction of a sample is that of ``raw - centre``, ``centre`` being the current
hard-iron estimate; when the estimate moves a lot, :meth:`DirectionBuffer.rebin` sorts the
kept samples again.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["fibonacci_directions", "nearest_bins", "DirectionBuffer"]


def fibonacci_directions(n: int) -> np.ndarray:
    """``n`` near-uniform unit vectors on the sphere (Fibonacci lattice), shape (n, 3)."""
    if n < 1:
        raise ValueError(f"need at least one direction, got {n}")
    i = np.arange(n, dtype=float) + 0.5
    z = 1.0 - 2.0 * i / n
    rho = np.sqrt(1.0 - z * z)
    phi = i * math.pi * (3.0 - math.sqrt(5.0))  # golden angle
    return np.column_stack([rho * np.cos(phi), rho * np.sin(phi), z])


def nearest_bins(vectors: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Index of the nearest direction (largest dot product) for each row of ``vectors``."""
    return np.argmax(np.atleast_2d(vectors) @ directions.T, axis=1)


class DirectionBuffer:
    """Raw magnetometer samples kept per direction bin, ``per_bin`` newest per bin.

    Storage is preallocated: ``(n_bins, per_bin, 3)`` samples plus a ring head and fill
    count per bin; :meth:`add` is O(1) and allocates only a few temporaries.

    Args:
        n_bins: number of direction bins (Fibonacci lattice).
        per_bin: samples kept per bin (the newest replace the oldest).
    """

    def __init__(self, n_bins: int = 100, per_bin: int = 4) -> None:
        if n_bins < 1 or per_bin < 1:
            raise ValueError(f"n_bins and per_bin must be positive, got {n_bins}, {per_bin}")
        self.n_bins = int(n_bins)
        self.per_bin = int(per_bin)
        self.directions = fibonacci_directions(self.n_bins)
        self._dirs_T = np.ascontiguousarray(self.directions.T)
        self._data = np.zeros((self.n_bins, self.per_bin, 3))
        self._seq = np.zeros((self.n_bins, self.per_bin), dtype=np.int64)  # insertion order
        self._head = [0] * self.n_bins  # next slot to write
        self._fill = [0] * self.n_bins  # slots in use
        self._count = 0
        self._visited = 0
        self._next_seq = 0

    # -- hot path ------------------------------------------------------------------------
    def add(self, raw_uT: np.ndarray, centre_uT: np.ndarray) -> bool:
        """Store ``raw_uT`` (3,) in the bin of the direction of ``raw_uT - centre_uT``.

        Returns False (sample not stored) when it coincides with the centre, so that it has
        no direction. Raises ValueError for non-finite values.
        """
        x, y, z = float(raw_uT[0]), float(raw_uT[1]), float(raw_uT[2])
        dx, dy, dz = x - float(centre_uT[0]), y - float(centre_uT[1]), z - float(centre_uT[2])
        s = dx + dy + dz
        if not math.isfinite(s) or not math.isfinite(x + y + z):
            raise ValueError("DirectionBuffer.add: sample or centre contains NaN or infinite values")
        if dx == 0.0 and dy == 0.0 and dz == 0.0:
            return False
        dt = self._dirs_T
        k = int((dx * dt[0] + dy * dt[1] + dz * dt[2]).argmax())
        h = self._head[k]
        row = self._data[k, h]
        row[0] = x
        row[1] = y
        row[2] = z
        self._seq[k, h] = self._next_seq
        self._next_seq += 1
        self._head[k] = (h + 1) % self.per_bin
        f = self._fill[k]
        if f < self.per_bin:
            if f == 0:
                self._visited += 1
            self._fill[k] = f + 1
            self._count += 1
        return True

    # -- queries -------------------------------------------------------------------------
    @property
    def count(self) -> int:
        """Samples held."""
        return self._count

    def coverage(self) -> float:
        """Share of bins holding at least one sample, 0-1."""
        return self._visited / self.n_bins

    def bin_counts(self) -> np.ndarray:
        """Samples held per bin, (n_bins,)."""
        return np.array(self._fill, dtype=int)

    def _mask(self) -> np.ndarray:
        return np.arange(self.per_bin)[None, :] < np.array(self._fill)[:, None]

    def samples(self) -> np.ndarray:
        """The held samples, (count, 3), a copy (grouped by bin)."""
        return self._data[self._mask()].copy()

    def clear(self) -> None:
        """Drop every sample."""
        self._head = [0] * self.n_bins
        self._fill = [0] * self.n_bins
        self._count = 0
        self._visited = 0

    def rebin(self, new_centre_uT: np.ndarray) -> None:
        """Re-assign the held samples to bins by their direction from ``new_centre_uT``.

        Each bin then keeps its ``per_bin`` newest samples (insertion order is kept), so
        samples can be dropped when several old bins fall into one new bin.
        """
        c = np.asarray(new_centre_uT, dtype=float).reshape(3)
        if not np.all(np.isfinite(c)):
            raise ValueError("DirectionBuffer.rebin: centre contains NaN or infinite values")
        mask = self._mask()
        pts = self._data[mask]
        seq = self._seq[mask]
        d = pts - c
        keep = np.any(d != 0.0, axis=1)
        pts, seq, d = pts[keep], seq[keep], d[keep]
        self.clear()
        if len(pts) == 0:
            return
        bins = nearest_bins(d, self.directions)
        order = np.lexsort((seq, bins))  # by bin, then oldest first
        bins, pts, seq = bins[order], pts[order], seq[order]
        counts = np.bincount(bins, minlength=self.n_bins)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        pos = np.arange(len(bins)) - starts[bins]  # position within its bin, oldest first
        first_kept = np.maximum(counts - self.per_bin, 0)
        sel = pos >= first_kept[bins]
        slot = (pos - first_kept[bins])[sel]
        self._data[bins[sel], slot] = pts[sel]
        self._seq[bins[sel], slot] = seq[sel]
        fill = np.minimum(counts, self.per_bin)
        self._fill = fill.tolist()
        self._head = (fill % self.per_bin).tolist()
        self._count = int(fill.sum())
        self._visited = int(np.count_nonzero(fill))

"""Does the active magnetometer calibration explain the recent readings, and does a stored one?

Two small parts the filter consults on every magnetometer reading:

* :class:`CalibrationHealth` watches the field-norm residual ``|M| / F - 1``, the dip error
  and the normalised innovation squared of the readings under the *active* calibration,
  over a slow window (about 15 s: "explains the recent readings") and a fast one (about
  0.5 s: "no longer fits", so the status drops within 2 s). ``cal_status`` of 2 or more
  is only allowed while it says so (:meth:`CalibrationHealth.verdict`).
* :class:`CalibrationMemory` keeps the last few accepted calibrations (a bank, most recent
  first) and a short window of raw readings. When the active calibration stops
  explaining the readings, :meth:`CalibrationMemory.best_match` tests each stored one on
  that window (field-norm and dip residual) and names the one that explains them, so the
  filter can switch back (a magnet clipped to the sensor, learned as a new hard iron, then
  removed).

Pure numpy; no clock (times are the samples' own).
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from calib.bank import BANK_MAX_ENTRIES, StoredCalibration
from calib.model import HardSoftIron
from calib.quality import STATUS_POLICY

__all__ = ["HealthSettings", "CalibrationHealth", "MemorySettings", "CalibrationMemory", "BankMatch"]


@dataclass(frozen=True)
class HealthSettings:
    """Thresholds of :class:`CalibrationHealth` (relative residuals in percent of the field)."""

    slow_tau_s: float = 15.0  # "the recent readings": exponential window of about this length
    fast_tau_s: float = 0.5  # "no longer fitting": reacts within a few of these
    explain_resid_pct: float = 4.0  # slow RMS of |M|/F - 1 at most this
    explain_dip_deg: float = 6.0  # slow RMS of the dip error at most this
    explain_nis: float = 12.0  # slow mean NIS (3 dof; chi-square mean 3) at most this
    misfit_resid_pct: float = 8.0  # fast RMS above this: the readings no longer fit
    misfit_dip_deg: float = 8.0  # fast RMS of the dip error above this: no longer fit
    # share of direction bins seen ("diverse enough motion"), unless given: the good level's
    # coverage of the one status policy
    min_coverage: float = STATUS_POLICY.good_min_coverage

    def __post_init__(self) -> None:
        for name in ("slow_tau_s", "fast_tau_s", "explain_resid_pct", "explain_dip_deg", "explain_nis",
                     "misfit_resid_pct", "misfit_dip_deg"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0.0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        if not 0.0 <= self.min_coverage <= 1.0:
            raise ValueError(f"min_coverage must be within [0, 1], got {self.min_coverage!r}")


class CalibrationHealth:
    """Windowed statistics of the readings under the active calibration."""

    def __init__(self, settings: HealthSettings = HealthSettings()) -> None:
        self.settings = settings
        self.reset()

    def reset(self) -> None:
        """Forget everything (a new calibration is active)."""
        # exponentially weighted means over the slow and the fast window, on irregular
        # samples: residual^2, dip error^2 (both windows), NIS (slow)
        self._slow_r2: float | None = None
        self._slow_dip2 = 0.0
        self._slow_nis: float | None = None
        self._fast_r2: float | None = None
        self._fast_dip2 = 0.0
        self._since: float | None = None
        self._t: float | None = None

    def update(self, t_s: float, resid: float, dip_err_deg: float, nis: float | None) -> None:
        """One reading: ``resid = |M| / F - 1``, the dip error (deg), the update's NIS (None
        when no update was formed). Every reading counts, disturbed or not: the question is
        whether the calibration explains what the sensor reads."""
        r2 = resid * resid
        d2 = dip_err_deg * dip_err_deg
        nis_ok = nis is not None and math.isfinite(nis)
        if self._t is None:
            self._since = t_s
            self._slow_r2 = self._fast_r2 = r2
            self._slow_dip2 = self._fast_dip2 = d2
            self._slow_nis = nis if nis_ok else None
            self._t = t_s
            return
        dt = max(0.0, t_s - self._t)
        self._t = t_s
        s = self.settings
        a_slow = 1.0 - math.exp(-dt / s.slow_tau_s)
        a_fast = 1.0 - math.exp(-dt / s.fast_tau_s)
        self._slow_r2 += a_slow * (r2 - self._slow_r2)
        self._slow_dip2 += a_slow * (d2 - self._slow_dip2)
        self._fast_r2 += a_fast * (r2 - self._fast_r2)
        self._fast_dip2 += a_fast * (d2 - self._fast_dip2)
        if nis_ok:
            self._slow_nis = nis if self._slow_nis is None else self._slow_nis + a_slow * (nis - self._slow_nis)

    @property
    def slow_resid_pct(self) -> float | None:
        v = self._slow_r2
        return None if v is None else 100.0 * math.sqrt(v)

    @property
    def fast_resid_pct(self) -> float | None:
        v = self._fast_r2
        return None if v is None else 100.0 * math.sqrt(v)

    def explains_closely(self) -> bool:
        """Every reading of the slow window, disturbed or not, within the excellent level's
        residual (:data:`calib.quality.STATUS_POLICY`): a field that varies along the path
        by more (a room's, a passing magnet's) also turns by about as much, which no
        calibration can see, so the heading is not known that well there. The filter's
        own residual average counts only the readings its field test accepted, and that
        test tightens with the average."""
        r = self.slow_resid_pct
        return r is not None and r < STATUS_POLICY.excellent_max_residual_pct

    def misfit(self) -> bool:
        """The readings of the last second or so do not fit the active calibration."""
        s = self.settings
        r, d = self._fast_r2, self._fast_dip2
        if r is None:
            return False
        return 100.0 * math.sqrt(r) > s.misfit_resid_pct or math.sqrt(d) > s.misfit_dip_deg

    def verdict(self, coverage: float, given: bool) -> tuple[bool, str]:
        """``(explains, why)``: whether the active calibration explains the recent readings
        after diverse enough motion (a given calibration needs no motion of its own)."""
        s = self.settings
        if self._t is None:
            return False, "no magnetometer readings yet"
        if self.misfit():
            return False, (f"readings no longer fit: field-norm residual {self.fast_resid_pct:.1f} %, "
                           f"dip error {math.sqrt(self._fast_dip2):.1f} deg over the last second")
        if self._t - self._since < min(5.0, s.slow_tau_s):
            return False, "checking the calibration against the readings"
        slow_r = self.slow_resid_pct
        if slow_r > s.explain_resid_pct:
            return False, f"field-norm residual {slow_r:.1f} % over the last {s.slow_tau_s:.0f} s"
        slow_d = math.sqrt(self._slow_dip2)
        if slow_d > s.explain_dip_deg:
            return False, f"dip spread {slow_d:.1f} deg over the last {s.slow_tau_s:.0f} s"
        nis = self._slow_nis
        if nis is not None and nis > s.explain_nis:
            return False, f"mean innovation test {nis:.1f} (3 dof) over the last {s.slow_tau_s:.0f} s"
        if not given and coverage < s.min_coverage:
            return False, f"motion not yet diverse enough (coverage {coverage:.0%})"
        return True, "calibration explains the recent readings"


@dataclass(frozen=True)
class MemorySettings:
    """Settings of :class:`CalibrationMemory`."""

    capacity: int = 6  # stored calibrations (4-8)
    window_s: float = 1.5  # readings a stored calibration is tested on
    min_readings: int = 12  # ... at least this many, spread over most of the window
    decimate_s: float = 0.05  # keep one reading per this interval
    match_resid_pct: float = 3.0  # a stored calibration explains the window: RMS residual below this
    match_dip_deg: float = 5.0  # ... and RMS dip error below this
    same_b_uT: float = 1.0  # two calibrations this close in b (and 1 % in C) are the same one

    def __post_init__(self) -> None:
        if not (isinstance(self.capacity, int) and 1 <= self.capacity <= BANK_MAX_ENTRIES):
            raise ValueError(f"capacity must be an integer within [1, {BANK_MAX_ENTRIES}], got {self.capacity!r}")
        for name in ("window_s", "decimate_s", "match_resid_pct", "match_dip_deg", "same_b_uT"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0.0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        if not (isinstance(self.min_readings, int) and self.min_readings >= 3):
            raise ValueError(f"min_readings must be an integer >= 3, got {self.min_readings!r}")


@dataclass(frozen=True)
class BankMatch:
    """A stored calibration that explains the recent readings."""

    index: int
    entry: StoredCalibration
    resid_pct: float
    dip_err_deg: float


class CalibrationMemory:
    """The bank of earlier calibrations and the recent readings to test them on."""

    def __init__(self, settings: MemorySettings = MemorySettings()) -> None:
        self.settings = settings
        self._entries: list[StoredCalibration] = []
        self._raw: deque[tuple[float, np.ndarray, np.ndarray]] = deque()
        self._last_t: float | None = None

    @property
    def entries(self) -> tuple[StoredCalibration, ...]:
        return tuple(self._entries)

    def set_entries(self, entries) -> None:
        """Replace the bank (e.g. from a calibration file), most recent first."""
        entries = list(entries)[: self.settings.capacity]
        for e in entries:
            if not isinstance(e, StoredCalibration):
                raise TypeError(f"bank entries must be StoredCalibration, got {type(e).__name__}")
        self._entries = entries

    def _same(self, a: StoredCalibration, b: StoredCalibration) -> bool:
        ca, cb = a.calibration, b.calibration
        if float(np.linalg.norm(np.asarray(ca.b_uT) - np.asarray(cb.b_uT))) > self.settings.same_b_uT:
            return False
        return float(np.abs(np.asarray(ca.C) - np.asarray(cb.C)).max()) < 0.01

    def remember(self, entry: StoredCalibration) -> None:
        """Put a calibration at the front of the bank (replacing a near-identical one)."""
        self._entries = [e for e in self._entries if not self._same(e, entry)]
        self._entries.insert(0, entry)
        del self._entries[self.settings.capacity:]

    def rescale(self, field_uT: float, s: float) -> None:
        """The entries learned under the reference strength ``field_uT`` (within 0.1 %),
        rescaled as the active calibration was: ``C / s``, the strength ``field_uT / s``."""
        out = []
        for e in self._entries:
            if e.field_uT is not None and abs(e.field_uT / field_uT - 1.0) <= 1e-3:
                cal = e.calibration
                e = dataclasses.replace(e, calibration=HardSoftIron(np.asarray(cal.C) / s, np.asarray(cal.b_uT)),
                                        field_uT=e.field_uT / s)
            out.append(e)
        self._entries = out

    def forget(self, index: int) -> StoredCalibration:
        return self._entries.pop(index)

    def push(self, t_s: float, raw_uT: np.ndarray, down_body: np.ndarray) -> None:
        """One raw reading with the world vertical seen in the body (for the dip)."""
        s = self.settings
        if self._last_t is not None and 0.0 <= t_s - self._last_t < s.decimate_s:
            return
        self._last_t = t_s
        self._raw.append((t_s, raw_uT.copy(), down_body.copy()))
        while self._raw and t_s - self._raw[0][0] > s.window_s:
            self._raw.popleft()

    def _window(self) -> tuple[np.ndarray, np.ndarray] | None:
        s = self.settings
        if len(self._raw) < s.min_readings or self._raw[-1][0] - self._raw[0][0] < 0.7 * s.window_s:
            return None
        raw = np.array([r for _, r, _ in self._raw])
        down = np.array([d for _, _, d in self._raw])
        return raw, down

    @staticmethod
    def _score(entry: StoredCalibration, raw: np.ndarray, down: np.ndarray, field_uT: float,
               dip_deg: float) -> tuple[float, float]:
        M = entry.calibration.apply(raw)
        F = np.linalg.norm(M, axis=1)
        ref = entry.field_uT if entry.field_uT is not None else field_uT
        resid = 100.0 * math.sqrt(float(np.mean((F / ref - 1.0) ** 2)))
        sin_dip = np.clip(np.sum(M * down, axis=1) / np.maximum(F, 1e-9), -1.0, 1.0)
        dip_err = math.sqrt(float(np.mean((np.degrees(np.arcsin(sin_dip)) - dip_deg) ** 2)))
        return resid, dip_err

    def best_match(self, field_uT: float, dip_deg: float) -> BankMatch | None:
        """The stored calibration that best explains the recent readings, if one does."""
        w = self._window()
        if w is None or not self._entries:
            return None
        raw, down = w
        s = self.settings
        best: BankMatch | None = None
        for i, e in enumerate(self._entries):
            resid, dip_err = self._score(e, raw, down, field_uT, dip_deg)
            if resid < s.match_resid_pct and dip_err < s.match_dip_deg and (best is None or resid < best.resid_pct):
                best = BankMatch(i, e, resid, dip_err)
        return best

"""Rest source: at rest the mean gyro reading observes the gyro bias (zero-rate update, ZARU).

Control and fusion share one module (PX4 keeps its ``ZeroGyroUpdate`` in one class too):
the fusion is a direct observation of three states (constant Jacobian, identity on the
gyro bias), a dozen lines that a module of its own would only scatter; everything that
decides (the low-passes, the rest timer, the averaging window) is :class:`RestControl`.
"""

from __future__ import annotations

import numpy as np

from ahrs.aiding.record import AidSourceRecord, RejectReason, idle_record
from ahrs.index import IDX
from ahrs.types import FilterSettings

__all__ = ["RestControl", "zaru_rows", "REST_GAIN_MASK"]

_NAME = "rest"
_NOT_SAMPLED = idle_record(_NAME, RejectReason.NOT_SAMPLED)
_MOVING = idle_record(_NAME, RejectReason.MOVING)
_SETTLING = idle_record(_NAME, RejectReason.SETTLING)
_COLLECTING = idle_record(_NAME, RejectReason.COLLECTING)

_LP_TAU_S = 0.2  # low-passes of the rest test
_MIN_SPAN_S = 0.2  # a zero-rate update averages at least this long ...
_MIN_SAMPLES = 5  # ... and this many readings
_RATE_FLOOR_RAD_S = 2.0e-3  # 1-sigma floor of the mean rate (unmodelled slow motion)

#: The zero-rate update moves the gyro bias only.
REST_GAIN_MASK = np.zeros(IDX.dim)
REST_GAIN_MASK[IDX.gyro_bias] = 1.0
REST_GAIN_MASK.setflags(write=False)

_H = np.zeros((3, IDX.dim))
_H[:, IDX.gyro_bias] = np.eye(3)
_H.setflags(write=False)


class RestControl:
    """Rest detection and the averaging window of the zero-rate update.

    Rest means a small *and* steady rate (the low-passed rate, bias removed, below
    ``rest_gyro_rad_s``) and a steady specific force (within ``rest_accel_m_s2`` of its
    low-pass), for ``rest_min_s``; slow but real rotation must not become "bias". Then
    the readings are averaged over windows of at least 0.2 s and 5 samples, each window
    one update. It runs at every sample: its states are floats (tuples), no array.
    """

    __slots__ = ("_gyro_sq", "_accel_sq", "_min_s", "rest_s", "at_rest", "_sum", "_n", "_t0", "_gyro_lp",
                 "_accel_lp", "record")

    def __init__(self, settings: FilterSettings) -> None:
        self._gyro_sq = settings.rest_gyro_rad_s**2
        self._accel_sq = settings.rest_accel_m_s2**2
        self._min_s = settings.rest_min_s
        self.rest_s = 0.0  # how long the body has been still, s
        self.at_rest = False  # still for rest_min_s
        self._sum = (0.0, 0.0, 0.0)
        self._n = 0
        self._t0: float | None = None
        self._gyro_lp: tuple[float, float, float] | None = None
        self._accel_lp: tuple[float, float, float] | None = None
        self.record: AidSourceRecord = _NOT_SAMPLED  # this step's record

    def interrupt(self) -> None:
        """A gap in the data: rest starts anew."""
        self.rest_s = 0.0
        self.at_rest = False
        self._n = 0

    def control(self, gyro, accel, dt: float, t_s: float, gyro_bias) -> tuple[np.ndarray, float] | None:
        """Run the rest test on this sample (``gyro``, ``accel`` and ``gyro_bias``:
        3-sequences of floats, or None for an absent reading); ``(mean rate, window
        span)`` when a zero-rate update is due now, else None (with this step's record
        set)."""
        if gyro is None:
            self.record = _NOT_SAMPLED
            return None
        a_lp = dt / _LP_TAU_S if dt > 0.0 else 0.0
        if not a_lp < 1.0:  # min(1, a) without its call
            a_lp = 1.0
        g0, g1, g2 = gyro
        lp = self._gyro_lp
        if lp is None:
            lp = self._gyro_lp = (g0, g1, g2)
        else:
            l0, l1, l2 = lp
            lp = self._gyro_lp = (l0 + a_lp * (g0 - l0), l1 + a_lp * (g1 - l1), l2 + a_lp * (g2 - l2))
        w0, w1, w2 = lp[0] - gyro_bias[0], lp[1] - gyro_bias[1], lp[2] - gyro_bias[2]
        still = w0 * w0 + w1 * w1 + w2 * w2 < self._gyro_sq
        if accel is not None:
            a0, a1, a2 = accel
            lp = self._accel_lp
            if lp is None:
                lp = self._accel_lp = (a0, a1, a2)
            else:
                l0, l1, l2 = lp
                lp = self._accel_lp = (l0 + a_lp * (a0 - l0), l1 + a_lp * (a1 - l1), l2 + a_lp * (a2 - l2))
            d0, d1, d2 = a0 - lp[0], a1 - lp[1], a2 - lp[2]
            still = still and d0 * d0 + d1 * d1 + d2 * d2 < self._accel_sq
        if not still:
            self.rest_s = 0.0
            self.at_rest = False
            self._n = 0
            self.record = _MOVING
            return None
        self.rest_s += dt
        self.at_rest = self.rest_s >= self._min_s
        if not self.at_rest:
            self._n = 0
            self.record = _SETTLING
            return None
        if self._n == 0:
            self._t0 = t_s
            self._sum = (0.0, 0.0, 0.0)
        s0, s1, s2 = self._sum
        self._sum = (s0 + g0, s1 + g1, s2 + g2)
        self._n += 1
        span = t_s - self._t0
        if span >= _MIN_SPAN_S and self._n >= _MIN_SAMPLES:
            n = self._n
            mean = np.array((self._sum[0] / n, self._sum[1] / n, self._sum[2] / n))
            self._n = 0
            return mean, span
        self.record = _COLLECTING
        return None

    def fused(self, y: np.ndarray, S: np.ndarray, nis: float) -> None:
        """Record the zero-rate update just applied."""
        self.record = AidSourceRecord(_NAME, y, S.diagonal().copy(), nis, None, True, None)


def zaru_rows(mean_rate: np.ndarray, gyro_bias: np.ndarray, span_s: float,
              settings: FilterSettings) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Innovation, Jacobian (read-only) and noise variances (the diagonal of ``R``) of the
    zero-rate update: the mean rate over ``span_s`` observes the gyro bias, with
    white-noise variance ``N^2 / span``."""
    var = settings.gyro_noise_rad_s_sqrt_hz**2 / span_s + _RATE_FLOOR_RAD_S**2
    return mean_rate - gyro_bias, _H, np.full(3, var)

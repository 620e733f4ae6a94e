"""Online estimate of how far the magnetometer lags the gyro.

Many IMUs sample or filter the magnetometer later than the gyro (BROAD's IMU: about
13 ms; a VN-100's magnetometer runs at a lower internal rate). A reading taken ``tau``
late shows a world-fixed field as it was seen ``tau`` ago; the body-frame field turns as
``dM/dt = -w x M``, so the reading is ``M(t - tau) ~ M(t) + tau (w x M)``. The innovation
of the uncompensated reading, ``y = M_read - R^T m_world``, therefore holds ``tau (w x M)``
plus heading errors and field errors that do not follow ``w x M`` over varied motion; the
least-squares slope of ``y`` on ``g = w x M`` is the lag:

    tau = sum(y . g) / sum(g . g)

accumulated with exponential forgetting over ``window_s`` of rotation faster than
``min_rate_rad_s`` (slow rotation carries no information about the lag), and held
within ``[0, max_s]``. Until enough rotation has been seen the estimate stays at its
start value (0: no compensation). The estimate runs 20-25 % short on the simulator (9-10 ms
for 12 ms): the attitude partly follows the lagged field, which hides some of the lag from
the innovations; what it finds still removes most of the lag's heading error.
"""

from __future__ import annotations

import math

import numpy as np

from ahrs.quat import cross3

__all__ = ["MagDelayEstimator"]


class MagDelayEstimator:
    """Least-squares lag of the magnetometer behind the gyro, with forgetting."""

    __slots__ = ("window_s", "max_s", "min_rate2", "min_info", "_yg", "_gg", "_t", "delay_s")

    def __init__(self, window_s: float = 60.0, max_s: float = 0.1, min_rate_rad_s: float = 0.5,
                 min_info_uT2_s: float = 2.0e4) -> None:
        if not (math.isfinite(window_s) and window_s > 0.0):
            raise ValueError(f"window_s must be positive, got {window_s!r}")
        if not (math.isfinite(max_s) and max_s > 0.0):
            raise ValueError(f"max_s must be positive, got {max_s!r}")
        self.window_s = window_s
        self.max_s = max_s
        self.min_rate2 = min_rate_rad_s * min_rate_rad_s
        # information needed before the estimate is used: sum |w x M|^2 dt, (uT/s)^2 s;
        # 2e4 is about 10 s of 1 rad/s with a 45 uT field
        self.min_info = min_info_uT2_s
        self._yg = 0.0
        self._gg = 0.0
        self._t: float | None = None
        self.delay_s = 0.0

    def update(self, t_s: float, w_body: np.ndarray, M_uT: np.ndarray, innovation_uT: np.ndarray) -> float:
        """One reading at ``t_s``: the bias-corrected rate (rad/s), the calibrated field
        ``M`` and the innovation of the uncompensated reading, both in the calibrated frame
        (uT). Returns the current estimate (s)."""
        last, self._t = self._t, t_s
        dt_s = 0.0 if last is None else min(t_s - last, 1.0)
        if not dt_s > 0.0 or float(w_body @ w_body) < self.min_rate2:
            return self.delay_s
        g = cross3(w_body, M_uT)
        keep = math.exp(-dt_s / self.window_s)
        self._yg = keep * self._yg + float(innovation_uT @ g) * dt_s
        self._gg = keep * self._gg + float(g @ g) * dt_s
        if self._gg >= self.min_info:
            self.delay_s = min(self.max_s, max(0.0, self._yg / self._gg))
        return self.delay_s

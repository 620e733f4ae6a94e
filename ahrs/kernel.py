"""The EKF's dense covariance arithmetic: a numpy reference and its compiled twin.

Five functions carry most of the arithmetic of a measurement update (issue 13's profile:
about 80 small numpy operations per update, each costing more in call overhead than in
arithmetic on a 19-state covariance):

* :func:`accel_rows`, :func:`mag_rows` -- the measurement rows and innovations of
  :mod:`ahrs.models` (whose Jacobians are checked against finite differences);
* :func:`predict_cov` -- the structured ``F P F^T + Q dt`` of one covariance prediction;
* :func:`innovation` -- ``P H^T`` and ``S = H P H^T + R``;
* :func:`joseph_update` -- filterpy's Joseph-form update with a gain mask and a tilt-only
  projection (see :class:`ahrs.filter._ErrorStateEKF`).

Each has a reference implementation here in numpy (``*_py``), and the same function in C
(``ahrs/_kernel.c``, built by the package's install as an optional extension). The
module-level names are the C ones when the extension is importable, else the references;
``AHRS_KERNEL=python`` in the environment picks the references even when it is built
(``KERNEL`` says which is in use). ``tests/test_ahrs_kernel.py`` checks that the two agree
(each function on random inputs, and the filter's whole output over simulated runs and the
golden recordings, to 1e-9).
"""

from __future__ import annotations

import os

import numpy as np

from ahrs.index import IDX
from ahrs.models import accel_rows as _accel_model
from ahrs.models import attitude_transition
from ahrs.models import mag_rows as _mag_model
from calib.model import SYM6_INDEX

__all__ = ["KERNEL", "FUNCTIONS", "predict_cov", "innovation", "joseph_update", "mag_rows", "accel_rows", "predict_cov_py",
           "innovation_py", "joseph_update_py", "mag_rows_py", "accel_rows_py", "compiled"]

_ATT = IDX.attitude


def _diagonal(A: np.ndarray) -> np.ndarray:
    """A writable view of the diagonal of the square C-contiguous ``A`` (``d = _diagonal(A);
    d += v`` costs a third of ``A[np.diag_indices(n)] += v``, the same sums)."""
    if not A.flags.c_contiguous:
        raise ValueError("_diagonal needs a C-contiguous matrix")  # reshape would copy
    return A.reshape(-1)[:: A.shape[0] + 1]


def predict_cov_py(P: np.ndarray, wdt: np.ndarray, dt: float, dT: float, qd: np.ndarray, k: float) -> None:
    """One covariance prediction over ``dt``, in place: the body turned by ``wdt`` (rad,
    body frame), the temperature changed by ``dT`` (C), ``qd`` the diagonal process noise
    per second, ``k`` the rate-proportional attitude noise (``gyro_scale_noise_sqrt_s``).

    ``F P F^T`` with ``F = I`` except the attitude rows ``[I - [wdt]x, -I dt, 0]`` and, when
    ``dT``, the hard-iron rows ``+ dT`` times the temperature-slope rows; then
    ``diag(P) += qd dt``, and ``k^2 |wdt|^2 / dt`` on the attitude diagonal."""
    a, g = IDX.attitude, IDX.gyro_bias
    # first-order exp(-[w dt]x): the angle per prediction is small (< 0.05 rad)
    Ftt = attitude_transition(wdt)
    A = Ftt @ P[a, :] - dt * P[g, :]
    Aa = A[:, a] @ Ftt.T - dt * A[:, g]
    P[a, :] = A
    P[:, a] = A.T
    P[a, a] = Aa
    if dT:
        h, kk = IDX.hard_iron, IDX.hard_iron_tempco
        P[h, :] += dT * P[kk, :]
        P[:, h] += dT * P[:, kk]
    diag = _diagonal(P)
    diag += qd * dt
    if k > 0.0 and dt > 0.0:
        diag[_ATT] += (k * k) * float(wdt @ wdt) / dt


def innovation_py(P: np.ndarray, H: np.ndarray, Rd: np.ndarray, PHT: np.ndarray, S: np.ndarray) -> None:
    """``PHT = P H^T`` and ``S = H P H^T + diag(Rd)``, written into ``PHT`` (dim x m) and
    ``S`` (m x m)."""
    np.matmul(P, H.T, out=PHT)
    np.matmul(H, PHT, out=S)
    d = _diagonal(S)
    d += Rd


def joseph_update_py(P: np.ndarray, PHT: np.ndarray, S: np.ndarray, y: np.ndarray, mask: np.ndarray | None,
                     tilt_rows: int, down_body: np.ndarray | None, x: np.ndarray, SI: np.ndarray,
                     K: np.ndarray) -> float:
    """Joseph-form update ``P = (I-KH) P (I-KH)^T + K R K^T`` valid for any gain, in place;
    the gain ``K``, ``SI = S^-1`` and the correction ``x = K y`` written into their
    arrays; returns the NIS ``y^T S^-1 y``.

    ``mask`` (dim,) of 0/1 zeroes the gain rows of considered states. The first
    ``tilt_rows`` measurement rows (the accelerometer) may not turn the heading: their
    attitude gain is projected off ``down_body`` (the world vertical in the body).
    Raises :class:`numpy.linalg.LinAlgError` for a singular ``S``."""
    SI[...] = np.linalg.inv(S)
    np.matmul(PHT, SI, out=K)
    if mask is not None:
        K *= mask[:, None]
    if tilt_rows:
        Ka = K[IDX.attitude, 0:tilt_rows]
        Ka -= down_body[:, None] * (down_body @ Ka)[None, :]  # np.outer's products, without its call
    np.matmul(K, y, out=x)
    # (I-KH) P (I-KH)^T + K R K^T expanded with PHT = P H^T and S = H P H^T + R:
    # P - K PHT^T - PHT K^T + K S K^T, the same for any K at (m x dim) cost instead of
    # two (dim x dim) products
    KPHt = K @ PHT.T
    Pn = P - KPHt - KPHt.T + (K @ S) @ K.T
    P[...] = 0.5 * (Pn + Pn.T)
    return float(y @ SI @ y)


def mag_rows_py(mag: np.ndarray, Rt: np.ndarray, D: np.ndarray, b_uT: np.ndarray, strength_uT: float,
                dip_rad: float, tilt_coupling: bool, H: np.ndarray, y: np.ndarray) -> None:
    """The magnetometer's rows: ``H`` (3 x dim) of :func:`ahrs.models.mag_rows` written
    whole (attitude, hard iron, soft iron, dip; zero elsewhere as the caller gave it) and
    the innovation ``y = mag - (D R^T m_w + b)``."""
    y[:] = mag - _mag_model(Rt, D, b_uT, strength_uT, dip_rad, H, tilt_coupling)


def accel_rows_py(accel: np.ndarray, Rt: np.ndarray, gravity_m_s2: float, H: np.ndarray, y: np.ndarray) -> None:
    """The accelerometer's rows: the attitude block of ``H`` (3 x dim) of
    :func:`ahrs.models.accel_rows` and the innovation ``y = accel - R^T g_w``."""
    y[:] = accel - _accel_model(Rt, gravity_m_s2, H)


#: The kernel's functions by name; each has its reference ``NAME_py`` here (tests swap the
#: reference in by these names).
FUNCTIONS = ("predict_cov", "innovation", "joseph_update", "mag_rows", "accel_rows")
predict_cov, innovation, joseph_update = predict_cov_py, innovation_py, joseph_update_py
mag_rows, accel_rows = mag_rows_py, accel_rows_py
KERNEL = "python"
compiled = None  # the extension module when built and in use
if os.environ.get("AHRS_KERNEL", "").strip().lower() != "python":
    try:
        from ahrs import _kernel as compiled  # type: ignore[attr-defined]
    except ImportError:  # not built (no compiler at install): the references
        compiled = None
    if compiled is not None:
        compiled.set_layout(IDX.dim, IDX.attitude.start, IDX.gyro_bias.start, IDX.hard_iron.start,
                            IDX.soft_iron.start, IDX.field_dip.start, IDX.hard_iron_tempco.start,
                            tuple(i for pair in SYM6_INDEX for i in pair), np.linalg.LinAlgError)
        predict_cov, innovation, joseph_update = compiled.predict_cov, compiled.innovation, compiled.joseph_update
        mag_rows, accel_rows = compiled.mag_rows, compiled.accel_rows
        KERNEL = "c"

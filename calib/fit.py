"""Batch hard/soft-iron fits of raw magnetometer data ``H`` (N, 3), uT.

All fits return the calibration of the VectorNav model ``M = C (H - b)``
(:class:`calib.model.HardSoftIron`) plus fit statistics.

References:
  * VectorNav, *AN012 Magnetometer hard & soft iron calibration* (application note /
    knowledge-base notes): the model, the 2-D worked example (ellipse centred at
    (200, 100) mGauss, major axis 30 deg from body x, axis ratio 1.5) and the
    "keep the minor axis" normalisation.
  * Q. Li, J. G. Griffiths, "Least squares ellipsoid specific fitting", Proc. Geometric
    Modeling and Processing, 2004: algebraic quadric fit of ellipsoids. We use the
    unconstrained general quadric (smallest right singular vector of the design matrix,
    on centred and scaled data) and *reject* non-ellipsoids instead of constraining.
  * Sphere fit: the linear least-squares form ``|H|^2 = 2 H.b + (r^2 - |b|^2)``
    (Kasa fit), as used by most hard-iron calibrators.
  * ArduPilot ``CompassCalibrator::fit_acceptable()``: the acceptance limits of
    :class:`FitLimits` (field radius 150-950 mGauss there, soft-iron diagonal 0.2-5,
    off-diagonals below 1, offsets below ``COMPASS_OFFS_MAX`` = 1800 mGauss).

Uncertainty: ``b_sigma_uT`` comes from the least-squares covariance
``s^2 (J^T J)^-1`` of the *geometric* residual ``|C (H - b)| - r`` at the solution
(``J`` its Jacobian over all the fitted parameters, ``s^2`` the residual variance with
``N - p`` degrees of freedom). It is the 1-sigma of ``b`` as a Monte-Carlo run of the fit
shows it for white noise on well-spread data (tested).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calib.model import HardSoftIron

__all__ = [
    "FitError",
    "FitResult",
    "FitLimits",
    "fit_sphere",
    "fit_ellipsoid",
    "fit_ellipse2d",
    "fit_acceptable",
    "sqrtm_spd",
    "MIN_SAMPLES",
]

#: Fewest samples each fit accepts: about twice its parameter count, so that the residual
#: and the covariance of the fit mean something.
MIN_SAMPLES = {"sphere": 8, "ellipsoid": 18, "ellipse2d": 10}

# Smallest/largest spread of the centred data below which the points count as coplanar
# (3-D fits) or collinear (2-D fit).
_FLATNESS_MIN = 0.01


class FitError(ValueError):
    """The data cannot give the requested fit (too few points, coplanar, not an ellipsoid...)."""


@dataclass(frozen=True)
class FitResult:
    """A batch fit.

    Attributes:
        calibration: the fitted ``M = C (H - b)``.
        model: ``"sphere"``, ``"ellipsoid"`` or ``"ellipse2d"``.
        field_uT: mean ``|M|`` of the fitted data after calibration (in the data's units).
        residual_uT_rms: RMS of ``|M| - field_uT`` over the fitted data.
        b_sigma_uT: (3,) 1-sigma of ``b`` from the least-squares covariance.
        n_samples: number of samples fitted.
    """

    calibration: HardSoftIron
    model: str
    field_uT: float
    residual_uT_rms: float
    b_sigma_uT: np.ndarray
    n_samples: int

    @property
    def residual_pct(self) -> float:
        """``residual_uT_rms`` as a percentage of ``field_uT``."""
        return 100.0 * self.residual_uT_rms / self.field_uT


@dataclass(frozen=True)
class FitLimits:
    """Acceptance limits of a fit, after ArduPilot's ``CompassCalibrator::fit_acceptable``.

    Apply them to a fit normalised to the field (``normalize="field"`` or a field strength),
    so that the diagonal of ``C`` is near 1 for a healthy installation.

    Attributes:
        field_min_uT, field_max_uT: accepted compensated field strength (ArduPilot 150-950
            mGauss; Earth's field is 22-67 uT).
        diag_min, diag_max: accepted range of each diagonal entry of C.
        offdiag_max: bound on ``|C[i, j]|``, i != j.
        hard_iron_max_uT: bound on each ``|b_i|`` (ArduPilot COMPASS_OFFS_MAX 1800 mGauss).
        residual_max_pct: bound on the RMS residual, percent of the field.
        condition_max: bound on the 2-norm condition number of C (axis ratio of the raw
            ellipsoid); 5 already means one axis 5 times shorter than another.
        min_samples: fewest samples.
    """

    field_min_uT: float = 15.0
    field_max_uT: float = 100.0
    diag_min: float = 0.2
    diag_max: float = 5.0
    offdiag_max: float = 1.0
    hard_iron_max_uT: float = 180.0
    residual_max_pct: float = 5.0
    condition_max: float = 5.0
    min_samples: int = 50


def fit_acceptable(result: FitResult, limits: FitLimits = FitLimits()) -> tuple[bool, str]:
    """Check a fit against ``limits``; returns ``(True, "ok")`` or ``(False, reason)``."""
    C = result.calibration.C
    b = result.calibration.b_uT
    if result.n_samples < limits.min_samples:
        return False, f"only {result.n_samples} samples (need {limits.min_samples})"
    if not np.isfinite(result.field_uT) or not (limits.field_min_uT <= result.field_uT <= limits.field_max_uT):
        return False, (
            f"field strength {result.field_uT:.2f} uT outside "
            f"[{limits.field_min_uT:g}, {limits.field_max_uT:g}] uT"
        )
    diag = np.diag(C)
    if np.any(diag < limits.diag_min) or np.any(diag > limits.diag_max):
        return False, f"soft-iron diagonal {np.round(diag, 4).tolist()} outside [{limits.diag_min:g}, {limits.diag_max:g}]"
    off = np.abs(C[~np.eye(3, dtype=bool)])
    if np.any(off >= limits.offdiag_max):
        return False, f"soft-iron off-diagonal {off.max():.4f} not below {limits.offdiag_max:g}"
    if np.any(np.abs(b) > limits.hard_iron_max_uT):
        return False, f"hard-iron offset {np.round(b, 2).tolist()} uT beyond +-{limits.hard_iron_max_uT:g} uT"
    if not result.residual_pct <= limits.residual_max_pct:
        return False, f"residual {result.residual_pct:.2f} % of the field above {limits.residual_max_pct:g} %"
    cond = float(np.linalg.cond(C))
    if not cond <= limits.condition_max:
        return False, f"condition number of C {cond:.2f} above {limits.condition_max:g}"
    return True, "ok"


# -- helpers ---------------------------------------------------------------------------


def sqrtm_spd(A: np.ndarray) -> np.ndarray:
    """Symmetric square root of a symmetric positive-definite matrix (eigen-decomposition)."""
    A = 0.5 * (np.asarray(A, dtype=float) + np.asarray(A, dtype=float).T)
    w, V = np.linalg.eigh(A)
    if np.any(w <= 0):
        raise FitError(f"matrix is not positive definite (eigenvalues {w})")
    return (V * np.sqrt(w)) @ V.T


def _check_raw(raw_uT: np.ndarray, model: str) -> np.ndarray:
    H = np.asarray(raw_uT, dtype=float)
    if H.ndim != 2 or H.shape[1] != 3:
        raise FitError(f"{model} fit needs an (N, 3) array of raw readings, got shape {H.shape}")
    if not np.all(np.isfinite(H)):
        raise FitError(f"{model} fit: data contains NaN or infinite values")
    need = MIN_SAMPLES[model]
    if H.shape[0] < need:
        raise FitError(f"{model} fit needs at least {need} samples, got {H.shape[0]}")
    return H


def _check_spread(X: np.ndarray, model: str, what: str) -> None:
    s = np.linalg.svd(X - X.mean(axis=0), compute_uv=False)
    if not s[0] > 0:
        raise FitError(f"{model} fit: all samples are identical")
    ratio = s[-1] / s[0]
    if ratio < _FLATNESS_MIN:
        hint = " (a vehicle that only yaws: use the ellipse2d fit)" if X.shape[1] == 3 else ""
        raise FitError(
            f"{model} fit: samples are {what} (thinnest/widest spread {ratio:.2g} < {_FLATNESS_MIN}); "
            f"rotate through more attitudes{hint}"
        )


def _b_sigma(J: np.ndarray, resid: np.ndarray, b_cols: slice) -> np.ndarray:
    """1-sigma of the parameters in ``b_cols`` from ``s^2 (J^T J)^-1``."""
    n, p = J.shape
    s2 = float(resid @ resid) / max(n - p, 1)
    JTJ = J.T @ J
    try:
        cov = np.linalg.inv(JTJ) * s2
    except np.linalg.LinAlgError:
        raise FitError("fit covariance is singular: the data do not determine the parameters") from None
    return np.sqrt(np.clip(np.diag(cov)[b_cols], 0.0, None))


def _quadric_sym_jacobian(C: np.ndarray, D: np.ndarray, u: np.ndarray) -> np.ndarray:
    """d|C D_i| / d(unique entries of symmetric C), ``u`` the unit vectors of ``C D_i``.

    Columns in the order (00, 11, ..., then off-diagonals (i<j)) for any dimension.
    """
    k = C.shape[0]
    cols = [u[:, i] * D[:, i] for i in range(k)]
    for i in range(k):
        for j in range(i + 1, k):
            cols.append(u[:, i] * D[:, j] + u[:, j] * D[:, i])
    return np.stack(cols, axis=1)


def _normalize_scale(C_unit: np.ndarray, normalize: str | float, model: str) -> float:
    """Factor for ``C_unit`` (which maps the fitted quadric to the unit sphere/circle).

    * ``"minor-axis"``: largest singular value of C becomes 1 (the raw minor axis is kept).
    * ``"unit"``: unit radius.
    * ``"field"``: radius = geometric mean of the raw semi-axes (``det C = 1``), i.e. the
      field strength of the raw data is kept.
    * a float: that radius (a field strength, same units as the data).
    """
    if isinstance(normalize, str):
        if normalize == "minor-axis":
            return 1.0 / float(np.linalg.svd(C_unit, compute_uv=False)[0])
        if normalize == "unit":
            return 1.0
        if normalize == "field":
            return float(abs(np.linalg.det(C_unit))) ** (-1.0 / C_unit.shape[0])
        raise ValueError(f"{model} fit: unknown normalisation {normalize!r}; accepted: minor-axis, unit, field, or a field strength")
    try:
        f = float(normalize)
    except (TypeError, ValueError):
        raise ValueError(f"{model} fit: normalisation must be a mode name or a field strength, got {normalize!r}") from None
    if not (np.isfinite(f) and f > 0):
        raise ValueError(f"{model} fit: field strength for normalisation must be positive, got {normalize!r}")
    return f


def _result(C: np.ndarray, b: np.ndarray, H: np.ndarray, model: str, b_sigma: np.ndarray) -> FitResult:
    try:
        cal = HardSoftIron(C, b)
    except ValueError as e:  # e.g. det(C) tiny: "unit" normalisation of data in raw counts
        raise FitError(f"{model} fit: {e}") from None
    r = np.linalg.norm(cal.apply(H), axis=1)
    field = float(r.mean())
    sigma = np.array(b_sigma, dtype=float)
    sigma.setflags(write=False)
    return FitResult(
        calibration=cal,
        model=model,
        field_uT=field,
        residual_uT_rms=float(np.sqrt(np.mean((r - field) ** 2))),
        b_sigma_uT=sigma,
        n_samples=int(H.shape[0]),
    )


def _conic_fit(X: np.ndarray, model: str) -> tuple[np.ndarray, np.ndarray]:
    """Algebraic fit of the quadric ``x^T A x + 2 g.x + d = 0`` to the rows of ``X`` (N, k).

    Works on centred and RMS-scaled data; returns ``(Q, c)`` with the fitted quadric
    written as ``(x - c)^T Q (x - c) = 1``. Raises :class:`FitError` unless it is an
    ellipsoid (ellipse for k = 2).
    """
    n, k = X.shape
    mu = X.mean(axis=0)
    s = float(np.sqrt(np.mean(np.sum((X - mu) ** 2, axis=1))))
    Y = (X - mu) / s
    iu = [(i, i) for i in range(k)] + [(i, j) for i in range(k) for j in range(i + 1, k)]
    quad = [Y[:, i] * Y[:, j] * (1.0 if i == j else 2.0) for i, j in iu]
    D = np.column_stack(quad + [2.0 * Y[:, i] for i in range(k)] + [np.ones(n)])
    _, sv, Vt = np.linalg.svd(D, full_matrices=False)
    if sv[-2] < 1e-9 * sv[0]:
        raise FitError(f"{model} fit: the data do not determine a unique quadric (degenerate sample set)")
    v = Vt[-1]
    A = np.zeros((k, k))
    for m, (i, j) in enumerate(iu):
        A[i, j] = A[j, i] = v[m]
    g = v[len(iu) : len(iu) + k]
    d = v[-1]
    w = np.linalg.eigvalsh(A)
    if not (np.all(w > 0) or np.all(w < 0)):
        shape = "ellipse" if k == 2 else "ellipsoid"
        raise FitError(f"{model} fit: fitted quadric is not an {shape} (eigenvalues {np.round(w / np.abs(w).max(), 4).tolist()})")
    c = -np.linalg.solve(A, g)
    kk = float(c @ A @ c - d)
    Qs = A / kk
    if not np.all(np.linalg.eigvalsh(Qs) > 0):
        shape = "ellipse" if k == 2 else "ellipsoid"
        raise FitError(f"{model} fit: fitted quadric is an imaginary {shape}")
    return Qs / s**2, mu + s * c


# -- fits ------------------------------------------------------------------------------


def fit_sphere(raw_uT: np.ndarray) -> FitResult:
    """Hard iron only (``C = I``): linear least squares on ``|H|^2 = 2 H.b + (r^2 - |b|^2)``.

    Raises :class:`FitError` with fewer than ``MIN_SAMPLES["sphere"]`` samples, coplanar
    samples or a non-positive radius.
    """
    H = _check_raw(raw_uT, "sphere")
    _check_spread(H, "sphere", "coplanar")
    mu = H.mean(axis=0)
    X = H - mu  # centring conditions the system; b = mu + centre of X
    A = np.column_stack([2.0 * X, np.ones(len(X))])
    y = np.sum(X * X, axis=1)
    sol, *_ = np.linalg.lstsq(A, y, rcond=None)
    c = sol[:3]
    r2 = float(sol[3] + c @ c)
    if not r2 > 0:
        raise FitError("sphere fit: fitted radius is not positive")
    b = mu + c
    D = H - b
    rad = np.linalg.norm(D, axis=1)
    r = float(np.sqrt(r2))
    u = D / rad[:, None]
    J = np.column_stack([-u, -np.ones(len(H))])
    sigma = _b_sigma(J, rad - r, slice(0, 3))
    return _result(np.eye(3), b, H, "sphere", sigma)


def fit_ellipsoid(raw_uT: np.ndarray, normalize: str | float = "field") -> FitResult:
    """Hard and soft iron: general quadric fit, ``C = sqrtm(Q)`` symmetric positive definite.

    The fitted ellipsoid is ``(H - b)^T Q (H - b) = 1``; ``C = Q^(1/2)`` maps it to the unit
    sphere and is then scaled per ``normalize`` (``"minor-axis"``, ``"unit"``, ``"field"``
    (keep the raw field strength: ``det C = 1``) or a field strength in uT).

    Raises :class:`FitError` for too few or coplanar samples and for a fitted quadric that is
    not an ellipsoid (e.g. a hyperboloid).
    """
    H = _check_raw(raw_uT, "ellipsoid")
    _check_spread(H, "ellipsoid", "coplanar")
    Q, b = _conic_fit(H, "ellipsoid")
    C_unit = sqrtm_spd(Q)
    D = H - b
    M = D @ C_unit.T
    rad = np.linalg.norm(M, axis=1)
    u = M / rad[:, None]
    J = np.column_stack([_quadric_sym_jacobian(C_unit, D, u), -(u @ C_unit)])
    sigma = _b_sigma(J, rad - 1.0, slice(6, 9))
    scale = _normalize_scale(C_unit, normalize, "ellipsoid")
    return _result(C_unit * scale, b, H, "ellipsoid", sigma)


def fit_ellipse2d(raw_uT: np.ndarray, normalize: str | float = "minor-axis") -> FitResult:
    """For vehicles that only yaw: fit an ellipse to (x, y); C acts on x-y only.

    ``C = [[C2, 0], [0, 1]]`` with ``C2 = sqrtm(Q2)`` of the fitted ellipse
    ``(h - b_xy)^T Q2 (h - b_xy) = 1``, scaled per ``normalize`` on the 2x2 block
    (``"minor-axis"`` (default, VectorNav's worked example), ``"unit"``, ``"field"``
    (``det C2 = 1``) or a horizontal field strength).

    Choice for z: with yaw-only motion the vertical hard iron cannot be told apart from the
    vertical Earth field, so ``b_z = mean(z)`` and ``C[2, 2] = 1``: the compensated field is
    then the *horizontal* field (``M_z`` about 0), which is what a level compass needs, and
    ``field_uT`` is the horizontal field strength. ``b_sigma_uT[2]`` is the standard error of
    that mean. A 3-D fusion that uses the vertical component should not take ``b_z`` from
    this fit.
    """
    H = _check_raw(raw_uT, "ellipse2d")
    xy = H[:, :2]
    _check_spread(xy, "ellipse2d", "collinear")
    Q2, bxy = _conic_fit(xy, "ellipse2d")
    C2u = sqrtm_spd(Q2)
    D = xy - bxy
    M = D @ C2u.T
    rad = np.linalg.norm(M, axis=1)
    u = M / rad[:, None]
    J = np.column_stack([_quadric_sym_jacobian(C2u, D, u), -(u @ C2u)])
    sig_xy = _b_sigma(J, rad - 1.0, slice(3, 5))
    z = H[:, 2]
    sig_z = float(np.std(z, ddof=1) / np.sqrt(len(z)))
    C = np.eye(3)
    C[:2, :2] = C2u * _normalize_scale(C2u, normalize, "ellipse2d")
    b = np.array([bxy[0], bxy[1], float(z.mean())])
    return _result(C, b, H, "ellipse2d", np.array([sig_xy[0], sig_xy[1], sig_z]))

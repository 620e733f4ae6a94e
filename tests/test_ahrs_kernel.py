"""The compiled covariance kernel (``ahrs/_kernel.c``) against its numpy reference (``ahrs.kernel``).

Function by function on random inputs (1e-12), then the whole filter's output over
simulated runs with each implementation (1e-9, the golden replay's tolerance), and the
boundary: wrong shapes, dtypes and layouts are refused with an exception, a singular
innovation covariance raises numpy's LinAlgError in both.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys

import numpy as np
import pytest

from ahrs import kernel
from ahrs.filter import AhrsFilter
from ahrs.index import IDX
from drivers.sim import SimSettings, simulate
from tests.extensions import compiled_or_skip

N = IDX.dim


def _compiled():
    return compiled_or_skip("ahrs._kernel", "the numpy reference")


@pytest.fixture(scope="module")
def ck():
    return _compiled()


def _spd(rng, n: int) -> np.ndarray:
    A = rng.normal(size=(n, n))
    return A @ A.T + n * np.eye(n)


def test_the_compiled_kernel_is_in_use_unless_the_reference_is_asked_for(ck):
    want = "python" if os.environ.get("AHRS_KERNEL", "").lower() == "python" else "c"
    assert kernel.KERNEL == want
    code = "from ahrs import kernel; print(kernel.KERNEL)"
    env = {**os.environ, "AHRS_KERNEL": "python"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "python"
    env["AHRS_KERNEL"] = ""
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "c"


def test_every_kernel_function_has_its_reference_and_its_compiled_twin(ck):
    """kernel.FUNCTIONS names them all: each a reference NAME_py, each in the extension,
    and each bound to the extension's while the compiled kernel is in use."""
    refs = {n[:-3] for n in vars(kernel) if n.endswith("_py") and callable(getattr(kernel, n))}
    assert refs == set(kernel.FUNCTIONS)
    for name in kernel.FUNCTIONS:
        assert callable(getattr(ck, name))
        want = getattr(ck, name) if kernel.KERNEL == "c" else getattr(kernel, name + "_py")
        assert getattr(kernel, name) is want


@pytest.mark.parametrize("seed", range(6))
def test_predict_cov_is_the_reference(ck, seed):
    rng = np.random.default_rng(seed)
    P = _spd(rng, N)
    wdt = rng.normal(scale=0.03, size=3)
    dt = float(rng.uniform(0.002, 0.05))
    dT = 0.0 if seed % 2 else float(rng.normal(scale=0.5))
    qd = rng.uniform(0.0, 1e-3, N)
    k = 0.0 if seed % 3 == 0 else 0.0015
    P_ref, P_c = P.copy(), P.copy()
    kernel.predict_cov_py(P_ref, wdt, dt, dT, qd, k)
    ck.predict_cov(P_c, wdt, dt, dT, qd, k)
    assert not np.array_equal(P_ref, P)  # it did something
    np.testing.assert_allclose(P_c, P_ref, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("m", (3, 6))
def test_innovation_is_the_reference(ck, m):
    rng = np.random.default_rng(m)
    P = _spd(rng, N)
    H = rng.normal(size=(m, N))
    Rd = rng.uniform(0.5, 2.0, m)
    out_ref = (np.empty((N, m)), np.empty((m, m)))
    out_c = (np.empty((N, m)), np.empty((m, m)))
    kernel.innovation_py(P, H, Rd, *out_ref)
    ck.innovation(P, H, Rd, *out_c)
    for a, b in zip(out_c, out_ref):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(out_ref[1], H @ P @ H.T + np.diag(Rd), rtol=1e-12)


@pytest.mark.parametrize("seed", range(8))
def test_joseph_update_is_the_reference(ck, seed):
    rng = np.random.default_rng(100 + seed)
    m = (3, 6, 2, 5)[seed % 4]
    P = _spd(rng, N)
    H = rng.normal(size=(m, N))
    Rd = rng.uniform(0.5, 2.0, m)
    y = rng.normal(size=m)
    PHT, S = P @ H.T, H @ P @ H.T + np.diag(Rd)
    mask = None if seed % 2 else (rng.uniform(size=N) > 0.3).astype(float)
    tilt = min(3, m) if seed % 3 else 0
    down = rng.normal(size=3)
    down /= np.linalg.norm(down)
    results = []
    for fn in (kernel.joseph_update_py, ck.joseph_update):
        Pw = P.copy()
        x, SI, K = np.empty(N), np.empty((m, m)), np.empty((N, m))
        nis = fn(Pw, PHT, S, y, mask, tilt, down if tilt else None, x, SI, K)
        results.append((Pw, x, SI, K, nis))
    (P1, x1, SI1, K1, n1), (P2, x2, SI2, K2, n2) = results
    np.testing.assert_allclose(P2, P1, rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(x2, x1, rtol=1e-11, atol=1e-13)
    np.testing.assert_allclose(SI2, SI1, rtol=1e-11, atol=1e-13)
    np.testing.assert_allclose(K2, K1, rtol=1e-11, atol=1e-13)
    assert math.isclose(n2, n1, rel_tol=1e-11)
    assert np.all(np.linalg.eigvalsh(P2) > 0.0)


@pytest.mark.parametrize("seed", range(6))
def test_the_measurement_rows_are_the_reference(ck, seed):
    """mag_rows and accel_rows: the rows of ahrs.models (Jacobians checked against finite
    differences in test_ahrs_models.py) and the innovations, with and without tilt coupling."""
    from ahrs.quat import quat_to_rotmat

    rng = np.random.default_rng(200 + seed)
    q = rng.normal(size=4)
    Rt = np.ascontiguousarray(quat_to_rotmat(q / np.linalg.norm(q)).T)
    A = rng.normal(scale=0.1, size=(3, 3))
    D = np.eye(3) + 0.5 * (A + A.T)
    b = rng.normal(scale=20.0, size=3)
    mag = rng.normal(scale=40.0, size=3)
    strength, dip = float(rng.uniform(25.0, 65.0)), float(rng.uniform(-1.3, 1.3))
    tilt = bool(seed % 2)
    H1, H2 = np.zeros((3, N)), np.full((3, N), 0.0)
    y1, y2 = np.empty(3), np.empty(3)
    kernel.mag_rows_py(mag, Rt, D, b, strength, dip, tilt, H1, y1)
    ck.mag_rows(mag, Rt, D, b, strength, dip, tilt, H2, y2)
    np.testing.assert_allclose(H2, H1, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(y2, y1, rtol=1e-12, atol=1e-12)
    acc = rng.normal(scale=9.8, size=3)
    H1, H2 = np.zeros((3, N)), np.zeros((3, N))
    kernel.accel_rows_py(acc, Rt, 9.80665, H1, y1)
    ck.accel_rows(acc, Rt, 9.80665, H2, y2)
    np.testing.assert_allclose(H2, H1, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(y2, y1, rtol=1e-13, atol=1e-13)


def test_a_singular_innovation_covariance_raises_linalgerror_in_both(ck):
    m = 3
    P = np.eye(N)
    PHT = np.zeros((N, m))
    S = np.zeros((m, m))
    y = np.ones(m)
    for fn in (kernel.joseph_update_py, ck.joseph_update):
        with pytest.raises(np.linalg.LinAlgError):
            fn(P.copy(), PHT, S, y, None, 0, None, np.empty(N), np.empty((m, m)), np.empty((N, m)))


def test_the_compiled_kernel_refuses_wrong_arrays(ck):
    P = np.eye(N)
    w = np.zeros(3)
    qd = np.zeros(N)
    with pytest.raises(ValueError):
        ck.predict_cov(np.eye(N - 1), w, 0.01, 0.0, qd, 0.0)  # wrong size
    with pytest.raises(TypeError):
        ck.predict_cov(np.asfortranarray(np.arange(N * N, dtype=float).reshape(N, N)), w, 0.01, 0.0, qd, 0.0)
    with pytest.raises(TypeError):
        ck.predict_cov(P.astype(np.float32), w, 0.01, 0.0, qd, 0.0)  # not float64
    with pytest.raises(TypeError):
        ck.predict_cov(np.eye(N)[:, ::-1], w, 0.01, 0.0, qd, 0.0)  # not contiguous
    ro = np.eye(N)
    ro.setflags(write=False)
    with pytest.raises(TypeError):
        ck.predict_cov(ro, w, 0.01, 0.0, qd, 0.0)  # P is written
    m = 3
    with pytest.raises(ValueError):  # tilt rows need the vertical
        ck.joseph_update(P.copy(), np.zeros((N, m)), np.eye(m), np.ones(m), None, 3, None, np.empty(N),
                         np.empty((m, m)), np.empty((N, m)))
    with pytest.raises(TypeError):  # Rt as a transposed view
        ck.mag_rows(np.ones(3), np.eye(3)[:, ::-1].T, np.eye(3), np.zeros(3), 50.0, 1.0, True, np.zeros((3, N)),
                    np.empty(3))
    with pytest.raises(ValueError):  # H of the wrong width
        ck.accel_rows(np.ones(3), np.eye(3), 9.8, np.zeros((3, N - 1)), np.empty(3))
    with pytest.raises(ValueError):  # K of the wrong shape
        ck.joseph_update(P.copy(), np.zeros((N, m)), np.eye(m), np.ones(m), None, 0, None, np.empty(N),
                         np.empty((m, m)), np.empty((N, m + 1)))


def _run(ch, filt: AhrsFilter) -> list:
    outs = []
    for i in range(len(ch.t_s)):
        mag = None if math.isnan(ch.mag_uT[i][0]) else ch.mag_uT[i]
        temp = None if ch.temp_C is None else float(ch.temp_C[i])
        outs.append(filt.step(float(ch.t_s[i]), ch.gyro_rad_s[i], ch.accel_m_s2[i], mag, temp))
    return outs


def _flat(out) -> np.ndarray:
    cal = out.calibration
    return np.concatenate([out.quat, out.attitude_sigma_deg, out.gyro_bias_rad_s, cal.b_uT, np.ravel(cal.C),
                           [out.yaw_deg, out.pitch_deg, out.roll_deg, float(cal.status)]])


@pytest.mark.parametrize("scenario,seed,rate", [("mixed", 1, 200.0), ("tumble", 2, 100.0), ("clip_magnet", 3, 200.0),
                                                ("mixed", 4, 800.0)])
def test_the_filter_gives_the_same_output_with_either_kernel(ck, monkeypatch, scenario, seed, rate):
    ch = simulate(SimSettings(scenario=scenario, seed=seed, rate_hz=rate), 90.0)
    compiled = _run(ch, AhrsFilter())
    for name in kernel.FUNCTIONS:
        monkeypatch.setattr(kernel, name, getattr(kernel, name + "_py"))
    reference = _run(ch, AhrsFilter())
    assert len(compiled) == len(reference)
    compared = 0
    for a, b in zip(compiled, reference):
        assert (a is None) == (b is None)
        if a is None:
            continue
        np.testing.assert_allclose(_flat(a), _flat(b), rtol=1e-9, atol=1e-9)
        assert (a.mag_used, a.accel_used, a.mag_disturbed, a.at_rest) == (b.mag_used, b.accel_used, b.mag_disturbed,
                                                                          b.at_rest)
        compared += 1
    assert compared > 0.9 * len(ch.t_s)

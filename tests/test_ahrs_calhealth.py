"""The calibration health monitor and the calibration memory (ahrs/calhealth.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ahrs.calhealth import CalibrationHealth, CalibrationMemory, HealthSettings, MemorySettings
from ahrs.quat import quat_to_rotmat_array, rotmat_transpose_apply
from calib.bank import StoredCalibration
from calib.model import HardSoftIron

F_UT = 50.0
DIP_DEG = 60.0


def _field_world() -> np.ndarray:
    d = math.radians(DIP_DEG)
    return F_UT * np.array([math.cos(d), 0.0, math.sin(d)])


def _random_rotations(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1)[:, None]
    return quat_to_rotmat_array(q)


def _raw(cal: HardSoftIron, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Raw readings H = C^-1 R^T m + b, and the world vertical in the body."""
    m_body = rotmat_transpose_apply(R, _field_world())
    Cinv = np.linalg.inv(cal.C)
    return m_body @ Cinv.T + cal.b_uT, R[:, 2, :]


def test_excellent_needs_every_reading_of_the_slow_window_within_its_residual():
    # a room whose field strength varies +-3 % along the path (RMS about 2 %): the
    # calibration still explains the readings (GOOD), but not closely enough for 3
    rng = np.random.default_rng(1)
    h, close = CalibrationHealth(), CalibrationHealth()
    assert not h.explains_closely()  # no readings yet
    for k in range(3000):
        t = 0.01 * k
        h.update(t, 0.03 * math.sin(0.7 * t), 0.5, 3.0)
        close.update(t, float(rng.normal(0.0, 0.004)), 0.5, 3.0)
    assert h.verdict(0.9, False)[0] and not h.explains_closely()
    assert 1.5 < h.slow_resid_pct < 2.5
    assert close.verdict(0.9, False)[0] and close.explains_closely()


def test_health_explains_a_matching_calibration_and_drops_within_two_seconds():
    h = CalibrationHealth()
    t = 0.0
    for _ in range(2000):  # 20 s of clean readings at 100 Hz
        h.update(t, 0.005, 0.5, 3.0)
        t += 0.01
    ok, why = h.verdict(coverage=0.7, given=False)
    assert ok, why
    assert h.slow_resid_pct == pytest.approx(0.5, rel=1e-6)
    # a magnet clipped on: the norm is 20 % off from now on
    t_bad = t
    dropped_at = None
    while t < t_bad + 3.0:
        h.update(t, 0.2, 10.0, 200.0)
        t += 0.01
        if dropped_at is None and not h.verdict(0.7, False)[0]:
            dropped_at = t
    assert dropped_at is not None and dropped_at - t_bad < 2.0
    assert "no longer fit" in h.verdict(0.7, False)[1]


def test_health_wants_diverse_motion_unless_given_and_a_small_residual():
    h = CalibrationHealth()
    for k in range(1500):
        h.update(k * 0.01, 0.01, 1.0, 2.0)
    assert not h.verdict(coverage=0.1, given=False)[0]
    assert "diverse" in h.verdict(coverage=0.1, given=False)[1]
    assert h.verdict(coverage=0.1, given=True)[0]
    # a steady 6 % residual: not explained (slow window), though never a sudden misfit
    h2 = CalibrationHealth(HealthSettings(misfit_resid_pct=10.0))
    for k in range(3000):
        h2.update(k * 0.01, 0.06 * (1 if k % 2 else -1), 1.0, 2.0)
    ok, why = h2.verdict(0.8, False)
    assert not ok and "field-norm residual 6.0 %" in why


def test_health_settings_are_checked():
    with pytest.raises(ValueError):
        HealthSettings(slow_tau_s=0.0)
    with pytest.raises(ValueError):
        HealthSettings(min_coverage=1.5)
    with pytest.raises(ValueError):
        MemorySettings(capacity=9)
    with pytest.raises(ValueError):
        MemorySettings(min_readings=2)


def test_memory_finds_the_stored_calibration_that_explains_the_readings():
    original = HardSoftIron(np.diag([1.02, 0.98, 1.0]), np.array([18.0, -9.0, 6.0]))
    with_magnet = HardSoftIron(original.C, original.b_uT + np.array([25.0, -15.0, 10.0]))
    mem = CalibrationMemory()
    mem.remember(StoredCalibration(original, F_UT, 0.5, 10.0, "fit"))
    # readings with the magnet still on: the stored (original) calibration does not explain them
    R = _random_rotations(40)
    raw, down = _raw(with_magnet, R)
    for k in range(40):
        mem.push(k * 0.05, raw[k], down[k])
    assert mem.best_match(F_UT, DIP_DEG) is None
    # the magnet removed: within the window the original explains them again
    raw, down = _raw(original, R)
    for k in range(40):
        mem.push(2.0 + k * 0.05, raw[k], down[k])
    m = mem.best_match(F_UT, DIP_DEG)
    assert m is not None and m.index == 0 and m.entry.calibration is original
    assert m.resid_pct < 1e-6 and m.dip_err_deg < 1e-6


def test_memory_needs_a_full_window_and_keeps_the_most_recent_first():
    cal = HardSoftIron(np.eye(3), np.zeros(3))
    mem = CalibrationMemory(MemorySettings(capacity=4))
    R = _random_rotations(5)
    raw, down = _raw(cal, R)
    mem.remember(StoredCalibration(cal, F_UT, None, None, "fit"))
    for k in range(5):  # 0.25 s only: too short to judge
        mem.push(k * 0.05, raw[k], down[k])
    assert mem.best_match(F_UT, DIP_DEG) is None
    for i in range(6):
        mem.remember(StoredCalibration(HardSoftIron(np.eye(3), np.array([5.0 * i, 0.0, 0.0])), F_UT, None, None, "fit"))
    assert len(mem.entries) == 4
    assert mem.entries[0].calibration.b_uT[0] == 25.0
    # a near-identical calibration replaces its twin instead of taking a second place
    mem.remember(StoredCalibration(HardSoftIron(np.eye(3), np.array([25.3, 0.0, 0.0])), F_UT, None, None, "fit"))
    assert len(mem.entries) == 4 and mem.entries[1].calibration.b_uT[0] == 20.0

"""A disturbance's approach undone at its detection: the readings of an approaching magnet
are fused (they pass the field tests) until the strength test fails; at that moment the
heading corrections made since the last reading that looked as usual are turned back, and
the residual they added to the calibration's is taken back out of the field tests'
tolerance. A clean field and a steady one are untouched."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ahrs.filter import AhrsFilter
from ahrs.types import FilterSettings
from calib.model import HardSoftIron

G = 9.80665
F_UT, DIP_DEG = 50.0, 60.0
RATE_HZ = 100.0


def _field_body(yaw_rad: float) -> np.ndarray:
    """The earth field (NED, magnetic north) seen by a level body at ``yaw_rad``."""
    d = math.radians(DIP_DEG)
    m_w = F_UT * np.array([math.cos(d), 0.0, math.sin(d)])
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # body -> world
    return Rz.T @ m_w


def _run(disturbance, duration_s: float = 40.0, calibrated: bool = True):
    """A level body turning slowly about the vertical in a known field, with an
    identity calibration loaded (``calibrated``; else nothing loaded: the readings are
    used as they come until a fit); ``disturbance(t)`` is added to the reading (uT, body).
    Returns the filter and the heading errors (deg) per sample."""
    f = AhrsFilter(FilterSettings(field_strength_uT=F_UT))
    if calibrated:
        f.load_calibration(HardSoftIron(np.eye(3), np.zeros(3)), field_uT=F_UT)
    rate = math.radians(5.0)  # rad/s
    errs = []
    for i in range(int(duration_s * RATE_HZ)):
        t = i / RATE_HZ
        yaw = rate * t
        mag = _field_body(yaw) + disturbance(t)
        o = f.step(t, np.array([0.0, 0.0, rate]), np.array([0.0, 0.0, -G]), mag)
        if o is not None:
            errs.append((t, (o.yaw_deg - math.degrees(yaw) + 180.0) % 360.0 - 180.0))
    return f, np.array(errs)


def _approaching_magnet(t0: float, k_s: float):
    """A magnet approaching from ``t0``: a field growing as exp((t - t0) / k_s), mostly
    across the earth field in the horizontal (it turns the heading), partly along it (the
    strength test sees that part), and gone 8 s after it began (removed)."""
    def d(t: float) -> np.ndarray:
        if t < t0 or t > t0 + 8.0:
            return np.zeros(3)
        a = min(0.05 * math.exp((t - t0) / k_s), 40.0)
        return a * np.array([0.3, 1.0, 0.0])
    return d


def test_the_approach_is_turned_back_at_detection() -> None:
    f, e = _run(_approaching_magnet(20.0, 1.0))
    assert f.stats["mag_rollbacks"] >= 1
    before = np.abs(e[(e[:, 0] > 15.0) & (e[:, 0] < 20.0), 1]).max()
    approach = e[(e[:, 0] > 20.0) & (e[:, 0] < 25.0), 1]
    # the heading error during the pass (after detection) stays near what it was before it
    after = np.abs(e[(e[:, 0] > 25.0) & (e[:, 0] < 26.0), 1]).max()
    assert after < before + 0.3, (before, np.abs(approach).max(), after)


def test_without_the_rollback_the_approach_stays(monkeypatch) -> None:
    """The same run with the rollback switched off leaves the approach's heading error:
    what the mechanism removes is there to be removed."""
    _, e_on = _run(_approaching_magnet(20.0, 1.0))
    monkeypatch.setattr(AhrsFilter, "_undo_approach", lambda self: None)
    _, e_off = _run(_approaching_magnet(20.0, 1.0))
    win = (e_on[:, 0] > 25.0) & (e_on[:, 0] < 26.0)
    on = np.abs(e_on[win, 1]).max()
    off = np.abs(e_off[win, 1]).max()
    assert off > on + 0.3, (on, off)


def test_a_clean_field_is_untouched() -> None:
    f, e = _run(lambda t: np.zeros(3))
    assert f.stats["mag_rollbacks"] == 0
    assert np.abs(e[e[:, 0] > 10.0, 1]).max() < 1.0


def test_nothing_is_undone_before_a_calibration_is_accepted() -> None:
    """An uncalibrated sensor's readings used as they come are tested against their own
    running strength; what fails that test is the sensor's hard iron as often as a magnet,
    so no approach is undone then."""
    f, _ = _run(_approaching_magnet(20.0, 1.0), duration_s=30.0, calibrated=False)
    assert int(f.calibration_estimate().status) == 0
    assert f.stats["mag_rollbacks"] == 0


def _hard_iron_after(undo: bool) -> float:
    """|b| after the approaching magnet, turning fast enough that the calibration is
    estimated (the identity loaded, so the true b is 0)."""
    f = AhrsFilter(FilterSettings(field_strength_uT=F_UT))
    f.load_calibration(HardSoftIron(np.eye(3), np.zeros(3)), field_uT=F_UT)
    if not undo:
        f._undo_approach = lambda: None
    rate = math.radians(30.0)
    d = _approaching_magnet(20.0, 1.0)
    for i in range(int(27.0 * RATE_HZ)):
        t = i / RATE_HZ
        f.step(t, np.array([0.0, 0.0, rate]), np.array([0.0, 0.0, -G]), _field_body(rate * t) + d(t))
    assert (f.stats["mag_rollbacks"] >= 1) == undo
    return float(np.linalg.norm(f.calibration_estimate().b_uT))


def test_what_the_approach_taught_the_calibration_is_undone() -> None:
    """The hard iron the approach's readings taught (the magnet's field learned as the
    sensor's) is moved back at the detection: a clearly smaller error than without."""
    with_undo, without = _hard_iron_after(True), _hard_iron_after(False)
    assert without > 0.5, without  # the approach does teach the calibration
    assert with_undo < 0.7 * without, (with_undo, without)


def test_the_log_keeps_at_most_its_window_and_sums_what_it_kept() -> None:
    from ahrs.aiding.mag_approach import APPROACH_MAX_S, ApproachLog

    log = ApproachLog()
    assert log.take() is None and not log
    for i in range(100):  # 10 s of readings at 10 Hz, 0.01 rad each, the calibration moved by 1 each
        log.note(0.1 * i, 0.01, np.ones(13))
    total, moved = log.take()
    kept = int(round(APPROACH_MAX_S / 0.1)) + 1  # the readings of the last APPROACH_MAX_S, both ends in
    assert total == pytest.approx(0.01 * kept)
    assert moved.tolist() == [float(kept)] * 13
    assert not log and log.take() is None
    log.note(0.0, 0.02, None)  # not estimated: a heading correction only
    assert log.take() == (pytest.approx(0.02), None)
    log.note(0.0, 0.02, None)
    log.clear()  # a usual reading
    assert log.take() is None

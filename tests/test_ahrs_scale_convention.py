"""The scale of the soft iron without a known field: a learned reference strength is held to
the convention it was learned by (``det C = 1``, the raw readings' own field strength), so a
first fit pulled by a passing magnet does not leave ``C`` and the reported field strength
several percent off; the heading does not change; a given calibration's scale and a known
field strength are never touched; the bank's entries follow the active calibration."""

from __future__ import annotations

import math

import numpy as np
import pytest

import ahrs.filter as filter_mod
from ahrs.calhealth import CalibrationMemory
from ahrs.filter import AhrsFilter
from ahrs.quat import quat_to_euler_deg
from ahrs.types import FilterSettings
from calib.bank import StoredCalibration
from calib.model import HardSoftIron
from drivers.sim import SimSettings, simulate


def _run(ch, settings: FilterSettings = FilterSettings(), calibration: HardSoftIron | None = None,
         field_uT: float | None = None):
    f = AhrsFilter(settings)
    if calibration is not None:
        f.load_calibration(calibration, field_uT=field_uT)
    yaw_err = []
    for i in range(len(ch.t_s)):
        m = ch.mag_uT[i]
        o = f.step(float(ch.t_s[i]), ch.gyro_rad_s[i], ch.accel_m_s2[i], None if math.isnan(m[0]) else m)
        if o is not None and ch.t_s[i] >= 40.0:
            yaw_err.append((o.yaw_deg - quat_to_euler_deg(ch.quat_true[i])[0] + 180.0) % 360.0 - 180.0)
    return f, np.sqrt(np.mean(np.square(yaw_err)))


def _scale(f: AhrsFilter, C_true: np.ndarray) -> float:
    """The best single factor k with C ~ k C_true."""
    C = f.calibration_estimate().C
    return float(np.sum(C * C_true) / np.sum(C_true * C_true))


@pytest.fixture(scope="module")
def magnet_pass():
    """The simulator's ``magnet`` scenario, seed 1: a magnet passes at 20 s, while the
    readings of the first fit (at 22.6 s) are collected; that fit's field strength is 6 %
    high."""
    return simulate(SimSettings(scenario="magnet", seed=1), 62.0)


def test_a_fit_pulled_by_a_magnet_leaves_no_scale_error_and_the_heading_is_unchanged(magnet_pass, monkeypatch):
    ch = magnet_pass
    Ct = ch.soft_iron_C_true
    raw_field = 50.0 / np.linalg.det(Ct) ** (1.0 / 3.0)  # det C = 1: the raw readings' field strength
    f, head = _run(ch)
    assert f.stats["rescales"] >= 1
    est = f.calibration_estimate()
    assert abs(np.linalg.det(est.C) ** (1.0 / 3.0) - 1.0) <= 0.02
    assert abs(est.field_uT / raw_field - 1.0) < 0.02
    assert abs(_scale(f, Ct) - 1.0) < 0.02
    assert np.linalg.norm(est.C - Ct) / np.linalg.norm(Ct) < 0.02
    # without the convention held: C 5-6 % large, the same heading
    monkeypatch.setattr(filter_mod, "_SCALE_TOLERANCE", math.inf)
    g, head_off = _run(ch)
    assert g.stats["rescales"] == 0
    assert _scale(g, Ct) > 1.04
    assert abs(g.calibration_estimate().field_uT / raw_field - 1.0) > 0.04
    assert abs(head - head_off) < 0.05 and head < 2.0


def test_a_given_calibrations_scale_and_a_known_field_are_never_rescaled(magnet_pass):
    ch = magnet_pass
    Ct = ch.soft_iron_C_true
    b = ch.hard_iron_true_uT[0]
    # a file's C scaled by 1.1 (det 1.33): its scale stands
    f, _ = _run(ch, calibration=HardSoftIron(1.1 * Ct, b), field_uT=55.0)
    assert f.stats["rescales"] == 0
    assert abs(_scale(f, Ct) - 1.1) < 0.02
    # a known field strength fixes the scale: C follows the truth (det 0.996), not det C = 1
    f, _ = _run(ch, settings=FilterSettings(field_strength_uT=53.0))
    assert f.stats["rescales"] == 0
    assert abs(_scale(f, Ct) - 53.0 / 50.0) < 0.02


def test_the_bank_entries_learned_under_the_old_strength_are_rescaled_with_it():
    mem = CalibrationMemory()
    C = np.diag([1.1, 1.0, 0.9])
    a = StoredCalibration(HardSoftIron(C, np.array([1.0, 2.0, 3.0])), 53.0, 1.0, 10.0, "fit")
    other = StoredCalibration(HardSoftIron(np.eye(3), np.zeros(3)), 48.0, 1.0, 5.0, "loaded")
    none = StoredCalibration(HardSoftIron(np.eye(3), np.ones(3)), None, None, None, "file")
    mem.set_entries([a, other, none])
    mem.rescale(53.0, 1.06)
    e = mem.entries
    np.testing.assert_allclose(e[0].calibration.C, C / 1.06)
    np.testing.assert_array_equal(e[0].calibration.b_uT, [1.0, 2.0, 3.0])
    assert e[0].field_uT == pytest.approx(53.0 / 1.06) and e[0].source == "fit" and e[0].accepted_s == 10.0
    assert e[1] is other and e[2] is none

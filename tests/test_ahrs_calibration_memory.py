"""Issue 8's magnetometer path, on the simulator's truth: a clipped-on magnet is re-learned
and, once removed, the calibration it replaced comes back from the bank; the status drops
when the readings stop fitting and says why; an uncalibrated sensor's readings are used as
they are only while they lie on a sphere; fits must explain the readings clearly better;
the magnetometer's lag is estimated online."""

from __future__ import annotations


import numpy as np
import pytest

from ahrs.calibrator import MagCalibrator
from ahrs.filter import AhrsFilter
from ahrs.quat import quat_to_euler_deg
from drivers.sim import SimSettings, simulate
from ahrs.types import CalStatus, FilterSettings
from calib.bank import StoredCalibration


def _run(f: AhrsFilter, ch, every: int = 1):
    outs = []
    for i in range(len(ch)):
        o = f.step(float(ch.t_s[i]), ch.gyro_rad_s[i], ch.accel_m_s2[i], ch.mag_uT[i])
        if i % every == 0:
            outs.append((i, o))
    return outs


def _heading_err_deg(o, q_true) -> float:
    return (o.yaw_deg - quat_to_euler_deg(q_true)[0] + 180.0) % 360.0 - 180.0


@pytest.fixture(scope="module")
def clip_run():
    """A tumble with a magnet clipped on at 60 s and removed at 120 s, 100 Hz."""
    ch = simulate(SimSettings(scenario="clip_magnet", seed=1, rate_hz=100.0), 135.0)
    f = AhrsFilter()
    rows = []
    for i in range(len(ch)):
        o = f.step(float(ch.t_s[i]), ch.gyro_rad_s[i], ch.accel_m_s2[i], ch.mag_uT[i])
        if o is not None:
            rows.append((float(ch.t_s[i]), int(o.calibration.status), o.calibration.status_reason,
                         np.linalg.norm(o.calibration.b_uT - ch.hard_iron_true_uT[i]), f.stats["bank_switches"]))
    return ch, f, rows


def test_a_clipped_on_magnet_drops_the_status_within_two_seconds_and_says_why(clip_run):
    _, _, rows = clip_run
    before = [r for r in rows if 55.0 <= r[0] < 60.0]
    assert all(r[1] >= CalStatus.GOOD for r in before)
    dropped = next(r for r in rows if r[0] >= 60.0 and r[1] <= CalStatus.COARSE)
    assert dropped[0] - 60.0 < 2.0
    assert "no longer fit" in dropped[2]


def test_a_clipped_on_magnet_is_relearned_within_30_s_and_the_old_calibration_comes_back(clip_run):
    ch, f, rows = clip_run
    relearned = next(r for r in rows if r[0] > 60.0 and r[3] < 1.0)
    assert relearned[0] - 60.0 < 30.0
    # removed at 120 s: the calibration it replaced is switched back to, from the bank
    back = next(r for r in rows if r[0] > 120.0 and r[4] >= 1)
    assert back[0] - 120.0 < 3.0 and back[3] < 1.0
    assert all(r[3] < 1.0 for r in rows if r[0] > back[0])
    assert f.stats["bank_switches"] == 1
    # the magnet's calibration is in the bank now, for the next time it is clipped on
    assert any(np.linalg.norm(e.calibration.b_uT - ch.hard_iron_true_uT[int(100 * 100)]) < 1.5
               for e in f.calibration_bank)


def test_the_bank_goes_in_and_out_with_a_loaded_calibration(clip_run):
    _, f, _ = clip_run
    bank = f.calibration_bank
    assert 1 <= len(bank) <= 8 and all(isinstance(e, StoredCalibration) for e in bank)
    g = AhrsFilter()
    g.load_calibration(f.calibration, field_uT=f.field_reference.strength_uT, bank=bank)
    assert g.calibration_bank == bank
    g.load_calibration(f.calibration)  # None: the bank is kept
    assert g.calibration_bank == bank


def test_an_uncalibrated_but_precalibrated_sensor_is_used_as_it_reads():
    # a sensor whose readings are already calibrated (C = I, b = 0) yawing slowly: the
    # identity explains them, so the heading follows the magnetometer from the start and
    # the gyro bias is not taught by the unproven calibration
    s = SimSettings(scenario="yaw_only", seed=3, rate_hz=100.0, hard_iron_uT=(0.0, 0.0, 0.0),
                    soft_iron_C=((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)))
    ch = simulate(s, 40.0)
    f = AhrsFilter()
    outs = _run(f, ch)
    errs = [abs(_heading_err_deg(o, ch.quat_true[i])) for i, o in outs if o is not None and ch.t_s[i] > 5.0]
    assert max(errs) < 3.0
    assert any(o.aid("mag").fused for _, o in outs[-200:] if o is not None)


def test_a_large_hard_iron_is_not_used_as_it_reads_and_the_heading_sigma_says_so():
    ch = simulate(SimSettings(scenario="strong_iron", seed=2, rate_hz=100.0), 12.0)
    f = AhrsFilter()
    outs = [(i, o) for i, o in _run(f, ch) if o is not None]
    # before the first fit: large heading errors are covered by the published sigma
    early = [(abs(_heading_err_deg(o, ch.quat_true[i])), o.attitude_sigma_deg[2]) for i, o in outs
             if 4.0 < ch.t_s[i] and o.calibration.status == CalStatus.UNCALIBRATED]
    assert early
    assert np.mean([e < 3.0 * s for e, s in early]) > 0.97
    # and the gyro bias was not dragged by the wrong field
    assert np.linalg.norm(f._bg - ch.gyro_bias_true[-1]) < 0.01


def test_a_fit_that_is_not_clearly_better_does_not_replace_the_calibration():
    rng = np.random.default_rng(4)
    v = rng.normal(size=(400, 3))
    v /= np.linalg.norm(v, axis=1)[:, None]
    raw = 50.0 * v + rng.normal(0.0, 0.4, (400, 3))  # a sphere about 0: the identity explains it
    cal = MagCalibrator()
    C, b = np.eye(3), np.zeros(3)
    decisions = [cal.add(0.05 * k, raw[k], C, b, False, True, 50.0) for k in range(400)]
    assert not any(decisions)
    assert "not clearly better" in cal.last_reason
    # the same readings with a hard iron the calibration in use does not know: accepted
    cal2 = MagCalibrator()
    decisions = [cal2.add(0.05 * k, raw[k] + (20.0, -10.0, 5.0), C, b, False, True, 50.0) for k in range(400)]
    seed = next(d for d in decisions if d is not None)
    assert np.allclose(seed.calibration.b_uT, (20.0, -10.0, 5.0), atol=0.5)


def test_readings_already_on_a_sphere_are_kept_as_they_come_unless_a_fit_removes_more_than_it_leaves():
    rng = np.random.default_rng(5)
    v = rng.normal(size=(400, 3))
    v /= np.linalg.norm(v, axis=1)[:, None]
    raw = 50.0 * v + rng.normal(0.0, 0.4, (400, 3))
    C, b = np.eye(3), np.zeros(3)
    # the filter finds them on a sphere (as_is): the first decision keeps them as they come,
    # with their strength as the reference
    cal = MagCalibrator()
    seed = next(d for d in (cal.add(0.05 * k, raw[k], C, b, False, True, None, as_is=True) for k in range(400)) if d)
    assert seed.as_is
    assert np.array_equal(seed.calibration.C, np.eye(3)) and np.array_equal(seed.calibration.b_uT, np.zeros(3))
    assert seed.field_uT == pytest.approx(50.0, abs=0.5)
    assert "kept as they come" in seed.reason and cal.state.value == "learning"
    # a 4 uT hard iron on the same readings: still within the as-is test's tolerance, but
    # the fit removes far more spread than it leaves: the fit is taken
    cal2 = MagCalibrator()
    hard = np.array([3.0, -2.0, 2.0])
    seed2 = next(d for d in (cal2.add(0.05 * k, raw[k] + hard, C, b, False, True, None, as_is=True)
                             for k in range(400)) if d)
    assert not seed2.as_is
    assert np.allclose(seed2.calibration.b_uT, hard, atol=0.3)
    # readings spread beyond a good calibration's residual are never kept as they come
    cal3 = MagCalibrator()
    decisions = [cal3._keep_as_is(raw * np.array([1.15, 0.9, 1.0]), C, b, 0.5, None, "test")]
    assert decisions == [None] and "not kept as they are" in cal3.last_reason


@pytest.mark.parametrize("scenario,status", [("tumble", CalStatus.GOOD), ("yaw_only", CalStatus.COARSE)])
def test_a_factory_calibrated_sensor_from_the_uncalibrated_start_gets_a_calibration(scenario, status):
    # C = I, b = 0 (a VN-100's compensated output): no fit can improve on the readings, so
    # before the readings were kept as they come the calibration stayed UNCALIBRATED for
    # ever (the simulator's mixed run, seed 1: heading 63 deg RMS after 60 s)
    s = SimSettings(scenario=scenario, seed=2, rate_hz=100.0, hard_iron_uT=(0.0, 0.0, 0.0),
                    soft_iron_C=((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)))
    ch = simulate(s, 130.0)  # yaw_only covers a quarter of the directions after ~85 s
    f = AhrsFilter()
    outs = [(i, o) for i, o in _run(f, ch) if o is not None]
    assert f._active_source == "as_is" and f.stats["seeds"] >= 1
    last = outs[-1][1]
    # GOOD needs 30 % of the directions: yawing alone covers a quarter (COARSE says so)
    assert last.calibration.status >= status
    assert np.linalg.norm(last.calibration.b_uT) < 0.5
    late = [abs(_heading_err_deg(o, ch.quat_true[i])) for i, o in outs if ch.t_s[i] > 100.0]
    assert max(late) < 1.5


def test_excellent_is_not_claimed_where_the_room_field_varies_along_the_path():
    # the same tumble, once in a uniform field and once in a room whose field varies +-10 %
    # in strength and 5 deg in direction with position (the heading error that brings is
    # invisible to any calibration): 3 in the first, (almost) never in the second
    shares = []
    for variation, direction in ((0.0, 0.0), (0.10, 5.0)):
        ch = simulate(SimSettings(scenario="tumble", seed=1, rate_hz=100.0, room_field_variation=variation,
                                  room_field_direction_deg=direction), 120.0)
        f = AhrsFilter()
        st = [int(o.calibration.status) for i, o in _run(f, ch, every=10) if o is not None and ch.t_s[i] > 60.0]
        shares.append(np.mean(np.array(st) == CalStatus.EXCELLENT))
    assert shares[0] > 0.9 and shares[1] < 0.05


def test_the_magnetometer_lag_is_estimated_online():
    s = SimSettings(scenario="fast_tumble", seed=2, rate_hz=200.0, mag_delay_s=0.012)
    ch = simulate(s, 90.0)
    f = AhrsFilter()
    _run(f, ch, every=1000)
    # within a third: the attitude partly follows the lagged field, which hides some of the
    # lag from the innovations (9-10 ms found for 12 ms here; 12.3-12.5 ms on BROAD's IMU)
    assert f.mag_delay_s == pytest.approx(0.012, abs=0.004)
    g = AhrsFilter(FilterSettings(mag_delay_s=0.005))  # a number: used as it is
    assert g.mag_delay_s == 0.005
    # no lag: the estimate stays near 0
    ch0 = simulate(SimSettings(scenario="fast_tumble", seed=2, rate_hz=200.0), 90.0)
    h = AhrsFilter()
    _run(h, ch0, every=1000)
    assert h.mag_delay_s < 0.002


def test_a_sensor_fixed_reseed_keeps_the_heading_the_gyro_held_instead_of_snapping(monkeypatch):
    """A magnet clipped on is seen with the magnetometer rejected, the heading held by the
    gyro (1 deg sigma after 7 s): the re-seed takes the new calibration's readings from
    there; a snap to one reading through the just-fitted calibration put the heading 0.9
    deg off (seed 2), and the EKF took 30 s to pull it back."""
    ch = simulate(SimSettings(scenario="clip_magnet", seed=2, rate_hz=100.0), 75.0)

    def after_reseed(f: AhrsFilter) -> list[float]:
        t_seed, errs = None, []
        for i in range(len(ch)):
            o = f.step(float(ch.t_s[i]), ch.gyro_rad_s[i], ch.accel_m_s2[i], ch.mag_uT[i])
            if o is None:
                continue
            if t_seed is None and f._active_source == "sensor_fixed":
                t_seed = float(ch.t_s[i])
            if t_seed is not None and ch.t_s[i] - t_seed <= 3.0:
                errs.append(abs(_heading_err_deg(o, ch.quat_true[i])))
        assert t_seed is not None and 60.0 < t_seed < 70.0
        return errs

    kept = after_reseed(AhrsFilter())
    assert max(kept) < 0.3
    monkeypatch.setattr(AhrsFilter, "_heading_sigma_rad", lambda self: float("inf"))  # as before: always snap
    snapped = after_reseed(AhrsFilter())
    assert max(snapped) > 0.6 and np.mean(snapped) > 3 * np.mean(kept)

"""Behaviour of the filter on simulated data with known truth (labelled segments)."""

from __future__ import annotations

import datetime
import math

import numpy as np
import pytest

from ahrs.filter import AhrsFilter
from ahrs.quat import quat_mul
from drivers.sim import SimSettings, simulate
from ahrs.types import CalStatus, FilterSettings, Location
from calib.model import HardSoftIron


def _run(ch, f: AhrsFilter, every=None):
    outs = []
    for i in range(len(ch.t_s)):
        m = ch.mag_uT[i]
        outs.append(f.step(float(ch.t_s[i]), ch.gyro_rad_s[i], ch.accel_m_s2[i], None if math.isnan(m[0]) else m))
    return outs


def _error_wz(out, q_true):
    """w and z of the world-frame error quaternion e = q_est * q_true^-1."""
    w1, x1, y1, z1 = out.quat
    w2, x2, y2, z2 = q_true[0], -q_true[1], -q_true[2], -q_true[3]
    return w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2


def _heading_err_deg(out, q_true):
    ew, ez = _error_wz(out, q_true)
    return math.degrees(2 * math.atan2(abs(ez), abs(ew)))


def _tilt_err_deg(out, q_true):
    ew, ez = _error_wz(out, q_true)
    return math.degrees(2 * math.acos(min(1.0, math.sqrt(ew * ew + ez * ez))))


def _cal_errors(est, truth: HardSoftIron):
    return (float(np.linalg.norm(est.b_uT - truth.b_uT)),
            float(np.linalg.norm(est.C - truth.C) / np.linalg.norm(truth.C)))


def test_learns_hard_and_soft_iron_from_an_uncalibrated_start():
    ch = simulate(SimSettings(scenario="tumble", seed=4, rate_hz=100.0), 90.0)
    f = AhrsFilter()
    outs = _run(ch, f)
    b_err, c_err = _cal_errors(f.calibration_estimate(), ch.true_calibration(len(ch.t_s) - 1))
    assert b_err < 1.0 and c_err < 0.02
    head = [_heading_err_deg(o, q) for o, q in zip(outs[-2000:], ch.quat_true[-2000:])]
    assert float(np.sqrt(np.mean(np.square(head)))) < 1.0
    assert outs[-1].calibration.status >= CalStatus.GOOD
    assert outs[-1].calibration.learning == "learning"


def test_strong_hard_iron_is_seeded_by_the_batch_fit():
    ch = simulate(SimSettings(scenario="strong_iron", seed=2, rate_hz=100.0), 90.0)
    f = AhrsFilter()
    _run(ch, f)
    b_err, c_err = _cal_errors(f.calibration_estimate(), ch.true_calibration(len(ch.t_s) - 1))
    assert np.linalg.norm(ch.hard_iron_true_uT[-1]) > 250.0
    assert b_err < 1.0 and c_err < 0.02
    assert f.stats["seeds"] >= 1


def test_an_hour_at_rest_does_not_drag_the_calibration():
    ch = simulate(SimSettings(scenario="rest", seed=3, rate_hz=10.0), 3600.0)
    truth = ch.true_calibration(0)
    f = AhrsFilter(calibration=truth)
    outs = _run(ch, f)
    b_err, c_err = _cal_errors(f.calibration_estimate(), truth)
    assert b_err < 0.2 and c_err < 0.002
    assert outs[-1].at_rest
    assert _tilt_err_deg(outs[-1], ch.quat_true[-1]) < 0.5
    assert _heading_err_deg(outs[-1], ch.quat_true[-1]) < 1.0


def test_a_vehicle_that_only_yaws_keeps_its_calibration():
    ch = simulate(SimSettings(scenario="yaw_only", seed=5, rate_hz=50.0), 300.0)
    truth = ch.true_calibration(0)
    f = AhrsFilter(calibration=truth)
    outs = _run(ch, f)
    b_err, c_err = _cal_errors(f.calibration_estimate(), truth)
    assert b_err < 1.0 and c_err < 0.01
    head = [_heading_err_deg(o, q) for o, q in zip(outs[-500:], ch.quat_true[-500:])]
    assert max(head) < 2.0


def test_a_passing_magnet_is_flagged_and_does_not_enter_the_calibration():
    ch = simulate(SimSettings(scenario="magnet", seed=6, rate_hz=100.0), 100.0)
    truth = ch.true_calibration(0)
    f = AhrsFilter(calibration=truth)
    outs = _run(ch, f)
    flagged = np.array([o.mag_disturbed for o in outs])
    strong = ch.mag_disturbed_true & (np.linalg.norm(ch.mag_uT - ch.hard_iron_true_uT, axis=1) > 0)
    assert strong.sum() > 100
    # the strong part of each pass is flagged (the weak tails may pass the tests)
    assert flagged[strong].mean() > 0.5
    assert flagged[~ch.mag_disturbed_true].mean() < 0.05
    b_err, c_err = _cal_errors(f.calibration_estimate(), truth)
    assert b_err < 1.0 and c_err < 0.01
    head = [_heading_err_deg(o, q) for o, q, d in zip(outs, ch.quat_true, ch.mag_disturbed_true) if d]
    assert max(head) < 4.0  # the weak tails of a pass (< 12 % of the field) still leak in


def test_a_magnet_clipped_onto_the_sensor_is_relearned():
    ch = simulate(SimSettings(scenario="attached_magnet", seed=7, rate_hz=100.0), 150.0)
    f = AhrsFilter(calibration=ch.true_calibration(0))
    outs = _run(ch, f)
    b_err, _ = _cal_errors(f.calibration_estimate(), ch.true_calibration(len(ch.t_s) - 1))
    assert b_err < 1.5
    assert not outs[-1].mag_disturbed


def test_mag_slower_than_gyro_and_non_level_start():
    ch = simulate(SimSettings(scenario="tumble", seed=8, rate_hz=200.0, mag_rate_hz=25.0), 60.0)
    f = AhrsFilter(calibration=ch.true_calibration(0))
    outs = _run(ch, f)
    assert outs[0] is not None  # accel and mag in the first sample
    assert _tilt_err_deg(outs[0], ch.quat_true[0]) < 2.0
    used = sum(o.mag_used for o in outs)
    assert 0 < used <= len(outs) / 8 + 1
    assert max(_heading_err_deg(o, q) for o, q in zip(outs[-1000:], ch.quat_true[-1000:])) < 1.5


def test_bad_inputs_gaps_and_time_going_backwards():
    ch = simulate(SimSettings(scenario="tumble", seed=9, rate_hz=100.0), 30.0)
    f = AhrsFilter(calibration=ch.true_calibration(0))
    assert f.step(0.0, [0.0, 0.0, 0.0], None, None) is None  # no accel yet: not initialised
    outs = []
    for i in range(len(ch.t_s)):
        t = float(ch.t_s[i])
        g, a, m = ch.gyro_rad_s[i], ch.accel_m_s2[i], ch.mag_uT[i]
        if i % 50 == 7:
            g = np.array([np.nan, 0.0, 0.0])
        if i == 1500:
            t -= 0.5  # time goes backwards once
        if 2000 <= i < 2060:
            continue  # a 0.6 s gap
        outs.append(f.step(t, g, a, m))
    assert all(o is not None for o in outs)
    assert f.stats["nonfinite_inputs"] > 0 and f.stats["time_backwards"] == 1 and f.stats["gaps"] == 1
    assert _tilt_err_deg(outs[-1], ch.quat_true[-1]) < 2.0
    with pytest.raises(ValueError):
        f.step(float("nan"), None, None, None)
    with pytest.raises(ValueError):
        f.step(31.0, [1.0, 2.0], None, None)


def test_wmm_location_gives_true_heading_and_field():
    loc = Location(lat_deg=52.52, lon_deg=13.40, alt_m=40.0, date=datetime.date(2026, 6, 1))
    f = AhrsFilter(FilterSettings(location=loc))
    ref = f.field_reference
    assert ref.source == "wmm" and 45.0 < ref.strength_uT < 55.0 and 60.0 < ref.dip_deg < 75.0
    dec = ref.declination_deg
    # a level body facing magnetic north, in Berlin's field
    F, dip = ref.strength_uT, math.radians(ref.dip_deg)
    out = f.step(0.0, [0.0, 0.0, 0.0], [0.0, 0.0, -9.80665], [F * math.cos(dip), 0.0, F * math.sin(dip)])
    assert abs(out.heading_mag_deg) < 1e-6 or abs(out.heading_mag_deg - 360.0) < 1e-6
    assert out.heading_true_deg == pytest.approx(dec % 360.0, abs=1e-6)
    assert out.yaw_deg == pytest.approx(dec, abs=1e-6)


def test_freeze_reset_and_load():
    ch = simulate(SimSettings(scenario="tumble", seed=10, rate_hz=50.0), 40.0)
    truth = ch.true_calibration(0)
    f = AhrsFilter(calibration=HardSoftIron(truth.C, truth.b_uT + 3.0))
    f.set_learning(False)
    _run(ch, f)
    assert np.allclose(f.calibration.b_uT, truth.b_uT + 3.0)  # frozen: not moved
    assert f.calibration_estimate().learning == "frozen"
    f.set_learning(True)
    rev = f.calibration_revision
    f.reset_calibration()
    assert f.calibration_revision > rev
    assert f.calibration_estimate().status == CalStatus.UNCALIBRATED
    f.load_calibration(truth, field_uT=50.0)
    # a loaded calibration is GOOD only once it has been seen to explain the readings
    est = f.calibration_estimate()
    assert est.status == CalStatus.COARSE and "no magnetometer readings" in est.status_reason
    assert np.allclose(f.calibration.C, truth.C)
    later = simulate(SimSettings(scenario="tumble", seed=10, rate_hz=50.0), 50.0)
    keep = later.t_s >= 40.0
    for i in np.flatnonzero(keep):
        f.step(float(later.t_s[i]), later.gyro_rad_s[i], later.accel_m_s2[i], later.mag_uT[i])
    est = f.calibration_estimate()
    assert est.status >= CalStatus.GOOD, est.status_reason


def _turn_heading(f: AhrsFilter, deg: float) -> None:
    """Put a heading error into the filter: turn its attitude about the world vertical."""
    half = math.radians(deg) / 2.0
    f._q = quat_mul(np.array([math.cos(half), 0.0, 0.0, math.sin(half)]), f._q)


def test_a_given_calibration_corrects_the_heading_without_rotation():
    # At rest (nothing excites the calibration), a given calibration is used as known: the
    # magnetometer must pull a 10 deg heading error back, not be capped by the prior
    # uncertainty of the calibration it is not estimating.
    ch = simulate(SimSettings(scenario="rest", seed=2, rate_hz=50.0), 130.0)
    truth = ch.true_calibration(0)
    f = AhrsFilter(calibration=truth)
    n0 = int(10 * 50)
    for i in range(n0):
        f.step(float(ch.t_s[i]), ch.gyro_rad_s[i], ch.accel_m_s2[i], ch.mag_uT[i])
    _turn_heading(f, 10.0)
    assert _heading_err_deg(f.step(float(ch.t_s[n0]), ch.gyro_rad_s[n0], ch.accel_m_s2[n0], None), ch.quat_true[n0]) > 9.0
    rest = [f.step(float(ch.t_s[i]), ch.gyro_rad_s[i], ch.accel_m_s2[i], ch.mag_uT[i]) for i in range(n0 + 1, len(ch.t_s))]
    assert _heading_err_deg(rest[-1], ch.quat_true[-1]) < 1.0
    assert f.stats["seeds"] == 0


def test_a_given_calibration_keeps_its_scale_and_learns_the_field_from_it():
    # No location and no field given: the reference strength is averaged from the first
    # seconds of readings through the given calibration and held; no batch fit replaces
    # the given calibration just to fix the scale.
    ch = simulate(SimSettings(scenario="tumble", seed=3, rate_hz=100.0, field_strength_uT=48.0), 60.0)
    truth = ch.true_calibration(0)
    f = AhrsFilter(calibration=truth)
    _run(ch, f)
    ref = f.field_reference
    assert ref is not None and ref.source == "learned"
    assert ref.strength_uT == pytest.approx(48.0, rel=0.01)
    assert f.stats["seeds"] == 0
    b_err, c_err = _cal_errors(f.calibration_estimate(), truth)
    assert b_err < 0.5 and c_err < 0.01


def test_gyro_readings_are_integrated_as_interval_means_or_point_samples():
    acc = np.array([0.0, 0.0, -9.80665])
    angles = {}
    for point in (False, True):
        f = AhrsFilter(FilterSettings(gyro_point_sampled=point, update_rate_hz=1000.0))
        f.step(0.0, np.zeros(3), acc, None)
        f.step(0.1, np.array([0.0, 0.0, 1.0]), acc, None)  # 1 rad/s about z over 0.1 s
        q = f.step(0.1, None, acc, None).quat
        angles[point] = 2.0 * math.atan2(q[3], q[0])
    assert angles[False] == pytest.approx(0.1, abs=1e-3)  # the reading is the interval's mean rate
    assert angles[True] == pytest.approx(0.05, abs=1e-3)  # trapezoid of 0 and 1 rad/s


def test_rate_proportional_gyro_noise_opens_the_attitude_uncertainty_while_turning():
    acc = np.array([0.0, 0.0, -9.80665])
    sig = {}
    for k in (0.0, 0.01):
        # a given calibration: without one and without usable readings the published heading
        # sigma is "unknown" (104 deg) whatever the covariance
        f = AhrsFilter(FilterSettings(gyro_scale_noise_sqrt_s=k), calibration=HardSoftIron.identity())
        t = 0.0
        for _ in range(500):  # 5 s turning at 2 rad/s about z, no accel or mag update
            out = f.step(t, np.array([0.0, 0.0, 2.0]), acc if t == 0.0 else None, None)
            t += 0.01
        sig[k] = float(out.attitude_sigma_deg[2])
    # heading variance grows by k^2 |w|^2 t on top of the white-noise part
    extra = math.degrees(math.sqrt(0.01**2 * 4.0 * 4.99))
    assert sig[0.01] ** 2 - sig[0.0] ** 2 == pytest.approx(extra**2, rel=0.05)


@pytest.mark.parametrize("order, expected", [(1, 1.0 - math.exp(-1.0)), (2, 1.0 - 2.0 * math.exp(-1.0))])
def test_accel_low_pass_step_response_first_and_second_order(order, expected):
    # one first-order stage reaches 63 % of a step after one time constant; two in series 26 %
    from ahrs.aiding.accel_fuse import AccelLowPass

    lp = AccelLowPass(FilterSettings(accel_lp_tau_s=1.0, accel_lp_order=order))
    lp.update(np.array([0.0, 0.0, -9.8]), 0.0)  # initialises (gyro frame at rest)
    for i in range(1, 1001):
        out = lp.update(np.array([1.0, 0.0, -9.8]), i * 0.001)
    assert out[0] == pytest.approx(expected, abs=0.005)


def test_accel_low_pass_sees_every_sample_not_only_the_decimated_updates():
    # vibration at the sample rate's Nyquist frequency: every 10th sample (the 100 Hz update
    # instants at 1 kHz) reads +2 m/s^2 sideways; averaged over all samples it is zero
    settings = FilterSettings(update_rate_hz=100.0)
    f = AhrsFilter(settings)
    g = np.array([0.0, 0.0, -9.80665])
    out = None
    for i in range(22000):
        a = g + ((-1) ** i) * np.array([2.0, 0.0, 0.0]) if i >= 2000 else g  # 2 s quiet, then 20 s shaking
        out = f.step(i * 0.001, np.zeros(3), a, np.array([20.0, 0.0, 45.0]) + 1e-6 * (i % 7))
    assert abs(out.pitch_deg) < 0.2 and abs(out.roll_deg) < 0.2


def test_accel_low_pass_order_is_validated():
    # by the settings themselves (FilterSettings.__post_init__), before any filter exists
    with pytest.raises(ValueError, match="accel_lp_order"):
        AhrsFilter(FilterSettings(accel_lp_order=3))
    with pytest.raises(ValueError, match="update_rate_hz"):
        FilterSettings(update_rate_hz=0.0)


def test_temperature_is_optional_and_bad_values_move_nothing():
    """step() takes the sensor temperature; without one the slope is not reported; a NaN
    is counted, a jump beyond max_temp_step_C is counted and does not move b."""
    ch = simulate(SimSettings(scenario="tumble", seed=4, rate_hz=100.0), 60.0)
    f = AhrsFilter()
    _run(ch, f)
    est = f.calibration_estimate()
    assert est.temp_C is None and est.hard_iron_tempco_uT_per_C is None
    g = AhrsFilter()
    n = len(ch.t_s)
    for i in range(n):
        m = ch.mag_uT[i]
        T = 25.0 if i < n - 50 else (math.nan if i == n - 50 else 60.0)  # a NaN, then a 35 C jump
        g.step(float(ch.t_s[i]), ch.gyro_rad_s[i], ch.accel_m_s2[i], None if math.isnan(m[0]) else m, temp_C=T)
    est = g.calibration_estimate()
    assert g.stats["nonfinite_inputs"] >= 1 and g.stats["temp_jumps"] == 1
    assert est.temp_C == 60.0
    np.testing.assert_allclose(est.hard_iron_tempco_uT_per_C, 0.0, atol=0.05)  # nothing to learn at 25 C
    assert float(np.linalg.norm(est.b_uT - ch.hard_iron_true_uT[-1])) < 1.0  # the jump did not drag b


@pytest.mark.slow
def test_hard_iron_temperature_slope_is_learned_online_while_mostly_yawing():
    """Issue 11 item 4: a 5 -> 45 C ramp after a calibration dance, then driving (mostly
    yaw); the hard iron moves 0.3, -0.2, 0.4 uT/C. Given the temperature, the filter
    learns the slope and its b follows the truth; withheld, b lags."""
    sim = SimSettings(scenario="tumble_then_drive", seed=2, rate_hz=100.0, temp_start_C=5.0,
                      temp_ramp_C_per_s=40.0 / 400.0, hard_iron_tempco_uT_per_C=(0.3, -0.2, 0.4))
    ch = simulate(sim, 400.0)
    errs = {}
    for with_temp in (True, False):
        f = AhrsFilter()
        n = len(ch.t_s)
        e = np.zeros(n)
        for i in range(n):
            m = ch.mag_uT[i]
            out = f.step(float(ch.t_s[i]), ch.gyro_rad_s[i], ch.accel_m_s2[i], None if math.isnan(m[0]) else m,
                         temp_C=float(ch.temp_C[i]) if with_temp else None)
            e[i] = np.linalg.norm(out.calibration.b_uT - ch.hard_iron_true_uT[i]) if out is not None else np.nan
        errs[with_temp] = e
        if with_temp:
            k = f.calibration_estimate().hard_iron_tempco_uT_per_C
            np.testing.assert_allclose(k, [0.3, -0.2, 0.4], atol=0.03)
    late = slice(int(len(ch.t_s) * 0.5), None)  # the second half: 25 -> 45 C while driving
    assert float(np.max(errs[True][late])) < 0.5
    assert float(np.max(errs[False][late])) > 2.0 * float(np.max(errs[True][late]))


def test_rotate_back_is_the_transposed_rotation_of_the_gyro_increment():
    from ahrs.aiding.accel_fuse import rotate_back as _rotate_back
    from ahrs.quat import quat_from_rotvec, quat_to_rotmat

    rng = np.random.default_rng(11)
    for scale in (1e-9, 1e-3, 0.3, 2.5):
        w = rng.standard_normal(3) * scale
        v = rng.standard_normal(3)
        np.testing.assert_allclose(_rotate_back(v, w), quat_to_rotmat(quat_from_rotvec(w)).T @ v, atol=1e-12)


@pytest.mark.parametrize("seed", range(4))
def test_the_masked_update_is_the_joseph_form_for_any_gain(seed):
    """update_masked computes (I-KH) P (I-KH)^T + K R K^T in an expanded form; check it
    against the textbook product with a masked gain and tilt-only accelerometer rows."""
    from ahrs.filter import _ErrorStateEKF
    from ahrs.index import IDX

    rng = np.random.default_rng(seed)
    n, m = IDX.dim, 6
    A = rng.normal(size=(n, n))
    P0 = A @ A.T + n * np.eye(n)
    H = rng.normal(size=(m, n))
    R = rng.uniform(0.5, 2.0, m)
    y = rng.normal(size=m)
    mask = (rng.uniform(size=n) > 0.3).astype(float)
    down = rng.normal(size=3)
    down /= np.linalg.norm(down)
    ekf = _ErrorStateEKF()
    ekf.P = P0.copy()
    PHT, S = ekf.innovation_cov(H, R)
    ekf.update_masked(y, H, R, PHT, S, mask, 3, down)

    K = P0 @ H.T @ np.linalg.inv(H @ P0 @ H.T + np.diag(R)) * mask[:, None]
    K[IDX.attitude, 0:3] -= np.outer(down, down @ K[IDX.attitude, 0:3])
    I_KH = np.eye(n) - K @ H
    P_ref = I_KH @ P0 @ I_KH.T + K @ np.diag(R) @ K.T
    np.testing.assert_allclose(ekf.x, K @ y, atol=1e-12)
    np.testing.assert_allclose(ekf.P, P_ref, rtol=1e-10, atol=1e-10)
    assert np.all(np.linalg.eigvalsh(ekf.P) > 0.0)


def test_the_update_with_every_gain_is_filterpys_ekf_update():
    """With no mask, update_masked is filterpy's ExtendedKalmanFilter.update (Joseph form)."""
    from filterpy.kalman import ExtendedKalmanFilter

    from ahrs.filter import _ErrorStateEKF
    from ahrs.index import IDX

    rng = np.random.default_rng(7)
    n, m = IDX.dim, 3
    A = rng.normal(size=(n, n))
    P0 = A @ A.T + n * np.eye(n)
    H = rng.normal(size=(m, n))
    R = rng.uniform(0.5, 2.0, m)
    z = rng.normal(size=m)
    ref = ExtendedKalmanFilter(dim_x=n, dim_z=m)
    ref.x = np.zeros((n, 1))
    ref.P = P0.copy()
    ref.update(z.reshape(m, 1), lambda x: H, lambda x: H @ x, R=np.diag(R))
    ekf = _ErrorStateEKF()
    ekf.P = P0.copy()
    PHT, S = ekf.innovation_cov(H, R)
    ekf.update_masked(z, H, R, PHT, S, None)
    np.testing.assert_allclose(ekf.x, ref.x.reshape(-1), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(ekf.P, ref.P, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(ekf.S, ref.S, rtol=1e-12)


def test_a_loaded_calibration_with_its_field_strength_learns_the_dip_it_lacks():
    """load_calibration(cal, field_uT) with learning off: the file has no dip; a default dip
    held fixed tilted the heading by about 1 deg (66 deg true dip, 0.4-1.3 deg RMSE). The
    dip now comes from the readings."""
    ch = simulate(SimSettings(scenario="tumble", seed=3, rate_hz=100.0, dip_deg=66.0), 120.0)
    f = AhrsFilter(FilterSettings(online_calibration=False))
    f.load_calibration(ch.true_calibration(0), field_uT=50.0)
    outs = _run(ch, f)
    head = [_heading_err_deg(o, q) for o, q in zip(outs[3000:], ch.quat_true[3000:])]
    assert float(np.sqrt(np.mean(np.square(head)))) < 0.15
    assert abs(f.field_reference.dip_deg - 66.0) < 0.5

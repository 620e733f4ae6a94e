"""Tests of the IMU simulator (drivers/sim/) against its own ground truth."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from ahrs.quat import (
    quat_conj,
    quat_from_rotvec,
    quat_mul,
    quat_normalize,
    quat_to_euler_deg,
    quat_to_rotmat,
    quat_to_rotmat_array,
    quat_to_rotvec,
)
from drivers.sim import PHASES, SCENARIOS, SimChunk, SimSettings, Simulator, simulate
from calib.model import HardSoftIron

G = 9.80665


def _angle(q1: np.ndarray, q2: np.ndarray) -> float:
    return float(np.linalg.norm(quat_to_rotvec(quat_mul(quat_conj(q1), q2))))


def test_rest_accel_is_gravity_and_gyro_is_bias():
    s = SimSettings(scenario="rest", seed=4)
    c = simulate(s, 5.0)
    assert np.all(c.phase == 0)
    # fixed orientation roll 10, pitch -5, yaw 40
    yaw, pitch, roll = quat_to_euler_deg(c.quat_true[0])
    assert (yaw, pitch, roll) == pytest.approx((40.0, -5.0, 10.0), abs=1e-9)
    assert np.ptp(c.quat_true, axis=0).max() == 0.0
    R = quat_to_rotmat(c.quat_true[0])
    f_expected = R.T @ np.array([0.0, 0.0, -G])
    np.testing.assert_allclose(c.accel_true_m_s2, np.tile(f_expected, (len(c), 1)), atol=1e-12)
    # noisy readings: mean within a few standard errors, spread as specified
    sig_a = s.accel_noise_m_s2_sqrt_hz * math.sqrt(s.rate_hz)
    np.testing.assert_allclose(c.accel_m_s2.mean(axis=0), f_expected, atol=5 * sig_a / math.sqrt(len(c)))
    assert np.std(c.accel_m_s2 - f_expected, axis=0) == pytest.approx([sig_a] * 3, rel=0.1)
    sig_g = s.gyro_noise_rad_s_sqrt_hz * math.sqrt(s.rate_hz)
    np.testing.assert_allclose(c.gyro_rad_s.mean(axis=0), c.gyro_bias_true.mean(axis=0), atol=5 * sig_g / math.sqrt(len(c)))
    np.testing.assert_allclose(c.gyro_bias_true[0], s.gyro_bias_rad_s, atol=1e-5)  # 25 C, walk just started
    assert np.std(c.gyro_rad_s - c.gyro_bias_true, axis=0) == pytest.approx([sig_g] * 3, rel=0.1)


@pytest.mark.parametrize("scenario", ["tumble", "attached_magnet", "strong_iron", "temp_ramp"])
def test_true_calibration_recovers_field_strength_and_dip(scenario):
    s = SimSettings(scenario=scenario, seed=2, rate_hz=20.0, declination_deg=12.0).without_noise()
    c = simulate(s, 90.0)
    R = quat_to_rotmat_array(c.quat_true)
    M = np.stack([c.true_calibration(i).apply(c.mag_uT[i]) for i in range(len(c))])
    np.testing.assert_allclose(np.linalg.norm(M, axis=1), s.field_strength_uT, rtol=1e-9)
    # dip against gravity: "down" in the body from the specific force (a is small while tumbling)
    down_true = np.einsum("nji,j->ni", R, np.array([0.0, 0.0, 1.0]))
    dip = np.degrees(np.arcsin(np.sum(M * down_true, axis=1) / np.linalg.norm(M, axis=1)))
    np.testing.assert_allclose(dip, s.dip_deg, atol=1e-7)
    down_acc = -c.accel_m_s2 / np.linalg.norm(c.accel_m_s2, axis=1, keepdims=True)
    dip_acc = np.degrees(np.arcsin(np.sum(M * down_acc, axis=1) / s.field_strength_uT))
    assert np.median(np.abs(dip_acc - s.dip_deg)) < 3.0
    # world field: magnetic north 12 deg east of true north
    Mw = np.einsum("nij,nj->ni", R, M)
    np.testing.assert_allclose(Mw, np.tile(c.field_world_uT, (len(c), 1)), atol=1e-8)
    assert math.degrees(math.atan2(c.field_world_uT[1], c.field_world_uT[0])) == pytest.approx(12.0)
    # the uncalibrated field is off (the calibration matters)
    assert np.max(np.abs(np.linalg.norm(c.mag_uT, axis=1) - s.field_strength_uT)) > 5.0


def test_scenario_overrides_of_the_iron():
    c = simulate(SimSettings(scenario="strong_iron").without_noise(), 0.1)
    np.testing.assert_allclose(c.hard_iron_true_uT[0], (250.0, -120.0, 80.0))
    ev = np.linalg.eigvalsh(c.soft_iron_C_true)
    assert ev[-1] / ev[0] == pytest.approx(1.5)
    np.testing.assert_allclose(c.soft_iron_C_true, c.soft_iron_C_true.T)

    s = SimSettings(scenario="attached_magnet", rate_hz=10.0).without_noise()
    c = simulate(s, 70.0)
    i60 = 600
    np.testing.assert_allclose(c.hard_iron_true_uT[i60] - c.hard_iron_true_uT[i60 - 1], (25.0, -15.0, 10.0))
    np.testing.assert_allclose(c.hard_iron_true_uT[:i60], np.tile(s.hard_iron_uT, (i60, 1)))

    s = SimSettings(scenario="temp_ramp", rate_hz=10.0, temp_start_C=20.0).without_noise()
    c = simulate(s, 100.0)
    assert np.diff(c.temp_C) == pytest.approx(np.full(len(c) - 1, 0.005))
    dT = c.temp_C[-1] - 25.0
    np.testing.assert_allclose(c.hard_iron_true_uT[-1], np.add(s.hard_iron_uT, np.multiply(s.hard_iron_tempco_uT_per_C, dT)))
    np.testing.assert_allclose(c.gyro_bias_true[-1], np.add(s.gyro_bias_rad_s, np.multiply(s.gyro_bias_tempco_rad_s_per_C, dT)))
    # an explicit ramp wins
    c = simulate(SimSettings(scenario="temp_ramp", rate_hz=10.0, temp_ramp_C_per_s=-0.01), 10.0)
    assert c.temp_C[-1] - c.temp_C[0] == pytest.approx(-0.01 * 9.9)


@pytest.mark.parametrize("scenario", ["tumble", "drive", "mixed"])
def test_gyro_integration_reproduces_truth(scenario):
    s = SimSettings(scenario=scenario, seed=7).without_noise()
    sim = Simulator(s)
    if scenario == "mixed":
        sim.generate(int(57 * s.rate_hz))  # across the tumble -> transition -> drive boundaries
    c = sim.generate(int(10 * s.rate_hz))
    w = c.gyro_rad_s - c.gyro_bias_true
    np.testing.assert_allclose(w, c.gyro_true_rad_s, atol=1e-15)
    dt = 1.0 / s.rate_hz
    q = c.quat_true[0]
    worst = 0.0
    # each reading is the mean rate over the interval ending at its sample (as an IMU with
    # internal filtering delivers): integrating it over that interval gives the truth
    for i in range(len(c) - 1):
        q = quat_normalize(quat_mul(q, quat_from_rotvec(w[i + 1] * dt)))
        worst = max(worst, _angle(q, c.quat_true[i + 1]))
    assert worst < 1e-9  # rad, over 10 s
    assert np.linalg.norm(c.gyro_true_rad_s, axis=1).max() > 0.1  # it did move


def test_chunked_generation_equals_one_shot():
    s = SimSettings(scenario="mixed", rate_hz=50.0, mag_rate_hz=12.5, seed=3)
    n = int(140 * s.rate_hz)  # a whole 130 s cycle and into the next
    one = Simulator(s).generate(n)
    sim = Simulator(s)
    rng = np.random.default_rng(0)
    parts = []
    while sim.n_generated < n:
        k = int(min(rng.integers(0, 700), n - sim.n_generated))
        parts.append(sim.generate(k))
        assert sim.t_s == pytest.approx(sim.n_generated / s.rate_hz)
    many = SimChunk.concatenate(parts)
    assert len(many) == len(one) == n
    np.testing.assert_array_equal(many.t_s, one.t_s)
    np.testing.assert_array_equal(many.phase, one.phase)
    np.testing.assert_array_equal(many.mag_disturbed_true, one.mag_disturbed_true)
    np.testing.assert_array_equal(np.isnan(many.mag_uT), np.isnan(one.mag_uT))
    for name in ("gyro_rad_s", "accel_m_s2", "mag_uT", "temp_C", "quat_true", "gyro_bias_true", "hard_iron_true_uT"):
        np.testing.assert_allclose(getattr(many, name), getattr(one, name), rtol=0, atol=1e-9, err_msg=name)
    assert set(np.unique(one.phase)) == {0, 1, 2, 4, 5}


def test_deterministic_per_seed():
    a = simulate(SimSettings(scenario="mixed", seed=11, rate_hz=20.0), 30.0)
    b = simulate(SimSettings(scenario="mixed", seed=11, rate_hz=20.0), 30.0)
    c = simulate(SimSettings(scenario="mixed", seed=12, rate_hz=20.0), 30.0)
    for name in ("gyro_rad_s", "accel_m_s2", "mag_uT", "quat_true"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        assert not np.allclose(getattr(a, name), getattr(c, name))


def test_mag_nan_pattern():
    s = SimSettings(scenario="tumble", rate_hz=200.0, mag_rate_hz=50.0)
    sim = Simulator(s)
    c = SimChunk.concatenate([sim.generate(k) for k in (3, 7, 1, 0, 29)])
    has = ~np.isnan(c.mag_uT).any(axis=1)
    assert np.array_equal(has, np.arange(40) % 4 == 0)
    assert np.isnan(c.mag_uT[~has]).all()
    assert np.isfinite(c.gyro_rad_s).all() and np.isfinite(c.accel_m_s2).all()
    assert np.isfinite(simulate(SimSettings(scenario="tumble"), 0.2).mag_uT).all()


@pytest.mark.parametrize("scenario", ["magnet", "mixed"])
def test_magnet_flag_only_in_magnet_phases(scenario):
    s = SimSettings(scenario=scenario, rate_hz=20.0, seed=5).without_noise()
    c = simulate(s, 250.0)  # magnet: passes at 20, 60, ..., 220 s; mixed: at 120 and 250 s
    flagged = c.mag_disturbed_true
    assert flagged.any()
    assert np.all(c.phase[flagged] == PHASES_CODE["magnet_pass"])
    # each pass is flagged for a few seconds
    starts = np.flatnonzero(np.diff(flagged.astype(int)) == 1)
    assert len(starts) == (6 if scenario == "magnet" else 2)
    assert 2.0 < flagged.sum() / s.rate_hz / len(starts) < 10.0
    # the disturbance really is in the readings, ~40 uT at its peak, none outside
    R = quat_to_rotmat_array(c.quat_true)
    M = np.stack([c.true_calibration(i).apply(c.mag_uT[i]) for i in range(len(c))])
    extra = np.linalg.norm(np.einsum("nij,nj->ni", R, M) - c.field_world_uT, axis=1)
    assert 30.0 < extra.max() < 50.0
    assert np.all(extra[c.phase != PHASES_CODE["magnet_pass"]] < 1e-8)
    np.testing.assert_array_equal(flagged, extra > 2.0)


PHASES_CODE = {v: k for k, v in PHASES.items()}


def test_no_magnet_flag_without_magnet():
    c = simulate(SimSettings(scenario="tumble", rate_hz=10.0), 100.0)
    assert not c.mag_disturbed_true.any()
    assert np.all(c.phase == PHASES_CODE["tumble"])


def test_yaw_only_has_no_tilt():
    c = simulate(SimSettings(scenario="yaw_only", seed=9), 60.0)
    np.testing.assert_array_equal(c.quat_true[:, 1:3], 0.0)
    np.testing.assert_array_equal(c.gyro_true_rad_s[:, :2], 0.0)
    yaw = np.unwrap(2 * np.arctan2(c.quat_true[:, 3], c.quat_true[:, 0]))
    assert np.ptp(yaw) > 2 * math.pi  # at least one full turn in a minute
    np.testing.assert_allclose(c.accel_true_m_s2, np.tile([0.0, 0.0, -G], (len(c), 1)), atol=1e-12)


def test_drive_is_vehicle_like():
    s = SimSettings(scenario="drive", seed=6, rate_hz=20.0)
    c = simulate(s, 300.0)
    e = np.array([quat_to_euler_deg(q) for q in c.quat_true])
    assert np.abs(e[:, 1]).max() < 5.0 and np.abs(e[:, 2]).max() < 5.0
    yaw = np.unwrap(np.radians(e[:, 0]))
    w = c.gyro_true_rad_s[:, 2]
    assert w.max() > 0.1 and w.min() < -0.1  # turns both ways
    assert np.ptp(yaw) > 2 * math.pi
    R = quat_to_rotmat_array(c.quat_true)
    a_world = np.einsum("nij,nj->ni", R, c.accel_true_m_s2) + [0.0, 0.0, G]
    horiz = np.linalg.norm(a_world[:, :2], axis=1)
    assert 0.5 < np.median(horiz) and horiz.max() < 6.0


def test_tumble_covers_the_sphere():
    c = simulate(SimSettings(scenario="tumble", seed=1, rate_hz=20.0).without_noise(), 60.0)
    R = quat_to_rotmat_array(c.quat_true)
    down = np.einsum("nji,j->ni", R, np.array([0.0, 0.0, 1.0]))
    octants = {tuple(x) for x in (down > 0).astype(int)}
    assert len(octants) == 8
    rate = np.linalg.norm(c.gyro_true_rad_s, axis=1)
    assert 0.5 < np.median(rate) < 2.0


def test_mixed_program_phases_in_order():
    s = SimSettings(scenario="mixed", rate_hz=10.0, seed=1).without_noise()
    c = simulate(s, 130.0)
    change = np.flatnonzero(np.diff(c.phase)) + 1
    seq = [int(c.phase[0])] + [int(c.phase[i]) for i in change]
    assert seq == [1, 4, 2, 4, 0, 1, 5, 1]
    rest = c.phase == 0
    e = np.array([quat_to_euler_deg(q) for q in c.quat_true[rest]])
    np.testing.assert_allclose(e[:, 1:], np.tile([-5.0, 10.0], (len(e), 1)), atol=1e-6)
    drive = c.phase == 2
    e = np.array([quat_to_euler_deg(q) for q in c.quat_true[drive]])
    assert np.abs(e[:, 1:]).max() < 5.0


def test_api_edges():
    sim = Simulator(SimSettings())
    assert sim.t_s == 0.0
    empty = sim.generate(0)
    assert len(empty) == 0 and empty.mag_uT.shape == (0, 3) and empty.quat_true.shape == (0, 4)
    sim.generate(3)
    assert sim.t_s == pytest.approx(3 / 200.0)
    with pytest.raises(ValueError):
        sim.generate(-1)
    with pytest.raises(ValueError):
        simulate(SimSettings(), float("nan"))
    cal = simulate(SimSettings(), 0.01).true_calibration(0)
    assert isinstance(cal, HardSoftIron)
    assert set(SCENARIOS) == {"tumble", "drive", "yaw_only", "rest", "magnet", "attached_magnet", "strong_iron", "temp_ramp", "mixed",
                              "fast_tumble", "clip_magnet", "carried_past_magnet", "temp_sweep", "tumble_then_drive"}


@pytest.mark.parametrize(
    "kwargs",
    [
        {"rate_hz": 0.0},
        {"rate_hz": -200.0},
        {"rate_hz": float("nan")},
        {"rate_hz": "200"},
        {"mag_rate_hz": 0.0},
        {"mag_rate_hz": 400.0},
        {"seed": -1},
        {"seed": 1.5},
        {"scenario": "loop"},
        {"hard_iron_uT": (1.0, 2.0)},
        {"hard_iron_uT": (1.0, 2.0, float("inf"))},
        {"soft_iron_C": ((1.0, 0.1, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))},  # not symmetric
        {"soft_iron_C": ((1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, 1.0))},  # not positive definite
        {"soft_iron_C": ((1.0, 0.0), (0.0, 1.0))},
        {"field_strength_uT": 0.0},
        {"dip_deg": 91.0},
        {"gyro_noise_rad_s_sqrt_hz": -1e-5},
        {"mag_noise_uT_sqrt_hz": float("nan")},
        {"gravity_m_s2": 0.0},
    ],
)
def test_bad_settings_raise(kwargs):
    with pytest.raises(ValueError):
        SimSettings(**kwargs)


def test_unknown_scenario_lists_accepted():
    with pytest.raises(ValueError, match="tumble.*mixed"):
        SimSettings(scenario="nope")


def test_noise_levels_and_mag_decimation():
    s = SimSettings(scenario="rest", rate_hz=200.0, mag_rate_hz=20.0, seed=8)
    c = simulate(s, 20.0)
    has = ~np.isnan(c.mag_uT[:, 0])
    clean = simulate(s.without_noise(), 20.0)
    err = c.mag_uT[has] - clean.mag_uT[has]
    sig = s.mag_noise_uT_sqrt_hz * math.sqrt(20.0)  # the magnetometer's own rate
    assert np.std(err, axis=0) == pytest.approx([sig] * 3, rel=0.15)
    np.testing.assert_array_equal(clean.gyro_rad_s, clean.gyro_true_rad_s + clean.gyro_bias_true)
    np.testing.assert_array_equal(clean.accel_m_s2, clean.accel_true_m_s2)


def test_odd_rate_mixed_program_tiles_without_gaps():
    s = SimSettings(scenario="mixed", rate_hz=3.3, seed=2)
    c = simulate(s, 400.0)
    assert len(c) == 1320
    np.testing.assert_allclose(np.diff(c.t_s), 1 / 3.3)
    assert set(np.unique(c.phase)) == {0, 1, 2, 4, 5}


# -- realism options (all off by default) ------------------------------------------------------

_QUIET = dict(gyro_noise_rad_s_sqrt_hz=0.0, gyro_bias_walk_rad_s2_sqrt_hz=0.0, accel_noise_m_s2_sqrt_hz=0.0,
              mag_noise_uT_sqrt_hz=0.0, drive_vibration_m_s2=0.0)


def _world_field(c: SimChunk) -> np.ndarray:
    """The field the readings show, calibrated with the truth and turned to the world frame."""
    M = np.stack([c.true_calibration(i).apply(c.mag_uT[i]) for i in range(len(c))])
    return np.einsum("nij,nj->ni", quat_to_rotmat_array(c.quat_true), M)


def test_defaults_have_no_realism():
    s = SimSettings()
    assert s == SimSettings(gyro_scale_error=(0, 0, 0), mag_delay_s=0.0, room_field_variation=0.0, tap_interval_s=None,
                            gyro_range_rad_s=None, vibration_m_s2=0.0, gyro_bias_instability_rad_s=0.0, mag_lsb_uT=0.0)
    c = simulate(SimSettings(scenario="magnet", rate_hz=20.0, seed=5).without_noise(), 60.0)
    np.testing.assert_array_equal(c.gyro_response_true, np.eye(3))
    np.testing.assert_array_equal(c.accel_response_true, np.eye(3))
    np.testing.assert_array_equal(c.ambient_field_world_uT, np.tile(c.field_world_uT, (len(c), 1)))
    np.testing.assert_array_equal(c.position_m, 0.0)
    assert not c.tap_true.any()
    # the magnet's field is the disturbance truth, and the readings are Earth + it
    np.testing.assert_allclose(_world_field(c), c.ambient_field_world_uT + c.disturbance_world_uT, atol=1e-8)
    np.testing.assert_array_equal(c.mag_disturbed_true, np.linalg.norm(c.disturbance_world_uT, axis=1) > 2.0)


def test_scale_factor_and_misalignment_errors():
    from calib.linear import OFFDIAG_INDEX, LinearSensorModel

    e_g, a_g = (0.005, -0.004, 0.006), (0.003, -0.002, 0.001, 0.004, -0.003, 0.002)
    e_a, a_a = (0.002, 0.003, -0.004), (0.001, 0.0, -0.002, 0.001, 0.002, -0.001)
    s = SimSettings(scenario="tumble", seed=3, rate_hz=50.0, gyro_scale_error=e_g, gyro_misalignment_rad=a_g,
                    accel_scale_error=e_a, accel_misalignment_rad=a_a).without_noise()
    c = simulate(s, 60.0)
    for reading, true, scale, mis in ((c.gyro_rad_s - c.gyro_bias_true, c.gyro_true_rad_s, e_g, a_g),
                                      (c.accel_m_s2, c.accel_true_m_s2, e_a, a_a)):
        # the response matrix fitted from the data is diag(1 + e) A^-1 ...
        K_fit = np.linalg.lstsq(true, reading, rcond=None)[0].T
        A = np.eye(3)
        for (r, col), v in zip(OFFDIAG_INDEX, mis):
            A[r, col] = v
        np.testing.assert_allclose(K_fit, np.diag(1.0 + np.array(scale)) @ np.linalg.inv(A), atol=1e-12)
        # ... which calib.linear's model with that A and s = 1 + e undoes
        model = LinearSensorModel(A, 1.0 + np.array(scale), np.zeros(3))
        np.testing.assert_allclose(model.apply(reading), true, atol=1e-12)
        # the errors are of the size set: a few parts per thousand of the signal
        moving = np.linalg.norm(true, axis=1) > 0.1
        rel = np.linalg.norm(reading - true, axis=1)[moving] / np.linalg.norm(true, axis=1)[moving]
        assert 1e-3 < np.median(rel) < 1e-2
    np.testing.assert_allclose(c.gyro_response_true, s.gyro_response)
    np.testing.assert_allclose(c.accel_response_true, s.accel_response)


def test_gyro_bias_instability_is_first_order_gauss_markov():
    sigma, tau, rate = 1e-3, 2.0, 10.0
    s = SimSettings(scenario="rest", seed=4, rate_hz=rate, gyro_bias_instability_rad_s=sigma, gyro_bias_corr_time_s=tau, **_QUIET)
    c = simulate(s, 800.0)  # 400 correlation times
    gm = c.gyro_bias_true - np.array(s.gyro_bias_rad_s)
    np.testing.assert_array_equal(c.gyro_rad_s, c.gyro_true_rad_s + c.gyro_bias_true)
    assert np.std(gm, axis=0) == pytest.approx([sigma] * 3, rel=0.15)
    lag = int(tau * rate)
    for ax in range(3):
        x = gm[:, ax] - gm[:, ax].mean()
        rho = float(np.sum(x[:-lag] * x[lag:]) / np.sum(x * x))
        assert rho == pytest.approx(math.exp(-1.0), abs=0.08)  # correlation e^-1 after one tau
        # exactly AR(1): what phi = exp(-dt/tau) does not explain is white, of std sigma sqrt(1 - phi^2)
        phi = math.exp(-1.0 / lag)
        e = gm[1:, ax] - phi * gm[:-1, ax]
        assert np.std(e) == pytest.approx(sigma * math.sqrt(1.0 - phi * phi), rel=0.05)
        assert abs(np.corrcoef(e[1:], e[:-1])[0, 1]) < 0.05
    # stationary from the start: the first values already spread like sigma (over seeds)
    b0 = [simulate(SimSettings(scenario="rest", seed=k, rate_hz=rate, gyro_bias_instability_rad_s=sigma, **_QUIET), 0.1)
          .gyro_bias_true[0, 0] - s.gyro_bias_rad_s[0] for k in range(200)]
    assert np.std(b0) == pytest.approx(sigma, rel=0.2)


@pytest.mark.parametrize("mag_rate_hz", [None, 100.0])
def test_magnetometer_delay_shows_the_field_of_the_past_attitude(mag_rate_hz):
    delay = 0.007
    s = SimSettings(scenario="tumble", seed=6, rate_hz=200.0, mag_rate_hz=mag_rate_hz, mag_delay_s=delay).without_noise()
    sim = Simulator(s)
    c = SimChunk.concatenate([sim.generate(k) for k in (1, 3, 500, 1496, 2000)])  # 20 s, odd chunks
    # the same trajectory at 1 kHz (same 1 ms integration step) has a sample 7 ms before each one
    fine = simulate(replace_settings(s, rate_hz=1000.0, mag_rate_hz=None, mag_delay_s=0.0), 20.0)
    i = np.arange(2, len(c))
    i = i[~np.isnan(c.mag_uT[i, 0])]
    q_then = fine.quat_true[5 * i - 7]
    cal = c.true_calibration(0)
    expected = np.stack([np.linalg.solve(cal.C, quat_to_rotmat(qq).T @ c.field_world_uT) for qq in q_then]) + cal.b_uT
    np.testing.assert_allclose(c.mag_uT[i], expected, atol=5e-4)  # uT (1e-5 rad): slerp between the 5 ms samples
    # the effect has the expected size: the body turned by omega * delay meanwhile
    now = np.stack([np.linalg.solve(cal.C, quat_to_rotmat(qq).T @ c.field_world_uT) for qq in c.quat_true[i]]) + cal.b_uT
    B = np.stack([quat_to_rotmat(qq).T @ c.field_world_uT for qq in c.quat_true[i]])
    predicted = np.linalg.norm(np.linalg.solve(cal.C, np.cross(c.gyro_true_rad_s[i], B).T).T, axis=1) * delay
    lag_err = np.linalg.norm(c.mag_uT[i] - now, axis=1)
    moving = predicted > 0.05
    assert moving.mean() > 0.5 and lag_err.max() > 0.3
    np.testing.assert_allclose(lag_err[moving], predicted[moving], rtol=0.05)
    if mag_rate_hz is not None:
        assert np.array_equal(~np.isnan(c.mag_uT[:, 0]), np.arange(len(c)) % 2 == 0)


def replace_settings(s: SimSettings, **kw) -> SimSettings:
    from dataclasses import replace

    return replace(s, **kw)


def test_quantisation_rounds_readings_to_the_grid():
    lsb = {"gyro_lsb_rad_s": 1e-3, "accel_lsb_m_s2": 0.01, "mag_lsb_uT": 0.3}
    s = SimSettings(scenario="tumble", seed=2, rate_hz=100.0, mag_rate_hz=50.0)
    raw, q = simulate(s, 60.0), simulate(replace_settings(s, **lsb), 60.0)
    for name, key in (("gyro_rad_s", "gyro_lsb_rad_s"), ("accel_m_s2", "accel_lsb_m_s2"), ("mag_uT", "mag_lsb_uT")):
        a, b, step = getattr(raw, name), getattr(q, name), lsb[key]
        np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
        ok = ~np.isnan(a)
        units = b[ok] / step
        np.testing.assert_allclose(units, np.round(units), atol=1e-6)  # on the grid
        err = b[ok] - a[ok]
        assert np.abs(err).max() <= 0.5 * step * (1 + 1e-9)
        assert np.std(err) == pytest.approx(step / math.sqrt(12.0), rel=0.05)  # uniform over one step


def test_room_field_varies_with_position_by_the_set_amounts():
    s = SimSettings(scenario="tumble", seed=3, rate_hz=10.0, room_field_variation=0.1, room_field_direction_deg=5.0).without_noise()
    c = simulate(s, 650.0)
    F = np.linalg.norm(c.ambient_field_world_uT, axis=1) / s.field_strength_uT
    assert 0.899 < F.min() < 0.905 and 1.095 < F.max() < 1.101  # +-10 % over the path
    m_hat = c.field_world_uT / np.linalg.norm(c.field_world_uT)
    angle = np.degrees(np.arccos(np.clip(c.ambient_field_world_uT @ m_hat / (F * s.field_strength_uT), -1.0, 1.0)))
    assert 4.8 < angle.max() < 5.01 and np.median(angle) > 1.0  # (normalised over the path sampled at 0.25 s)
    # the readings show it
    np.testing.assert_allclose(_world_field(c), c.ambient_field_world_uT, atol=1e-8)
    # the position wanders about 1 m, slowly; the field is smooth along it
    assert np.all((np.ptp(c.position_m, axis=0) > 0.7) & (np.ptp(c.position_m, axis=0) < 1.01))
    assert np.linalg.norm(np.diff(c.position_m, axis=0), axis=1).max() * s.rate_hz < 0.5  # m/s
    assert np.linalg.norm(np.diff(c.ambient_field_world_uT, axis=0), axis=1).max() < 0.2  # uT per 0.1 s
    # a function of the position: the path repeats after 600 s, the field with it, the attitude does not
    k = int(600 * s.rate_hz)
    np.testing.assert_allclose(c.position_m[k:], c.position_m[:-k], atol=1e-9)
    np.testing.assert_allclose(c.ambient_field_world_uT[k:], c.ambient_field_world_uT[:-k], atol=1e-9)
    assert np.abs(c.quat_true[k:] - c.quat_true[:-k]).max() > 0.5


def test_room_field_holds_still_while_at_rest():
    s = SimSettings(scenario="mixed", seed=1, rate_hz=10.0, room_field_variation=0.1, room_field_direction_deg=5.0)
    c = simulate(s, 130.0)
    rest = c.phase == 0
    assert rest.sum() > 100
    np.testing.assert_array_equal(np.ptp(c.position_m[rest], axis=0), 0.0)
    np.testing.assert_array_equal(np.ptp(c.ambient_field_world_uT[rest], axis=0), 0.0)
    assert np.ptp(np.linalg.norm(c.ambient_field_world_uT[c.phase == 1], axis=1)) > 1.0


def test_vibration_sinusoid_plus_noise():
    s = SimSettings(scenario="rest", seed=5, rate_hz=200.0, vibration_m_s2=0.2, vibration_hz=37.0, **_QUIET)
    c = simulate(s, 60.0)
    static = simulate(replace_settings(s, vibration_m_s2=0.0), 60.0)
    v = c.accel_m_s2 - static.accel_m_s2
    np.testing.assert_array_equal(c.accel_m_s2, c.accel_true_m_s2)  # part of the true motion
    assert np.sqrt(np.mean(v**2, axis=0)) == pytest.approx([0.2] * 3, rel=0.05)
    # half the power in a 37 Hz line of amplitude 0.2 m/s^2
    w = 2.0 * math.pi * 37.0 * c.t_s
    amp = np.hypot(2.0 * np.mean(v * np.sin(w)[:, None], axis=0), 2.0 * np.mean(v * np.cos(w)[:, None], axis=0))
    assert amp == pytest.approx([0.2] * 3, rel=0.05)
    g = c.gyro_rad_s - c.gyro_true_rad_s - c.gyro_bias_true
    assert np.sqrt(np.mean(g**2, axis=0)) == pytest.approx([0.2 * s.vibration_gyro_rad_s_per_m_s2] * 3, rel=0.05)
    np.testing.assert_array_equal(static.gyro_rad_s, static.gyro_bias_true)


def test_taps_are_short_pulses_with_a_gyro_kick():
    s = SimSettings(scenario="rest", seed=7, rate_hz=1000.0, tap_interval_s=5.0, tap_peak_m_s2=40.0,
                    tap_gyro_kick_rad_s=0.05, **_QUIET)
    c = simulate(s, 60.0)
    static = c.accel_true_m_s2[0]
    a = np.linalg.norm(c.accel_m_s2 - static, axis=1)
    g = np.linalg.norm(c.gyro_rad_s - c.gyro_bias_true, axis=1)
    starts = np.flatnonzero(np.diff(c.tap_true.astype(int)) == 1) + 1
    assert len(starts) == 12  # one per 5 s slot
    assert np.all(np.diff(starts) > 2.4 * s.rate_hz)
    assert np.all(a[~c.tap_true] < 1e-12) and np.all(g[~c.tap_true] < 1e-12)
    for i0 in starts:
        pulse = slice(i0, i0 + 11)
        assert c.tap_true[pulse].sum() in (10, 11)  # 10 ms
        assert 0.98 * 40.0 < a[pulse].max() <= 40.0 + 1e-9
        assert 0.98 * 0.05 < g[pulse].max() <= 0.05 + 1e-9
    np.testing.assert_array_equal(c.accel_m_s2, c.accel_true_m_s2)  # the specific force is real ...
    assert np.abs(c.gyro_true_rad_s).max() == 0.0  # ... the kick is the gyro's own transient


def test_fast_tumble_and_gyro_range_clip():
    s = SimSettings(scenario="fast_tumble", seed=1, rate_hz=200.0).without_noise()
    c = simulate(s, 300.0)
    rate = np.linalg.norm(c.gyro_true_rad_s, axis=1)
    assert 900.0 < math.degrees(rate.max()) < 1100.0 and math.degrees(np.median(rate)) > 300.0
    assert np.all(c.phase == 1)
    # the gyro readings still integrate to the truth at these rates
    q, dt, worst = c.quat_true[0], 1.0 / s.rate_hz, 0.0
    w = c.gyro_rad_s - c.gyro_bias_true
    for i in range(2000):
        q = quat_normalize(quat_mul(q, quat_from_rotvec(w[i + 1] * dt)))
        worst = max(worst, _angle(q, c.quat_true[i + 1]))
    assert worst < 1e-9
    lim = math.radians(500.0)
    clipped = simulate(replace_settings(s, gyro_range_rad_s=lim), 300.0)
    over = np.abs(c.gyro_rad_s) > lim
    assert 0.01 < over.mean() < 0.5
    np.testing.assert_array_equal(clipped.gyro_rad_s[over], np.sign(c.gyro_rad_s[over]) * lim)
    np.testing.assert_array_equal(clipped.gyro_rad_s[~over], c.gyro_rad_s[~over])


def test_clip_magnet_appears_and_goes():
    s = SimSettings(scenario="clip_magnet", seed=2, rate_hz=10.0).without_noise()
    c = simulate(s, 150.0)
    b0, extra = np.array(s.hard_iron_uT), np.array([25.0, -15.0, 10.0])
    np.testing.assert_allclose(c.hard_iron_true_uT[:600], np.tile(b0, (600, 1)))
    np.testing.assert_allclose(c.hard_iron_true_uT[600:1200], np.tile(b0 + extra, (600, 1)))
    np.testing.assert_allclose(c.hard_iron_true_uT[1200:], np.tile(b0, (300, 1)))
    # the readings carry it: with the true calibration of each sample the field is the Earth's
    np.testing.assert_allclose(_world_field(c), np.tile(c.field_world_uT, (len(c), 1)), atol=1e-8)
    with_b0 = np.stack([HardSoftIron(c.soft_iron_C_true, b0).apply(c.mag_uT[i]) for i in range(len(c))])
    err = np.abs(np.linalg.norm(with_b0, axis=1) - s.field_strength_uT)
    assert err[:600].max() < 1e-9 and err[1200:].max() < 1e-9 and np.median(err[600:1200]) > 5.0
    assert not c.mag_disturbed_true.any()


def test_carried_past_magnet_warps_the_field_along_the_path():
    s = SimSettings(scenario="carried_past_magnet", seed=3, rate_hz=10.0).without_noise()
    c = simulate(s, 400.0)
    d = np.linalg.norm(c.disturbance_world_uT, axis=1)
    peaks = np.array([d[np.abs(c.t_s - (20.0 + 40.0 * k)) < 10.0].max() for k in range(10)])
    assert 25.0 < peaks.max() <= 30.0 + 1e-6 and 1.5 < peaks.min() < 5.0  # a few to ~30 uT
    assert np.all(np.abs(c.position_m[np.round(c.t_s * 10) % 400 == 200, 0]) < 1e-9)  # x = 0 every 40 s
    starts = np.flatnonzero(np.diff(c.mag_disturbed_true.astype(int)) == 1)
    assert len(starts) == 10 and np.allclose(np.diff(starts) / s.rate_hz, 40.0, atol=6.0)
    np.testing.assert_array_equal(c.mag_disturbed_true, d > 2.0)
    np.testing.assert_array_equal(c.phase == 5, c.mag_disturbed_true)
    # a world-fixed point dipole at the origin: |B| |r|^3 stays within a factor of 2
    k = d * np.linalg.norm(c.position_m, axis=1) ** 3
    assert k.max() / k.min() < 2.0 + 1e-9
    # the readings show Earth + dipole; the calibration truth does not change
    np.testing.assert_allclose(_world_field(c), c.field_world_uT + c.disturbance_world_uT, atol=1e-8)
    np.testing.assert_array_equal(np.ptp(c.hard_iron_true_uT, axis=0), 0.0)


def test_with_realism_switches_everything_on_at_typical_values():
    base = SimSettings(scenario="tumble", seed=9)
    r = base.with_realism()
    assert (r.scenario, r.seed, r.rate_hz, r.hard_iron_uT) == (base.scenario, base.seed, base.rate_hz, base.hard_iron_uT)
    assert r.mag_rate_hz == 100.0 and r.mag_delay_s == 0.01
    assert 0.003 < max(abs(e) for e in r.gyro_scale_error) <= 0.006
    assert 0.1 < math.degrees(max(abs(a) for a in r.gyro_misalignment_rad)) <= 0.25
    assert r.gyro_bias_instability_rad_s > 0 and r.gyro_lsb_rad_s > 0 and r.accel_lsb_m_s2 > 0 and r.mag_lsb_uT > 0
    assert (r.room_field_variation, r.room_field_direction_deg) == (0.1, 5.0)
    assert r.vibration_m_s2 > 0 and r.tap_interval_s is None and r.gyro_range_rad_s == pytest.approx(math.radians(2000))
    assert base.with_realism(taps=True).tap_interval_s is not None
    assert SimSettings(mag_rate_hz=25.0).with_realism().mag_rate_hz == 25.0  # a set magnetometer rate is kept
    assert SimSettings() == SimSettings(scenario="mixed")  # the defaults themselves are untouched
    c = simulate(base.with_realism(taps=True), 60.0)
    assert np.isfinite(c.gyro_rad_s).all() and np.isnan(c.mag_uT[1::2]).all() and np.isfinite(c.mag_uT[::2]).all()
    assert c.tap_true.any()


@pytest.mark.parametrize("scenario", ["mixed", "carried_past_magnet", "clip_magnet"])
def test_realism_is_chunking_independent_and_deterministic(scenario):
    s = SimSettings(scenario=scenario, rate_hz=50.0, seed=3).with_realism(taps=True)
    n = int(140 * s.rate_hz)
    one = Simulator(s).generate(n)
    sim = Simulator(s)
    rng = np.random.default_rng(1)
    parts = []
    while sim.n_generated < n:
        parts.append(sim.generate(int(min(rng.integers(0, 700), n - sim.n_generated))))
    many = SimChunk.concatenate(parts)
    for f in ("mag_disturbed_true", "phase", "tap_true"):
        np.testing.assert_array_equal(getattr(many, f), getattr(one, f), err_msg=f)
    for f in ("gyro_rad_s", "accel_m_s2", "mag_uT", "quat_true", "gyro_bias_true", "hard_iron_true_uT", "position_m",
              "ambient_field_world_uT", "disturbance_world_uT", "accel_true_m_s2"):
        np.testing.assert_allclose(getattr(many, f), getattr(one, f), rtol=0, atol=1e-9, err_msg=f)
    again = Simulator(s).generate(n)
    np.testing.assert_array_equal(again.mag_uT, one.mag_uT)
    np.testing.assert_array_equal(again.gyro_rad_s, one.gyro_rad_s)


@pytest.mark.parametrize("scenario", ["mixed", "carried_past_magnet"])
def test_sensor_errors_and_disturbances_leave_the_motion_and_the_first_noise_draws_alone(scenario):
    # the parts of drivers/sim draw from separate generators: switching every realism option
    # on changes the readings but not the true motion, nor (at the same magnetometer rate)
    # the first generator's draws
    base = SimSettings(scenario=scenario, rate_hz=50.0, seed=6, mag_rate_hz=25.0)
    plain, real = simulate(base, 140.0), simulate(base.with_realism(taps=True), 140.0)
    for f in ("quat_true", "gyro_true_rad_s", "temp_C", "hard_iron_true_uT", "phase", "t_s"):
        np.testing.assert_array_equal(getattr(real, f), getattr(plain, f), err_msg=f)
    assert not np.array_equal(real.gyro_rad_s, plain.gyro_rad_s) and real.tap_true.any()
    # without the realism terms that draw random numbers, the walk part of the bias is the same
    quiet = dataclasses.replace(base.with_realism(taps=False), gyro_bias_instability_rad_s=0.0, vibration_m_s2=0.0,
                                room_field_variation=0.0, room_field_direction_deg=0.0)
    q = simulate(quiet, 140.0)
    np.testing.assert_array_equal(q.gyro_bias_true, plain.gyro_bias_true)
    np.testing.assert_array_equal(q.accel_true_m_s2, plain.accel_true_m_s2)
    assert not np.array_equal(q.gyro_rad_s, plain.gyro_rad_s)  # scale, misalignment, quantisation


@pytest.mark.parametrize(
    "kwargs",
    [
        {"gyro_scale_error": (0.01, 0.0)},
        {"gyro_scale_error": (0.6, 0.0, 0.0)},
        {"gyro_misalignment_rad": (0.0, 0.0, 0.0)},
        {"accel_misalignment_rad": (0.2, 0, 0, 0, 0, 0)},
        {"gyro_bias_instability_rad_s": -1e-5},
        {"gyro_bias_corr_time_s": 0.0},
        {"mag_delay_s": -0.001},
        {"mag_delay_s": 2.0},
        {"gyro_lsb_rad_s": float("nan")},
        {"mag_lsb_uT": -0.1},
        {"gyro_range_rad_s": 0.0},
        {"room_field_variation": 0.6},
        {"room_field_direction_deg": -1.0},
        {"vibration_m_s2": -0.1},
        {"vibration_hz": 0.0},
        {"tap_interval_s": 0.01},
        {"tap_peak_m_s2": float("inf")},
    ],
)
def test_bad_realism_settings_raise(kwargs):
    with pytest.raises(ValueError):
        SimSettings(**kwargs)

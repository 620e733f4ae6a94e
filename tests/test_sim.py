"""Tests of the IMU simulator (ahrs/sim.py) against its own ground truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ahrs.quat import quat_conj, quat_from_rotvec, quat_mul, quat_normalize, quat_to_euler_deg, quat_to_rotmat, quat_to_rotvec
from ahrs.sim import PHASES, SCENARIOS, SimChunk, SimSettings, Simulator, simulate
from calib.model import HardSoftIron

G = 9.80665


def _rotmats(q: np.ndarray) -> np.ndarray:
    return np.stack([quat_to_rotmat(x) for x in q])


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
    R = _rotmats(c.quat_true)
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
    R = _rotmats(c.quat_true)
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
    R = _rotmats(c.quat_true)
    a_world = np.einsum("nij,nj->ni", R, c.accel_true_m_s2) + [0.0, 0.0, G]
    horiz = np.linalg.norm(a_world[:, :2], axis=1)
    assert 0.5 < np.median(horiz) and horiz.max() < 6.0


def test_tumble_covers_the_sphere():
    c = simulate(SimSettings(scenario="tumble", seed=1, rate_hz=20.0).without_noise(), 60.0)
    R = _rotmats(c.quat_true)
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
    assert set(SCENARIOS) == {"tumble", "drive", "yaw_only", "rest", "magnet", "attached_magnet", "strong_iron", "temp_ramp", "mixed"}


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

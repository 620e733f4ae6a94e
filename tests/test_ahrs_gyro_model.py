"""The filter's gyro-bias prior when a sensor model removes the gyro's bias before it.

A calibration file's gyro model takes the bias off every reading (service.edge); what the
filter is left to learn is the bias's run-to-run change, so it starts from
``gyro_bias_init_sigma_modelled_rad_s`` instead of the raw sensor's prior. A model loaded or
removed while running changes the readings by its bias: the estimate restarts.
"""

from __future__ import annotations

import math

import numpy as np

from ahrs.filter import AhrsFilter
from ahrs.index import IDX
from ahrs.quat import quat_conj_array, quat_mul_array
from ahrs.types import FilterSettings
from calib.model import HardSoftIron
from drivers.sim import SimSettings, simulate


def _bias_block(f: AhrsFilter) -> np.ndarray:
    return f._ekf.P[IDX.gyro_bias, IDX.gyro_bias]


def test_the_prior_follows_whether_a_model_removes_the_bias():
    s = FilterSettings()
    np.testing.assert_allclose(_bias_block(AhrsFilter(s)), np.eye(3) * s.gyro_bias_init_sigma_rad_s**2)
    np.testing.assert_allclose(_bias_block(AhrsFilter(s, gyro_modelled=True)),
                               np.eye(3) * s.gyro_bias_init_sigma_modelled_rad_s**2)
    assert s.gyro_bias_init_sigma_modelled_rad_s < s.gyro_bias_init_sigma_rad_s


def test_a_model_loaded_while_running_restarts_the_bias_estimate():
    ch = simulate(SimSettings(scenario="rest", seed=2, rate_hz=100.0), 30.0)
    f = AhrsFilter(FilterSettings())
    for i in range(len(ch.t_s)):
        m = ch.mag_uT[i]
        f.step(float(ch.t_s[i]), ch.gyro_rad_s[i], ch.accel_m_s2[i], None if math.isnan(m[0]) else m)
    np.testing.assert_allclose(f._bg, SimSettings().gyro_bias_rad_s, atol=5e-4)  # the raw bias, learned at rest
    g = IDX.gyro_bias
    assert np.abs(f._ekf.P[g, IDX.attitude]).max() > 0.0
    f.set_gyro_modelled(True)
    assert f.gyro_modelled
    np.testing.assert_array_equal(f._bg, np.zeros(3))
    np.testing.assert_allclose(_bias_block(f), np.eye(3) * f.settings.gyro_bias_init_sigma_modelled_rad_s**2)
    P = f._ekf.P
    others = np.ones(IDX.dim, bool)
    others[g] = False
    assert np.abs(P[g][:, others]).max() == 0.0 and np.abs(P[others][:, g]).max() == 0.0
    np.testing.assert_allclose(P, P.T)
    f.set_gyro_modelled(False)
    np.testing.assert_allclose(_bias_block(f), np.eye(3) * f.settings.gyro_bias_init_sigma_rad_s**2)


def _heading_rmse_deg(modelled: bool, ch, gyro: np.ndarray, t_from_s: float) -> float:
    f = AhrsFilter(FilterSettings(), gyro_modelled=modelled)
    f.load_calibration(HardSoftIron(np.eye(3), np.zeros(3)), field_uT=float(np.linalg.norm(ch.field_world_uT)))
    f.set_learning(False)
    q = np.full((len(ch.t_s), 4), np.nan)
    for i in range(len(ch.t_s)):
        m = ch.mag_uT[i]
        m = None if math.isnan(m[0]) else ch.true_calibration(i).apply(m)
        out = f.step(float(ch.t_s[i]), gyro[i], ch.accel_m_s2[i], m)
        if out is not None:
            q[i] = out.quat
    ok = ~np.isnan(q[:, 0]) & (ch.t_s >= t_from_s)
    e = quat_mul_array(q[ok], quat_conj_array(ch.quat_true[ok]))
    heading = 2.0 * np.degrees(np.arctan2(np.abs(e[:, 3]), np.abs(e[:, 0])))
    return float(np.sqrt(np.mean(heading**2)))


def test_a_bias_free_gyro_with_the_modelled_prior_keeps_the_heading_closer_while_tumbling():
    # the gyro's bias removed (as a model would), the rest of the sensors ideal but for
    # noise: with the raw prior the bias estimate wanders off zero as the tumble begins
    # (0.1 deg/s here), and the heading pays for it for a minute and more
    ch = simulate(SimSettings(scenario="tumble_then_drive", seed=103, rate_hz=100.0), 120.0)
    gyro = ch.gyro_rad_s - np.asarray(SimSettings().gyro_bias_rad_s)
    raw_prior = _heading_rmse_deg(False, ch, gyro, 10.0)
    modelled = _heading_rmse_deg(True, ch, gyro, 10.0)
    assert modelled < 0.8 * raw_prior, (modelled, raw_prior)

"""The aiding sources' records (ahrs.aiding): one per source per output, and why not fused."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from ahrs.aiding import AID_SOURCES, AidSourceRecord, RejectReason
from ahrs.filter import AhrsFilter
from ahrs.quat import quat_mul
from drivers.sim import SimSettings, simulate
from ahrs.types import FilterSettings

G = 9.80665
_FIELD = np.array([20.0, 0.0, 45.0])  # level, facing magnetic north (dip ~66 deg)


def _run(ch, f: AhrsFilter) -> list:
    outs = []
    for i in range(len(ch.t_s)):
        m = ch.mag_uT[i]
        outs.append(f.step(float(ch.t_s[i]), ch.gyro_rad_s[i], ch.accel_m_s2[i], None if math.isnan(m[0]) else m))
    return outs


def _level_still(f: AhrsFilter, t0: float, n: int, rate_hz: float = 100.0, seed: int = 0, accel=None) -> list:
    """Feed ``n`` samples of a level, still body (small noise; the magnetometer is never
    repeated bit for bit)."""
    rng = np.random.default_rng(seed)
    outs = []
    for i in range(n):
        a = np.array([0.0, 0.0, -G]) if accel is None else accel(i)
        outs.append(f.step(t0 + i / rate_hz, rng.normal(0.0, 2e-4, 3), a + rng.normal(0.0, 0.01, 3),
                           _FIELD + rng.normal(0.0, 0.05, 3)))
    return outs


def _check_consistent(out, settings: FilterSettings) -> None:
    assert tuple(r.name for r in out.aiding) == AID_SOURCES
    acc, mag, rest = out.aiding
    assert out.aid("accel") is acc and out.aid("mag") is mag and out.aid("rest") is rest
    # the flat fields repeat the records
    assert out.accel_used == acc.fused and out.mag_used == mag.fused
    assert out.accel_nis == acc.nis and out.mag_nis == mag.nis
    assert out.accel_innovation_m_s2 is acc.innovation and out.mag_innovation_uT is mag.innovation
    for rec, gate in ((acc, settings.accel_gate_nis), (mag, settings.mag_gate_nis), (rest, None)):
        assert isinstance(rec, AidSourceRecord)
        assert rec.fused == (rec.rejected_reason is None)
        if rec.innovation is None:
            assert rec.innovation_variance is None and rec.nis is None and rec.test_ratio is None
            assert not rec.fused
        else:
            assert rec.innovation.shape == rec.innovation_variance.shape == (3,)
            assert np.all(rec.innovation_variance > 0.0) and rec.nis >= 0.0
            if gate is None:
                assert rec.test_ratio is None
            else:
                assert rec.test_ratio == pytest.approx(rec.nis / gate)


def test_every_output_has_one_record_per_source_in_a_fixed_order():
    # 200 Hz samples, 100 Hz updates, a 50 Hz magnetometer (NaN rows between its samples)
    ch = simulate(SimSettings(scenario="tumble", seed=4, rate_hz=200.0, mag_rate_hz=50.0), 10.0)
    settings = FilterSettings()
    f = AhrsFilter(settings, calibration=ch.true_calibration(0))
    outs = _run(ch, f)
    assert all(r.rejected_reason is RejectReason.NOT_INITIALISED for r in outs[0].aiding)
    for out in outs[1:]:
        _check_consistent(out, settings)
    reasons = {(r.name, r.rejected_reason) for o in outs[1:] for r in o.aiding}
    assert ("accel", RejectReason.NOT_DUE) in reasons  # every other sample has no update
    assert ("mag", RejectReason.NOT_SAMPLED) in reasons  # the magnetometer's NaN rows
    assert ("accel", None) in reasons and ("mag", None) in reasons  # fused
    assert ("rest", RejectReason.MOVING) in reasons
    assert sum(o.mag_used for o in outs) == sum(o.aid("mag").fused for o in outs) > 0


def test_a_passing_magnet_gives_mag_records_rejected_by_strength_or_gate():
    ch = simulate(SimSettings(scenario="magnet", seed=6, rate_hz=100.0), 30.0)
    f = AhrsFilter(calibration=ch.true_calibration(0))
    outs = _run(ch, f)
    strong = ch.mag_disturbed_true
    assert strong.sum() > 100
    mags = [o.aid("mag") for o in outs]
    during = [r for r, d in zip(mags, strong) if d]
    rejected = [r for r in during if r.rejected_reason in (RejectReason.STRENGTH, RejectReason.DIP, RejectReason.GATE)]
    assert len(rejected) > 0.5 * len(during)
    assert all(not r.fused and r.innovation is not None and r.nis is not None for r in rejected)
    # the gate's rejections show as test ratios above one
    assert all(r.test_ratio > 1.0 for r in rejected if r.rejected_reason is RejectReason.GATE)
    # every rejection is counted in the stats, and the clean field is fused
    n_rejected = sum(r.rejected_reason in (RejectReason.STRENGTH, RejectReason.DIP, RejectReason.GATE) for r in mags)
    assert n_rejected == f.stats["mag_rejected"]
    clean = [r for r, d in zip(mags, strong) if not d]
    assert np.mean([r.fused for r in clean]) > 0.9


def test_a_level_rest_gives_fused_rest_records():
    settings = FilterSettings()
    f = AhrsFilter(settings)
    outs = _level_still(f, 0.0, 500)  # 5 s at 100 Hz
    rest = [o.aid("rest") for o in outs[1:]]
    t = np.array([o.t_s for o in outs[1:]])
    settling = [r.rejected_reason for r, ti in zip(rest, t) if ti < settings.rest_min_s - 0.05]
    assert set(settling) <= {RejectReason.SETTLING, RejectReason.MOVING}
    late = [r for r, ti in zip(rest, t) if ti > settings.rest_min_s + 0.1]
    fused = [r for r in late if r.fused]
    # one zero-rate update per 0.2 s window, the samples between are collected
    assert len(fused) >= 15
    assert {r.rejected_reason for r in late if not r.fused} == {RejectReason.COLLECTING}
    for r in fused:
        assert r.innovation.shape == (3,) and np.all(r.innovation_variance > 0.0) and math.isfinite(r.nis)
        assert r.test_ratio is None and r.rejected_reason is None
    assert outs[-1].at_rest
    for out in outs[1:]:
        _check_consistent(out, settings)


def test_a_held_magnetometer_reading_is_reported_repeated():
    f = AhrsFilter(FilterSettings(update_rate_hz=1000.0))
    acc = np.array([0.0, 0.0, -G])
    f.step(0.0, np.zeros(3), acc, _FIELD)
    out = f.step(0.01, np.zeros(3), acc, _FIELD.copy())  # bit for bit the same: a held value
    assert out.aid("mag").rejected_reason is RejectReason.REPEATED and not out.mag_used
    assert f.stats["mag_repeats"] == 1
    out = f.step(0.02, np.zeros(3), acc, _FIELD + 1e-6)
    assert out.aid("mag").fused


def test_no_plausible_reference_field_reports_no_reference():
    # a field of 300 uT (e.g. an uncalibrated hard iron of hundreds of uT): no reference
    # can be learned from it, the readings only feed the batch fit
    f = AhrsFilter()
    rng = np.random.default_rng(1)
    acc = np.array([0.0, 0.0, -G])
    outs = [f.step(i * 0.01, np.zeros(3), acc, np.array([300.0, 0.0, 0.0]) + rng.normal(0.0, 0.1, 3))
            for i in range(20)]
    assert f.field_reference is None
    assert all(o.aid("mag").rejected_reason is RejectReason.NO_REFERENCE for o in outs[1:])
    assert all(o.aid("accel").fused for o in outs[1:])


def test_a_heading_rejected_by_the_gate_alone_times_out_and_is_reacquired():
    settings = FilterSettings(mag_noise_uT=1.0)  # a clean field: 30 deg of heading is far outside the gate
    f = AhrsFilter(settings)
    _level_still(f, 0.0, 1000)  # 10 s uncalibrated (no innovation gate), then a given calibration
    f.load_calibration(f.calibration, field_uT=float(np.linalg.norm(_FIELD)))
    _level_still(f, 10.0, 300, seed=1)
    half = math.radians(30.0) / 2.0  # turn the estimate 30 deg about the vertical
    f._q = quat_mul(np.array([math.cos(half), 0.0, 0.0, math.sin(half)]), f._q)
    outs = _level_still(f, 13.0, 400, seed=2)
    reasons = [o.aid("mag").rejected_reason for o in outs]
    assert reasons[0] is RejectReason.GATE
    first_timeout = reasons.index(RejectReason.TIMEOUT)
    assert set(reasons[:first_timeout]) == {RejectReason.GATE}
    assert first_timeout == pytest.approx(settings.mag_gate_timeout_s * 100, abs=2)
    assert f.stats["mag_reacquired"] >= 1
    assert outs[-1].aid("mag").fused and abs(outs[-1].yaw_deg) < 2.0


def test_an_accelerometer_off_gravity_is_rejected_by_its_gate():
    settings = FilterSettings(accel_lp_tau_s=0.0)  # the raw specific force
    f = AhrsFilter(settings)
    _level_still(f, 0.0, 300)
    c, s = math.cos(math.radians(30.0)), math.sin(math.radians(30.0))
    outs = _level_still(f, 3.0, 20, seed=1, accel=lambda i: np.array([0.0, s * G, -c * G]))
    acc = [o.aid("accel") for o in outs]
    assert acc[0].rejected_reason is RejectReason.GATE and not acc[0].fused and acc[0].test_ratio > 1.0
    assert outs[0].accel_disturbed and f.stats["accel_rejected"] >= 1


def test_records_are_frozen_and_outputs_without_records_give_none():
    f = AhrsFilter()
    out = _level_still(f, 0.0, 3)[-1]
    with pytest.raises(dataclasses.FrozenInstanceError):
        out.aiding[0].fused = True
    assert dataclasses.replace(out, aiding=()).aid("mag") is None
    with pytest.raises(ValueError, match="unknown aiding source"):
        out.aid("gps")


@pytest.mark.parametrize("reading_hz", [100.0, 25.0, 10.0])
def test_the_disturbance_and_gate_timers_run_on_time_not_on_readings(reading_hz):
    """A magnetometer slower than the IMU (or updates at update_rate_hz) must not stretch
    mag_disturbance_timeout_s or mag_gate_timeout_s: the timers step by the time between
    readings, whatever the rate."""
    from ahrs.aiding.mag_control import MagControl

    s = FilterSettings()
    down = np.array([0.0, 0.0, 1.0])
    strength, dip = float(np.linalg.norm(_FIELD)), math.atan2(_FIELD[2], _FIELD[0])
    far = _FIELD * 1.5  # 50 % too strong: disturbed
    ctl = MagControl(s)
    t, timed_out_at = 0.0, None
    while t < s.mag_disturbance_timeout_s + 5.0:
        ctl.begin(t)
        scale = ctl.field_test(far, float(np.linalg.norm(far)), down, strength, dip, True)
        if scale > 1.0 and timed_out_at is None:
            timed_out_at = t
        t += 1.0 / reading_hz
    assert timed_out_at is not None
    assert abs(timed_out_at - s.mag_disturbance_timeout_s) <= 2.0 / reading_hz

    ctl = MagControl(s)
    t, reacquired_at = 100.0, None
    while t < 100.0 + s.mag_gate_timeout_s + 2.0 and reacquired_at is None:
        ctl.begin(t)
        ctl.field_test(_FIELD, strength, down, strength, dip, True)
        rec = ctl.gate(np.ones(3), np.ones(3), s.mag_gate_nis * 4.0, True)
        if rec.rejected_reason is RejectReason.TIMEOUT:
            reacquired_at = t - 100.0
        t += 1.0 / reading_hz
    assert reacquired_at is not None
    assert abs(reacquired_at - s.mag_gate_timeout_s) <= 2.0 / reading_hz


def test_a_gap_in_the_readings_counts_at_most_half_a_second_towards_a_timeout():
    from ahrs.aiding.mag_control import MagControl

    s = FilterSettings()
    down = np.array([0.0, 0.0, 1.0])
    strength, dip = float(np.linalg.norm(_FIELD)), math.atan2(_FIELD[2], _FIELD[0])
    far = _FIELD * 1.5
    ctl = MagControl(s)
    for t in (0.0, 0.01, 60.0):  # a minute of silence between the second and third reading
        ctl.begin(t)
        ctl.field_test(far, float(np.linalg.norm(far)), down, strength, dip, True)
    assert ctl.bad_s == pytest.approx(0.51)


def test_an_accelerometer_reading_off_gravity_but_inside_the_gate_corrects_the_tilt_but_not_the_gyro_bias():
    from ahrs.aiding.accel_control import BIAS_NIS, AccelControl
    from ahrs.aiding.mag_control import ALL_BUT_GYRO_BIAS_MASK, ATTITUDE_BIAS_MASK, ATTITUDE_MASK, MagControl
    from ahrs.index import IDX
    from ahrs.quat import quat_to_euler_deg

    ctl = AccelControl(FilterSettings())
    z = np.zeros(3)
    assert ctl.teaches_bias(ctl.gate(z, np.ones(3), BIAS_NIS))
    rec = ctl.gate(z, np.ones(3), BIAS_NIS + 0.1)
    assert rec.fused and not ctl.teaches_bias(rec)
    gain_mask = MagControl.gain_mask
    assert gain_mask(True, False, False) is ALL_BUT_GYRO_BIAS_MASK and not ALL_BUT_GYRO_BIAS_MASK[IDX.gyro_bias].any()
    assert gain_mask(True, False) is None and gain_mask(False, False) is ATTITUDE_BIAS_MASK
    assert gain_mask(False, False, False) is ATTITUDE_MASK and gain_mask(False, True, False) is ATTITUDE_MASK
    # the simulator's mixed drive (sustained accelerations from 60 s to 90 s): before, the
    # tilt error they bring was learned as a gyro bias 0.98 deg/s off, and the heading was
    # 10.4 deg RMS over the 20 s after the drive; now 0.43 deg/s and 4.1 deg
    ch = simulate(SimSettings(scenario="mixed", seed=1, rate_hz=100.0), 110.0)
    f = AhrsFilter()
    worst, head = 0.0, []
    for i in range(len(ch)):
        o = f.step(float(ch.t_s[i]), ch.gyro_rad_s[i], ch.accel_m_s2[i], ch.mag_uT[i])
        if o is not None and 60.0 < ch.t_s[i] < 90.0:
            worst = max(worst, math.degrees(float(np.max(np.abs(o.gyro_bias_rad_s - ch.gyro_bias_true[i])))))
        if o is not None and ch.t_s[i] >= 90.0:
            head.append((o.yaw_deg - quat_to_euler_deg(ch.quat_true[i])[0] + 180.0) % 360.0 - 180.0)
    assert worst < 0.6
    assert math.sqrt(float(np.mean(np.square(head)))) < 6.0

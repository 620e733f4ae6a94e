"""The filter's per-sample fast path: advance() and output() against step(), bit for bit,
and the float kernels it runs on against the array functions they replace there."""

from __future__ import annotations

import dataclasses
import datetime
import gzip
import inspect
import json
import math
import pathlib

import numpy as np
import pytest

from ahrs.aiding.accel_fuse import AccelLowPass, rotate_back, rotate_back_floats
from ahrs.aiding.rest import RestControl
from ahrs.filter import AhrsFilter
from ahrs.quat import (
    quat_from_rotvec,
    quat_mul,
    quat_mul_exp,
    quat_mul_exp_floats,
    quat_mul_floats,
    quat_normalize,
    quat_normalize_floats,
    quat_to_euler_deg,
    quat_to_euler_deg_floats,
    quat_to_rotmat,
    quat_to_rotmat_floats,
    rotmat_floats_to_euler_deg,
)
from ahrs.types import AhrsOutput, FilterSettings, Location
from calib.model import HardSoftIron
from drivers.recording import RecordingReader
from drivers.sim import SimSettings, simulate

GOLDEN = pathlib.Path(__file__).resolve().parent / "data" / "golden"
CASES = json.loads((GOLDEN / "cases.json").read_text())


def _bits(x: float) -> bytes:
    return np.float64(x).tobytes()


def _assert_identical(a, b, path: str = "output") -> None:
    """``a`` and ``b`` hold the same values to the last bit (arrays: dtype, shape, bytes;
    floats: the bit pattern, so -0.0 differs from 0.0 and NaN equals NaN)."""
    assert type(a) is type(b), f"{path}: {type(a).__name__} against {type(b).__name__}"
    if dataclasses.is_dataclass(a):
        for f in dataclasses.fields(a):
            _assert_identical(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}")
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape, f"{path}: {a.dtype}{a.shape} against {b.dtype}{b.shape}"
        assert a.tobytes() == b.tobytes(), f"{path}: {a!r} against {b!r}"
    elif isinstance(a, tuple):
        assert len(a) == len(b), f"{path}: {len(a)} items against {len(b)}"
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_identical(x, y, f"{path}[{i}]")
    elif isinstance(a, float):
        assert _bits(a) == _bits(b), f"{path}: {a!r} against {b!r}"
    else:
        assert a == b, f"{path}: {a!r} against {b!r}"


def _case_filter(case: dict) -> AhrsFilter:
    cal = case["calibration"]
    calibration = None if cal is None else HardSoftIron(np.array(cal["C"]), np.array(cal["b_uT"]))
    return AhrsFilter(FilterSettings(**case["settings"]), calibration=calibration)


_SAMPLES: dict[str, list] = {}
_STEPPED: dict[str, list] = {}


def _samples(name: str) -> list:
    if name not in _SAMPLES:
        case = CASES[name]
        with gzip.open(GOLDEN / case["recording"], "rt", encoding="utf-8", newline="") as f:
            _SAMPLES[name] = [(s.t_s, s.gyro_rad_s, s.accel_m_s2, s.mag_uT) for s in RecordingReader(f)]
    return _SAMPLES[name]


def _stepped(name: str) -> list:
    """step()'s outputs on a golden recording (None before initialisation)."""
    if name not in _STEPPED:
        f = _case_filter(CASES[name])
        _STEPPED[name] = [f.step(*s) for s in _samples(name)]
    return _STEPPED[name]


@pytest.mark.parametrize("name", sorted(CASES))
def test_advance_then_output_is_step_to_the_last_bit(name):
    """On the golden recordings (a gap, time going backwards, a held magnetometer, seeds,
    a loaded calibration, frozen learning): advance() is True exactly where step() gives
    an output, and output() then is that output, field by field, bit for bit; a second
    call gives the same object."""
    want = _stepped(name)
    f = _case_filter(CASES[name])
    initialised = 0
    for i, s in enumerate(_samples(name)):
        ok = f.advance(*s)
        assert ok is (want[i] is not None), f"sample {i}"
        out = f.output()
        if want[i] is None:
            assert out is None
            continue
        initialised += 1
        _assert_identical(out, want[i], f"sample {i}")
        assert f.output() is out
    assert initialised > 1000


@pytest.mark.parametrize("name", sorted(CASES))
def test_output_of_every_8th_sample_is_steps(name):
    """Outputs built only for some samples (a sink publishing at an eighth of the IMU
    rate) are step()'s for those samples: nothing an output refreshes (the calibration
    estimate's cache) depends on which samples are output."""
    want = _stepped(name)
    f = _case_filter(CASES[name])
    compared = 0
    for i, s in enumerate(_samples(name)):
        f.advance(*s)
        if i % 8 == 3 and want[i] is not None:
            _assert_identical(f.output(), want[i], f"sample {i}")
            compared += 1
    assert compared > len(want) // 10
    # and the filters agree at the end, whatever was output on the way
    g = _case_filter(CASES[name])
    for s in _samples(name):
        g.advance(*s)
    _assert_identical(g.output(), want[-1], "last sample")


def test_advance_then_output_is_step_with_a_declination_and_point_sampled_rates():
    """The other branches of the fast path: a known location (true north, the declination
    applied to the output quaternion), trapezoid integration of point-sampled rates, a
    first-order accel low-pass; the Euler angles are those of the output quaternion."""
    loc = Location(lat_deg=52.52, lon_deg=13.40, alt_m=40.0, date=datetime.date(2026, 6, 1))
    settings = FilterSettings(location=loc, gyro_point_sampled=True, accel_lp_order=1)
    ch = simulate(SimSettings(scenario="mixed", seed=3, rate_hz=400.0), 30.0)
    a, b = AhrsFilter(settings), AhrsFilter(settings)
    for i in range(len(ch.t_s)):
        r = (float(ch.t_s[i]), ch.gyro_rad_s[i], ch.accel_m_s2[i],
             None if math.isnan(ch.mag_uT[i][0]) else ch.mag_uT[i])
        want = a.step(*r)
        assert b.advance(*r) is (want is not None)
        if want is not None and i % 3 == 0:
            out = b.output()
            _assert_identical(out, want, f"sample {i}")
            assert (out.yaw_deg, out.pitch_deg, out.roll_deg) == quat_to_euler_deg(out.quat)
            assert out.declination_deg is not None and out.heading_true_deg is not None
    assert out.calibration.status > 0


def test_output_is_none_before_initialisation_and_after_a_sample_that_does_not_initialise():
    f = AhrsFilter()
    assert f.output() is None
    assert f.advance(0.0, np.zeros(3), None, None) is False  # no accelerometer: no attitude yet
    assert f.output() is None
    assert f.advance(0.01, np.zeros(3), np.array([0.0, 0.0, -9.8]), np.array([20.0, 0.0, 45.0])) is True
    out = f.output()
    assert out is not None and out.t_s == 0.01
    assert out.aid("accel").rejected_reason.value == "not_initialised"


@pytest.mark.parametrize("change", ["set_learning", "reset_calibration", "load_calibration"])
def test_a_state_change_between_advance_and_output_leaves_the_advanced_samples_output(change):
    """set_learning, reset_calibration and load_calibration change what an output is built
    from: called between advance() and output(), output() is still the sample's as
    step() gave it before the change; and the runs go on equal after it."""
    ch = simulate(SimSettings(scenario="tumble", seed=2, rate_hz=100.0), 40.0)
    rows = [(float(ch.t_s[i]), ch.gyro_rad_s[i], ch.accel_m_s2[i],
             None if math.isnan(ch.mag_uT[i][0]) else ch.mag_uT[i]) for i in range(len(ch.t_s))]
    cal = HardSoftIron(np.diag([1.02, 0.98, 1.0]), np.array([5.0, -3.0, 2.0]))

    def apply(f: AhrsFilter) -> None:
        if change == "set_learning":
            f.set_learning(False)
        elif change == "reset_calibration":
            f.reset_calibration()
        else:
            f.load_calibration(cal, field_uT=50.0)

    a, b = AhrsFilter(), AhrsFilter()
    k = 3000  # after the first seed (the calibration estimate's cache is set)
    for i, r in enumerate(rows):
        want = a.step(*r)
        b.advance(*r)
        if i == k:
            apply(a)
            apply(b)
            assert want.calibration.learning == "learning" and want.calibration.status > 0
        if i == k or i % 50 == 0:
            _assert_identical(b.output(), want, f"sample {i}")


def test_ahrs_output_init_takes_the_fields_in_order_with_their_defaults():
    """AhrsOutput writes its __init__ out (faster than the frozen dataclass's generated
    one): its parameters are the fields, in order, with the same defaults; it fills
    exactly the fields and stays frozen."""
    fields = dataclasses.fields(AhrsOutput)
    params = list(inspect.signature(AhrsOutput.__init__).parameters.values())[1:]
    assert [p.name for p in params] == [f.name for f in fields]
    for p, f in zip(params, fields):
        want = inspect.Parameter.empty if f.default is dataclasses.MISSING else f.default
        assert p.default == want, p.name
        assert p.kind is inspect.Parameter.POSITIONAL_OR_KEYWORD
    out = _stepped("mixed_s2")[-1]
    assert list(vars(out)) == [f.name for f in fields]
    with pytest.raises(dataclasses.FrozenInstanceError):
        out.t_s = 0.0
    _assert_identical(dataclasses.replace(out), out)


# ---------------------------------------------------------------------- the float kernels
def _unit_quats(rng, n: int) -> np.ndarray:
    q = rng.standard_normal((n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_float_quaternion_kernels_are_the_array_ones_to_the_last_bit():
    rng = np.random.default_rng(5)
    for p, q in zip(_unit_quats(rng, 200), _unit_quats(rng, 200)):
        pt, qt = tuple(p.tolist()), tuple(q.tolist())
        assert quat_mul_floats(pt, qt) == tuple(quat_mul(p, q).tolist())
        assert quat_normalize_floats(tuple((3.0 * p).tolist())) == tuple(quat_normalize(3.0 * p).tolist())
        assert quat_to_rotmat_floats(qt) == tuple(quat_to_rotmat(q).reshape(-1).tolist())
        assert quat_to_euler_deg_floats(qt) == quat_to_euler_deg(q) == rotmat_floats_to_euler_deg(quat_to_rotmat_floats(qt))
        for scale in (0.0, 1e-12, 1e-4, 0.05, 2.0):
            th = rng.standard_normal(3) * scale
            got = quat_mul_exp_floats(qt, *th.tolist())
            assert got == tuple(quat_mul_exp(q, th).tolist())
            np.testing.assert_allclose(got, quat_normalize(quat_mul(q, quat_from_rotvec(th))), atol=1e-15)


def test_rotate_back_floats_is_rotate_back():
    rng = np.random.default_rng(6)
    for scale in (0.0, 1e-9, 1e-3, 0.3):
        w, v = rng.standard_normal(3) * scale, rng.standard_normal(3)
        assert rotate_back_floats(tuple(v.tolist()), *w.tolist()) == tuple(np.asarray(rotate_back(v, w)).tolist())


@pytest.mark.parametrize("order", [1, 2])
def test_accel_low_pass_feed_and_value_are_update(order):
    settings = FilterSettings(accel_lp_tau_s=0.3, accel_lp_order=order)
    a, b = AccelLowPass(settings), AccelLowPass(settings)
    rng = np.random.default_rng(7)
    for i in range(300):
        x = np.array([0.0, 0.0, -9.8]) + rng.standard_normal(3)
        w = rng.standard_normal(3) * 0.01
        a.rotate(*w.tolist())
        b.rotate(*w.tolist())
        want = a.update(x, i * 0.005)
        b.feed(x.tolist(), i * 0.005)
        got = b.value()
        assert got.tobytes() == want.tobytes()
    assert abs(float(np.linalg.norm(got)) - 9.8) < 0.5  # the rotations keep the strength; the noise averages out


def test_rest_control_detects_rest_and_averages_the_rate_in_floats():
    """RestControl on floats: moving, settling, collecting, then a zero-rate update whose
    mean is the mean of the window's readings."""
    s = FilterSettings()
    rc = RestControl(s)
    bias = (0.001, -0.002, 0.0005)
    g = [0.001, -0.002, 0.0005]
    a = [0.0, 0.0, -9.80665]
    assert rc.control([0.5, 0.0, 0.0], a, 0.01, 0.0, bias) is None and rc.record.rejected_reason.value == "moving"
    rc = RestControl(s)
    reasons, got, window = [], None, []
    for i in range(200):
        gi = [g[0] + 1e-5 * (i % 3), g[1], g[2]]
        zaru = rc.control(gi, a, 0.01, i * 0.01, bias)
        if rc.at_rest:
            window.append(gi)
        if zaru is not None:
            got = zaru
            break
        reasons.append(rc.record.rejected_reason.value)
    assert reasons[0] == "settling" and reasons[-1] == "collecting"
    mean, span = got
    assert isinstance(mean, np.ndarray) and mean.shape == (3,)
    np.testing.assert_allclose(mean, np.mean(window, axis=0), rtol=1e-12)
    assert 0.2 <= span < 0.21 and len(window) >= 5  # the shortest window: 0.2 s and 5 readings

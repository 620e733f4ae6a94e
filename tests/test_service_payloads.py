"""Wire formats: the JSON schema, the binary layout, mounting applied to the output (by the
output pipeline, :mod:`service.output`, before the payloads are formatted)."""

from __future__ import annotations

import json
import math
import struct

import numpy as np
import pytest

from ahrs.quat import euler_deg_to_quat, quat_mul, quat_to_euler_deg, rotate
from ahrs.types import AhrsOutput, CalibrationEstimate, CalStatus
from drivers.sample import Sample
from service.output import Mounting, OutputPipeline
from service.payloads import (
    ATTITUDE_BODY,
    HEADER,
    IMU_BODY,
    attitude_dict,
    calibration_dict,
    decode_binary,
    encode_attitude,
    encode_imu,
    imu_dict,
)

ATTITUDE_KEYS = {
    "device", "seq", "t_s", "host_mono_s", "host_unix_s", "quat_wxyz", "yaw_deg", "pitch_deg", "roll_deg",
    "heading_mag_deg", "heading_true_deg", "declination_deg", "sigma_deg", "gyro_bias_rad_s", "mag_disturbed",
    "accel_disturbed", "mag_used", "accel_used", "at_rest", "cal_status", "cal_status_name",
}


def _estimate(status=CalStatus.GOOD) -> CalibrationEstimate:
    return CalibrationEstimate(C=np.diag([1.1, 0.9, 1.0]), b_uT=np.array([10.0, -5.0, 3.0]), b_sigma_uT=np.ones(3) * 0.5,
                               C_sigma=np.full((3, 3), 0.01), status=status, learning="learning", field_uT=50.0,
                               dip_deg=66.0, coverage=0.7, residual_pct=1.2)


def _output(q, declination=None, t=12.5) -> AhrsOutput:
    yaw, pitch, roll = quat_to_euler_deg(q)
    hmag = (yaw - (declination or 0.0)) % 360.0
    return AhrsOutput(t_s=t, quat=np.asarray(q), yaw_deg=yaw, pitch_deg=pitch, roll_deg=roll, heading_mag_deg=hmag,
                      heading_true_deg=None if declination is None else yaw % 360.0, declination_deg=declination,
                      attitude_sigma_deg=np.array([0.5, 0.6, 2.0]), gyro_bias_rad_s=np.array([0.01, -0.02, 0.003]),
                      calibration=_estimate(), mag_disturbed=True, accel_disturbed=False, mag_used=False,
                      accel_used=True, mag_nis=None, accel_nis=1.0, mag_innovation_uT=None,
                      accel_innovation_m_s2=np.zeros(3), at_rest=False)


def _att(out, mount=None, seq=0, mono=0.0, unix=0.0):
    """The attitude message of one output, through the device's output pipeline."""
    return attitude_dict(OutputPipeline("imu0", mount).step(Sample(t_s=out.t_s), out, mono, unix), seq)


def _imu(sample, out, mount=None, seq=0, mono=0.0, unix=0.0):
    return imu_dict(OutputPipeline("imu0", mount).step(sample, out, mono, unix), seq)


def test_attitude_json_schema_and_binary_round_trip():
    out = _output(euler_deg_to_quat(30.0, 10.0, -5.0), declination=3.0)
    d = _att(out, Mounting(), 7, 100.25, 1.7e9)
    assert set(d) == ATTITUDE_KEYS
    assert d["yaw_deg"] == pytest.approx(30.0) and d["heading_true_deg"] == pytest.approx(30.0)
    assert d["heading_mag_deg"] == pytest.approx(27.0) and d["cal_status_name"] == "GOOD"
    j = json.loads(encode_attitude(d, binary=False))
    assert j == json.loads(json.dumps(d))
    raw = encode_attitude(d, binary=True)
    assert len(raw) == HEADER.size + ATTITUDE_BODY.size == 12 + 156
    magic, version, mtype, flags, seq = struct.unpack_from("<4sBBHI", raw)
    assert (magic, version, mtype, seq) == (b"AHRS", 1, 1, 7)
    back = decode_binary(raw)
    assert back.pop("type") == "attitude"
    for k, v in back.items():
        if isinstance(v, float):
            assert v == pytest.approx(d[k]), k
        elif isinstance(v, list):
            np.testing.assert_allclose(v, d[k], err_msg=k)
        else:
            assert v == d[k], k


def test_absent_values_are_null_in_json_and_flagged_in_binary():
    out = _output(euler_deg_to_quat(-100.0, 0.0, 0.0))
    d = _att(out)
    assert d["heading_true_deg"] is None and d["declination_deg"] is None
    back = decode_binary(encode_attitude(d, binary=True))
    assert back["heading_true_deg"] is None and back["declination_deg"] is None
    assert back["heading_mag_deg"] == pytest.approx(260.0)


def test_mounting_rotates_the_output_into_the_body_frame():
    # sensor turned 90 deg right (yaw) in the body: v_body = R(q_bs) v_sensor
    q_bs = euler_deg_to_quat(90.0, 0.0, 0.0)
    m = Mounting(q_bs)
    q_ws = euler_deg_to_quat(120.0, 0.0, 0.0)  # the sensor's x axis points 120 deg east of north
    out = _output(q_ws, declination=2.0)
    d = _att(out, m)
    assert d["yaw_deg"] == pytest.approx(30.0)  # so the body's nose points 30 deg
    assert d["heading_true_deg"] == pytest.approx(30.0) and d["heading_mag_deg"] == pytest.approx(28.0)
    # any body vector maps to the same world vector as the sensor vector it came from
    v_s = np.array([0.3, -0.5, 0.8])
    np.testing.assert_allclose(rotate(np.array(d["quat_wxyz"]), rotate(q_bs, v_s)), rotate(q_ws, v_s), atol=1e-12)
    np.testing.assert_allclose(d["gyro_bias_rad_s"], rotate(q_bs, out.gyro_bias_rad_s), atol=1e-12)
    # identity mounting changes nothing
    d0 = _att(out, Mounting())
    np.testing.assert_allclose(d0["quat_wxyz"], q_ws)
    # a composed mounting (pitch and roll too) is still consistent
    q_bs2 = euler_deg_to_quat(10.0, 20.0, 30.0)
    d2 = _att(out, Mounting(q_bs2))
    np.testing.assert_allclose(quat_mul(np.array(d2["quat_wxyz"]), q_bs2), q_ws, atol=1e-12)


def test_imu_message_is_calibrated_and_in_the_body_frame():
    q_bs = euler_deg_to_quat(0.0, 0.0, 180.0)
    s = Sample(t_s=1.0, gyro_rad_s=np.array([0.11, -0.02, 0.303]), accel_m_s2=np.array([0.0, 0.0, -9.81]),
               mag_uT=np.array([30.0, 5.0, 40.0]), temp_C=None)
    out = _output(euler_deg_to_quat(0, 0, 0))
    d = _imu(s, out, Mounting(q_bs), 3, 5.0, 6.0)
    np.testing.assert_allclose(d["gyro_rad_s"], [0.1, -0.0, -0.3], atol=1e-12)  # bias removed, y/z flipped
    np.testing.assert_allclose(d["accel_m_s2"], [0.0, 0.0, 9.81], atol=1e-12)
    M = np.diag([1.1, 0.9, 1.0]) @ (np.array([30.0, 5.0, 40.0]) - [10.0, -5.0, 3.0])
    np.testing.assert_allclose(d["mag_uT"], [M[0], -M[1], -M[2]], atol=1e-12)
    assert d["temp_C"] is None and d["calibrated"]
    raw = encode_imu(d, binary=True)
    assert len(raw) == HEADER.size + IMU_BODY.size
    back = decode_binary(raw)
    assert back["type"] == "imu" and back["seq"] == 3 and back["temp_C"] is None
    np.testing.assert_allclose(back["mag_uT"], d["mag_uT"])
    d_raw = _imu(Sample(t_s=0.0, mag_uT=np.array([1.0, 2.0, 3.0])), None, Mounting())
    assert d_raw["gyro_rad_s"] is None and d_raw["mag_uT"] == [1.0, 2.0, 3.0] and not d_raw["calibrated"]
    assert decode_binary(encode_imu(d_raw, binary=True))["gyro_rad_s"] is None


def test_calibration_message_and_non_finite_numbers():
    d = calibration_dict("imu0", _estimate(), learning_enabled=True, revision=4, file="/x.json", last_saved_unix_s=None)
    assert d["C"][0][0] == 1.1 and d["b_uT"] == [10.0, -5.0, 3.0] and d["status_name"] == "GOOD"
    from service.payloads import to_json

    assert json.loads(to_json({"a": math.nan, "b": [1.0, math.inf]})) == {"a": None, "b": [1.0, None]}


def test_decoder_rejects_foreign_or_truncated_payloads():
    with pytest.raises(ValueError, match="magic"):
        decode_binary(b'{"json": 1}')
    d = _att(_output(euler_deg_to_quat(0, 0, 0)))
    raw = encode_attitude(d, binary=True)
    with pytest.raises(ValueError, match="bytes"):
        decode_binary(raw[:-4])
    with pytest.raises(ValueError, match="version"):
        decode_binary(raw[:4] + b"\x09" + raw[5:])


def test_the_fast_json_encoder_writes_the_standard_librarys_values():
    """payloads._json (msgspec) and the standard library give the same values, non-finite
    numbers as null, numpy floats included."""
    import json as _json_std
    import math as _math

    import numpy as _np

    from service.payloads import _finite, _json

    cases = [
        {"t": 1.0, "q": [0.1, -0.2, 0.3, 0.9], "small": 1e-05, "big": 1e300, "neg0": -0.0, "n": None, "b": True, "s": "x"},
        {"nan": float("nan"), "inf": [1.0, float("inf")], "nested": {"x": -float("inf")}},
        {"np": _np.float64(2.5), "npint": int(_np.int64(7))},
    ]
    for d in cases:
        got = _json_std.loads(_json(d))
        want = _json_std.loads(_json_std.dumps(_finite(d)))
        assert got == want
        assert not any(isinstance(v, float) and not _math.isfinite(v) for v in _json_std.loads(_json(d)).values())

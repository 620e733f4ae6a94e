"""ROS 2 messages: the NED/FRD -> ENU/FLU conversion at known poses, our CDR bytes decoded by
rosbags' type store (and equal to what it serialises), the RIHS01 type hashes computed by
rosbags, the covariances, the stamp mapping."""

from __future__ import annotations

import math

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from ahrs.quat import euler_deg_to_quat, quat_to_rotmat
from service.ros2_msgs import (
    CDR_LE_HEADER,
    IMU_TYPE,
    IMU_TYPE_HASH,
    MAG_TYPE,
    MAG_TYPE_HASH,
    ImuPacker,
    MagPacker,
    StampMapper,
    dds_type_name,
    quat_enu_flu_to_ned_frd,
    quat_ned_frd_to_enu_flu,
    vec_frd_to_flu,
)

TS = get_typestore(Stores.ROS2_JAZZY)
NED_TO_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
FLU_TO_FRD = np.diag([1.0, -1.0, -1.0])


def _rot_xyzw(q_xyzw) -> np.ndarray:
    x, y, z, w = q_xyzw
    return quat_to_rotmat(np.array([w, x, y, z]))


def _enu_axes(yaw, pitch, roll):
    """Body FLU axes (columns: forward, left, up) in ENU for a NED/FRD pose."""
    q = quat_ned_frd_to_enu_flu(euler_deg_to_quat(yaw, pitch, roll))
    return _rot_xyzw(q)


def test_level_facing_north_is_a_yaw_of_90_deg_in_enu():
    q = quat_ned_frd_to_enu_flu([1.0, 0.0, 0.0, 0.0])
    assert q == pytest.approx((0.0, 0.0, math.sqrt(0.5), math.sqrt(0.5)))
    R = _rot_xyzw(q)
    assert R[:, 0] == pytest.approx([0.0, 1.0, 0.0], abs=1e-12)  # forward points north (ENU y)
    assert R[:, 2] == pytest.approx([0.0, 0.0, 1.0], abs=1e-12)  # body up is world up


def test_level_facing_east_is_the_identity():
    q = quat_ned_frd_to_enu_flu(euler_deg_to_quat(90.0, 0.0, 0.0))
    assert q == pytest.approx((0.0, 0.0, 0.0, 1.0), abs=1e-12)


def test_pitched_up_points_forward_up_and_is_a_negative_ros_pitch():
    R = _enu_axes(0.0, 30.0, 0.0)
    assert R[:, 0] == pytest.approx([0.0, math.cos(math.radians(30)), math.sin(math.radians(30))], abs=1e-12)
    # ROS (FLU): a positive pitch about the left axis turns the nose down; nose up is -30 deg
    x, y, z, w = quat_ned_frd_to_enu_flu(euler_deg_to_quat(0.0, 30.0, 0.0))
    pitch = math.degrees(math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x)))))
    assert pitch == pytest.approx(-30.0, abs=1e-9)


def test_rolled_right_lifts_the_left_side():
    R = _enu_axes(0.0, 0.0, 20.0)
    left = R[:, 1]
    assert left[2] == pytest.approx(math.sin(math.radians(20)), abs=1e-12)  # the left side goes up
    assert R[:, 0] == pytest.approx([0.0, 1.0, 0.0], abs=1e-12)  # still facing north


def test_conversion_is_M_R_Rx_at_random_poses_and_inverts():
    rng = np.random.default_rng(3)
    for _ in range(200):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q *= np.sign(q[0])
        R_enu = _rot_xyzw(quat_ned_frd_to_enu_flu(q))
        assert R_enu == pytest.approx(NED_TO_ENU @ quat_to_rotmat(q) @ FLU_TO_FRD, abs=1e-12)
        assert quat_enu_flu_to_ned_frd(quat_ned_frd_to_enu_flu(q)) == pytest.approx(tuple(q), abs=1e-12)
        v = rng.normal(size=3)
        # a body vector seen in the world is the same vector in either convention
        assert R_enu @ np.array(vec_frd_to_flu(v)) == pytest.approx(NED_TO_ENU @ quat_to_rotmat(q) @ v, abs=1e-12)


def test_the_packers_written_out_frame_change_equals_the_function():
    """ImuPacker._pack_full writes quat_ned_frd_to_enu_flu out (its call costs on the
    per-record path): the same values, to the bit, at random poses, both signs of the ENU
    scalar part. (RecordEncoder's written-out stamp_sec_nanosec is held to the packers'
    bytes by tests/test_ros2_encoder.py.)"""
    rng = np.random.default_rng(3)
    packer = ImuPacker("f")
    flipped = 0
    for _ in range(2000):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        want = quat_ned_frd_to_enu_flu(q)
        flipped += (q[0] + q[3]) < 0.0
        b = packer._pack_full(1, 2, *q.tolist(), 1.0, 2.0, 3.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6)
        o = TS.deserialize_cdr(b, IMU_TYPE).orientation
        assert (o.x, o.y, o.z, o.w) == want
    assert 500 < flipped < 1500  # both branches taken


def test_type_hashes_are_rosbags_rihs01_of_the_definitions():
    assert TS.hash_rihs01(IMU_TYPE) == IMU_TYPE_HASH
    assert TS.hash_rihs01(MAG_TYPE) == MAG_TYPE_HASH
    assert dds_type_name(IMU_TYPE) == "sensor_msgs::msg::dds_::Imu_"
    assert dds_type_name("std_msgs/msg/String") == "std_msgs::msg::dds_::String_"
    with pytest.raises(ValueError):
        dds_type_name("Imu")


@pytest.mark.parametrize("frame_id", ["", "a", "imu0_imu", "abcdefg", "vn100_0123_imu", "ünïcode"])
def test_imu_cdr_decodes_with_rosbags_to_what_we_published(frame_id):
    q = euler_deg_to_quat(37.0, -12.0, 5.0)
    sigma = [1.0, 2.0, 3.0]
    gyro = [0.1, -0.2, 0.3]
    accel = [0.5, -1.0, -9.7]
    b = ImuPacker(frame_id, 2.5e-7, 0.25).pack(1765900000.123456789, q, sigma, gyro, accel)
    assert b[:4] == CDR_LE_HEADER
    m = TS.deserialize_cdr(b, IMU_TYPE)
    assert bytes(TS.serialize_cdr(m, IMU_TYPE)) == b  # byte for byte what rosbags writes
    assert m.header.frame_id == frame_id
    assert m.header.stamp.sec == 1765900000 and abs(m.header.stamp.nanosec - 123456789) < 300
    o = m.orientation
    assert quat_enu_flu_to_ned_frd((o.x, o.y, o.z, o.w)) == pytest.approx(tuple(q), abs=1e-12)
    r = math.radians(1.0)
    # sigma about north, east, down -> variance about ENU's x (east), y (north), z (up)
    assert m.orientation_covariance == pytest.approx(np.diag([(2 * r) ** 2, (1 * r) ** 2, (3 * r) ** 2]).ravel())
    w = m.angular_velocity
    assert (w.x, w.y, w.z) == pytest.approx((0.1, 0.2, -0.3))
    a = m.linear_acceleration
    assert (a.x, a.y, a.z) == pytest.approx((0.5, 1.0, 9.7))  # level at rest reads +g up in FLU
    assert m.angular_velocity_covariance == pytest.approx(np.diag([2.5e-7] * 3).ravel())
    assert m.linear_acceleration_covariance == pytest.approx(np.diag([0.25] * 3).ravel())


def test_quantities_not_provided_have_minus_one_in_element_0():
    b = ImuPacker("f").pack(1.0, None, None, None, None)
    m = TS.deserialize_cdr(b, IMU_TYPE)
    for cov in (m.orientation_covariance, m.angular_velocity_covariance, m.linear_acceleration_covariance):
        assert cov[0] == -1.0 and not np.any(cov[1:])
    assert (m.orientation.w, m.angular_velocity.x, m.linear_acceleration.z) == (1.0, 0.0, 0.0)
    # provided but without known noise: all zeros ("covariance unknown")
    m2 = TS.deserialize_cdr(ImuPacker("f").pack(1.0, [1, 0, 0, 0], [1, 1, 1], [0, 0, 0], [0, 0, -9.8]), IMU_TYPE)
    assert not np.any(m2.angular_velocity_covariance) and not np.any(m2.linear_acceleration_covariance)
    with pytest.raises(ValueError):
        ImuPacker("bad\x00frame")


def test_magnetic_field_is_flu_tesla_and_decodes_with_rosbags():
    b = MagPacker("imu0_imu", (5e-6) ** 2).pack(12.5, [20.0, -3.0, 40.0])
    m = TS.deserialize_cdr(b, MAG_TYPE)
    assert bytes(TS.serialize_cdr(m, MAG_TYPE)) == b
    f = m.magnetic_field
    assert (f.x, f.y, f.z) == pytest.approx((20e-6, 3e-6, -40e-6))
    assert m.magnetic_field_covariance == pytest.approx(np.diag([25e-12] * 3).ravel())
    assert (m.header.stamp.sec, m.header.stamp.nanosec) == (12, 500_000_000)


def test_stamp_mapping_keeps_the_least_delayed_offset_and_resyncs():
    sm = StampMapper()
    assert sm.stamp(5.0, None) == 5.0  # offline: the sample time
    base = 1.7e9
    delays = [0.004, 0.001, 0.003, 0.010, 0.002]
    stamps = [sm.stamp(t, base + t + d) for t, d in zip([0.0, 0.01, 0.02, 0.03, 0.04], delays)]
    # after the 1 ms sample, every stamp is its sample time + base + (about) 1 ms
    for t, s in zip([0.01, 0.02, 0.03, 0.04], stamps[1:]):
        assert s - (base + t) == pytest.approx(0.001, abs=1e-5)
    # a device reset (time back to 0) starts over from the current sample
    assert sm.stamp(0.0, base + 100.0) == pytest.approx(base + 100.0)


def test_stamps_increase_through_batches_read_at_once():
    sm = StampMapper()
    base = 1.7e9
    stamps, ts = [], []
    for k in range(40):  # 200 Hz, read in batches of 8 (one host time each, 2 ms after the last)
        t = k * 0.005
        host = base + (k // 8 * 8 + 7) * 0.005 + 0.002
        stamps.append(sm.stamp(t, host))
        ts.append(t)
    steps = np.diff(stamps)
    assert np.all(steps >= 0.0025 - 1e-6)  # at least half the sample interval (doubles near 1.7e9 s: 0.24 us)
    # after a few batches the offset is the least delayed sample's: the batch's last, 2 ms
    assert stamps[-1] - (base + ts[-1]) == pytest.approx(0.002, abs=1e-6)

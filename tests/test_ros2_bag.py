"""rosbag2 in and out of ``ahrs-replay`` and ``ahrs-record``: a bag written by rosbags in the
test (its own message classes and serialiser, ENU/FLU and tesla) replays to the attitude of
the CSV of the same data; ``-o X.mcap`` and ``-o X/`` write bags rosbags reads back with
the filter's attitude; topic choice and bad bags are one-line errors (exit 2)."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from drivers.recording import RecordingWriter
from drivers.sample import Sample
from drivers.sim import SimSettings, simulate
from service.record_cli import main as record_main
from service.replay_cli import main as replay_main
from service.ros2_msgs import IMU_TYPE, MAG_TYPE, quat_enu_flu_to_ned_frd

TS = get_typestore(Stores.ROS2_JAZZY)
T = TS.types


def _sim():
    return simulate(SimSettings(scenario="tumble", seed=5, rate_hz=50.0, mag_rate_hz=25.0), 40.0)


def _write_csv(path, ch):
    with open(path, "w", newline="") as f:
        w = RecordingWriter(f)
        for i in range(len(ch.t_s)):
            m = ch.mag_uT[i]
            w.write(Sample(t_s=float(ch.t_s[i]), gyro_rad_s=ch.gyro_rad_s[i], accel_m_s2=ch.accel_m_s2[i],
                           mag_uT=None if math.isnan(m[0]) else m))


def _stamp(t):
    ns = int(round(t * 1e9))
    return T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)


def _write_bag(path, ch, storage=StoragePlugin.MCAP, extra_imu_topic=False):
    """The same data as ROS messages, built and serialised by rosbags itself."""
    V, Q, H = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"], T["std_msgs/msg/Header"]
    unknown = np.zeros(9)
    not_given = np.array([-1.0] + [0.0] * 8)
    with Writer(path, version=9, storage_plugin=storage) as w:
        ci = w.add_connection("/robot/imu", IMU_TYPE, typestore=TS)
        cm = w.add_connection("/robot/mag", MAG_TYPE, typestore=TS)
        if extra_imu_topic:
            w.add_connection("/other/imu", IMU_TYPE, typestore=TS)
        for i in range(len(ch.t_s)):
            t = float(ch.t_s[i])
            g, a, m = ch.gyro_rad_s[i], ch.accel_m_s2[i], ch.mag_uT[i]
            hdr = H(stamp=_stamp(t), frame_id="imu")
            msg = T[IMU_TYPE](header=hdr, orientation=Q(x=0.0, y=0.0, z=0.0, w=1.0), orientation_covariance=not_given,
                              angular_velocity=V(x=g[0], y=-g[1], z=-g[2]), angular_velocity_covariance=unknown,
                              linear_acceleration=V(x=a[0], y=-a[1], z=-a[2]), linear_acceleration_covariance=unknown)
            ns = int(round(t * 1e9))
            w.write(ci, ns, TS.serialize_cdr(msg, IMU_TYPE))
            if not math.isnan(m[0]):
                mm = T[MAG_TYPE](header=hdr, magnetic_field=V(x=m[0] * 1e-6, y=-m[1] * 1e-6, z=-m[2] * 1e-6),
                                 magnetic_field_covariance=unknown)
                w.write(cm, ns, TS.serialize_cdr(mm, MAG_TYPE))


def _csv_quats(path):
    with open(path) as f:
        rows = list(csv.DictReader(f))
    return rows, np.array([[float(r[k]) for k in ("qw", "qx", "qy", "qz")] for r in rows if r["qw"]])


def _bag_quats(path, topic="/imu/data"):
    out = []
    with Reader(path) as r:
        conns = [c for c in r.connections if c.topic == topic]
        for _, _, raw in r.messages(connections=conns):
            o = TS.deserialize_cdr(raw, IMU_TYPE).orientation
            out.append(quat_enu_flu_to_ned_frd((o.x, o.y, o.z, o.w)))
    return np.array(out)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("bag")
    ch = _sim()
    _write_csv(d / "rec.csv", ch)
    _write_bag(d / "rec_bag", ch)
    assert replay_main([str(d / "rec.csv"), "-o", str(d / "csv_out.csv")]) == 0
    return d, ch


def test_a_rosbags_bag_replays_to_the_attitude_of_the_csv_of_the_same_data(data, capsys):
    d, ch = data
    for src in (d / "rec_bag", d / "rec_bag" / "rec_bag.mcap"):  # the directory and its bare .mcap file
        out = d / f"from_{src.name}.csv"
        assert replay_main([str(src), "-o", str(out)]) == 0
        err = capsys.readouterr().err
        assert "Imu from /robot/imu, MagneticField from /robot/mag" in err
        rows_b, qb = _csv_quats(out)
        rows_c, qc = _csv_quats(d / "csv_out.csv")
        assert len(rows_b) == len(rows_c) == len(ch.t_s)  # an Imu and a Mag of one stamp make one sample
        assert [float(r["t"]) for r in rows_b] == pytest.approx([float(r["t"]) for r in rows_c], abs=1e-9)
        assert len(qb) == len(qc) > 1000
        assert np.max(np.abs(qb - qc)) < 1e-6


def test_sqlite3_bag_and_explicit_topics(tmp_path, capsys):
    ch = simulate(SimSettings(scenario="tumble", seed=6, rate_hz=50.0, mag_rate_hz=50.0), 10.0)
    _write_bag(tmp_path / "b", ch, storage=StoragePlugin.SQLITE3, extra_imu_topic=True)
    # two Imu topics: the user must choose
    assert replay_main([str(tmp_path / "b"), "-o", str(tmp_path / "o.csv")]) == 2
    assert "several sensor_msgs/msg/Imu topics (/other/imu, /robot/imu): choose one with --imu-topic" in \
        capsys.readouterr().err
    assert replay_main([str(tmp_path / "b"), "-o", str(tmp_path / "o.csv"), "--imu-topic", "/nope"]) == 2
    assert "no topic '/nope' (--imu-topic); topics: /other/imu" in capsys.readouterr().err
    assert replay_main([str(tmp_path / "b"), "-o", str(tmp_path / "o.csv"), "--imu-topic", "/robot/mag"]) == 2
    assert "holds sensor_msgs/msg/MagneticField" in capsys.readouterr().err
    assert not (tmp_path / "o.csv").exists()
    assert replay_main([str(tmp_path / "b"), "-o", str(tmp_path / "o.csv"), "--imu-topic", "/robot/imu",
                        "--mag-topic", "/robot/mag"]) == 0
    rows, q = _csv_quats(tmp_path / "o.csv")
    assert len(rows) == len(ch.t_s) and len(q) > 300


def test_replay_writes_bags_with_the_csv_attitude(data):
    d, ch = data
    _, qc = _csv_quats(d / "csv_out.csv")
    assert replay_main([str(d / "rec.csv"), "-o", str(d / "out.mcap")]) == 0
    assert replay_main([str(d / "rec.csv"), "-o", str(d / "out_dir") + "/"]) == 0
    assert (d / "out.mcap").is_file() and (d / "out_dir" / "metadata.yaml").is_file()
    assert not [p for p in d.iterdir() if p.name.startswith(".out.mcap.")]  # no temporary left
    for bag in (d / "out.mcap", d / "out_dir"):
        qb = _bag_quats(bag)
        assert qb.shape == qc.shape and np.max(np.abs(qb - qc)) < 1e-8  # the CSV holds 9 digits
        with Reader(bag) as r:
            topics = {c.topic: (c.msgtype, c.digest) for c in r.connections}
            n_mag = sum(1 for c in r.connections if c.topic == "/imu/mag" for _ in r.messages(connections=[c]))
        assert topics["/imu/data"][0] == IMU_TYPE and topics["/imu/mag"][0] == MAG_TYPE
        assert n_mag > 400
    # a bag is never overwritten, and the message names it
    assert replay_main([str(d / "rec.csv"), "-o", str(d / "out.mcap")]) == 2


def test_a_broken_bag_is_one_error_line(tmp_path, capsys):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n" + b"garbage" * 10)
    assert replay_main([str(bad), "-o", str(tmp_path / "o.csv")]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert err.strip().splitlines()[-1].endswith("bad.mcap: not a readable rosbag2 recording: Unexpected record.")
    assert not (tmp_path / "o.csv").exists()
    csvin = tmp_path / "r.csv"
    _write_csv(csvin, simulate(SimSettings(seed=1, rate_hz=50.0), 1.0))
    assert replay_main([str(csvin), "-o", str(tmp_path / "o.csv"), "--imu-topic", "/x"]) == 2


def test_ahrs_record_writes_a_bag_that_replays_like_its_csv(tmp_path):
    url = "sim://?rate=100&seed=3&realtime=0&scenario=tumble"
    assert record_main([url, "-o", str(tmp_path / "r.csv"), "--duration", "20"]) == 0
    assert record_main([url, "-o", str(tmp_path / "r.mcap"), "--duration", "20"]) == 0
    assert record_main([url, "-o", str(tmp_path / "r.mcap"), "--duration", "1"]) == 1  # exists
    with Reader(tmp_path / "r.mcap") as r:
        counts = {c.topic: c.msgcount for c in r.connections}
        imu = [c for c in r.connections if c.topic == "/imu/data"]
        first = TS.deserialize_cdr(next(r.messages(connections=imu))[2], IMU_TYPE)
    assert counts["/imu/data"] == 2000
    assert first.orientation_covariance[0] == -1.0  # a recording holds no orientation
    assert replay_main([str(tmp_path / "r.csv"), "-o", str(tmp_path / "a.csv")]) == 0
    assert replay_main([str(tmp_path / "r.mcap"), "-o", str(tmp_path / "b.csv")]) == 0
    _, qa = _csv_quats(tmp_path / "a.csv")
    _, qb = _csv_quats(tmp_path / "b.csv")
    assert qa.shape == qb.shape and np.max(np.abs(qa - qb)) < 1e-6

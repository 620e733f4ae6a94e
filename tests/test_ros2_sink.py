"""The daemon's ROS 2 output over REAL Zenoh sessions on 127.0.0.1 (multicast scouting off):
a subscriber on the exact rmw_zenoh key receives Imu samples, with rmw_zenoh's attachment,
whose orientation converted back equals the native ``attitude`` publication of the same
sample; the node and publisher liveliness tokens pass rmw_zenoh's validation and the
publishers' go away when the device stops streaming; bridge mode's plain keys."""

from __future__ import annotations

import ast
import json
import pathlib
import time

import numpy as np
import pytest
import zenoh
from rosbags.typesys import Stores, get_typestore

from service.config import load_config
from service.ros2_graph import parse_attachment, parse_liveliness_token
from service.ros2_msgs import IMU_TYPE, IMU_TYPE_HASH, MAG_TYPE, MAG_TYPE_HASH, quat_enu_flu_to_ned_frd
from service.testing import client_session, daemon_config_text, free_port, query_json, running_daemon, wait_until

TS = get_typestore(Stores.ROS2_JAZZY)
ROOT = pathlib.Path(__file__).resolve().parents[1]
IMU_KEY = f"0/imu0/imu/data/sensor_msgs::msg::dds_::Imu_/{IMU_TYPE_HASH}"
MAG_KEY = f"0/imu0/imu/mag/sensor_msgs::msg::dds_::MagneticField_/{MAG_TYPE_HASH}"


def _config(tmp_path, devices, ros2: str):
    port = free_port()
    p = tmp_path / "ahrs.toml"
    p.write_text(daemon_config_text(port, str(tmp_path / "state"), devices, extra=ros2))
    return load_config(p), port




def _kind(s) -> str:
    return str(s.kind).rsplit(".", 1)[-1]


def test_imu_on_the_rmw_zenoh_key_equals_the_native_attitude_of_the_same_sample(tmp_path):
    cfg, port = _config(tmp_path, [{"name": "imu0", "url": "sim://?rate=200&seed=1&realtime=1"}],
                        "\n[ros2]\nenabled = true\n")
    imu: list[tuple[bytes, bytes | None]] = []
    mag: list[bytes] = []
    att: list[dict] = []
    with running_daemon(cfg) as d, client_session(port) as sess:
        s1 = sess.declare_subscriber(IMU_KEY, lambda s: imu.append(
            (s.payload.to_bytes(), None if s.attachment is None else s.attachment.to_bytes())))
        s2 = sess.declare_subscriber(MAG_KEY, lambda s: mag.append(s.payload.to_bytes()))
        s3 = sess.declare_subscriber("ahrs/imu0/attitude", lambda s: att.append(json.loads(s.payload.to_bytes())))
        assert wait_until(lambda: len(imu) >= 300 and len(att) >= 300, 10.0)
        for s in (s1, s2, s3):
            s.undeclare()
        stats = d.ros2_sinks["imu0"].stats
        status = query_json(sess, "ahrs/imu0/status")[0]
    assert status["publish"]["ros2"]["published"]["imu"] > 0 and status["publish"]["ros2"]["alive"] is True
    assert stats["errors"] == 0 and stats["dropped_oldest"] == 0
    by_seq = {a["seq"]: a for a in att}
    matched = 0
    seqs = []
    prev_stamp = None
    for payload, raw_att in imu:
        assert raw_att is not None and len(raw_att) == 33  # rmw_zenoh drops samples without it
        seq, src_ns, gid = parse_attachment(raw_att)
        seqs.append(seq)
        assert abs(src_ns * 1e-9 - time.time()) < 60.0
        m = TS.deserialize_cdr(payload, IMU_TYPE)
        assert m.header.frame_id == "imu0_imu"
        stamp = m.header.stamp.sec + m.header.stamp.nanosec * 1e-9
        if prev_stamp is not None:
            assert stamp > prev_stamp
        prev_stamp = stamp
        a = by_seq.get(seq - 1)  # both count the initialised records: attitude from 0, rmw_zenoh from 1
        if a is None:
            continue
        o = m.orientation
        q = np.array(quat_enu_flu_to_ned_frd((o.x, o.y, o.z, o.w)))
        qa = np.array(a["quat_wxyz"])
        assert abs(float(q @ qa)) == pytest.approx(1.0, abs=1e-12)  # the same attitude
        assert q == pytest.approx(qa, abs=1e-12)
        # the stamp is the sample time on the wall clock, within the read's delay
        assert stamp - (a["host_unix_s"] - 0.5) > 0 and abs(stamp - a["host_unix_s"]) < 0.2
        sig = np.radians(a["sigma_deg"]) ** 2
        assert np.diag(np.asarray(m.orientation_covariance).reshape(3, 3)) == pytest.approx(sig[[1, 0, 2]])
        matched += 1
    assert matched >= 250
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    assert len(mag) > 100
    f = TS.deserialize_cdr(mag[-1], MAG_TYPE).magnetic_field
    assert 20e-6 < np.linalg.norm([f.x, f.y, f.z]) < 70e-6  # an Earth field, in tesla


def test_liveliness_tokens_pass_rmw_zenohs_validation_and_leave_when_streaming_stops(tmp_path):
    cfg, port = _config(tmp_path, [{"name": "imu0", "url": "sim://?rate=200&realtime=1&duration=2"},
                                   {"name": "imu1", "url": "sim://?rate=200&realtime=1&seed=2"}],
                        '\n[ros2]\nenabled = true\nnamespace = "/robot1"\ndomain_id = 3\n')
    events: list[tuple[str, str]] = []
    with running_daemon(cfg) as d, client_session(port) as sess:
        lsub = sess.liveliness().declare_subscriber("@ros2_lv/3/**", lambda s: events.append(
            (str(s.key_expr), _kind(s))), history=True)
        zid = d.ros2_node.zid
        assert wait_until(lambda: sum(1 for k, e in events if e == "PUT" and "/MP/" in k) >= 4, 5.0)
        ents = [parse_liveliness_token(k) for k, e in events if e == "PUT"]
        nodes = [e for e in ents if e.kind == "NN"]
        assert len(nodes) == 1 and nodes[0].zid == zid
        assert (nodes[0].namespace, nodes[0].node_name, nodes[0].domain_id) == ("/robot1", "ahrsd", 3)
        pubs = {e.topic: e for e in ents if e.kind == "MP"}
        assert set(pubs) == {"/robot1/imu0/imu/data", "/robot1/imu0/imu/mag", "/robot1/imu1/imu/data",
                             "/robot1/imu1/imu/mag"}
        assert pubs["/robot1/imu0/imu/data"].type_hash == IMU_TYPE_HASH
        assert pubs["/robot1/imu1/imu/mag"].type_name == "sensor_msgs::msg::dds_::MagneticField_"
        assert all(p.qos.reliability == 2 and p.qos.depth == 10 and p.qos.durability == 2 for p in pubs.values())
        assert len({p.entity_id for p in pubs.values()}) == 4 and all(p.node_id == "0" for p in pubs.values())
        # imu0 ends after 2 s of data: its publisher tokens go, imu1's and the node's stay
        def gone() -> set:
            return {parse_liveliness_token(k).topic for k, e in events if e == "DELETE"}

        assert wait_until(lambda: len(gone()) >= 2, 8.0)
        time.sleep(0.3)  # nothing else goes
        assert gone() == {"/robot1/imu0/imu/data", "/robot1/imu0/imu/mag"}
        replies = [str(r.ok.key_expr) for r in sess.liveliness().get("@ros2_lv/3/**", timeout=2.0) if r.ok]
        live = {parse_liveliness_token(k).topic for k in replies}
        assert live == {None, "/robot1/imu1/imu/data", "/robot1/imu1/imu/mag"}
        lsub.undeclare()


def test_bridge_mode_plain_keys_no_attachment_no_tokens(tmp_path):
    cfg, port = _config(tmp_path, [{"name": "imu0", "url": "sim://?rate=200&seed=1&realtime=1",
                                    "ros2": {"topic": "/imu/data", "rate_hz": 50.0}}],
                        '\n[ros2]\nenabled = true\nmode = "bridge"\n')
    got: list[tuple[float, bytes, object]] = []
    with running_daemon(cfg), client_session(port) as sess:
        sub = sess.declare_subscriber("imu/data", lambda s: got.append((time.monotonic(), s.payload.to_bytes(),
                                                                         s.attachment)))
        assert wait_until(lambda: len(got) >= 60, 6.0)
        tokens = [r for r in sess.liveliness().get("@ros2_lv/**", timeout=1.0) if r.ok]
        sub.undeclare()
    assert tokens == []
    assert all(a is None for _, _, a in got)
    stamps = [TS.deserialize_cdr(p, IMU_TYPE).header.stamp for _, p, _ in got]
    t = np.array([s.sec + s.nanosec * 1e-9 for s in stamps])
    assert np.median(np.diff(t)) == pytest.approx(0.02, abs=1e-3)  # rate_hz 50 from a 200 Hz device


def test_no_ros2_without_enabled(tmp_path):
    cfg, port = _config(tmp_path, [{"name": "imu0", "url": "sim://?rate=200&seed=1&realtime=1"}], "")
    with running_daemon(cfg) as d, client_session(port) as sess:
        time.sleep(0.5)
        assert d.ros2_node is None and not d.ros2_sinks
        assert [r for r in sess.liveliness().get("@ros2_lv/**", timeout=1.0) if r.ok] == []


def test_the_ros2_modules_take_only_the_types_and_quaternions_of_the_core():
    # the sinks' rule (tests/test_architecture.py) for the ROS 2 modules
    for path in sorted((ROOT / "service").glob("ros2*.py")):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
            for n in names:
                if n.split(".")[0] == "ahrs":
                    assert n in ("ahrs.types", "ahrs.quat"), f"{path.name} imports {n}"


def _zsession(mode: str, listen: list[str], connect: list[str]) -> zenoh.Session:
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps(listen))
    c.insert_json5("connect/endpoints", json.dumps(connect))
    return zenoh.open(c)


@pytest.mark.parametrize("mode", ["client", "peer"])
def test_through_a_router_as_rmw_zenohd_runs_it(tmp_path, mode):
    # a Zenoh router in the role of rmw_zenohd, a ROS-node-like peer connected to it (as
    # rmw_zenoh's sessions are), and ahrsd connected to the router as a client or a peer
    rport, dport = free_port(), free_port()
    text = daemon_config_text(dport, str(tmp_path / "state"),
                              [{"name": "imu0", "url": "sim://?rate=200&seed=1&realtime=1"}],
                              extra="\n[ros2]\nenabled = true\n")
    listen = f'listen = ["tcp/127.0.0.1:{dport}"]' if mode == "peer" else "listen = []"
    text = text.replace('mode = "peer"', f'mode = "{mode}"\nconnect = ["tcp/127.0.0.1:{rport}"]').replace(
        f'listen = ["tcp/127.0.0.1:{dport}"]', listen)
    (tmp_path / "ahrs.toml").write_text(text)
    cfg = load_config(tmp_path / "ahrs.toml")
    got: list[bytes] = []
    with _zsession("router", [f"tcp/127.0.0.1:{rport}"], []) as router, \
            _zsession("peer", [], [f"tcp/127.0.0.1:{rport}"]) as node:
        sub = node.declare_subscriber(IMU_KEY, lambda s: got.append(s.attachment.to_bytes()))
        tokens: list[str] = []
        lsub = node.liveliness().declare_subscriber("@ros2_lv/0/**", lambda s: tokens.append(str(s.key_expr)),
                                                    history=True)
        with running_daemon(cfg):
            assert wait_until(lambda: len(got) >= 50, 8.0)
            assert wait_until(lambda: any("/MP/" in t and "%imu0%imu%data" in t for t in tokens), 3.0)
        sub.undeclare()
        lsub.undeclare()
        assert router is not None
    assert all(len(a) == 33 for a in got)


def test_an_advanced_subscriber_as_newer_rmw_zenoh_uses_receives_the_samples(tmp_path):
    # rmw_zenoh's subscriptions may be zenoh-ext advanced subscribers (history, publisher
    # detection); they take samples of a plain publisher such as ours
    import zenoh.ext as ze

    cfg, port = _config(tmp_path, [{"name": "imu0", "url": "sim://?rate=200&seed=1&realtime=1"}],
                        "\n[ros2]\nenabled = true\n")
    got: list[bytes] = []
    with running_daemon(cfg), client_session(port) as sess:
        sub = ze.declare_advanced_subscriber(sess, IMU_KEY, lambda s: got.append(s.attachment.to_bytes()),
                                             history=ze.HistoryConfig(detect_late_publishers=True),
                                             subscriber_detection=True)
        assert wait_until(lambda: len(got) >= 50, 8.0)
        sub.undeclare()
    seqs = [parse_attachment(a)[0] for a in got]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)

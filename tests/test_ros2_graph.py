"""rmw_zenoh's formats: the examples of its docs/design.md reproduced character for character,
our keys and tokens read back by a port of its token validation, the compact QoS, and the
33-byte attachment decoded with zenoh.ext."""

from __future__ import annotations

import pytest
import zenoh
import zenoh.ext as ze
from rosbags.typesys import Stores, get_typestore

from service.ros2_graph import (
    DEFAULT_QOS,
    RmwQos,
    attachment,
    bridge_keyexpr,
    fully_qualified_name,
    gid_of,
    keyexpr_to_qos,
    liveliness_token,
    parse_attachment,
    parse_liveliness_token,
    qos_to_keyexpr,
    topic_keyexpr,
    validate_namespace,
    validate_node_name,
    validate_topic_name,
)
from service.ros2_msgs import IMU_TYPE, IMU_TYPE_HASH, dds_type_name

TS = get_typestore(Stores.ROS2_JAZZY)
STRING = "std_msgs::msg::dds_::String_"
STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
ADD_TWO_INTS = "example_interfaces::srv::dds_::AddTwoInts_"
ADD_TWO_INTS_HASH = "RIHS01_e118de6bf5eeb66a2491b5bda11202e7b68f198d6f67922cf30364858239c81a"


def test_string_hash_of_the_design_document_is_the_computed_one():
    assert TS.hash_rihs01("std_msgs/msg/String") == STRING_HASH
    assert dds_type_name("std_msgs/msg/String") == STRING


def test_design_document_topic_keys():
    # "Topic and Service name mapping to Zenoh key expressions", its three examples
    assert topic_keyexpr(0, "/chatter", STRING, STRING_HASH) == (
        "0/chatter/std_msgs::msg::dds_::String_/"
        "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18")
    assert topic_keyexpr(0, fully_qualified_name("/robot1", "chatter"), STRING, STRING_HASH) == (
        "0/robot1/chatter/std_msgs::msg::dds_::String_/"
        "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18")
    assert topic_keyexpr(2, "/add_two_ints", ADD_TWO_INTS, ADD_TWO_INTS_HASH) == (
        "2/add_two_ints/example_interfaces::srv::dds_::AddTwoInts_/"
        "RIHS01_e118de6bf5eeb66a2491b5bda11202e7b68f198d6f67922cf30364858239c81a")


DEPTH10 = RmwQos(depth=10)  # the demo nodes' default QoS: reliable, volatile, keep last 10
DEPTH7 = RmwQos(depth=7)  # talker's


def test_design_document_liveliness_tokens():
    # "Graph Cache", its five examples
    assert liveliness_token(2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, 0, "NN", "/", "/", "listener") == (
        "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener")
    assert liveliness_token(2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, 10, "MS", "/", "/", "listener", "/chatter",
                            STRING, STRING_HASH, DEPTH10) == (
        "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/std_msgs::msg::dds_::String_/"
        "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,10:,:,:,,")
    assert liveliness_token(2, "8b20917502ee955ac4476e0266340d5c", 0, 10, "MP", "/", "/", "talker", "/chatter",
                            STRING, STRING_HASH, DEPTH7) == (
        "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/"
        "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,7:,:,:,,")
    assert liveliness_token(2, "f9980ee0495eaafb3e38f0d19e2eae12", 0, 10, "SS", "/", "/", "add_two_ints_server",
                            "/add_two_ints", ADD_TWO_INTS, ADD_TWO_INTS_HASH, DEPTH10) == (
        "@ros2_lv/2/f9980ee0495eaafb3e38f0d19e2eae12/0/10/SS/%/%/add_two_ints_server/%add_two_ints/"
        "example_interfaces::srv::dds_::AddTwoInts_/"
        "RIHS01_e118de6bf5eeb66a2491b5bda11202e7b68f198d6f67922cf30364858239c81a/::,10:,:,:,,")
    assert liveliness_token(2, "e1dc8d1b45ae8717fce78689cc655685", 0, 10, "SC", "/", "/", "add_two_ints_client",
                            "/add_two_ints", ADD_TWO_INTS, ADD_TWO_INTS_HASH, DEPTH10) == (
        "@ros2_lv/2/e1dc8d1b45ae8717fce78689cc655685/0/10/SC/%/%/add_two_ints_client/%add_two_ints/"
        "example_interfaces::srv::dds_::AddTwoInts_/"
        "RIHS01_e118de6bf5eeb66a2491b5bda11202e7b68f198d6f67922cf30364858239c81a/::,10:,:,:,,")


def test_compact_qos_round_trips_and_writes_only_what_differs_from_the_default():
    assert qos_to_keyexpr(DEFAULT_QOS) == "::,:,:,:,,"
    ours = RmwQos(reliability=2, depth=10)  # best effort, depth 10, volatile: the daemon's default
    assert qos_to_keyexpr(ours) == "2::,10:,:,:,,"
    odd = RmwQos(reliability=2, durability=1, history=2, depth=3, deadline=(1, 5), lifespan=(0, 7), liveliness=3,
                 liveliness_lease_duration=(4, 0))
    assert qos_to_keyexpr(odd) == "2:1:2,3:1,5:0,7:3,4,0"
    for q in (DEFAULT_QOS, ours, odd, DEPTH7):
        assert keyexpr_to_qos(qos_to_keyexpr(q)) == q
    for bad in ("::,:,:,:,", ":::,:,:,", "9::,:,:,:,,", "::,x:,:,:,,", "::,-1:,:,:,,", "::,:,:,:"):
        with pytest.raises(ValueError):
            keyexpr_to_qos(bad)


def test_our_tokens_pass_rmw_zenohs_validation_and_read_back():
    zid = "2835ee0a7ec3cf2a712828b3abca65af"
    node = liveliness_token(0, zid, 0, 0, "NN", "/", "/robot1", "ahrsd")
    assert node == f"@ros2_lv/0/{zid}/0/0/NN/%/%robot1/ahrsd"
    e = parse_liveliness_token(node)
    assert (e.kind, e.namespace, e.node_name, e.enclave, e.topic) == ("NN", "/robot1", "ahrsd", "/", None)
    topic = fully_qualified_name("/robot1", "imu0/imu/data")
    qos = RmwQos(reliability=2, depth=10)
    pub = liveliness_token(0, zid, 0, 3, "MP", "/", "/robot1", "ahrsd", topic, dds_type_name(IMU_TYPE),
                           IMU_TYPE_HASH, qos)
    assert pub == (f"@ros2_lv/0/{zid}/0/3/MP/%/%robot1/ahrsd/%robot1%imu0%imu%data/sensor_msgs::msg::dds_::Imu_/"
                   f"{IMU_TYPE_HASH}/2::,10:,:,:,,")
    e = parse_liveliness_token(pub)
    assert (e.domain_id, e.zid, e.node_id, e.entity_id, e.kind) == (0, zid, "0", "3", "MP")
    assert (e.topic, e.type_name, e.type_hash, e.qos) == ("/robot1/imu0/imu/data", "sensor_msgs::msg::dds_::Imu_",
                                                          IMU_TYPE_HASH, qos)
    assert topic_keyexpr(0, topic, dds_type_name(IMU_TYPE), IMU_TYPE_HASH) == (
        f"0/robot1/imu0/imu/data/sensor_msgs::msg::dds_::Imu_/{IMU_TYPE_HASH}")
    assert bridge_keyexpr(topic) == "robot1/imu0/imu/data"


@pytest.mark.parametrize("bad", [
    "@ros2_lv/0/z/0/0/NN/%/%",  # too few parts
    "@ros2_lv/0/z/0//NN/%/%/n",  # an empty part
    "@ros2/0/z/0/0/NN/%/%/n",  # not the admin space
    "@ros2_lv/0/z/0/0/XX/%/%/n",  # unknown entity kind
    "@ros2_lv/x/z/0/0/NN/%/%/n",  # domain not a number
    "@ros2_lv/0/z/0/1/MP/%/%/n/%t/T_/H",  # a publisher without QoS
    "@ros2_lv/0/z/0/1/MP/%/%/n/%t/T_/H/bad",  # malformed QoS
])
def test_rmw_zenoh_token_validation_refuses(bad):
    with pytest.raises(ValueError):
        parse_liveliness_token(bad)


def test_attachment_is_33_bytes_zenoh_ext_decodes_and_writes_the_same():
    gid = gid_of("@ros2_lv/0/z/0/1/MP/%/%/n/%t/T_/H/::,:,:,:,,")
    assert len(gid) == 16 and gid == gid_of("@ros2_lv/0/z/0/1/MP/%/%/n/%t/T_/H/::,:,:,:,,")
    raw = attachment(1, 1_765_900_000_123_456_789, gid)
    assert len(raw) == 33
    seq, ts, g = ze.z_deserialize(tuple[ze.Int64, ze.Int64, bytes], zenoh.ZBytes(raw))
    assert (seq, ts, g) == (1, 1_765_900_000_123_456_789, gid)
    assert ze.z_serialize((ze.Int64(1), ze.Int64(1_765_900_000_123_456_789), gid)).to_bytes() == raw
    assert parse_attachment(raw) == (1, 1_765_900_000_123_456_789, gid)
    with pytest.raises(ValueError):
        parse_attachment(raw[:-1])
    with pytest.raises(ValueError):
        attachment(1, 0, b"short")


def test_ros_name_rules():
    for ok in ("imu/data", "/imu0/imu/data", "_x/y_1"):
        validate_topic_name(ok)
    for bad in ("", "/", "imu/", "a//b", "0imu/data", "a-b/c", "a/__b", "~/x", "a b"):
        with pytest.raises(ValueError):
            validate_topic_name(bad)
    validate_namespace("")
    validate_namespace("/robot1/arm")
    for bad in ("robot1", "/robot1/", "/1robot"):
        with pytest.raises(ValueError):
            validate_namespace(bad)
    validate_node_name("ahrsd")
    for bad in ("", "a/b", "1a", "a-b"):
        with pytest.raises(ValueError):
            validate_node_name(bad)

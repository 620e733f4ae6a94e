"""The ``[ros2]`` section and ``[devices.ros2]`` tables: defaults derived from the device's
name, validated like every other key (exit-2 errors naming the key and its line), printed
back by ``--print-config`` into the same settings."""

from __future__ import annotations

import pytest

from service.config import ConfigError, config_to_toml, load_default_config, loads_config

DEV = '\n[[devices]]\nurl = "sim://"\n'


def _load(text: str):
    return loads_config(text, env={"HOME": "/h"})


def test_defaults_off_best_effort_depth_10_volatile_and_names_from_the_device():
    cfg = _load('[[devices]]\nurl = "sim://"\n[[devices]]\nname = "vn100-0123"\nurl = "sim://"\n')
    r = cfg.ros2
    assert (r.enabled, r.mode, r.domain_id, r.node_name, r.namespace) == (False, "rmw_zenoh", 0, "ahrsd", "")
    assert (r.qos.reliability, r.qos.depth, r.qos.durability) == ("best_effort", 10, "volatile")
    d0, d1 = (d.ros2 for d in cfg.devices)
    assert (d0.topic, d0.mag_topic, d0.frame_id, d0.rate_hz) == ("imu0/imu/data", "imu0/imu/mag", "imu0_imu", None)
    assert (d1.topic, d1.frame_id) == ("vn100_0123/imu/data", "vn100_0123_imu")  # made a ROS name
    assert load_default_config(env={"HOME": "/h"}).ros2.enabled is False


def test_print_config_reads_back_into_the_same_settings():
    cfg = _load('[ros2]\nenabled = true\nmode = "both"\nnamespace = "/robot1"\ndomain_id = 7\n'
                '[ros2.qos]\nreliability = "reliable"\ndepth = 3\n' + DEV +
                '[devices.ros2]\ntopic = "/abs/imu"\nrate_hz = 50.0\nframe_id = "base_imu"\n')
    again = _load(config_to_toml(cfg))
    assert again.ros2 == cfg.ros2 and again.devices[0].ros2 == cfg.devices[0].ros2
    assert cfg.devices[0].ros2.topic == "/abs/imu" and cfg.devices[0].ros2.rate_hz == 50.0
    assert _load(DEV + '[devices.ros2]\nrate_hz = "full"\n').devices[0].ros2.rate_hz is None


@pytest.mark.parametrize("text, key, line, words", [
    ('[ros2]\nmode = "dds"' + DEV, "ros2.mode", 2, "one of rmw_zenoh, bridge, both"),
    ('[ros2]\nenabled = 1' + DEV, "ros2.enabled", 2, "true or false"),
    ('[ros2]\ndomain_id = 233' + DEV, "ros2.domain_id", 2, "<= 232"),
    ('[ros2]\ndomain_id = 1.0' + DEV, "ros2.domain_id", 2, "an integer"),
    ('[ros2]\nnode_name = "ahrs-d"' + DEV, "ros2.node_name", 2, "not valid"),
    ('[ros2]\nnamespace = "robot1"' + DEV, "ros2.namespace", 2, "must start with '/'"),
    ('[ros2]\nsurprise = true' + DEV, "ros2.surprise", 2, "unknown key"),
    ('[ros2.qos]\nreliability = "sometimes"' + DEV, "ros2.qos.reliability", 2, "best_effort, reliable"),
    ('[ros2.qos]\ndepth = 0' + DEV, "ros2.qos.depth", 2, ">= 1"),
    ('[ros2.qos]\ndurability = "transient_local"' + DEV, "ros2.qos.durability", 2, "volatile"),
    (DEV + '[devices.ros2]\ntopic = "imu//data"\n', "devices[0].ros2.topic", 5, "not a valid name token"),
    (DEV + '[devices.ros2]\nmag_topic = "mag/"\n', "devices[0].ros2.mag_topic", 5, "ends with '/'"),
    (DEV + '[devices.ros2]\nframe_id = "a b"\n', "devices[0].ros2.frame_id", 5, "without spaces"),
    (DEV + '[devices.ros2]\nrate_hz = 0\n', "devices[0].ros2.rate_hz", 5, "> 0"),
    (DEV + '[devices.ros2]\ncolour = "red"\n', "devices[0].ros2.colour", 5, "unknown key"),
    (DEV + DEV + '[devices.ros2]\ntopic = "imu0/imu/data"\n', "devices[1].ros2.topic", 8, "used twice"),
])
def test_bad_values_name_the_key_and_line(text, key, line, words):
    with pytest.raises(ConfigError) as e:
        _load(text)
    assert e.value.key == key and e.value.line == line and words in e.value.message, str(e.value)

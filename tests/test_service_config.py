"""Configuration: validation up front, errors that name the key and the line, overrides, printing."""

from __future__ import annotations

import dataclasses
import datetime as dt
import textwrap
import tomllib

import numpy as np
import pytest

from ahrs.quat import quat_to_rotmat
from service.config import (
    DEFAULT_DEVICE_URL,
    ConfigError,
    apply_overrides,
    config_to_dict,
    config_to_toml,
    default_state_dir,
    load_config,
    load_default_config,
    parse_config,
)

GOOD = textwrap.dedent(
    """\
    log_level = "debug"
    state_dir = "/tmp/ahrsd-test-state"

    [zenoh]
    listen = ["tcp/127.0.0.1:7999"]
    connect = ["tcp/127.0.0.1:7998"]

    [zenoh.json5]
    "transport/unicast/max_links" = "2"

    [commands]
    enabled = true

    [[devices]]
    name = "front"
    url = "sim://?rate=200"
    attitude_rate_hz = 50
    publish_imu = true
    encoding = "binary"

    [devices.mounting]
    yaw_deg = 90
    pitch_deg = 0
    roll_deg = 180

    [devices.location]
    lat_deg = 48.1
    lon_deg = 11.6
    alt_m = 520
    date = "today"

    [devices.filter]
    mag_noise_uT = 1.5
    online_calibration = false

    [[devices]]
    name = "rear"
    url = "file://rec.csv"
    key_prefix = "robot/ahrs/rear"
    calibration_file = "/tmp/rear.json"
    mounting = { quat_wxyz = [0.0, 0.0, 0.0, 1.0] }
    """
)


def _write(tmp_path, text: str, name: str = "ahrs.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_good_config_is_read_into_typed_settings(tmp_path):
    cfg = load_config(_write(tmp_path, GOOD))
    assert cfg.log_level == "debug" and cfg.commands.enabled
    front, rear = cfg.devices
    assert front.attitude_rate_hz == 50.0 and front.publish_imu and front.encoding == "binary"
    assert front.key_prefix == "ahrs/front"
    assert str(front.calibration_path(cfg.state_dir)) == "/tmp/ahrsd-test-state/front.calibration.json"
    # yaw 90 then roll 180: sensor x -> body y, sensor z -> body -z
    R = quat_to_rotmat(np.array(front.mounting.quat_wxyz))
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(R @ [0, 0, 1], [0, 0, -1], atol=1e-12)
    settings = front.filter_settings(dt.date(2026, 3, 1))
    assert settings.mag_noise_uT == 1.5 and settings.online_calibration is False
    assert settings.location.date == dt.date(2026, 3, 1) and settings.location.lat_deg == 48.1
    assert rear.key_prefix == "robot/ahrs/rear" and rear.mounting.given_as == "quat"
    assert str(rear.calibration_path(cfg.state_dir)) == "/tmp/rear.json"
    assert rear.filter_settings(dt.date(2026, 1, 1)).location is None
    assert cfg.zenoh.effective() == {"mode": "peer", "listen": ["tcp/127.0.0.1:7999"],
                                     "connect": ["tcp/127.0.0.1:7998"], "scouting": False}
    assert dict(cfg.zenoh.json5) == {"transport/unicast/max_links": "2"}
    assert config_to_dict(cfg, redact=True)["zenoh"]["json5"] == {"transport/unicast/max_links": "<redacted>"}


@pytest.mark.parametrize(
    "old, new, key, line, words",
    [
        ('mag_noise_uT = 1.5', 'mag_noise_uT = 1.5\nmag_nosie_uT = 2', "devices[0].filter.mag_nosie_uT", 34, "unknown"),
        ('attitude_rate_hz = 50', 'attitude_rate_hz = "fast"', "devices[0].attitude_rate_hz", 17, "number"),
        ('attitude_rate_hz = 50', 'attitude_rate_hz = -5', "devices[0].attitude_rate_hz", 17, "> 0"),
        ('encoding = "binary"', 'encoding = "xml"', "devices[0].encoding", 19, "json, binary"),
        ('pitch_deg = 0', 'pitch_deg = 95', "devices[0].mounting.pitch_deg", 23, "<= 90"),
        ('lat_deg = 48.1', 'lat_deg = 91', "devices[0].location.lat_deg", 27, "<= 90"),
        ('date = "today"', 'date = "yesterday"', "devices[0].location.date", 30, "YYYY-MM-DD"),
        ('enabled = true', 'enabled = "yes"', "commands.enabled", 12, "true or false"),
        ('log_level = "debug"', 'log_level = "loud"', "log_level", 1, "debug"),
        ('[commands]', '[commands]\nenable = true', "commands.enable", 12, "unknown"),
        ('name = "rear"', 'name = "front"', "devices[1].name", 37, "twice"),
        ('mounting = { quat_wxyz = [0.0, 0.0, 0.0, 1.0] }', 'mounting = { quat_wxyz = [0.0, 0.0, 0.0, 2.0] }',
         "devices[1].mounting.quat_wxyz", 41, "unit"),
        ('key_prefix = "robot/ahrs/rear"', 'key_prefix = "robot/*/rear"', "devices[1].key_prefix", 39, "wildcards"),
        ('"transport/unicast/max_links" = "2"', '"transport/unicast/max_links" = 2', "zenoh.json5.transport/unicast/max_links",
         9, "JSON5"),
    ],
)
def test_errors_name_the_key_and_the_line(tmp_path, old, new, key, line, words):
    assert old in GOOD
    text = GOOD.replace(old, new, 1)
    p = _write(tmp_path, text)
    with pytest.raises(ConfigError) as ei:
        load_config(p)
    e = ei.value
    assert e.key == key
    assert e.line == line, (str(e), text.splitlines()[line - 1] if line <= len(text.splitlines()) else None)
    assert words in str(e)
    assert str(e).startswith(f"{p}:{line}: key '{key}'")


def test_toml_syntax_error_names_the_line(tmp_path):
    p = _write(tmp_path, 'log_level = "info"\n[zenoh\nlisten = []\n')
    with pytest.raises(ConfigError) as ei:
        load_config(p)
    assert ei.value.line == 2 and "invalid TOML" in str(ei.value)


def test_a_file_without_devices_is_an_error_not_a_simulator(tmp_path):
    with pytest.raises(ConfigError, match="no device configured"):
        load_config(_write(tmp_path, 'log_level = "info"\n'))


def test_embedded_default_is_the_simulator_on_loopback():
    cfg = load_default_config(env={"HOME": "/home/x"})
    (dev,) = cfg.devices
    assert dev.url == DEFAULT_DEVICE_URL == "sim://?rate=200&seed=1&scenario=mixed&realtime=1"
    assert dev.filter_settings(dt.date(2026, 1, 1)).online_calibration is True
    assert cfg.zenoh.effective() == {"mode": "peer", "listen": ["tcp/127.0.0.1:7447"], "connect": [], "scouting": False}
    assert cfg.rerun.spec is None and cfg.commands.enabled is False
    assert cfg.state_dir.as_posix() == "/home/x/.local/state/ahrsd"


def test_state_dir_follows_xdg():
    assert default_state_dir({"XDG_STATE_HOME": "/var/st", "HOME": "/h"}).as_posix() == "/var/st/ahrsd"
    assert default_state_dir({"XDG_STATE_HOME": "relative", "HOME": "/h"}).as_posix() == "/h/.local/state/ahrsd"
    assert default_state_dir({"STATE_DIRECTORY": "/var/lib/ahrsd", "XDG_STATE_HOME": "/x"}).as_posix() == "/var/lib/ahrsd"


def test_command_line_overrides(tmp_path):
    cfg = load_config(_write(tmp_path, GOOD))
    cfg2 = apply_overrides(cfg, devices=["vn100:///dev/ttyUSB0?baud=115200", "aux=sim://?rate=100&seed=3"],
                           state_dir=str(tmp_path), zenoh_listen=["tcp/127.0.0.1:7001"], rerun="save:/tmp/x.rrd",
                           log_level="WARNING", commands_enabled=False)
    assert [d.name for d in cfg2.devices] == ["imu0", "aux"]
    assert cfg2.devices[1].url == "sim://?rate=100&seed=3"
    assert cfg2.state_dir == tmp_path and cfg2.log_level == "warning" and not cfg2.commands.enabled
    assert cfg2.zenoh.effective()["listen"] == ["tcp/127.0.0.1:7001"]
    assert cfg2.zenoh.effective()["connect"] == ["tcp/127.0.0.1:7998"]
    assert cfg2.rerun.spec == "save:/tmp/x.rrd"
    assert apply_overrides(cfg2, rerun="off").rerun.spec is None
    with pytest.raises(ConfigError, match="--rerun"):
        apply_overrides(cfg, rerun="bogus:1")
    with pytest.raises(ConfigError, match="not a device URL"):
        apply_overrides(cfg, devices=["/dev/ttyUSB0"])
    with pytest.raises(ConfigError, match="twice"):
        apply_overrides(cfg, devices=["a=sim://", "a=sim://?seed=2"])


def test_printed_config_reads_back_to_the_same_effective_config(tmp_path):
    cfg = load_config(_write(tmp_path, GOOD))
    text = config_to_toml(cfg)
    again = parse_config(tomllib.loads(text), text=text)
    assert config_to_dict(again) == config_to_dict(cfg)
    default = load_default_config()
    assert config_to_dict(parse_config(tomllib.loads(config_to_toml(default)))) == config_to_dict(default)


def test_passthrough_file_leaves_unset_keys_to_the_file(tmp_path):
    cfg = parse_config({"zenoh": {"config_file": str(tmp_path / "z.json5")}, "devices": [{"url": "sim://"}]})
    assert cfg.zenoh.effective() == {"mode": None, "listen": None, "connect": None, "scouting": None}
    cfg = parse_config({"zenoh": {"config_file": "z.json5", "scouting": False}, "devices": [{"url": "sim://"}]})
    assert cfg.zenoh.effective()["scouting"] is False


def test_the_example_config_is_valid_and_close_to_the_default():
    from pathlib import Path

    example = Path(__file__).resolve().parents[1] / "ahrs.example.toml"
    cfg = load_config(example, env={"HOME": "/home/x"})
    default = load_default_config(env={"HOME": "/home/x"})
    d1, d2 = config_to_dict(cfg), config_to_dict(default)
    dev = d1["devices"][0]
    assert dev.pop("mounting") == {"yaw_deg": 0.0, "pitch_deg": 0.0, "roll_deg": 0.0}
    assert dev.pop("filter") == {"profile": "default", "online_calibration": True}
    assert d2["devices"][0].pop("filter") == {"profile": "default"}
    assert cfg.devices[0].mounting.is_identity
    assert d1 == d2  # otherwise the example spells out the embedded default


PROFILED = textwrap.dedent(
    """\
    [[devices]]
    name = "wrist"
    url = "sim://"

    [devices.filter]
    profile = "vehicle"
    mag_noise_uT = 3
    accel_lp_order = 1
    mag_delay_s = 0
    """
)


def test_a_filter_profile_with_explicit_keys_over_it(tmp_path):
    from ahrs.profiles import PROFILES
    from ahrs.types import FilterSettings

    cfg = load_config(_write(tmp_path, PROFILED))
    (dev,) = cfg.devices
    assert dev.filter_profile == "vehicle"
    s = dev.filter_settings(dt.date(2026, 1, 1))
    # explicit keys win over the profile; the profile's other values over the defaults
    assert s.mag_noise_uT == 3.0 and s.accel_lp_order == 1 and type(s.accel_lp_order) is int and s.mag_delay_s == 0.0
    hand = PROFILES["vehicle"].overrides
    assert s.accel_lp_tau_s == hand["accel_lp_tau_s"] != FilterSettings().accel_lp_tau_s
    assert s.accel_motion_gain == hand["accel_motion_gain"] != FilterSettings().accel_motion_gain
    assert s.gyro_noise_rad_s_sqrt_hz == FilterSettings().gyro_noise_rad_s_sqrt_hz
    # printed and read back with the profile
    text = config_to_toml(cfg)
    assert 'profile = "vehicle"' in text
    again = parse_config(tomllib.loads(text), text=text)
    assert again.devices[0].filter_settings(dt.date(2026, 1, 1)) == s
    # no filter table: the default profile, the FilterSettings defaults
    plain = parse_config({"devices": [{"url": "sim://"}]})
    assert plain.devices[0].filter_profile == "default"
    assert plain.devices[0].filter_settings(dt.date(2026, 1, 1)) == FilterSettings()


@pytest.mark.parametrize(
    "old, new, key, words",
    [
        ('profile = "vehicle"', 'profile = "pocket"', "profile", "accepted: default, vehicle"),
        ('profile = "vehicle"', 'profile = 2', "profile", "must be a string"),
        ("accel_lp_order = 1", "accel_lp_order = 1.5", "accel_lp_order", "integer"),
        ("accel_lp_order = 1", "accel_lp_order = 3", "accel_lp_order", "1 or 2"),
        ("mag_noise_uT = 3", "mag_noise_uT = 0", "mag_noise_uT", "> 0"),
        ("mag_delay_s = 0", "mag_delay_s = -0.01", "mag_delay_s", ">= 0"),
        ("mag_delay_s = 0", "mag_delay = 0.01", "mag_delay", "unknown filter setting"),
    ],
)
def test_filter_table_errors_name_the_key_and_the_line(tmp_path, old, new, key, words):
    text = PROFILED.replace(old, new, 1)
    line = text.splitlines().index(new) + 1
    p = _write(tmp_path, text)
    with pytest.raises(ConfigError) as ei:
        load_config(p)
    assert str(ei.value).startswith(f"{p}:{line}: key 'devices[0].filter.{key}'"), str(ei.value)
    assert words in str(ei.value)


def test_zero_is_accepted_where_it_means_off_or_default(tmp_path):
    text = PROFILED.replace("mag_delay_s = 0", "mag_delay_s = 0.0\ngyro_scale_noise_sqrt_s = 0.0\naccel_lp_tau_s = 0")
    (dev,) = load_config(_write(tmp_path, text)).devices
    s = dev.filter_settings(dt.date(2026, 1, 1))
    assert s.mag_delay_s == 0.0 and s.gyro_scale_noise_sqrt_s == 0.0 and s.accel_lp_tau_s == 0.0
    assert type(s.accel_lp_tau_s) is float  # an integer given for a float field is held as a float


@pytest.mark.parametrize(
    "table, line, key, words",
    [
        # integers are integers: not 1.5, not 2.0, not true
        ("[devices.filter]\naccel_lp_order = 1.5", 5, "devices[0].filter.accel_lp_order", "must be an integer, got 1.5"),
        ("[devices.filter]\naccel_lp_order = 2.0", 5, "devices[0].filter.accel_lp_order", "must be an integer, got 2.0"),
        ("[devices.filter]\naccel_lp_order = true", 5, "devices[0].filter.accel_lp_order", "must be an integer, got true"),
        ("retry_max_attempts = 2.5", 4, "devices[0].retry_max_attempts", "must be an integer"),
        ("[zenoh]\nqueue_size = 10.0", 5, "zenoh.queue_size", "must be an integer"),
        # booleans are not numbers, numbers are not booleans
        ("[devices.filter]\nmag_noise_uT = true", 5, "devices[0].filter.mag_noise_uT", "must be a number, got true"),
        ("save_interval_s = false", 4, "devices[0].save_interval_s", "must be a number, got false"),
        ("[devices.mounting]\nyaw_deg = true", 5, "devices[0].mounting.yaw_deg", "must be a number"),
        ("[devices.filter]\nonline_calibration = 1", 5, "devices[0].filter.online_calibration", "must be true or false, got 1"),
        ("publish_imu = 0", 4, "devices[0].publish_imu", "must be true or false"),
        # unknown keys, at every level, naming the key
        ("[devices.filter]\nmag_noise = 3", 5, "devices[0].filter.mag_noise", "unknown filter setting"),
        ("[devices.filter]\nlocation = 3", 5, "devices[0].filter.location", "unknown filter setting"),
        ("sample_rate = 3", 4, "devices[0].sample_rate", "unknown key"),
        ("filter_profile = 'vehicle'", 4, "devices[0].filter_profile", "unknown key"),
        ("[devices.mounting]\ngiven_as = 'quat'", 5, "devices[0].mounting.given_as", "unknown key"),
        ("[devices.location]\nlat_deg = 1\nlon_deg = 2\nheight_m = 3", 7, "devices[0].location.height_m", "unknown key"),
        ("[zenoh]\nmodus = 'peer'", 5, "zenoh.modus", "unknown key"),
        # required keys: the line of their table
        ("[devices.location]\nlat_deg = 1", 4, "devices[0].location.lon_deg", "is required"),
    ],
)
def test_types_and_unknown_keys_are_errors_naming_the_key_and_the_line(tmp_path, table, line, key, words):
    text = f'log_level = "info"\n[[devices]]\nurl = "sim://"\n{table}\n'
    p = _write(tmp_path, text)
    with pytest.raises(ConfigError) as ei:
        load_config(p)
    assert ei.value.key == key and ei.value.line == line, (str(ei.value), text)
    assert str(ei.value).startswith(f"{p}:{line}: key '{key}': ") and words in str(ei.value), str(ei.value)


def test_top_level_unknown_and_held_only_keys_are_rejected(tmp_path):
    for text, key, line in [('source = "x"\n[[devices]]\nurl = "sim://"\n', "source", 1),
                            ('logging = "info"\n[[devices]]\nurl = "sim://"\n', "logging", 1),
                            ('[rerun]\nspec = "off"\nid = "x"\n[[devices]]\nurl = "sim://"\n', "rerun.id", 3)]:
        p = _write(tmp_path, text)
        with pytest.raises(ConfigError, match="unknown key") as ei:
            load_config(p)
        assert ei.value.key == key and ei.value.line == line


def test_print_config_parses_back_into_the_same_settings(tmp_path, capsys):
    from service.daemon_cli import main

    for text in (GOOD, PROFILED.replace("mag_delay_s = 0", "mag_delay_s = 0.0\naccel_lp_tau_s = 0")):
        p = _write(tmp_path, text)
        assert main(["--config", str(p), "--print-config"]) == 0
        printed = capsys.readouterr().out
        cfg, again = load_config(p), parse_config(tomllib.loads(printed), text=printed, source=str(p))
        assert again.log_level == cfg.log_level and again.state_dir == cfg.state_dir
        assert again.zenoh.effective() == cfg.zenoh.effective() and again.zenoh.json5 == cfg.zenoh.json5  # printed as in effect
        assert again.rerun == cfg.rerun and again.commands == cfg.commands
        assert len(again.devices) == len(cfg.devices)
        for a, b in zip(again.devices, cfg.devices):
            # the calibration file is printed resolved; everything else is held as it was
            assert dataclasses.replace(a, calibration_file=None) == dataclasses.replace(b, calibration_file=None)
            assert a.calibration_path(again.state_dir) == b.calibration_path(cfg.state_dir)
            assert a.filter_settings(dt.date(2026, 5, 1)) == b.filter_settings(dt.date(2026, 5, 1))
        assert config_to_toml(again).splitlines()[1:] == printed.splitlines()[1:]


def test_the_config_dataclasses_check_themselves():
    """The checks are on the types: built from Python they reject what the file may not hold."""
    from service.config import DeviceConfig, MountingConfig, RerunConfig, ZenohConfig

    assert DeviceConfig(name="a", url="sim://").key_prefix == "ahrs/a"
    assert RerunConfig(spec="off").spec is None
    assert MountingConfig(yaw_deg=90.0).given_as == "euler"
    for make, words in [(lambda: DeviceConfig(name="a", url="sim://", save_interval_s=0.5), "save_interval_s: must be >= 1"),
                        (lambda: DeviceConfig(name="a", url="sim://", filter_overrides=(("mag_noise_uT", 0.0),)),
                         "filter_overrides: mag_noise_uT: must be > 0"),
                        (lambda: DeviceConfig(name="a", url="sim://", retry_delay_s=5.0, retry_max_delay_s=2.0),
                         "retry_max_delay_s: must be >= retry_delay_s"),
                        (lambda: ZenohConfig(listen=("localhost",)), "listen: 'localhost' is not a Zenoh endpoint"),
                        (lambda: ZenohConfig(queue_size=True), "queue_size: must be an integer"),
                        (lambda: MountingConfig(pitch_deg=91.0), "pitch_deg: must be <= 90"),
                        (lambda: RerunConfig(spec="bogus:1"), "spec: 'bogus:1' is not a Rerun spec")]:
        with pytest.raises(ValueError, match=words):
            make()


def _filter_values():
    """Valid values of some FilterSettings fields, as a TOML table would hold them."""
    from hypothesis import strategies as st

    from ahrs.types import FilterSettings

    d = FilterSettings()
    per_field = {}
    for f in dataclasses.fields(FilterSettings):
        v = getattr(d, f.name)
        if f.name in ("location", "mag_delay_s", "field_strength_uT", "uncalibrated_inlier_share"):
            continue
        if isinstance(v, bool):
            per_field[f.name] = st.booleans()
        elif isinstance(v, int):
            per_field[f.name] = st.sampled_from([1, 2])
        else:
            per_field[f.name] = st.floats(0.5, 2.0).map(lambda k, v=v: v * k) | st.integers(1, 5)
    per_field["mag_delay_s"] = st.floats(0.0, 0.05) | st.just(0)
    per_field["field_strength_uT"] = st.floats(20.0, 70.0)
    per_field["uncalibrated_inlier_share"] = st.floats(0.0, 1.0)
    return st.fixed_dictionaries({}, optional=per_field)


def test_any_valid_filter_table_reads_and_prints_back_to_the_same_settings():
    """A [devices.filter] table written by tomli-w gives FilterSettings(**table); printed
    again (--print-config) and read back it gives the same settings."""
    import tomli_w
    from hypothesis import given, settings

    from ahrs.types import FilterSettings

    @settings(max_examples=60, deadline=None)
    @given(_filter_values())
    def check(table):
        text = tomli_w.dumps({"devices": [{"url": "sim://", "filter": table}]})
        cfg = parse_config(tomllib.loads(text), text=text)
        s = cfg.devices[0].filter_settings(dt.date(2026, 1, 1))
        assert s == FilterSettings(**table)
        for k, v in table.items():
            assert type(getattr(s, k)) is (float if type(v) is int and k != "accel_lp_order" else type(v))
        printed = config_to_toml(cfg)
        again = parse_config(tomllib.loads(printed), text=printed)
        assert again.devices[0].filter_settings(dt.date(2026, 1, 1)) == s

    check()


@pytest.mark.parametrize(
    "url,words",
    [
        ("vn200:///dev/ttyUSB0", "unknown device scheme 'vn200'"),
        ("sim://?rat=200", "unknown parameter 'rat'"),
        ("vn100:///dev/ttyUSB0?baud=12345", "bad baud='12345'"),
        ("vn100:///dev/ttyUSB0?rate=33", "bad rate='33'"),
        ("sim://?rate=-200", "bad rate='-200'"),
        ("sim://?scenario=flying", "bad scenario='flying'"),
        ("sim://?hard_iron=1,2", "bad hard_iron='1,2'"),
    ],
)
def test_device_urls_are_checked_with_the_config(tmp_path, url, words):
    """Issue 10, item 3: a typo'd device URL is a configuration error (exit 2, key and
    line) at load and --print-config, not a start-up failure that systemd restarts
    forever."""
    p = _write(tmp_path, f'[[devices]]\nname = "front"\nurl = "{url}"\n')
    with pytest.raises(ConfigError) as ei:
        load_config(p)
    assert ei.value.key.endswith("url")
    assert ei.value.line == 3 and words in str(ei.value)


def test_a_device_url_on_the_command_line_is_checked_too(tmp_path, capsys):
    from service import daemon_cli

    assert daemon_cli.main(["--print-config", "--device", "sim://?rat=200", "--state-dir", str(tmp_path)]) == 2
    assert "unknown parameter 'rat'" in capsys.readouterr().err


@pytest.mark.parametrize("date,ok", [("2001-01-01", False), ("2024-06-01", False), ("2031-01-01", False),
                                     ("2026-12-16", True), ("today", True)])
def test_a_location_date_outside_the_world_magnetic_model_is_refused(tmp_path, date, ok):
    text = (f'[[devices]]\nurl = "sim://"\n[devices.location]\nlat_deg = 48.1\nlon_deg = 11.6\n'
            f'date = {date if date != "today" else chr(34) + "today" + chr(34)}\n')
    p = _write(tmp_path, text)
    if ok:
        assert load_config(p).devices[0].location is not None
        return
    with pytest.raises(ConfigError) as ei:
        load_config(p)
    assert ei.value.line == 6 and "outside the World Magnetic Model" in str(ei.value)

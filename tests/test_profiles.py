"""Named filter profiles (ahrs.profiles): the table, layering, and the single-field checks."""

from __future__ import annotations

import dataclasses
import datetime as dt

import pytest

from ahrs.filter import AhrsFilter
from ahrs.profiles import PROFILES, Profile, check_setting, parse_setting, profile_settings, setting_fields
from ahrs.types import FilterSettings, Location


def test_default_is_the_filtersettings_defaults_and_every_profile_builds_a_filter():
    assert set(PROFILES) >= {"default", "vehicle"}
    assert profile_settings("default") == FilterSettings()
    for p in PROFILES.values():
        assert p.description and "location" not in p.overrides
        s = profile_settings(p.name)
        assert s == dataclasses.replace(FilterSettings(), **p.overrides)
        AhrsFilter(s)  # the filter's own checks accept it


def test_explicit_overrides_win_over_the_profile():
    hand = PROFILES["vehicle"]
    assert hand.overrides  # a profile that changes nothing would be "default"
    field, value = next(iter(hand.overrides.items()))
    loc = Location(48.1, 11.6, 520.0, dt.date(2026, 3, 1))
    s = profile_settings("vehicle", mag_gate_nis=20, location=loc)
    assert s.mag_gate_nis == 20.0 and type(s.mag_gate_nis) is float and s.location == loc
    assert getattr(s, field) == value
    other = not value if isinstance(value, bool) else value * 2
    assert getattr(profile_settings("vehicle", **{field: other}), field) == other


def test_unknown_names_and_fields_are_errors_listing_what_is_accepted():
    with pytest.raises(ValueError, match=r"unknown profile 'pocket' \(accepted: default, vehicle"):
        profile_settings("pocket")
    with pytest.raises(ValueError, match="unknown filter setting 'mag_noise'"):
        profile_settings("default", mag_noise=1.0)
    with pytest.raises(ValueError, match="mag_noise_uT: must be > 0"):
        profile_settings("default", mag_noise_uT=0.0)
    with pytest.raises(ValueError, match="online_calibration: must be true or false"):
        profile_settings("default", online_calibration=1)


def test_a_profile_is_frozen_and_checked_when_made():
    p = Profile("test", "a test", {"mag_noise_uT": 2})
    assert p.overrides["mag_noise_uT"] == 2.0
    with pytest.raises(TypeError):
        p.overrides["mag_noise_uT"] = 3.0  # type: ignore[index]
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.name = "other"  # type: ignore[misc]
    with pytest.raises(ValueError, match="cannot set the location"):
        Profile("x", "x", {"location": Location(0.0, 0.0, 0.0, dt.date(2026, 1, 1))})
    with pytest.raises(ValueError, match="profile 'x': accel_lp_order: must be 1 or 2"):
        Profile("x", "x", {"accel_lp_order": 3})
    with pytest.raises(ValueError, match="identifier"):
        Profile("two words", "x")


def test_single_field_checks_and_text_parsing():
    assert "location" not in setting_fields() and "mag_noise_uT" in setting_fields()
    assert check_setting("accel_lp_order", 1) == 1 and type(check_setting("accel_lp_order", 1)) is int
    assert check_setting("mag_delay_s", 0) == 0.0 and type(check_setting("mag_delay_s", 0)) is float
    assert check_setting("gyro_bias_walk_rad_s2_sqrt_hz", 0.0) == 0.0
    assert check_setting("field_strength_uT", None) is None
    for name, value, words in [("field_strength_uT", 500.0, "<= 200"), ("mag_gate_nis", float("nan"), "finite"),
                               ("mag_noise_uT", None, "not None"), ("mag_noise_uT", True, "a number"),
                               ("accel_lp_order", 1.5, "an integer"), ("accel_lp_order", 2.0, "an integer"),
                               ("accel_lp_order", True, "an integer"), ("online_calibration", 1, "true or false")]:
        with pytest.raises(ValueError, match=words):
            check_setting(name, value)
    assert parse_setting("mag_tilt_coupling=False") == ("mag_tilt_coupling", False)
    assert parse_setting(" accel_lp_order = 2 ") == ("accel_lp_order", 2)
    assert parse_setting("field_strength_uT=null") == ("field_strength_uT", None)
    assert parse_setting("mag_noise_uT=1e1") == ("mag_noise_uT", 10.0)
    for text, words in [("mag_noise_uT", "FIELD=VALUE"), ("=3", "FIELD=VALUE"), ("nope=1", "unknown"),
                        ("location=x", "location cannot"), ("online_calibration=1", "true or false"),
                        ("update_rate_hz=fast", "a number")]:
        with pytest.raises(ValueError, match=words):
            parse_setting(text)


def test_check_setting_is_the_dataclass_check():
    """check_setting (config file, --set) and FilterSettings(...) reject the same values with
    the same message: the check is FilterSettings.__post_init__."""
    for name, value in [("mag_noise_uT", 0.0), ("accel_lp_order", 3), ("mag_delay_s", -0.01),
                        ("uncalibrated_inlier_share", 1.5), ("update_rate_hz", "fast")]:
        with pytest.raises(ValueError) as direct:
            FilterSettings(**{name: value})
        with pytest.raises(ValueError) as checked:
            check_setting(name, value)
        assert str(direct.value) == str(checked.value) and str(direct.value).startswith(f"{name}: ")


def test_zero_is_accepted_where_it_switches_something_off():
    s = FilterSettings(mag_delay_s=0.0, gyro_scale_noise_sqrt_s=0.0, accel_lp_tau_s=0, accel_motion_gain=0.0,
                       hard_iron_walk_uT_sqrt_s=0.0)
    assert s.mag_delay_s == 0.0 and s.gyro_scale_noise_sqrt_s == 0.0
    assert s.accel_lp_tau_s == 0.0 and type(s.accel_lp_tau_s) is float
    assert parse_setting("mag_delay_s=0") == ("mag_delay_s", 0.0)
    assert parse_setting("gyro_scale_noise_sqrt_s=0.0") == ("gyro_scale_noise_sqrt_s", 0.0)
    assert parse_setting("accel_lp_tau_s=0") == ("accel_lp_tau_s", 0.0)


def test_every_field_is_checked_by_the_dataclass():
    """A value of the wrong type in any field is an error naming that field (no field is
    left to the filter to find out)."""
    for f in dataclasses.fields(FilterSettings):
        with pytest.raises(ValueError, match=f"^{f.name}: "):
            FilterSettings(**{f.name: "x"})

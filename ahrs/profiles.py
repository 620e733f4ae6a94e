"""Named filter profiles: tunings of :class:`ahrs.types.FilterSettings` for a kind of device
and motion, chosen by name (``profile = "vehicle"`` in the daemon's ``[devices.filter]``
table, ``ahrs-replay --profile vehicle``).

A profile is a set of overrides of the :class:`FilterSettings` defaults; explicit settings
given with it override the profile in turn::

    settings = profile_settings("vehicle", mag_noise_uT=3.0)

:data:`PROFILES` is the one table of profiles and their values. The single-field checks
used by every boundary that builds settings from text (config file, ``--set``) are here as
well: :func:`check_setting` (type and range of one field, by the checks that
``FilterSettings.__post_init__`` makes) and :func:`parse_setting` (``FIELD=VALUE`` text,
typed from the field's type).
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, Mapping

from ahrs.types import FilterSettings

__all__ = [
    "Profile",
    "PROFILES",
    "DEFAULT_PROFILE",
    "profile_names",
    "get_profile",
    "profile_settings",
    "setting_fields",
    "check_setting",
    "parse_setting",
]

DEFAULT_PROFILE = "default"

# field name -> (type, optional); resolved once from the dataclass's annotations
_HINTS = typing.get_type_hints(FilterSettings)
_FIELDS: dict[str, tuple[type, bool]] = {}
for _f in dataclasses.fields(FilterSettings):
    _t = _HINTS[_f.name]
    _args = typing.get_args(_t)
    if _args and type(None) in _args:
        (_inner,) = [a for a in _args if a is not type(None)]
        _FIELDS[_f.name] = (_inner, True)
    else:
        _FIELDS[_f.name] = (_t, False)
del _f, _t, _args

def setting_fields() -> tuple[str, ...]:
    """The names of the :class:`FilterSettings` fields that can be set from text (all but
    ``location``, which is given as a location)."""
    return tuple(name for name in _FIELDS if name != "location")


def _kind(t: type) -> str:
    return {bool: "true or false", int: "an integer", float: "a number"}.get(t, t.__name__)


def check_setting(name: str, value: Any) -> Any:
    """Check one :class:`FilterSettings` field's value with the dataclass's own checks
    (``FilterSettings.__post_init__``, the other fields at their defaults); returns it
    normalised (an int given for a float field becomes a float). Raises ValueError naming
    the field."""
    if name not in _FIELDS:
        raise ValueError(f"unknown filter setting {name!r} (known: {', '.join(sorted(_FIELDS))})")
    return getattr(FilterSettings(**{name: value}), name)


def parse_setting(text: str) -> tuple[str, Any]:
    """``FIELD=VALUE`` (``--set``) to ``(field, value)``, typed from the field's type:
    ``true``/``false`` for booleans, an integer or a number, ``None`` (or ``none``,
    ``null``) for an optional field. Raises ValueError naming the field or the text."""
    name, sep, raw = text.partition("=")
    name, raw = name.strip(), raw.strip()
    if not sep or not name:
        raise ValueError(f"{text!r}: expected FIELD=VALUE")
    if name == "location":
        raise ValueError("location cannot be set as FIELD=VALUE (give --location LAT,LON,ALT_M and --date)")
    if name not in _FIELDS:
        raise ValueError(f"unknown filter setting {name!r} (known: {', '.join(setting_fields())})")
    t, optional = _FIELDS[name]
    low = raw.lower()
    if low in ("none", "null"):
        if not optional:
            raise ValueError(f"{name}: cannot be None (must be {_kind(t)})")
        return name, None
    if t is bool:
        if low not in ("true", "false"):
            raise ValueError(f"{name}: must be true or false, got {raw!r}")
        return name, low == "true"
    if t is str:
        return name, raw
    if t not in (int, float):
        raise ValueError(f"{name}: cannot be set as text")
    try:
        value: Any = int(raw) if t is int else float(raw)
    except ValueError:
        raise ValueError(f"{name}: must be {_kind(t)}, got {raw!r}") from None
    return name, check_setting(name, value)


@dataclass(frozen=True)
class Profile:
    """A named tuning: overrides of the :class:`FilterSettings` defaults.

    Attributes:
        name: what the user writes (``profile = "vehicle"``).
        description: the kind of device and motion it is for.
        overrides: FilterSettings field -> value (read-only; never ``location``).
    """

    name: str
    description: str
    overrides: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name.isidentifier():
            raise ValueError(f"profile name must be an identifier, got {self.name!r}")
        checked = {}
        for key, value in dict(self.overrides).items():
            if key == "location":
                raise ValueError(f"profile {self.name!r}: a profile cannot set the location")
            try:
                checked[key] = check_setting(key, value)
            except ValueError as e:
                raise ValueError(f"profile {self.name!r}: {e}") from None
        object.__setattr__(self, "overrides", MappingProxyType(checked))

    def settings(self, **overrides: Any) -> FilterSettings:
        """The profile's settings with ``overrides`` (any FilterSettings field) on top."""
        for key in overrides:
            if key not in _FIELDS:
                raise ValueError(f"unknown filter setting {key!r} (known: {', '.join(sorted(_FIELDS))})")
        return FilterSettings(**{**self.overrides, **overrides})


_PROFILE_LIST = (
    Profile(
        "default",
        "the FilterSettings defaults: hand-held, robot or body-worn MEMS IMUs, indoors or out; magnetometer lag "
        "estimated online; sustained linear accelerations of seconds are not expected",
    ),
    Profile(
        "vehicle",
        "ground vehicles and boats: sustained forward and centripetal accelerations lasting seconds, mostly yaw",
        {
            # the specific force is trusted less while its magnitude is off gravity (a
            # turn or a braking lasts longer than the low-pass), one slower low-pass stage
            "accel_motion_gain": 4.0,
            "accel_lp_tau_s": 3.0,
            "accel_lp_order": 1,
        },
    ),
)

PROFILES: Mapping[str, Profile] = MappingProxyType({p.name: p for p in _PROFILE_LIST})


def profile_names() -> tuple[str, ...]:
    return tuple(PROFILES)


def get_profile(name: str) -> Profile:
    """The profile called ``name``; ValueError listing the accepted names otherwise."""
    try:
        return PROFILES[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown profile {name!r} (accepted: {', '.join(PROFILES)})") from None


def profile_settings(name: str, **overrides: Any) -> FilterSettings:
    """The settings of profile ``name`` with ``overrides`` on top.

    Raises ValueError for an unknown profile (listing the accepted names), an unknown
    field or a value of the wrong type or out of range.
    """
    return get_profile(name).settings(**overrides)

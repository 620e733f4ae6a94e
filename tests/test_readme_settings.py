"""The README's configuration tables against the settings dataclasses: every key of the
file has a row, every row is a key, and the documented default is the dataclass's (for the
filter's settings also the accepted values, probed against FilterSettings' own checks)."""

from __future__ import annotations

import dataclasses
import re
import tomllib
from pathlib import Path

import pytest

from ahrs.profiles import setting_fields
from ahrs.types import FilterSettings
from service.config import (
    CommandsConfig,
    DaemonConfig,
    DeviceConfig,
    DeviceRos2Config,
    LocationConfig,
    MountingConfig,
    RerunConfig,
    Ros2Config,
    Ros2QosConfig,
    ZenohConfig,
    config_to_dict,
    parse_config,
)

README = Path(__file__).resolve().parents[1] / "README.md"

# the table prefix of a key -> the dataclass it is a field of (longest first)
PREFIXES = [("devices[].mounting.", MountingConfig), ("devices[].location.", LocationConfig),
            ("devices[].ros2.", DeviceRos2Config), ("devices[].", DeviceConfig), ("zenoh.", ZenohConfig),
            ("rerun.", RerunConfig), ("commands.", CommandsConfig), ("ros2.qos.", Ros2QosConfig),
            ("ros2.", Ros2Config), ("", DaemonConfig)]
TABLES = {DaemonConfig: ("devices", "zenoh", "rerun", "commands", "ros2"),
          DeviceConfig: ("mounting", "location", "ros2"), Ros2Config: ("qos",)}


def _split_row(line: str) -> list[str]:
    """Cells of a markdown row; a '|' inside backticks belongs to its cell."""
    cells, cur, tick = [], "", False
    for ch in line.strip()[1:-1]:
        if ch == "`":
            tick = not tick
        if ch == "|" and not tick:
            cells.append(cur.strip())
            cur = ""
        else:
            cur += ch
    cells.append(cur.strip())
    return cells


def _rows() -> tuple[list[list[str]], list[list[str]]]:
    text = README.read_text(encoding="utf-8")
    section = text[text.index("## Configuration reference (TOML)"):]
    section = section[:section.index("\n## ", 5)]
    tables: list[list[list[str]]] = []
    in_table = False
    for line in section.splitlines():
        if not line.startswith("|"):
            in_table = False
            continue
        cells = _split_row(line)
        if not in_table:
            tables.append([])
            in_table = True
            continue  # the header row
        if not set("".join(cells)) <= set("-: "):
            tables[-1].append(cells)
    assert len(tables) == 2, "expected the configuration table and the filter settings table"
    return tables[0], tables[1]


def _literal(cell: str):
    """The TOML value a default cell spells (between backticks), or None for prose."""
    m = re.fullmatch(r"`([^`]*)`", cell)
    if not m:
        return None
    try:
        return tomllib.loads(f"v = {m.group(1)}")["v"], True
    except tomllib.TOMLDecodeError:
        return None


def _file_keys(cls: type) -> set[str]:
    return {f.name for f in dataclasses.fields(cls) if f.metadata.get("in_file", True)} - set(TABLES.get(cls, ()))


def _field(key: str) -> tuple[type, str]:
    for prefix, cls in PREFIXES:
        if key.startswith(prefix):
            return cls, key[len(prefix):]
    raise AssertionError(key)  # pragma: no cover


def _file_form(v):
    if isinstance(v, tuple):
        return [_file_form(x) for x in v]
    return v


def _in_effect(printed: dict, cls: type, name: str):
    if cls is DaemonConfig:
        return printed.get(name)
    if cls is DeviceConfig:
        return printed["devices"][0].get(name)
    table = {ZenohConfig: "zenoh", RerunConfig: "rerun", CommandsConfig: "commands"}.get(cls)
    return printed[table].get(name) if table else None


def test_every_config_key_has_a_row_with_the_dataclass_default():
    rows, _ = _rows()
    printed = config_to_dict(parse_config({"devices": [{"url": "sim://"}]}, env={"HOME": "/h"}))
    seen: set[tuple[type, str]] = set()
    for key_cell, _type, _unit, default_cell, _meaning in rows:
        key = key_cell.strip("`")
        if key in ("devices[].filter.profile", "devices[].filter.<field>"):
            continue
        cls, name = _field(key)
        assert name in _file_keys(cls), f"README row {key}: not a key of the file ({cls.__name__})"
        seen.add((cls, name))
        f = next(f for f in dataclasses.fields(cls) if f.name == name)
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            assert _literal(default_cell) is None, f"{key}: required or derived, documented as a value"
            continue
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        lit = _literal(default_cell)
        in_effect = _in_effect(printed, cls, name)  # when the key is absent, as --print-config writes it
        if default is None:
            if lit is not None and in_effect is not None:
                assert lit[0] == in_effect, f"{key}: README {default_cell}, in effect {in_effect!r}"
            continue
        assert lit is not None, f"{key}: README gives {default_cell!r}, the dataclass {default!r}"
        expected = dict(default) if name == "json5" else _file_form(default)
        assert lit[0] == expected and type(lit[0]) is type(expected), f"{key}: README {default_cell}, dataclass {default!r}"
    missing = {(cls, n) for _, cls in PREFIXES for n in _file_keys(cls)} - seen
    assert not missing, f"keys without a README row: {sorted(f'{c.__name__}.{n}' for c, n in missing)}"
    assert DeviceConfig.__dataclass_fields__["filter_profile"].default == "default"
    assert any(r[0] == "`devices[].filter.profile`" and r[3] == '`"default"`' for r in rows)


def _accepted(cell: str):
    """``> A``, ``>= A``, ``A...B``, ``1 or 2``, ``true, false``; ``... or none``."""
    optional = cell.endswith(" or none")
    cell = cell.removesuffix(" or none")
    ok, bad = [], []
    if m := re.fullmatch(r">(=?) (\S+)", cell):
        lo = float(m.group(2))
        (ok if m.group(1) else bad).append(lo)
        ok += [lo + 1e-9, lo + 1e6]
        bad.append(lo - 1e-9)
    elif m := re.fullmatch(r"(\S+)\.\.\.(\S+)", cell):
        lo, hi = float(m.group(1)), float(m.group(2))
        ok += [lo, hi, (lo + hi) / 2]
        bad += [lo - 1e-9, hi + 1e-9]
    elif cell == "1 or 2":
        ok, bad = [1, 2], [0, 3, 1.5, 2.0, True]
    elif cell == "true, false":
        ok, bad = [True, False], [0, 1, "true"]
    else:
        raise AssertionError(f"cannot read the accepted values {cell!r}")
    (ok if optional else bad).append(None)
    bad.append("x")
    return ok, bad


def test_every_filter_setting_has_a_row_with_its_default_and_accepted_values():
    _, rows = _rows()
    defaults = FilterSettings()
    names = [r[0].strip("`") for r in rows]
    assert sorted(names) == sorted(setting_fields()), "the filter table and FilterSettings' fields differ"
    assert len(set(names)) == len(names)
    for key_cell, type_cell, default_cell, accepted_cell, _meaning in rows:
        name = key_cell.strip("`")
        default = getattr(defaults, name)
        if default is None:
            assert default_cell.startswith("none"), f"{name}: default None, README {default_cell}"
        else:
            lit = _literal(default_cell)
            assert lit is not None and lit[0] == default and type(lit[0]) is type(default), \
                f"{name}: README {default_cell}, FilterSettings {default!r}"
        assert type_cell == {bool: "bool", int: "int", float: "float"}[type(default) if default is not None else float]
        ok, bad = _accepted(accepted_cell)
        for v in ok:
            FilterSettings(**{name: v})
        for v in bad:
            with pytest.raises(ValueError, match=f"^{name}: "):
                FilterSettings(**{name: v})

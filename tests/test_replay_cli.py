"""ahrs-replay end to end on recordings written by the recording writer: output rows, the
calibration file, settings from a config device, profiles and ``--set``, the sigma columns."""

from __future__ import annotations

import csv
import datetime as dt
import math
import textwrap

import numpy as np
import pytest

from ahrs.profiles import PROFILES
from drivers.sim import SimSettings, simulate
from ahrs.types import FilterSettings
from calib.model import HardSoftIron
from calib.persistence import CalibrationRecord, load_calibration, save_calibration
from drivers.recording import RecordingWriter
from drivers.sample import Sample
from service.replay_cli import OUTPUT_COLUMNS, build_parser, main, resolve_setup


def _write_recording(path, ch, nan_rows=()):
    with open(path, "w", newline="") as f:
        w = RecordingWriter(f)
        for i in range(len(ch.t_s)):
            m = ch.mag_uT[i]
            g = ch.gyro_rad_s[i]
            if i in nan_rows:
                g = np.array([np.nan, 0.0, 0.0])
            w.write(Sample(t_s=float(ch.t_s[i]), gyro_rad_s=g, accel_m_s2=ch.accel_m_s2[i],
                           mag_uT=None if math.isnan(m[0]) else m, temp_C=float(ch.temp_C[i])))


def test_replay_writes_one_row_per_input_row_and_the_calibration(tmp_path, capsys):
    ch = simulate(SimSettings(scenario="tumble", seed=11, rate_hz=50.0, mag_rate_hz=25.0), 60.0)
    rec = tmp_path / "rec.csv"
    _write_recording(rec, ch, nan_rows={5, 6, 700})
    out = tmp_path / "out.csv"
    cal = tmp_path / "cal.json"
    assert main([str(rec), "-o", str(out), "--calibration-out", str(cal)]) == 0
    rows = list(csv.reader(open(out)))
    assert tuple(rows[0]) == OUTPUT_COLUMNS
    assert len(rows) - 1 == len(ch.t_s)
    last = rows[-1]
    assert 0.0 <= float(last[8]) < 360.0 and int(last[9]) >= 2
    saved = load_calibration(cal)
    assert np.linalg.norm(saved.calibration.b_uT - ch.hard_iron_true_uT[-1]) < 1.0
    err = capsys.readouterr().err
    assert "non-finite cells treated as not sampled: 3" in err
    # start from the saved calibration with learning off: heading right from the start
    out2 = tmp_path / "out2.csv"
    assert main([str(rec), "-o", str(out2), "--calibration-in", str(cal), "--no-online-calibration",
                 "--location", "52.5,13.4,40", "--date", "2026-06-01"]) == 0
    rows2 = list(csv.reader(open(out2)))
    assert len(rows2) == len(rows)


def test_replay_reports_the_bad_line_and_keeps_no_partial_output(tmp_path, capsys):
    rec = tmp_path / "bad.csv"
    rec.write_text("t,gx,gy,gz,ax,ay,az,mx,my,mz\n0,0,0,0,0,0,-9.8,20,0,40\n0.01,0,0,zero,0,0,-9.8,20,0,40\n")
    out = tmp_path / "out.csv"
    assert main([str(rec), "-o", str(out)]) == 2
    assert "bad.csv:3" in capsys.readouterr().err
    assert not out.exists()
    assert main([str(rec), "-o", str(out), "--location", "1,2"]) == 2
    assert main([str(tmp_path / "missing.csv"), "-o", str(out)]) == 2
    bad_cal = tmp_path / "cal.json"
    bad_cal.write_text("{not json")
    assert main([str(rec), "-o", str(out), "--calibration-in", str(bad_cal)]) == 3
    assert "cal.json" in capsys.readouterr().err


# -- settings from a config file, profiles, --set, the sigma columns ------------------------


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    ch = simulate(SimSettings(scenario="tumble", seed=4, rate_hz=50.0), 20.0)
    path = tmp_path_factory.mktemp("rec") / "rec.csv"
    _write_recording(path, ch)
    return path, ch


def _run(recording_path, out, *extra) -> list[list[str]]:
    assert main([str(recording_path), "-o", str(out), *map(str, extra)]) == 0
    with open(out, newline="") as f:
        return list(csv.reader(f))


def _setup(*argv) -> "object":
    return resolve_setup(build_parser().parse_args(["in.csv", "-o", "out.csv", *map(str, argv)]),
                         today=dt.date(2026, 6, 1))


CONFIG = textwrap.dedent(
    """\
    state_dir = "{state}"

    [[devices]]
    name = "wrist"
    url = "sim://"

    [devices.filter]
    profile = "vehicle"
    mag_noise_uT = 3.0

    [devices.location]
    lat_deg = 48.1
    lon_deg = 11.6
    alt_m = 520
    date = "2026-03-01"

    [[devices]]
    name = "mast"
    url = "sim://?seed=2"
    calibration_file = "{mast_cal}"

    [devices.filter]
    online_calibration = false
    """
)


@pytest.fixture()
def config(tmp_path):
    p = tmp_path / "ahrs.toml"
    p.write_text(CONFIG.format(state=tmp_path / "state", mast_cal=tmp_path / "mast.json"))
    return p


def test_config_device_gives_profile_filter_keys_and_location(recording, config, tmp_path, capsys):
    rec, _ = recording
    s = _setup("--config", config).settings
    hand = PROFILES["vehicle"].overrides
    assert s.mag_noise_uT == 3.0  # the device's key over the default 5.0
    assert s.accel_motion_gain == hand["accel_motion_gain"] and s.accel_lp_order == 1
    assert s.location.lat_deg == 48.1 and s.location.date == dt.date(2026, 3, 1)
    assert _setup("--config", config, "--date", "2026-07-04").settings.location.date == dt.date(2026, 7, 4)
    # the replay through the config is the replay with the same settings spelled out
    via_config = _run(rec, tmp_path / "a.csv", "--config", config)
    err = capsys.readouterr().err
    assert "profile vehicle" in err and "device wrist: mag_noise_uT=3.0" in err and "no start calibration" in err
    spelled = _run(rec, tmp_path / "b.csv", "--profile", "vehicle", "--set", "mag_noise_uT=3",
                   "--location", "48.1,11.6,520", "--date", "2026-03-01")
    assert via_config == spelled
    plain = _run(rec, tmp_path / "c.csv")
    assert plain != via_config and len(plain) == len(via_config)


def test_device_name_picks_the_second_device_and_its_calibration(recording, config, tmp_path, capsys):
    rec, ch = recording
    true_cal = ch.true_calibration(0)
    save_calibration(tmp_path / "mast.json", CalibrationRecord(true_cal, field_uT=50.0, source="test"))
    setup = _setup("--config", config, "--device-name", "mast")
    assert setup.device.name == "mast" and setup.settings == FilterSettings(online_calibration=False)
    assert setup.calibration_in == str(tmp_path / "mast.json")
    via_config = _run(rec, tmp_path / "a.csv", "--config", config, "--device-name", "mast")
    assert "mast.json (device mast's calibration file)" in capsys.readouterr().err
    spelled = _run(rec, tmp_path / "b.csv", "--calibration-in", tmp_path / "mast.json", "--no-online-calibration")
    assert via_config == spelled
    # the first device's file sits in the state dir under its name; none there yet
    assert _setup("--config", config).calibration_in is None
    (tmp_path / "state").mkdir()
    save_calibration(tmp_path / "state" / "wrist.calibration.json",
                     CalibrationRecord(HardSoftIron.identity(), source="test"))
    assert _setup("--config", config).calibration_in == str(tmp_path / "state" / "wrist.calibration.json")
    # an explicit --calibration-in wins over the device's file
    ident = tmp_path / "state" / "wrist.calibration.json"
    explicit = _run(rec, tmp_path / "c.csv", "--config", config, "--device-name", "mast", "--calibration-in", ident)
    assert explicit == _run(rec, tmp_path / "d.csv", "--calibration-in", ident, "--no-online-calibration")
    assert explicit != via_config
    assert main([str(rec), "-o", str(tmp_path / "e.csv"), "--config", str(config), "--device-name", "bow"]) == 2
    err = capsys.readouterr().err
    assert "--device-name 'bow': no such device" in err and "(devices: wrist, mast)" in err
    assert main([str(rec), "-o", str(tmp_path / "e.csv"), "--device-name", "mast"]) == 2
    assert "--device-name needs --config" in capsys.readouterr().err


def test_precedence_defaults_profile_config_keys_set(config):
    assert _setup().settings == FilterSettings()
    assert _setup("--profile", "vehicle").settings == PROFILES["vehicle"].settings()
    assert _setup("--config", config).settings.mag_noise_uT == 3.0
    assert _setup("--config", config, "--set", "mag_noise_uT=2").settings.mag_noise_uT == 2.0
    # --profile replaces the device's profile; the device's own keys still apply over it
    s = _setup("--config", config, "--profile", "default").settings
    assert s.mag_noise_uT == 3.0 and s.mag_delay_s is None and s.accel_lp_order == FilterSettings().accel_lp_order == 2
    # the last --set of a field wins; --no-online-calibration over --set
    assert _setup("--set", "mag_noise_uT=2", "--set", "mag_noise_uT=4").settings.mag_noise_uT == 4.0
    s = _setup("--set", "online_calibration=true", "--no-online-calibration").settings
    assert s.online_calibration is False


def test_set_is_typed_from_the_field(recording, tmp_path, capsys):
    s = _setup("--set", "accel_lp_order=2", "--set", "mag_tilt_coupling=false", "--set", "mag_noise_uT=7",
               "--set", "field_strength_uT=48.5").settings
    assert s.accel_lp_order == 2 and type(s.accel_lp_order) is int
    assert s.mag_tilt_coupling is False and s.mag_noise_uT == 7.0 and type(s.mag_noise_uT) is float
    assert s.field_strength_uT == 48.5
    assert _setup("--profile", "vehicle", "--set", "field_strength_uT=None").settings.field_strength_uT is None
    rec, _ = recording
    for item, words in [("mag_noise=1", "unknown filter setting 'mag_noise'"),
                        ("mag_noise_uT", "expected FIELD=VALUE"),
                        ("mag_noise_uT=abc", "mag_noise_uT: must be a number, got 'abc'"),
                        ("mag_noise_uT=-1", "mag_noise_uT: must be > 0"),
                        ("mag_noise_uT=None", "mag_noise_uT: cannot be None"),
                        ("accel_lp_order=1.5", "accel_lp_order: must be an integer"),
                        ("accel_lp_order=3", "accel_lp_order: must be 1 or 2"),
                        ("online_calibration=yes", "online_calibration: must be true or false"),
                        ("location=1,2,3", "location cannot be set")]:
        out = tmp_path / "out.csv"
        assert main([str(rec), "-o", str(out), "--set", item]) == 2, item
        err = capsys.readouterr().err
        assert f"--set {item}: " in err and words in err and "Traceback" not in err, err
        assert not out.exists()
    assert main([str(rec), "-o", str(tmp_path / "out.csv"), "--profile", "pocket"]) == 2
    assert "unknown profile 'pocket' (accepted: default, vehicle)" in capsys.readouterr().err


def test_sigma_columns_positive_finite_and_shrinking(recording, tmp_path):
    _, ch = recording
    rec = tmp_path / "rec.csv"
    with open(rec, "w", newline="") as f:  # no accelerometer in the first 5 rows: no attitude yet
        w = RecordingWriter(f)
        for i in range(len(ch.t_s)):
            w.write(Sample(t_s=float(ch.t_s[i]), gyro_rad_s=ch.gyro_rad_s[i], mag_uT=ch.mag_uT[i],
                           accel_m_s2=None if i < 5 else ch.accel_m_s2[i]))
    rows = _run(rec, tmp_path / "out.csv")
    header, data = rows[0], rows[1:]
    assert tuple(header[-3:]) == ("sigma_n_deg", "sigma_e_deg", "sigma_d_deg")
    i0 = next(i for i, r in enumerate(data) if r[1])
    assert i0 == 5 and all(r[1:] == [""] * (len(header) - 1) for r in data[:i0])
    sig = np.array([[float(x) for x in r[-3:]] for r in data[i0:]])
    assert np.all(np.isfinite(sig)) and np.all(sig > 0)
    # from the initial uncertainty down to a fraction of it once the filter has converged
    late = np.median(sig[len(sig) // 2:], axis=0)
    assert np.all(late < 0.5 * sig[0]), (sig[0], late)
    # tilt within 2 deg; the heading's also carries the allowance for the field's variation
    # (r / cos(dip), r the recent field-norm residual, still a few percent 20 s in)
    assert np.all(late[:2] < 2.0) and late[2] < 5.0, late


def test_bad_config_exits_2_naming_the_line(recording, config, tmp_path, capsys):
    rec, _ = recording
    text = config.read_text().replace('profile = "vehicle"', 'profile = "pocket"')
    config.write_text(text)
    line = text.splitlines().index('profile = "pocket"') + 1
    out = tmp_path / "out.csv"
    assert main([str(rec), "-o", str(out), "--config", str(config)]) == 2
    err = capsys.readouterr().err
    assert f"{config}:{line}: key 'devices[0].filter.profile': unknown profile 'pocket'" in err, err
    assert "Traceback" not in err and not out.exists()
    config.write_text("[[devices]\nurl = 'sim://'\n")
    assert main([str(rec), "-o", str(out), "--config", str(config)]) == 2
    assert "invalid TOML" in capsys.readouterr().err
    assert main([str(rec), "-o", str(out), "--config", str(tmp_path / "none.toml")]) == 2
    assert "cannot read config file" in capsys.readouterr().err


# -- bad input gets exit 2 and one line naming file:line, never a traceback (issue 10) --
_HEADER = "t,gx,gy,gz,ax,ay,az,mx,my,mz,temp\n"
_ROW = "{t},0.01,0,0,0,0,-9.81,20,0,45,25\n"


def _rows(n: int, t0: float = 0.0) -> str:
    return "".join(_ROW.format(t=t0 + 0.01 * i) for i in range(n))


def _expect_exit_2(tmp_path, capsys, data: bytes, *words, name: str = "in.csv"):
    inp = tmp_path / name
    inp.write_bytes(data)
    out = tmp_path / "out.csv"
    assert main([str(inp), "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    for w in words:
        assert w in last, last
    assert not out.exists()
    return last


def test_bytes_that_are_not_utf8_name_the_line(tmp_path, capsys):
    data = (_HEADER + _rows(5)).encode() + "0.05,0.01,0,0,0,0,-9.81,20,0,45,25\xb0\n".encode("latin-1")
    _expect_exit_2(tmp_path, capsys, data, "in.csv:7", "not UTF-8")
    _expect_exit_2(tmp_path, capsys, bytes(range(256)) * 4, "in.csv:1")  # binary junk: its header is refused
    _expect_exit_2(tmp_path, capsys, b"\xff\xfe" + bytes(range(256)) * 4, "in.csv:1", "not UTF-8")


def test_a_huge_cell_or_line_is_refused_unread(tmp_path, capsys):
    _expect_exit_2(tmp_path, capsys, (_HEADER + _rows(3) + "0.03," + "1" * 200_000 + "\n").encode(),
                   "in.csv:5", "longer than")
    # a 20 MB line without a line end: refused after 64 KiB, not read into memory whole
    _expect_exit_2(tmp_path, capsys, (_HEADER + _rows(3)).encode() + b"9" * 20_000_000, "in.csv:5", "longer than")


def test_a_stray_quote_duplicate_column_or_no_sensor_triple(tmp_path, capsys):
    _expect_exit_2(tmp_path, capsys, (_HEADER + _rows(3) + '0.03,"0.01,0,0,0,0,-9.81,20,0,45,25\n' + _rows(3, 0.04)).encode(),
                   "in.csv")
    _expect_exit_2(tmp_path, capsys, ("t,gx,gy,gz,ax,ay,az,mx,my,mz,t\n" + "0,0,0,0,0,0,-9.81,20,0,45,5\n").encode(),
                   "in.csv:1", "'t' appears twice")
    _expect_exit_2(tmp_path, capsys, ("t,gx,gy,ax,ay,mx,my\n" + "0,0,0,0,0,20,0\n").encode(),
                   "in.csv:1", "no complete sensor triple")


def test_a_utf8_byte_order_mark_is_accepted(tmp_path, capsys):
    inp = tmp_path / "bom.csv"
    inp.write_bytes(b"\xef\xbb\xbf" + (_HEADER + _rows(50)).encode())
    out = tmp_path / "out.csv"
    assert main([str(inp), "-o", str(out)]) == 0
    assert len(out.read_text().splitlines()) == 51


def test_absurd_readings_are_screened_as_a_live_device_screens_them(tmp_path, capsys):
    """Every sensor at 1e30 (or a gyro of 1e6 rad/s) used to give exit 0 and invented
    attitudes, or a LinAlgError: the replay applies the drivers' sanity limits."""
    inp = tmp_path / "in.csv"
    bad = "".join(f"{1 + 0.01 * i},1e30,1e30,1e30,1e30,1e30,1e30,1e30,1e30,1e30,25\n" for i in range(20))
    huge = "".join(f"{2 + 0.01 * i},1e6,0,0,0,0,-9.81,20,0,45,25\n" for i in range(20))
    inp.write_text(_HEADER + _rows(100) + bad + huge + _rows(100, 3.0))
    out = tmp_path / "out.csv"
    assert main([str(inp), "-o", str(out)]) == 0
    err = capsys.readouterr().err
    assert "absurd readings treated as not sampled: 80" in err
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == 240
    for r in rows:
        assert all(math.isfinite(float(r[k])) for k in ("qw", "qx", "qy", "qz"))


def test_outputs_are_checked_before_anything_is_written(tmp_path, capsys):
    inp = tmp_path / "in.csv"
    inp.write_text(_HEADER + _rows(50))
    before = inp.read_bytes()
    assert main([str(inp), "-o", str(inp)]) == 2
    assert "is the input file" in capsys.readouterr().err and inp.read_bytes() == before
    out = tmp_path / "out.csv"
    assert main([str(inp), "-o", str(out), "--calibration-out", str(tmp_path / "missing" / "cal.json")]) == 2
    assert "does not exist" in capsys.readouterr().err and not out.exists()
    assert main([str(inp), "-o", str(out), "--location", "48.1,11.6,500", "--date", "1990-01-01"]) == 2
    err = capsys.readouterr().err
    assert "outside the World Magnetic Model" in err and "Traceback" not in err and not out.exists()


@pytest.mark.slow
def test_replay_learns_the_hard_iron_slope_and_saves_it_as_a_temperature_model(tmp_path, capsys):
    """Issue 11 item 4 through the CLI: a recording whose temperature rises 5 -> 45 C while
    its hard iron moves 0.3, -0.2, 0.4 uT/C; ahrs-replay hands the filter each sample's
    temperature and --calibration-out carries the learned slope (b at 25 C, then c1)."""
    ch = simulate(SimSettings(scenario="tumble", seed=5, rate_hz=50.0, temp_start_C=5.0, temp_ramp_C_per_s=0.1,
                              hard_iron_tempco_uT_per_C=(0.3, -0.2, 0.4)), 400.0)
    rec = tmp_path / "ramp.csv"
    _write_recording(rec, ch)
    cal = tmp_path / "cal.json"
    assert main([str(rec), "-o", str(tmp_path / "out.csv"), "--calibration-out", str(cal)]) == 0
    saved = load_calibration(cal)
    tm = saved.temperature_model
    assert tm is not None and tm.range_C is not None and tm.range_C[0] < 6.0 and tm.range_C[1] > 44.0
    np.testing.assert_allclose(tm.coeffs[9:12, 1], [0.3, -0.2, 0.4], atol=0.03)
    b25_true = ch.hard_iron_true_uT[-1] - np.array([0.3, -0.2, 0.4]) * (ch.temp_C[-1] - 25.0)
    assert np.linalg.norm(saved.calibration.b_uT - b25_true) < 0.5
    mag = saved.mag_model
    assert np.linalg.norm(mag.at(float(ch.temp_C[-1])).b_uT - ch.hard_iron_true_uT[-1]) < 0.5

"""VN-100 ASCII parser and checksums: the official example, every sentence type, bad bytes, fuzz."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ahrs.quat import quat_to_euler_deg
from drivers.checksum import append_checksum, crc16, crc16_bytewise, xor8
from drivers.sample import Sample
from drivers.vn100_ascii import (
    MAX_SENTENCE_BYTES,
    ParseError,
    VnResponse,
    cmd_read_register,
    cmd_write_register,
    cmd_write_settings,
    format_vnimu,
    format_vnmar,
    format_vnqmr,
    format_vnymr,
    parse_sentence,
)

# The example of the VN-100 user manual (VNYMR register / async output).
OFFICIAL = (
    b"$VNYMR,+100.949,-007.330,+000.715,-00.0049,-00.2449,+00.5397,-01.258,-00.100,-09.701,"
    b"-00.000018,+00.001122,-00.000551*69"
)


def test_official_example_values_and_units():
    s = parse_sentence(OFFICIAL + b"\r\n", t_s=12.5)
    assert isinstance(s, Sample)
    assert s.t_s == 12.5 and not s.device_time and s.source == "VNYMR"
    # Gauss x 100 -> uT
    np.testing.assert_allclose(s.mag_uT, [-0.49, -24.49, 53.97])
    # specific force in FRD, already: the sensor is nearly level, z reads about -g
    np.testing.assert_allclose(s.accel_m_s2, [-1.258, -0.100, -9.701])
    np.testing.assert_allclose(s.gyro_rad_s, [-0.000018, 0.001122, -0.000551])
    # the attitude comes back as a body-to-NED quaternion with the same yaw/pitch/roll
    yaw, pitch, roll = quat_to_euler_deg(s.quat_device)
    assert (yaw, pitch, roll) == pytest.approx((100.949, -7.330, 0.715), abs=1e-9)
    assert np.linalg.norm(s.quat_device) == pytest.approx(1.0)
    assert s.temp_C is None and s.pressure_kPa is None


def test_official_example_checksum_is_the_xor_of_the_body():
    assert xor8(OFFICIAL[1:-3]) == 0x69


@pytest.mark.parametrize("pos", range(1, len(OFFICIAL)))
def test_any_flipped_character_is_rejected(pos):
    line = bytearray(OFFICIAL)
    line[pos] ^= 0x01  # one bit: '0' <-> '1', '+' <-> '*', ',' <-> '-', ...
    with pytest.raises(ParseError) as e:
        parse_sentence(bytes(line))
    assert e.value.reason in ("checksum", "malformed", "unknown")


def test_unchecked_checksum_and_lowercase_hex():
    body = OFFICIAL[: OFFICIAL.rfind(b"*")]
    assert isinstance(parse_sentence(body + b"*XX"), Sample)
    assert isinstance(parse_sentence(body + b"*69".lower()), Sample)
    with pytest.raises(ParseError) as e:
        parse_sentence(body + b"*68")
    assert e.value.reason == "checksum"


def test_crc16_variant():
    body = OFFICIAL[1 : OFFICIAL.rfind(b"*")]
    line = b"$" + body + b"*%04X" % crc16(body)
    s = parse_sentence(line)
    assert isinstance(s, Sample)
    np.testing.assert_allclose(s.accel_m_s2, [-1.258, -0.100, -9.701])
    bad = line[:-1] + (b"0" if line[-1:] != b"0" else b"1")
    with pytest.raises(ParseError) as e:
        parse_sentence(bad)
    assert e.value.reason == "checksum"
    assert isinstance(parse_sentence(b"$" + body + b"*XXXX"), Sample)


def test_crc16_is_ccitt_as_vectornav_computes_it():
    assert crc16(b"123456789") == 0x31C3  # CRC-16/XMODEM catalogue check value
    for n in (0, 1, 2, 7, 64, 300):
        data = os.urandom(n)
        assert crc16(data) == crc16_bytewise(data)
    # a packet with its CRC appended big-endian checks to zero
    data = os.urandom(40)
    assert crc16(data + crc16(data).to_bytes(2, "big")) == 0


def test_every_data_sentence_round_trips_through_the_formatters():
    mag, acc, gyr = np.array([20.0, -5.0, 44.0]), np.array([0.1, -0.2, -9.8]), np.array([0.01, -0.02, 0.3])
    s = parse_sentence(format_vnimu(mag, acc, gyr, 31.5, 98.765))
    assert s.source == "VNIMU"
    np.testing.assert_allclose(s.mag_uT, mag, atol=0.01)
    np.testing.assert_allclose(s.accel_m_s2, acc, atol=1e-3)
    np.testing.assert_allclose(s.gyro_rad_s, gyr, atol=1e-6)
    assert s.temp_C == pytest.approx(31.5) and s.pressure_kPa == pytest.approx(98.765)
    assert s.quat_device is None

    q = np.array([0.9, 0.1, -0.3, 0.2])
    q /= np.linalg.norm(q)
    s = parse_sentence(format_vnqmr(q, mag, acc, gyr, checksum="16"))
    assert s.source == "VNQMR"
    np.testing.assert_allclose(s.quat_device, q, atol=1e-6)  # x,y,z,w on the wire -> w,x,y,z
    np.testing.assert_allclose(s.mag_uT, mag, atol=0.01)

    s = parse_sentence(format_vnmar(mag, acc, gyr))
    assert s.source == "VNMAR" and s.quat_device is None
    np.testing.assert_allclose(s.gyro_rad_s, gyr, atol=1e-6)

    s = parse_sentence(format_vnymr((-170.0, 12.5, -45.0), mag, acc, gyr))
    assert quat_to_euler_deg(s.quat_device) == pytest.approx((-170.0, 12.5, -45.0), abs=1e-9)


def test_vnqmr_manual_example_is_body_to_ned():
    # Register 9 example of the manual (x, y, z, w): roll about -2 deg, yaw about +6.5 deg
    line = append_checksum("VNQMR,-0.017057,-0.000767,+0.056534,+0.998255,+1.0,+0.0,+0.0,+0.0,+0.0,-9.8,+0.0,+0.0,+0.0")
    s = parse_sentence(line)
    yaw, pitch, roll = quat_to_euler_deg(s.quat_device)
    assert yaw == pytest.approx(6.5, abs=0.2) and roll == pytest.approx(-2.0, abs=0.1)


def test_responses_and_errors():
    r = parse_sentence(append_checksum("VNRRG,23,+1.000000,+0.0,+0.0,+0.0,+1.0,+0.0,+0.0,+0.0,+1.0,+0.1,-0.05,+0.03"))
    assert isinstance(r, VnResponse) and r.kind == "RRG" and r.register == 23 and len(r.values) == 12
    r = parse_sentence(append_checksum("VNWRG,06,19"))
    assert (r.kind, r.register, r.values) == ("WRG", 6, ("19",))
    r = parse_sentence(append_checksum("VNWNV"))
    assert r.kind == "WNV" and r.register is None
    for text, code in (("VNERR,03", 3), ("VNERR,0C", 12), ("VNERR,12", 12), ("VNERR,8", 8)):
        r = parse_sentence(append_checksum(text))
        assert r.kind == "ERR" and r.error_code == code
    assert parse_sentence(append_checksum("VNERR,03")).error_name == "invalid checksum"


def test_commands_carry_valid_checksums():
    for cmd in (cmd_read_register(6), cmd_write_register(7, ["200"], checksum="16"), cmd_write_settings()):
        assert cmd.endswith(b"\r\n")
        r = parse_sentence(cmd)  # the parser accepts our own commands as well-formed sentences
        assert isinstance(r, VnResponse)
    # examples printed in the VN-100 user manual
    assert cmd_write_register(6, ["0"]) == b"$VNWRG,06,0*6C\r\n"
    for text in ("$VNRRG,06,0*69", "$VNRRG,44,1,2,5*69", "$VNRRG,23,1,0,0,0,1,0,0,0,1,0,0,0*73",
                 "$VNRRG,17,+1.0647,-0.2498,+3.0628*66"):
        assert isinstance(parse_sentence(text.encode()), VnResponse)


@pytest.mark.parametrize(
    "line,reason",
    [
        (b"", "malformed"),
        (b"VNYMR,1,2,3*00", "malformed"),  # no '$'
        (OFFICIAL[:-3], "malformed"),  # no checksum field
        (OFFICIAL[:60], "malformed"),  # truncated
        (OFFICIAL[:-2] + b"6", "malformed"),  # 1 hex digit
        (OFFICIAL[:-2] + b"G9", "malformed"),  # not hex
        (b"$VNYMR," + b"1," * 200 + b"1*00", "overlong"),
        (OFFICIAL.replace(b"+100.949", b"+100.9\xe9\x49"), "non_ascii"),
        (OFFICIAL.replace(b"+100.949", b"+100.9\x0049"), "non_ascii"),
        (append_checksum("GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,")[:-2], "unknown"),
        (append_checksum("VNYPR,+100.949,-007.330,+000.715"), "unknown"),
        (append_checksum("VNYMR,1,2,3"), "malformed"),  # field count
        (append_checksum("VNIMU,1,2,3,4,5,6,7,8,9,10,abc"), "malformed"),
        (append_checksum("VNIMU,1,2,3,4,5,6,7,8,9,10, 11"), "malformed"),
        (append_checksum("VNIMU,1,2,3,4,5,6,7,8,9,10,1_1"), "malformed"),
        (append_checksum("VNIMU,1,2,3,4,5,6,7,8,9,10,"), "malformed"),
        (append_checksum("VNIMU,0.2,0,0.4,0,0,-9.8,0,0,nan,25,100"), "nonfinite"),
        (append_checksum("VNIMU,0.2,0,0.4,0,0,-9.8,0,0,inf,25,100"), "nonfinite"),
        # finite fields whose sum overflows, and inf - inf: a parse error, never an
        # OverflowError/ValueError out of the parser (issue 10, item 2)
        (append_checksum("VNIMU,+1e308,+1e308,0.4,0,0,-9.8,0,0,0,25,100"), "absurd"),
        (append_checksum("VNIMU,0.2,0,0.4,0,0,-9.8,+1e308,+1e308,+1e308,25,100"), "absurd"),
        (append_checksum("VNIMU,0.2,0,0.4,0,0,-9.8,0,0,0,25,+1e308"), "absurd"),  # pressure
        (append_checksum("VNIMU,0.2,0,0.4,0,0,-9.8,0,0,0,25,+1e8"), None),  # odd but within every limit
        (append_checksum("VNIMU,0.2,0,0.4,0,0,-9.8,inf,-inf,0,25,100"), "nonfinite"),
        (append_checksum("VNYMR,+1e308,-1e308,0,0.2,0,0.4,0,0,-9.8,0,0,0"), "absurd"),  # a yaw of 1e308
        (append_checksum("VNIMU,0.2,0,0.4,0,0,-9.8,0,0,0,+1e308,100"), "absurd"),  # temperature
        (append_checksum("VNIMU,0.2,0,0.4,0,0,-9.8,60,0,0,25,100"), "absurd"),  # |gyro| > 50 rad/s
        (append_checksum("VNIMU,0.2,0,0.4,0,0,-250,0,0,0,25,100"), "absurd"),  # |accel| > 200 m/s^2
        (append_checksum("VNIMU,25,0,0.4,0,0,-9.8,0,0,0,25,100"), "absurd"),  # 2500 uT
        (append_checksum("VNERR,zz"), "malformed"),
        (append_checksum("VNRRG,xx,1"), "malformed"),
    ],
)
def test_bad_lines_raise_parse_error_with_reason(line, reason):
    if reason is None:  # accepted: finite and within the limits where limits apply
        assert isinstance(parse_sentence(line), Sample)
        return
    with pytest.raises(ParseError) as e:
        parse_sentence(line)
    assert e.value.reason == reason


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=300))
def test_fuzz_random_bytes_only_ever_raise_parse_error(data):
    try:
        r = parse_sentence(data)
    except ParseError as e:
        assert e.reason in ("checksum", "malformed", "overlong", "non_ascii", "unknown", "nonfinite", "absurd")
        return
    assert isinstance(r, (Sample, VnResponse))


@settings(max_examples=200, deadline=None)
@given(st.lists(st.sampled_from(list(b"0123456789+-.,eE*XnaifVNYMRIU$ ")), max_size=160), st.booleans())
def test_fuzz_sentence_like_text(chars, with_checksum):
    body = "VNIMU," + bytes(chars).decode()
    line = append_checksum(body) if with_checksum else ("$" + body).encode()
    try:
        r = parse_sentence(line)
    except ParseError:
        return
    if isinstance(r, Sample):  # whatever passes is finite and sane
        for v in (r.gyro_rad_s, r.accel_m_s2, r.mag_uT):
            assert np.all(np.isfinite(v))
        assert np.linalg.norm(r.gyro_rad_s) <= 50 and np.linalg.norm(r.mag_uT) <= 2000
        assert math.isfinite(r.temp_C)


def _framer(start):
    from drivers.base import Counters
    from drivers.framing import LineFramer

    c = Counters(("drops_overlong",))  # the one counter a framer uses
    return LineFramer(MAX_SENTENCE_BYTES, c, start=start), c


@pytest.mark.parametrize("chunk", [1, 7, 64, 4096])
def test_junk_without_a_line_end_does_not_swallow_the_next_sentence(chunk):
    """Noise longer than a sentence, with no LF, followed at once by a valid sentence: the
    framer cuts the noise back to the sentence's '$' (issue 10, item 2: it used to
    discard up to the next LF, losing the sentence)."""
    good = OFFICIAL + b"\r\n"
    stream = b"#" * 300 + good + b"\x01" * 1000 + good + good + b"garbage" * 100 + good
    fr, c = _framer(b"$")
    lines = []
    for i in range(0, len(stream), chunk):
        lines += fr.feed(stream[i:i + chunk])
    kept = [ln[ln.rfind(b"$"):] for ln in lines if b"$" in ln]
    assert kept.count(OFFICIAL) == 4
    assert c.get("drops_overlong") >= 1
    # without a start byte (CSV), an overlong line is still dropped whole up to its LF
    fr, c = _framer(None)
    lines = []
    for i in range(0, len(stream), chunk):
        lines += fr.feed(stream[i:i + chunk])
    assert sum(ln.endswith(OFFICIAL) for ln in lines) < 4 and c.get("drops_overlong") >= 1


def test_the_framer_buffer_stays_bounded_under_endless_noise():
    fr, c = _framer(b"$")
    for _ in range(1000):
        assert fr.feed(b"$" + b"x" * 100) == []
        assert len(fr._buf) <= MAX_SENTENCE_BYTES
    assert c.get("drops_overlong") > 0


def test_one_overflowing_sentence_loses_none_of_the_good_ones_read_with_it():
    """Through a real vn100:loop:// device: a valid-checksum $VNIMU with +1e308 (or inf)
    among good sentences in one write is one counted drop; the good ones all arrive and
    nothing is an internal error (issue 10, item 2). Junk without a line end before a
    sentence costs no sentence either."""
    import time

    from drivers import open_device

    good = format_vnimu([20, -5, 40], [0, 0, -9.8], [0.01, 0, 0], 25.0, 101.3)
    bad = [append_checksum("VNIMU,+1e308,+1e308,0.4,0,0,-9.8,0,0,0,25,100"),
           append_checksum("VNIMU,0.2,0,0.4,0,0,-9.8,inf,-inf,0,25,100")]
    dev = open_device("vn100:loop://")
    try:
        dev.send(good * 10 + bad[0] + good * 10 + bad[1] + good * 10 + b"#" * 600 + good)
        got = []
        end = time.monotonic() + 5.0
        while len(got) < 31 and time.monotonic() < end:
            got += dev.read(0.1)
        st = dev.stats
    finally:
        dev.close()
    assert len(got) == 31 and all(s.source == "VNIMU" for s in got)
    assert st["drops_absurd"] == 1 and st["drops_nonfinite"] == 1
    assert st["internal_errors"] == 0

"""VN-100 binary decoder: packets from our encoder decoded back, skipping, CRC, resync, fuzz."""

from __future__ import annotations

import random
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.checksum import append_checksum, crc16
from drivers.vn100_binary import FIELDS, BinaryDecoder, encode_packet, field_key, packet_length


def _imu_packet(t_ns=1_000_000_000, mag_g=(0.2, 0.01, 0.45), acc=(0.1, 0.2, -9.8), gyr=(0.01, 0.02, 0.03),
                temp=25.5, pres=101.3, quat_xyzw=None):
    f = {
        field_key("common", "TimeStartup"): (t_ns,),
        field_key("imu", "UncompMag"): mag_g,
        field_key("imu", "UncompAccel"): acc,
        field_key("imu", "UncompGyro"): gyr,
        field_key("imu", "Temp"): (temp,),
        field_key("imu", "Pres"): (pres,),
    }
    if quat_xyzw is not None:
        f[field_key("attitude", "Quaternion")] = quat_xyzw
    return encode_packet(f)


def test_header_layout_matches_the_manual():
    p = _imu_packet()
    # sync, groups = common|imu (0x05), common fields 0x0001, imu fields 0x003E (LE), ...
    assert p[:6] == bytes([0xFA, 0x05, 0x01, 0x00, 0x3E, 0x00])
    assert len(p) == 6 + 8 + 12 * 3 + 4 + 4 + 2 == packet_length(p)
    assert crc16(p[1:]) == 0  # CRC over everything after the sync byte, big-endian at the end
    assert struct.unpack(">H", p[-2:])[0] == crc16(p[1:-2])


def test_decode_round_trip_units_and_device_time():
    d = BinaryDecoder()
    q = np.array([0.1, -0.2, 0.3, 0.9])
    q /= np.linalg.norm(q)
    (s,) = d.feed(_imu_packet(t_ns=2_500_000_000, quat_xyzw=tuple(q)))
    assert s.device_time and s.t_s == pytest.approx(2.5) and s.source == "VNBIN"
    np.testing.assert_allclose(s.mag_uT, [20.0, 1.0, 45.0], rtol=1e-6)  # Gauss x 100
    np.testing.assert_allclose(s.accel_m_s2, [0.1, 0.2, -9.8], rtol=1e-6)
    np.testing.assert_allclose(s.gyro_rad_s, [0.01, 0.02, 0.03], rtol=1e-6)
    assert s.temp_C == pytest.approx(25.5) and s.pressure_kPa == pytest.approx(101.3, rel=1e-6)
    np.testing.assert_allclose(s.quat_device, [q[3], q[0], q[1], q[2]], rtol=1e-6)  # -> [w, x, y, z]
    assert d.counters.get("packets") == 1 and d.counters.get("resync_bytes") == 0


def test_prefers_uncompensated_over_compensated():
    f = {
        field_key("imu", "UncompMag"): (0.1, 0.2, 0.3),
        field_key("imu", "Mag"): (0.4, 0.5, 0.6),
        field_key("imu", "UncompGyro"): (0.01, 0.0, 0.0),
        field_key("imu", "AngularRate"): (0.02, 0.0, 0.0),
        field_key("common", "MagPres"): (0.7, 0.8, 0.9, 30.0, 99.0),
    }
    (s,) = BinaryDecoder().feed(encode_packet(f), t_arrival=5.0)
    np.testing.assert_allclose(s.mag_uT, [10, 20, 30], rtol=1e-6)
    np.testing.assert_allclose(s.gyro_rad_s, [0.01, 0, 0], rtol=1e-6)
    assert s.temp_C == pytest.approx(30.0)  # from MagPres: the IMU group has no Temp here
    assert not s.device_time and s.t_s == 5.0  # no TimeStartup: host arrival time
    # compensated only -> used
    (s,) = BinaryDecoder().feed(encode_packet({field_key("common", "MagPres"): (0.7, 0.8, 0.9, 30.0, 99.0),
                                               field_key("common", "Imu"): (0.1, 0.2, -9.7, 0.3, 0.2, 0.1)}), 1.0)
    np.testing.assert_allclose(s.mag_uT, [70, 80, 90], rtol=1e-6)
    np.testing.assert_allclose(s.accel_m_s2, [0.1, 0.2, -9.7], rtol=1e-6)  # Imu = accel, then gyro
    np.testing.assert_allclose(s.gyro_rad_s, [0.3, 0.2, 0.1], rtol=1e-6)


def test_fields_of_known_size_are_skipped_and_every_table_size_delimits():
    rng = random.Random(3)
    accel = field_key("imu", "UncompAccel")
    n_skipped = 0
    for g, table in FIELDS.items():
        for b, (name, size, fmt) in table.items():
            if fmt is not None:
                continue  # decoded fields are tested above
            raw = bytes(rng.randrange(256) for _ in range(size))
            p = encode_packet({(g, b): raw, accel: (0.0, 0.0, -9.8)})
            assert packet_length(p) == len(p)
            d = BinaryDecoder()
            (s,) = d.feed(p + p, 0.0)[:1]
            assert s.accel_m_s2[2] == pytest.approx(-9.8, rel=1e-6), name
            assert d.counters.get("packets") == 2 and d.counters.get("resync_bytes") == 0, name
            n_skipped += 1
    assert n_skipped > 50


def test_unknown_field_size_drops_packet_counted_and_resyncs():
    good = _imu_packet()
    # group common with field bit 15 set (an extension word announcing fields 15..29)
    body = bytes([0x01]) + struct.pack("<HH", 0x8000, 0x0001) + bytes(8)
    unknown = bytes([0xFA]) + body + struct.pack(">H", crc16(body))
    d = BinaryDecoder()
    out = d.feed(unknown + good)
    assert len(out) == 1 and d.counters.get("drops_unknown") == 1


def test_crc_failure_counted_and_next_packet_found():
    a, b = _imu_packet(t_ns=1), _imu_packet(t_ns=2)
    bad = bytearray(a)
    bad[20] ^= 0xFF
    d = BinaryDecoder()
    out = d.feed(bytes(bad) + b)
    assert [s.t_s for s in out] == [pytest.approx(2e-9)]
    assert d.counters.get("crc_failures") == 1


def test_resync_in_a_stream_mixed_with_nmea_text_and_noise():
    nmea = [append_checksum("GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"),
            append_checksum("GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,230394,003.1,W"),
            append_checksum("VNWRG,75,1,4,05,0001,003E")]
    rng = random.Random(7)
    stream, expect = bytearray(), []
    for k in range(200):
        stream += bytes(rng.randrange(256) for _ in range(rng.randrange(0, 12)))  # noise, may hold 0xFA
        stream += nmea[k % 3]
        stream += _imu_packet(t_ns=(k + 1) * 5_000_000)
        expect.append((k + 1) * 5e-3)
    texts = []
    d = BinaryDecoder(on_text=texts.append)
    out = []
    pos = 0
    while pos < len(stream):  # arbitrary chunking
        n = rng.randrange(1, 97)
        out += d.feed(bytes(stream[pos : pos + n]), 0.0)
        pos += n
    assert [s.t_s for s in out] == pytest.approx(expect)
    assert sum(t.startswith(b"$GPGGA") for t in texts) >= 60  # noise may break a few lines
    assert any(t.startswith(b"$VNWRG,75") for t in texts)
    assert d.counters.get("resync_bytes") > 0


def test_absurd_and_nonfinite_values_dropped_with_reason():
    d = BinaryDecoder()
    out = d.feed(_imu_packet(gyr=(60.0, 0.0, 0.0)) + _imu_packet(acc=(float("nan"), 0.0, 0.0)) + _imu_packet())
    assert len(out) == 1
    assert d.counters.get("drops_absurd") == 1 and d.counters.get("drops_nonfinite") == 1


def test_byte_by_byte_feeding():
    p = _imu_packet(t_ns=7)
    d = BinaryDecoder()
    out = []
    for i in range(len(p)):
        out += d.feed(p[i : i + 1], 0.0)
    assert len(out) == 1 and out[0].t_s == pytest.approx(7e-9)


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=600), st.integers(1, 64))
def test_fuzz_random_bytes_never_raise(data, chunk):
    d = BinaryDecoder(on_text=lambda line: None)
    for i in range(0, len(data), chunk):
        for s in d.feed(data[i : i + chunk], 0.0):
            for v in (s.gyro_rad_s, s.accel_m_s2, s.mag_uT):
                assert v is None or np.all(np.isfinite(v))


@settings(max_examples=100, deadline=None)
@given(st.lists(st.binary(max_size=40).filter(lambda b: 0xFA not in b), min_size=1, max_size=8))
def test_fuzz_packets_between_noise_all_recovered(noises):
    stream = b"".join(n + _imu_packet(t_ns=i + 1) for i, n in enumerate(noises))
    out = BinaryDecoder(on_text=lambda line: None).feed(stream, 0.0)
    assert [round(s.t_s * 1e9) for s in out] == list(range(1, len(noises) + 1))


def _fields(s):
    return (s.t_s, s.device_time, None if s.gyro_rad_s is None else s.gyro_rad_s.tolist(),
            None if s.accel_m_s2 is None else s.accel_m_s2.tolist(), None if s.mag_uT is None else s.mag_uT.tolist(),
            s.temp_C, s.pressure_kPa, None if s.quat_device is None else s.quat_device.tolist())


def test_a_repeated_header_decodes_as_a_fresh_one_and_a_new_layout_is_noticed():
    """The decoder parses a stream's header once and decodes later packets of the same
    layout with one struct; every packet, of alternating layouts and a field without a
    format (TimeGps: skipped), fed in random chunks, decodes as a fresh decoder does it."""
    rng = random.Random(3)
    layouts = [
        lambda k: _imu_packet(t_ns=1_000_000 * k, gyr=(0.01 * k, 0.0, -0.02), temp=20.0 + k),
        lambda k: _imu_packet(t_ns=1_000_000 * k, quat_xyzw=(0.0, 0.0, 0.0, 1.0), pres=90.0 + k),
        lambda k: encode_packet({field_key("common", "TimeStartup"): (1_000_000 * k,),
                                 field_key("common", "TimeGps"): bytes(8),
                                 field_key("common", "MagPres"): (0.1, 0.2, 0.3, 25.0 + k, 99.0)}),
    ]
    packets = [layouts[0](k) for k in range(5)] + [layouts[rng.randrange(3)](k) for k in range(5, 60)]
    expected = [_fields(BinaryDecoder().feed(p, t_arrival=1.0)[0]) for p in packets]
    stream = b"".join(packets)
    dec = BinaryDecoder()
    got, i = [], 0
    while i < len(stream):
        j = i + rng.randint(1, 90)
        got += [_fields(s) for s in dec.feed(stream[i:j], t_arrival=1.0)]
        i = j
    assert got == expected
    assert dec.counters.get("packets") == len(packets) and dec.counters.get("resync_bytes") == 0


def _field_values(key):
    """Random-ish values for a field with a format (some absurd or non-finite)."""
    _, size, fmt = FIELDS[key[0]][key[1]]
    n = len(struct.unpack(fmt, bytes(size)))
    if fmt == "<Q":
        return (random.randrange(0, 1 << 50),)
    pick = [0.3, -1.5, 9.81, 25.0, 60.0, 3e4, float("nan"), float("inf")]
    return tuple(random.choice(pick) if random.random() < 0.15 else random.uniform(-10, 10) for _ in range(n))


def _same_sample(a, b):
    for name in ("t_s", "temp_C", "pressure_kPa", "device_time", "source"):
        va, vb = getattr(a, name), getattr(b, name)
        assert (va is None and vb is None) or va == vb or (va != va and vb != vb), name
    for name in ("gyro_rad_s", "accel_m_s2", "mag_uT", "quat_device"):
        va, vb = getattr(a, name), getattr(b, name)
        assert (va is None) == (vb is None), name
        if va is not None:
            np.testing.assert_array_equal(va, vb, err_msg=name)  # bit for bit (NaN equal to NaN)


def test_the_plan_decoder_gives_the_field_decoders_sample_and_verdict():
    """BinaryDecoder decodes a payload through its header's plan (each reading where the
    plan says, the screen on the unpacked floats); the reference is _sample of the fields'
    values, screened by check_values: the same sample bit for bit, or the same ParseError,
    for random selections of the fields that carry readings and random values (some absurd,
    some NaN or infinite)."""
    from drivers.base import ParseError
    from drivers.vn100_binary import _plan

    random.seed(13)
    readable = [(g, b) for g, t in FIELDS.items() for b, (_, _, f) in t.items() if f is not None and g != 6]
    skipped = [(g, b) for g, t in FIELDS.items() for b, (_, _, f) in t.items() if f is None and b <= 14 and g < 3]
    verdicts = {"sample": 0, "error": 0}
    for _ in range(400):
        keys = sorted(set(random.sample(readable, random.randint(1, 6)) + random.sample(skipped, random.randint(0, 2))))
        fields = {k: (_field_values(k) if FIELDS[k[0]][k[1]][2] is not None else bytes(FIELDS[k[0]][k[1]][1]))
                  for k in keys}
        packet = encode_packet(fields)
        plan = _plan(keys)
        dec = BinaryDecoder()
        off = packet_length(packet) - 2 - sum(FIELDS[g][b][1] for g, b in keys)
        flat = plan.struct.unpack_from(packet, off)
        ref_exc = got_exc = ref = got = None
        try:
            ref = dec._sample({key: flat[a:b] for key, a, b in plan.slices}, 7.5)
        except ParseError as e:
            ref_exc = (e.reason, e.detail)
        try:
            got = dec._decode_plan(plan, bytearray(packet), off, 7.5)
        except ParseError as e:
            got_exc = (e.reason, e.detail)
        assert got_exc == ref_exc, keys
        if ref is not None:
            _same_sample(got, ref)
            verdicts["sample"] += 1
        else:
            verdicts["error"] += 1
    assert verdicts["sample"] > 50 and verdicts["error"] > 50, verdicts

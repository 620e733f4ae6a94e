"""VectorNav binary output: a pure incremental decoder and an encoder.

Packet layout (VN-100 user manual UM001, "Binary output protocol")::

    0xFA | groups (1 byte, bit 7 = another group byte follows)
         | one 16-bit little-endian field word per selected group (bit 15 = another word)
         | payload: the selected fields, group by group, field bit by field bit, little-endian
         | CRC-16 (CCITT, poly 0x1021, init 0) over everything after 0xFA, big-endian

The decoder needs no configuration: the header says which fields follow, and the
published field-size table (:data:`FIELDS`) gives the payload length.  Fields whose
meaning we use are decoded, others of known size are skipped; a packet selecting a field
of unknown size cannot be delimited and is dropped (``drops_unknown``).

Resynchronisation: the decoder scans for 0xFA (and for ``$`` ASCII lines, which VectorNav
devices send as replies to commands even in binary mode, and which other talkers such as
a GPS on the same logger send as NMEA).  A candidate packet whose CRC fails is counted
(``crc_failures``) and the scan resumes one byte after its sync byte, so a stray 0xFA in
noise costs at most one false start.

Which readings go into the :class:`~drivers.sample.Sample`: uncompensated IMU data when
present (UncompGyro / UncompAccel / UncompMag of the IMU group, or the Common group's Imu
field), else the compensated ones (our filter estimates gyro bias and calibrates the
magnetometer itself).  Time: TimeStartup (ns since power-up) when present, else the host
arrival time given to :meth:`BinaryDecoder.feed`.  Units: Gauss x 100 -> uT; the rest is
already in project units (rad/s, m/s^2, deg C, kPa).  Quaternions are sent x, y, z, w
(scalar last) and reordered to [w, x, y, z].
"""

from __future__ import annotations

import logging
import math
import re
import struct
import time
from typing import Callable, NamedTuple

import numpy as np

from ahrs.quat import euler_deg_to_quat
from drivers.base import BASE_COUNTERS, DEFAULT_LIMITS, Counters, Drops, ParseError, RateLimitedLog, SanityLimits, check_values
from drivers.checksum import crc16
from drivers.sample import Sample
from drivers.units import GAUSS_TO_UT

__all__ = [
    "SYNC",
    "GROUPS",
    "FIELDS",
    "BinaryDecoder",
    "encode_packet",
    "packet_length",
    "BINARY_OUTPUTS",
    "IMU_RATE_HZ",
]

log = logging.getLogger(__name__)

SYNC = 0xFA
IMU_RATE_HZ = 800  # the VN-100's internal IMU rate; binary output rate = 800 / divisor

GROUPS: dict[int, str] = {0: "common", 1: "time", 2: "imu", 3: "gps", 4: "attitude", 5: "ins", 6: "gps2"}

# (group bit, field bit) -> (name, size in bytes, struct format or None if we skip it).
# Sizes from the VectorNav binary output field tables (UM001 and the VectorNav
# programming library).  GPS fields 12+ differ between firmware generations: left out
# (unknown size -> packet dropped, counted).
_GPS = {
    0: ("UTC", 8, None), 1: ("Tow", 8, None), 2: ("Week", 2, None), 3: ("NumSats", 1, None),
    4: ("Fix", 1, None), 5: ("PosLla", 24, None), 6: ("PosEcef", 24, None), 7: ("VelNed", 12, None),
    8: ("VelEcef", 12, None), 9: ("PosU", 12, None), 10: ("VelU", 4, None), 11: ("TimeU", 4, None),
}  # fmt: skip
FIELDS: dict[int, dict[int, tuple[str, int, str | None]]] = {
    0: {  # common
        0: ("TimeStartup", 8, "<Q"), 1: ("TimeGps", 8, None), 2: ("TimeSyncIn", 8, None),
        3: ("YawPitchRoll", 12, "<3f"), 4: ("Quaternion", 16, "<4f"), 5: ("AngularRate", 12, "<3f"),
        6: ("Position", 24, None), 7: ("Velocity", 12, None), 8: ("Accel", 12, "<3f"),
        9: ("Imu", 24, "<6f"), 10: ("MagPres", 20, "<5f"), 11: ("DeltaThetaVel", 28, None),
        12: ("InsStatus", 2, None), 13: ("SyncInCnt", 4, None), 14: ("TimeGpsPps", 8, None),
    },
    1: {  # time
        0: ("TimeStartup", 8, "<Q"), 1: ("TimeGps", 8, None), 2: ("GpsTow", 8, None),
        3: ("GpsWeek", 2, None), 4: ("TimeSyncIn", 8, None), 5: ("TimeGpsPps", 8, None),
        6: ("TimeUTC", 8, None), 7: ("SyncInCnt", 4, None), 8: ("SyncOutCnt", 4, None),
        9: ("TimeStatus", 1, None),
    },
    2: {  # imu
        0: ("ImuStatus", 2, None), 1: ("UncompMag", 12, "<3f"), 2: ("UncompAccel", 12, "<3f"),
        3: ("UncompGyro", 12, "<3f"), 4: ("Temp", 4, "<f"), 5: ("Pres", 4, "<f"),
        6: ("DeltaTheta", 16, None), 7: ("DeltaVel", 12, None), 8: ("Mag", 12, "<3f"),
        9: ("Accel", 12, "<3f"), 10: ("AngularRate", 12, "<3f"), 11: ("SensSat", 2, None),
        12: ("Raw", 40, None),
    },
    3: _GPS,
    4: {  # attitude
        0: ("VpeStatus", 2, None), 1: ("YawPitchRoll", 12, "<3f"), 2: ("Quaternion", 16, "<4f"),
        3: ("DCM", 36, None), 4: ("MagNed", 12, None), 5: ("AccelNed", 12, None),
        6: ("LinearAccelBody", 12, None), 7: ("LinearAccelNed", 12, None), 8: ("YprU", 12, None),
        9: ("Attitude9", 12, None), 10: ("Attitude10", 28, None), 11: ("Attitude11", 24, None),
    },
    5: {  # ins
        0: ("InsStatus", 2, None), 1: ("PosLla", 24, None), 2: ("PosEcef", 24, None),
        3: ("VelBody", 12, None), 4: ("VelNed", 12, None), 5: ("VelEcef", 12, None),
        6: ("MagEcef", 12, None), 7: ("AccelEcef", 12, None), 8: ("LinearAccelEcef", 12, None),
        9: ("PosU", 4, None), 10: ("VelU", 4, None), 11: ("Ins11", 68, None), 12: ("Ins12", 64, None),
    },
    6: _GPS,
}  # fmt: skip
_BY_NAME: dict[tuple[str, str], tuple[int, int]] = {
    (GROUPS[g], name): (g, bit) for g, table in FIELDS.items() for bit, (name, _, _) in table.items()
}

# Presets for the binary output register 75 (used by ``output=`` of vn100+binary URLs and by
# the fake device): group -> field bits.
BINARY_OUTPUTS: dict[str, dict[int, tuple[int, ...]]] = {
    # TimeStartup; uncompensated mag, accel, gyro; temperature; pressure
    "imu": {0: (0,), 2: (1, 2, 3, 4, 5)},
    # the same plus the device's attitude quaternion
    "imu_quat": {0: (0,), 2: (1, 2, 3, 4, 5), 4: (2,)},
}

_MAX_TEXT = 258  # '$' line plus CR LF
_SCAN = re.compile(rb"[\xfa$]")
_PRINTABLE_CRLF = bytes(range(0x20, 0x7F)) + b"\r\n"


class _Unknown(Exception):
    pass


def _header(buf: bytearray | bytes, k: int) -> tuple[int, list[tuple[int, int]]] | None:
    """Parse the header at ``buf[k]`` (the sync byte).

    Returns ``(payload_offset, [(group, field_bit), ...])`` in payload order, ``None`` if
    more bytes are needed; raises ``_Unknown`` for fields of unknown size, ``ValueError``
    for a header that cannot be a packet.
    """
    n = len(buf)
    i = k + 1
    groups: list[int] = []
    gbase = 0
    while True:
        if i >= n:
            return None
        g = buf[i]
        i += 1
        for bit in range(7):
            if g >> bit & 1:
                groups.append(gbase + bit)
        if not g & 0x80:
            break
        gbase += 7
        if gbase > 21:
            raise ValueError("too many group extension bytes")
    if not groups:
        raise ValueError("no group selected")
    selected: list[tuple[int, int]] = []
    for group in groups:
        fbase = 0
        while True:
            if i + 2 > n:
                return None
            w = buf[i] | buf[i + 1] << 8
            i += 2
            for bit in range(15):
                if w >> bit & 1:
                    selected.append((group, fbase + bit))
            if not w & 0x8000:
                break
            fbase += 15
            if fbase > 45:
                raise ValueError("too many field extension words")
    for group, bit in selected:
        table = FIELDS.get(group)
        if table is None or bit not in table:
            raise _Unknown(f"group {group} field {bit}")
    return i, selected


class _Pick(NamedTuple):
    """Where each reading of a :class:`Sample` sits in a plan's values (the first field
    present in the order of :meth:`BinaryDecoder._sample`): ``(start, stop)`` of a
    vector, the index of a scalar, or None when no selected field carries it."""

    t_ns: int | None
    gyro: tuple[int, int] | None
    accel: tuple[int, int] | None
    mag: tuple[int, int] | None
    temp: int | None
    pres: int | None
    quat_xyzw: tuple[int, int] | None
    ypr: tuple[int, int] | None


class _Plan(NamedTuple):
    """How to decode the payload of one header: one struct over every field (fields
    without a format skipped as pad bytes), each field's slice of its values, and where
    each reading is (:class:`_Pick`)."""

    struct: struct.Struct
    slices: tuple[tuple[tuple[int, int], int, int], ...]
    pick: _Pick


def _pick(slices: tuple[tuple[tuple[int, int], int, int], ...]) -> _Pick:
    at = {key: a for key, a, _ in slices}

    def vec(*cands: tuple[tuple[int, int], int, int]) -> tuple[int, int] | None:
        for key, lo, hi in cands:
            if key in at:
                return at[key] + lo, at[key] + hi
        return None

    def one(*cands: tuple[tuple[int, int], int]) -> int | None:
        for key, i in cands:
            if key in at:
                return at[key] + i
        return None

    # the same preferences as BinaryDecoder._sample: uncompensated first
    return _Pick(
        t_ns=one(((0, 0), 0), ((1, 0), 0)),
        gyro=vec(((2, 3), 0, 3), ((0, 9), 3, 6), ((2, 10), 0, 3), ((0, 5), 0, 3)),
        accel=vec(((2, 2), 0, 3), ((0, 9), 0, 3), ((2, 9), 0, 3), ((0, 8), 0, 3)),
        mag=vec(((2, 1), 0, 3), ((2, 8), 0, 3), ((0, 10), 0, 3)),
        temp=one(((2, 4), 0), ((0, 10), 3)),
        pres=one(((2, 5), 0), ((0, 10), 4)),
        quat_xyzw=vec(((4, 2), 0, 4), ((0, 4), 0, 4)),
        ypr=vec(((4, 1), 0, 3), ((0, 3), 0, 3)),
    )


def _plan(selected: list[tuple[int, int]]) -> _Plan:
    fmt, slices, at = "<", [], 0
    for g, b in selected:
        _, size, f = FIELDS[g][b]
        if f is None:
            fmt += f"{size}x"
            continue
        body = f.lstrip("<=!>@")
        k = struct.calcsize("<" + body)
        if k != size:  # a format that does not fill its field: pad the rest
            body += f"{size - k}x"
        n_vals = len(struct.unpack_from("<" + body, bytes(size)))
        fmt += body
        slices.append(((g, b), at, at + n_vals))
        at += n_vals
    sl = tuple(slices)
    return _Plan(struct.Struct(fmt), sl, _pick(sl))


def packet_length(buf: bytes, k: int = 0) -> int | None:
    """Total length of the packet starting at ``buf[k]`` (None: header incomplete)."""
    h = _header(buf, k)
    if h is None:
        return None
    off, selected = h
    return off - k + sum(FIELDS[g][b][1] for g, b in selected) + 2


class BinaryDecoder:
    """Incremental decoder: ``feed(bytes)`` returns the samples of every complete packet.

    Counters (in ``counters``, a :class:`~drivers.base.Counters`): ``packets``,
    ``crc_failures``, ``resync_bytes`` (bytes outside any packet or text line),
    ``drops_unknown``, ``drops_nonfinite``, ``drops_absurd``, ``text_lines``,
    ``drops_overlong`` (a ``$`` line without end).

    Args:
        on_text: called with each ``$...\\n`` ASCII line found between packets.
        counters: where to count (a new :class:`Counters` of :data:`BASE_COUNTERS` and
            :attr:`COUNTERS` if None); it must declare those names.
        limits: sanity limits for readings.
        drops: the drop helper (a new one on ``counters`` if None).
    """

    COUNTERS: tuple[str, ...] = ("packets", "resync_bytes", "text_lines")  # besides BASE_COUNTERS

    def __init__(
        self,
        on_text: Callable[[bytes], None] | None = None,
        counters: Counters | None = None,
        limits: SanityLimits = DEFAULT_LIMITS,
        drops: Drops | None = None,
    ) -> None:
        self._buf = bytearray()
        # the last header whose packet passed its CRC: (its bytes after the sync byte,
        # payload offset from the sync byte, payload size, decode plan)
        self._hdr: tuple[bytes, int, int, _Plan] | None = None
        self._on_text = on_text
        self.counters = counters if counters is not None else Counters((*BASE_COUNTERS, *self.COUNTERS))
        self._limits = limits
        self._lims = (limits.max_gyro_rad_s, limits.max_accel_m_s2, limits.max_mag_uT, limits.min_temp_C,
                      limits.max_temp_C)
        self._rlog = drops.log if drops is not None else RateLimitedLog(log)
        self._drops = drops if drops is not None else Drops(self.counters, self._rlog, "vn100-binary")

    def reset(self) -> None:
        """Forget buffered bytes (after a reconnect)."""
        self._buf.clear()
        self._hdr = None

    def feed(self, data: bytes, t_arrival: float | None = None) -> list[Sample]:
        """Add bytes; return the samples of the packets completed by them.

        ``t_arrival`` (host monotonic time, s) stamps packets without TimeStartup; when
        None, ``time.monotonic()`` is read once if needed.
        """
        c = self.counters
        buf = self._buf
        buf += data
        out: list[Sample] = []
        i = 0
        n = len(buf)
        skipped = 0
        packets = 0  # counted once per feed (a lock each)
        while i < n:
            m = _SCAN.search(buf, i)
            if m is None:
                skipped += n - i
                i = n
                break
            k = m.start()
            skipped += k - i
            i = k
            if buf[k] == 0x24:  # '$'
                end = min(n, k + _MAX_TEXT)
                nl = buf.find(b"\n", k, end)
                fa = buf.find(b"\xfa", k, nl if nl >= 0 else end)
                if fa >= 0:  # a packet starts inside: the line is broken
                    skipped += fa - k
                    i = fa
                    continue
                if nl >= 0:
                    line = bytes(buf[k : nl + 1])
                    i = nl + 1
                    if line.translate(None, _PRINTABLE_CRLF):
                        skipped += len(line)
                        continue
                    c.inc("text_lines")
                    if self._on_text is not None:
                        self._on_text(line)
                    continue
                if n - k >= _MAX_TEXT:
                    self._drops.drop("overlong", f"'$' line without an end in {_MAX_TEXT} bytes")
                    skipped += 1
                    i = k + 1
                    continue
                break  # wait for the rest of the line
            # sync byte: a stream repeats one header; its layout is parsed once
            hc = self._hdr
            if hc is None or buf[k + 1 : k + 1 + len(hc[0])] != hc[0]:
                try:
                    h = _header(buf, k)
                except _Unknown as e:
                    self._drops.drop("unknown", f"binary packet with a field of unknown size ({e})",
                                     bytes(buf[k : k + 16]))
                    skipped += 1
                    i = k + 1
                    continue
                except ValueError:
                    skipped += 1
                    i = k + 1
                    continue
                if h is None:
                    break
                off, selected = h
                hc = (bytes(buf[k + 1 : off]), off - k, sum(FIELDS[g][b][1] for g, b in selected), _plan(selected))
            _, rel_off, size, plan = hc
            total = rel_off + size + 2
            if n - k < total:
                break
            if crc16(memoryview(buf)[k + 1 : k + total]) != 0:
                c.inc("crc_failures")
                self._rlog.warning("crc", "binary packet CRC failure, resynchronising: %r",
                                   bytes(buf[k : k + min(total, 24)]))
                skipped += 1
                i = k + 1
                continue
            self._hdr = hc  # a header is kept once a packet of it has passed its CRC
            packets += 1
            try:
                if t_arrival is None:
                    t_arrival = time.monotonic()
                out.append(self._decode_plan(plan, buf, k + rel_off, t_arrival))
            except ParseError as e:
                self._drops.parse_error(e, bytes(buf[k : k + total]))
            i = k + total
        if packets:
            c.inc("packets", packets)
        if skipped:
            c.inc("resync_bytes", skipped)
        del buf[:i]
        return out

    def _decode_plan(self, plan: "_Plan", buf: bytearray, off: int, t_arrival: float) -> Sample:
        """The sample of a payload at ``buf[off]``: one ``unpack_from`` of the header's plan,
        each reading taken where the plan says (:class:`_Pick`); the same sample as
        :meth:`_sample` of the fields' values. The sanity screen is done on the unpacked
        floats; a reading it does not pass goes through :func:`check_values` for the verdict."""
        flat = plan.struct.unpack_from(buf, off)
        p = plan.pick
        lim_g, lim_a, lim_m, t_lo, t_hi = self._lims
        ok = True
        gyro = accel = mag = quat = None
        if p.gyro is not None:
            v = flat[p.gyro[0]:p.gyro[1]]
            ok = math.hypot(*v) <= lim_g
            gyro = np.array(v, dtype=float)
        if p.accel is not None:
            v = flat[p.accel[0]:p.accel[1]]
            ok = ok and math.hypot(*v) <= lim_a
            accel = np.array(v, dtype=float)
        if p.mag is not None:
            v = flat[p.mag[0]:p.mag[1]]
            v = (v[0] * GAUSS_TO_UT, v[1] * GAUSS_TO_UT, v[2] * GAUSS_TO_UT)
            ok = ok and math.hypot(*v) <= lim_m
            mag = np.array(v, dtype=float)
        temp = None if p.temp is None else float(flat[p.temp])
        if temp is not None:
            ok = ok and t_lo <= temp <= t_hi
        pres = None if p.pres is None else float(flat[p.pres])
        if pres is not None:
            ok = ok and math.isfinite(pres)
        if p.quat_xyzw is not None:
            x, y, z, w = flat[p.quat_xyzw[0]:p.quat_xyzw[1]]
            quat = np.array([w, x, y, z], dtype=float)
            ok = ok and math.isfinite(w + x + y + z)
        elif p.ypr is not None:
            ypr = flat[p.ypr[0]:p.ypr[1]]
            if all(math.isfinite(a) for a in ypr):
                quat = euler_deg_to_quat(*ypr)
        t_ns = None if p.t_ns is None else flat[p.t_ns]
        s = Sample(
            t_s=t_ns * 1e-9 if t_ns is not None else t_arrival,
            gyro_rad_s=gyro,
            accel_m_s2=accel,
            mag_uT=mag,
            temp_C=temp,
            pressure_kPa=pres,
            device_time=t_ns is not None,
            source="VNBIN",
            quat_device=quat,
        )
        if not ok:
            check_values(s, self._limits)
        return s

    def _sample(self, vals: dict[tuple[int, int], tuple], t_arrival: float) -> Sample:
        t_ns = vals.get((0, 0)) or vals.get((1, 0))
        imu_c = vals.get((0, 9))  # common Imu: uncompensated accel, gyro
        magpres = vals.get((0, 10))  # common MagPres: compensated mag, temp, pres
        gyro = vals.get((2, 3)) or (imu_c[3:6] if imu_c else None) or vals.get((2, 10)) or vals.get((0, 5))
        accel = vals.get((2, 2)) or (imu_c[0:3] if imu_c else None) or vals.get((2, 9)) or vals.get((0, 8))
        mag = vals.get((2, 1)) or vals.get((2, 8)) or (magpres[0:3] if magpres else None)
        temp = vals.get((2, 4))
        temp = temp[0] if temp else (magpres[3] if magpres else None)
        pres = vals.get((2, 5))
        pres = pres[0] if pres else (magpres[4] if magpres else None)
        q = vals.get((4, 2)) or vals.get((0, 4))
        ypr = vals.get((4, 1)) or vals.get((0, 3))
        if q is not None:
            quat = np.array([q[3], q[0], q[1], q[2]], dtype=float)
        elif ypr is not None and all(math.isfinite(x) for x in ypr):
            quat = euler_deg_to_quat(*ypr)
        else:
            quat = None
        s = Sample(
            t_s=t_ns[0] * 1e-9 if t_ns else t_arrival,
            gyro_rad_s=None if gyro is None else np.array(gyro, dtype=float),
            accel_m_s2=None if accel is None else np.array(accel, dtype=float),
            mag_uT=None if mag is None else np.array(mag, dtype=float) * GAUSS_TO_UT,
            temp_C=None if temp is None else float(temp),
            pressure_kPa=None if pres is None else float(pres),
            device_time=bool(t_ns),
            source="VNBIN",
            quat_device=quat,
        )
        check_values(s, self._limits)
        return s


# -- encoder (the fake device and the tests) ---------------------------------------------
def encode_packet(fields: dict[tuple[int, int], object]) -> bytes:
    """Build a binary packet.

    Args:
        fields: ``{(group bit, field bit): value}``; the value is a tuple of numbers for a
            field with a known format (e.g. ``(t_ns,)`` for TimeStartup, ``(x, y, z)`` for
            UncompMag in Gauss, ``(x, y, z, w)`` for a quaternion) or ``bytes`` of the
            field's size for any field of known size.
    """
    if not fields:
        raise ValueError("a packet needs at least one field")
    by_group: dict[int, list[int]] = {}
    for g, b in fields:
        if g not in FIELDS or b not in FIELDS[g]:
            raise ValueError(f"no such field: group {g} field {b}")
        if b > 14 or g > 6:
            raise ValueError("extension words/bytes are not supported by the encoder")
        by_group.setdefault(g, []).append(b)
    groups = sorted(by_group)
    head = bytearray([SYNC, sum(1 << g for g in groups)])
    payload = bytearray()
    for g in groups:
        bits = sorted(by_group[g])
        head += struct.pack("<H", sum(1 << b for b in bits))
        for b in bits:
            _, size, fmt = FIELDS[g][b]
            v = fields[(g, b)]
            if isinstance(v, (bytes, bytearray)):
                if len(v) != size:
                    raise ValueError(f"field {FIELDS[g][b][0]} needs {size} bytes, got {len(v)}")
                payload += v
            else:
                if fmt is None:
                    raise ValueError(f"field {FIELDS[g][b][0]} has no known format: pass {size} raw bytes")
                payload += struct.pack(fmt, *v)  # type: ignore[misc]
    body = bytes(head[1:] + payload)
    return bytes([SYNC]) + body + struct.pack(">H", crc16(body))


def field_key(group: str, name: str) -> tuple[int, int]:
    """``(group bit, field bit)`` of a field by names, e.g. ``field_key("imu", "UncompMag")``."""
    try:
        return _BY_NAME[(group, name)]
    except KeyError:
        raise ValueError(f"no field {name!r} in group {group!r}") from None

"""VectorNav VN-100 ASCII protocol: a pure sentence parser and the command builders.

Sentence form (VN-100 user manual UM001, "ASCII protocol")::

    $VNYMR,+100.949,-007.330,+000.715,-00.0049,-00.2449,+00.5397,-01.258,-00.100,-09.701,-00.000018,+00.001122,-00.000551*69\r\n

``$``, a header (``VN`` + 3 letters), comma-separated fields, ``*`` and a checksum: two hex
digits (8-bit XOR) or four (16-bit CRC), see :mod:`drivers.checksum`; ``*XX`` / ``*XXXX``
mean "not checked".

Data sentences (units as the device sends them -> project units):

=======  =====================================================================
VNYMR    yaw, pitch, roll (deg); mag (Gauss); accel (m/s^2); gyro (rad/s)
VNQMR    quaternion x, y, z, w (VectorNav order, scalar LAST); mag; accel; gyro
VNMAR    mag; accel; gyro
VNIMU    uncompensated mag; accel; gyro; temperature (deg C); pressure (kPa)
=======  =====================================================================

Magnetic field: Gauss x 100 -> uT.  Accelerations are already specific force in the
body frame (level and at rest the VN-100 reads about [0, 0, -9.8] m/s^2, as the official
example above shows with -09.701), and the VectorNav body frame is FRD, so no axis or sign
changes are needed.  The VectorNav quaternion rotates body to NED with the scalar last;
it is reordered to the project's [w, x, y, z].  YMR attitude (the ZYX yaw/pitch/roll of
the body with respect to NED) is converted to the same quaternion.

Responses to commands (``$VNRRG``, ``$VNWRG``, ``$VNWNV``, ...) and ``$VNERR,<code>``
come back as :class:`VnResponse`.  Anything else raises :class:`ParseError` whose
``reason`` names the drop counter.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from ahrs.quat import euler_deg_to_quat
from drivers.base import DEFAULT_LIMITS, ParseError, SanityLimits, check_values
from drivers.checksum import append_checksum, crc16, xor8
from drivers.sample import Sample
from drivers.units import GAUSS_TO_UT

__all__ = [
    "ParseError",
    "VnResponse",
    "parse_sentence",
    "verify_checksum",
    "MAX_SENTENCE_BYTES",
    "DATA_SENTENCES",
    "ASYNC_OUTPUT_TYPES",
    "ASCII_RATES_HZ",
    "BAUD_RATES",
    "VN_ERRORS",
    "cmd_read_register",
    "cmd_write_register",
    "cmd_write_settings",
    "format_vnimu",
    "format_vnymr",
    "format_vnqmr",
    "format_vnmar",
    "xor8",
    "crc16",
]

# The VN-100's serial input buffer holds 256 characters; its sentences are shorter.
MAX_SENTENCE_BYTES = 256

# Async data output type register (6): value -> header (VN-100 user manual, register 6).
ASYNC_OUTPUT_TYPES: dict[str, int] = {"off": 0, "qmr": 8, "mar": 13, "ymr": 14, "imu": 19}
# Baud rates of the serial port register (5).
BAUD_RATES: tuple[int, ...] = (9600, 19200, 38400, 57600, 115200, 128000, 230400, 460800, 921600)
# Async data output frequency register (7): the accepted values, Hz.
ASCII_RATES_HZ: tuple[int, ...] = (1, 2, 4, 5, 10, 20, 25, 40, 50, 100, 200)

DATA_SENTENCES: dict[bytes, int] = {b"VNYMR": 12, b"VNQMR": 13, b"VNMAR": 9, b"VNIMU": 11}
_RESPONSE_HEADERS = frozenset(
    {b"VNRRG", b"VNWRG", b"VNWNV", b"VNRFS", b"VNRST", b"VNASY", b"VNTAR", b"VNKMD", b"VNKAD", b"VNBOM"}
)

# System error codes of $VNERR (VN-100 user manual, "System error codes").
VN_ERRORS: dict[int, str] = {
    1: "hard fault",
    2: "serial buffer overflow",
    3: "invalid checksum",
    4: "invalid command",
    5: "not enough parameters",
    6: "too many parameters",
    7: "invalid parameter",
    8: "invalid register",
    9: "unauthorized access",
    10: "watchdog reset",
    11: "output buffer overflow",
    12: "insufficient baud rate",
    255: "error buffer overflow",
}

# No field of a VN-100 data sentence (deg, Gauss, m/s^2, rad/s, deg C, kPa) comes within
# orders of magnitude of this; beyond it a reading is absurd before any unit conversion
# (which could overflow a finite value to inf).
_MAX_ABS_FIELD = 1e9
_PRINTABLE = bytes(range(0x20, 0x7F))
_HEX = b"0123456789abcdefABCDEF"


@dataclass(frozen=True)
class VnResponse:
    """A reply to a command, or an error report.

    Attributes:
        kind: the header without ``VN``: ``"RRG"``, ``"WRG"``, ``"WNV"``, ``"ERR"``, ...
        register: register id for RRG/WRG, else None.
        values: the remaining fields as text.
        error_code: the code of a ``$VNERR``, else None.
        raw: the sentence as received.
    """

    kind: str
    register: int | None
    values: tuple[str, ...]
    error_code: int | None
    raw: bytes

    @property
    def error_name(self) -> str | None:
        if self.error_code is None:
            return None
        return VN_ERRORS.get(self.error_code, f"unknown error {self.error_code}")


def verify_checksum(body: bytes, cs: bytes) -> None:
    """Check ``cs`` (text after ``*``) against ``body`` (between ``$`` and ``*``)."""
    n = len(cs)
    if n not in (2, 4):
        raise ParseError("malformed", f"checksum field {cs!r} is not 2 or 4 hex digits")
    if cs in (b"XX", b"xx", b"XXXX", b"xxxx"):
        return
    if cs.translate(None, _HEX):
        raise ParseError("malformed", f"checksum field {cs!r} is not hex")
    got = int(cs, 16)
    want = xor8(body) if n == 2 else crc16(body)
    if got != want:
        width = 2 if n == 2 else 4
        raise ParseError("checksum", f"sent {cs.decode()}, computed {want:0{width}X}")


def _error_code(text: bytes) -> int:
    # VectorNav codes are 1..12 (and 255): "0C" (hex) and "12" (decimal) both occur in the
    # wild; the known codes read the same either way once a hex letter decides the base.
    t = text.strip()
    if not t or t.translate(None, _HEX):
        raise ParseError("malformed", f"error code {text!r}")
    if t.translate(None, b"0123456789"):
        return int(t, 16)
    return int(t, 10)


def parse_sentence(
    line: bytes, t_s: float = math.nan, limits: SanityLimits = DEFAULT_LIMITS
) -> Sample | VnResponse:
    """Parse one sentence (with or without its CR LF).

    Args:
        line: the bytes of one sentence, starting at ``$``.
        t_s: timestamp to give the sample, s (ASCII sentences carry no time; the driver
            stamps host arrival time).
        limits: sanity limits for readings.

    Returns:
        A :class:`Sample` for VNYMR / VNQMR / VNMAR / VNIMU, a :class:`VnResponse` for
        command replies and ``$VNERR``.

    Raises:
        ParseError: with ``reason`` in ``overlong``, ``non_ascii``, ``malformed``,
            ``checksum``, ``unknown``, ``nonfinite``, ``absurd``.
    """
    if line.endswith(b"\n"):
        line = line[:-1]
    if line.endswith(b"\r"):
        line = line[:-1]
    if len(line) > MAX_SENTENCE_BYTES:
        raise ParseError("overlong", f"{len(line)} bytes > {MAX_SENTENCE_BYTES}")
    if line.translate(None, _PRINTABLE):
        raise ParseError("non_ascii", "bytes outside printable ASCII")
    if not line.startswith(b"$"):
        raise ParseError("malformed", "does not start with '$'")
    star = line.rfind(b"*")
    if star < 0:
        raise ParseError("malformed", "no '*' checksum field")
    body = line[1:star]
    verify_checksum(body, line[star + 1 :])
    fields = body.split(b",")
    header = fields[0]
    n_expected = DATA_SENTENCES.get(header)
    if n_expected is not None:
        if b" " in body or b"_" in body:
            raise ParseError("malformed", "spaces or underscores in a number")
        return _data_sample(header, fields, n_expected, t_s, limits)
    if header == b"VNERR":
        if len(fields) != 2:
            raise ParseError("malformed", "VNERR needs exactly one error code")
        return VnResponse("ERR", None, (), _error_code(fields[1]), line)
    if header in _RESPONSE_HEADERS:
        kind = header[2:].decode()
        if kind in ("RRG", "WRG"):
            if len(fields) < 2 or not fields[1].strip().isdigit():
                raise ParseError("malformed", f"{header.decode()} without a register id")
            return VnResponse(kind, int(fields[1]), tuple(f.decode() for f in fields[2:]), None, line)
        return VnResponse(kind, None, tuple(f.decode() for f in fields[1:]), None, line)
    raise ParseError("unknown", f"sentence type {header[:12].decode(errors='replace')!r}")


def _data_sample(header: bytes, fields: list[bytes], n: int, t_s: float, limits: SanityLimits) -> Sample:
    if len(fields) != n + 1:
        raise ParseError("malformed", f"{header.decode()} has {len(fields) - 1} fields, expected {n}")
    try:
        v = [float(f) for f in fields[1:]]
    except ValueError:
        raise ParseError("malformed", "a field is not a number") from None
    # each field on its own: a sum of finite fields near 1e308 overflows (and math.fsum
    # raises OverflowError, inf - inf ValueError), which is not a parse error
    if not all(map(math.isfinite, v)):
        raise ParseError("nonfinite", "NaN or infinite field")
    big = max(map(abs, v))
    if big > _MAX_ABS_FIELD:
        raise ParseError("absurd", f"a field of {big:.4g}: no VN-100 output comes near it")
    quat = None
    if header == b"VNYMR":
        quat = euler_deg_to_quat(v[0], v[1], v[2])
        m = v[3:6]
        a, g = v[6:9], v[9:12]
        temp = pres = None
        source = "VNYMR"
    elif header == b"VNIMU":
        m, a, g = v[0:3], v[3:6], v[6:9]
        temp, pres = v[9], v[10]
        source = "VNIMU"
    elif header == b"VNQMR":
        quat = np.array([v[3], v[0], v[1], v[2]])
        m, a, g = v[4:7], v[7:10], v[10:13]
        temp = pres = None
        source = "VNQMR"
    else:  # VNMAR
        m, a, g = v[0:3], v[3:6], v[6:9]
        temp = pres = None
        source = "VNMAR"
    s = Sample(
        t_s=t_s,
        gyro_rad_s=np.array(g),
        accel_m_s2=np.array(a),
        mag_uT=np.array(m) * GAUSS_TO_UT,
        temp_C=temp,
        pressure_kPa=pres,
        device_time=False,
        source=source,
        quat_device=quat,
    )
    check_values(s, limits)
    return s


# -- commands ---------------------------------------------------------------------------
def cmd_read_register(reg: int, checksum: str = "8") -> bytes:
    """``$VNRRG,NN*CS``: read register ``reg``."""
    return append_checksum(f"VNRRG,{int(reg):02d}", checksum)


def cmd_write_register(reg: int, values: list[str] | tuple[str, ...], checksum: str = "8") -> bytes:
    """``$VNWRG,NN,v1,v2,...*CS``: write register ``reg``."""
    return append_checksum(",".join([f"VNWRG,{int(reg):02d}", *[str(v) for v in values]]), checksum)


def cmd_write_settings(checksum: str = "8") -> bytes:
    """``$VNWNV*CS``: save the current register settings to non-volatile memory."""
    return append_checksum("VNWNV", checksum)


# -- formatting (the fake device and the benchmarks) ------------------------------------
def _vec(fmt: str, v: ArrayLike) -> str:
    return ",".join(fmt % float(x) for x in v)


def format_vnimu(mag_uT: ArrayLike, accel_m_s2: ArrayLike, gyro_rad_s: ArrayLike, temp_C: float, pressure_kPa: float,
                 checksum: str = "8") -> bytes:
    """A ``$VNIMU`` sentence (uncompensated mag, accel, gyro, temperature, pressure)."""
    body = ",".join(
        [
            "VNIMU",
            _vec("%+08.4f", np.asarray(mag_uT) / GAUSS_TO_UT),
            _vec("%+07.3f", accel_m_s2),
            _vec("%+09.6f", gyro_rad_s),
            "%+05.1f" % temp_C,
            "%+08.3f" % pressure_kPa,
        ]
    )
    return append_checksum(body, checksum)


def format_vnymr(ypr_deg: ArrayLike, mag_uT: ArrayLike, accel_m_s2: ArrayLike, gyro_rad_s: ArrayLike,
                 checksum: str = "8") -> bytes:
    """A ``$VNYMR`` sentence in the number formats of the manual's example."""
    body = ",".join(
        [
            "VNYMR",
            _vec("%+08.3f", ypr_deg),
            _vec("%+08.4f", np.asarray(mag_uT) / GAUSS_TO_UT),
            _vec("%+07.3f", accel_m_s2),
            _vec("%+010.6f", gyro_rad_s),
        ]
    )
    return append_checksum(body, checksum)


def format_vnqmr(quat_wxyz: ArrayLike, mag_uT: ArrayLike, accel_m_s2: ArrayLike, gyro_rad_s: ArrayLike,
                 checksum: str = "8") -> bytes:
    """A ``$VNQMR`` sentence; the quaternion goes out in VectorNav order x, y, z, w."""
    w, x, y, z = (float(c) for c in np.asarray(quat_wxyz))
    body = ",".join(
        [
            "VNQMR",
            _vec("%+09.6f", (x, y, z, w)),
            _vec("%+08.4f", np.asarray(mag_uT) / GAUSS_TO_UT),
            _vec("%+07.3f", accel_m_s2),
            _vec("%+010.6f", gyro_rad_s),
        ]
    )
    return append_checksum(body, checksum)


def format_vnmar(mag_uT: ArrayLike, accel_m_s2: ArrayLike, gyro_rad_s: ArrayLike, checksum: str = "8") -> bytes:
    """A ``$VNMAR`` sentence."""
    body = ",".join(
        [
            "VNMAR",
            _vec("%+08.4f", np.asarray(mag_uT) / GAUSS_TO_UT),
            _vec("%+07.3f", accel_m_s2),
            _vec("%+010.6f", gyro_rad_s),
        ]
    )
    return append_checksum(body, checksum)

"""Checksums of the VectorNav protocols.

* ASCII sentences end in ``*XX`` (8-bit XOR of every byte between ``$`` and ``*``) or
  ``*XXXX`` (16-bit CRC of the same bytes), in upper- or lower-case hex.  The literal
  ``*XX`` / ``*XXXX`` means "not checked" (VectorNav accepts it in commands typed by hand).
* Binary packets end in the same 16-bit CRC, computed over every byte after the sync
  byte 0xFA, transmitted big-endian; the CRC over the whole packet including its CRC is 0.

The 16-bit CRC is CRC-16-CCITT as VectorNav computes it: polynomial 0x1021, initial value
0, no reflection, no final XOR (the "XMODEM" parameters).  VectorNav publishes a byte-wise
shift/XOR routine for it (VN-100 user manual, "Checksum / CRC"); the standard library's
``binascii.crc_hqx(data, 0)`` computes the same function in C.  The test suite checks both
against each other and against the catalogue check value CRC("123456789") = 0x31C3.
"""

from __future__ import annotations

import binascii

__all__ = ["xor8", "crc16", "crc16_bytewise", "append_checksum"]


def xor8(data: bytes) -> int:
    """8-bit XOR of ``data`` (the bytes between ``$`` and ``*``)."""
    c = 0
    for b in data:
        c ^= b
    return c


def crc16(data: bytes, crc: int = 0) -> int:
    """CRC-16-CCITT (poly 0x1021, init 0) of ``data``, as VectorNav computes it."""
    return binascii.crc_hqx(data, crc)


def crc16_bytewise(data: bytes) -> int:
    """The same CRC by the byte-wise shift/XOR form of the VectorNav manual (reference only)."""
    crc = 0
    for b in data:
        crc = ((crc >> 8) | (crc << 8)) & 0xFFFF
        crc ^= b
        crc ^= (crc & 0xFF) >> 4
        crc ^= (crc << 12) & 0xFFFF
        crc ^= (crc & 0x00FF) << 5
    return crc & 0xFFFF


def append_checksum(body: str | bytes, kind: str = "8") -> bytes:
    """``$`` + body + ``*`` + checksum + CRLF.  ``kind``: ``"8"``, ``"16"`` or ``"none"`` (``*XX``)."""
    b = body.encode("ascii") if isinstance(body, str) else bytes(body)
    if b.startswith(b"$"):
        b = b[1:]
    if kind == "8":
        tail = b"%02X" % xor8(b)
    elif kind == "16":
        tail = b"%04X" % crc16(b)
    elif kind == "none":
        tail = b"XX"
    else:
        raise ValueError(f"unknown checksum kind {kind!r}; accepted: 8, 16, none")
    return b"$" + b + b"*" + tail + b"\r\n"

"""What goes on the wire: the JSON and binary payloads of ``ahrs/<device>/...``.

JSON (``application/json``) is the default for everything. ``attitude`` and ``imu`` also
have a compact binary form (``encoding = "binary"``): little-endian ``struct``, a 12-byte
versioned header, then a fixed body; :func:`decode_binary` reads it back (``ahrs-echo``
uses it). ``calibration`` and ``status`` are always JSON (1 Hz, nested).

Binary header ``<4sBBHI`` (12 bytes): magic ``b"AHRS"``, version (1), message type
(1 attitude, 2 imu), flags (u16, per type), sequence number (u32, per device and key).

Attitude body ``<3d4d3d3d3d3dB3x`` (153 + 3 pad bytes): t_s, host_mono_s, host_unix_s;
quat w x y z; yaw, pitch, roll deg; heading_mag_deg, heading_true_deg, declination_deg;
sigma_deg (north, east, down); gyro_bias_rad_s x y z; cal_status (u8). Flags: bit 0
mag_disturbed, 1 accel_disturbed, 2 heading_true valid, 3 declination valid, 4 mag_used,
5 accel_used, 6 at_rest. Absent values are NaN *and* have their valid bit clear.

IMU body ``<3d3d3d3dd`` (104 bytes): t_s, host_mono_s, host_unix_s; gyro_rad_s (bias
removed), accel_m_s2, mag_uT (compensated, M = C (H - b)), all in the body frame; temp_C.
Flags: bit 0 gyro, 1 accel, 2 mag, 3 temp present.

The ``calibration`` message carries the filter's magnetometer calibration, its bank, and
the active sensor models (``sensor_models``: the gyroscope's and accelerometer's as in a
calibration file, the whole magnetometer model with its temperature model).

Attitude and imu messages are formatted from a :class:`service.output.OutputRecord`: the
mounting (body frame) and the compensated field are applied there, once, for every sink.
"""

from __future__ import annotations

import json
import math
import struct
from typing import Any

import msgspec
import numpy as np

from ahrs.types import CalibrationEstimate, CalStatus
from calib.persistence import sensor_to_dict
from calib.sensor_model import ImuCalibration
from service.output import OutputRecord

__all__ = [
    "MAGIC",
    "VERSION",
    "MSG_ATTITUDE",
    "MSG_IMU",
    "HEADER",
    "ATTITUDE_BODY",
    "IMU_BODY",
    "attitude_dict",
    "imu_dict",
    "encode_attitude",
    "encode_imu",
    "calibration_dict",
    "sensor_models_dict",
    "decode_binary",
    "is_binary",
    "to_json",
]

MAGIC = b"AHRS"
VERSION = 1
MSG_ATTITUDE = 1
MSG_IMU = 2
HEADER = struct.Struct("<4sBBHI")
ATTITUDE_BODY = struct.Struct("<3d4d3d3d3d3dB3x")
IMU_BODY = struct.Struct("<3d3d3d3dd")

ATT_MAG_DISTURBED = 1 << 0
ATT_ACCEL_DISTURBED = 1 << 1
ATT_TRUE_VALID = 1 << 2
ATT_DECL_VALID = 1 << 3
ATT_MAG_USED = 1 << 4
ATT_ACCEL_USED = 1 << 5
ATT_AT_REST = 1 << 6
IMU_GYRO = 1 << 0
IMU_ACCEL = 1 << 1
IMU_MAG = 1 << 2
IMU_TEMP = 1 << 3

_NAN = float("nan")


def _f(x: float | None) -> float | None:
    return None if x is None else float(x)


def _floats(v: Any) -> list[float]:
    """``[float(c) for c in v]``; a float64 array's ``tolist()`` (the same Python floats,
    a tenth of the time)."""
    if type(v) is np.ndarray and v.dtype == np.float64 and v.ndim == 1:
        return v.tolist()
    return [float(c) for c in v]


_CAL_STATUS_NAMES = {int(m): m.name for m in CalStatus}


def _cal_status_name(status: int) -> str:
    name = _CAL_STATUS_NAMES.get(status)
    return name if name is not None else CalStatus(status).name  # an unknown value raises, as before


def attitude_dict(rec: OutputRecord, seq: int) -> dict[str, Any]:
    """The ``attitude`` message as plain data (the JSON schema, body frame).

    ``rec`` is an initialised record (:attr:`OutputRecord.initialised`): the mounting is
    already applied (:mod:`service.output`).
    """
    out = rec.out
    if out is None:
        raise ValueError("attitude_dict needs an initialised record (the filter gave no output yet)")
    status = int(out.calibration.status)
    decl = out.declination_deg
    return {
        "device": rec.device,
        "seq": seq,
        "t_s": rec.t_s,
        "host_mono_s": rec.host_mono_s,
        "host_unix_s": rec.host_unix_s,
        "quat_wxyz": _floats(rec.quat_wxyz),
        "yaw_deg": rec.yaw_deg,
        "pitch_deg": rec.pitch_deg,
        "roll_deg": rec.roll_deg,
        "heading_mag_deg": rec.heading_mag_deg,
        "heading_true_deg": rec.heading_true_deg,
        "declination_deg": None if decl is None else float(decl),
        "sigma_deg": _floats(out.attitude_sigma_deg),
        "gyro_bias_rad_s": _floats(rec.gyro_bias_rad_s),
        "mag_disturbed": bool(out.mag_disturbed),
        "accel_disturbed": bool(out.accel_disturbed),
        "mag_used": bool(out.mag_used),
        "accel_used": bool(out.accel_used),
        "at_rest": bool(out.at_rest),
        "cal_status": status,
        "cal_status_name": _cal_status_name(status),
    }


def encode_attitude(d: dict[str, Any], binary: bool) -> bytes:
    if not binary:
        return _json(d)
    flags = 0
    flags |= ATT_MAG_DISTURBED if d["mag_disturbed"] else 0
    flags |= ATT_ACCEL_DISTURBED if d["accel_disturbed"] else 0
    flags |= ATT_TRUE_VALID if d["heading_true_deg"] is not None else 0
    flags |= ATT_DECL_VALID if d["declination_deg"] is not None else 0
    flags |= ATT_MAG_USED if d["mag_used"] else 0
    flags |= ATT_ACCEL_USED if d["accel_used"] else 0
    flags |= ATT_AT_REST if d["at_rest"] else 0
    head = HEADER.pack(MAGIC, VERSION, MSG_ATTITUDE, flags, d["seq"] & 0xFFFFFFFF)
    body = ATTITUDE_BODY.pack(
        d["t_s"], d["host_mono_s"], d["host_unix_s"], *d["quat_wxyz"], d["yaw_deg"], d["pitch_deg"], d["roll_deg"],
        d["heading_mag_deg"], _nan(d["heading_true_deg"]), _nan(d["declination_deg"]), *d["sigma_deg"],
        *d["gyro_bias_rad_s"], d["cal_status"],
    )
    return head + body


def imu_dict(rec: OutputRecord, seq: int) -> dict[str, Any]:
    """The ``imu`` message: the sample with the current calibration applied, body frame.

    gyro: minus the estimated bias; mag: ``M = C (H - b)``; accel: as measured (all from
    the record, :mod:`service.output`). Before the filter is initialised the raw values are
    sent and ``calibrated`` is false.
    """
    return {
        "device": rec.device,
        "seq": seq,
        "t_s": rec.t_s,
        "host_mono_s": rec.host_mono_s,
        "host_unix_s": rec.host_unix_s,
        "gyro_rad_s": _list(rec.gyro_rad_s),
        "accel_m_s2": _list(rec.accel_m_s2),
        "mag_uT": _list(rec.mag_uT),
        "temp_C": _f(rec.sample.temp_C),
        "calibrated": rec.initialised,
    }


def encode_imu(d: dict[str, Any], binary: bool) -> bytes:
    if not binary:
        return _json(d)
    flags = 0
    vals = []
    for bit, key in ((IMU_GYRO, "gyro_rad_s"), (IMU_ACCEL, "accel_m_s2"), (IMU_MAG, "mag_uT")):
        v = d[key]
        if v is not None:
            flags |= bit
            vals.extend(v)
        else:
            vals.extend((_NAN, _NAN, _NAN))
    if d["temp_C"] is not None:
        flags |= IMU_TEMP
    head = HEADER.pack(MAGIC, VERSION, MSG_IMU, flags, d["seq"] & 0xFFFFFFFF)
    return head + IMU_BODY.pack(d["t_s"], d["host_mono_s"], d["host_unix_s"], *vals, _nan(d["temp_C"]))


def sensor_models_dict(models: ImuCalibration | None) -> dict[str, Any]:
    """``sensor_models`` of the ``calibration`` message: the gyroscope's and
    accelerometer's models as in a calibration file (``SENSOR`` objects of schema 3), and
    the whole magnetometer model (``C``, ``b_uT`` at 25 C and its temperature model); null
    for a sensor without one."""
    out: dict[str, Any] = {"gyro": None, "accel": None, "mag": None}
    if models is None:
        return out
    for kind in ("gyro", "accel"):
        m = getattr(models, kind)
        if m is not None:
            out[kind] = sensor_to_dict(m, kind)
    if models.mag is not None:
        ref = models.mag.reference
        tm = models.mag.temperature_model
        out["mag"] = {"C": np.asarray(ref.C, dtype=float).tolist(), "b_uT": np.asarray(ref.b_uT, dtype=float).tolist(),
                      "temperature_model": ({"reference_C": tm.reference_C, "coeffs": tm.coeffs.tolist(),
                                             "range_C": None if tm.range_C is None else list(tm.range_C)}
                                            if models.mag.depends_on_temperature else None)}
    return out


def calibration_dict(device: str, est: CalibrationEstimate, *, learning_enabled: bool, revision: int,
                     file: str | None, last_saved_unix_s: float | None, bank=(),
                     models: ImuCalibration | None = None) -> dict[str, Any]:
    """The ``calibration`` message (sensor frame, ``M = C (H - b)``), with the bank of
    earlier accepted calibrations the filter may switch back to (most recent first) and
    the active sensor models (:func:`sensor_models_dict`). ``C``, ``b_uT`` are the
    filter's: on the readings mapped to the reference temperature, so equal to
    ``sensor_models.mag`` at 25 C."""
    return {
        "device": device,
        "C": np.asarray(est.C, dtype=float).tolist(),
        "b_uT": np.asarray(est.b_uT, dtype=float).tolist(),
        "b_sigma_uT": np.asarray(est.b_sigma_uT, dtype=float).tolist(),
        "C_sigma": np.asarray(est.C_sigma, dtype=float).tolist(),
        "status": int(est.status),
        "status_name": CalStatus(int(est.status)).name,
        "status_reason": est.status_reason,
        "learning": str(est.learning),
        "learning_enabled": bool(learning_enabled),
        "field_uT": _f(est.field_uT),
        "dip_deg": _f(est.dip_deg),
        "coverage": float(est.coverage),
        "residual_pct": _f(est.residual_pct),
        "revision": int(revision),
        "file": file,
        "last_saved_unix_s": last_saved_unix_s,
        "bank": [{"C": np.asarray(e.calibration.C, dtype=float).tolist(),
                  "b_uT": np.asarray(e.calibration.b_uT, dtype=float).tolist(),
                  "field_uT": _f(e.field_uT), "residual_pct": _f(e.residual_pct),
                  "accepted_s": _f(e.accepted_s), "source": e.source} for e in bank],
        "sensor_models": sensor_models_dict(models),
    }


def is_binary(payload: bytes) -> bool:
    return len(payload) >= HEADER.size and payload[:4] == MAGIC


def decode_binary(payload: bytes) -> dict[str, Any]:
    """Decode a binary ``attitude`` or ``imu`` payload into the JSON schema's fields."""
    if not is_binary(payload):
        raise ValueError("not an AHRS binary payload (bad magic)")
    magic, version, mtype, flags, seq = HEADER.unpack_from(payload, 0)
    if version != VERSION:
        raise ValueError(f"unsupported binary version {version} (this reader knows {VERSION})")
    body = payload[HEADER.size:]
    if mtype == MSG_ATTITUDE:
        if len(body) != ATTITUDE_BODY.size:
            raise ValueError(f"attitude body has {len(body)} bytes, expected {ATTITUDE_BODY.size}")
        v = ATTITUDE_BODY.unpack(body)
        return {
            "type": "attitude", "seq": seq, "t_s": v[0], "host_mono_s": v[1], "host_unix_s": v[2],
            "quat_wxyz": list(v[3:7]), "yaw_deg": v[7], "pitch_deg": v[8], "roll_deg": v[9],
            "heading_mag_deg": v[10], "heading_true_deg": v[11] if flags & ATT_TRUE_VALID else None,
            "declination_deg": v[12] if flags & ATT_DECL_VALID else None, "sigma_deg": list(v[13:16]),
            "gyro_bias_rad_s": list(v[16:19]), "mag_disturbed": bool(flags & ATT_MAG_DISTURBED),
            "accel_disturbed": bool(flags & ATT_ACCEL_DISTURBED), "mag_used": bool(flags & ATT_MAG_USED),
            "accel_used": bool(flags & ATT_ACCEL_USED), "at_rest": bool(flags & ATT_AT_REST),
            "cal_status": v[19], "cal_status_name": CalStatus(v[19]).name if v[19] in CalStatus._value2member_map_ else None,
        }
    if mtype == MSG_IMU:
        if len(body) != IMU_BODY.size:
            raise ValueError(f"imu body has {len(body)} bytes, expected {IMU_BODY.size}")
        v = IMU_BODY.unpack(body)
        return {
            "type": "imu", "seq": seq, "t_s": v[0], "host_mono_s": v[1], "host_unix_s": v[2],
            "gyro_rad_s": list(v[3:6]) if flags & IMU_GYRO else None,
            "accel_m_s2": list(v[6:9]) if flags & IMU_ACCEL else None,
            "mag_uT": list(v[9:12]) if flags & IMU_MAG else None,
            "temp_C": v[12] if flags & IMU_TEMP else None,
        }
    raise ValueError(f"unknown binary message type {mtype}")


def _nan(x: float | None) -> float:
    return _NAN if x is None else float(x)


def _list(v: np.ndarray | None) -> list[float] | None:
    return None if v is None else _floats(v)


def _finite(v: Any) -> Any:
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, list):
        return [_finite(x) for x in v]
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    return v


_ENCODE = msgspec.json.Encoder().encode


def _json(d: dict[str, Any]) -> bytes:
    """Compact JSON; a non-finite number (which JSON cannot carry) becomes null.

    msgspec's encoder (a dependency already, for the config schema): about 7x faster than
    the standard library's per attitude message, the same values (it writes a non-finite
    float as null itself; exponents as ``1e-05`` -> ``0.00001``, ``1e+300`` -> ``1e300``).
    Anything it cannot encode goes through the standard library as before."""
    try:
        return _ENCODE(d)
    except (TypeError, msgspec.EncodeError):
        pass
    try:
        return json.dumps(d, separators=(",", ":"), allow_nan=False).encode()
    except ValueError:
        return json.dumps(_finite(d), separators=(",", ":"), allow_nan=False).encode()


def to_json(d: dict[str, Any]) -> bytes:
    return _json(d)

"""ROS 2 messages from an :class:`service.output.OutputRecord`: frames, units, CDR bytes.

ROS uses an ENU world and an FLU body (REP 103, REP 145); this project uses NED and FRD.
The conversion is made here, once, at the edge:

* body vectors FRD -> FLU: ``(x, y, z) -> (x, -y, -z)`` (a half turn about forward);
* world NED -> ENU: ``(n, e, d) -> (e, n, -d)``;
* the attitude: ``q_enu_flu = q_M * q_ned_frd * q_X`` with ``q_M = (0, 1/sqrt2, 1/sqrt2, 0)``
  (the NED -> ENU swap, a half turn about the north-east bisector) and ``q_X = (0, 1, 0,
  0)`` (FLU -> FRD, a half turn about forward). In closed form (:func:`quat_ned_frd_to_enu_flu`):
  ``q_enu_flu = (w + z, x + y, x - y, w - z) / sqrt2``. Level and facing north is a yaw
  of +90 deg in ENU; facing east is the identity.
* the attitude sigma (1-sigma about the world's north, east, down axes) becomes the
  orientation covariance about the ENU axes: ``diag(sigma_e^2, sigma_n^2, sigma_d^2)`` in
  rad^2 (the filter gives no cross terms to the sinks).

Messages (``sensor_msgs/msg/Imu``, ``sensor_msgs/msg/MagneticField``), CDR little-endian
with the encapsulation header ``00 01 00 00``, packed here with ``struct``
(:class:`ImuPacker`, :class:`MagPacker`): the layout is fixed but for ``frame_id``, so the
constant parts are packed once and no message objects are built per sample; the tests
decode our bytes with ``rosbags``' type store and compare them byte for byte with what it
serialises. The ROS 2 sink's per-sample path, :class:`RecordEncoder`, writes the same bytes
straight from an output record in fewer steps (tested against the packers on random records),
through ``service/_cdr.c`` where it is built (a template of the message copied and the
per-sample fields written in place; the ``Imu`` the same to the bit, the ``MagneticField``
to the last bits of ``M = C (H - b)``), else through ``struct``.

* ``Imu``: orientation (ENU/FLU), its covariance as above; angular velocity with the
  filter's gyro bias removed, its covariance ``diag(gyro_var)``; linear acceleration (the
  specific force, as IMUs report it: level and at rest ``+9.81`` up), ``diag(accel_var)``.
  A quantity not in the sample (no gyro reading in it, say) is zeros with ``-1`` in element
  0 of its covariance, as the message's documentation asks.
* ``MagneticField``: the compensated field ``M = C (H - b)``, FLU, in tesla (uT x 1e-6);
  covariance ``diag(mag_var_T2)``.

Type hashes (RIHS01, REP 2011) of the Jazzy/Kilted/Rolling definitions are kept as
constants (:data:`IMU_TYPE_HASH`, :data:`MAG_TYPE_HASH`) and tested against ``rosbags``'
``hash_rihs01``.

Only ``ahrs.types``/``ahrs.quat`` of the estimation core are used (the sinks' rule,
``tests/test_ros2_sink.py``).
"""

from __future__ import annotations

import math
import os
import struct

import numpy as np

# The per-sample packing in C (service/_cdr.c, built by the install like ahrs/_kernel.c),
# None where it was not built or AHRS_KERNEL=python asks for the references: the struct
# path then packs the same messages.
_cdr = None
if os.environ.get("AHRS_KERNEL", "").strip().lower() != "python":
    try:
        from service import _cdr  # type: ignore[attr-defined]
    except ImportError:
        _cdr = None

__all__ = [
    "IMU_TYPE",
    "MAG_TYPE",
    "IMU_TYPE_HASH",
    "MAG_TYPE_HASH",
    "CDR_LE_HEADER",
    "dds_type_name",
    "quat_ned_frd_to_enu_flu",
    "quat_enu_flu_to_ned_frd",
    "vec_frd_to_flu",
    "stamp_sec_nanosec",
    "ImuPacker",
    "MagPacker",
    "StampMapper",
    "RecordEncoder",
]

IMU_TYPE = "sensor_msgs/msg/Imu"
MAG_TYPE = "sensor_msgs/msg/MagneticField"
# RIHS01 of the type descriptions (REP 2011); equal to rosbags' hash_rihs01 (tested)
IMU_TYPE_HASH = "RIHS01_7d9a00ff131080897a5ec7e26e315954b8eae3353c3f995c55faf71574000b5b"
MAG_TYPE_HASH = "RIHS01_e80f32f56a20486c9923008fc1a1db07bbb273cbbf6a5b3bfa00835ee00e4dff"
CDR_LE_HEADER = b"\x00\x01\x00\x00"  # CDR, little-endian, no options

_S = 1.0 / math.sqrt(2.0)
_RAD = math.pi / 180.0
_NOT_PROVIDED = (-1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
_ZERO3 = (0.0, 0.0, 0.0)
_ZERO9 = (0.0,) * 9
_F64 = np.dtype(np.float64)


def _floats(v) -> list:
    """A numpy array's or a sequence's values as Python numbers (``tolist`` is the fast path;
    ``struct`` refuses what is not a number)."""
    tl = getattr(v, "tolist", None)
    return tl() if tl is not None else [float(c) for c in v]


def dds_type_name(ros_type: str) -> str:
    """``sensor_msgs/msg/Imu`` -> ``sensor_msgs::msg::dds_::Imu_`` (the name rmw_zenoh keys carry)."""
    parts = ros_type.split("/")
    if len(parts) != 3 or not all(parts):
        raise ValueError(f"{ros_type!r} is not a ROS 2 type name (pkg/msg/Name)")
    pkg, kind, name = parts
    return f"{pkg}::{kind}::dds_::{name}_"


def quat_ned_frd_to_enu_flu(q_wxyz) -> tuple[float, float, float, float]:
    """Body FRD -> world NED ``[w, x, y, z]`` to body FLU -> world ENU, as ``(x, y, z, w)``
    (geometry_msgs' field order); scalar part kept >= 0."""
    w, x, y, z = _floats(q_wxyz)
    qw, qx, qy, qz = (w + z) * _S, (x + y) * _S, (x - y) * _S, (w - z) * _S
    if qw < 0.0:
        qw, qx, qy, qz = -qw, -qx, -qy, -qz
    return qx, qy, qz, qw


def quat_enu_flu_to_ned_frd(q_xyzw) -> tuple[float, float, float, float]:
    """The inverse of :func:`quat_ned_frd_to_enu_flu`: geometry_msgs ``(x, y, z, w)`` (FLU ->
    ENU) to ``[w, x, y, z]`` FRD -> NED, scalar part >= 0."""
    qx, qy, qz, qw = (float(c) for c in q_xyzw)
    # q_ned = conj(q_M) q_enu conj(q_X); the half turns are their own inverse up to sign
    w, x, y, z = (qw + qz) * _S, (qx + qy) * _S, (qx - qy) * _S, (qw - qz) * _S
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    return w, x, y, z


def vec_frd_to_flu(v) -> tuple[float, float, float]:
    """A body vector FRD -> FLU (its own inverse)."""
    return float(v[0]), -float(v[1]), -float(v[2])


def stamp_sec_nanosec(t_s: float) -> tuple[int, int]:
    """Seconds to ``builtin_interfaces/Time`` (sec, nanosec), nanosec in [0, 1e9)."""
    ns = int(round(t_s * 1e9))
    sec, nsec = divmod(ns, 1_000_000_000)
    return sec, nsec


def _string_cdr(s: str) -> bytes:
    """A CDR string (at a 4-aligned offset): uint32 length with the NUL, the bytes,
    the NUL."""
    raw = s.encode("utf-8")
    if b"\x00" in raw:
        raise ValueError("frame_id may not hold a NUL character")
    return struct.pack("<I", len(raw) + 1) + raw + b"\x00"


def _header_tail(frame_id: str) -> tuple[bytes, int]:
    """The header's frame_id after the 8 stamp bytes, padded so that the next double is
    8-aligned (alignment counts from after the encapsulation header); its length."""
    s = _string_cdr(frame_id)
    end = 8 + len(s)
    pad = (-end) % 8
    return s + b"\x00" * pad, end + pad


_STAMP = struct.Struct("<iI")
_V3 = struct.Struct("<3d")
_Q = struct.Struct("<4d")
_COV9 = struct.Struct("<9d")
_QCOV = struct.Struct("<4dd24xd24xd")  # the quaternion, then a diagonal 3x3 (24 zero bytes: three 0.0 between)
_ZERO_COV = _COV9.pack(*_ZERO9)
_NOT_PROVIDED_VEC = _V3.pack(*_ZERO3) + _COV9.pack(*_NOT_PROVIDED)
_NO_ORIENTATION = _Q.pack(0.0, 0.0, 0.0, 1.0) + _COV9.pack(*_NOT_PROVIDED)


class ImuPacker:
    """``sensor_msgs/msg/Imu`` CDR bytes for one frame id.

    ``gyro_var_rad2_s2`` and ``accel_var_m2_s4`` are the diagonal variances put in the
    angular velocity and linear acceleration covariances (None: unknown, all zeros, as the
    message documentation says for an unknown covariance). One ``struct`` per frame id
    packs a whole message in one call, the constant parts (encapsulation, frame id, those
    covariances) given as bytes.
    """

    def __init__(self, frame_id: str, gyro_var_rad2_s2: float | None = None, accel_var_m2_s4: float | None = None):
        self.frame_id = frame_id
        self._tail, _ = _header_tail(frame_id)
        gv = 0.0 if gyro_var_rad2_s2 is None else float(gyro_var_rad2_s2)
        av = 0.0 if accel_var_m2_s4 is None else float(accel_var_m2_s4)
        self._gyro_cov = _COV9.pack(gv, 0.0, 0.0, 0.0, gv, 0.0, 0.0, 0.0, gv)
        self._accel_cov = _COV9.pack(av, 0.0, 0.0, 0.0, av, 0.0, 0.0, 0.0, av)
        # encapsulation, stamp, frame id; quaternion and diagonal covariance; rate and its
        # covariance; acceleration and its covariance
        self._full = struct.Struct(f"<4siI{len(self._tail)}s4dd24xd24xd3d72s3d72s")
        # for service._cdr.imu: the message with every per-sample field zero, and where the
        # orientation starts (after the encapsulation, the stamp and the frame id)
        self._template = self._full.pack(CDR_LE_HEADER, 0, 0, self._tail, *_ZERO9[:7], *_ZERO3, self._gyro_cov,
                                         *_ZERO3, self._accel_cov)
        self._qoff = 12 + len(self._tail)

    def pack(self, stamp_s: float, quat_wxyz_ned_frd, sigma_ned_deg, gyro_frd_rad_s, accel_frd_m_s2) -> bytes:
        """The message from the project's frames: attitude FRD -> NED ``[w, x, y, z]``,
        its 1-sigma about north, east, down (deg), body rate (bias removed) and specific
        force in FRD, each None when not provided (arrays or sequences of 3 or 4 floats)."""
        if quat_wxyz_ned_frd is None or sigma_ned_deg is None or gyro_frd_rad_s is None or accel_frd_m_s2 is None:
            return self._pack_partial(stamp_s, quat_wxyz_ned_frd, sigma_ned_deg, gyro_frd_rad_s, accel_frd_m_s2)
        sec, nsec = stamp_sec_nanosec(stamp_s)
        w, x, y, z = _floats(quat_wxyz_ned_frd)
        sn, se, sd = _floats(sigma_ned_deg)
        gx, gy, gz = _floats(gyro_frd_rad_s)
        ax, ay, az = _floats(accel_frd_m_s2)
        return self._pack_full(sec, nsec, w, x, y, z, sn, se, sd, gx, gy, gz, ax, ay, az)

    def _pack_full(self, sec: int, nsec: int, w: float, x: float, y: float, z: float, sn: float, se: float,
                   sd: float, gx: float, gy: float, gz: float, ax: float, ay: float, az: float) -> bytes:
        """The whole message from its stamp, the attitude FRD -> NED ``w, x, y, z``, its
        sigma about north, east, down (deg), the FRD rate and specific force, all floats.
        The frame change is :func:`quat_ned_frd_to_enu_flu` written out (a call and its
        tuple cost about 5 % of the sink's work per record, counted by ``bench_ros2.py
        --instructions``); ``tests/test_ros2_msgs.py`` holds the two equal to the bit."""
        qw, qx, qy, qz = (w + z) * _S, (x + y) * _S, (x - y) * _S, (w - z) * _S
        if qw < 0.0:
            qw, qx, qy, qz = -qw, -qx, -qy, -qz
        se, sn, sd = se * _RAD, sn * _RAD, sd * _RAD  # squared by a product (service/_cdr.c's, to the bit)
        return self._full.pack(CDR_LE_HEADER, sec, nsec, self._tail, qx, qy, qz, qw, se * se, sn * sn, sd * sd,
                               gx, -gy, -gz, self._gyro_cov, ax, -ay, -az,
                               self._accel_cov)

    def _pack_partial(self, stamp_s, quat_wxyz_ned_frd, sigma_ned_deg, gyro_frd_rad_s, accel_frd_m_s2) -> bytes:
        """A message with some quantity not provided (or an orientation without sigma)."""
        sec, nsec = stamp_sec_nanosec(stamp_s)
        if quat_wxyz_ned_frd is None:
            orient = _NO_ORIENTATION
        else:
            q = quat_ned_frd_to_enu_flu(quat_wxyz_ned_frd)
            if sigma_ned_deg is None:
                orient = _Q.pack(*q) + _ZERO_COV
            else:
                sn, se, sd = _floats(sigma_ned_deg)
                se, sn, sd = se * _RAD, sn * _RAD, sd * _RAD
                orient = _QCOV.pack(*q, se * se, sn * sn, sd * sd)
        if gyro_frd_rad_s is None:
            w = _NOT_PROVIDED_VEC
        else:
            gx, gy, gz = _floats(gyro_frd_rad_s)
            w = _V3.pack(gx, -gy, -gz) + self._gyro_cov
        if accel_frd_m_s2 is None:
            a = _NOT_PROVIDED_VEC
        else:
            ax, ay, az = _floats(accel_frd_m_s2)
            a = _V3.pack(ax, -ay, -az) + self._accel_cov
        return b"".join((CDR_LE_HEADER, _STAMP.pack(sec, nsec), self._tail, orient, w, a))


class MagPacker:
    """``sensor_msgs/msg/MagneticField`` CDR bytes for one frame id; ``mag_var_T2`` the
    diagonal variance (None: unknown, zeros)."""

    def __init__(self, frame_id: str, mag_var_T2: float | None = None):
        self.frame_id = frame_id
        self._tail, _ = _header_tail(frame_id)
        v = 0.0 if mag_var_T2 is None else float(mag_var_T2)
        self._cov = _COV9.pack(v, 0.0, 0.0, 0.0, v, 0.0, 0.0, 0.0, v)
        self._full = struct.Struct(f"<4siI{len(self._tail)}s3d72s")
        self._template = self._full.pack(CDR_LE_HEADER, 0, 0, self._tail, *_ZERO3, self._cov)  # for service._cdr.mag
        self._off = 12 + len(self._tail)

    def pack(self, stamp_s: float, mag_frd_uT) -> bytes:
        sec, nsec = stamp_sec_nanosec(stamp_s)
        return self._pack_full(sec, nsec, mag_frd_uT)

    def _pack_full(self, sec: int, nsec: int, mag_frd_uT) -> bytes:
        """The message from its stamp and the FRD field (uT): FLU, tesla."""
        mx, my, mz = _floats(mag_frd_uT)
        return self._full.pack(CDR_LE_HEADER, sec, nsec, self._tail, mx * 1e-6, -my * 1e-6, -mz * 1e-6, self._cov)


class StampMapper:
    """Sample time to wall-clock time for ``header.stamp``.

    ``offset = host_unix_s - t_s`` is smallest for the sample read with the least delay,
    so the mapping follows the smallest offset seen: it rises by at most ``drift_per_s``
    (200 ppm) per second of sample time (a device clock running slow against the host is
    followed), and falls by at most half a sample interval per sample, so that stamps keep
    increasing even through a batch of samples read at once (which share one host time:
    the last of them carries the least delay). When the two disagree by more than
    ``resync_s`` (a device reset, a time jump) it starts again from the current sample.
    Without a host time (offline replays) the stamp is the sample time itself. No clock is
    read here: the record carries its host time.
    """

    __slots__ = ("drift_per_s", "resync_s", "_offset", "_t_prev")

    def __init__(self, drift_per_s: float = 2e-4, resync_s: float = 1.0):
        self.drift_per_s = float(drift_per_s)
        self.resync_s = float(resync_s)
        self._offset: float | None = None
        self._t_prev: float | None = None

    def stamp(self, t_s: float, host_unix_s: float | None) -> float:
        if host_unix_s is None:
            return float(t_s)
        t = float(t_s)
        d = float(host_unix_s) - t
        off, tp = self._offset, self._t_prev
        if off is None or tp is None or t <= tp or abs(d - off) > self.resync_s:
            off = d
        else:  # max(min(off + drift, d), off - dt / 2), written out (the same values, NaN included)
            dt = t - tp
            up = off + self.drift_per_s * dt
            if d < up:
                up = d
            down = off - 0.5 * dt
            off = down if down > up else up
        self._offset, self._t_prev = off, t
        return t + off


class RecordEncoder:
    """The ROS 2 sink's per-sample path: ``Imu`` and ``MagneticField`` CDR bytes straight
    from an :class:`service.output.OutputRecord`, stamped by a :class:`StampMapper`.

    The bytes are those of :meth:`ImuPacker.pack` (the record's attitude, its sigma, its
    ``gyro_rad_s`` and ``accel_m_s2``) and :meth:`MagPacker.pack` (its ``mag_uT``) at
    ``stamps.stamp(t_s, host_unix_s)``, byte for byte (``tests/test_ros2_encoder.py``, on
    random records, against those packers and the previous stamp mapping), in fewer steps:
    one stamp and one (sec, nanosec) for both messages, Python floats, each message one
    ``struct`` call.

    When the record's mounting is the identity and the sample's vectors are float64 arrays
    (what the drivers give), the body vectors are made here from the sample and the
    filter's output rather than through the record's properties, with the same
    floating-point operations: ``gyro - bias`` as three float subtractions, ``M = C (H -
    b)`` as numpy's ``H - b`` and the same BLAS matrix-vector product (``ndarray.dot``:
    what ``@`` calls for a matrix and a vector, at half the cost of the operator's dispatch;
    scalar code does not reproduce BLAS's rounding). They are then not kept in the record:
    a sink asking the record for them later computes them again.
    Otherwise (a mounting, other arrays) the record's own vectors are taken.

    Called from one thread; ``imu_packer`` may be replaced whole from another (one
    attribute write: the gyro covariance once the sample interval is known).
    """

    __slots__ = ("imu_packer", "mag_packer", "stamps")

    def __init__(self, imu_packer: ImuPacker, mag_packer: MagPacker, stamps: StampMapper | None = None):
        if imu_packer.frame_id != mag_packer.frame_id:
            raise ValueError(f"the Imu's frame id {imu_packer.frame_id!r} is not the MagneticField's "
                             f"{mag_packer.frame_id!r}")
        self.imu_packer = imu_packer
        self.mag_packer = mag_packer
        self.stamps = StampMapper() if stamps is None else stamps

    def encode(self, rec, imu: bool = True, mag: bool = True) -> tuple[bytes | None, bytes | None]:
        """``(Imu bytes, MagneticField bytes)`` of an initialised record (``rec.out`` set);
        ``imu`` / ``mag`` False, or no magnetometer reading in the sample: None for it."""
        stamp = self.stamps.stamp(rec.t_s, rec.host_unix_s)
        sec, nsec = divmod(round(stamp * 1e9), 1_000_000_000)  # stamp_sec_nanosec written out (the call's cost)
        s, out = rec.sample, rec.out
        direct = rec.mounting.identity is True
        imu_b = mag_b = None
        cdr = _cdr
        if imu:
            p = self.imu_packer
            q, sig = rec.quat_wxyz, out.attitude_sigma_deg
            if cdr is not None and direct and q is not None and sig is not None:
                try:  # float64 arrays, as the drivers and the filter give them; else TypeError: the struct path
                    imu_b = cdr.imu(p._template, p._qoff, sec, nsec, q, sig, s.gyro_rad_s, out.gyro_bias_rad_s,
                                    s.accel_m_s2)
                except TypeError:
                    imu_b = None
            if imu_b is None:
                imu_b = self._imu_struct(p, rec, stamp, sec, nsec, direct, q, sig)
        if mag:
            H = s.mag_uT
            if H is not None:
                if direct and cdr is not None:
                    mp, cal = self.mag_packer, out.calibration
                    try:
                        mag_b = cdr.mag(mp._template, mp._off, sec, nsec, cal.C, H, cal.b_uT)
                    except (AttributeError, TypeError):  # not float64 arrays: the struct path
                        mag_b = None
                if mag_b is None:
                    mag_b = self._mag_struct(rec, sec, nsec, direct, H)
        return imu_b, mag_b

    def _imu_struct(self, p: ImuPacker, rec, stamp: float, sec: int, nsec: int, direct: bool, q, sig) -> bytes:
        """The ``Imu`` bytes through ``struct`` (no :mod:`service._cdr`, or arrays it does not take)."""
        s, out = rec.sample, rec.out
        fast = False
        if direct and q is not None and sig is not None:
            gs, acc = s.gyro_rad_s, s.accel_m_s2
            try:  # None or not an array: the record's vectors (float64: numpy's values, signs of zero)
                fast = gs.dtype is _F64 and acc.dtype is _F64
                bx, by, bz = out.gyro_bias_rad_s.tolist()
            except AttributeError:
                fast = False
        if fast:
            gx, gy, gz = gs.tolist()
            gx, gy, gz = gx - bx, gy - by, gz - bz  # the record's np.asarray(g) - np.asarray(bias)
            ax, ay, az = acc.tolist()
        else:
            g, a = rec.gyro_rad_s, rec.accel_m_s2
            if g is None or a is None or q is None or sig is None:
                return p.pack(stamp, q, sig, g, a)
            gx, gy, gz = _floats(g)
            ax, ay, az = _floats(a)
        w, x, y, z = _floats(q)
        sn, se, sd = _floats(sig)
        return p._pack_full(sec, nsec, w, x, y, z, sn, se, sd, gx, gy, gz, ax, ay, az)

    def _mag_struct(self, rec, sec: int, nsec: int, direct: bool, H) -> bytes:
        """The ``MagneticField`` bytes through ``struct``."""
        m = None
        if direct:
            cal = rec.out.calibration
            try:
                m = cal.C.dot(H - cal.b_uT)  # the record's mag_sensor_uT (see above)
            except (AttributeError, TypeError):  # not arrays: the record's, which makes them arrays
                m = None
        if m is None:
            m = rec.mag_uT
        return self.mag_packer._pack_full(sec, nsec, m)

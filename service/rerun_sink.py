"""Rerun debugging sink of ``ahrsd``: what the filter believes, shown next to what it measured.

A :class:`service.output.Sink`: it is given the device's :class:`service.output.OutputRecord`
per step, the same record Zenoh publishes, so the attitude here is the body's (mounting
applied) and equals the one on ``<prefix>/attitude``; the compensated field and the
change events (calibration status, disturbance start/end) come from the record too.

Open the result with ``rerun FILE.rrd`` (or stream it live, see :func:`parse_spec`). Every
entity lives under ``<device>/`` (the device name, with characters other than letters,
digits, ``_``, ``-`` and ``.`` replaced by ``_``). Timeline: ``sensor_time`` (a duration, the
sample's ``t_s`` in seconds). Frames: world NED (x north, y east, z down), body and
magnetometer FRD (x forward, y right, z down), as everywhere in the project.

==========================================  ==========================================================
entity                                      content
==========================================  ==========================================================
``<dev>/world``                             ViewCoordinates FRD: the world is NED (static)
``<dev>/world/axes``                        N, E, D unit arrows (static)
``<dev>/world/body``                        Transform3D: body-to-world rotation (the record's
                                            ``quat_wxyz``: the mounting applied, as on Zenoh)
``<dev>/world/body/box``                    Boxes3D: the body, longest along forward (static)
``<dev>/world/body/axes``                   F, R, D body axes (static; they turn with the body)
``<dev>/world/gravity``                     measured gravity ``-R(q) a / g0`` (body ``a``; unit length
                                            at rest, points down when roll and pitch are right)
``<dev>/world/field``                       calibrated field in the world ``R(q) M / |B_ref|``, ``M``
                                            the record's ``C (H - b)`` in the body frame
``<dev>/world/field_reference``             expected field direction from the reference dip and the
                                            declination (the heading is right when ``field`` lies on
                                            it); a row only when it changes
``<dev>/mag``                               ViewCoordinates FRD: sensor frame, uT (static)
``<dev>/mag/raw``                           raw readings H, a ring of ``cloud_max_points`` filled at
                                            ``cloud_rate_hz``, logged whole every ``ellipsoid_period_s``
``<dev>/mag/calibrated``                    the same readings compensated with the current C, b
``<dev>/mag/ellipsoid``                     fitted ellipsoid of the raw readings: image of the sphere
                                            of radius field under ``H = C^-1 M + b`` (centre b)
``<dev>/mag/sphere``                        where calibrated readings should lie: sphere of the field
``<dev>/mag/current``                       the latest raw and calibrated reading (pose rate)
``<dev>/series/attitude/euler_deg``         yaw, pitch, roll of the body
``<dev>/series/attitude/sigma_deg``         1-sigma attitude uncertainty about north, east, down
``<dev>/series/heading_deg``                heading from magnetic north, and from true north (with a
                                            location only), 0-360
``<dev>/series/gyro_bias_rad_s``            estimated gyro bias x, y, z, body frame
``<dev>/series/calib/hard_iron_uT``         b x, y, z and their 1-sigma
``<dev>/series/calib/soft_iron_diag``       C00, C11, C22
``<dev>/series/calib/quality``              status (0 uncalibrated .. 3 excellent), coverage (0-1),
                                            residual: RMS of ``|M| - field``, percent of field
``<dev>/series/mag/field_uT``               ``|H|`` raw, ``|M|`` calibrated, and the reference field
                                            strength C is scaled to (when known)
``<dev>/series/mag/innovation_uT``          innovation of the magnetometer update x, y, z (sensor)
``<dev>/series/mag/nis``                    its normalised innovation squared (3 dof)
``<dev>/series/accel/innovation_m_s2``      innovation of the accelerometer update x, y, z (sensor)
``<dev>/series/accel/nis``                  its NIS (3 dof)
``<dev>/series/flags``                      0/1: mag_disturbed, accel_disturbed (both latched: set if
                                            any step since the previous row had it), mag_used,
                                            accel_used, at_rest
``<dev>/series/temp_C``                     sensor temperature
``<dev>/log``                               TextLog: :meth:`RerunSink.log_text` lines, and the record's
                                            events (calibration status changes, disturbance start/end)
==========================================  ==========================================================

Cost: :meth:`RerunSink.write` runs at the full sensor rate. When nothing is due (and the
record has no event) it does a dictionary look-up and one chained time comparison (well
under a microsecond) and returns. Due rows are buffered in Python lists and sent every
``series_send_period_s`` as columns
(``RecordingStream.send_columns``, one call per entity), because one ``log`` call costs
tens of microseconds and one column send of a hundred rows costs about the same; see
``tests/bench/bench_rerun_overhead.py`` for the measured figures. The mag clouds and
ellipsoids are logged every ``ellipsoid_period_s``.

References: Rerun 0.41 Python SDK (``RecordingStream``, ``send_columns``, archetypes,
``rerun.blueprint``); VectorNav, "Magnetometer hard and soft iron calibration" (the model
``M = C (H - b)``, :mod:`calib.model`).
"""

from __future__ import annotations

import logging
import math
import os
import re
import shutil
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from ahrs.quat import rotate_array, rotmat_to_quat
from ahrs.types import AhrsOutput
from calib.model import HardSoftIron
from drivers.base import Counters, Drops
from service.output import OutputRecord

__all__ = ["RerunSettings", "RerunSink", "SinkSpec", "parse_spec", "viewer_command", "ACCEPTED_SPECS"]

log = logging.getLogger(__name__)

ACCEPTED_SPECS = (
    "save:FILE.rrd (write a recording file)",
    "connect:URL (stream to a viewer or server, e.g. connect:rerun+http://127.0.0.1:9876/proxy; "
    "plain 'connect' uses that URL)",
    "spawn or spawn:PORT (start a viewer on 127.0.0.1:PORT, default 9876, and stream to it)",
)
DEFAULT_CONNECT_URL = "rerun+http://127.0.0.1:9876/proxy"
DEFAULT_VIEWER_PORT = 9876
TIMELINE = "sensor_time"
STANDARD_GRAVITY_M_S2 = 9.80665
_URL_SCHEMES = ("rerun://", "rerun+http://", "rerun+https://")
_SAFE_PATH_PART = re.compile(r"[^A-Za-z0-9_.\-]")
_SPAWN_WAIT_S = 5.0
_FLUSH_TIMEOUT_S = 2.0
_PROBE_TIMEOUT_S = 1.0


@dataclass(frozen=True)
class RerunSettings:
    """Decimation of the Rerun sink. Every field has its unit in its name.

    Attributes:
        pose_rate_hz: rows per second of the body transform, the world arrows and every
            time series (sensor time).
        cloud_rate_hz: magnetometer readings added per second to the point-cloud ring.
        cloud_max_points: size of the ring (oldest readings are replaced).
        ellipsoid_period_s: the clouds, the fitted ellipsoid and the calibrated sphere are
            logged this often.
        series_send_period_s: buffered rows are sent to Rerun this often (what a live
            viewer lags by at most; longer is cheaper).
        segment_mb: a ``save:`` file is closed and a new one started when it reaches this
            size (MB, 10^6 bytes); None: one file for the whole run. The Rerun SDK holds
            about a third of what it has written to a file until that file is closed
            (measured: 0.4 MB of resident memory per MB written), so this bounds what the
            SDK holds as well as the disk.
        keep_segments: files kept, the one being written included: ``PATH`` is the
            current one, ``PATH.1`` (``NAME.1.rrd`` for ``NAME.rrd``) the previous, up to
            ``keep_segments - 1``; older ones are deleted.
    """

    pose_rate_hz: float = 30.0
    cloud_rate_hz: float = 5.0
    cloud_max_points: int = 2000
    ellipsoid_period_s: float = 2.0
    series_send_period_s: float = 2.0
    segment_mb: float | None = 32.0
    keep_segments: int = 16

    def __post_init__(self) -> None:
        for name in ("pose_rate_hz", "cloud_rate_hz", "ellipsoid_period_s", "series_send_period_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"RerunSettings.{name} must be a positive finite number, got {value!r}")
        n = self.cloud_max_points
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 1 <= n <= 1_000_000:
            raise ValueError(f"RerunSettings.cloud_max_points must be an integer in [1, 1000000], got {n!r}")
        mb = self.segment_mb
        if mb is not None and (isinstance(mb, bool) or not isinstance(mb, (int, float)) or not math.isfinite(mb)
                               or not 1.0 <= mb <= 100_000.0):
            raise ValueError(f"RerunSettings.segment_mb must be None or a number in [1, 100000], got {mb!r}")
        k = self.keep_segments
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 1 <= k <= 10_000:
            raise ValueError(f"RerunSettings.keep_segments must be an integer in [1, 10000], got {k!r}")


@dataclass(frozen=True)
class SinkSpec:
    """A parsed ``--rerun`` value: ``kind`` is ``save``, ``connect`` or ``spawn``."""

    kind: str
    path: Path | None = None
    url: str | None = None
    host: str | None = None
    port: int | None = None


def _bad_spec(spec: object, why: str) -> ValueError:
    forms = "; ".join(ACCEPTED_SPECS)
    return ValueError(f"bad Rerun sink spec {spec!r}: {why}. Accepted forms: {forms}")


def parse_spec(spec: str) -> SinkSpec:
    """Parse ``save:FILE.rrd``, ``connect[:URL]`` or ``spawn[:PORT]``; :class:`ValueError` otherwise."""
    if not isinstance(spec, str):
        raise _bad_spec(spec, "not a string")
    s = spec.strip()
    kind, sep, arg = s.partition(":")
    if kind == "save":
        if not arg:
            raise _bad_spec(spec, "save needs a file name")
        path = Path(arg).expanduser()
        if path.is_dir():
            raise _bad_spec(spec, f"{path} is a directory")
        if not path.parent.is_dir():
            raise _bad_spec(spec, f"directory {path.parent} does not exist")
        return SinkSpec("save", path=path)
    if kind == "connect":
        url = arg if sep else DEFAULT_CONNECT_URL
        if not url.startswith(_URL_SCHEMES):
            raise _bad_spec(spec, f"the URL must start with one of {', '.join(_URL_SCHEMES)}")
        try:
            parts = urlsplit(url)
            port = parts.port
        except ValueError as exc:
            raise _bad_spec(spec, f"bad URL ({exc})") from None
        if not parts.hostname or parts.path != "/proxy":
            raise _bad_spec(spec, "the URL needs a host and the path /proxy")
        return SinkSpec("connect", url=url, host=parts.hostname, port=port)
    if kind == "spawn":
        if not sep:
            return SinkSpec("spawn", port=DEFAULT_VIEWER_PORT)
        try:
            port = int(arg)
        except ValueError:
            raise _bad_spec(spec, f"port {arg!r} is not an integer") from None
        if not 1 <= port <= 65535:
            raise _bad_spec(spec, f"port {port} outside 1-65535")
        return SinkSpec("spawn", port=port)
    raise _bad_spec(spec, "unknown kind")


# -- viewer spawning (loopback only) ---------------------------------------------------------
def _viewer_executable() -> str:
    """The ``rerun`` executable next to this Python (the venv's), else the one on PATH."""
    found = shutil.which("rerun", path=str(Path(sys.executable).parent)) or shutil.which("rerun")
    if found is None:
        raise RuntimeError("the Rerun viewer executable 'rerun' was not found (it comes with rerun-sdk); "
                           "use --rerun save:FILE.rrd instead")
    return found


def viewer_command(executable: str, port: int) -> list[str]:
    """Command line of a viewer whose gRPC server listens on 127.0.0.1 only.

    ``RecordingStream.spawn()`` is not used: it starts the viewer without ``--bind``, and
    the viewer's default bind address is 0.0.0.0 (all interfaces).
    """
    return [executable, "--bind", "127.0.0.1", f"--port={int(port)}", "--expect-data-soon"]


def _port_open(port: int, timeout_s: float = 0.2, host: str = "127.0.0.1") -> bool:
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


def _spawn_viewer(port: int) -> subprocess.Popen | None:
    """Start a viewer on 127.0.0.1:port unless something listens there already."""
    if _port_open(port):
        log.info("something already listens on 127.0.0.1:%d; assuming it is a Rerun viewer", port)
        return None
    cmd = viewer_command(_viewer_executable(), port)
    # Own session: the viewer outlives the daemon (the user keeps looking at it).
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, start_new_session=True)
    deadline = time.monotonic() + _SPAWN_WAIT_S
    while time.monotonic() < deadline:
        if _port_open(port):
            return proc
        if proc.poll() is not None:
            raise RuntimeError(f"the Rerun viewer exited with status {proc.returncode} (no display?); "
                               "use --rerun save:FILE.rrd and open the file elsewhere")
        time.sleep(0.1)
    raise RuntimeError(f"the Rerun viewer did not start listening on 127.0.0.1:{port} within {_SPAWN_WAIT_S} s")


# -- buffered rows ---------------------------------------------------------------------------
class _Row:
    """Layout of one buffered pose row: named slices, no literal indices elsewhere.

    A row is a list of scalars (``S``) and one float vector (``V``); an absent value is NaN
    inside the buffer only (rows whose values are not finite are left out of an entity).
    """

    # scalars
    T, YAW, PITCH, ROLL, HEAD_MAG, HEAD_TRUE, DECL = 0, 1, 2, 3, 4, 5, 6
    STATUS, COVERAGE, RESIDUAL, FIELD, DIP = 7, 8, 9, 10, 11
    FLAGS = slice(12, 17)  # mag_disturbed, accel_disturbed, mag_used, accel_used, at_rest
    MAG_NIS, ACCEL_NIS, TEMP = 17, 18, 19
    N_SCALARS = 20
    # vector
    QUAT = slice(0, 4)  # w, x, y, z
    SIGMA = slice(4, 7)
    GYRO_BIAS = slice(7, 10)
    B = slice(10, 13)
    B_SIGMA = slice(13, 16)
    C = slice(16, 25)  # row-major
    MAG_INNOV = slice(25, 28)
    ACCEL_INNOV = slice(28, 31)
    M_SENSOR = slice(31, 34)  # the record's C (H - b), sensor frame
    M_BODY = slice(34, 37)  # the same in the body frame
    ACCEL = slice(37, 40)  # the sample's specific force, body FRD
    MAG = slice(40, 43)  # the sample's raw field, sensor frame
    N_VECTOR = 43


_NAN3 = np.full(3, math.nan)
_NAN_OUT = np.full(_Row.ACCEL.start, math.nan)  # every filter-output part of the vector


def _nan_if_none(x: float | None) -> float:
    return math.nan if x is None else x


_SCALARS = rr.Scalars.descriptor_scalars()
_QUATERNION = rr.Transform3D.descriptor_quaternion()
_VECTORS = rr.Arrows3D.descriptor_vectors()
_POSITIONS = rr.Points3D.descriptor_positions()
_C_WORLD = {"N": [220, 60, 60], "E": [60, 180, 60], "D": [60, 90, 230]}
_SERIES_NAMES: dict[str, list[str]] = {
    "series/attitude/euler_deg": ["yaw", "pitch", "roll"],
    "series/attitude/sigma_deg": ["sigma north", "sigma east", "sigma down"],
    "series/heading_deg": ["magnetic", "true"],
    "series/gyro_bias_rad_s": ["x", "y", "z"],
    "series/calib/hard_iron_uT": ["b x", "b y", "b z", "sigma b x", "sigma b y", "sigma b z"],
    "series/calib/soft_iron_diag": ["C00", "C11", "C22"],
    "series/calib/quality": ["status (0-3)", "coverage (0-1)", "residual (%)"],
    "series/mag/field_uT": ["|H| raw", "|M| calibrated", "reference"],
    "series/mag/innovation_uT": ["x", "y", "z"],
    "series/mag/nis": ["mag NIS"],
    "series/accel/innovation_m_s2": ["x", "y", "z"],
    "series/accel/nis": ["accel NIS"],
    "series/flags": ["mag_disturbed", "accel_disturbed", "mag_used", "accel_used", "at_rest"],
    "series/temp_C": ["temperature"],
}


class _Device:
    """Per-device schedule, ring and buffered rows (state of the sink, not settings)."""

    __slots__ = (
        "name", "path", "t_lo", "t_next", "next_pose_t", "next_cloud_t", "next_ellipsoid_t", "next_send_t",
        "mag_dist_seen", "accel_dist_seen", "ring", "ring_n", "ring_i", "rows_s", "rows_v",
        "last_t", "last_out", "last_expected",
    )

    def __init__(self, name: str, path: str, max_points: int) -> None:
        self.name = name
        self.path = path
        self.t_lo = math.inf  # fast path: t_lo <= t < t_next means nothing is due
        self.t_next = -math.inf
        self.next_pose_t = -math.inf
        self.next_cloud_t = -math.inf
        self.next_ellipsoid_t = -math.inf
        self.next_send_t = -math.inf
        self.mag_dist_seen = False
        self.accel_dist_seen = False
        self.ring = np.zeros((max_points, 3))
        self.ring_n = 0
        self.ring_i = 0
        self.rows_s: list[list[float]] = []
        self.rows_v: list[np.ndarray] = []
        self.last_t: float | None = None
        self.last_out: AhrsOutput | None = None  # the last filter output (its calibration: the mag view)
        self.last_expected: np.ndarray | None = None  # last expected-field direction sent

    def reset_schedule(self, t: float, send_period_s: float) -> None:
        self.next_pose_t = self.next_cloud_t = self.next_ellipsoid_t = t
        self.next_send_t = t + 0.5 * send_period_s  # half a period away from the cloud logs
        self.t_lo = t
        self.last_expected = None


def _release_freed_memory() -> None:
    """Hand the heap memory the closed file sink freed back to the system (glibc's
    ``malloc_trim``). Measured with two devices (``bench_soak.py``, one 3 h run each): the
    daemon's memory grew 16.3 MB per simulated hour without it and 13.9 with it; the rest
    was the blueprint streams the SDK kept (:meth:`RerunSink._send_blueprint`), which live
    in the SDK's own allocator (mimalloc, linked into rerun_bindings), out of glibc's reach.
    A no-op where the C library has no ``malloc_trim``."""
    global _MALLOC_TRIM
    if _MALLOC_TRIM is None:
        try:
            import ctypes

            _MALLOC_TRIM = ctypes.CDLL("libc.so.6").malloc_trim
        except (OSError, AttributeError):
            _MALLOC_TRIM = False
    if _MALLOC_TRIM:
        _MALLOC_TRIM(0)


_MALLOC_TRIM = None  # glibc's malloc_trim once looked up; False where there is none


def _next_due(due: float, t: float, period: float) -> float:
    """Advance a schedule by one period, without bursts after a gap."""
    due += period
    return due if due > t else t + period


def _finite3(v: np.ndarray | None) -> np.ndarray | None:
    if v is None:
        return None
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.shape != (3,) or not (math.isfinite(a[0]) and math.isfinite(a[1]) and math.isfinite(a[2])):
        return None
    return a


def raw_ellipsoid(C: np.ndarray, b_uT: np.ndarray, field_uT: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centre, half sizes and rotation (quaternion ``[w, x, y, z]``) of the raw-reading ellipsoid.

    Raw readings of a field of strength ``field_uT`` lie on ``H = C^-1 M + b`` with
    ``|M| = field_uT``: the image of a sphere under ``C^-1``. With the singular value
    decomposition ``C^-1 = U S V^T`` (the eigen-decomposition when C is symmetric positive
    definite, the usual case), the ellipsoid is centred on b with half sizes
    ``field_uT * S`` along the columns of U (VectorNav's hard/soft iron calibration notes).
    """
    U, S, _ = np.linalg.svd(np.linalg.inv(np.asarray(C, dtype=float)))
    if np.linalg.det(U) < 0:  # an axis sign does not change an ellipsoid; keep a rotation
        U[:, 2] = -U[:, 2]
    return np.asarray(b_uT, dtype=float).copy(), field_uT * S, rotmat_to_quat(U)


def _xyzw(q_wxyz: np.ndarray) -> list[float]:
    """Rerun quaternions are ``[x, y, z, w]``; the project's are ``[w, x, y, z]``."""
    return [float(q_wxyz[1]), float(q_wxyz[2]), float(q_wxyz[3]), float(q_wxyz[0])]


_LEVELS = {"WARNING": "WARN", "FATAL": "CRITICAL", "CRIT": "CRITICAL", "ERR": "ERROR", "EXCEPTION": "ERROR"}


class RerunSink:
    """Logs ``ahrsd``'s samples and filter outputs to Rerun, decimated (see the module doc).

    Args:
        spec: ``save:FILE.rrd``, ``connect[:URL]`` or ``spawn[:PORT]`` (:func:`parse_spec`).
        app_id: Rerun application id (the viewer groups recordings by it).
        recording_id: Rerun recording id; random when None. Sinks sharing an id merge.
        settings: decimation, :class:`RerunSettings`.

    Thread safety: calls for one device must come from one thread at a time; different
    devices and :meth:`log_text` may be called from other threads.

    Rerun errors never propagate out of :meth:`write` / :meth:`log_text`: they are
    counted in :attr:`errors` and logged.
    """

    def __init__(
        self,
        spec: str,
        app_id: str = "ahrsd",
        recording_id: str | None = None,
        settings: RerunSettings = RerunSettings(),
    ) -> None:
        if not isinstance(settings, RerunSettings):
            raise TypeError(f"settings must be RerunSettings, got {type(settings).__name__}")
        if not isinstance(app_id, str) or not app_id:
            raise ValueError("app_id must be a non-empty string")
        self.spec = parse_spec(spec)
        self.settings = settings
        self._pose_period_s = 1.0 / settings.pose_rate_hz
        self._cloud_period_s = 1.0 / settings.cloud_rate_hz
        self._devices: dict[str, _Device] = {}
        self._lock = threading.RLock()
        self._closed = False
        self.errors = 0  # Rerun calls that raised (logged, never propagated)
        # samples with a non-finite time: counted and logged, rate-limited
        self._drops = Drops(Counters(("drops_nonfinite",)), log, "rerun")
        self.rows_sent = 0
        self._viewer: subprocess.Popen | None = None  # a viewer this sink started (spawn)
        self.segments_started = 1  # files started (save: only; more than 1 once rotation began)
        self._app_id = app_id
        self._blueprint_fallback_logged = False
        self._rec = rr.RecordingStream(application_id=app_id, recording_id=recording_id)
        if self.spec.kind == "save":
            self._rec.save(self.spec.path)
        elif self.spec.kind == "connect":
            # Without a listener, connect_grpc stalls 5 s and the SDK buffers every message in
            # memory until one appears: refuse instead.
            if self.spec.port is not None and not _port_open(self.spec.port, _PROBE_TIMEOUT_S, self.spec.host):
                raise ConnectionError(f"no Rerun viewer or server listens at {self.spec.url}; start one with "
                                      f"'rerun --bind 127.0.0.1 --port {self.spec.port}' or use save:FILE.rrd")
            self._rec.connect_grpc(self.spec.url)
        else:
            self._viewer = _spawn_viewer(self.spec.port)
            self._rec.connect_grpc(f"rerun+http://127.0.0.1:{self.spec.port}/proxy")
        log.info("Rerun sink: %s", spec)

    # -- public API ---------------------------------------------------------------------
    def write(self, record: OutputRecord) -> None:
        """Called for every record; costs a time comparison unless something is due."""
        st = self._devices.get(record.device)
        if st is not None and not record.events:
            t = record.t_s
            if st.t_lo <= t < st.t_next:
                out = record.out
                if out is not None and (out.mag_disturbed or out.accel_disturbed):
                    st.mag_dist_seen = st.mag_dist_seen or out.mag_disturbed
                    st.accel_dist_seen = st.accel_dist_seen or out.accel_disturbed
                return
        self._slow_step(record)

    def log_text(self, device: str, level: str, message: str) -> None:
        """A line in ``<device>/log`` at the device's latest sensor time."""
        with self._lock:
            if self._closed:
                return
            st = self._device(device)
            self._text(st, level, str(message))

    def close(self) -> None:
        """Send what is buffered, flush and close the connection or file. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            for st in self._devices.values():
                self._send(st)
            try:
                self._rec.flush(timeout_sec=_FLUSH_TIMEOUT_S)
            except Exception as exc:  # a gone viewer must not stop the daemon's shutdown
                self._error("flush", exc)
            try:
                self._rec.disconnect()
            except Exception as exc:
                self._error("disconnect", exc)
            if self._viewer is not None:
                self._viewer.poll()  # reap it if the user closed it already; it is left running otherwise

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def dropped_samples(self) -> int:
        """Samples dropped for a non-finite time."""
        return self._drops.counters.get("drops_nonfinite")

    def __enter__(self) -> "RerunSink":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- slow path ----------------------------------------------------------------------
    def _slow_step(self, record: OutputRecord) -> None:
        with self._lock:
            if self._closed:
                return
            sample, out = record.sample, record.out
            t = record.t_s
            try:
                t = float(t)
            except (TypeError, ValueError):
                t = math.nan
            if not math.isfinite(t):
                self._drops.drop("nonfinite", f"{record.device}: sample time {record.t_s!r}")
                return
            st = self._device(record.device)
            if out is not None:
                st.mag_dist_seen = st.mag_dist_seen or bool(out.mag_disturbed)
                st.accel_dist_seen = st.accel_dist_seen or bool(out.accel_disturbed)
            if t < st.t_lo:  # first sample, or time went backwards (replay restart, device reset)
                if st.t_lo != math.inf and st.t_lo - t > 1.0:
                    self._send(st)
                    self._text(st, "WARN", f"sensor time went back by {st.t_lo - t:.3f} s; Rerun schedule reset",
                               t_s=t)
                st.reset_schedule(t, self.settings.series_send_period_s)
            st.last_t = t
            if out is not None:
                st.last_out = out
            # Each task's schedule advances before it runs: a record that makes it fail costs
            # one error, not a retry on every following sample.
            if t >= st.next_pose_t:
                st.next_pose_t = _next_due(st.next_pose_t, t, self._pose_period_s)
                self._guarded("pose row", self._pose_row, st, t, record)
            for ev in record.events:
                self._text(st, "WARN" if ev.warning else "INFO", ev.message, t_s=t)
            if t >= st.next_cloud_t:
                mag = _finite3(sample.mag_uT)
                if mag is not None:
                    st.next_cloud_t = _next_due(st.next_cloud_t, t, self._cloud_period_s)
                    st.ring[st.ring_i] = mag
                    st.ring_i = (st.ring_i + 1) % st.ring.shape[0]
                    st.ring_n = min(st.ring_n + 1, st.ring.shape[0])
                else:  # this sample has no reading: try again soon, not on every sample
                    st.next_cloud_t = t + self._cloud_period_s / 20.0
            if t >= st.next_ellipsoid_t:
                st.next_ellipsoid_t = _next_due(st.next_ellipsoid_t, t, self.settings.ellipsoid_period_s)
                self._guarded("mag view", self._log_mag_view, st, t)
            if t >= st.next_send_t:
                st.next_send_t = _next_due(st.next_send_t, t, self.settings.series_send_period_s)
                self._guarded("send", self._send, st)
                # start a flush, without waiting: left to itself the SDK held what it had
                # been sent (about 3 MB per sensor-minute with a file sink) until close
                self._guarded("flush", self._flush_soon)
                self._guarded("rotate", self._maybe_rotate)
            st.t_lo = t
            st.t_next = min(st.next_pose_t, st.next_cloud_t, st.next_ellipsoid_t, st.next_send_t)

    def _flush_soon(self) -> None:
        self._rec.flush(timeout_sec=0.0)

    # -- segments (save: only) -------------------------------------------------------------
    def segment_path(self, k: int) -> Path:
        """The file of the k-th previous segment (0: the one being written)."""
        path = self.spec.path
        if k == 0:
            return path
        if path.suffix == ".rrd":
            return path.with_name(f"{path.stem}.{k}.rrd")
        return path.with_name(f"{path.name}.{k}")

    def _maybe_rotate(self) -> None:
        mb = self.settings.segment_mb
        if self.spec.kind != "save" or mb is None:
            return
        try:
            size = self.spec.path.stat().st_size
        except OSError:
            return
        if size >= mb * 1e6:
            self._rotate()

    def _rotate(self) -> None:
        """Close the current file and start a new one at the same path (older segments
        shifted up by one, the oldest beyond ``keep_segments`` deleted). The new file
        starts with the static entities and the blueprint, so each file opens alone; all
        are one recording (one stream, one recording id), so the viewer merges the files
        it is given."""
        keep = self.settings.keep_segments
        for k in range(keep - 1, 0, -1):  # keep 1: no previous files at all
            src = self.segment_path(k)
            if k == keep - 1:
                src.unlink(missing_ok=True)
                continue
            if src.exists():
                os.replace(src, self.segment_path(k + 1))
        if keep > 1:
            os.replace(self.spec.path, self.segment_path(1))  # the file sink writes on to the renamed file
        else:
            self.spec.path.unlink(missing_ok=True)
        # A new file sink on the same stream: the SDK flushes and closes the old one (its
        # footer written) and frees what it held; a new RecordingStream per segment did
        # not free everything (about 1 MB per segment stayed).
        self._rec.save(self.spec.path)
        self.segments_started += 1
        _release_freed_memory()
        for st in self._devices.values():
            try:
                self._log_static(st)
            except Exception as exc:
                self._error("static entities", exc)
            st.last_expected = None  # its row is sent on change only: send it again in this file
        self._guarded("blueprint", self._send_blueprint)
        log.info("Rerun sink: %s reached %.0f MB; segment %d started (previous in %s)", self.spec.path,
                 self.settings.segment_mb, self.segments_started, self.segment_path(1) if keep > 1 else "none")

    def _send_blueprint(self) -> None:
        """The layout (:meth:`_blueprint`) to the stream, active and default.

        Not ``RecordingStream.send_blueprint``: in rerun-sdk 0.41 each call builds the
        blueprint in a new blueprint stream with a memory sink, and that stream is never
        freed (its sink's storage holds it; cleaning up orphaned recordings does not reach
        it): two threads and 0.25-1.5 MB of resident memory per call, measured. Sent at
        every segment, that was the daemon's remaining growth (+14 MB per simulated hour
        of two devices, issue 10). The same steps with the blueprint stream disconnected
        after the send (which drops its memory sink) and the orphans cleaned up free
        everything. The SDK's own call
        is kept as the fallback should these internals change (the rerun-sdk pin is
        0.41.x; ``tests/test_service_rerun.py`` counts the threads)."""
        bp = self._blueprint()
        try:
            import rerun_bindings as bindings

            stream = rr.RecordingStream._from_native(bindings.new_blueprint(
                application_id=self._app_id, make_default=False, make_thread_default=False, default_enabled=True))
            log_to_stream = bp.to_blueprint()._log_to_stream
            send = bindings.send_blueprint
        except (ImportError, AttributeError, TypeError) as exc:
            if not self._blueprint_fallback_logged:
                self._blueprint_fallback_logged = True
                log.warning("Rerun sink: sending the blueprint with the SDK's send_blueprint (%s); each segment "
                            "then keeps two threads and about 1 MB", exc)
            self._rec.send_blueprint(bp, make_active=True, make_default=True)
            return
        try:
            stream.set_time("blueprint", sequence=0)
            log_to_stream(stream)
            send(stream.memory_recording().storage, True, True, recording=self._rec.to_native())
        finally:
            stream.disconnect()
            del stream  # the last reference: the SDK can now let the orphan go
            bindings.flush_and_cleanup_orphaned_recordings()

    def _guarded(self, what: str, fn, *args) -> None:
        try:
            fn(*args)
        except Exception as exc:  # a bad record or a Rerun failure must not stop the daemon
            self._error(what, exc)

    def _error(self, what: str, exc: BaseException) -> None:
        self.errors += 1
        if self.errors <= 5 or self.errors % 1000 == 0:
            log.warning("Rerun sink %s failed (%d errors so far): %s", what, self.errors, exc)

    def _device(self, device: str) -> _Device:
        st = self._devices.get(device)
        if st is not None:
            return st
        part = _SAFE_PATH_PART.sub("_", str(device)) or "_"
        taken = {d.path for d in self._devices.values()}
        path, k = part, 2
        while path in taken:
            path, k = f"{part}_{k}", k + 1
        st = _Device(str(device), path, int(self.settings.cloud_max_points))
        try:
            self._log_static(st)
        except Exception as exc:
            self._error("static entities", exc)
        self._devices[device] = st
        self._guarded("blueprint", self._send_blueprint)
        return st

    def _log_static(self, st: _Device) -> None:
        p, rec = st.path, self._rec
        rec.log(f"{p}/world", rr.ViewCoordinates.FRD, static=True, strict=True)  # NED: x N, y E, z D
        rec.log(f"{p}/world/axes", rr.Arrows3D(
            vectors=np.eye(3) * 1.5, colors=[_C_WORLD["N"], _C_WORLD["E"], _C_WORLD["D"]],
            labels=["N", "E", "D"], radii=0.01), static=True, strict=True)
        rec.log(f"{p}/world/body/box", rr.Boxes3D(
            half_sizes=[[0.5, 0.25, 0.06]], colors=[[200, 200, 200]], fill_mode="solid"),
            static=True, strict=True)
        rec.log(f"{p}/world/body/axes", rr.Arrows3D(
            vectors=np.eye(3) * 0.8, colors=[[255, 140, 0], [160, 220, 60], [90, 160, 255]],
            labels=["F", "R", "D"], radii=0.015), static=True, strict=True)
        rec.log(f"{p}/world/gravity", rr.Arrows3D.from_fields(
            colors=[[240, 200, 40]], labels=["g measured"], radii=0.02), static=True, strict=True)
        rec.log(f"{p}/world/field", rr.Arrows3D.from_fields(
            colors=[[200, 60, 200]], labels=["B measured"], radii=0.02), static=True, strict=True)
        rec.log(f"{p}/world/field_reference", rr.Arrows3D.from_fields(
            colors=[[120, 120, 120]], labels=["B expected"], radii=0.012), static=True, strict=True)
        rec.log(f"{p}/mag", rr.ViewCoordinates.FRD, static=True, strict=True)  # sensor frame FRD, uT
        rec.log(f"{p}/mag/raw", rr.Points3D.from_fields(colors=[[255, 150, 40]], radii=0.4), static=True, strict=True)
        rec.log(f"{p}/mag/calibrated", rr.Points3D.from_fields(colors=[[60, 200, 90]], radii=0.4),
                static=True, strict=True)
        rec.log(f"{p}/mag/ellipsoid", rr.Ellipsoids3D.from_fields(
            colors=[[255, 150, 40]], fill_mode="majorwireframe", labels=["raw readings fit"]),
            static=True, strict=True)
        rec.log(f"{p}/mag/sphere", rr.Ellipsoids3D.from_fields(
            centers=[[0.0, 0.0, 0.0]], colors=[[60, 200, 90]], fill_mode="majorwireframe",
            labels=["calibrated field"]), static=True, strict=True)
        rec.log(f"{p}/mag/current", rr.Points3D.from_fields(
            colors=[[255, 120, 0], [40, 200, 40]], radii=[1.5, 1.5], labels=["raw", "calibrated"]),
            static=True, strict=True)
        for sub, names in _SERIES_NAMES.items():
            rec.log(f"{p}/{sub}", rr.SeriesLines(names=names), static=True, strict=True)

    # -- rows ---------------------------------------------------------------------------
    def _pose_row(self, st: _Device, t: float, rec: OutputRecord) -> None:
        """Buffer one row (values copied: the records' arrays may be reused by their producer)."""
        sample, out = rec.sample, rec.out
        accel = _NAN3 if rec.accel_m_s2 is None else rec.accel_m_s2
        mag = _NAN3 if sample.mag_uT is None else sample.mag_uT
        temp = _nan_if_none(sample.temp_C)
        if out is None:
            vals = [math.nan] * _Row.N_SCALARS
            vals[_Row.T] = t
            vals[_Row.TEMP] = temp
            vec = np.concatenate((_NAN_OUT, accel, mag))
        else:
            cal = out.calibration
            mag_dist = st.mag_dist_seen or bool(out.mag_disturbed)
            accel_dist = st.accel_dist_seen or bool(out.accel_disturbed)
            st.mag_dist_seen = st.accel_dist_seen = False
            vals = [
                t, rec.yaw_deg, rec.pitch_deg, rec.roll_deg, rec.heading_mag_deg,
                _nan_if_none(rec.heading_true_deg), _nan_if_none(out.declination_deg),
                int(cal.status), cal.coverage, _nan_if_none(cal.residual_pct), _nan_if_none(cal.field_uT),
                _nan_if_none(cal.dip_deg),
                mag_dist, accel_dist, bool(out.mag_used), bool(out.accel_used), bool(out.at_rest),
                _nan_if_none(out.mag_nis), _nan_if_none(out.accel_nis), temp,
            ]
            m_sensor, m_body = rec.mag_sensor_uT, rec.mag_uT
            if m_sensor is None:
                m_sensor = m_body = _NAN3
            vec = np.concatenate((
                rec.quat_wxyz, out.attitude_sigma_deg, rec.gyro_bias_rad_s, cal.b_uT, cal.b_sigma_uT,
                np.reshape(cal.C, 9), _NAN3 if out.mag_innovation_uT is None else out.mag_innovation_uT,
                _NAN3 if out.accel_innovation_m_s2 is None else out.accel_innovation_m_s2, m_sensor, m_body,
                accel, mag,
            ))
        if vec.shape != (_Row.N_VECTOR,):
            raise ValueError(f"malformed record at t={t}: {vec.size} values instead of {_Row.N_VECTOR}")
        st.rows_s.append(vals)
        st.rows_v.append(vec.astype(float, copy=False))

    def _log_mag_view(self, st: _Device, t: float) -> None:
        """Clouds, fitted ellipsoid and calibrated sphere, with the latest calibration."""
        rec, p = self._rec, st.path
        rec.set_time(TIMELINE, duration=t)
        raw = st.ring[: st.ring_n]
        out = st.last_out
        cal_model = None
        if out is not None:
            try:
                cal_model = HardSoftIron(out.calibration.C, out.calibration.b_uT)
            except ValueError as exc:  # singular or non-finite C: show the raw cloud only
                self._error("calibration model", exc)
        if st.ring_n:
            rec.log(f"{p}/mag/raw", rr.Points3D.from_fields(positions=raw.astype(np.float32)), strict=True)
        if cal_model is None:
            return
        field = out.calibration.field_uT
        if st.ring_n:
            M = cal_model.apply(raw)
            rec.log(f"{p}/mag/calibrated", rr.Points3D.from_fields(positions=M.astype(np.float32)), strict=True)
            if field is None or not field > 0:
                field = float(np.mean(np.linalg.norm(M, axis=1)))
        if field is None or not field > 0 or not math.isfinite(field):
            return
        centre, half, q = raw_ellipsoid(cal_model.C, cal_model.b_uT, field)
        rec.log(f"{p}/mag/ellipsoid", rr.Ellipsoids3D.from_fields(
            centers=[centre], half_sizes=[half], quaternions=[rr.Quaternion(xyzw=_xyzw(q))]), strict=True)
        rec.log(f"{p}/mag/sphere", rr.Ellipsoids3D.from_fields(half_sizes=[[field, field, field]]), strict=True)

    def _text(self, st: _Device, level: str, message: str, t_s: float | None = None) -> None:
        lvl = str(level).strip().upper() or "INFO"
        lvl = _LEVELS.get(lvl, lvl)
        t = st.last_t if t_s is None else t_s
        try:
            if t is None:
                self._rec.disable_timeline(TIMELINE)
            else:
                self._rec.set_time(TIMELINE, duration=t)
            self._rec.log(f"{st.path}/log", rr.TextLog(message, level=lvl), strict=True)
        except Exception as exc:
            self._error("log_text", exc)

    def _send(self, st: _Device) -> None:
        """Send every buffered row as columns, one ``send_columns`` call per entity."""
        if not st.rows_s:
            return
        rows_s, rows_v = st.rows_s, st.rows_v
        st.rows_s, st.rows_v = [], []
        try:
            S = np.array(rows_s, dtype=float)
            V = np.array(rows_v, dtype=float)
        except (TypeError, ValueError):  # a malformed value slipped into a row: drop that row only
            good_s, good_v = [], []
            for vals, vec in zip(rows_s, rows_v):
                try:
                    good_s.append(np.array(vals, dtype=float))
                    good_v.append(np.array(vec, dtype=float))
                except (TypeError, ValueError) as exc:
                    self._error("buffered row", exc)
            if not good_s:
                return
            S, V = np.array(good_s), np.array(good_v)
        all_rows = None
        for entity, mask, column in self._columns(st, S, V):
            n = int(np.count_nonzero(mask))
            if n == 0:
                continue
            try:
                if n == S.shape[0]:
                    if all_rows is None:
                        all_rows = rr.TimeColumn(TIMELINE, duration=S[:, _Row.T])
                    tc = all_rows
                else:
                    tc = rr.TimeColumn(TIMELINE, duration=S[mask, _Row.T])
                self._rec.send_columns(f"{st.path}/{entity}", indexes=[tc], columns=column(mask), strict=True)
                self.rows_sent += n
            except Exception as exc:
                self._error(f"send {entity}", exc)

    @staticmethod
    def _columns(st: _Device, S: np.ndarray, V: np.ndarray):
        """(entity, row mask, mask -> columns) for every buffered quantity, vectorised over rows."""

        def ok(a: np.ndarray) -> np.ndarray:
            return np.isfinite(a) if a.ndim == 1 else np.all(np.isfinite(a), axis=1)

        def scalars(values: np.ndarray):
            """Scalars column, one value or a fixed number of values per row."""
            width = 1 if values.ndim == 1 else values.shape[1]

            def make(mask: np.ndarray):
                v = values[mask]
                lengths = None if width == 1 else np.full(v.shape[0], width)
                return [rr.ComponentColumn(_SCALARS, rr.components.ScalarBatch(v.reshape(-1)), lengths=lengths)]

            return make

        def trailing(values: np.ndarray, required: int):
            """Rows with the first ``required`` values finite; later values only while finite.

            The instance index names the series (SeriesLines), so an absent value may only be
            dropped at the end of a row.
            """
            fin = np.isfinite(values)
            keep = np.cumprod(fin, axis=1).astype(bool)
            mask = keep[:, required - 1]

            def make(m: np.ndarray):
                k = keep[m]
                flat = values[m][k]
                return [rr.ComponentColumn(_SCALARS, rr.components.ScalarBatch(flat), lengths=k.sum(axis=1))]

            return mask, make

        q = V[:, _Row.QUAT]
        has_out = ok(q)
        C = V[:, _Row.C].reshape(-1, 3, 3)
        H = V[:, _Row.MAG]
        M = V[:, _Row.M_SENSOR]  # the record's C (H - b)
        norm_M = np.linalg.norm(M, axis=1)
        field_ref_uT = S[:, _Row.FIELD]
        ref = np.where(np.isfinite(field_ref_uT) & (field_ref_uT > 0), field_ref_uT, norm_M)
        with np.errstate(invalid="ignore", divide="ignore"):
            gravity = -rotate_array(q, V[:, _Row.ACCEL]) / STANDARD_GRAVITY_M_S2
            field = rotate_array(q, V[:, _Row.M_BODY]) / ref[:, None]
        dip = np.radians(S[:, _Row.DIP])
        dec = np.radians(np.where(np.isfinite(S[:, _Row.DECL]), S[:, _Row.DECL], 0.0))
        expected = np.stack((np.cos(dip) * np.cos(dec), np.cos(dip) * np.sin(dec), np.sin(dip)), axis=1)
        # The expected field changes rarely: send a row only when it changes (latest-at holds it).
        exp_mask = ok(expected)
        idx = np.flatnonzero(exp_mask)
        if idx.size:
            prev = np.vstack((_NAN3 if st.last_expected is None else st.last_expected, expected[idx[:-1]]))
            same = np.all(np.abs(expected[idx] - prev) <= 1e-6, axis=1)
            exp_mask[idx[same]] = False
            st.last_expected = expected[idx[-1]].copy()
        current = np.stack((H, M), axis=1)  # (n, 2, 3): raw and calibrated reading
        xyzw = q[:, [1, 2, 3, 0]]  # rerun quaternions are x, y, z, w

        def column(descriptor, batch_type, values: np.ndarray, per_row: int = 1):
            def make(m: np.ndarray):
                v = values[m]
                lengths = None if per_row == 1 else np.full(v.shape[0], per_row)
                return [rr.ComponentColumn(descriptor, batch_type(v.reshape(-1, v.shape[-1])), lengths=lengths)]

            return make

        yield "world/body", has_out, column(_QUATERNION, rr.components.RotationQuatBatch, xyzw)
        yield "world/gravity", has_out & ok(gravity), column(_VECTORS, rr.components.Vector3DBatch, gravity)
        yield "world/field", has_out & ok(field), column(_VECTORS, rr.components.Vector3DBatch, field)
        yield "world/field_reference", exp_mask, column(_VECTORS, rr.components.Vector3DBatch, expected)
        yield "mag/current", has_out & ok(current.reshape(-1, 6)), \
            column(_POSITIONS, rr.components.Position3DBatch, current, per_row=2)
        for entity, values in (
            ("series/attitude/euler_deg", S[:, [_Row.YAW, _Row.PITCH, _Row.ROLL]]),
            ("series/attitude/sigma_deg", V[:, _Row.SIGMA]),
            ("series/gyro_bias_rad_s", V[:, _Row.GYRO_BIAS]),
            ("series/calib/hard_iron_uT", np.concatenate((V[:, _Row.B], V[:, _Row.B_SIGMA]), axis=1)),
            ("series/calib/soft_iron_diag", C[:, [0, 1, 2], [0, 1, 2]]),
            ("series/mag/innovation_uT", V[:, _Row.MAG_INNOV]),
            ("series/mag/nis", S[:, _Row.MAG_NIS]),
            ("series/accel/innovation_m_s2", V[:, _Row.ACCEL_INNOV]),
            ("series/accel/nis", S[:, _Row.ACCEL_NIS]),
            ("series/flags", S[:, _Row.FLAGS]),
            ("series/temp_C", S[:, _Row.TEMP]),
        ):
            yield entity, ok(values), scalars(values)
        for entity, values, required in (
            ("series/heading_deg", S[:, [_Row.HEAD_MAG, _Row.HEAD_TRUE]], 1),
            ("series/calib/quality", S[:, [_Row.STATUS, _Row.COVERAGE, _Row.RESIDUAL]], 2),
            ("series/mag/field_uT", np.stack((np.linalg.norm(H, axis=1), norm_M, field_ref_uT), axis=1), 2),
        ):
            mask, make = trailing(values, required)
            yield entity, mask, make

    # -- blueprint ----------------------------------------------------------------------
    def _blueprint(self) -> rrb.Blueprint:
        layouts = [self._device_layout(st.path) for st in self._devices.values()]
        root = layouts[0] if len(layouts) == 1 else rrb.Tabs(*layouts)
        return rrb.Blueprint(root, rrb.TimePanel(timeline=TIMELINE), collapse_panels=False)

    @staticmethod
    def _device_layout(p: str) -> rrb.Container:
        s = f"/{p}/series"

        def ts(origin: str, name: str) -> rrb.TimeSeriesView:
            return rrb.TimeSeriesView(origin=f"{s}/{origin}", name=name)

        left = rrb.Vertical(
            rrb.Spatial3DView(origin=f"/{p}/world", name=f"{p}: attitude (world NED)"),
            rrb.Spatial3DView(origin=f"/{p}/mag", name=f"{p}: magnetometer (sensor frame, uT)"),
            rrb.TextLogView(origin=f"/{p}/log", name=f"{p}: log"),
            row_shares=[3, 3, 1],
        )
        right = rrb.Tabs(
            rrb.Vertical(ts("attitude/euler_deg", "yaw, pitch, roll (deg)"), ts("heading_deg", "heading (deg)"),
                         ts("attitude/sigma_deg", "attitude sigma about N, E, D (deg)"),
                         ts("gyro_bias_rad_s", "gyro bias (rad/s)"), name="attitude"),
            rrb.Vertical(ts("calib/hard_iron_uT", "hard iron b and sigma (uT)"),
                         ts("calib/soft_iron_diag", "soft iron diag C"),
                         ts("calib/quality", "status, coverage, residual (%)"), name="calibration"),
            rrb.Vertical(ts("mag/field_uT", "field strength (uT)"), ts("mag/innovation_uT", "mag innovation (uT)"),
                         ts("mag/nis", "mag NIS"), ts("flags", "flags (0/1)"), name="magnetometer"),
            rrb.Vertical(ts("accel/innovation_m_s2", "accel innovation (m/s^2)"), ts("accel/nis", "accel NIS"),
                         ts("temp_C", "temperature (C)"), name="accel, temperature"),
            name=f"{p}: time series",
        )
        return rrb.Horizontal(left, right, column_shares=[1, 1], name=p)

"""``ahrs-record DEVICE_URL -o FILE.csv [--duration S]``: record what a device sends.

Writes the replay format of :mod:`drivers.recording` (readable by ``file://`` and
``ahrs-replay``), or with ``-o FILE.mcap`` (one MCAP file) or ``-o DIR/`` (a rosbag2
directory) a rosbag2 bag: ``sensor_msgs/Imu`` on ``/imu/data`` (gyro, accelerometer, no
orientation) and ``sensor_msgs/MagneticField`` on ``/imu/mag`` (raw, tesla), ENU/FLU,
stamped with the sample time (the CSV's ``t``), readable by ``ahrs-replay`` and ROS 2
(:class:`service.ros2_bag.SampleBagWriter`).  Ctrl-C or SIGTERM end the recording cleanly: the file is flushed and
fsynced, its last row whole.  A summary (rows, drops by reason, time flags, reconnects)
goes to stderr.  Exit status: 0 done, 1 device or file error, 2 bad arguments or URL.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from drivers import Device, DeviceClosed, DeviceOpenError, DeviceUrlError, open_device
from drivers.recording import RecordingWriter

__all__ = ["RecordSummary", "record", "main"]

log = logging.getLogger("ahrs-record")


@dataclass
class RecordSummary:
    url: str
    path: str
    rows: int = 0
    span_s: float = 0.0
    ended_by: str = ""  # "duration", "stop", "end of data"
    stats: dict[str, int] = field(default_factory=dict)

    def text(self) -> str:
        st = self.stats
        drops = {k[6:]: v for k, v in sorted(st.items()) if k.startswith("drops_")}
        nonzero = ", ".join(f"{k} {v}" for k, v in drops.items() if v) or "none"
        lines = [
            f"ahrs-record: {self.rows} rows ({self.span_s:.3f} s of data) written to {self.path} "
            f"from {self.url} (ended by {self.ended_by})",
            f"  drops by reason: {nonzero}",
            f"  time flags: gaps {st.get('time_gaps', 0)}, duplicates {st.get('time_duplicates', 0)}, "
            f"backwards {st.get('time_backwards', 0)}",
            f"  link: disconnects {st.get('disconnects', 0)}, reconnects {st.get('reconnects', 0)}, "
            f"binary CRC failures {st.get('crc_failures', 0)}",
        ]
        return "\n".join(lines)


def record(url: str, path: str, duration_s: float | None = None, stop: threading.Event | None = None,
           force: bool = False) -> RecordSummary:
    """Record ``url`` into ``path`` until ``stop`` is set, ``duration_s`` of data, or the end of data.

    ``duration_s`` counts the samples' own time from the first recorded sample (a wall
    clock guard of ``max(2 S, S + 5 s)`` ends it if the device stalls).

    Raises DeviceUrlError, DeviceOpenError, FileExistsError (``path`` exists and not ``force``).
    """
    stop = stop or threading.Event()
    summary = RecordSummary(url, path)
    from service.ros2_bag import is_bag_output

    if is_bag_output(path):
        return _record_bag(url, path, duration_s, stop, force, summary)
    dev = open_device(url)
    try:
        mode = "w" if force else "x"
        with open(path, mode, newline="", encoding="utf-8") as f:
            writer = RecordingWriter(f)
            summary.ended_by = _loop(dev, writer, duration_s, stop, summary)
            writer.flush()
            os.fsync(f.fileno())
    finally:
        dev.close()
        summary.stats = dev.stats
    return summary


def _record_bag(url: str, path: str, duration_s: float | None, stop: threading.Event, force: bool,
                summary: RecordSummary) -> RecordSummary:
    """The bag form of :func:`record` (a bag is never overwritten: ``force`` is refused)."""
    from service.ros2_bag import BagError, BagWriter, SampleBagWriter

    if os.path.exists(path.rstrip("/").rstrip(os.sep) or path):
        raise FileExistsError(path)
    if force:
        raise BagError(f"{path}: --force does not apply to bags: a bag is never overwritten")
    dev = open_device(url)
    try:
        bag = BagWriter(path)
        writer = _StampedBag(SampleBagWriter(bag))
        try:
            summary.ended_by = _loop(dev, writer, duration_s, stop, summary)
            bag.close()
        except BaseException:
            bag.abort()
            raise
    finally:
        dev.close()
        summary.stats = dev.stats
    return summary


class _StampedBag:
    """``writer.write(sample)`` of :func:`_loop` for a bag: the sample time as the stamp."""

    def __init__(self, w):
        self._w = w

    def write(self, s) -> None:
        self._w.write(s, s.t_s)


def _loop(dev: Device, writer: RecordingWriter, duration_s: float | None, stop: threading.Event,
          summary: RecordSummary) -> str:
    t_first: float | None = None
    wall0 = time.monotonic()
    guard = None if duration_s is None else max(2 * duration_s, duration_s + 5.0)
    while not stop.is_set():
        if guard is not None and time.monotonic() - wall0 > guard:
            return "duration (wall-clock guard: the device stalled)"
        try:
            samples = dev.read(0.2)
        except DeviceClosed:
            return "end of data"
        for s in samples:
            if t_first is None:
                t_first = s.t_s
            if duration_s is not None and s.t_s - t_first >= duration_s:
                return "duration"
            writer.write(s)
            summary.rows += 1
            summary.span_s = s.t_s - t_first
    return "stop (signal)"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="ahrs-record",
        description="Record what a device sends into a replay CSV (t,gx..gz,ax..az,mx..mz,temp; s, rad/s, "
        "m/s^2, uT, deg C). Ctrl-C or SIGTERM end it cleanly.",
    )
    ap.add_argument("url", metavar="DEVICE_URL", help="device URL, e.g. vn100:///dev/ttyUSB0 or sim://?realtime=0")
    ap.add_argument("-o", "--output", required=True, metavar="FILE.csv",
                    help="recording to write (FILE.mcap or DIR/: a rosbag2 bag)")
    ap.add_argument("--duration", type=float, metavar="S", help="stop after S seconds of data")
    ap.add_argument("--force", action="store_true", help="overwrite FILE.csv if it exists")
    ap.add_argument("--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    args = ap.parse_args(argv)
    if args.duration is not None and not args.duration > 0:
        ap.error("--duration must be > 0")
    logging.basicConfig(level=args.log_level, format="%(levelname)s %(name)s: %(message)s")

    stop = threading.Event()
    restore = []
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            restore.append((sig, signal.signal(sig, lambda *_: stop.set())))
    try:
        summary = record(args.url, args.output, args.duration, stop, force=args.force)
    except DeviceUrlError as e:
        print(f"ahrs-record: {e}", file=sys.stderr)
        return 2
    except ValueError as e:  # service.ros2_bag.BagError: a bag that cannot be written
        print(f"ahrs-record: {e}", file=sys.stderr)
        return 1
    except FileExistsError:
        print(f"ahrs-record: {args.output} exists (use --force to overwrite)", file=sys.stderr)
        return 1
    except (DeviceOpenError, OSError) as e:
        print(f"ahrs-record: {e}", file=sys.stderr)
        return 1
    finally:
        for sig, old in restore:
            signal.signal(sig, old)
    print(summary.text(), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

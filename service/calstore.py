"""The calibration that survives: load at start, save on change, keep the previous good one.

One :class:`CalibrationStore` per device file (``<state_dir>/<device>.calibration.json`` or
the device's ``calibration_file``):

* :meth:`CalibrationStore.load`: the file, else ``<file>.bak``, else None. A file that
  cannot be read as a calibration, or holds one the daemon cannot use for heading
  (:func:`calib.persistence.check_usable`: a field strength that is no Earth field), is
  moved aside to ``<file>.corrupt-<UTC timestamp>``
  (with a warning), so the next save does not overwrite the evidence and the service goes
  on from the last good one. A file the system will not let us read (permissions, a
  directory in its place, an I/O error) is not corrupt: it is left where it is, the
  backup is tried, and saves are refused while it stays unreadable, so a good
  calibration behind a permission error is never replaced.
* :meth:`CalibrationStore.save`: the current file becomes ``<file>.bak`` (hard link, or a
  copy where links are not possible, so the file never disappears), then
  :func:`calib.persistence.save_calibration` writes the new one atomically (temp file,
  fsync, rename, fsync of the directory): a kill -9 at any moment leaves the old or the new
  file, never a torn one.

Records pass through unchanged, the calibration bank and the gyro and accelerometer models
included (schema 3; a schema-1 or schema-2 file loads, and after the first save stays as
``<file>.bak`` as it was).

:class:`BackgroundSaver` runs the writes (fsync can take long on an SD card) on its own
thread so that a save never stalls a device thread.
"""

from __future__ import annotations

import datetime as _dt
import logging
import os
import queue
import shutil
import threading
import time
from pathlib import Path
from typing import Callable

from calib.atomicfile import temp_file_pattern
from calib.persistence import (
    CalibrationFileError,
    CalibrationFileUnreadable,
    CalibrationRecord,
    check_usable,
    load_calibration,
    save_calibration,
)
from drivers.threadname import name_os_thread

__all__ = ["CalibrationStore", "BackgroundSaver", "utc_now_iso"]

log = logging.getLogger("ahrsd.calibration")


def utc_now_iso() -> str:
    return _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()


def _stamp() -> str:
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")


class CalibrationStore:
    """Load and save one device's calibration file (thread-safe)."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.bak = self.path.with_name(self.path.name + ".bak")
        self._lock = threading.Lock()
        self.last_saved_unix_s: float | None = None
        self.saves = 0
        self.save_errors = 0
        self.loaded_from: Path | None = None
        self.unreadable: str | None = None  # why the main file could not be read at load, or None
        self.read_only: str | None = None  # why the file's directory cannot be written (probe_writable), or None

    # -- loading --------------------------------------------------------------------------
    def _move_aside(self, p: Path, why: str) -> None:
        target = p.with_name(f"{p.name}.corrupt-{_stamp()}")
        n = 1
        while target.exists():
            target = p.with_name(f"{p.name}.corrupt-{_stamp()}-{n}")
            n += 1
        try:
            os.replace(p, target)
            log.warning("calibration file %s is unusable (%s); moved aside to %s", p, why, target.name)
        except OSError as e:
            log.warning("calibration file %s is unusable (%s) and could not be moved aside: %s", p, why, e)

    def _remove_stale_temp_files(self) -> None:
        """Temp files a killed save left behind (``.<file>.*.tmp``, ``<file>.bak.tmp``):
        never a calibration anyone reads, so they go (at load, before any save runs)."""
        d = self.path.parent
        if not d.is_dir():
            return
        for p in (*d.glob(temp_file_pattern(self.path)), *d.glob(temp_file_pattern(self.bak)),
                  self.bak.with_name(self.bak.name + ".tmp")):
            try:
                if p.is_file():
                    p.unlink()
                    log.info("removed %s, left by an interrupted save", p)
            except OSError as e:
                log.warning("could not remove %s, left by an interrupted save: %s", p, e)

    def load(self) -> CalibrationRecord | None:
        """The saved calibration, the backup when the file is missing or corrupt, or None
        (temp files of interrupted saves are removed first)."""
        with self._lock:
            self._remove_stale_temp_files()
            for p in (self.path, self.bak):
                if not p.exists():
                    continue
                try:
                    rec = check_usable(load_calibration(p), str(p))
                except CalibrationFileUnreadable as e:
                    # not corrupt: leave it, and do not overwrite it later
                    if p == self.path:
                        self.unreadable = str(e)
                    log.error("calibration file %s cannot be read (%s): left in place; saves are refused "
                              "until it can be read", p, e)
                    continue
                except CalibrationFileError as e:
                    self._move_aside(p, str(e))
                    continue
                if p == self.bak:
                    log.warning("using the previous calibration %s (the main file was missing or unusable)", p)
                else:
                    models = [name for name, m in (("mag", rec.calibration), ("gyro", rec.gyro),
                                                   ("accel", rec.accel)) if m is not None]
                    log.info("loaded calibration %s (source %s, created %s, %d in the bank, models: %s)",
                             p, rec.source, rec.created_utc, len(rec.bank), ", ".join(models))
                self.loaded_from = p
                return rec
            log.info("no saved calibration at %s: starting from defaults", self.path)
            return None

    # -- saving ---------------------------------------------------------------------------
    def _backup_current(self) -> None:
        if not self.path.exists():
            return
        tmp = self.bak.with_name(self.bak.name + ".tmp")
        try:
            if tmp.exists():
                tmp.unlink()
            try:
                os.link(self.path, tmp)
            except OSError:
                shutil.copy2(self.path, tmp)
                with open(tmp, "rb") as f:
                    os.fsync(f.fileno())
            os.replace(tmp, self.bak)
        except OSError as e:
            log.warning("could not keep a backup of %s: %s", self.path, e)

    def probe_writable(self) -> str | None:
        """Can saves be written beside the file? None if so, else why not (also kept in
        :attr:`read_only`: saves are then refused without touching the disk)."""
        d = self.path.parent
        probe = d / f".{self.path.name}.write-test-{os.getpid()}"
        try:
            d.mkdir(parents=True, exist_ok=True)
            probe.write_bytes(b"")
            probe.unlink()
        except OSError as e:
            self.read_only = f"{d} is not writable: {e.strerror or e}"
        else:
            self.read_only = None
        return self.read_only

    def _still_unreadable(self) -> bool:
        try:
            with open(self.path, "rb") as f:
                f.read(1)
        except FileNotFoundError:
            return False  # gone (moved away by the user): a save may write a new one
        except OSError:
            return True
        return False

    def save(self, record: CalibrationRecord) -> None:
        """Write ``record`` (previous file kept as ``.bak``); raises CalibrationFileError."""
        with self._lock:
            if self.read_only is not None:
                raise CalibrationFileError(f"{self.path}: not saved: {self.read_only}")
            if self.unreadable is not None:
                if self._still_unreadable():
                    self.save_errors += 1
                    raise CalibrationFileError(f"{self.path}: not saved: the existing file could not be read "
                                               f"({self.unreadable}); fix it or move it away")
                self.unreadable = None
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
            except OSError as e:
                self.save_errors += 1
                raise CalibrationFileError(f"{self.path}: cannot create the directory: {e}") from None
            self._backup_current()
            try:
                save_calibration(self.path, record)
            except CalibrationFileError:
                self.save_errors += 1
                raise
            self.last_saved_unix_s = time.time()
            self.saves += 1


class BackgroundSaver:
    """One thread that performs saves submitted by the device threads, in order."""

    def __init__(self) -> None:
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="ahrsd-saver", daemon=True)
        self._started = False

    def start(self) -> None:
        if not self._started:
            self._thread.start()
            self._started = True

    def submit(self, store: CalibrationStore, record: CalibrationRecord,
               on_done: Callable[[Exception | None], None] | None = None) -> None:
        if not self._started:
            self.start()
        self._q.put((store, record, on_done))

    def _run(self) -> None:
        name_os_thread()
        while True:
            item = self._q.get()
            if item is None:
                return
            store, record, on_done = item
            err: Exception | None = None
            try:
                store.save(record)
                log.info("saved calibration %s", store.path)
            except Exception as e:  # noqa: BLE001 - logged, reported, never fatal
                err = e
                log.error("could not save calibration: %s", e)
            if on_done is not None:
                try:
                    on_done(err)
                except Exception:  # noqa: BLE001
                    log.exception("save completion callback failed")

    def stop(self, timeout_s: float = 1.0) -> None:
        """Finish the pending saves (up to ``timeout_s``) and end the thread."""
        if self._started:
            self._q.put(None)
            self._thread.join(timeout_s)

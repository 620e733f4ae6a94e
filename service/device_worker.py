"""One device's thread: read samples, step the filter, hand one record per step to every sink.

The thread owns the device and the filter: nothing else touches the filter, so commands
from Zenoh are queued here and executed between two read batches. Each filter step goes
through the device's :class:`service.output.OutputPipeline` (mounting, compensated field,
change events, once) and the record to every :class:`service.output.Sink`: the Zenoh
channel, and the Rerun sink when it is on. Everything slow goes elsewhere: encoding and
putting to the publisher thread (:class:`service.zenoh_io.DeviceChannel`), file writes to
:class:`service.calstore.BackgroundSaver`, Rerun to its own buffers and thread.

States (``status.state``):

``connecting``   opening the device;
``opened``       open, no sample yet;
``streaming``    samples arrive (liveliness token ``<prefix>/alive`` declared);
``stalled``      open, but no sample for 1 s (token undeclared until samples resume);
``disconnected`` the driver lost the port and is reopening it itself (token undeclared);
``retrying``     opening failed, next attempt after a back-off (``retry_delay_s`` doubling
                 up to ``retry_max_delay_s``; ``retry_max_attempts`` bounds the attempts);
``failed``       given up (bad URL, or ``retry_max_attempts`` reached); the thread ends,
                 the other devices go on;
``ended``        a finite source (file, sim with a duration) reached its end;
``stopped``      the daemon is stopping.

Latency stamp: ``host_mono_s`` is ``time.monotonic()`` (CLOCK_MONOTONIC, shared by every
process of the machine) taken right after ``read()`` returned the batch holding the
sample; it travels in the attitude/imu message so a subscriber on the same machine
computes the end-to-end latency as ``time.monotonic() - host_mono_s``.
"""

from __future__ import annotations

import datetime as _dt
import enum
import logging
import math
import queue
import threading
import time
from typing import Any, Callable

import numpy as np

from ahrs.filter import AhrsFilter
from ahrs.types import AhrsOutput, CalStatus
from calib.model import HardSoftIron
from calib.persistence import CalibrationFileError, CalibrationRecord, check_usable, load_calibration
from calib.sensor_model import ImuCalibration, MagModel, refine_mag_model
from drivers.base import Counters, Drops
from drivers.flow import Backoff
from drivers.threadname import name_os_thread
from service.calstore import BackgroundSaver, CalibrationStore, utc_now_iso
from service.config import DeviceConfig
from service.edge import EdgeCorrection
from service.output import EventKind, Mounting, OutputPipeline, Sink
from service.payloads import calibration_dict

__all__ = ["DeviceWorker", "WorkerState", "FilterHealth", "COMMANDS", "open_device_default"]

log = logging.getLogger("ahrsd.device")

COMMANDS = ("reset_calibration", "freeze", "unfreeze", "save", "load", "write_device")
READ_TIMEOUT_S = 0.1
STALL_TIMEOUT_S = 1.0
ON_CHANGE_MIN_INTERVAL_S = 0.1  # calibration "on change" publications at most 10 Hz


class WorkerState(enum.StrEnum):
    """The device thread's states (``status.state``; see the module docstring)."""

    CONNECTING = "connecting"
    OPENED = "opened"
    STREAMING = "streaming"
    STALLED = "stalled"
    DISCONNECTED = "disconnected"
    RETRYING = "retrying"
    FAILED = "failed"
    ENDED = "ended"
    STOPPED = "stopped"


class FilterHealth(enum.StrEnum):
    """``status.filter.health``."""

    INITIALISING = "initialising"  # no output yet
    STALE = "stale"  # no samples arrive
    UNCERTAIN = "uncertain"  # an attitude sigma over 10 deg
    OK = "ok"


def open_device_default(url: str) -> Any:
    """:func:`drivers.open_device`: a driver per URL scheme."""
    from drivers import open_device

    return open_device(url)


def _permanent_error(e: BaseException) -> bool:
    """Errors that no retry will cure: a bad URL or parameter."""
    from drivers.base import DeviceUrlError

    return isinstance(e, (DeviceUrlError, ValueError, TypeError)) and not isinstance(e, OSError)


def _truthy(v: Any) -> bool:
    if isinstance(v, bool):
        return v
    return str(v).strip().lower() in ("1", "true", "yes", "on")


class DeviceWorker:
    """The reader + filter thread of one device (see the module docstring)."""

    def __init__(self, cfg: DeviceConfig, *, state_dir: Any, commands_enabled: bool, saver: BackgroundSaver,
                 today: _dt.date | None = None, opener: Callable[[str], Any] = open_device_default,
                 rerun_sink: Sink | None = None,
                 rerun_text_fn: Callable[[str, str, str], None] | None = None, config_dict: dict[str, Any] | None = None,
                 t0_mono: float | None = None):
        self.cfg = cfg
        self.name = cfg.name
        self.commands_enabled = commands_enabled
        self.saver = saver
        self.opener = opener
        self.rerun_text_fn = rerun_text_fn if cfg.rerun else None
        self.config_dict = config_dict or {}
        self.mounting = Mounting(cfg.mounting.quat_wxyz)
        self.pipeline = OutputPipeline(cfg.name, self.mounting)
        # the Zenoh channel first (attach), then Rerun: the latency-sensitive sink goes first
        self._extra_sinks: tuple[Sink, ...] = (rerun_sink,) if rerun_sink is not None and cfg.rerun else ()
        self.sinks: tuple[Sink, ...] = self._extra_sinks
        # filter steps and sink writes that raised: counted and logged, rate-limited
        self._errors = Counters(("drops_filter_error", "drops_sink_error", "drops_sensor_model_error"))
        self._drops = Drops(self._errors, log, cfg.name)
        self.store = CalibrationStore(cfg.calibration_path(state_dir))
        self.last_save_error: str | None = None  # the last save's error until one succeeds
        self.channel: Any = None
        self._t0 = time.monotonic() if t0_mono is None else t0_mono
        today = today or _dt.date.today()
        self.settings = cfg.filter_settings(today)
        self.filter = AhrsFilter(self.settings)
        rec = self.store.load()
        # the sensor models, applied to every sample before the filter (service.edge); the
        # filter calibrates the magnetometer's readings mapped to the reference temperature,
        # starting from the model's reference calibration
        self.edge = EdgeCorrection(rec.imu_calibration() if rec is not None else None, cfg.name, log)
        if self.edge.gyro_bias_removed:
            self.filter.set_gyro_modelled(True)
        if rec is not None and self.edge.cal.mag is not None:
            self.filter.load_calibration(self.edge.cal.mag.reference, rec.field_uT, bank=rec.bank)
        if not self.edge.cal.empty:
            log.info("%s: sensor models applied to every sample: %s", self.name, self.edge.describe())
        self._loaded_record = rec
        self._models_cache: tuple[Any, ...] = (None, None, None)
        if self.store.probe_writable() is not None:
            # a read-only state directory: run on what was loaded, without saving
            log.warning("%s: %s; the calibration %s, but nothing will be saved", self.name, self.store.read_only,
                        "was loaded" if rec is not None else "starts from defaults")
        self._saved_revision = self.filter.calibration_revision
        # the first save comes no earlier than save_interval_s after the start, like every
        # later one (rate limit); a stop saves at once whatever the interval
        self._last_save_mono = time.monotonic()
        self._cmds: queue.SimpleQueue = queue.SimpleQueue()
        self._stop = threading.Event()
        self._device: Any = None
        self._device_lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name=f"ahrsd-dev-{cfg.name}", daemon=True)
        # state, read by other threads (plain attribute writes are atomic under the GIL)
        self._state = WorkerState.CONNECTING
        self._state_changed = False
        self.last_error: str | None = None
        self.heartbeat = time.monotonic()
        self.samples = 0
        self.attempts = 0
        self.last_out: AhrsOutput | None = None
        self.last_sample_mono: float | None = None
        self.last_t_s: float | None = None
        self._last_temp: float | None = None
        self._alive = False
        self._status_snapshot: dict[str, Any] = {}
        self._cal_snapshot: dict[str, Any] = {}
        self._rate_prev: tuple[float, int] = (time.monotonic(), 0)
        self._rate_hz = 0.0
        self._last_cal_rev = -1
        self._last_cal_pub = -math.inf
        self._next_status = 0.0
        self._refresh_snapshots(time.monotonic())

    @property
    def state(self) -> WorkerState:
        return self._state

    @state.setter
    def state(self, value: WorkerState) -> None:
        if value != self._state:
            self._state = value
            self._state_changed = True  # status goes out at once (device thread, _periodic)

    # -- life cycle (daemon's thread) -------------------------------------------------------
    def attach(self, channel: Any) -> None:
        """The device's Zenoh channel: its replies, status and calibration, and a sink."""
        self.channel = channel
        self.sinks = (channel, *self._extra_sinks)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        """Ask the thread to end; closes the device so a blocked read returns at once."""
        self._stop.set()
        with self._device_lock:
            dev = self._device
        if dev is not None:
            try:
                dev.close()
            except Exception:  # noqa: BLE001
                log.exception("%s: closing the device failed", self.name)

    def join(self, timeout_s: float) -> bool:
        if self._thread.ident is None:  # never started
            return True
        self._thread.join(timeout_s)
        return not self._thread.is_alive()

    @property
    def thread_alive(self) -> bool:
        return self._thread.is_alive()

    @property
    def finished(self) -> bool:
        done = (WorkerState.FAILED, WorkerState.ENDED, WorkerState.STOPPED)
        return self.state in done and not self._thread.is_alive()

    # -- snapshots for the queryables (any thread) -------------------------------------------
    def status_snapshot(self) -> dict[str, Any]:
        return self._status_snapshot

    def calibration_snapshot(self) -> dict[str, Any]:
        return self._cal_snapshot

    def config_snapshot(self) -> dict[str, Any]:
        return self.config_dict

    # -- commands (called on a Zenoh thread) ---------------------------------------------------
    def submit_command(self, name: str, args: dict[str, Any], query: Any) -> None:
        def refuse(why: str) -> None:
            self.channel.reply(query, {"ok": False, "command": name, "device": self.name, "refused": why})

        if not self.commands_enabled:
            return refuse("commands are disabled; set [commands] enabled = true in the config")
        if name not in COMMANDS:
            return refuse(f"unknown command; known: {', '.join(COMMANDS)}")
        if not self._thread.is_alive():
            return refuse(f"device thread is not running (state {self.state})")
        if name == "load":
            path = args.get("path", args.get("value"))
            if not isinstance(path, str) or not path:
                return refuse("load needs a calibration file path: parameter path=FILE or payload {\"path\": FILE}")
            try:
                # file I/O here, not on the device thread
                args = dict(args, _record=check_usable(load_calibration(path), path))
            except CalibrationFileError as e:
                return refuse(str(e))
        self._cmds.put((name, args, query))

    def _run_commands(self) -> None:
        while True:
            try:
                name, args, query = self._cmds.get_nowait()
            except queue.Empty:
                return
            try:
                reply = self._execute(name, args, query)
            except Exception as e:  # noqa: BLE001 - a failed command is answered, never fatal
                log.exception("%s: command %s failed", self.name, name)
                reply = {"ok": False, "error": f"{type(e).__name__}: {e}"}
            if reply is not None:
                reply.setdefault("command", name)
                reply.setdefault("device", self.name)
                self.channel.reply(query, reply)

    def _execute(self, name: str, args: dict[str, Any], query: Any) -> dict[str, Any] | None:
        f = self.filter
        if name == "reset_calibration":
            f.reset_calibration()
            self._after_cal_change()
            log.info("%s: calibration reset by command", self.name)
            return {"ok": True, "message": "calibration reset to defaults; learning starts anew",
                    "revision": f.calibration_revision, "learning_enabled": f.learning_enabled}
        if name in ("freeze", "unfreeze"):
            f.set_learning(name == "unfreeze")
            self._after_cal_change()
            log.info("%s: calibration learning %s by command", self.name, "resumed" if name == "unfreeze" else "frozen")
            return {"ok": True, "learning_enabled": f.learning_enabled,
                    "message": "learning resumed" if f.learning_enabled else "learning frozen"}
        if name == "save":
            record = self._record()
            rev = f.calibration_revision

            def done(err: Exception | None) -> None:
                self._note_save(err)
                if err is None:
                    self._saved_revision = rev
                    self.channel.reply(query, {"ok": True, "command": name, "device": self.name,
                                               "file": str(self.store.path), "revision": rev, "message": "saved"})
                else:
                    self.channel.reply(query, {"ok": False, "command": name, "device": self.name,
                                               "file": str(self.store.path), "error": str(err)})

            self._last_save_mono = time.monotonic()
            self.saver.submit(self.store, record, done)
            return None
        if name == "load":
            rec: CalibrationRecord = args["_record"]
            # the file's models replace the active ones; a sensor the file has none for
            # keeps its own (an accelerometer fit leaves the gyro's and the magnetometer's
            # models, and the filter's calibration, as they are)
            loaded, cur = rec.imu_calibration(), self.edge.cal
            new = ImuCalibration(gyro=loaded.gyro or cur.gyro, accel=loaded.accel or cur.accel,
                                 mag=loaded.mag or cur.mag)
            self.edge.set(new)
            if loaded.gyro is not None:
                # the readings now lose another bias: the one learned so far no longer applies
                f.set_gyro_modelled(self.edge.gyro_bias_removed)
            if rec.calibration is not None:
                f.load_calibration(new.mag.reference, rec.field_uT, bank=rec.bank)
            self._after_cal_change()
            log.info("%s: calibration loaded by command from %s; sensor models: %s", self.name,
                     args.get("path", args.get("value")), self.edge.describe())
            est = f.calibration_estimate()
            return {"ok": True, "message": "calibration loaded", "path": args.get("path", args.get("value")),
                    "C": np.asarray(est.C).tolist(), "b_uT": np.asarray(est.b_uT).tolist(),
                    "mag_loaded": rec.calibration is not None, "sensor_models": self.edge.active,
                    "revision": f.calibration_revision}
        if name == "write_device":
            with self._device_lock:
                dev = self._device
            if dev is None or not getattr(dev, "connected", False):
                return {"ok": False, "refused": f"device not connected (state {self.state})"}
            est = f.calibration_estimate()
            cal = HardSoftIron(est.C, est.b_uT)
            save = _truthy(args.get("save", False))
            models = self.edge.cal
            # the device's registers hold constants: a model that depends on temperature
            # (the magnetometer's included: the filter's C, b hold at 25 C only) is refused
            dependent = [s for s in ("gyro", "accel", "mag")
                         if getattr(models, s) is not None and getattr(models, s).depends_on_temperature]
            if dependent:
                return {"ok": False, "refused": (
                    f"the {', '.join(dependent)} model{'s depend' if len(dependent) > 1 else ' depends'} on "
                    "temperature: the device's compensation registers (23 magnetometer, 25 accelerometer, 84 gyro) "
                    "hold constants only; nothing was written")}
            from drivers.base import DeviceNotConnected, NotSupportedError

            gyro = None if models.gyro is None else models.gyro.at(None)
            accel = None if models.accel is None else models.accel.at(None)
            try:
                if gyro is None and accel is None:
                    msg = dev.write_mag_calibration(cal, save=save)
                else:
                    msg = dev.write_imu_calibration(cal, gyro=gyro, accel=accel, save=save)
            except (NotSupportedError, DeviceNotConnected) as e:
                return {"ok": False, "refused": str(e)}
            log.info("%s: calibration written into the device (save=%s): %s", self.name, save, msg)
            reply = {"ok": True, "message": str(msg), "saved_in_device": save, "C": cal.C.tolist(),
                     "b_uT": cal.b_uT.tolist()}
            for s_name, lin in (("gyro", gyro), ("accel", accel)):
                if lin is not None:
                    reply[s_name] = {"C": lin.matrix.tolist(), "bias": lin.bias.tolist()}
            return reply
        return {"ok": False, "refused": f"unknown command; known: {', '.join(COMMANDS)}"}  # pragma: no cover

    def _after_cal_change(self) -> None:
        # the queryable shows the change before the command's reply goes out; the
        # publication follows at once (at most 10 Hz)
        self._cal_snapshot = self._calibration_dict()
        self._last_cal_rev = -1

    # -- calibration records -----------------------------------------------------------------
    def _active_mag_model(self) -> MagModel:
        """The whole magnetometer model now: the loaded one (None: none) refined by what
        the filter learned on the readings mapped to its reference temperature
        (:func:`calib.sensor_model.refine_mag_model`), cached while neither changes."""
        learned, slope, rng = self.edge.mag_learned(self.filter.calibration_estimate())
        key = (np.concatenate([learned.params(), np.ravel(slope if slope is not None else [])]).tobytes(), rng)
        cached_key, cached_cal, model = self._models_cache
        if cached_key != key or cached_cal is not self.edge.cal:
            model = refine_mag_model(self.edge.cal.mag, learned, slope, range_C=rng)
            self._models_cache = (key, self.edge.cal, model)
        return model

    def _active_models(self) -> ImuCalibration:
        return ImuCalibration(self.edge.cal.gyro, self.edge.cal.accel, self._active_mag_model())

    def _record(self) -> CalibrationRecord:
        """What a save writes: the gyro and accelerometer models as loaded, the
        magnetometer's refined (never dropped), with the filter's field, sigma and bank."""
        est = self.filter.calibration_estimate()
        temp = self._last_temp
        return CalibrationRecord.from_models(
            self._active_models(),
            field_uT=est.field_uT,
            b_sigma_uT=np.asarray(est.b_sigma_uT, dtype=float),
            device=self.name,
            created_utc=utc_now_iso(),
            source="online",
            temperature_C=temp if temp is None else float(temp),
            bank=self.filter.calibration_bank,
        )

    def _maybe_save(self, now: float) -> None:
        if self.store.read_only is not None:
            return  # shown in status as calibration_save_error
        rev = self.filter.calibration_revision
        if rev == self._saved_revision or now - self._last_save_mono < self.cfg.save_interval_s:
            return
        try:
            record = self._record()
        except ValueError as e:  # e.g. a singular C: keep the last good file
            log.warning("%s: not saving the calibration: %s", self.name, e)
            self._last_save_mono = now
            return
        self._saved_revision = rev
        self._last_save_mono = now

        def done(err: Exception | None) -> None:
            self._note_save(err)
            if err is not None and self._saved_revision == rev:
                self._saved_revision = -1  # not saved: try again after save_interval_s

        self.saver.submit(self.store, record, done)

    def _note_save(self, err: Exception | None) -> None:
        """A save finished (saver thread): its error, if any, is shown in status until a
        save succeeds (``calibration_save_error``; failures counted in
        ``calibration_save_errors``)."""
        if err is None:
            self.last_save_error = None
        else:
            self.last_save_error = str(err)
            log.error("%s: calibration not saved: %s", self.name, err)

    def final_save(self) -> None:
        """At shutdown, on the caller's thread: save if changed since the last save."""
        if self.filter.calibration_revision == self._saved_revision:
            return
        if self.store.read_only is not None:
            log.warning("%s: calibration not saved at shutdown: %s", self.name, self.store.read_only)
            return
        try:
            self.store.save(self._record())
            self._saved_revision = self.filter.calibration_revision
            log.info("%s: calibration saved to %s at shutdown", self.name, self.store.path)
        except (CalibrationFileError, ValueError) as e:
            log.error("%s: could not save the calibration at shutdown: %s", self.name, e)

    # -- the thread ----------------------------------------------------------------------------
    def _note(self, level: str, msg: str) -> None:
        """A state change: to the log and, when Rerun is on, to ``<device>/log``."""
        log.log(logging.WARNING if level == "warning" else logging.INFO, "%s: %s", self.name, msg)
        if self.rerun_text_fn is not None:
            try:
                self.rerun_text_fn(self.name, level.upper(), msg)
            except Exception:  # noqa: BLE001 - debugging aid only
                pass

    def _set_alive(self, alive: bool) -> None:
        if alive != self._alive:
            self._alive = alive
            if self.channel is not None:
                self.channel.set_alive(alive)

    def _wait(self, seconds: float) -> None:
        """Sleep (stoppable) while still answering commands and publishing status."""
        end = time.monotonic() + seconds
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= end:
                return
            self.heartbeat = now
            self._run_commands()
            self._periodic(now)
            self._stop.wait(min(0.1, end - now))

    def _run(self) -> None:
        name_os_thread()
        try:
            self._loop()
        except Exception as e:  # noqa: BLE001 - a bug in one device never takes the daemon down
            log.exception("%s: device thread crashed", self.name)
            self.state = WorkerState.FAILED
            self.last_error = f"{type(e).__name__}: {e}"
        finally:
            self._set_alive(False)
            if self.state not in (WorkerState.FAILED, WorkerState.ENDED):
                self.state = WorkerState.STOPPED
            self._drain_commands()
            self._refresh_snapshots(time.monotonic())
            if self.channel is not None:
                self.channel.publish_status(self._status_snapshot)

    def _drain_commands(self) -> None:
        while True:
            try:
                name, _args, query = self._cmds.get_nowait()
            except queue.Empty:
                return
            self.channel.reply(query, {"ok": False, "command": name, "device": self.name,
                                       "refused": f"device thread ended (state {self.state})"})

    @property
    def filter_errors(self) -> int:
        """Filter steps that raised (the sample was dropped)."""
        return self._errors.get("drops_filter_error")

    @property
    def sink_errors(self) -> int:
        """Sink writes that raised (that sink missed the record)."""
        return self._errors.get("drops_sink_error")

    def _loop(self) -> None:
        backoff = Backoff(self.cfg.retry_delay_s, self.cfg.retry_max_delay_s)
        while not self._stop.is_set():
            self.state = WorkerState.CONNECTING
            self.attempts += 1
            try:
                dev = self.opener(self.cfg.url)
            except Exception as e:  # noqa: BLE001 - classified below
                self.last_error = f"{type(e).__name__}: {e}"
                if _permanent_error(e):
                    log.error("%s: cannot open %s: %s (not retrying)", self.name, self.cfg.url, e)
                    self.state = WorkerState.FAILED
                    return
                if self.cfg.retry_max_attempts is not None and self.attempts >= self.cfg.retry_max_attempts:
                    log.error("%s: cannot open %s after %d attempts: %s; giving up", self.name, self.cfg.url,
                              self.attempts, e)
                    self.state = WorkerState.FAILED
                    return
                delay = backoff.next_delay()
                log.warning("%s: cannot open %s: %s; retrying in %.1f s", self.name, self.cfg.url, e, delay)
                self.state = WorkerState.RETRYING
                self._wait(delay)
                continue
            with self._device_lock:
                self._device = dev
            if self._stop.is_set():
                dev.close()
                return
            log.info("%s: opened %s", self.name, self.cfg.url)
            backoff.reset()
            try:
                ended = self._stream(dev)
            except Exception as e:  # noqa: BLE001 - e.g. OSError from a port that vanished
                if self._stop.is_set():
                    ended = False
                else:
                    self.last_error = f"{type(e).__name__}: {e}"
                    delay = backoff.next_delay()
                    log.warning("%s: device error: %s; reopening in %.1f s", self.name, e, delay)
                    self._set_alive(False)
                    self._close_device()
                    self.state = WorkerState.RETRYING
                    self._wait(delay)
                    continue
            self._close_device()
            if ended:
                log.info("%s: end of data from %s", self.name, self.cfg.url)
                self.state = WorkerState.ENDED
            return

    def _close_device(self) -> None:
        with self._device_lock:
            dev, self._device = self._device, None
        if dev is not None:
            try:
                dev.close()
            except Exception:  # noqa: BLE001
                log.exception("%s: closing the device failed", self.name)

    def _stream(self, dev: Any) -> bool:
        """Read until stop (False) or the end of a finite source (True)."""
        from drivers.base import DeviceClosed

        self.state = WorkerState.OPENED
        f = self.filter
        step = f.step
        record = self.pipeline.step
        edge = self.edge
        sink_writers = tuple((sink, getattr(sink, "write_many", None)) for sink in self.sinks)
        drops = self._drops
        mono_clock = time.monotonic
        wall_clock = time.time
        while not self._stop.is_set():
            try:
                batch = dev.read(READ_TIMEOUT_S)
            except DeviceClosed:
                return not self._stop.is_set()
            mono = mono_clock()
            unix = wall_clock()
            self.heartbeat = mono
            if batch:
                self.last_sample_mono = mono
                if not self._alive:
                    self.state = WorkerState.STREAMING
                    self._set_alive(True)
                    self._note("info", "streaming")
                recs = []
                for s in batch:
                    try:
                        s = edge.apply(s)
                    except ValueError as e:  # counted, logged, never fatal
                        drops.drop("sensor_model_error", f"sensor models failed at t={s.t_s!r}: {e}")
                        continue
                    try:
                        out = step(s.t_s, s.gyro_rad_s, s.accel_m_s2, s.mag_uT, s.temp_C)
                    except Exception as e:  # noqa: BLE001 - counted, logged, never fatal
                        drops.drop("filter_error", f"filter step failed at t={s.t_s!r}: {e}")
                        continue
                    if s.temp_C is not None:
                        self._last_temp = s.temp_C
                    rec = record(s, out, mono, unix)
                    if rec.events:
                        self._on_events(rec.events)
                    recs.append(rec)
                if recs:
                    # per batch, not per sample: the counts, and one write per sink (a sink
                    # with write_many takes the batch in one call: the Zenoh channel queues
                    # it with one lock and one wake-up of its publisher)
                    self.samples += len(recs)
                    self.last_t_s = recs[-1].t_s
                    for r in reversed(recs):
                        if r.out is not None:
                            self.last_out = r.out
                            break
                    for sink, many in sink_writers:
                        if many is not None:
                            try:
                                many(recs)
                            except Exception as e:  # noqa: BLE001 - a sink never stops the filter
                                drops.drop("sink_error", f"{type(sink).__name__} failed: {e}", n=len(recs))
                            continue
                        for rec in recs:
                            try:
                                sink.write(rec)
                            except Exception as e:  # noqa: BLE001 - a sink never stops the filter
                                drops.drop("sink_error", f"{type(sink).__name__} failed: {e}")
            elif not getattr(dev, "connected", True):
                if self.state != WorkerState.DISCONNECTED:
                    self.state = WorkerState.DISCONNECTED
                    self._set_alive(False)
                    self._note("warning", "device disconnected; the driver is reopening it")
            elif self._alive and self.last_sample_mono is not None and mono - self.last_sample_mono > STALL_TIMEOUT_S:
                self.state = WorkerState.STALLED
                self._set_alive(False)
                self._note("warning", f"no sample for {mono - self.last_sample_mono:.1f} s")
            self._run_commands()
            self._periodic(mono)
        return False

    def _on_events(self, events) -> None:
        """A calibration status change goes out on ``<prefix>/calibration`` at once (at most
        10 Hz), as a new revision does."""
        for ev in events:
            if ev.kind is EventKind.CALIBRATION:
                self._last_cal_rev = -1

    # -- periodic work (device thread) -----------------------------------------------------------
    def _periodic(self, now: float) -> None:
        rev = self.filter.calibration_revision
        if rev != self._last_cal_rev and now - self._last_cal_pub >= ON_CHANGE_MIN_INTERVAL_S:
            self._publish_calibration(now)
        if now >= self._next_status or self._state_changed:
            self._state_changed = False
            self._next_status = now + self.cfg.status_interval_s
            self._refresh_snapshots(now)
            if self.channel is not None:
                self.channel.publish_status(self._status_snapshot)
            if now - self._last_cal_pub >= self.cfg.status_interval_s * 0.5:
                self._publish_calibration(now, refresh=False)
        self._maybe_save(now)

    def _publish_calibration(self, now: float, refresh: bool = True) -> None:
        if refresh:
            self._cal_snapshot = self._calibration_dict()
        self._last_cal_rev = self.filter.calibration_revision
        self._last_cal_pub = now
        if self.channel is not None:
            self.channel.publish_calibration(self._cal_snapshot)

    def _calibration_dict(self) -> dict[str, Any]:
        f = self.filter
        try:
            models = self._active_models()
        except ValueError as e:  # a learned C the loaded model cannot be refined with: shown without it
            log.warning("%s: the magnetometer model cannot be refined with the filter's calibration: %s",
                        self.name, e)
            models = ImuCalibration(self.edge.cal.gyro, self.edge.cal.accel, None)
        return calibration_dict(self.name, f.calibration_estimate(), learning_enabled=f.learning_enabled,
                                revision=f.calibration_revision, file=str(self.store.path),
                                last_saved_unix_s=self.store.last_saved_unix_s, bank=f.calibration_bank,
                                models=models)

    def _refresh_snapshots(self, now: float) -> None:
        t_prev, n_prev = self._rate_prev
        if now - t_prev >= 0.5:
            self._rate_hz = (self.samples - n_prev) / (now - t_prev)
            self._rate_prev = (now, self.samples)
        with self._device_lock:
            dev = self._device
        drv_stats: dict[str, int] = {}
        connected = False
        if dev is not None:
            try:
                drv_stats = dict(dev.stats)
                connected = bool(dev.connected)
            except Exception:  # noqa: BLE001
                pass
        out = self.last_out
        est = self.filter.calibration_estimate()
        self._cal_snapshot = self._calibration_dict()
        pub = self.channel.stats if self.channel is not None else {}
        drops = {k[len("drops_"):]: v for k, v in drv_stats.items() if k.startswith("drops_")}
        for kind, n in (pub.get("dropped_oldest") or {}).items():
            drops[f"publish_queue_{kind}"] = n
        drops["filter_error"] = self.filter_errors
        drops["sensor_model_error"] = self._errors.get("drops_sensor_model_error")
        if out is None:
            health = FilterHealth.INITIALISING
        elif not self._alive:
            health = FilterHealth.STALE
        elif float(np.max(out.attitude_sigma_deg)) > 10.0:
            health = FilterHealth.UNCERTAIN
        else:
            health = FilterHealth.OK
        self._status_snapshot = {
            "device": self.name,
            "url": self.cfg.url,
            "state": self.state,
            "connected": connected,
            "streaming": self._alive,
            "uptime_s": now - self._t0,
            "input_rate_hz": self._rate_hz,
            "samples": self.samples,
            "last_sample_age_s": None if self.last_sample_mono is None else max(0.0, now - self.last_sample_mono),
            "t_s": self.last_t_s,
            "drops": drops,
            "driver": drv_stats,
            "filter": {
                "health": health,
                "initialised": out is not None,
                "errors": self.filter_errors,
                "stats": dict(getattr(self.filter, "stats", {}) or {}),
                "attitude_sigma_deg": None if out is None else [float(x) for x in out.attitude_sigma_deg],
                "mag_disturbed": None if out is None else bool(out.mag_disturbed),
                "accel_disturbed": None if out is None else bool(out.accel_disturbed),
            },
            "publish": pub,
            "sensor_models": self.edge.status(),
            "cal_status": int(est.status),
            "cal_status_name": CalStatus(int(est.status)).name,
            "cal_status_reason": est.status_reason,
            "learning": str(est.learning),
            "learning_enabled": self.filter.learning_enabled,
            "mag_delay_s": float(self.filter.mag_delay_s),
            "calibration_revision": self.filter.calibration_revision,
            "calibration_file": str(self.store.path),
            "calibration_saves": self.store.saves,
            "calibration_save_errors": self.store.save_errors,
            "calibration_save_error": (f"saving off: {self.store.read_only}" if self.store.read_only is not None
                                       else self.last_save_error),
            "open_attempts": self.attempts,
            "last_error": self.last_error,
            "host_unix_s": time.time(),
        }

"""``ahrsd``: one process, one or more devices, months of uptime.

:class:`Daemon` composes, per device, a driver and the filter (:class:`DeviceWorker`, one
thread each), the Zenoh entities (:class:`DeviceChannel`, one publisher thread each), the
calibration files (:class:`CalibrationStore`, written by one :class:`BackgroundSaver`),
optionally a Rerun sink and, with ``[ros2] enabled``, a ROS 2 sink on the same Zenoh
session (:mod:`service.ros2_sink`); the Zenoh channel, the Rerun sink and the ROS 2 sink are
all :class:`service.output.Sink` s, fed by the worker's one output pipeline. :func:`run` is the
whole life of the daemon, callable from tests; :mod:`service.daemon_cli` only parses
arguments and installs signal handlers.

Exit codes (:class:`ExitCode`):

== ===================================================================================
0  clean stop: SIGTERM/SIGINT, ``--duration`` elapsed, or every source ended (files)
1  unexpected internal error
2  configuration error (bad key, type, range; bad Zenoh/Rerun settings; bad arguments)
3  every device failed (bad URL, or ``retry_max_attempts`` reached for all)
4  the Zenoh session could not be opened (port in use, bad endpoint)
5  the state directory cannot be created (a read-only one is a warning: calibrations load, nothing is saved)
== ===================================================================================
"""

from __future__ import annotations

import datetime as _dt
import enum
import logging
import os
import threading
import time
from pathlib import Path
from typing import Any, Callable

from service.calstore import BackgroundSaver
from service.config import ConfigError, DaemonConfig, config_to_dict, device_to_dict
from service.device_worker import DeviceWorker, open_device_default
from service.sdnotify import Notifier, watchdog_interval_s
from service.zenoh_io import DeviceChannel, ZenohOpenError, open_session

__all__ = ["ExitCode", "StartupError", "Daemon", "run"]

log = logging.getLogger("ahrsd")

STOP_BUDGET_S = 1.6  # everything in shutdown() within this (the promise is 2 s)


class ExitCode(enum.IntEnum):
    OK = 0
    INTERNAL = 1
    CONFIG = 2
    ALL_DEVICES_FAILED = 3
    ZENOH = 4
    STATE_DIR = 5


class StartupError(RuntimeError):
    def __init__(self, code: ExitCode, message: str):
        super().__init__(message)
        self.code = code


class Daemon:
    """The running service. ``start()``, then ``run_until_stopped()`` (or ``run()``), then
    ``shutdown()``; ``request_stop()`` may be called from any thread or a signal handler."""

    def __init__(self, config: DaemonConfig, *, opener: Callable[[str], Any] = open_device_default,
                 notifier: Notifier | None = None, env: dict[str, str] | None = None,
                 today: _dt.date | None = None):
        self.config = config
        self.opener = opener
        self.notifier = notifier if notifier is not None else Notifier(env=env)
        self.env = os.environ if env is None else env
        self.today = today
        self.workers: dict[str, DeviceWorker] = {}
        self.channels: dict[str, DeviceChannel] = {}
        self.session: Any = None
        self.rerun: Any = None
        self.ros2_node: Any = None
        self.ros2_sinks: dict[str, Any] = {}
        self.saver = BackgroundSaver()
        self._stop = threading.Event()
        self._started = False
        self._shut = False
        self.t0 = time.monotonic()
        self.exit_reason = "running"
        self.external_stop: threading.Event | None = None

    # -- start ----------------------------------------------------------------------------
    def start(self) -> None:
        """Open everything; raises :class:`StartupError` (with the exit code) on failure."""
        cfg = self.config
        try:
            self._start(cfg)
        except BaseException:
            self.shutdown()
            raise
        self._started = True
        names = ", ".join(f"{w.name} ({w.cfg.url})" for w in self.workers.values())
        from ahrs import kernel

        log.info("ahrsd started: %d device(s): %s; zenoh %s; filter kernel %s", len(self.workers), names,
                 cfg.zenoh.effective().get("listen"), kernel.KERNEL)
        self.notifier.ready(status=f"running {len(self.workers)} device(s)")

    def _start(self, cfg: DaemonConfig) -> None:
        try:
            cfg.state_dir.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise StartupError(ExitCode.STATE_DIR, f"state directory {cfg.state_dir} is not usable: {e}") from None
        # a read-only state directory is each device's store's business (probe_writable):
        # its calibrations load, the device runs without saving and says so in status
        today = self.today or _dt.date.today()
        cfg_dict = config_to_dict(cfg, redact=True)
        common = {k: v for k, v in cfg_dict.items() if k != "devices"}
        rerun_text_fn = None
        if cfg.rerun.spec is not None:
            try:
                from service.rerun_sink import RerunSettings, RerunSink

                self.rerun = RerunSink(cfg.rerun.spec, app_id=cfg.rerun.app_id, settings=RerunSettings(
                    segment_mb=cfg.rerun.segment_mb, keep_segments=cfg.rerun.keep_segments))
                rerun_text_fn = self.rerun.log_text
            except ValueError as e:
                raise StartupError(ExitCode.CONFIG, f"key 'rerun.spec': {e}") from None
            except Exception as e:  # noqa: BLE001 - a debugging aid must not stop the service
                log.error("Rerun sink %r could not start (%s); running without it", cfg.rerun.spec, e)
                self.rerun = None
        for i, dcfg in enumerate(cfg.devices):
            try:
                w = DeviceWorker(dcfg, state_dir=cfg.state_dir, commands_enabled=cfg.commands.enabled,
                                 saver=self.saver, today=today, opener=self.opener, rerun_sink=self.rerun,
                                 rerun_text_fn=rerun_text_fn,
                                 config_dict=dict(common, device=device_to_dict(dcfg, cfg.state_dir)), t0_mono=self.t0)
            except (ValueError, TypeError) as e:
                raise StartupError(ExitCode.CONFIG, f"{cfg.source}: devices[{i}] ({dcfg.name}): {e}") from None
            self.workers[dcfg.name] = w
        try:
            self.session = open_session(cfg.zenoh)
        except ConfigError as e:
            raise StartupError(ExitCode.CONFIG, str(e)) from None
        except ZenohOpenError as e:
            raise StartupError(ExitCode.ZENOH, str(e)) from None
        for name, w in self.workers.items():
            ch = DeviceChannel(self.session, name, w.cfg.key_prefix, binary=w.cfg.encoding == "binary",
                               queue_size=cfg.zenoh.queue_size, publish_imu=w.cfg.publish_imu,
                               status_fn=w.status_snapshot, calibration_fn=w.calibration_snapshot,
                               config_fn=w.config_snapshot, command_fn=w.submit_command,
                               attitude_rate_hz=w.cfg.attitude_rate_hz)
            self.channels[name] = ch
            w.attach(ch)
        if cfg.ros2.enabled:
            self._mount_ros2(cfg)
        self.saver.start()
        for w in self.workers.values():
            w.start()

    def _mount_ros2(self, cfg: DaemonConfig) -> None:
        """``[ros2] enabled``: one ROS 2 node on the session, and per device a sink after the
        Zenoh channel (and Rerun) in the worker's sinks (:mod:`service.ros2_sink`)."""
        from service.ros2_sink import Ros2DeviceSink, Ros2Node

        self.ros2_node = Ros2Node(self.session, cfg.ros2)
        for name, w in self.workers.items():
            sink = Ros2DeviceSink(self.ros2_node, name, w.cfg.ros2, settings=w.settings,
                                  queue_size=cfg.zenoh.queue_size)
            self.ros2_sinks[name] = sink
            w.sinks = (*w.sinks, sink)  # read by the device thread when it starts streaming
            self.channels[name].ros2_stats = lambda sink=sink: sink.stats  # in status.publish.ros2
        log.info("ROS 2 (%s, domain %d): node %s/%s; %s", cfg.ros2.mode, cfg.ros2.domain_id, cfg.ros2.namespace,
                 cfg.ros2.node_name, ", ".join(f"{s.imu.name} {s.mag.name}" for s in self.ros2_sinks.values()))

    # -- running ----------------------------------------------------------------------------
    def request_stop(self, reason: str = "stop requested") -> None:
        if not self._stop.is_set():
            self.exit_reason = reason
        self._stop.set()

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def _watchdog_ok(self, max_age_s: float) -> bool:
        now = time.monotonic()
        running = [w for w in self.workers.values() if not w.finished]
        return bool(running) and all(w.thread_alive and now - w.heartbeat < max_age_s for w in running)

    def run_until_stopped(self, duration_s: float | None = None) -> ExitCode:
        """Wait for a stop request, the duration, or the end of every device; returns the code."""
        deadline = None if duration_s is None else time.monotonic() + duration_s
        wd = watchdog_interval_s(self.env)
        wd_period = None if wd is None else wd / 2.0
        next_ping = time.monotonic()
        wd_stuck = False
        last_states: dict[str, str] = {}
        while not self._stop.is_set():
            if self.external_stop is not None and self.external_stop.is_set():
                self.exit_reason = "stop event"
                return ExitCode.OK
            now = time.monotonic()
            if deadline is not None and now >= deadline:
                self.exit_reason = f"duration {duration_s:g} s elapsed"
                return ExitCode.OK
            if self.workers and all(w.finished for w in self.workers.values()):
                if all(w.state == "failed" for w in self.workers.values()):
                    self.exit_reason = "all devices failed"
                    log.error("every device failed: %s",
                              "; ".join(f"{w.name}: {w.last_error}" for w in self.workers.values()))
                    return ExitCode.ALL_DEVICES_FAILED
                self.exit_reason = "every source ended"
                return ExitCode.OK
            if wd_period is not None and now >= next_ping:
                ok = self._watchdog_ok(max(wd_period, 1.0))
                if ok:
                    self.notifier.watchdog()
                if ok == wd_stuck:  # log transitions only
                    wd_stuck = not ok
                    if wd_stuck:
                        log.error("a device thread is stuck: not pinging the systemd watchdog")
                    else:
                        log.warning("device threads loop again: pinging the systemd watchdog")
                next_ping = now + wd_period
            states = {n: w.state for n, w in self.workers.items()}
            if states != last_states:
                last_states = states
                self.notifier.status(", ".join(f"{n} {s}" for n, s in states.items()))
            wait = 0.1
            if deadline is not None:
                wait = min(wait, max(0.0, deadline - now))
            self._stop.wait(wait)
        return ExitCode.OK

    # -- stop ------------------------------------------------------------------------------
    def shutdown(self) -> None:
        """Save, close devices, undeclare Zenoh, close the session: within ~2 s. Idempotent."""
        if self._shut:
            return
        self._shut = True
        t_end = time.monotonic() + STOP_BUDGET_S
        self.notifier.stopping()
        log.info("ahrsd stopping (%s)", self.exit_reason)
        for w in self.workers.values():
            w.stop()
        for w in self.workers.values():
            if not w.join(max(0.05, t_end - 0.6 - time.monotonic())):
                log.warning("%s: device thread did not stop in time", w.name)
        self.saver.stop(max(0.05, t_end - 0.5 - time.monotonic()))
        for w in self.workers.values():
            if not w.thread_alive:
                w.final_save()
            else:
                log.error("%s: not saving at shutdown: its thread is still running", w.name)
        for ch in self.channels.values():
            ch.close(timeout_s=max(0.05, min(0.3, t_end - 0.2 - time.monotonic())))
        for sink in self.ros2_sinks.values():
            sink.close(timeout_s=max(0.05, min(0.2, t_end - 0.15 - time.monotonic())))
        if self.ros2_node is not None:
            self.ros2_node.close()
            self.ros2_node = None
        if self.rerun is not None:
            self._close_rerun(max(0.05, t_end - 0.1 - time.monotonic()))
        if self.session is not None:
            try:
                self.session.close()
            except Exception:  # noqa: BLE001
                log.exception("closing the Zenoh session failed")
            self.session = None
        self.notifier.close()
        log.info("ahrsd stopped")

    def _close_rerun(self, timeout_s: float) -> None:
        sink = self.rerun
        self.rerun = None
        t = threading.Thread(target=sink.close, name="ahrsd-rerun-close", daemon=True)
        t.start()
        t.join(timeout_s)
        if t.is_alive():
            log.warning("Rerun sink did not flush within %.1f s; leaving it", timeout_s)

    def __enter__(self) -> "Daemon":
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()


def run(config: DaemonConfig, *, duration_s: float | None = None, stop_event: threading.Event | None = None,
        opener: Callable[[str], Any] = open_device_default, daemon_ready: Callable[[Daemon], None] | None = None,
        env: dict[str, str] | None = None) -> int:
    """The daemon's whole life; returns the exit code. ``stop_event`` lets a test stop it."""
    d = Daemon(config, opener=opener, env=env)
    try:
        d.start()
    except StartupError as e:
        log.error("%s", e)
        return int(e.code)
    if daemon_ready is not None:
        daemon_ready(d)
    if stop_event is not None:
        d.external_stop = stop_event
    try:
        code = d.run_until_stopped(duration_s)
    except Exception:  # noqa: BLE001
        log.exception("internal error")
        code = ExitCode.INTERNAL
    finally:
        d.shutdown()
    return int(code)


def state_path(config: DaemonConfig, device: str) -> Path:
    """The calibration file a device uses (for tools and tests)."""
    for dcfg in config.devices:
        if dcfg.name == device:
            return dcfg.calibration_path(config.state_dir)
    raise KeyError(device)

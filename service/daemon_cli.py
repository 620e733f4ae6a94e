"""``ahrsd``: command-line entry point (argument parsing, logging, signals; nothing else).

    ahrsd                                   # embedded default: simulated IMU, Zenoh on 127.0.0.1:7447
    ahrsd --config /etc/ahrsd/ahrs.toml     # real use
    ahrsd --device vn100:///dev/ttyUSB0?baud=115200 --state-dir /tmp/ahrs
    ahrsd --config ahrs.toml --print-config # the effective configuration as TOML

Exit codes: see :class:`service.daemon.ExitCode` (0 clean, 2 config, 3 all devices
failed, 4 Zenoh, 5 state directory, 1 internal error).
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading

from service.config import ConfigError, apply_overrides, config_to_toml, load_config, load_default_config
from service.daemon import Daemon, ExitCode, StartupError

__all__ = ["main", "build_parser", "setup_logging"]

log = logging.getLogger("ahrsd")

# syslog priorities for journald's "<N>" line prefixes (sd-daemon(3))
_PRIORITY = {logging.DEBUG: 7, logging.INFO: 6, logging.WARNING: 4, logging.ERROR: 3, logging.CRITICAL: 2}


class _JournalFormatter(logging.Formatter):
    """Under systemd (``$JOURNAL_STREAM`` set) journald stamps the time; the ``<N>`` prefix
    carries the level so ``journalctl -p warning`` works."""

    def format(self, record: logging.LogRecord) -> str:
        prio = _PRIORITY.get(record.levelno, 6)
        return f"<{prio}>{record.name}: {super().format(record)}"


def setup_logging(level: str) -> None:
    handler = logging.StreamHandler(sys.stderr)
    if os.environ.get("JOURNAL_STREAM"):
        handler.setFormatter(_JournalFormatter("%(message)s"))
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)-7s %(name)s: %(message)s"))
    handler._ahrsd = True  # type: ignore[attr-defined]
    root = logging.getLogger()
    for h in list(root.handlers):
        if getattr(h, "_ahrsd", False):  # ours from an earlier main() in this process
            root.removeHandler(h)
    root.addHandler(handler)
    root.setLevel(getattr(logging, level.upper(), logging.INFO))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="ahrsd",
        description="AHRS daemon: attitude and heading with online magnetometer calibration, published over Zenoh.",
        epilog="Exit codes: 0 clean stop, 1 internal error, 2 configuration error, 3 every device failed, "
               "4 Zenoh session failed to open, 5 state directory unusable.",
    )
    p.add_argument("--config", metavar="FILE", help="TOML configuration (default: the embedded default)")
    p.add_argument("--print-config", action="store_true", help="print the effective configuration as TOML and exit")
    p.add_argument("--device", action="append", metavar="[NAME=]URL",
                   help="device URL (repeatable); replaces the configured devices")
    p.add_argument("--state-dir", metavar="DIR", help="where calibrations are kept")
    p.add_argument("--zenoh-listen", action="append", metavar="ENDPOINT",
                   help="Zenoh listen endpoint (repeatable), e.g. tcp/127.0.0.1:7447")
    p.add_argument("--zenoh-connect", action="append", metavar="ENDPOINT", help="Zenoh endpoint to connect to (repeatable)")
    p.add_argument("--rerun", metavar="SPEC", help="Rerun sink: off | save:FILE.rrd | connect[:URL] | spawn[:PORT]")
    p.add_argument("--log-level", choices=("debug", "info", "warning", "error"))
    p.add_argument("--enable-commands", action="store_true", default=None,
                   help="accept control commands on <prefix>/cmd/* (overrides commands.enabled)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (tests, benchmarks)")
    return p


def _load(args: argparse.Namespace):
    cfg = load_config(args.config) if args.config else load_default_config()
    return apply_overrides(cfg, devices=args.device, state_dir=args.state_dir, zenoh_listen=args.zenoh_listen,
                           zenoh_connect=args.zenoh_connect, rerun=args.rerun, log_level=args.log_level,
                           commands_enabled=args.enable_commands)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.duration is not None and not args.duration > 0:
        print("ahrsd: --duration must be > 0", file=sys.stderr)
        return int(ExitCode.CONFIG)
    try:
        cfg = _load(args)
    except ConfigError as e:
        print(f"ahrsd: configuration error: {e}", file=sys.stderr)
        return int(ExitCode.CONFIG)
    if args.print_config:
        sys.stdout.write(config_to_toml(cfg))
        return int(ExitCode.OK)
    setup_logging(cfg.log_level)
    daemon = Daemon(cfg)

    def on_signal(signum: int, _frame: object) -> None:
        daemon.request_stop(f"signal {signal.Signals(signum).name}")

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, on_signal)
        signal.signal(signal.SIGINT, on_signal)
    try:
        daemon.start()
    except StartupError as e:
        log.error("%s", e)
        return int(e.code)
    code = ExitCode.INTERNAL
    try:
        code = daemon.run_until_stopped(args.duration)
    except Exception:  # noqa: BLE001
        log.exception("internal error")
        code = ExitCode.INTERNAL
    finally:
        daemon.shutdown()
    log.info("exit code %d (%s)", int(code), daemon.exit_reason)
    return int(code)


if __name__ == "__main__":
    sys.exit(main())

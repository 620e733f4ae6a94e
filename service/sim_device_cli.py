"""``ahrs-sim-device``: a fake VN-100 on a pseudo-terminal (no hardware needed).

Prints the port path on stdout (one line), then streams a simulated IMU into it in real
time until Ctrl-C or SIGTERM, answering VN-100 register commands.  Open it with
``vn100://<path>`` (or ``vn100+binary://<path>`` with ``--binary``).
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

from drivers.sim import SCENARIOS
from drivers.fake_vn100 import FakeVn100
from drivers.vn100_ascii import ASCII_RATES_HZ

__all__ = ["main"]


def _floats3(text: str) -> tuple[float, float, float]:
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected bx,by,bz numbers, got {text!r}") from None
    if len(v) != 3:
        raise argparse.ArgumentTypeError(f"expected 3 numbers, got {len(v)}")
    return v  # type: ignore[return-value]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="ahrs-sim-device",
        description="A fake VN-100 on a pseudo-terminal: prints the port path, then streams a simulated IMU "
        "until Ctrl-C/SIGTERM, answering register commands.",
    )
    ap.add_argument("--binary", action="store_true", help="stream binary packets (default: ASCII $VNIMU)")
    ap.add_argument("--rate", type=int, default=200, metavar="HZ",
                    help=f"output rate, Hz (ASCII: {', '.join(map(str, ASCII_RATES_HZ))}; binary: 800/N); default 200")
    ap.add_argument("--scenario", default="tumble", choices=sorted(SCENARIOS), help="motion (default tumble)")
    ap.add_argument("--seed", type=int, default=1, help="simulator seed (default 1)")
    ap.add_argument("--ascii-output", default="imu", choices=["imu", "ymr", "qmr", "mar"],
                    help="ASCII sentence when not --binary (default imu)")
    ap.add_argument("--hard-iron", type=_floats3, metavar="BX,BY,BZ", help="simulated hard iron, uT")
    ap.add_argument("--speed", type=float, default=1.0, metavar="X",
                    help="simulated time runs X times faster than real time (use with --binary: device time)")
    ap.add_argument("--link", metavar="PATH", help="create the port symlink here (default: a temporary directory)")
    ap.add_argument("--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    args = ap.parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(levelname)s %(name)s: %(message)s")
    try:
        fake = FakeVn100(binary=args.binary, rate_hz=args.rate, scenario=args.scenario, seed=args.seed,
                         hard_iron_uT=args.hard_iron, ascii_output=args.ascii_output, link_path=args.link,
                         speed=args.speed)
    except (ValueError, FileExistsError) as e:
        print(f"ahrs-sim-device: {e}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        fake.start()
    except OSError as e:
        print(f"ahrs-sim-device: cannot create the pty: {e}", file=sys.stderr)
        return 1
    try:
        print(fake.port_path, flush=True)
        scheme = "vn100+binary" if args.binary else "vn100"
        print(f"ahrs-sim-device: streaming {args.scenario} at {args.rate} Hz; open it with {scheme}://{fake.port_path}",
              file=sys.stderr, flush=True)
        while not stop.wait(0.5):
            pass
    finally:
        fake.stop()
    print(f"ahrs-sim-device: stopped ({len(fake.commands)} commands answered)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

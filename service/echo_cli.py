"""``ahrs-echo``: print what ``ahrsd`` publishes, one line per sample, for humans and scripts.

    ahrs-echo                                  # everything under ahrs/** on tcp/127.0.0.1:7447
    ahrs-echo 'ahrs/imu0/attitude' --count 10
    ahrs-echo 'ahrs/imu0/status' --query       # ask the queryable instead of subscribing
    ahrs-echo 'ahrs/imu0/cmd/load?path=/var/lib/ahrsd/good.json' --query
    ahrs-echo 'ahrs/*/alive' --liveliness      # devices coming and going

Each line is ``KEY PAYLOAD``; a JSON payload is printed as it came, a binary one
(``encoding = "binary"``) is decoded to the same JSON fields first. With ``--liveliness``
the line is ``KEY PUT`` (appeared) or ``KEY DELETE`` (gone). Exit code 0, or 1 when
``--query`` got no reply / ``--count`` was not reached before ``--timeout``.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time

import zenoh

from service.payloads import decode_binary, is_binary

__all__ = ["main", "format_payload", "client_config"]


def client_config(connect: list[str], listen: list[str] | None = None) -> zenoh.Config:
    """A peer that connects to ``connect``, listens nowhere (or on ``listen``), no multicast."""
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps("peer"))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps(listen or []))
    c.insert_json5("connect/endpoints", json.dumps(connect))
    return c


def format_payload(raw: bytes) -> str:
    """The payload as one line of text: JSON as is, binary decoded to JSON."""
    if is_binary(raw):
        try:
            return json.dumps(decode_binary(raw), separators=(",", ":"))
        except ValueError as e:
            return json.dumps({"undecodable": str(e), "hex": raw.hex()})
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        return json.dumps({"hex": raw.hex()})


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="ahrs-echo", description="Print ahrsd's Zenoh publications, one line per sample.")
    p.add_argument("key", nargs="?", default="ahrs/**", help="key expression (default ahrs/**)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="Zenoh endpoint of ahrsd (default tcp/127.0.0.1:7447; repeatable)")
    p.add_argument("--count", type=int, metavar="N", help="stop after N lines")
    p.add_argument("--query", action="store_true", help="do a get (queryables, commands) instead of subscribing")
    p.add_argument("--payload", metavar="TEXT", help="payload of the --query (e.g. '{\"path\": \"cal.json\"}')")
    p.add_argument("--liveliness", action="store_true", help="watch liveliness tokens (e.g. ahrs/*/alive)")
    p.add_argument("--timeout", type=float, default=None, metavar="S",
                   help="give up after S seconds (default: 5 for --query, none otherwise)")
    args = p.parse_args(argv)
    try:  # checked before any session: a bad expression is a usage error (exit 2)
        args.key = str(zenoh.KeyExpr.autocanonize(args.key))
    except Exception as e:  # zenoh.ZError
        print(f"ahrs-echo: {args.key!r} is not a Zenoh key expression: {e}", file=sys.stderr)
        return 2
    endpoints = args.connect or ["tcp/127.0.0.1:7447"]
    try:
        session = zenoh.open(client_config(endpoints))
    except Exception as e:  # zenoh.ZError
        print(f"ahrs-echo: cannot open a Zenoh session to {endpoints}: {e}", file=sys.stderr)
        return 1
    out = sys.stdout
    try:
        if args.query:
            return _query(session, args, out)
        return _subscribe(session, args, out)
    except KeyboardInterrupt:
        return 0
    finally:
        session.close()


def _query(session: zenoh.Session, args: argparse.Namespace, out) -> int:
    timeout = 5.0 if args.timeout is None else args.timeout
    deadline = time.monotonic() + timeout
    n = 0
    # a get right after opening can miss for ~0.2 s while the routes are learned: retry
    while n == 0 and time.monotonic() < deadline:
        # consolidation NONE: a wildcard query (ahrs/*/status) gets every device's reply
        kwargs = {"timeout": max(0.1, min(2.0, deadline - time.monotonic())),
                  "consolidation": zenoh.ConsolidationMode.NONE}
        if args.payload is not None:
            kwargs["payload"] = args.payload.encode()
        for reply in session.get(args.key, **kwargs):
            if reply.ok is not None:
                line = f"{reply.ok.key_expr} {format_payload(reply.ok.payload.to_bytes())}"
            else:
                line = f"{args.key} ERROR {format_payload(reply.err.payload.to_bytes())}"
            print(line, file=out, flush=True)
            n += 1
            if args.count is not None and n >= args.count:
                return 0
        if n == 0:
            time.sleep(0.2)
    if n == 0:
        print(f"ahrs-echo: no reply for {args.key} within {timeout:g} s", file=sys.stderr)
        return 1
    return 0


def _subscribe(session: zenoh.Session, args: argparse.Namespace, out) -> int:
    done = threading.Event()
    lock = threading.Lock()
    count = [0]

    def emit(line: str) -> None:
        with lock:
            if done.is_set():
                return
            try:
                print(line, file=out, flush=True)
            except (BrokenPipeError, ValueError):  # reader gone (e.g. `| head`)
                done.set()
                return
            count[0] += 1
            if args.count is not None and count[0] >= args.count:
                done.set()

    if args.liveliness:
        sub = session.liveliness().declare_subscriber(
            args.key, lambda s: emit(f"{s.key_expr} {str(s.kind).rsplit('.', 1)[-1]}"), history=True)
    else:
        sub = session.declare_subscriber(args.key, lambda s: emit(f"{s.key_expr} {format_payload(s.payload.to_bytes())}"))
    try:
        finished = done.wait(args.timeout) if args.timeout is not None else _wait_forever(done)
    finally:
        sub.undeclare()
    if args.count is not None and not finished:
        return 1
    return 0


def _wait_forever(done: threading.Event) -> bool:
    while not done.wait(0.5):
        pass
    return True


if __name__ == "__main__":
    sys.exit(main())

"""Parser throughput against the serial line rate.

    .venv/bin/python tests/bench/bench_parse.py [--n 20000]

At 921,600 baud (8N1: 10 bits a byte) a serial line carries at most 92,160 bytes/s.  The
VN-100's highest outputs: ASCII async output at 200 Hz (register 7 stops there), binary
output at 800 Hz (the IMU rate).  For each format this prints the pure parser's rate,
the driver pipeline's (framing, parsing, time stamping and flags, queueing; no I/O) and
an end-to-end rate through a real pty, in sentences (packets) per second and bytes per
second, and the margin over the line rate and over the device's highest output rate.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import os
import platform
import shlex
import sys
import threading
import time
import tty
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from metrics import cpu_model  # noqa: E402

from drivers import open_device  # noqa: E402
from drivers.vn100_ascii import format_vnimu, format_vnymr, parse_sentence  # noqa: E402
from drivers.vn100_binary import BINARY_OUTPUTS, BinaryDecoder, encode_packet  # noqa: E402

LINE_RATE_B_S = 921_600 / 10
VN_ASCII_MAX_HZ = 200
VN_BINARY_MAX_HZ = 800




def ascii_lines(n: int, kind: str) -> list[bytes]:
    rng = np.random.default_rng(1)
    out = []
    for _ in range(n):
        m, a, g = rng.normal(0, 30, 3), rng.normal(0, 5, 3), rng.normal(0, 1, 3)
        if kind == "imu":
            out.append(format_vnimu(m, a, g, 25.0 + rng.normal(), 101.3))
        else:
            out.append(format_vnymr(rng.uniform(-90, 90, 3), m, a, g))
    return out


def binary_packets(n: int) -> list[bytes]:
    rng = np.random.default_rng(2)
    layout = BINARY_OUTPUTS["imu"]
    out = []
    for k in range(n):
        m, a, g = rng.normal(0, 0.3, 3), rng.normal(0, 5, 3), rng.normal(0, 1, 3)
        values = {(0, 0): (k * 1_250_000,), (2, 1): tuple(m), (2, 2): tuple(a), (2, 3): tuple(g), (2, 4): (25.0,),
                  (2, 5): (101.3,)}
        out.append(encode_packet({(g_, b): values[(g_, b)] for g_ in layout for b in layout[g_]}))
    return out


def timed(fn, repeat: int = 3) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def row(name: str, items: int, nbytes: int, seconds: float, device_hz: int) -> str:
    ips, bps = items / seconds, nbytes / seconds
    return (f"  {name:<34} {ips:>10,.0f} /s {bps:>13,.0f} B/s   x{bps / LINE_RATE_B_S:>7.1f} line rate   "
            f"x{ips / device_hz:>7.1f} max output")


def pty_end_to_end(url_scheme: str, data: bytes, expect: int) -> float:
    """Seconds to move ``data`` through a pty into the driver until ``expect`` samples are read."""
    master, slave = os.openpty()
    tty.setraw(slave)
    dev = open_device(f"{url_scheme}://{os.ttyname(slave)}")
    try:
        def write():
            view = memoryview(data)
            while view:
                n = os.write(master, view[:4096])
                view = view[n:]

        got = 0
        t0 = time.perf_counter()
        th = threading.Thread(target=write, daemon=True)
        th.start()
        deadline = time.monotonic() + 60
        while got < expect and time.monotonic() < deadline:
            got += len(dev.read(0.5))
        dt = time.perf_counter() - t0
        th.join(5)
        if got < expect:
            print(f"  (pty: only {got} of {expect} samples arrived)")
        return dt
    finally:
        dev.close()
        os.close(master)
        os.close(slave)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=20_000, help="sentences/packets per figure (default 20000)")
    args = ap.parse_args(argv)
    n = args.n
    print(f"command: {shlex.join([sys.executable, *sys.argv])}")
    print(f"date:    {_dt.datetime.now().isoformat(timespec='seconds')}")
    print(f"machine: {platform.platform()}; CPU: {cpu_model()} ({os.cpu_count()} logical); Python {platform.python_version()}")
    print(f"line rate at 921,600 baud: {LINE_RATE_B_S:,.0f} B/s; VN-100 max output: ASCII {VN_ASCII_MAX_HZ} Hz, "
          f"binary {VN_BINARY_MAX_HZ} Hz")
    print()

    for kind in ("imu", "ymr"):
        lines = ascii_lines(n, kind)
        blob = b"".join(lines)
        print(f"ASCII VN{kind.upper()} ({len(blob) / n:.0f} bytes/sentence, {n} sentences):")
        t = timed(lambda: [parse_sentence(x) for x in lines])
        print(row("parse_sentence", n, len(blob), t, VN_ASCII_MAX_HZ))
        dev = open_device("vn100:loop://")
        chunks = [blob[i : i + 4096] for i in range(0, len(blob), 4096)]

        def pipeline():
            for c in chunks:
                dev._handle(c, time.monotonic())  # noqa: SLF001 (the reader thread's work, without I/O)
            while dev.read(0.0):
                pass

        t = timed(pipeline)
        dev.close()
        print(row("driver pipeline (no I/O)", n, len(blob), t, VN_ASCII_MAX_HZ))
        t = pty_end_to_end("vn100", blob, n)
        print(row("end to end through a pty", n, len(blob), t, VN_ASCII_MAX_HZ))
        print()

    packets = binary_packets(n)
    blob = b"".join(packets)
    print(f"binary imu layout ({len(blob) / n:.0f} bytes/packet, {n} packets):")
    chunks = [blob[i : i + 4096] for i in range(0, len(blob), 4096)]
    t = timed(lambda: [BinaryDecoder().feed(c, 0.0) for c in [blob]])
    print(row("BinaryDecoder.feed (one buffer)", n, len(blob), t, VN_BINARY_MAX_HZ))

    def chunked():
        d = BinaryDecoder()
        for c in chunks:
            d.feed(c, 0.0)

    t = timed(chunked)
    print(row("BinaryDecoder.feed (4 KiB chunks)", n, len(blob), t, VN_BINARY_MAX_HZ))
    dev = open_device("vn100+binary:loop://")

    def pipeline_bin():
        for c in chunks:
            dev._handle(c, time.monotonic())  # noqa: SLF001
        while dev.read(0.0):
            pass

    t = timed(pipeline_bin)
    dev.close()
    print(row("driver pipeline (no I/O)", n, len(blob), t, VN_BINARY_MAX_HZ))
    t = pty_end_to_end("vn100+binary", blob, n)
    print(row("end to end through a pty", n, len(blob), t, VN_BINARY_MAX_HZ))
    return 0


if __name__ == "__main__":
    sys.exit(main())

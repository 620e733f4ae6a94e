"""End-to-end latency of ahrsd: sample read from the device -> attitude received over Zenoh.

    .venv/bin/python tests/bench/bench_latency.py [--seconds 10] [--rates 200,800] [--encoding json]

For each rate, ``ahrsd`` runs as a real subprocess (``python -m service.daemon_cli``) with
the simulated IMU paced in real time (``sim://?rate=R&realtime=1``) and Zenoh on a free
loopback port; this process subscribes to ``ahrs/imu0/attitude`` over a real Zenoh
session. Every attitude message carries ``host_mono_s``: the host's CLOCK_MONOTONIC taken
right after ``Device.read()`` returned the batch holding the sample (shared by every
process of the machine), so the latency of a message is ``time.monotonic()`` at receipt
minus that. The first ``--warmup`` seconds are discarded.

Printed per rate: messages received vs expected, lost (sequence gaps), latency median /
p90 / p99 / max, the median of the first and of the last third of the run (a growing
backlog shows as a growing latency), the publication queue's high-water mark and drops
from the daemon's own status, and the daemon's CPU use.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import shlex
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from metrics import cpu_model, percentile  # noqa: E402

import zenoh  # noqa: E402

from service.payloads import decode_binary, is_binary  # noqa: E402
from service.testing import client_session, free_port, query_json, wait_until  # noqa: E402


def _cpu_s(pid: int) -> float | None:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None




def _zenoh_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("eclipse-zenoh")
    except PackageNotFoundError:
        return "?"


def bench_rate(rate: float, seconds: float, warmup: float, encoding: str, state_dir: Path) -> dict:
    port = free_port()
    cfg = state_dir / f"bench-{int(rate)}.toml"
    cfg.write_text(
        f'state_dir = "{state_dir}"\nlog_level = "warning"\n\n[zenoh]\nlisten = ["tcp/127.0.0.1:{port}"]\n'
        f'scouting = false\n\n[[devices]]\nname = "imu0"\nurl = "sim://?rate={rate:g}&seed=1&realtime=1"\n'
        f'encoding = "{encoding}"\n'
    )
    cmd = [sys.executable, "-m", "service.daemon_cli", "--config", str(cfg), "--duration", f"{seconds + warmup + 3:g}"]
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stderr=subprocess.PIPE)
    lat: list[tuple[float, float, int]] = []  # (receipt time, latency, seq)
    lock = threading.Lock()
    recording = threading.Event()

    def on_sample(s: zenoh.Sample) -> None:
        now = time.monotonic()
        raw = s.payload.to_bytes()
        d = decode_binary(raw) if is_binary(raw) else json.loads(raw)
        if recording.is_set():
            with lock:
                lat.append((now, now - d["host_mono_s"], d["seq"]))

    sess = None
    try:
        sess = wait_until(lambda: _try_session(port), 20.0, interval_s=0.2)
        if sess is None:
            raise RuntimeError(f"ahrsd did not come up: {proc.stderr.read().decode() if proc.poll() is not None else ''}")
        sub = sess.declare_subscriber("ahrs/imu0/attitude", on_sample)
        time.sleep(warmup)
        cpu0, t0 = _cpu_s(proc.pid), time.monotonic()
        recording.set()
        time.sleep(seconds)
        recording.clear()
        cpu1, t1 = _cpu_s(proc.pid), time.monotonic()
        st = query_json(sess, "ahrs/imu0/status")
        sub.undeclare()
    finally:
        if sess is not None:
            sess.close()
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
    with lock:
        rows = list(lat)
    lats_ms = [r[1] * 1e3 for r in rows]
    seqs = [r[2] for r in rows]
    lost = (seqs[-1] - seqs[0] + 1 - len(seqs)) if seqs else 0
    third = max(1, len(lats_ms) // 3)
    status = st[0] if st else {}
    pub = status.get("publish", {})
    return {
        "rate_hz": rate, "received": len(rows), "expected": int(rate * (t1 - t0)), "lost": lost,
        "median_ms": statistics.median(lats_ms), "p90_ms": percentile(lats_ms, 90), "p99_ms": percentile(lats_ms, 99),
        "max_ms": max(lats_ms), "first_third_median_ms": statistics.median(lats_ms[:third]),
        "last_third_median_ms": statistics.median(lats_ms[-third:]),
        "queue_high_water": pub.get("queue_high_water"), "queue_dropped": pub.get("dropped_oldest"),
        "input_rate_hz": status.get("input_rate_hz"),
        "cpu_pct": None if cpu0 is None or cpu1 is None else 100.0 * (cpu1 - cpu0) / (t1 - t0),
        "command": shlex.join(cmd),
    }


def _try_session(port: int):
    s = client_session(port)
    if query_json(s, "ahrs/imu0/status", timeout_s=0.5):
        return s
    s.close()
    return None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="measured seconds per rate (default 10)")
    ap.add_argument("--warmup", type=float, default=2.0, help="seconds discarded first (default 2)")
    ap.add_argument("--rates", default="200,800", help="comma-separated sample rates, Hz (default 200,800)")
    ap.add_argument("--encoding", choices=("json", "binary"), default="json")
    args = ap.parse_args()
    import tempfile

    print("# ahrsd end-to-end latency: Device.read() -> attitude received by a Zenoh subscriber (loopback)")
    print(f"# command: {shlex.join([sys.executable] + sys.argv)}")
    print(f"# date:    {dt.datetime.now(dt.timezone.utc).isoformat(timespec='seconds')}")
    print(f"# machine: {platform.node()} {platform.platform()}, {cpu_model()}, {os.cpu_count()} CPUs, "
          f"load avg {', '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(f"# python {platform.python_version()}, eclipse-zenoh {_zenoh_version()}, "
          f"encoding {args.encoding}, {args.seconds:g} s per rate after {args.warmup:g} s warm-up")
    results = []
    with tempfile.TemporaryDirectory(prefix="ahrsd-bench-") as tmp:
        for r in (float(x) for x in args.rates.split(",")):
            res = bench_rate(r, args.seconds, args.warmup, args.encoding, Path(tmp))
            results.append(res)
            print(f"# daemon:  {res['command']}")
    print()
    hdr = (f"{'rate Hz':>8} {'recv':>6} {'expect':>6} {'lost':>5} {'median ms':>9} {'p90 ms':>7} {'p99 ms':>7} "
           f"{'max ms':>7} {'1st 1/3':>8} {'last 1/3':>8} {'q high':>6} {'q drops':>8} {'CPU %':>6}")
    print(hdr)
    for r in results:
        drops = sum((r["queue_dropped"] or {}).values())
        cpu = "-" if r["cpu_pct"] is None else f"{r['cpu_pct']:.0f}"
        print(f"{r['rate_hz']:>8.0f} {r['received']:>6} {r['expected']:>6} {r['lost']:>5} {r['median_ms']:>9.3f} "
              f"{r['p90_ms']:>7.3f} {r['p99_ms']:>7.3f} {r['max_ms']:>7.2f} {r['first_third_median_ms']:>8.3f} "
              f"{r['last_third_median_ms']:>8.3f} {r['queue_high_water']!s:>6} {drops:>8} {cpu:>6}")
    print()
    ok = True
    for r in results:
        growing = r["last_third_median_ms"] > 2.0 * r["first_third_median_ms"] + 1.0
        short = r["received"] < 0.95 * r["expected"]
        verdict = "backlog GROWING" if growing else "no growing backlog"
        if short:
            verdict += f", only {r['received']}/{r['expected']} received"
        ok = ok and not growing and not short
        print(f"{r['rate_hz']:.0f} Hz: median {r['median_ms']:.3f} ms, p99 {r['p99_ms']:.3f} ms; {verdict}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

"""Soak: ahrsd fed fast file:// replays of long simulated recordings, with a subscriber.

    python tests/bench/bench_soak.py [--hours 24] [--devices 2] [--rate 100] [--rerun on|off|both]

Writes ``--devices`` recordings of ``--hours`` simulated hours each (the simulator's
``mixed`` scenario, seeds 1..N, at ``--rate`` Hz), then runs ``ahrsd`` as a real
subprocess (``python -m service.daemon_cli``) on them with ``file://...?realtime=0`` (as
fast as the filter goes) and Zenoh on a free loopback port; this process subscribes to
``ahrs/**`` over a real Zenoh session. Once with Rerun off and once saving an ``.rrd``
(``--rerun both``, the default). While it runs: the daemon's resident memory
(``/proc/PID/status`` VmRSS) against the simulated hours done (from ``status``), and the
attitude latency (``host_mono_s`` of each message: the host clock right after the
device read). At the end, every ``status`` and ``calibration`` message the daemon counts
as published must have arrived.

Printed per run: simulated hours, wall time, memory after warm-up (the first 20 % of the
run) and at the end, its growth per simulated hour (least-squares slope after warm-up;
target < 1 MB per simulated hour), status/calibration messages published vs received,
latency p99 over the first and the last third of the run, the .rrd size.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from metrics import header, percentile  # noqa: E402

from service.payloads import decode_binary, is_binary  # noqa: E402
from service.testing import free_port, query_json  # noqa: E402


def _rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        return None
    return None


def write_recording(path: Path, hours: float, rate_hz: float, seed: int) -> int:
    """A ``mixed`` scenario recording of ``hours`` at ``rate_hz``, written in chunks."""
    import numpy as np

    from drivers.recording import RecordingWriter
    from drivers.sample import Sample
    from drivers.sim import SimSettings, Simulator

    sim = Simulator(SimSettings(scenario="mixed", seed=seed, rate_hz=rate_hz))
    n_total = int(hours * 3600.0 * rate_hz)
    with open(path, "w", newline="") as f:
        w = RecordingWriter(f, flush_every=10_000)
        done = 0
        while done < n_total:
            ch = sim.generate(min(60_000, n_total - done))
            for i in range(len(ch.t_s)):
                m = ch.mag_uT[i]
                w.write(Sample(t_s=float(ch.t_s[i]), gyro_rad_s=ch.gyro_rad_s[i], accel_m_s2=ch.accel_m_s2[i],
                               mag_uT=None if np.isnan(m[0]) else m, temp_C=float(ch.temp_C[i])))
            done += len(ch.t_s)
    return n_total


def soak(recs: list[Path], hours: float, rate_hz: float, rerun: bool, tmp: Path) -> dict:
    port = free_port()
    rrd = tmp / "soak.rrd"
    devices = "".join(f'\n[[devices]]\nname = "imu{i}"\nurl = "file://{p}?realtime=0"\nstatus_interval_s = 1.0\n'
                      f'save_interval_s = 60\n' for i, p in enumerate(recs))
    cfg = tmp / "soak.toml"
    # this process listens and the daemon connects to it, so the subscriber is there
    # before the daemon's first publication
    cfg.write_text(f'state_dir = "{tmp / "state"}"\nlog_level = "warning"\n\n[zenoh]\n'
                   f'listen = []\nconnect = ["tcp/127.0.0.1:{port}"]\nscouting = false\n\n[rerun]\n'
                   f'spec = "{("save:" + str(rrd)) if rerun else "off"}"\n' + devices)
    cmd = [sys.executable, "-m", "service.daemon_cli", "--config", str(cfg)]
    env = dict(os.environ, PYTHONPATH=str(REPO))
    lock = threading.Lock()
    got: dict[str, dict[str, int]] = {}  # device -> kind -> messages received
    # device -> (received before the last status, what that status says was published before it)
    audit: dict[str, tuple[dict[str, int], dict[str, int]]] = {}
    lat: list[tuple[float, float]] = []  # (receipt time, latency s)

    def on_sample(s) -> None:
        now = time.monotonic()
        dev, _, kind = str(s.key_expr).removeprefix("ahrs/").partition("/")
        if kind in ("status", "calibration"):
            with lock:
                g = got.setdefault(dev, {"status": 0, "calibration": 0})
                if kind == "status":
                    pub = json.loads(s.payload.to_bytes()).get("publish", {}).get("published", {})
                    audit[dev] = (dict(g), {k: int(pub.get(k, 0)) for k in ("status", "calibration")})
                g[kind] += 1
        elif kind == "attitude":
            raw = s.payload.to_bytes()
            d = decode_binary(raw) if is_binary(raw) else json.loads(raw)
            with lock:
                lat.append((now, now - d["host_mono_s"]))

    import zenoh

    from service.echo_cli import client_config

    sess = zenoh.open(client_config([], listen=[f"tcp/127.0.0.1:{port}"]))
    sub = sess.declare_subscriber("ahrs/**", on_sample)
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stderr=subprocess.PIPE)
    mem: list[tuple[float, float]] = []  # (simulated hours done, RSS MB)
    try:
        while proc.poll() is None:
            time.sleep(2.0)
            rss = _rss_mb(proc.pid)
            replies = query_json(sess, "ahrs/*/status", timeout_s=1.0)
            if rss is not None and replies:
                done_h = sum(st.get("samples", 0) for st in replies) / rate_hz / 3600.0 / max(1, len(recs))
                mem.append((done_h, rss))
        wall = time.monotonic() - t0
        time.sleep(1.0)  # the last messages in flight
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(10)
        sub.undeclare()
        sess.close()
    err = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
    # the last status each device sent says how many of each kind were published before
    # it; the subscriber must have received as many before it
    published = {"status": 0, "calibration": 0}
    received = {"status": 0, "calibration": 0}
    for before, pub in audit.values():
        for k in published:
            published[k] += pub[k]
            received[k] += before[k]
    warm = [m for m in mem if m[0] >= 0.2 * (mem[-1][0] if mem else 0.0)]
    slope = None
    if len(warm) >= 3:
        xs, ys = [m[0] for m in warm], [m[1] for m in warm]
        mx, my = statistics.fmean(xs), statistics.fmean(ys)
        sxx = sum((x - mx) ** 2 for x in xs)
        slope = sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sxx if sxx > 0 else None
    third = max(1, len(lat) // 3)
    lats = [x[1] * 1e3 for x in lat]
    return {
        # exit 0: every file was replayed to its end
        "rerun": rerun, "exit": proc.returncode, "wall_s": wall,
        "sim_hours": hours if proc.returncode == 0 else (mem[-1][0] if mem else 0.0),
        "rss_warm_mb": warm[0][1] if warm else None, "rss_end_mb": mem[-1][1] if mem else None,
        "growth_mb_per_h": slope, "published": published, "received": received,
        "p99_first_ms": percentile(lats[:third], 99) if lats else None, "p99_last_ms": percentile(lats[-third:], 99) if lats else None,
        "attitude_received": len(lats),
        # the file being written and the earlier segments kept beside it (rerun.segment_mb)
        "rrd_mb": sum(f.stat().st_size for f in tmp.glob("soak*.rrd")) / 1e6 if rerun and rrd.exists() else None,
        "rrd_files": len(list(tmp.glob("soak*.rrd"))) if rerun else None,
        "stderr_tail": err.strip().splitlines()[-3:],
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=24.0, help="simulated hours per device (default 24)")
    ap.add_argument("--devices", type=int, default=2)
    ap.add_argument("--rate", type=float, default=100.0, help="sample rate of the recordings, Hz")
    ap.add_argument("--rerun", choices=("on", "off", "both"), default="both")
    args = ap.parse_args(argv)
    print(header(f"Soak: ahrsd on {args.devices} fast file:// replays of {args.hours:g} simulated h at {args.rate:g} Hz"))
    ok = True
    with tempfile.TemporaryDirectory(prefix="ahrsd-soak-") as d:
        tmp = Path(d)
        t0 = time.monotonic()
        recs = []
        for i in range(args.devices):
            p = tmp / f"rec{i}.csv"
            write_recording(p, args.hours, args.rate, seed=i + 1)
            recs.append(p)
        print(f"recordings written in {time.monotonic() - t0:.0f} s ({sum(p.stat().st_size for p in recs) / 1e6:.0f} MB)\n")
        print("| Rerun | exit | simulated h per device | wall s | RSS after warm-up / end (MB) | growth (MB per simulated h) "
              "| status pub / recv | calibration pub / recv | attitude recv | latency p99 first / last third (ms) "
              "| .rrd MB kept (files) |")
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        for rerun in {"on": (True,), "off": (False,), "both": (False, True)}[args.rerun]:
            r = soak(recs, args.hours, args.rate, rerun, tmp)
            growth = "n/a" if r["growth_mb_per_h"] is None else f"{r['growth_mb_per_h']:+.2f}"
            lost = {k: r["published"][k] - r["received"][k] for k in r["published"]}
            rrd = "-" if r["rrd_mb"] is None else f"{r['rrd_mb']:.0f} ({r['rrd_files']})"
            print(f"| {'on' if rerun else 'off'} | {r['exit']} | {r['sim_hours']:.2f} | {r['wall_s']:.0f} | "
                  f"{r['rss_warm_mb']:.0f} / {r['rss_end_mb']:.0f} | {growth} | "
                  f"{r['published']['status']} / {r['received']['status']} | "
                  f"{r['published']['calibration']} / {r['received']['calibration']} | {r['attitude_received']} | "
                  f"{r['p99_first_ms']:.1f} / {r['p99_last_ms']:.1f} | "
                  f"{rrd} |",
                  flush=True)
            if r["exit"] != 0:
                print(f"daemon stderr: {r['stderr_tail']}")
            ok = ok and r["exit"] == 0 and all(v <= 0 for v in lost.values()) and (
                r["growth_mb_per_h"] is None or r["growth_mb_per_h"] < 1.0)
    print("\ntargets: growth < 1 MB per simulated hour after warm-up, no status or calibration message lost, "
          "latency p99 unchanged from start to end")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())

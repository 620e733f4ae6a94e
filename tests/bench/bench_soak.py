"""Soak: ahrsd fed fast file:// replays of long simulated recordings, with a subscriber.

    python tests/bench/bench_soak.py [--hours 24] [--devices 2] [--rate 100] [--rerun on|off|both]
                                     [--max-wall-s S] [--log soak.jsonl]

Writes ``--devices`` recordings of ``--hours`` simulated hours each (the simulator's
``mixed`` scenario, seeds 1..N, at ``--rate`` Hz), then runs ``ahrsd`` as a real
subprocess (``python -m service.daemon_cli``) on them with ``file://...?realtime=0`` (as
fast as the filter goes) and Zenoh on a free loopback port; this process subscribes to
``ahrs/**`` over a real Zenoh session. Once with Rerun off and once saving an ``.rrd``
(``--rerun both``, the default). While it runs: the daemon's resident memory
(``/proc/PID/status`` VmRSS) against the simulated hours done (from ``status``), and the
attitude latency (``host_mono_s`` of each message: the host clock right after the
device read). ``--max-wall-s`` stops a run (SIGTERM, a clean stop) after that much wall
time, for the hours a machine can give; ``--log`` writes each memory sample as it is
taken, so a run cut short still leaves its curve.

Lost messages: the daemon numbers each ``status`` and ``calibration`` message when it
puts it (``seq``, per device and kind; a pending one replaced by a newer one is never put
and takes no number), so a gap in the numbers received is a message lost between the
daemon and this subscriber. Also checked: the count received before each device's last
status against what that status says was published before it, and that the last status
of each device (``ended``, or ``stopped`` after ``--max-wall-s``) arrived.

Printed per run: simulated hours, wall time, memory after warm-up (the first 20 % of the
run) and at the end, its growth per simulated hour (least-squares slope after warm-up;
target < 1 MB per simulated hour), status/calibration received and lost, latency p99 over
the first and the last third of the run, the .rrd size.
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
from array import array
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from metrics import header  # noqa: E402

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


class _Received:
    """What the subscriber saw of one device's ``status`` and ``calibration``: the ``seq``
    numbers (given when the daemon puts the message: a gap is a message lost on the way),
    the count before the last status and what that status says was published before it
    (the check without numbers), and the last status's ``state``."""

    def __init__(self) -> None:
        self.seqs: dict[str, set[int]] = {"status": set(), "calibration": set()}
        self.count: dict[str, int] = {"status": 0, "calibration": 0}
        self.audit: tuple[dict[str, int], dict[str, int]] | None = None
        self.last_state: str | None = None

    def add(self, kind: str, d: dict) -> None:
        if kind == "status":
            pub = d.get("publish", {}).get("published", {})
            self.audit = (dict(self.count), {k: int(pub.get(k, 0)) for k in self.count})
            self.last_state = d.get("state")
        self.count[kind] += 1
        if isinstance(d.get("seq"), int):
            self.seqs[kind].add(d["seq"])

    def lost(self, kind: str) -> int | None:
        """Numbers missing up to the highest received (None: the daemon numbers none)."""
        s = self.seqs[kind]
        return max(s) + 1 - len(s) if s else None


def soak(recs: list[Path], hours: float, rate_hz: float, rerun: bool, tmp: Path, *,
         max_wall_s: float | None = None, log_path: Path | None = None) -> dict:
    port = free_port()
    rrd = tmp / "soak.rrd"
    for old in tmp.glob("soak*.rrd"):
        old.unlink()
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
    rx: dict[str, _Received] = {}
    lat_t = array("d")  # receipt time of each attitude message (monotonic s)
    lat_s = array("d")  # its latency (s)

    def on_sample(s) -> None:
        now = time.monotonic()
        dev, _, kind = str(s.key_expr).removeprefix("ahrs/").partition("/")
        if kind in ("status", "calibration"):
            d = json.loads(s.payload.to_bytes())
            with lock:
                rx.setdefault(dev, _Received()).add(kind, d)
        elif kind == "attitude":
            raw = s.payload.to_bytes()
            d = decode_binary(raw) if is_binary(raw) else json.loads(raw)
            with lock:
                lat_t.append(now)
                lat_s.append(now - d["host_mono_s"])

    import zenoh

    from service.echo_cli import client_config

    sess = zenoh.open(client_config([], listen=[f"tcp/127.0.0.1:{port}"]))
    sub = sess.declare_subscriber("ahrs/**", on_sample)
    t0 = time.monotonic()
    # stderr to a file: a pipe nobody reads during hours would fill and block the daemon
    err_path = tmp / f"daemon-{'on' if rerun else 'off'}.err"
    err_f = open(err_path, "wb")
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stderr=err_f)
    mem: list[tuple[float, float]] = []  # (simulated hours done, RSS MB)
    logf = open(log_path, "a") if log_path is not None else None
    stopped_at_budget = False
    n_logged = 0
    try:
        while proc.poll() is None:
            time.sleep(2.0)
            rss = _rss_mb(proc.pid)
            replies = query_json(sess, "ahrs/*/status", timeout_s=1.0)
            if rss is not None and replies:
                done_h = sum(st.get("samples", 0) for st in replies) / rate_hz / 3600.0 / max(1, len(recs))
                mem.append((done_h, rss))
                if logf is not None:
                    with lock:
                        window = lat_s[n_logged:]
                        n_logged = len(lat_s)
                    p99 = float(np.percentile(np.frombuffer(window), 99)) * 1e3 if len(window) else None
                    logf.write(json.dumps({"rerun": rerun, "wall_s": round(time.monotonic() - t0, 1),
                                           "sim_h": round(done_h, 4), "rss_mb": round(rss, 2),
                                           "attitude_p99_ms_since_last": p99}) + "\n")
                    logf.flush()
            if max_wall_s is not None and time.monotonic() - t0 > max_wall_s and proc.poll() is None:
                stopped_at_budget = True
                proc.terminate()
                proc.wait(30)
        wall = time.monotonic() - t0
        time.sleep(1.0)  # the last messages in flight
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(10)
        sub.undeclare()
        sess.close()
        err_f.close()
        if logf is not None:
            logf.close()
    err = err_path.read_text(errors="replace")
    # the last status each device sent says how many of each kind were published before
    # it; the subscriber must have received as many before it
    published = {"status": 0, "calibration": 0}
    received = {"status": 0, "calibration": 0}
    lost: dict[str, int | None] = {"status": None, "calibration": None}
    for r in rx.values():
        if r.audit is not None:
            before, pub = r.audit
            for k in published:
                published[k] += pub[k]
                received[k] += before[k]
        for k in lost:
            n = r.lost(k)
            if n is not None:
                lost[k] = (lost[k] or 0) + n
    seq_received = {k: sum(len(r.seqs[k]) for r in rx.values()) for k in lost}
    # a worker's last message: ended (its file done) or stopped (SIGTERM: the budget or a user)
    finals = ("ended", "stopped")
    warm = [m for m in mem if m[0] >= 0.2 * (mem[-1][0] if mem else 0.0)]
    slope = None
    if len(warm) >= 3:
        xs, ys = [m[0] for m in warm], [m[1] for m in warm]
        mx, my = statistics.fmean(xs), statistics.fmean(ys)
        sxx = sum((x - mx) ** 2 for x in xs)
        slope = sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sxx if sxx > 0 else None
    lats = np.frombuffer(lat_s) * 1e3
    third = max(1, len(lats) // 3)
    return {
        # exit 0: every file was replayed to its end (or the budget stopped it: SIGTERM)
        "rerun": rerun, "exit": proc.returncode, "wall_s": wall, "stopped_at_budget": stopped_at_budget,
        "sim_hours": (hours if proc.returncode == 0 and all(r.last_state == "ended" for r in rx.values())
                      else (mem[-1][0] if mem else 0.0)),
        "rss_warm_mb": warm[0][1] if warm else None, "rss_end_mb": mem[-1][1] if mem else None,
        "growth_mb_per_h": slope, "published": published, "received": received,
        "lost_by_seq": lost, "seq_received": seq_received,
        "final_status": sum(1 for r in rx.values() if r.last_state in finals),
        "final_states": sorted({str(r.last_state) for r in rx.values()}),
        "p99_first_ms": float(np.percentile(lats[:third], 99)) if len(lats) else None,
        "p99_last_ms": float(np.percentile(lats[-third:], 99)) if len(lats) else None,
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
    ap.add_argument("--max-wall-s", type=float, default=None,
                    help="stop the daemon (SIGTERM) after this much wall time per run and report the "
                         "simulated hours done (default: replay to the end)")
    ap.add_argument("--recordings", type=Path, default=None,
                    help="keep the recordings in this directory and reuse the ones already there "
                         "(rec0.csv ...; written for the same --hours and --rate)")
    ap.add_argument("--log", type=Path, default=None,
                    help="append one JSON line per memory sample (wall s, simulated h, RSS, attitude p99 "
                         "since the line before) while it runs")
    args = ap.parse_args(argv)
    print(header(f"Soak: ahrsd on {args.devices} fast file:// replays of {args.hours:g} simulated h at {args.rate:g} Hz"))
    ok = True
    with tempfile.TemporaryDirectory(prefix="ahrsd-soak-") as d:
        tmp = Path(d)
        t0 = time.monotonic()
        recs = []
        reused = 0
        if args.recordings is not None:
            args.recordings.mkdir(parents=True, exist_ok=True)
        for i in range(args.devices):
            p = (args.recordings or tmp) / f"rec{i}.csv"
            if args.recordings is not None and p.exists():
                reused += 1
            else:
                write_recording(p, args.hours, args.rate, seed=i + 1)
            recs.append(p)
        if reused:
            print(f"{reused} recording(s) reused from {args.recordings}")
        print(f"recordings written in {time.monotonic() - t0:.0f} s ({sum(p.stat().st_size for p in recs) / 1e6:.0f} MB)"
              + ("" if args.max_wall_s is None else f"; each run stopped after {args.max_wall_s:g} s of wall time")
              + "\n", flush=True)
        print("| Rerun | exit | simulated h per device | wall s | RSS after warm-up / end (MB) | growth (MB per simulated h) "
              "| status / calibration received (numbered) | lost (gaps in seq) | last status before it: pub / recv "
              "| final status received | attitude recv | latency p99 first / last third (ms) | .rrd MB kept (files) |")
        print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
        for rerun in {"on": (True,), "off": (False,), "both": (False, True)}[args.rerun]:
            r = soak(recs, args.hours, args.rate, rerun, tmp, max_wall_s=args.max_wall_s, log_path=args.log)
            growth = "n/a" if r["growth_mb_per_h"] is None else f"{r['growth_mb_per_h']:+.2f}"
            lost_audit = {k: r["published"][k] - r["received"][k] for k in r["published"]}
            lost = r["lost_by_seq"]
            rrd = "-" if r["rrd_mb"] is None else f"{r['rrd_mb']:.0f} ({r['rrd_files']})"
            print(f"| {'on' if rerun else 'off'} | {r['exit']} | {r['sim_hours']:.2f} | {r['wall_s']:.0f} | "
                  f"{r['rss_warm_mb']:.0f} / {r['rss_end_mb']:.0f} | {growth} | "
                  f"{r['seq_received']['status']} / {r['seq_received']['calibration']} | "
                  f"{lost['status']} / {lost['calibration']} | "
                  f"{r['published']['status']} / {r['received']['status']}, "
                  f"{r['published']['calibration']} / {r['received']['calibration']} | "
                  f"{r['final_status']} of {args.devices} ({', '.join(r['final_states'])}) | {r['attitude_received']} | "
                  f"{r['p99_first_ms']:.1f} / {r['p99_last_ms']:.1f} | "
                  f"{rrd} |",
                  flush=True)
            if r["exit"] != 0:
                print(f"daemon stderr: {r['stderr_tail']}")
            ok = ok and r["exit"] == 0 and all(v <= 0 for v in lost_audit.values()) and all(
                v == 0 for v in lost.values()) and r["final_status"] == args.devices and (
                r["growth_mb_per_h"] is None or r["growth_mb_per_h"] < 1.0)
    print("\ntargets: growth < 1 MB per simulated hour after warm-up, no status or calibration message lost "
          "(no gap in their seq, the last status of each device received), latency p99 unchanged from start to end")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())

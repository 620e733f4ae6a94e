"""CPU cost of ahrsd and ahrs-replay per sample, against a pure-Python Madgwick MARG update.

    python tests/bench/bench_cpu.py [--seconds 15] [--devices 4] [--replay-s 60] [--no-madgwick]

Everything in one run, so that the ratios compare figures taken under the same load:

(a) **Madgwick**: ``ahrs.filters.Madgwick().updateMARG(q, gyr, acc, mag)`` of the PyPI
    package ``AHRS`` (the filter Python users reach for first), in a virtual environment of
    its own (it shares our ``ahrs`` import name): created once under
    ``~/.cache/ahrs-bench/madgwick-venv`` (``--madgwick-venv``), run in a subprocess of that
    environment's interpreter (``python -I``: neither our tree nor PYTHONPATH on its path) over
    simulated samples (``tumble`` at 800 Hz, rad/s, m/s^2, uT); CPU time
    (``time.process_time``) per call, the best of 5 passes. Skipped with a message when
    the package cannot be installed; the ratios are then not printed.
(b) **ahrsd + one fake VN-100**: ``ahrs-sim-device --binary --rate 800`` (its own process)
    on a pseudo-terminal, read by ``ahrsd`` (``python -m service.daemon_cli``, a real
    subprocess, Zenoh listening on a free loopback port) as ``vn100+binary://PTY``, with
    this process subscribed to ``ahrs/*/attitude``. After a warm-up, over ``--seconds``:
    the daemon's CPU time (``/proc/PID/stat`` utime + stime) divided by the samples its
    devices processed (``status.samples``), its ratio to (a); the attitude latency (each
    message's ``host_mono_s``, the host's monotonic clock right after the read that
    returned the sample, against ``time.monotonic()`` at receipt, as in bench_latency.py)
    p50 / p99 / max; drops: the ``status.drops`` counters (driver, publication queue,
    filter and sensor-model errors) gained during the window plus the sequence gaps the
    subscriber saw; and the same CPU time split by thread (``/proc/PID/task``: the daemon's
    threads carry their names to the OS, see :mod:`drivers.threadname`).
(c) the same with ``--devices`` fake VN-100s at once (one process each): the daemon's share
    of a core, CPU per sample, p99, drops.
(d) the default ``sim://`` device (``service/default.toml``'s URL: 200 Hz, real time, the
    simulator inside the daemon): the daemon's share of a core.
(e) **ahrs-replay** (``python -m service.replay_cli``) on a simulated ``mixed`` recording
    at 200 Hz of ``--replay-s`` seconds and on one of 2 s: CPU per sample from the
    difference of the two runs' CPU times (the start-up cancels), its ratio to (a); the
    long run's speed (recording seconds per wall second, start-up included); and the wall
    time of ``--help`` (start-up), best of 3.
(f) with ``--instructions TREE ...`` (valgrind on PATH): instructions per sample, counted by
    cachegrind (repeatable whatever the load, unlike (a)-(e)), of the daemon's per-sample
    code of each source tree, on one thread: a fake VN-100's binary stream at 800 Hz
    (``--instr-samples`` packets, in 5 ms bursts as the fake writes them) through the
    serial device's ``_handle`` (protocol, time line, sample queue), the edge correction,
    the filter, the output record, the Zenoh channel's write and its publisher's
    ``_handle`` (attitude payload, JSON, put on a real session): total, and the filter's
    own ``step`` alone on the same samples (so the rest is what surrounds the filter).
    The threads' hand-offs are not in it (one thread).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from metrics import MADGWICK_VENV, header, percentile  # noqa: E402

import msgspec  # noqa: E402
import zenoh  # noqa: E402

from service.payloads import decode_binary, is_binary  # noqa: E402
from service.testing import client_session, free_port  # noqa: E402

DEFAULT_SIM_URL = "sim://?rate=200&seed=1&scenario=mixed&realtime=1"  # service/default.toml
VN_RATE_HZ = 800.0
ENV = dict(os.environ, PYTHONPATH=str(REPO))

_MADGWICK_SCRIPT = textwrap.dedent("""
    import json, sys, time
    import numpy as np
    import ahrs
    from ahrs.filters import Madgwick
    d = np.load(sys.argv[1])
    gyr, acc, mag = d["gyr"], d["acc"], d["mag"]
    n = len(gyr)
    rows = [(gyr[i], acc[i], mag[i]) for i in range(n)]
    best = None
    for _ in range(5):
        f = Madgwick(frequency=800.0)
        q = np.array([1.0, 0.0, 0.0, 0.0])
        t0 = time.process_time()
        for g, a, m in rows:
            q = f.updateMARG(q, gyr=g, acc=a, mag=m)
        dt = time.process_time() - t0
        best = dt if best is None else min(best, dt)
    print(json.dumps({"us_per_call": best / n * 1e6, "n": n, "version": ahrs.__version__,
                      "numpy": np.__version__, "q_last": [float(x) for x in q]}))
""")


def _cpu_s(pid: int) -> float | None:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def _thread_cpu_s(pid: int) -> dict[int, tuple[str, float]]:
    """Each thread's ``(OS name, CPU s)`` (``/proc/PID/task/TID``); the daemon's threads carry
    their Python names (:mod:`drivers.threadname`), Zenoh's and Rerun's their own."""
    out = {}
    tck = os.sysconf("SC_CLK_TCK")
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            name = (task / "comm").read_text().rstrip("\n")
            fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
            out[int(task.name)] = (name, (int(fields[11]) + int(fields[12])) / tck)
        except (OSError, IndexError, ValueError):
            continue
    return out


def _thread_group(tid: int, pid: int, name: str) -> str:
    """A thread's group for the split: the daemon's own by role, the others by their OS
    name with the digits taken out (Zenoh's runtime threads)."""
    if tid == pid:
        return "main"
    for prefix, group in (("ahrsd-dev-", "device (filter, outputs)"), ("ahrsd-pub-", "publisher (JSON, put)"),
                          ("ahrsd-ros2-", "ROS 2 sink"), ("ahrsd-saver", "saver")):
        if name.startswith(prefix):
            return group
    if name.startswith("rd-"):
        return "reader (serial, parse)"
    return "other: " + ("".join(c if not c.isdigit() else "#" for c in name) or "?")


def thread_split(before: dict[int, tuple[str, float]], after: dict[int, tuple[str, float]], pid: int,
                 samples: int) -> list[tuple[str, float]]:
    """CPU us per sample by thread group over the window, largest first."""
    groups: dict[str, float] = {}
    for tid, (name, cpu) in after.items():
        d = cpu - before.get(tid, (name, 0.0))[1]
        g = _thread_group(tid, pid, name)
        groups[g] = groups.get(g, 0.0) + d
    return sorted(((g, v / samples * 1e6) for g, v in groups.items() if v > 0), key=lambda kv: -kv[1])


# -- (a) Madgwick -------------------------------------------------------------------------------
def madgwick_cost(venv: Path, tmp: Path) -> dict | None:
    """The Madgwick MARG update's CPU time per call (None, with a message, when unavailable)."""
    py = venv / "bin" / "python"
    if not py.exists() or subprocess.run([str(py), "-I", "-c", "import ahrs.filters"], cwd=tmp,
                                         capture_output=True).returncode != 0:
        print(f"(a) creating {venv} with the PyPI package AHRS (once) ...", flush=True)
        try:
            venv.parent.mkdir(parents=True, exist_ok=True)
            subprocess.run([sys.executable, "-m", "venv", "--clear", str(venv)], check=True, capture_output=True)
            r = subprocess.run([str(py), "-m", "pip", "install", "-q", "AHRS", "numpy"], capture_output=True, text=True)
            if r.returncode != 0:
                print(f"(a) SKIPPED: pip install AHRS failed: {r.stderr.strip()[-500:]}")
                return None
        except (OSError, subprocess.CalledProcessError) as e:
            print(f"(a) SKIPPED: cannot create {venv}: {e}")
            return None
    import numpy as np

    from drivers.sim import SimSettings, Simulator

    ch = Simulator(SimSettings(scenario="tumble", seed=1, rate_hz=VN_RATE_HZ)).generate(4000)
    ok = ~np.isnan(ch.mag_uT).any(axis=1)
    path = tmp / "madgwick_samples.npz"
    np.savez(path, gyr=ch.gyro_rad_s[ok], acc=ch.accel_m_s2[ok], mag=ch.mag_uT[ok])
    script = tmp / "madgwick_time.py"
    script.write_text(_MADGWICK_SCRIPT)
    r = subprocess.run([str(py), "-I", str(script), str(path)], cwd=tmp, capture_output=True, text=True)
    if r.returncode != 0:
        print(f"(a) SKIPPED: the Madgwick timing failed: {r.stderr.strip()[-500:]}")
        return None
    return json.loads(r.stdout.strip().splitlines()[-1])


# -- (b, c, d) the daemon -----------------------------------------------------------------------
class _Stamp(msgspec.Struct):
    """What the subscriber reads of an attitude message (the rest is skipped unread)."""

    seq: int
    host_mono_s: float


class _Subscriber:
    """Attitude latency and sequence gaps per device, recorded while ``recording`` is set
    (the JSON decoded into :class:`_Stamp` only: the subscriber stays light beside the
    daemon on a 2-core machine)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.recording = threading.Event()
        self.lat_s: list[float] = []
        self.last_seq: dict[str, int] = {}
        self.gaps = 0
        self.received = 0
        self._json = msgspec.json.Decoder(_Stamp)

    def __call__(self, s) -> None:
        now = time.monotonic()
        raw = s.payload.to_bytes()
        if is_binary(raw):
            d = decode_binary(raw)
            seq, stamp = d["seq"], d["host_mono_s"]
        else:
            d = self._json.decode(raw)
            seq, stamp = d.seq, d.host_mono_s
        dev = str(s.key_expr).split("/")[1]
        with self.lock:
            prev = self.last_seq.get(dev)
            self.last_seq[dev] = seq
            if not self.recording.is_set():
                return
            if prev is not None and seq != prev + 1:
                self.gaps += max(0, seq - prev - 1)
            self.received += 1
            self.lat_s.append(now - stamp)


def _status_all(sess, n: int, timeout_s: float = 2.0) -> dict[str, dict]:
    """Every device's ``status`` (the ok replies; a query that timed out is asked again)."""
    got: dict[str, dict] = {}
    deadline = time.monotonic() + 20.0
    while len(got) < n and time.monotonic() < deadline:
        for r in sess.get("ahrs/*/status", timeout=timeout_s, consolidation=zenoh.ConsolidationMode.NONE):
            if r.ok is not None:
                st = json.loads(r.ok.payload.to_bytes())
                got[st["device"]] = st
        if len(got) < n:
            time.sleep(0.1)
    return got


def _drops(statuses: dict[str, dict]) -> dict[str, int]:
    """Every ``status.drops`` counter, summed over the devices."""
    out: dict[str, int] = {}
    for st in statuses.values():
        for k, v in (st.get("drops") or {}).items():
            out[k] = out.get(k, 0) + int(v or 0)
    return out


def run_daemon(urls: list[str], seconds: float, warmup_s: float, tmp: Path) -> dict:
    """ahrsd on ``urls`` (one device each) with a subscriber; figures over ``seconds``."""
    port = free_port()
    state = tmp / f"state-{port}"
    devices = "".join(f'\n[[devices]]\nname = "imu{i}"\nurl = "{u}"\n' for i, u in enumerate(urls))
    cfg = tmp / f"ahrsd-{port}.toml"
    cfg.write_text(f'state_dir = "{state}"\nlog_level = "warning"\n\n[zenoh]\nlisten = ["tcp/127.0.0.1:{port}"]\n'
                   f'scouting = false\n' + devices)
    cmd = [sys.executable, "-m", "service.daemon_cli", "--config", str(cfg)]
    log_path = tmp / f"ahrsd-{port}.log"
    with open(log_path, "wb") as log_f:
        proc = subprocess.Popen(cmd, cwd=REPO, env=ENV, stderr=log_f)
    sub = _Subscriber()
    sess = None
    try:
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                raise RuntimeError(f"ahrsd exited: {log_path.read_text()[-2000:]}")
            try:
                sess = client_session(port)
                break
            except Exception:  # noqa: BLE001 - not listening yet
                time.sleep(0.2)
        if sess is None:
            raise RuntimeError("ahrsd did not come up")
        zsub = sess.declare_subscriber("ahrs/*/attitude", sub)
        # warm-up: every device streaming, then some more
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            st = _status_all(sess, len(urls), timeout_s=0.5)
            if len(st) == len(urls) and all(s.get("samples", 0) > 0 for s in st.values()):
                break
            time.sleep(0.2)
        time.sleep(warmup_s)
        st0 = _status_all(sess, len(urls))
        th0 = _thread_cpu_s(proc.pid)
        cpu0, t0 = _cpu_s(proc.pid), time.monotonic()
        sub.recording.set()
        time.sleep(seconds)
        st1 = _status_all(sess, len(urls))
        cpu1, t1 = _cpu_s(proc.pid), time.monotonic()
        th1 = _thread_cpu_s(proc.pid)
        sub.recording.clear()
        zsub.undeclare()
    finally:
        if sess is not None:
            sess.close()
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
    samples = sum(st1[d]["samples"] - st0.get(d, {}).get("samples", 0) for d in st1)
    with sub.lock:
        lats_ms = sorted(x * 1e3 for x in sub.lat_s)
        gaps, received = sub.gaps, sub.received
    cpu = None if cpu0 is None or cpu1 is None else cpu1 - cpu0
    wall = t1 - t0
    d0, d1 = _drops(st0), _drops(st1)
    return {
        "devices": len(urls), "wall_s": wall, "cpu_s": cpu, "samples": samples,
        "rate_hz": samples / wall / len(urls), "core_pct": None if cpu is None else 100.0 * cpu / wall,
        "us_per_sample": None if cpu is None or not samples else cpu / samples * 1e6,
        "received": received, "gaps": gaps,
        "drops_by_kind": {k: v - d0.get(k, 0) for k, v in d1.items() if v - d0.get(k, 0)},
        "p50_ms": percentile(lats_ms, 50) if lats_ms else None,
        "p99_ms": percentile(lats_ms, 99) if lats_ms else None,
        "max_ms": lats_ms[-1] if lats_ms else None,
        "command": shlex.join(cmd),
        "load_avg": os.getloadavg()[0],
        "threads": thread_split(th0, th1, proc.pid, samples) if samples else [],
    }


def fake_vn100s(n: int, tmp: Path) -> tuple[list[subprocess.Popen], list[str]]:
    procs, urls = [], []
    for i in range(n):
        link = tmp / f"ttyVN{i}-{os.getpid()}-{time.monotonic_ns()}"
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "service.sim_device_cli", "--binary", "--rate", f"{VN_RATE_HZ:g}", "--seed",
             str(i + 1), "--link", str(link), "--log-level", "WARNING"],
            cwd=REPO, env=ENV, stdout=subprocess.DEVNULL))
        urls.append(f"vn100+binary://{link}?baud=921600&rate={VN_RATE_HZ:g}")
    deadline = time.monotonic() + 30.0
    for u in urls:
        link = Path(u.split("://", 1)[1].split("?", 1)[0])
        while not link.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
    return procs, urls


def stop_all(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        p.terminate()
    for p in procs:
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()


# -- (e) ahrs-replay ----------------------------------------------------------------------------
def write_recording(path: Path, seconds: float, rate_hz: float, seed: int = 1) -> int:
    import numpy as np

    from drivers.recording import RecordingWriter
    from drivers.sample import Sample
    from drivers.sim import SimSettings, Simulator

    ch = Simulator(SimSettings(scenario="mixed", seed=seed, rate_hz=rate_hz)).generate(int(seconds * rate_hz))
    with open(path, "w", newline="") as f:
        w = RecordingWriter(f, flush_every=10_000)
        for i in range(len(ch.t_s)):
            m = ch.mag_uT[i]
            w.write(Sample(t_s=float(ch.t_s[i]), gyro_rad_s=ch.gyro_rad_s[i], accel_m_s2=ch.accel_m_s2[i],
                           mag_uT=None if np.isnan(m[0]) else m, temp_C=float(ch.temp_C[i])))
    return len(ch.t_s)


# ahrs-replay runs as a user runs it: Python's bytecode cache on (an environment with
# PYTHONDONTWRITEBYTECODE set, as some sandboxes have, compiles every module at every start:
# about 0.1 s of the start-up here), the cache written by a first run before the timed ones.
REPLAY_ENV = {k: v for k, v in ENV.items() if k != "PYTHONDONTWRITEBYTECODE"}


def _timed(cmd: list[str], env: dict[str, str] = ENV) -> tuple[float, float, int]:
    """(wall s, CPU s of the child, exit code)."""
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _, status, ru = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    p.returncode = os.waitstatus_to_exitcode(status)
    return wall, ru.ru_utime + ru.ru_stime, p.returncode


def replay_cost(seconds: float, tmp: Path) -> dict:
    rate = 200.0
    base = [sys.executable, "-m", "service.replay_cli"]
    short, long_ = tmp / "rec_short.csv", tmp / "rec_long.csv"
    n_s = write_recording(short, 2.0, rate)
    n_l = write_recording(long_, seconds, rate)
    _timed(base + [str(short), "-o", str(tmp / "out_short.csv")], REPLAY_ENV)  # writes the bytecode cache
    help_wall = min(_timed(base + ["--help"], REPLAY_ENV)[0] for _ in range(3))
    w_s, c_s, rc_s = _timed(base + [str(short), "-o", str(tmp / "out_short.csv")], REPLAY_ENV)
    w_l, c_l, rc_l = _timed(base + [str(long_), "-o", str(tmp / "out_long.csv")], REPLAY_ENV)
    if rc_s or rc_l:
        raise RuntimeError(f"ahrs-replay failed (exit {rc_s}, {rc_l})")
    per = (c_l - c_s) / (n_l - n_s)
    return {"n": n_l, "seconds": seconds, "wall_s": w_l, "cpu_s": c_l, "us_per_sample": per * 1e6,
            "x_realtime": seconds / w_l, "samples_per_s": n_l / w_l, "help_wall_s": help_wall,
            "command": shlex.join(base + [long_.name, "-o", "out.csv"])}


# -- (f) instructions per sample under cachegrind -----------------------------------------------
# Runs inside valgrind with the tree first on sys.path; the byte stream comes from this tree.
_INSTR_HARNESS = textwrap.dedent("""
    import sys, types
    sys.path.insert(0, sys.argv[1])
    import logging
    import zenoh
    from drivers.base import Counters, BASE_COUNTERS, Drops, RateLimitedLog, SampleQueue, Timeline
    from drivers.serial_device import SerialDevice, ProtocolContext, SERIAL_COUNTERS
    from drivers.vn100 import Vn100Protocol
    from ahrs.filter import AhrsFilter
    from service.edge import EdgeCorrection
    from service.output import OutputPipeline
    from service.zenoh_io import DeviceChannel
    bursts = open(sys.argv[2], "rb").read().split(b"--BURST--")
    n_bursts, mode, n_step = int(sys.argv[3]), sys.argv[4], int(sys.argv[5])
    proto = Vn100Protocol(binary=True)
    dev = object.__new__(SerialDevice)  # the real _handle on a device without a port or thread
    dev.protocol = proto
    dev.name = "vn100-binary bench"
    dev._counters = Counters((*BASE_COUNTERS, *SERIAL_COUNTERS, *(c for c in proto.counters
                              if c not in BASE_COUNTERS + SERIAL_COUNTERS)))
    dev._queue = SampleQueue(dev._counters)
    dev._timeline = Timeline(800.0)
    dev._rlog = RateLimitedLog(logging.getLogger("bench"))
    dev._drops = Drops(dev._counters, dev._rlog, dev.name)
    proto.attach(ProtocolContext(dev.name, dev._counters, dev._drops, dev._rlog, lambda b: None, lambda: False))
    f = AhrsFilter()
    edge = EdgeCorrection()
    pipe = OutputPipeline("imu0")
    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", "[]")
    sess = zenoh.open(conf)
    ch = DeviceChannel(sess, "imu0", "ahrs/imu0", binary=False, queue_size=4096, publish_imu=False,
                       status_fn=dict, calibration_fn=dict, config_fn=dict, command_fn=lambda *a: None)
    ch._stop.set()
    ch.queue.put_priority(("stop", 0.0))
    ch._thread.join(5.0)  # the publisher thread is gone: its _handle runs here, on this thread
    many = getattr(ch, "write_many", None)
    n = 0
    if mode == "filter":  # every burst decoded first, the filter stepped over n_step of them
        batches = []
        for k in range(n_bursts):
            dev._handle(bursts[k % len(bursts)], 1.0 + 0.005 * k)
            batches.append(dev._queue.get(0.0))
        for batch in batches[:n_step]:
            for s in batch:
                f.step(s.t_s, s.gyro_rad_s, s.accel_m_s2, s.mag_uT, s.temp_C)
        n_bursts = 0
    for k in range(n_bursts):
        dev._handle(bursts[k % len(bursts)], 1.0 + 0.005 * k)
        batch = dev._queue.get(0.0)
        recs = []
        for s in batch:
            s = edge.apply(s)
            out = f.step(s.t_s, s.gyro_rad_s, s.accel_m_s2, s.mag_uT, s.temp_C)
            recs.append(pipe.step(s, out, 2.0, 3.0))
        if many is not None:
            many(recs)
        else:
            for r in recs:
                ch.write(r)
        while True:
            item = ch.queue.get(0.0)
            if item is None:
                break
            ch._handle(*item)
        n += len(batch)
    if n != 4 * n_bursts:
        raise SystemExit(f"only {n} of {4 * n_bursts} samples went through")
    sess.close()
""")


def fake_stream(path: Path, bursts: int) -> None:
    """A fake VN-100's binary output (its ``imu`` preset) at 800 Hz: ``bursts`` bursts of 4
    packets (the 5 ms the fake writes at once), separated by a marker."""
    import numpy as np

    from drivers.units import GAUSS_TO_UT
    from drivers.vn100_binary import encode_packet

    ch = Simulator_chunk(4 * bursts)
    out = []
    mag = None
    for k in range(4 * bursts):
        m = ch.mag_uT[k]
        mag = m if not np.isnan(m[0]) else mag
        out.append(encode_packet({(0, 0): (int(round(k * 1e9 / 800.0)),), (2, 1): tuple((mag / GAUSS_TO_UT).tolist()),
                                  (2, 2): tuple(ch.accel_m_s2[k].tolist()), (2, 3): tuple(ch.gyro_rad_s[k].tolist()),
                                  (2, 4): (float(ch.temp_C[k]),), (2, 5): (101.325,)}))
    path.write_bytes(b"--BURST--".join(b"".join(out[i:i + 4]) for i in range(0, len(out), 4)))


def Simulator_chunk(n: int):
    from drivers.sim import SimSettings, Simulator

    return Simulator(SimSettings(scenario="tumble", seed=1, rate_hz=VN_RATE_HZ)).generate(n)


def _instructions(tree: str, harness: Path, data: Path, bursts: int, mode: str, steps: int) -> int:
    from metrics import cachegrind_instructions

    return cachegrind_instructions([str(harness), tree, str(data), str(bursts), mode, str(steps)], {"PYTHONPATH": tree})


def instructions(trees: list[str], samples: int, tmp: Path) -> list[dict]:
    import shutil

    if shutil.which("valgrind") is None:
        print("(f) SKIPPED: valgrind is not on PATH")
        return []
    bursts = max(1, samples // 4)
    data, harness = tmp / "vn100_stream.bin", tmp / "instr_harness.py"
    fake_stream(data, bursts)
    harness.write_text(_INSTR_HARNESS)
    rows = []
    for tree in trees:
        r = {"tree": tree}
        # all: I(everything over the bursts) - I(nothing); filter: I(decode all, step all) -
        # I(decode all, step none)
        r["all"] = (_instructions(tree, harness, data, bursts, "all", 0)
                    - _instructions(tree, harness, data, 0, "all", 0)) / (4 * bursts)
        r["filter"] = (_instructions(tree, harness, data, bursts, "filter", bursts)
                       - _instructions(tree, harness, data, bursts, "filter", 0)) / (4 * bursts)
        rows.append(r)
        print(f"(f) {tree}: {r['all']:.0f} instructions per sample, the filter's step {r['filter']:.0f}", flush=True)
    return rows


def _print_instructions(rows: list[dict]) -> None:
    if not rows:
        return
    print("\n(f) instructions per sample (cachegrind, one thread: serial _handle + edge + filter + record + Zenoh "
          "channel write and publish)\n\n| tree | total | filter step | the rest |\n|---|---|---|---|")
    for r in rows:
        print(f"| {r['tree']} | {r['all']:.0f} | {r['filter']:.0f} | {r['all'] - r['filter']:.0f} |")


# -- main ---------------------------------------------------------------------------------------
def _f(x, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=15.0, help="measured seconds per daemon run (default 15)")
    ap.add_argument("--warmup", type=float, default=3.0, help="seconds after every device streams (default 3)")
    ap.add_argument("--devices", type=int, default=4, help="fake VN-100s at once in (c) (default 4)")
    ap.add_argument("--replay-s", type=float, default=60.0, help="recording length for (e), s (default 60)")
    ap.add_argument("--madgwick-venv", type=Path, default=Path(MADGWICK_VENV))
    ap.add_argument("--no-madgwick", action="store_true", help="skip (a)")
    ap.add_argument("--instructions", nargs="+", metavar="TREE", help="(f): count instructions per sample of these "
                                                                       "source trees (e.g. . /tmp/base)")
    ap.add_argument("--instr-samples", type=int, default=4000, help="samples for (f) (default 4000)")
    ap.add_argument("--only-instructions", action="store_true", help="run (f) only")
    args = ap.parse_args(argv)
    if args.only_instructions:
        if not args.instructions:
            ap.error("--only-instructions needs --instructions TREE ...")
        print(header("Instructions per sample of ahrsd's per-sample code (cachegrind), fake VN-100 stream at 800 Hz"))
        with tempfile.TemporaryDirectory(prefix="ahrs-bench-cpu-") as d:
            _print_instructions(instructions([str(Path(t).resolve()) for t in args.instructions], args.instr_samples,
                                             Path(d)))
        return 0
    print(header(f"CPU per sample: ahrsd (fake VN-100 at {VN_RATE_HZ:g} Hz x1, x{args.devices}; sim:// 200 Hz), "
                 f"ahrs-replay, against a Madgwick MARG update; {args.seconds:g} s per daemon run"))
    print(f"load average at start: {', '.join(f'{x:.2f}' for x in os.getloadavg())}")
    with tempfile.TemporaryDirectory(prefix="ahrs-bench-cpu-") as d:
        tmp = Path(d)
        mw = None if args.no_madgwick else madgwick_cost(args.madgwick_venv, tmp)
        m_us = None if mw is None else mw["us_per_call"]
        if mw is not None:
            print(f"(a) Madgwick MARG update (PyPI AHRS {mw['version']}, numpy {mw['numpy']}, {mw['n']} samples, "
                  f"best of 5): {m_us:.1f} us CPU per call", flush=True)

        def ratio(us):
            return "-" if us is None or m_us is None else f"{us / m_us:.2f}x"

        rows = []
        for n in (1, args.devices):
            procs, urls = fake_vn100s(n, tmp)
            try:
                r = run_daemon(urls, args.seconds, args.warmup, tmp)
            finally:
                stop_all(procs)
            rows.append((f"fake VN-100 x{n}, {VN_RATE_HZ:g} Hz binary", r))
            print(f"({'b' if n == 1 else 'c'}) done: {r['us_per_sample']:.0f} us per sample", flush=True)
        r = run_daemon([DEFAULT_SIM_URL], args.seconds, args.warmup, tmp)
        rows.append(("default sim://, 200 Hz real time", r))
        print(f"(d) done: {r['core_pct']:.1f} % of a core", flush=True)
        rp = replay_cost(args.replay_s, tmp)
        instr = (instructions([str(Path(t).resolve()) for t in args.instructions], args.instr_samples, tmp)
                 if args.instructions else [])
    print(f"\ndaemon: {rows[0][1]['command'].split(' --config')[0]} --config GENERATED.toml; subscriber on "
          f"ahrs/*/attitude in this process; fake devices: python -m service.sim_device_cli --binary --rate 800\n")
    print("| run | samples/s per device | ahrsd % of a core | CPU us per sample | / Madgwick | latency p50 / p99 / max ms "
          "| attitude received | drops (status) | seq gaps | load avg (1 min) at end |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name, r in rows:
        print(f"| {name} | {r['rate_hz']:.0f} | {_f(r['core_pct'], '.1f')} | {_f(r['us_per_sample'], '.0f')} | "
              f"{ratio(r['us_per_sample'])} | {_f(r['p50_ms'], '.2f')} / {_f(r['p99_ms'], '.2f')} / "
              f"{_f(r['max_ms'], '.1f')} | {r['received']} | {sum(r['drops_by_kind'].values())} | {r['gaps']} |"
              f" {r['load_avg']:.1f} |")
        if r["drops_by_kind"]:
            print(f"|   drops by kind: {r['drops_by_kind']} |")
    print("\nCPU us per sample by thread (/proc/PID/task over the same window; the daemon's threads by role, "
          "the others by OS name, digits as #):")
    for name, r in rows:
        print(f"- {name}: " + ", ".join(f"{g} {v:.0f}" for g, v in r["threads"]))
    print(f"\n(e) ahrs-replay ({rp['command']}, 200 Hz mixed, {rp['n']} samples): {rp['us_per_sample']:.0f} us CPU per "
          f"sample ({ratio(rp['us_per_sample'])} Madgwick), {rp['samples_per_s']:.0f} samples/s = "
          f"{rp['x_realtime']:.1f}x real time with start-up ({rp['wall_s']:.2f} s wall); "
          f"--help start-up {rp['help_wall_s']:.2f} s (bytecode cache on"
          f"{'' if 'PYTHONDONTWRITEBYTECODE' not in os.environ else ', PYTHONDONTWRITEBYTECODE lifted for these runs'})")
    if m_us is not None:
        print(f"Madgwick MARG update: {m_us:.1f} us per call")
    _print_instructions(instr)
    print("\ntargets: VN-100 x1 and xN: CPU per sample <= 0.5x Madgwick, p99 <= 3 ms, no drops; sim:// 200 Hz <= 5 % "
          "of a core; ahrs-replay <= 0.5x Madgwick per sample, >= 50x real time, start-up <= 0.5 s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

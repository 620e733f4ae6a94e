"""What ROS 2 publishing costs per sample at 200 Hz, against the filter's own time per sample.

A simulated 200 Hz IMU (magnetometer at every sample: an Imu and a MagneticField per
sample, the costliest case) runs through the real filter (``AhrsFilter.step``) and the
device's output pipeline; the records go to the real ROS 2 sink
(:class:`service.ros2_sink.Ros2DeviceSink`) on a real Zenoh session on 127.0.0.1, a
subscriber connected from another process (every put leaves the process; the subscriber's
work is not counted, as with a ROS 2 node elsewhere).

1. **Per sample, by part** (unpaced, wall time, this thread; mean and median over the run):
   the filter step (the budget); ``write`` (what the device thread pays: a decimation test
   and a queue put); on the sink's thread, the encoding (``Ros2DeviceSink._encode``: the
   stamp, the body vectors, ``Imu`` and ``MagneticField`` CDR, rmw_zenoh attachments); the
   Zenoh ``put`` calls (``Ros2DeviceSink._send``). The body vectors (gyro without its bias,
   specific force, ``M = C (H - b)``) are made by the encoding from the sample, the mounting
   being the identity here (with a mounting it reads the record's, computed once per record
   and shared with any other sink asking; before, it always did and this bench showed them
   in a column of their own). The target, as for the Rerun sink
   (``bench_rerun_overhead.py``): what ROS 2 adds to the work per sample in this codebase,
   ``write`` + encoding, at most 10 % of the filter step. The ``put`` calls are Zenoh's and
   are shown beside it.
2. **Whole process at 200 Hz** (paced on the wall clock, CPU time so that a shared
   machine's other load counts little): the process's CPU time per sample without any
   publication, with the native Zenoh ``attitude`` publication (:class:`DeviceChannel`,
   JSON), and with the ROS 2 sink (``rmw_zenoh``) instead; the differences are what each
   output costs the machine, thread wake-ups and Zenoh's transport included.

3. With ``--instructions [TREE ...]`` (valgrind on PATH) instead: **instructions**, counted
   by cachegrind (repeatable whatever the machine's load, unlike 1 and 2), per record of
   what ROS 2 adds (``write``, the hand-off's ``get``, ``_encode``: the stamp, both
   messages' CDR, the rmw_zenoh attachments; not the puts), on records the filter made
   beforehand (so the difference of a run with N records and one with none is the sink's
   alone), and per filter step on the same samples; each source tree in turn (give an older
   checkout, ``git worktree add /tmp/base COMMIT``, to compare).

Run: ``cd /work/main && .venv/bin/python tests/bench/bench_ros2.py [--seconds 20] [--instructions [TREE ...]]``
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import platform
import subprocess
import sys
import queue
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import zenoh  # noqa: E402

from ahrs.filter import AhrsFilter  # noqa: E402
from ahrs.types import FilterSettings  # noqa: E402
from drivers.sample import Sample  # noqa: E402
from drivers.sim import SimSettings, simulate  # noqa: E402
from service.config import DeviceRos2Config, Ros2Config  # noqa: E402
from service.output import OutputPipeline  # noqa: E402
from service.ros2_sink import Ros2DeviceSink, Ros2Node  # noqa: E402
from service.testing import free_port  # noqa: E402
from service.zenoh_io import DeviceChannel  # noqa: E402

TARGET = 0.10  # ROS 2 at most 10 % of the filter's time per sample
RATE_HZ = 200.0

SUBSCRIBER = """
import sys, threading, zenoh
c = zenoh.Config()
c.insert_json5("mode", '"peer"')
c.insert_json5("scouting/multicast/enabled", "false")
c.insert_json5("listen/endpoints", "[]")
c.insert_json5("connect/endpoints", '["tcp/127.0.0.1:%d"]')
s = zenoh.open(c)
n = [0]
lock = threading.Lock()
def on(_s):
    with lock:
        n[0] += 1
sub = s.declare_subscriber("**", on)
print("ready", flush=True)
sys.stdin.read()
print(n[0], flush=True)
sub.undeclare()
s.close()
"""


def _session(port: int) -> zenoh.Session:
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("listen/endpoints", f'["tcp/127.0.0.1:{port}"]')
    c.insert_json5("connect/endpoints", "[]")
    return zenoh.open(c)


class Peer:
    """A publishing session on a free port and a subscriber process connected to it."""

    def __enter__(self) -> "Peer":
        port = free_port()
        self.session = _session(port)
        self.proc = subprocess.Popen([sys.executable, "-c", SUBSCRIBER % port], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True)
        if self.proc.stdout.readline().strip() != "ready":
            raise RuntimeError("the subscriber process did not start")
        time.sleep(0.5)  # routes
        self.received = 0
        return self

    def __exit__(self, *exc) -> None:
        self.proc.stdin.close()
        line = self.proc.stdout.readline()
        try:
            self.proc.wait(5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        self.received = int(line.split()[-1]) if line.strip() else -1
        self.session.close()


def samples(seconds: float) -> list[Sample]:
    ch = simulate(SimSettings(scenario="mixed", seed=7, rate_hz=RATE_HZ, mag_rate_hz=RATE_HZ), seconds)
    return [Sample(t_s=float(ch.t_s[i]), gyro_rad_s=ch.gyro_rad_s[i], accel_m_s2=ch.accel_m_s2[i],
                   mag_uT=ch.mag_uT[i], temp_C=float(ch.temp_C[i])) for i in range(len(ch.t_s))]


def _sink(peer: Peer, mode: str) -> tuple[Ros2Node, Ros2DeviceSink]:
    node = Ros2Node(peer.session, Ros2Config(enabled=True, mode=mode))
    return node, Ros2DeviceSink(node, "imu0", DeviceRos2Config().resolved("imu0"), settings=FilterSettings())


def by_part(data: list[Sample], mode: str) -> dict:
    """Part 1: the filter step, ``write``, the encoding and the puts of each sample, timed
    one after the other in this thread (the sink's own thread stopped: this one does its work)."""
    with Peer() as peer:
        node, sink = _sink(peer, mode)
        sink._stop_thread(2.0)
        sink._set_alive(True)  # the tokens once, as when the device starts streaming
        f = AhrsFilter(FilterSettings())
        pipe = OutputPipeline("imu0")
        n = len(data)
        t = {k: np.zeros(n) for k in ("filter", "write", "encode", "put")}
        live = np.zeros(n, dtype=bool)
        clock = time.perf_counter_ns
        unix0 = time.time()
        for i, s in enumerate(data):
            t0 = clock()
            out = f.step(s.t_s, s.gyro_rad_s, s.accel_m_s2, s.mag_uT)
            t1 = clock()
            rec = pipe.step(s, out, host_mono_s=s.t_s, host_unix_s=unix0 + s.t_s + 0.001)
            t2 = clock()
            sink.write(rec)
            t3 = clock()
            try:
                item = sink._q.get_nowait()  # what the sink's thread takes
            except queue.Empty:
                t["filter"][i] = t1 - t0
                continue
            t4 = clock()
            # Ros2DeviceSink._publish: its encoding, then its puts
            msgs = sink._encode(*item)
            t5 = clock()
            sink._send(*msgs)
            t6 = clock()
            t["filter"][i], t["write"][i], t["put"][i] = t1 - t0, t3 - t2, t6 - t5
            t["encode"][i] = t5 - t4
            live[i] = True
        time.sleep(0.3)
        sink.close()
        node.close()
    return {k: v[live] / 1e3 for k, v in t.items()} | {"received": peer.received, "n": int(live.sum())}


def paced(data: list[Sample], output: str | None) -> dict:
    """Part 2: the device thread's loop at 200 Hz of wall time; the process's CPU time and the
    filter steps' own (thread) CPU time. ``output``: None, "native" or "ros2"."""
    with Peer() as peer:
        node = sink = None
        if output == "ros2":
            node, sink = _sink(peer, "rmw_zenoh")
        elif output == "native":
            sink = DeviceChannel(peer.session, "imu0", "ahrs/imu0", binary=False, queue_size=512, publish_imu=False,
                                 status_fn=dict, calibration_fn=dict, config_fn=dict,
                                 command_fn=lambda *a: None)
        f = AhrsFilter(FilterSettings())
        pipe = OutputPipeline("imu0")
        tt = time.thread_time_ns
        filt = 0
        start = time.monotonic()
        unix0 = time.time()
        cpu0 = time.process_time_ns()
        for i, s in enumerate(data):
            delay = start + i / RATE_HZ - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            c0 = tt()
            out = f.step(s.t_s, s.gyro_rad_s, s.accel_m_s2, s.mag_uT)
            filt += tt() - c0
            rec = pipe.step(s, out, host_mono_s=time.monotonic(), host_unix_s=unix0 + s.t_s + 0.001)
            if sink is not None:
                sink.write(rec)
        while sink is not None and (sink.backlog if output == "ros2" else len(sink.queue)):
            time.sleep(0.01)
        time.sleep(0.2)  # the last puts leave
        cpu = time.process_time_ns() - cpu0
        if sink is not None:
            sink.close()
        if node is not None:
            node.close()
    n = len(data)
    return {"cpu": cpu / n / 1e3, "filter": filt / n / 1e3, "received": peer.received}


# Run under cachegrind with the tree first on sys.path: argv TREE WHAT N. Makes every record
# first (filter steps, the output pipeline), then does WHAT for the first N: "ros2" (the
# sink's per-record path without the puts, as part 1 times it) or "filter" (N more steps of
# a fresh filter on the same samples).
_COUNTER = """
import sys
sys.path.insert(0, sys.argv[1])
sys.path.insert(0, sys.argv[1] + "/tests/bench")
from bench_ros2 import _session, samples
from ahrs.filter import AhrsFilter
from ahrs.types import FilterSettings
from service.config import DeviceRos2Config, Ros2Config
from service.output import OutputPipeline
from service.ros2_sink import Ros2DeviceSink, Ros2Node
from service.testing import free_port
what, n = sys.argv[2], int(sys.argv[3])
data = samples(10.0)
f = AhrsFilter(FilterSettings())
pipe = OutputPipeline("imu0")
recs = []
for s in data:
    out = f.step(s.t_s, s.gyro_rad_s, s.accel_m_s2, s.mag_uT)
    recs.append(pipe.step(s, out, host_mono_s=s.t_s, host_unix_s=1.7e9 + s.t_s))
sess = _session(free_port())  # nothing connects: the puts are not counted anyway
node = Ros2Node(sess, Ros2Config(enabled=True, mode="rmw_zenoh"))
sink = Ros2DeviceSink(node, "imu0", DeviceRos2Config().resolved("imu0"), settings=FilterSettings())
sink._stop_thread(2.0)
if what == "ros2":
    for rec in recs[:n]:
        sink.write(rec)
        sink._encode(*sink._q.get_nowait())
else:
    g = AhrsFilter(FilterSettings())
    for s in data[:n]:
        g.step(s.t_s, s.gyro_rad_s, s.accel_m_s2, s.mag_uT)
sink.close()
node.close()
sess.close()
"""


def _count(tree: str, counter: str, what: str, n: int) -> int:
    from metrics import cachegrind_instructions

    return cachegrind_instructions([counter, tree, what, str(n)])


def instructions(trees: list[str], n: int = 1000) -> int:
    """Part 3: instructions per record of the ROS 2 sink's path and per filter step."""
    import shutil
    import tempfile

    if shutil.which("valgrind") is None:
        print("valgrind not found: skipped")
        return 0
    print(f"\n3. instructions (cachegrind), {n} records of 200 Hz data (an Imu and a MagneticField each), "
          "rmw_zenoh mode")
    print("| tree | commit | ROS 2 per record (write, hand-off, encoding) | filter step per sample | % of the filter |")
    print("|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        counter = os.path.join(tmp, "count.py")
        with open(counter, "w") as fh:
            fh.write(_COUNTER)
        for tree in trees:
            tree = os.path.abspath(tree)
            commit = subprocess.run(["git", "-C", tree, "rev-parse", "--short", "HEAD"], capture_output=True,
                                    text=True).stdout.strip() or "?"
            dirty = subprocess.run(["git", "-C", tree, "status", "--porcelain", "--untracked-files=no"],
                                   capture_output=True, text=True).stdout.strip()
            base = _count(tree, counter, "ros2", 0)
            ros2 = (_count(tree, counter, "ros2", n) - base) / n
            filt = (_count(tree, counter, "filter", n) - base) / n
            print(f"| {tree} | {commit + (' + changes' if dirty else '')} | {ros2:,.0f} | {filt:,.0f} | "
                  f"{100 * ros2 / filt:.1f} % |", flush=True)
    return 0


def _mm(v: np.ndarray) -> str:
    return f"{np.mean(v):7.2f} ({np.median(v):6.2f})"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="seconds of 200 Hz data per run (default 20)")
    ap.add_argument("--instructions", nargs="*", metavar="TREE", default=None,
                    help="part 3 only: instructions per record (cachegrind) for these source trees (default: this one)")
    args = ap.parse_args(argv)
    print(f"bench_ros2: {' '.join([os.path.relpath(sys.argv[0])] + (argv if argv is not None else sys.argv[1:]))}")
    print(f"date {dt.datetime.now(dt.timezone.utc).isoformat(timespec='seconds')}, {platform.node()}, "
          f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}, "
          f"load average {os.getloadavg()[0]:.1f}")
    if args.instructions is not None:
        return instructions(args.instructions or [str(Path(__file__).resolve().parents[2])])
    data = samples(args.seconds)
    print(f"\n1. per sample, by part: {len(data)} samples at {RATE_HZ:.0f} Hz, an Imu and a MagneticField each; "
          "us, mean (median)")
    print(f"{'mode':<10} {'filter step':>16} {'write':>16} {'encode':>16} {'ROS 2 (sum)':>18} "
          f"{'% filter':>16} {'Zenoh puts':>16} {'received':>9} {'verdict':>7}")
    ok = True
    for mode in ("rmw_zenoh", "bridge", "both"):
        r = by_part(data, mode)
        ours = r["write"] + r["encode"]
        share = np.mean(ours) / np.mean(r["filter"])
        share_med = np.median(ours) / np.median(r["filter"])
        good = share <= TARGET
        ok &= good
        print(f"{mode:<10} {_mm(r['filter']):>16} {_mm(r['write']):>16} "
              f"{_mm(r['encode']):>16} {_mm(ours):>18} "
              f"{100 * share:>7.1f}% ({100 * share_med:4.1f}%) {_mm(r['put']):>16} {r['received']:>9} "
              f"{'ok' if good else 'OVER':>7}")
    print(f"target: write + encoding <= {100 * TARGET:.0f} % of the filter step (ratio of the means): "
          f"{'met' if ok else 'NOT met'}")
    print(f"\n2. whole process, paced at {RATE_HZ:.0f} Hz, CPU time per sample (us)")
    base = paced(data, None)
    print(f"{'output':<24} {'process':>8} {'filter step':>11} {'output costs':>12} {'% filter':>8} {'received':>9}")
    print(f"{'none':<24} {base['cpu']:>8.1f} {base['filter']:>11.1f} {'':>12} {'':>8} {base['received']:>9}")
    for name, what in (("native attitude (JSON)", "native"), ("ROS 2 rmw_zenoh", "ros2")):
        r = paced(data, what)
        extra = r["cpu"] - base["cpu"]
        print(f"{name:<24} {r['cpu']:>8.1f} {r['filter']:>11.1f} {extra:>12.1f} {100 * extra / base['filter']:>7.1f}% "
              f"{r['received']:>9}")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())

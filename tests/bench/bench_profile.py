"""Where ahrsd's time goes per sample: the daemon under cProfile, grouped by stage.

    python tests/bench/bench_profile.py [--seconds 20] [--rate 800] [--device vn100|sim]

``--device vn100`` (default): a fake VN-100 (``ahrs-sim-device --binary --rate R``, its own
process) on a pseudo-terminal, read by ``ahrsd`` as ``vn100+binary://PTY``; ``--device sim``:
the built-in ``sim://?rate=R`` device (the simulator runs inside the daemon). ``ahrsd`` runs
as a real subprocess under ``python -m cProfile`` for ``--seconds`` (each thread profiled on its own CPU time, ``time.thread_time``, so waiting
for the port costs nothing) with Zenoh on a free loopback port and nothing subscribed (the publications still go through the session).

Printed: samples processed (from the filter's step count), the daemon's CPU time per
sample (from /proc, profiler included, so only the shares matter), and each stage's
share of the profiled time, by the module where the time is spent (``tottime``):
driver parse and framing, Sample construction, filter (ahrs/), calibration buffers and
fits (calib/), output records and payload encoding (service/output.py, payloads.py),
Zenoh, Rerun, the simulator, numpy internals, and the rest.
"""

from __future__ import annotations

import argparse
import os
import pstats
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from metrics import header  # noqa: E402

from service.testing import free_port  # noqa: E402

#: (stage, substrings of the file path or function name that belong to it), first match wins.
STAGES: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("driver: framing and parse", ("/drivers/vn100", "/drivers/framing", "/drivers/checksum", "/drivers/serial",
                                   "/drivers/csv_serial", "/drivers/file_device", "/drivers/recording",
                                   "/drivers/flow", "/drivers/base", "/drivers/units", "serial/")),
    ("driver: Sample construction", ("/drivers/sample",)),
    ("simulator", ("/drivers/sim", "/drivers/sim_device")),
    ("filter (ahrs/)", ("/ahrs/",)),
    ("calibration buffers and fits (calib/)", ("/calib/",)),
    ("output record and payload encoding", ("/service/output", "/service/payloads", "json/", "msgspec")),
    ("edge correction", ("/service/edge", "sensor_model")),
    ("Zenoh", ("zenoh",)),
    ("Rerun", ("rerun",)),
    ("device worker loop", ("/service/device_worker",)),
    ("numpy internals", ("numpy/",)),
)


def _stage(filename: str, func: str) -> str:
    key = f"{filename}:{func}"
    for name, parts in STAGES:
        if any(p in key for p in parts):
            return name
    if filename == "~":  # builtins: numpy ufuncs and array constructors show up here
        if "numpy" in func or "ufunc" in func or "array" in func or "linalg" in func:
            return "numpy internals"
        return "builtins (other)"
    return "other"


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--rate", type=float, default=800.0)
    ap.add_argument("--device", choices=("vn100", "sim"), default="vn100")
    ap.add_argument("--save", type=Path, help="keep the merged profile here (pstats format)")
    args = ap.parse_args(argv)
    print(header(f"ahrsd under cProfile: {args.device} at {args.rate:g} Hz for {args.seconds:g} s"))
    with tempfile.TemporaryDirectory(prefix="ahrs-profile-") as tmp_s:
        tmp = Path(tmp_s)
        fake = None
        if args.device == "vn100":
            link = tmp / "ttyVN"
            fake = subprocess.Popen([sys.executable, "-m", "service.sim_device_cli", "--binary", "--rate", f"{args.rate:g}",
                                     "--link", str(link), "--log-level", "WARNING"], cwd=REPO, stdout=subprocess.PIPE)
            deadline = time.monotonic() + 20.0
            while not link.exists() and time.monotonic() < deadline:
                time.sleep(0.05)
            url = f"vn100+binary://{link}?baud=921600&rate={args.rate:g}"
        else:
            url = f"sim://?rate={args.rate:g}"
        port = free_port()
        cfg = tmp / "ahrsd.toml"
        cfg.write_text(f'state_dir = "{tmp / "state"}"\n[zenoh]\nlisten = ["tcp/127.0.0.1:{port}"]\n'
                       f'[[devices]]\nname = "imu0"\nurl = "{url}"\n')
        prof = tmp / "ahrsd.prof"
        stats_file = tmp / "steps.txt"
        # cProfile sees one thread: every thread (the device workers, the saver) gets its
        # own profile, merged at the end
        code = (
            "import cProfile, pstats, sys, runpy, threading, time\n"
            "profs = []\n"
            "_run = threading.Thread.run\n"
            "def run(self):\n"
            "    p = cProfile.Profile(time.thread_time)\n"
            "    profs.append(p)\n"
            "    p.enable()\n"
            "    try:\n"
            "        _run(self)\n"
            "    finally:\n"
            "        p.disable()\n"
            "threading.Thread.run = run\n"
            "out = sys.argv[3]\n"
            "sys.argv = ['ahrsd', '--config', sys.argv[1], '--duration', sys.argv[2]]\n"
            "main = cProfile.Profile(time.thread_time)\n"
            "main.enable()\n"
            "try:\n"
            "    runpy.run_module('service.daemon_cli', run_name='__main__')\n"
            "except SystemExit:\n"
            "    pass\n"
            "main.disable()\n"
            "st = pstats.Stats(main)\n"
            "for p in profs:\n"
            "    try:\n"
            "        st.add(p)\n"
            "    except TypeError:\n"
            "        pass\n"
            "st.dump_stats(out)\n"
        )
        log_path = tmp / "ahrsd.log"
        with open(log_path, "wb") as log_f:
            proc = subprocess.Popen([sys.executable, "-c", code, str(cfg), f"{args.seconds:g}", str(prof)], cwd=REPO,
                                    stderr=log_f)
        cpu = 0.0
        while proc.poll() is None:
            try:
                cpu = _cpu_s(proc.pid)
            except (OSError, ValueError, IndexError):
                pass
            time.sleep(0.2)
        if fake is not None:
            fake.terminate()
            fake.wait(timeout=10)
        if not prof.exists():
            print("the daemon wrote no profile; its log:\n" + log_path.read_text()[-3000:])
            return 1
        st = pstats.Stats(str(prof))
        if args.save is not None:
            st.dump_stats(str(args.save))
        steps = 0
        shares: dict[str, float] = {}
        total = 0.0
        for (filename, _line, func), (_cc, nc, tt, _ct, _callers) in st.stats.items():
            if func == "step" and filename.endswith("ahrs/filter.py"):
                steps = nc
            name = _stage(filename, func)
            shares[name] = shares.get(name, 0.0) + tt
            total += tt
        del stats_file
        top = sorted(((k, v[2]) for k, v in st.stats.items()), key=lambda kv: -kv[1])[:15]
    print(f"samples through the filter: {steps}; daemon CPU {cpu:.1f} s"
          + (f" = {cpu / steps * 1e6:.0f} us per sample (profiler included)" if steps else ""))
    print("\n| stage | share of profiled time | us per sample (profiled) |\n|---|---|---|")
    for name, tt in sorted(shares.items(), key=lambda kv: -kv[1]):
        per = f"{tt / steps * 1e6:.1f}" if steps else "-"
        print(f"| {name} | {100.0 * tt / total:.1f} % | {per} |")
    print("\n| function (top 15 by own time) | stage | us per sample (profiled) |\n|---|---|---|")
    for (filename, line, func), tt in top:
        short = filename.replace(str(REPO) + "/", "")
        short = short.split("site-packages/")[-1]
        print(f"| `{short}:{line} {func}` | {_stage(filename, func)} | {tt / max(steps, 1) * 1e6:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Cross-validation of the defaults chosen on BROAD: tune on odd trials, score on even, and the reverse.

For each parameter given with ``--param FIELD=V1,V2,...`` every value is run on all 25
trials through ``ahrs-replay`` (:mod:`bench_broad`, the same path as the headline, with
``--set FIELD=V`` and every other setting at its default). Then, per parameter:

* the value that is best (mean total RMSE) on the odd-numbered trials, and its mean on the
  even-numbered ones, which took no part in choosing it;
* the same with the halves swapped;
* the value the defaults have, on each half, for comparison.

A default that is also what each half would have chosen, or whose held-out score is close
to the chosen value's, does not owe its figure to being swept on the trials it is scored on.
Trials are numbered by their name's prefix (``01_...``).

Skips cleanly when the data folder is absent.

Run:  python tests/bench/bench_broad_cv.py --param mag_noise_uT=1,3,5,8 [--param ...] [--replay-args "ARGS"]
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import json
import os
import shlex
import sys
import tempfile

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..")))

import bench_broad  # noqa: E402
from metrics import header  # noqa: E402

from ahrs.profiles import parse_setting  # noqa: E402
from ahrs.types import FilterSettings  # noqa: E402


def _halves(trials: list[str]) -> tuple[list[int], list[int]]:
    nums = [int(t.split("_", 1)[0]) for t in trials]
    odd = [i for i, k in enumerate(nums) if k % 2 == 1]
    even = [i for i, k in enumerate(nums) if k % 2 == 0]
    return odd, even


def _run(data: str, jobs: int, replay_args: list[str], tmp: str, tag: str) -> dict[str, float]:
    out = os.path.join(tmp, f"{tag}.json")
    argv = ["--data", data, "--jobs", str(jobs), "--quiet", "--json", out, "--replay-args", shlex.join(replay_args)]
    rc = bench_broad.main(argv)
    if rc != 0:
        raise SystemExit(f"bench_broad failed ({rc}) for {replay_args}")
    with open(out, encoding="utf-8") as f:
        doc = json.load(f)
    return {t["trial"]: t["ours"]["total"] for t in doc["trials"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=bench_broad.DEFAULT_DATA)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--param", action="append", default=[], metavar="FIELD=V1,V2,...", required=True)
    ap.add_argument("--replay-args", default="", help="further ahrs-replay options for every run")
    args = ap.parse_args(argv)
    if not glob.glob(os.path.join(args.data, "*.npz")):
        print(f"BROAD data not found in {args.data}: benchmark skipped")
        return 0
    defaults = FilterSettings()
    fields = {f.name for f in dataclasses.fields(FilterSettings)}
    grid: list[tuple[str, list[str]]] = []
    for p in args.param:
        name, _, values = p.partition("=")
        if name not in fields or not values:
            raise SystemExit(f"--param {p!r}: want FIELD=V1,V2,... with a FilterSettings field")
        grid.append((name, values.split(",")))
    base_args = shlex.split(args.replay_args)
    print(header("BROAD cross-validation of the defaults: tune on one half of the trials, score on the other"))
    summary = []
    default_run: dict[str, float] | None = None  # the defaults' run, shared by every parameter's default value
    with tempfile.TemporaryDirectory(prefix="bench_broad_cv_") as tmp:
        for name, values in grid:
            scores: dict[str, dict[str, float]] = {}
            for v in values:
                is_default = parse_setting(f"{name}={v}")[1] == getattr(defaults, name)
                if is_default and default_run is not None:
                    scores[v] = default_run
                    continue
                print(f"--- {name} = {v}", flush=True)
                scores[v] = _run(args.data, args.jobs, base_args + ["--set", f"{name}={v}"], tmp, f"{name}-{v}")
                if is_default:
                    default_run = scores[v]
            trials = sorted(next(iter(scores.values())))
            odd, even = _halves(trials)

            def mean(v: str, idx: list[int]) -> float:
                return float(np.mean([scores[v][trials[i]] for i in idx]))

            rows = []
            for tune, test, label in ((odd, even, "odd -> even"), (even, odd, "even -> odd")):
                best = min(values, key=lambda v: mean(v, tune))
                rows.append((label, best, mean(best, tune), mean(best, test)))
            summary.append((name, repr(getattr(defaults, name)), values, rows,
                            {v: (mean(v, odd), mean(v, even), float(np.mean(list(scores[v].values())))) for v in values}))
    print("\n| parameter | default | value | mean total, odd trials | even trials | all |")
    print("|---|---|---|---|---|---|")
    for name, dflt, values, _, per in summary:
        for v in values:
            o, e, a = per[v]
            print(f"| {name} | {dflt} | {v} | {o:.3f} | {e:.3f} | {a:.3f} |")
    print("\n| parameter | default | tuned on | chosen | its mean there | held-out mean |")
    print("|---|---|---|---|---|---|")
    for name, dflt, _, rows, _ in summary:
        for label, best, m_tune, m_test in rows:
            print(f"| {name} | {dflt} | {label.split(' ')[0]} trials | {best} | {m_tune:.3f} | {m_test:.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

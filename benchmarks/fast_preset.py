"""Learning check of the ``fast`` preset: train settings x seeds and print every evaluation curve.

    python benchmarks/fast_preset.py --env InvertedPendulum-v5 --steps 10000 --seeds 0,1,2 \
        --setting base= --setting t0.01=--temperature,0.01 --parallel 3

Each ``--setting NAME=ARGS`` adds comma-separated extra ``maxentdp train`` arguments. Runs go to
``--out`` (default ``runs/fast_preset``); a CSV of all evaluation points is written there too.
"""

from __future__ import annotations

import argparse
import csv
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path


def run_one(env, steps, seed, name, extra, out: Path):
    rd = out / f"{name}-s{seed}"
    t = time.time()
    cmd = [
        sys.executable,
        "-m",
        "maxentdp.cli",
        "train",
        "--env",
        env,
        "--preset",
        "fast",
        "--steps",
        str(steps),
        "--seed",
        str(seed),
        "--run-dir",
        str(rd),
        "--no-progress",
        "--overwrite",
        *extra,
    ]
    r = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.time() - t
    if r.returncode != 0:
        return name, seed, wall, [], r.stderr[-500:]
    rows = list(csv.DictReader(open(rd / "metrics.csv")))
    ev = [(int(x["step"]), float(x["eval/return_mean"])) for x in rows if x.get("eval/return_mean")]
    return name, seed, wall, ev, ""


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="InvertedPendulum-v5")
    p.add_argument("--steps", type=int, default=10000)
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--setting", action="append", default=[], help="NAME=comma,separated,args")
    p.add_argument("--parallel", type=int, default=1)
    p.add_argument("--out", default="runs/fast_preset")
    a = p.parse_args()
    settings = [(s.split("=", 1)[0], [x for x in s.split("=", 1)[1].split(",") if x]) for s in a.setting] or [
        ("base", [])
    ]
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = [(a.env, a.steps, int(s), n, e, out) for n, e in settings for s in a.seeds.split(",")]
    with ThreadPoolExecutor(a.parallel) as ex:
        results = list(ex.map(lambda j: run_one(*j), jobs))
    with open(out / "eval_curves.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["setting", "seed", "step", "eval_return_mean", "wall_s"])
        for name, seed, wall, ev, err in results:
            for step, v in ev:
                w.writerow([name, seed, step, v, round(wall, 1)])
            curve = " ".join(f"{s}:{v:.0f}" for s, v in ev)
            print(f"{name:12s} seed {seed}  {wall:6.0f} s  {curve} {err}")


if __name__ == "__main__":
    main()

"""Two trials side by side, one core each, against the same two one after the other: which finishes the pair sooner.

    python benchmarks/pair_or_row.py [--env Hopper-v5] [--preset lite] [--steps 7000] [--start-steps 5000]
                                     [--json]

A study on a machine with few cores runs its trials either one at a time, each with every core
(``maxentdp sweep --parallel 1``), or several at once (``--parallel N``). This measures the choice for two
trials on the machine it runs on: the two seeds 0 and 1 of ``maxentdp train --env ENV --preset PRESET --steps
STEPS`` (1) in a row, each process with the machine's default threading, then (2) side by side, each pinned to
its own core by ``taskset`` with XLA's CPU thread pools set to one thread (``XLA_FLAGS``), then (1) again, so
that a drift of the machine's speed shows. It prints each arrangement's wall time for the pair and the ratio
row / pair (above 1: side by side is faster). The first part of every trial is compilation and random
warm-up steps; ``--start-steps`` sets the warm-up, so that most of the time is learning steps.

Nothing else should run meanwhile (the machine's load is printed before and after).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from maxentdp.sweep import thread_env  # the flags of `maxentdp sweep --pin` for a one-core slot


def _cmd(args, run_dir: Path, seed: int) -> list[str]:
    return [
        sys.executable, "-m", "maxentdp", "train", "--env", args.env, "--preset", args.preset,
        "--steps", str(args.steps), "--start-steps", str(args.start_steps), "--seed", str(seed),
        "--eval-every", str(args.steps), "--checkpoint-every", str(args.steps), "--no-progress",
        "--run-dir", str(run_dir),
    ]  # fmt: skip


def in_a_row(args, root: Path) -> float:
    t = time.perf_counter()
    for seed in (0, 1):
        subprocess.run(_cmd(args, root / f"row{seed}", seed), check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t


def side_by_side(args, root: Path) -> float:
    cores = sorted(os.sched_getaffinity(0))
    if len(cores) < 2:
        raise SystemExit("side by side needs two cores; this process may use one")
    env = {**os.environ, **thread_env(1)}
    t = time.perf_counter()
    procs = [
        subprocess.Popen(
            ["taskset", "-c", str(cores[seed])] + _cmd(args, root / f"pair{seed}", seed),
            env=env,
            stdout=subprocess.DEVNULL,
        )
        for seed in (0, 1)
    ]
    if any(p.wait() != 0 for p in procs):
        raise SystemExit("a side-by-side trial failed")
    return time.perf_counter() - t


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="Hopper-v5")
    ap.add_argument("--preset", default="lite")
    ap.add_argument("--steps", type=int, default=7000)
    ap.add_argument("--start-steps", type=int, default=5000)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if shutil.which("taskset") is None:
        raise SystemExit("taskset (util-linux) is needed to pin each trial to a core")
    root = Path(tempfile.mkdtemp(prefix="pair-or-row-"))
    load0 = os.getloadavg()
    try:
        row1 = in_a_row(args, root / "a")
        pair = side_by_side(args, root / "b")
        row2 = in_a_row(args, root / "c")
    finally:
        shutil.rmtree(root, ignore_errors=True)
    row = (row1 + row2) / 2
    out = {
        "env": args.env, "preset": args.preset, "steps": args.steps, "start_steps": args.start_steps,
        "cores": len(os.sched_getaffinity(0)), "in_a_row_s": [round(row1, 1), round(row2, 1)],
        "side_by_side_s": round(pair, 1), "row_over_pair": round(row / pair, 3),
        "load_before": [round(x, 2) for x in load0], "load_after": [round(x, 2) for x in os.getloadavg()],
    }  # fmt: skip
    if args.json:
        print(json.dumps(out))
    else:
        print(
            f"{args.env} {args.preset}, {args.steps} steps ({args.start_steps} random): two in a row {row1:.1f} s and "
            f"{row2:.1f} s, side by side (one core each) {pair:.1f} s; row / pair = {row / pair:.2f} "
            f"(load before {load0[0]:.2f}, after {os.getloadavg()[0]:.2f})"
        )


if __name__ == "__main__":
    main()

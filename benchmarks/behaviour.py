"""Fingerprint of the trainer's behaviour: fixed-seed runs whose outputs must not change in a refactor.

Runs ``maxentdp train`` for a fixed set of configurations (preset ``fast``
on InvertedPendulum-v5: plain MaxEntDP, ``--auto-alpha --rnd --critics 5 --ucb-coef 0.1``, and
``--algo sac``), then a resume (the same run split at half its steps), and prints the SHA-256 of each
run's ``metrics.csv`` and final checkpoint's agent state. Compare two versions of the code with::

    python benchmarks/behaviour.py --save before.json        # on the old commit
    python benchmarks/behaviour.py --compare before.json     # on the new one; exit 1 on any change

The hashes are specific to a machine and a JAX version (XLA's CPU code differs between CPUs), so
compare only outputs made on the same machine with the same installed packages.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import sys
import tempfile
from pathlib import Path

STEPS = 3000
CONFIGS = {
    "vanilla": [],
    "extensions": ["--auto-alpha", "--rnd", "--critics", "5", "--ucb-coef", "0.1"],
    "sac": ["--algo", "sac"],
}
BASE = [
    "--preset",
    "fast",
    "--env",
    "InvertedPendulum-v5",
    "--seed",
    "0",
    "--no-progress",
    "--eval-every",
    "1000",
    "--checkpoint-every",
    "1000",
    "--log-every",
    "500",
]


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _train(args: list[str]) -> None:
    cmd = [sys.executable, "-m", "maxentdp", "train", *args]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed ({done.returncode}):\n{done.stderr[-2000:]}")


def _fingerprint(run: Path) -> dict[str, str]:
    ckpts = sorted((run / "checkpoints").iterdir())
    out = {"metrics.csv": _sha(run / "metrics.csv")}
    for f in sorted(ckpts[-1].iterdir()):
        if f.suffix == ".msgpack":
            out[f"checkpoint/{f.name}"] = _sha(f)
    return out


def measure(workdir: Path) -> dict[str, dict[str, str]]:
    result = {}
    for name, extra in CONFIGS.items():
        run = workdir / name
        _train([*BASE, *extra, "--steps", str(STEPS), "--run-dir", str(run)])
        result[name] = _fingerprint(run)
        print(f"{name}: {result[name]}", flush=True)
    # The same vanilla run in two pieces. Its agent state equals the uninterrupted run's; its metrics.csv has one
    # more row, the evaluation at the end of the first piece (a run always evaluates at its last step).
    run = workdir / "vanilla-resumed"
    _train([*BASE, "--steps", str(STEPS // 2), "--run-dir", str(run)])
    _train(["--resume", str(run), "--steps", str(STEPS), "--no-progress"])
    result["vanilla-resumed"] = _fingerprint(run)
    print(f"vanilla-resumed: {result['vanilla-resumed']}", flush=True)
    return result


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--save", type=Path, help="write the fingerprints to this JSON file")
    p.add_argument("--compare", type=Path, help="compare with fingerprints saved by --save")
    p.add_argument("--keep", type=Path, help="keep the runs in this directory (default: temporary)")
    a = p.parse_args()
    if a.keep:
        a.keep.mkdir(parents=True, exist_ok=False)
        result = measure(a.keep)
    else:
        with tempfile.TemporaryDirectory() as tmp:
            result = measure(Path(tmp))
    if a.save:
        a.save.write_text(json.dumps(result, indent=1) + "\n")
    if a.compare:
        before = json.loads(a.compare.read_text())
        changed = [f"{k}/{f}" for k in before for f in before[k] if result.get(k, {}).get(f) != before[k][f]]
        print("identical" if not changed else "CHANGED: " + ", ".join(changed))
        sys.exit(1 if changed else 0)


if __name__ == "__main__":
    main()

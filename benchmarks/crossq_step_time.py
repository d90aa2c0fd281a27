"""Time per learning step of SAC on CrossQ critics: ours against Stable-Baselines-Jax's CrossQ, on one machine.

    python benchmarks/crossq_step_time.py --sbx-python /path/to/venv/bin/python [--env Hopper-v5] [--steps 600]

Runs, one after the other, (1) ``maxentdp train --preset crossq --algo sac --actor-norm renorm --start-steps 256
--temperature 1.0`` (the configuration of docs/results/crossq.md), (2) Stable-Baselines-Jax ``CrossQ("MlpPolicy")``
with its defaults and ``learning_starts=256``, in the interpreter ``--sbx-python`` (a virtual environment with
``sbx-rl``, which needs PyTorch: it is not a dependency of this project), and (3) ours again, to bracket drift on a
shared machine. Each times ``--steps`` learning steps (environment step + update) after the warm-up, leaving the
compiling updates out, and prints milliseconds per step and the ratio ours / SBX (the mean of the two runs of
ours over SBX's).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

WARMUP = 256  # random steps before learning (SBX: learning_starts)
COMPILE = 100  # SBX: learning steps before its timing starts (its first updates compile)

SBX_SCRIPT = """
import json, sys, time
from sbx import CrossQ
env, n, warm, comp = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
model = CrossQ("MlpPolicy", env, seed=0, learning_starts=warm, verbose=0)
model.learn(total_timesteps=warm + comp)
t0 = time.perf_counter()
model.learn(total_timesteps=n, reset_num_timesteps=False)
print(json.dumps({"ms_per_step": 1000 * (time.perf_counter() - t0) / n}))
"""


def ours(env: str, n: int) -> float:
    """Milliseconds per learning step of our SAC on CrossQ critics, from the end of the first (compiling) update
    on (the trainer's own ``learning_wall_s``; no evaluation, no checkpoint before the last step)."""
    from maxentdp.config import make_config
    from maxentdp.trainer import train

    cfg = make_config(
        "crossq",
        env=env,
        algo="sac",
        actor_norm="renorm",
        start_steps=WARMUP,
        temperature=1.0,
        steps=WARMUP + n,
        eval_episodes=0,
        checkpoint_every=10**9,
        log_every=10**9,
        seed=0,
    )
    with tempfile.TemporaryDirectory() as d:
        s = train(cfg, Path(d) / "run", progress=False, quiet=True)
    return 1000 * s["learning_wall_s"] / s["learning_steps"]


def sbx(python: str, env: str, n: int) -> float:
    out = subprocess.run(
        [python, "-c", SBX_SCRIPT, env, str(n), str(WARMUP), str(COMPILE)], capture_output=True, text=True, check=True
    ).stdout
    return json.loads(out.strip().splitlines()[-1])["ms_per_step"]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sbx-python", required=True, help="a Python with sbx-rl installed")
    p.add_argument("--env", default="Hopper-v5")
    p.add_argument("--steps", type=int, default=600, help="timed learning steps per run")
    a = p.parse_args()
    t = time.strftime("%F %T")
    first = ours(a.env, a.steps)
    print(f"ours (1st): {first:.1f} ms/step", flush=True)
    theirs = sbx(a.sbx_python, a.env, a.steps)
    print(f"SBX CrossQ: {theirs:.1f} ms/step", flush=True)
    second = ours(a.env, a.steps)
    print(f"ours (2nd): {second:.1f} ms/step", flush=True)
    ratio = (first + second) / 2 / theirs
    print(f"ratio ours / SBX: {ratio:.2f}")
    print(
        json.dumps(
            {"started": t, "env": a.env, "steps": a.steps, "ours_ms": [first, second], "sbx_ms": theirs, "ratio": ratio}
        )
    )


if __name__ == "__main__":
    sys.exit(main())

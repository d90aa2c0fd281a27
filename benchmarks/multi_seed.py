"""Wall time of S seeds trained at once (``--seeds``, one vmapped update) against one seed.

    python benchmarks/multi_seed.py --env HalfCheetah-v5 --preset paper --seeds 5 --updates 10 [--json]
    python benchmarks/multi_seed.py --env InvertedPendulum-v5 --preset fast --seeds 5 --train-steps 1500

Two measurements in the same process, so that the ratio is comparable across noisy machines:
1. the update alone: median time of ``agent.update`` (one seed) and ``agent.update_many`` (S seeds);
2. with ``--train-steps N``: whole training (``train(..., seeds=...)`` vs ``train(...)``), time per
   environment step after the first (compiling) update.
``ratio`` = time for S seeds / time for 1 seed (S = perfect scaling of a saturated device; the
issue's GPU goal is <= 1.5 for 5 seeds).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from maxentdp import envs  # noqa: E402
from maxentdp.config import make_config  # noqa: E402
from maxentdp.learner import Learner  # noqa: E402
from maxentdp.trainer import train  # noqa: E402
from update_step import random_batch  # noqa: E402


def time_updates(agent, S: int, batch_size: int, od: int, ad: int, updates: int) -> tuple[float, float]:
    """(compile s, median ms) of the update for S seeds (S = 1: the single-seed function)."""
    rng = np.random.default_rng(0)
    states = [agent.init(jax.random.PRNGKey(s)) for s in range(S)]
    if S == 1:
        state, fn = states[0], agent.update
        batches = [random_batch(rng, batch_size, od, ad) for _ in range(2)]
    else:
        state, fn = jax.tree_util.tree_map(lambda *x: jax.numpy.stack(x), *states), agent.update_many
        batches = [
            {
                k: np.stack([random_batch(rng, batch_size, od, ad)[k] for _ in range(S)])
                for k in ("obs", "action", "reward", "next_obs", "terminated")
            }
            for _ in range(2)
        ]
    t = time.perf_counter()
    state, m = fn(state, batches[0])
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t
    ts = []
    for i in range(updates):
        t = time.perf_counter()
        state, m = fn(state, batches[i % 2])
        jax.block_until_ready(m)
        ts.append(time.perf_counter() - t)
    return compile_s, 1e3 * statistics.median(ts)


def time_training(cfg, S: int) -> float:
    """ms per environment step after the first update, training S seeds (S = 1: a plain run)."""
    with tempfile.TemporaryDirectory() as d:
        seeds = list(range(S)) if S > 1 else None
        s = train(cfg, Path(d) / "run", seeds=seeds, progress=False, quiet=True)
    return 1e3 * s["learning_wall_s"] / max(1, s["learning_steps"])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="HalfCheetah-v5")
    p.add_argument("--preset", default="paper")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--updates", type=int, default=10, help="timed updates after the compiling one")
    p.add_argument("--train-steps", type=int, default=0, help="also time whole training runs of this many steps")
    p.add_argument("--json", action="store_true")
    a = p.parse_args()
    cfg = make_config(a.preset, env=a.env).resolved()
    env = envs.make_env(a.env)
    od, ad = envs.env_dims(env)
    env.close()
    agent = Learner(cfg, od, ad)
    c1, u1 = time_updates(agent, 1, cfg.batch_size, od, ad, a.updates)
    cS, uS = time_updates(agent, a.seeds, cfg.batch_size, od, ad, a.updates)
    r = {
        "env": a.env,
        "preset": a.preset,
        "seeds": a.seeds,
        "device": str(jax.devices()[0].device_kind),
        "platform": jax.devices()[0].platform,
        "jax_version": jax.__version__,
        "update_ms_1": round(u1, 2),
        f"update_ms_{a.seeds}": round(uS, 2),
        "update_ratio": round(uS / u1, 3),
        "compile_s_1": round(c1, 2),
        f"compile_s_{a.seeds}": round(cS, 2),
    }
    print(
        f"{a.env} {a.preset} on {r['platform']}: update 1 seed {u1:.1f} ms, {a.seeds} seeds {uS:.1f} ms "
        f"-> ratio {uS / u1:.2f} (compile {c1:.1f} s / {cS:.1f} s)",
        flush=True,
    )
    if a.train_steps:
        tcfg = make_config(
            a.preset,
            env=a.env,
            steps=a.train_steps,
            eval_episodes=0,
            checkpoint_every=a.train_steps,
            log_every=a.train_steps,
        )
        s1, sS = time_training(tcfg, 1), time_training(tcfg, a.seeds)
        r.update(
            {
                "train_steps": a.train_steps,
                "step_ms_1": round(s1, 2),
                f"step_ms_{a.seeds}": round(sS, 2),
                "train_ratio": round(sS / s1, 3),
            }
        )
        print(
            f"training {a.train_steps} steps: 1 seed {s1:.1f} ms/step, {a.seeds} seeds {sS:.1f} ms/step "
            f"-> ratio {sS / s1:.2f}",
            flush=True,
        )
    if a.json:
        print(json.dumps(r))


if __name__ == "__main__":
    main()

"""Whole-training speed and memory at a preset.

    python benchmarks/train_speed.py --env HalfCheetah-v5 --preset paper --updates 60
    python benchmarks/train_speed.py --memory --env Humanoid-v5 --buffer 1000000
    python benchmarks/train_speed.py --env Hopper-v5 --preset lite --algo sac --updates 500
    python benchmarks/train_speed.py --env Walker2d-v5 --preset lite --qne-candidates 128 --updates 400

Any other option of ``maxentdp train`` (``--qne-candidates``, ``--batch-size``, ...) sets that field of the
preset, so a configuration of an experiment file's variant is timed as it trains.

Speed: trains ``--warmup`` random steps then ``--updates`` learning steps (no evaluation) with every
update synchronised, and prints environment steps per second after warm-up and the share of that
wall time spent outside the update (the host loop: acting, MuJoCo, replay, logging).
Memory: allocates and fills a replay buffer of ``--buffer`` transitions, runs updates on batches drawn
from it, and prints the predicted buffer size and the peak resident memory of the process.
"""

from __future__ import annotations

import argparse
import json
import resource
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from maxentdp import envs
from maxentdp.cli import add_config_options
from maxentdp.config import make_config
from maxentdp.errors import ConfigError
from maxentdp.learner import Learner
from maxentdp.replay import ReplayBuffer, predicted_nbytes
from maxentdp.trainer import train


def own_fields(a) -> dict:
    """The config fields this benchmark sets itself from its own options (a train option may not set them)."""
    return dict(
        env=a.env,
        algo=a.algo,
        steps=a.warmup + a.updates,
        start_steps=a.warmup,
        eval_episodes=0,
        log_every=max(1, a.updates // 4),
        checkpoint_every=a.warmup + a.updates,
    )


def speed(a, overrides: dict) -> dict:
    cfg = make_config(a.preset, **overrides, **own_fields(a))
    with tempfile.TemporaryDirectory() as d:
        s = train(cfg, Path(d) / "run", progress=False, quiet=True, sync_timing=True)
        saved = json.loads((Path(d) / "run" / "config.json").read_text())["config"]  # what it trained with
    sps = s["learning_steps"] / s["learning_wall_s"]
    return {
        "env": a.env,
        "preset": a.preset,
        "algo": a.algo,
        "overrides": {k: saved[k] for k in overrides},
        "platform": jax.devices()[0].platform,
        "warmup": a.warmup,
        "ms_per_step": round(1e3 / sps, 3),
        "first_update_s": round(s["first_update_s"], 2),
        "learning_steps": s["learning_steps"],
        "learning_wall_s": round(s["learning_wall_s"], 2),
        "steps_per_s": round(sps, 3),
        "host_overhead_share": round(1 - s["update_share"], 4),
        "compiles": s["compiles"],
    }


def memory(a) -> dict:
    cfg = make_config(a.preset, env=a.env).resolved()
    env = envs.make_env(a.env)
    od, ad = envs.env_dims(env)
    pred = predicted_nbytes(a.buffer, od, ad)
    rb = ReplayBuffer(a.buffer, od, ad)
    rng = np.random.default_rng(0)
    chunk = 100_000
    for i in range(0, a.buffer, chunk):  # touch every page, as a full buffer would
        n = min(chunk, a.buffer - i)
        for k, v in rb.data.items():
            v[i : i + n] = rng.standard_normal(v[i : i + n].shape, dtype=np.float32) if k != "terminated" else 0.0
    rb.size = a.buffer
    agent = Learner(cfg, od, ad)
    st = agent.init(jax.random.PRNGKey(0))
    rss = []
    t = time.time()
    for _ in range(a.updates):
        st, m = agent.update(st, rb.sample(rng, cfg.batch_size))
        jax.block_until_ready(m)
        rss.append(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024)
    return {
        "env": a.env,
        "preset": a.preset,
        "buffer": a.buffer,
        "predicted_buffer_gib": round(pred / 2**30, 3),
        "peak_rss_gib": round(rss[-1] / 2**30, 3),
        "rss_after_first_update_gib": round(rss[0] / 2**30, 3),
        "rss_growth_after_first_update_mib": round((rss[-1] - rss[0]) / 2**20, 1),
        "updates": a.updates,
        "seconds": round(time.time() - t, 1),
        "compiles": agent.trace_count,
    }


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="HalfCheetah-v5")
    p.add_argument("--preset", default="paper")
    p.add_argument("--algo", default="maxentdp", choices=("maxentdp", "sac"))
    p.add_argument("--warmup", type=int, default=1000)
    p.add_argument("--updates", type=int, default=60)
    p.add_argument("--memory", action="store_true")
    p.add_argument("--buffer", type=int, default=1_000_000)
    a, rest = p.parse_known_args()
    q = argparse.ArgumentParser(prog=p.prog, add_help=False)  # the train options, e.g. --qne-candidates 128
    add_config_options(q)
    overrides = vars(q.parse_args(rest))
    if clash := sorted(own_fields(a).keys() & overrides.keys()):
        p.error(f"{', '.join(clash)} are set by this benchmark (--env, --algo, --warmup, --updates); drop them.")
    if a.memory and overrides:
        p.error("--memory times a preset's update alone; run it without train options.")
    try:
        r = memory(a) if a.memory else speed(a, overrides)
    except ConfigError as e:
        p.error(str(e))
    for k, v in r.items():
        print(f"{k:34s} {v}")
    print(json.dumps(r))


if __name__ == "__main__":
    main()

"""Time one update (and one exploration action) at a preset, against a matmul reference.

    python benchmarks/update_step.py --preset paper --env HalfCheetah-v5 [--json]
    python benchmarks/update_step.py --preset paper --env all --updates 10

``ratio = update_ms / matmul_ms`` where ``matmul_ms`` is the median time, in the same process, of a
jitted float32 (128000 x 256) @ (256 x 256) product (precision "highest": true float32 on GPUs too):
the reference that makes numbers from noisy,
shared machines comparable. The reference is timed in rounds interleaved with the updates (a few
products, then a few updates, and so on), so that both see the same spells of noise from other
tenants of the machine. With ``--json`` the last line of output is one JSON object per env
(a list when ``--env all``).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from maxentdp import envs
from maxentdp.config import MATMUL_PRECISIONS, make_config
from maxentdp.learner import LAYOUTS, Learner

SEED_ENVS = ["HalfCheetah-v5", "Swimmer-v5", "Hopper-v5", "Walker2d-v5", "Ant-v5", "Humanoid-v5"]


class MatmulReference:
    """The jitted float32 (128000 x 256) @ (256 x 256) product; ``time(n)`` records n timings (ms)."""

    def __init__(self):
        self.a = jax.random.normal(jax.random.PRNGKey(0), (128000, 256), jnp.float32)
        self.b = jax.random.normal(jax.random.PRNGKey(1), (256, 256), jnp.float32)
        self.f = jax.jit(lambda x, y: jnp.matmul(x, y, precision="highest"))  # true float32, also on GPUs
        self.f(self.a, self.b).block_until_ready()
        self.times: list[float] = []

    def time(self, n: int) -> None:
        for _ in range(n):
            t = time.perf_counter()
            self.f(self.a, self.b).block_until_ready()
            self.times.append(1e3 * (time.perf_counter() - t))

    def median(self) -> float:
        return statistics.median(self.times)


def random_batch(rng, B, od, ad):
    return {
        "obs": rng.normal(size=(B, od)).astype(np.float32),
        "action": rng.uniform(-1, 1, (B, ad)).astype(np.float32),
        "reward": rng.normal(size=B).astype(np.float32),
        "next_obs": rng.normal(size=(B, od)).astype(np.float32),
        "terminated": np.zeros(B, np.float32),
    }


def bench_env(
    env_id: str, preset: str, updates: int, overrides: dict, rounds_of: int = 4, layout: str = "auto"
) -> dict:
    """Time ``updates`` updates after the compiling one, with 3 reference products before every ``rounds_of``."""
    cfg = make_config(preset, env=env_id, **overrides).resolved()
    env = envs.make_env(env_id)
    od, ad = envs.env_dims(env)
    env.close()
    agent = Learner(cfg, od, ad, layout=layout)
    state = agent.init(jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)
    batches = [random_batch(rng, cfg.batch_size, od, ad) for _ in range(4)]
    t = time.perf_counter()
    state, m = agent.update(state, batches[0])
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t
    ref = MatmulReference()
    ts = []
    for i in range(updates):
        if i % rounds_of == 0:
            ref.time(3)
        t = time.perf_counter()
        state, m = agent.update(state, batches[i % 4])
        jax.block_until_ready(m)
        ts.append(time.perf_counter() - t)
    ref.time(3)
    obs = jnp.zeros(od, jnp.float32)
    state, a, _ = agent.act(state, obs)
    np.asarray(a)
    acts = []
    for _ in range(50):
        t = time.perf_counter()
        state, a, _ = agent.act(state, obs)
        np.asarray(a)
        acts.append(time.perf_counter() - t)
    mm = ref.median()
    upd = 1e3 * statistics.median(ts)
    return {
        "env": env_id,
        "preset": preset,
        "device": str(jax.devices()[0].device_kind),
        "platform": jax.devices()[0].platform,
        "jax_version": jax.__version__,
        "obs_dim": od,
        "act_dim": ad,
        "batch_size": cfg.batch_size,
        "K": cfg.qne_candidates,
        "N": cfg.logprob_samples,
        "T_logprob": cfg.logprob_steps,
        "compile_s": round(compile_s, 3),
        "update_ms": round(upd, 3),
        "update_ms_min": round(1e3 * min(ts), 3),
        "act_ms": round(1e3 * statistics.median(acts), 3),
        "matmul_ms": round(mm, 3),
        "matmul_ms_min": round(min(ref.times), 3),
        "ratio": round(upd / mm, 3),
        "updates": updates,
        "layout": agent.layout,
        "matmul_precision": cfg.matmul_precision,
        "recompiled": agent.trace_count != 1,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="paper")
    p.add_argument("--env", default="HalfCheetah-v5", help="an env id, or 'all' for the six MuJoCo tasks")
    p.add_argument("--updates", type=int, default=20, help="timed updates after the first (compiling) one")
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument(
        "--layout",
        default="auto",
        choices=LAYOUTS,
        help="the agent's layout of the hot paths (auto: blocked on CPU, flat elsewhere)",
    )
    p.add_argument(
        "--matmul-precision",
        default="float32",
        choices=MATMUL_PRECISIONS,
        help="the agent's --matmul-precision (the reference product stays float32)",
    )
    p.add_argument("--json", action="store_true")
    a = p.parse_args()
    overrides = {"matmul_precision": a.matmul_precision}
    if a.batch_size is not None:
        overrides["batch_size"] = a.batch_size
    ids = SEED_ENVS if a.env == "all" else [a.env]
    results = []
    print(
        f"{'env':16s} {'preset':6s} {'device':8s} {'compile_s':>9s} {'update_ms':>10s} {'act_ms':>7s} "
        f"{'matmul_ms':>9s} {'ratio':>6s}"
    )
    for e in ids:
        r = bench_env(e, a.preset, a.updates, overrides, layout=a.layout)
        results.append(r)
        print(
            f"{r['env']:16s} {r['preset']:6s} {r['platform']:8s} {r['compile_s']:9.2f} {r['update_ms']:10.2f} "
            f"{r['act_ms']:7.2f} {r['matmul_ms']:9.2f} {r['ratio']:6.2f}",
            flush=True,
        )
    if a.json:
        print(json.dumps(results[0] if len(results) == 1 else results))


if __name__ == "__main__":
    main()

"""What lower-precision matrix products do to the paper configuration's two estimates.

    python benchmarks/precision.py --env HalfCheetah-v5 [--json]

For ``--matmul-precision`` bfloat16 and an emulated TensorFloat-32 (operands rounded to 10 mantissa
bits, as NVIDIA tensor cores do; a CPU has no TF32 unit), against float32, on a freshly initialised
agent and a random batch at the paper sizes:

* QNE's weights softmax(Q / alpha) over the 256 x 500 candidates (target critics, min of two), with
  critics first fitted (``--fit-steps`` Adam steps, float32) to a synthetic Q of HalfCheetah's scale
  late in training: ~1000, varying by tens across actions. Printed: rms |dQ| and the mean total-
  variation distance between the float32 weights and the reduced-precision ones at alpha = 0.2
  (HalfCheetah's temperature) and at larger alphas, which stand for critics whose values differ
  less across a state's candidates — 0 is the same weighting, 1 a disjoint one;
* the log-probability estimate log pi(a'|s') (docs/algorithm.md §6) of the policy's own next actions:
  mean |d log pi| in nats, next to the spread (std) of log pi over the batch;
* the update's time with each (bfloat16 only; emulated TF32 is not a speed).

The policy is freshly initialised and the critics fitted to a made-up function: a first-order guide
to the size of the errors, not a learning study.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from maxentdp import diffusion as dfn
from maxentdp import envs
from maxentdp import networks as nets
from maxentdp.config import make_config
from maxentdp.learner import Learner

sys.path.insert(0, str(Path(__file__).resolve().parent))
from update_step import random_batch  # noqa: E402


def _round_tf32(x):
    """Round float32 to 10 mantissa bits (nearest, ties to even), as TF32 tensor cores read operands."""
    b = jax.lax.bitcast_convert_type(x, jnp.uint32)
    b = (b + jnp.uint32(0xFFF) + ((b >> 13) & jnp.uint32(1))) & jnp.uint32(0xFFFFE000)
    return jax.lax.bitcast_convert_type(b, jnp.float32)


def _matmul_tf32(x, w):
    return jnp.matmul(_round_tf32(x), _round_tf32(w), precision="highest")


def estimates(agent: Learner, st, batch, precision: str):
    """(QNE candidate Q-values (B, K), log pi(a'|s') (B,)) computed with every product at ``precision``."""
    c = agent.cfg
    emulate = precision == "tf32-emulated"

    def f(st, batch):
        with nets.matmul_precision("float32" if emulate else precision):
            k1, k2, k3, k4 = jax.random.split(jax.random.PRNGKey(7), 4)
            a_t, ab, _ = dfn.noise_actions(k1, batch["action"])
            _, a0 = dfn.qne_candidates(k2, a_t, ab, c.qne_candidates)
            qs = nets.critic_apply_factored(st.critic_target, batch["obs"][:, None, :], a0)
            q = agent.q_reduce(qs, k3)
            a_next = agent.policy.sample(st.actor, batch["next_obs"], k4)
            return q, agent.policy.log_prob(st.actor, batch["next_obs"], a_next, k4)

    original = nets.matmul
    if emulate:
        nets.matmul = _matmul_tf32
    try:
        return jax.jit(f)(st, batch)
    finally:
        nets.matmul = original


def synthetic_q(obs, act):
    """~1000 + tens: a smooth made-up critic of HalfCheetah's late-training scale."""
    u = jnp.linspace(-1.0, 1.0, obs.shape[-1]) / np.sqrt(obs.shape[-1])
    v = jnp.linspace(0.5, 1.5, act.shape[-1])
    return 1000.0 + 100.0 * jnp.tanh(obs @ u) + 30.0 * jnp.sum(jnp.sin(2.0 * act * v + (obs @ u)[..., None]), -1)


def fit_critics(critic, od: int, ad: int, steps: int):
    """Adam-fit every ensemble member (float32) to :func:`synthetic_q` on N(0, 1) states, U(-1, 1) actions."""
    tx = optax.adam(1e-3)

    def loss(p, obs, act):
        return jnp.mean((nets.critic_apply(p, obs, act) - synthetic_q(obs, act)) ** 2)

    @jax.jit
    def step(p, o, key):
        ko, ka = jax.random.split(key)
        obs, act = jax.random.normal(ko, (1024, od)), jax.random.uniform(ka, (1024, ad), minval=-1, maxval=1)
        l, g = jax.value_and_grad(loss)(p, obs, act)
        u, o = tx.update(g, o, p)
        return optax.apply_updates(p, u), o, l

    o = tx.init(critic)
    for i in range(steps):
        critic, o, l = step(critic, o, jax.random.PRNGKey(100 + i))
    return critic, float(l)


def tv_distance(q_a, q_b, alpha: float) -> float:
    wa, wb = jax.nn.softmax(q_a / alpha, axis=-1), jax.nn.softmax(q_b / alpha, axis=-1)
    return float(jnp.mean(0.5 * jnp.sum(jnp.abs(wa - wb), axis=-1)))


def update_ms(agent: Learner, st, batch, n: int) -> float:
    f = jax.jit(agent._update)
    jax.block_until_ready(f(st, batch))
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        jax.block_until_ready(f(st, batch))
        ts.append(1e3 * (time.perf_counter() - t))
    return statistics.median(ts)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="HalfCheetah-v5")
    p.add_argument("--updates", type=int, default=6, help="timed updates per precision")
    p.add_argument("--fit-steps", type=int, default=1500, help="Adam steps fitting the critics to the synthetic Q")
    p.add_argument(
        "--alphas",
        default="0.2,2,20",
        help="temperatures at which the QNE weights are compared "
        "(0.2 is HalfCheetah's; larger ones stand for critics whose values differ less across candidates)",
    )
    p.add_argument("--json", action="store_true")
    a = p.parse_args()
    env = envs.make_env(a.env)
    od, ad = envs.env_dims(env)
    env.close()
    agents = {
        pr: Learner(make_config("paper", env=a.env, matmul_precision=pr), od, ad) for pr in ("float32", "bfloat16")
    }
    st = agents["float32"].init(jax.random.PRNGKey(0))
    critic, fit_loss = fit_critics(st.critic_target, od, ad, a.fit_steps)
    st = st.replace(critic_target=critic)
    batch = random_batch(np.random.default_rng(0), 256, od, ad)
    q32, lp32 = estimates(agents["float32"], st, batch, "float32")
    spread = float(jnp.mean(jnp.std(q32, axis=-1)))
    out = {
        "env": a.env,
        "device": str(jax.devices()[0].device_kind),
        "platform": jax.devices()[0].platform,
        "jax_version": jax.__version__,
        "fit_mse": fit_loss,
        "q_mean": float(q32.mean()),
        "q_spread_over_candidates": spread,
        "logp_std": float(jnp.std(lp32)),
    }
    print(
        f"{a.env} on {out['platform']}: fitted critics (mse {fit_loss:.1f}): Q mean {out['q_mean']:.1f}, std over "
        f"a state's candidates {spread:.1f}; float32 log pi: mean {float(lp32.mean()):.3f}, std {out['logp_std']:.3f}"
    )
    alphas = [float(x) for x in a.alphas.split(",")]
    print(f"{'products':14s} {'rms |dQ|':>9s} {'mean |d log pi|':>16s}  QNE weights TV at alpha = {alphas}")
    for name, agent in (("bfloat16", agents["bfloat16"]), ("tf32-emulated", agents["float32"])):
        q, lp = estimates(agent, st, batch, name)
        dq = float(jnp.sqrt(jnp.mean((q - q32) ** 2)))
        tv = {al: tv_distance(q32, q, al) for al in alphas}
        dlp = float(jnp.mean(jnp.abs(lp - lp32)))
        out[name] = {"q_rms_abs_err": dq, "qne_weights_tv": tv, "logp_mean_abs_err": dlp}
        print(f"{name:14s} {dq:9.3f} {dlp:16.4f}  " + "  ".join(f"{tv[al]:.3f}" for al in alphas))
    t32 = update_ms(agents["float32"], st, batch, a.updates)
    t16 = update_ms(agents["bfloat16"], st, batch, a.updates)
    out.update(
        {
            "update_ms_float32": round(t32, 2),
            "update_ms_bfloat16": round(t16, 2),
            "speedup_bfloat16": round(t32 / t16, 3),
        }
    )
    print(f"update: float32 {t32:.1f} ms, bfloat16 {t16:.1f} ms ({t32 / t16:.2f}x)")
    if a.json:
        print(json.dumps(out))


if __name__ == "__main__":
    main()

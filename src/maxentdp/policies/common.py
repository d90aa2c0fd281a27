"""What more than one policy does the same way."""

from __future__ import annotations

import jax.numpy as jnp

from .. import networks as nets


def best_of(policy, params, critic, obs, key, candidates: int):
    """The best of ``candidates`` samples of ``policy`` at one observation (S,) -> (d,) by the min over the
    ensemble ``critic`` (the paper's evaluation protocol, docs/algorithm.md §10); 1: a plain sample."""
    if candidates == 1:
        return policy.sample(params, obs[None], key)[0]
    o = jnp.broadcast_to(obs, (candidates, obs.shape[-1]))
    a = policy.sample(params, o, key)
    q = nets.critic_apply_factored(critic, o, a).min(axis=0)
    return a[jnp.argmax(q)]

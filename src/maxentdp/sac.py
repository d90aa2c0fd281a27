"""A tanh-Gaussian SAC policy (Haarnoja et al. 2019) in the same agent, trainer and logs.

Only the policy differs from MaxEntDP: the critics, targets, ensemble rule, replay, RND, UCB,
temperature autotuning (always on for SAC), checkpoints and metrics are the shared ones, so that
diffusion and Gaussian policies are compared on equal terms. Evaluation acts with the mean action.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import optax

from . import networks as nets
from .agent import Agent, AgentState

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


class SACAgent(Agent):
    def init_actor(self, key):
        c = self.cfg
        return nets.mlp_init(key, (self.obs_dim, *c.actor_hidden, 2 * self.act_dim))

    def _dist(self, actor, obs):
        out = nets.mlp_apply(actor, obs, jax.nn.relu)
        mu, log_std = jnp.split(out, 2, axis=-1)
        # smooth squashing of log std into its range (as in SBX/CleanRL)
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (jnp.tanh(log_std) + 1.0)
        return mu, log_std

    def rsample(self, actor, obs, key):
        """Reparameterised a = tanh(mu + std * z) and its exact log-density (change of variables)."""
        mu, log_std = self._dist(actor, obs)
        z = jax.random.normal(key, mu.shape)
        u = mu + jnp.exp(log_std) * z
        a = jnp.tanh(u)
        logp = jnp.sum(-0.5 * z ** 2 - log_std - 0.5 * math.log(2 * math.pi), axis=-1)
        logp = logp - jnp.sum(2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u)), axis=-1)
        return a, logp

    def sample(self, actor, obs, key):
        return self.rsample(actor, obs, key)[0]

    def log_prob(self, actor, obs, a, key):  # exact; used only where a density of given actions is asked
        mu, log_std = self._dist(actor, obs)
        a = jnp.clip(a, -1 + 1e-6, 1 - 1e-6)
        u = jnp.arctanh(a)
        z = (u - mu) / jnp.exp(log_std)
        logp = jnp.sum(-0.5 * z ** 2 - log_std - 0.5 * math.log(2 * math.pi), axis=-1)
        return logp - jnp.sum(jnp.log(1 - a ** 2 + 1e-6), axis=-1)

    def next_action_logp(self, actor, nobs, k_next, k_lp, need_lp: bool):
        return self.rsample(actor, nobs, k_next)

    def actor_step(self, st: AgentState, obs, act, alpha, k_noise, k_cand, k_sub):
        """SAC policy loss E[alpha log pi(a|s) - Qmin(s, a)], a reparameterised, online critics."""

        def loss_fn(p):
            a, logp = self.rsample(p, obs, k_noise)
            q = self.q_reduce(nets.critic_apply_factored(st.critic, obs, a), k_sub)
            return jnp.mean(alpha * logp - q)

        loss, g = jax.value_and_grad(loss_fn)(st.actor)
        upd, opt = self.actor_tx.update(g, st.actor_opt, st.actor)
        return optax.apply_updates(st.actor, upd), opt, loss, jnp.asarray(0.0)

    def _act_eval(self, st: AgentState, obs, key):
        return jnp.tanh(self._dist(st.actor, obs)[0])

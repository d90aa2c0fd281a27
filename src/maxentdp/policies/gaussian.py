"""The tanh-Gaussian SAC policy (Haarnoja et al. 2018), trained by the same learner as MaxEntDP.

Only the policy differs: the critics, targets, ensemble rule, replay, RND, UCB, temperature
autotuning (always on for SAC, see ``Config.resolved``), checkpoints and metrics are the learner's,
so that diffusion and Gaussian policies are compared on equal terms. Evaluation acts with the mean
action.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from .. import networks as nets
from . import own_options
from .gaussian_options import GaussianOptions

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


class GaussianPolicy:
    """a = tanh(mu(s) + std(s) z), z ~ N(0, I), from one MLP with outputs (mu, log std)."""

    def __init__(self, cfg, obs_dim: int, act_dim: int, layout: str):
        self.cfg, self.opts = cfg, own_options(GaussianOptions, cfg)  # the shared options, and this policy's own
        self.obs_dim, self.act_dim = int(obs_dim), int(act_dim)

    def init(self, key):
        sizes = (self.obs_dim, *self.cfg.actor_hidden, 2 * self.act_dim)
        return nets.norm_mlp_init(key, sizes) if self.opts.actor_norm == "renorm" else nets.mlp_init(key, sizes)

    def _net(self, params, obs, train: bool = False):
        """The MLP's output (mu and the raw log std) and, for a :class:`networks.NormMLP` in training mode, the new
        running statistics (else None). With ``--actor-norm renorm`` the actor is a ``NormMLP``, applied in
        inference mode (running statistics) unless ``train`` (the actor loss: the batch ``obs``'s statistics)."""
        if not isinstance(params, nets.NormMLP):
            return nets.mlp_apply(params, obs, jax.nn.relu), None
        c = self.cfg
        if train:
            return nets.norm_mlp_train(
                params.params, params.stats, params.steps, obs, c.renorm_momentum, c.renorm_warmup
            )
        return nets.norm_mlp_inference(params.params, params.stats, obs), None

    @staticmethod
    def _head(out):
        """(mu, log std) from the MLP's output, log std squashed smoothly into its range (as in SBX/CleanRL)."""
        mu, log_std = jnp.split(out, 2, axis=-1)
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (jnp.tanh(log_std) + 1.0)
        return mu, log_std

    def dist(self, params, obs):
        """(mu, log std) of the pre-tanh Gaussian (inference mode for a renormalised actor)."""
        return self._head(self._net(params, obs)[0])

    @staticmethod
    def _squash(mu, log_std, key):
        """a = tanh(mu + std z), z ~ N(0, I), and its exact log-density (change of variables)."""
        z = jax.random.normal(key, mu.shape)
        u = mu + jnp.exp(log_std) * z
        a = jnp.tanh(u)
        logp = jnp.sum(-0.5 * z**2 - log_std - 0.5 * math.log(2 * math.pi), axis=-1)
        logp = logp - jnp.sum(2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u)), axis=-1)
        return a, logp

    def rsample(self, params, obs, key):
        """Reparameterised a = tanh(mu + std * z) and its exact log-density (change of variables)."""
        return self._squash(*self.dist(params, obs), key)

    def sample(self, params, obs, key):
        return self.rsample(params, obs, key)[0]

    def sample_logp(self, params, obs, key, logp_key):
        """The sample and its exact density (``logp_key`` is not needed)."""
        return self.rsample(params, obs, key)

    def log_prob(self, params, obs, a, key=None):
        """Exact log pi(a|s) of given actions (the learner never needs it; tests and analyses do)."""
        mu, log_std = self.dist(params, obs)
        a = jnp.clip(a, -1 + 1e-6, 1 - 1e-6)
        u = jnp.arctanh(a)
        z = (u - mu) / jnp.exp(log_std)
        logp = jnp.sum(-0.5 * z**2 - log_std - 0.5 * math.log(2 * math.pi), axis=-1)
        return logp - jnp.sum(jnp.log(1 - a**2 + 1e-6), axis=-1)

    def actor_loss(self, critic, critic_target, obs, act, alpha, keys, actor=None):
        """SAC's policy loss E[alpha log pi(a|s) - Q(s, a)], a reparameterised from the state, Q the
        ensemble rule over the online critics (replay actions and the candidate key are not used)."""
        k_noise, _, k_sub = keys

        def loss_fn(params):
            norm = isinstance(params, nets.NormMLP)  # training mode: the loss and the new running statistics
            out, stats = self._net(params, obs, train=norm)
            a, logp = self._squash(*self._head(out), k_noise)
            q = nets.q_min_subset(nets.critic_apply_factored(critic, obs, a), k_sub, self.cfg.critic_subset)
            loss = jnp.mean(alpha * logp - q)
            return (loss, stats) if norm else loss

        # No QNE weights here, so no train/qne_weight_max: a policy reports only the metrics it has.
        return loss_fn, {}

    def eval_action(self, params, critic_target, obs, key):
        """The mean action tanh(mu(s))."""
        return jnp.tanh(self.dist(params, obs)[0])

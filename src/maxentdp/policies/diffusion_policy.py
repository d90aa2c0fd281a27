"""The MaxEntDP policy (Dong et al. 2025): a diffusion policy trained by Q-weighted noise estimation.

The noise network is the factored fast path of ``networks`` (equal to the reference networks, see
tests); sampling is DDPM with x0 clipping, log pi is the paper's Eq. 7 estimate, the actor target is
QNE (the paper), QSM or iDEM, and evaluation takes the best of ``eval_candidates`` samples by min
target Q (docs/algorithm.md). With ``--squash tanh`` the network models u = atanh(a) and every density and
target is taken through tanh (docs/algorithm.md §6c).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .. import diffusion as dfn
from .. import networks as nets
from . import own_options
from .common import best_of
from .diffusion_options import DiffusionOptions


class DiffusionPolicy:
    """Noise-prediction network eps(a_t, t | s) and the estimators built on it."""

    def __init__(self, cfg, obs_dim: int, act_dim: int, layout: str):
        """``layout == "blocked"`` evaluates the log-probability one grid step at a time and QNE in
        blocks of ~8k candidate rows, with the critics one after the other; ``"flat"`` in one batch each."""
        self.cfg, self.opts = cfg, own_options(DiffusionOptions, cfg)  # the shared options, and this policy's own
        self.obs_dim, self.act_dim = int(obs_dim), int(act_dim)
        self.chunk_logprob = self.chunk_qne = self.loop_critics = layout == "blocked"
        self.squash = self.opts.squash == "tanh"
        self.box = dfn.U_BOUND if self.squash else 1.0  # where the model's x_0 lies: the action box, or u's range

    def init(self, key):
        o = self.opts
        return nets.noise_init(
            key, self.obs_dim, self.act_dim, self.cfg.actor_hidden, o.time_hidden, o.fourier_features
        )

    def _eps_fn(self, params, obs):
        """The noise network at the sampler's grid step i: (x, i) -> eps, the state and time parts computed once."""
        T, d = self.opts.diffusion_steps, self.act_dim
        h_obs = nets.noise_obs_features(params, obs, d)  # (B, H)
        h_t = nets.noise_time_features(params, dfn.sampler_logsnr(T, self.opts.sampler_spacing), d)  # (T, H)
        return lambda x, i: nets.noise_head(params, h_obs + h_t[i], x)

    def _eps_level_fn(self, params, obs):
        """The noise network at level j (0..T) of the sampler grid (``diffusion.heun_sample``): (x, j) -> eps."""
        T, d = self.opts.diffusion_steps, self.act_dim
        h_obs = nets.noise_obs_features(params, obs, d)
        levels = dfn.sampler_levels(T, self.opts.sampler_spacing)
        h_t = nets.noise_time_features(params, dfn.logsnr_from_alpha_bar(levels), d)  # (T + 1, H)
        return lambda x, j: nets.noise_head(params, h_obs + h_t[j], x)

    def _deterministic(self, params, obs, key, with_logp: bool):
        """``--sampler ddim``, ``heun`` or ``dpm2m``: (a, exact log pi or None)."""
        o, shape, sq = self.opts, (*obs.shape[:-1], self.act_dim), self.squash
        T, sp = o.diffusion_steps, o.sampler_spacing
        if o.sampler == "heun":
            return dfn.heun_sample(self._eps_level_fn(params, obs), key, shape, T, with_logp, sq, sp)[:2]
        flow = dfn.dpm2m_sample if o.sampler == "dpm2m" else dfn.ddim_sample
        return flow(self._eps_fn(params, obs), key, shape, T, with_logp, sq, sp)[:2]

    def sample(self, params, obs, key):
        """a ~ pi(.|s) by DDPM with x0 clipping, or deterministically (``--sampler ddim|heun|dpm2m``); (B, S) ->
        (B, d)."""
        if self.opts.sampler != "ddpm":
            return self._deterministic(params, obs, key, with_logp=False)[0]
        T, shape = self.opts.diffusion_steps, (*obs.shape[:-1], self.act_dim)
        return dfn.ddpm_sample(self._eps_fn(params, obs), key, shape, T, self.opts.sampler_spacing)

    def log_prob(self, params, obs, a, key):
        """log pi(a|s) of given actions by the paper's Eq. 7 (``--logprob-rule exact`` applies to the sampler's own
        samples, :meth:`sample_logp`; given actions fall back to the midpoint rule). obs (B, S), a (B, d) -> (B,).

        The observation part of the first layer is computed once and the time part once per grid step;
        the blocked layout runs the grid steps one at a time (the (B*N, H) activations stay in cache).
        """
        o, d = self.opts, self.act_dim
        h_obs = nets.noise_obs_features(params, obs, d)[..., None, :]  # (B, 1, H)

        def eps_fn(a_t, logsnr):  # (B, N, d), ()
            return nets.noise_head(params, h_obs + nets.noise_time_features(params, logsnr, d), a_t)

        rule = "midpoint" if o.logprob_rule == "exact" else o.logprob_rule
        n, steps = o.logprob_samples, o.logprob_steps
        return dfn.log_prob(eps_fn, key, a, n, steps, rule, map_steps=self.chunk_logprob, squash=self.squash)

    def sample_logp(self, params, obs, key, logp_key):
        """a ~ pi(.|s) by the sampler and log pi(a|s): by Eq. 7 with ``logp_key``, or with ``--logprob-rule exact``
        the deterministic sampler's exact density of its own sample (``diffusion.ddim_sample``, ``heun_sample``,
        ``dpm2m_sample``)."""
        if self.opts.logprob_rule == "exact":
            return self._deterministic(params, obs, key, with_logp=True)
        a = self.sample(params, obs, key)
        return a, self.log_prob(params, obs, a, logp_key)

    def q_reduce(self, qs, key):
        """The ensemble rule of the QNE weights (the critic target's): min over a random subset."""
        return nets.q_min_subset(qs, key, self.cfg.critic_subset)

    def qne_chunk(self, B: int, K: int) -> int:
        """States per block of the QNE critic evaluation: the largest divisor of B with <= 8192 rows."""
        if not self.chunk_qne:
            return B
        target = max(1, 8192 // K)
        return max(d for d in range(1, min(B, target) + 1) if B % d == 0)

    def actor_loss(self, critic, critic_target, obs, act, alpha, keys, actor=None):
        """Q-weighted noise estimation with the target critics: ||eps(a_t, t|s) - eps*||^2 on noised
        replay actions a_t, with eps* from :meth:`actor_target`; reports the largest QNE weight. ``actor``, the
        noise network before this update, is read by ``--actor-target qne-mix`` alone (its proposal)."""
        k_noise, k_cand, k_sub = keys
        if self.squash:  # the network models u = atanh(a): QNE noises the replay's u (docs/algorithm.md §6c)
            act = dfn.squash_inverse(act)
        a_t, ab, _ = dfn.noise_actions(k_noise, act)
        logsnr = dfn.logsnr_from_alpha_bar(ab[..., 0])
        proposal = None
        if self.opts.actor_target == "qne-mix":
            current = jax.lax.stop_gradient(actor)
            moments = dfn.tweedie_moments(lambda x: nets.noise_apply_factored(current, obs, x, logsnr), a_t, ab)
            proposal = dfn.mixture_proposal(*moments, ab, self.opts.qne_mix_width)
        eps_star, am = self.actor_target(critic_target, obs, a_t, ab, alpha, k_cand, k_sub, proposal)

        def loss_fn(params):
            pred = nets.noise_apply_factored(params, obs, a_t, logsnr)
            return jnp.mean((pred - eps_star) ** 2)

        return loss_fn, {"train/qne_weight_max": am["w_max"]}

    def actor_target(self, target_params, obs, a_t, ab, alpha, k_cand, k_sub, proposal=None):
        """eps* of the actor loss: QNE (default), QNE with a mixture proposal (``proposal`` = (mean, std) of its
        second half), QSM or iDEM (docs/algorithm.md §5, §5b). With ``--squash tanh`` a_t is the noised u, the
        critics see tanh(u) and the target density of u carries tanh's log-Jacobian (docs/algorithm.md §6c)."""
        o = self.opts
        if o.actor_target == "qsm":

            def q_at(a):
                return self.q_reduce(nets.critic_apply(target_params, obs, a), k_sub).sum()

            g, temperature = self._score(q_at, a_t, alpha)
            eps_star = dfn.qsm_target(g, ab, temperature)
            if o.clip_target:
                eps_star = dfn.clip_target_to_box(eps_star, a_t, ab, self.box)
            return jax.lax.stop_gradient(eps_star), {"w_max": jnp.asarray(0.0)}
        if self.squash:  # candidates u_0^k, held within the replay's range of u
            eps_k, x0 = dfn.qne_candidates(k_cand, a_t, ab, o.qne_candidates, bound=self.box)
            a0 = jnp.tanh(x0)
        elif proposal is None:
            eps_k, a0 = dfn.qne_candidates(k_cand, a_t, ab, o.qne_candidates)  # (B, K, d)
            x0 = a0
        else:
            eps_k, a0, log_corr = dfn.mixture_candidates(k_cand, a_t, ab, *proposal, o.qne_candidates)
            x0 = a0
        h = nets.critic_obs_features(target_params, obs)[:, :, None, :]  # (E, B, 1, H)

        def q_cand(h, a):
            return self.q_reduce(nets.critic_head(target_params, h, a, self.loop_critics), k_sub)  # (b, K)

        B, K = a0.shape[0], a0.shape[1]
        bc = self.qne_chunk(B, K)
        if bc < B:
            # Blocks of bc states (about 8k candidate rows) at a time: activations stay in cache.
            hs = jnp.moveaxis(h.reshape(h.shape[0], B // bc, bc, 1, h.shape[-1]), 1, 0)  # (n, E, bc, 1, H)
            qk = jax.lax.map(lambda x: q_cand(*x), (hs, a0.reshape(B // bc, bc, K, -1))).reshape(B, K)
        else:
            qk = q_cand(h, a0)
        if self.squash:
            eps_star, w = dfn.squashed_qne_target(qk, eps_k, x0, alpha)
        elif proposal is None:
            eps_star, w = dfn.qne_target(qk, eps_k, alpha)
        else:
            eps_star, w = dfn.mixture_qne_target(qk, eps_k, log_corr, alpha)
        if o.actor_target == "idem":  # the candidates' scores (in u with --squash tanh)
            gk, temperature = self._score(lambda a: q_cand(h, a).sum(), x0, alpha)
            eps_grad = dfn.idem_target(gk, w, ab, temperature)
            # --grad-share: a convex blend with QNE's target of the same candidates (1, constant: iDEM alone,
            # exactly); --grad-share-schedule signal scales the share by alpha_bar_t of each sample
            if o.grad_share_schedule == "signal":
                eps_grad = dfn.blend_targets(eps_star, eps_grad, o.grad_share * ab)
            elif o.grad_share != 1.0:
                eps_grad = dfn.blend_targets(eps_star, eps_grad, o.grad_share)
            if o.grad_bound is not None:  # --grad-bound: held within c of QNE's target, per dimension
                eps_grad = dfn.bound_target(eps_star, eps_grad, o.grad_bound)
            eps_star = eps_grad
        if o.clip_target:  # the implied posterior mean held in the box (with --squash tanh: the candidates' range)
            eps_star = dfn.clip_target_to_box(eps_star, a_t, ab, self.box)
        return jax.lax.stop_gradient(eps_star), {"w_max": w.max(axis=-1).mean()}

    def _score(self, q_sum, x, alpha):
        """The gradient the targets qsm and idem scale, and the temperature they divide it by: grad_a Q(s, a) and
        alpha; with ``--squash tanh`` the whole score of pi*(u), grad_u [Q(s, tanh u) / alpha + log |det d tanh /
        du|] (docs/algorithm.md §6c), and 1. ``q_sum(a)``: the summed Q of actions a."""
        if self.squash:
            return jax.grad(lambda u: q_sum(jnp.tanh(u)) / alpha + dfn.tanh_log_det(u).sum())(x), 1.0
        return jax.grad(q_sum)(x), alpha

    def eval_action(self, params, critic_target, obs, key):
        """Best of ``eval_candidates`` samples by min target Q (1: a plain sample). obs (S,) -> (d,)."""
        return best_of(self, params, critic_target, obs, key, self.cfg.eval_candidates)

"""The MaxEntDP agent: one state pytree and pure, compiled functions of it.

``Agent(cfg, obs_dim, act_dim)`` holds only static things (the configuration, the optimisers);
everything that changes lives in :class:`AgentState`. ``init``, ``update``, ``act`` and
``act_eval`` are pure functions of that state, jitted once. ``update`` has no host
synchronisation and can be ``vmap``-ed over seeds.
"""

from __future__ import annotations

import functools
import math
from typing import Any, Optional

import flax.struct
import jax
import jax.numpy as jnp
import optax

from . import diffusion as dfn
from . import networks as nets
from .config import Config, paper_temperature


def soft_target(reward, terminated, q_next, logp_next, alpha, gamma: float, entropy_backup: bool = True):
    """SPEC §2: ``y = r + gamma (1 - terminated) (Qbar(s', a') - alpha log pi(a'|s'))``.

    Only a true termination stops bootstrapping; a time-limit truncation is stored as
    ``terminated = 0`` and bootstraps.
    """
    v = q_next - alpha * logp_next if entropy_backup else q_next
    return reward + gamma * (1.0 - terminated) * v


def alpha_loss(log_alpha, logp, target_entropy: float):
    """Seed Eq. 8: ``J(alpha) = E[-alpha (log pi(a|s) + H_target)]``, with log pi held fixed.

    d J / d log_alpha = -alpha * mean(log pi + H_target): when the entropy -log pi is below the
    target the gradient is negative, so descending it raises alpha.
    """
    return -jnp.exp(log_alpha) * jnp.mean(jax.lax.stop_gradient(logp) + target_entropy)


def ucb_select(qs, coef: float):
    """Chen et al. (2017): index of argmax_m mean_j Q_j + coef * std_j Q_j over candidates; qs (E, M)."""
    mu, sd = qs.mean(axis=0), qs.std(axis=0)
    i = jnp.argmax(mu + coef * sd)
    return i, sd


@flax.struct.dataclass
class RMS:
    """Running mean/variance (parallel-moments update, as in Burda et al.'s RunningMeanStd)."""

    mean: jax.Array
    var: jax.Array
    count: jax.Array

    @classmethod
    def create(cls, shape=()):
        return cls(jnp.zeros(shape, jnp.float32), jnp.ones(shape, jnp.float32), jnp.asarray(1e-4, jnp.float32))

    def update(self, x):
        """Fold in a batch ``x`` of shape (B, *shape)."""
        bm, bv, bc = x.mean(axis=0), x.var(axis=0), x.shape[0]
        delta = bm - self.mean
        tot = self.count + bc
        mean = self.mean + delta * bc / tot
        m2 = self.var * self.count + bv * bc + delta ** 2 * self.count * bc / tot
        return RMS(mean, m2 / tot, tot)


@flax.struct.dataclass
class RNDState:
    predictor: Any
    predictor_opt: Any
    target: Any          # fixed at initialisation, never updated
    obs_rms: RMS
    bonus_rms: RMS


@flax.struct.dataclass
class AgentState:
    actor: Any            # noise-network parameters
    actor_opt: Any
    critic: Any           # ensemble parameters, leading axis E
    critic_opt: Any
    critic_target: Any
    log_alpha: jax.Array  # log temperature (fixed unless auto_alpha)
    alpha_opt: Any
    rnd: Optional[RNDState]
    key: jax.Array
    step: jax.Array       # number of updates done


#: ``Agent(layout=...)`` values.
LAYOUTS = ("auto", "blocked", "flat")


class Agent:
    """Static description of the agent; its methods are pure functions of :class:`AgentState`."""

    def __init__(self, cfg: Config, obs_dim: int, act_dim: int, layout: str = "auto"):
        """``layout`` picks how the hot paths are laid out, never what they compute (tests check both):
        ``"blocked"`` evaluates the log-probability one grid step at a time and QNE in blocks of ~8k
        candidate rows (activations stay in cache) and applies the critics one after the other;
        ``"flat"`` evaluates each as one big batch with the critics vmapped; ``"auto"`` is ``blocked``
        on a CPU, where it was measured faster, and ``flat`` on accelerators, which want big batches
        (not yet measured: ``benchmarks/update_step.py --layout`` compares them)."""
        if layout not in LAYOUTS:
            raise ValueError(f"layout must be 'auto', 'blocked' or 'flat', not {layout!r}")
        if layout == "auto":
            layout = "blocked" if jax.default_backend() == "cpu" else "flat"
        self.layout = layout
        self.cfg = cfg.resolved()
        self.obs_dim, self.act_dim = int(obs_dim), int(act_dim)
        c = self.cfg
        self.actor_tx = optax.adam(optax.cosine_decay_schedule(c.actor_lr, c.actor_lr_decay_steps))
        self.critic_tx = optax.adam(c.critic_lr)
        self.alpha_tx = optax.adam(c.alpha_lr)
        self.rnd_tx = optax.adam(c.rnd_lr)
        self.target_entropy = float(-act_dim if c.target_entropy is None else c.target_entropy)
        ref = paper_temperature(c.env)
        self.alpha_ref = float(ref if ref is not None else c.temperature)
        self.trace_count = 0
        self.chunk_logprob = self.chunk_qne = self.loop_critics = layout == "blocked"
        # Traced inside the configured matmul precision (networks.matmul_precision; float32 by default).
        self._update = self._at_precision(self._update)
        self._act = self._at_precision(self._act)
        self._act_eval = self._at_precision(self._act_eval)
        self.update = jax.jit(self._update, donate_argnums=0)
        self.act = jax.jit(self._act)
        self.act_eval = jax.jit(self._act_eval)
        # Several seeds at once: the same pure functions mapped over a leading seed axis of the state --
        # vmapped (one batched computation, for accelerators) or, in the blocked layout, one seed after
        # the other inside the one compiled function (lax.map): on a CPU one seed already keeps every
        # core busy, and vmap would turn each product into XLA's slower batched product.
        seeds_map = jax.vmap if layout == "flat" else (lambda f: lambda *xs: jax.lax.map(lambda x: f(*x), xs))
        self.update_many = jax.jit(seeds_map(self._update), donate_argnums=0)
        self.act_many = jax.jit(seeds_map(self._act))
        self.init = jax.jit(self._init)
        self.all_finite = jax.jit(self._all_finite)  # (state) -> bool: every float leaf finite

    def _at_precision(self, f):
        """``f`` traced with every network matrix product at ``cfg.matmul_precision``."""

        @functools.wraps(f)
        def traced(*args):
            with nets.matmul_precision(self.cfg.matmul_precision):
                return f(*args)

        return traced

    # ----------------------------------------------------------------------------------------
    def _init(self, key) -> AgentState:
        c = self.cfg
        ka, kc, kr, kt, key = jax.random.split(key, 5)
        actor = self.init_actor(ka)
        critic = nets.critic_init(kc, c.critics, self.obs_dim, self.act_dim, c.critic_hidden)
        log_alpha = jnp.asarray(math.log(c.temperature), jnp.float32)
        rnd = None
        if c.rnd:
            pred = nets.rnd_init(kr, self.obs_dim, c.rnd_hidden, c.rnd_embed)
            rnd = RNDState(pred, self.rnd_tx.init(pred), nets.rnd_init(kt, self.obs_dim, c.rnd_hidden, c.rnd_embed),
                           RMS.create((self.obs_dim,)), RMS.create())
        return AgentState(actor=actor, actor_opt=self.actor_tx.init(actor), critic=critic,
                          critic_opt=self.critic_tx.init(critic), critic_target=critic, log_alpha=log_alpha,
                          alpha_opt=self.alpha_tx.init(log_alpha), rnd=rnd, key=key,
                          step=jnp.zeros((), jnp.int32))

    # ----------------------------------------------------------------------------------------
    # Policy pieces (factored fast path; equal to the reference networks, see tests). A different
    # policy class (``maxentdp.sac``) overrides init_actor, sample, next_action_logp, actor_step.
    def init_actor(self, key):
        c = self.cfg
        return nets.noise_init(key, self.obs_dim, self.act_dim, c.actor_hidden, c.time_hidden, c.fourier_features)

    def next_action_logp(self, actor, nobs, k_next, k_lp, need_lp: bool):
        """a' ~ pi(.|s') by the sampler and, when needed, log pi(a'|s') by seed Eq. 7."""
        a_next = self.sample(actor, nobs, k_next)
        logp = self.log_prob(actor, nobs, a_next, k_lp) if need_lp else jnp.zeros(nobs.shape[:-1])
        return a_next, logp

    def actor_step(self, st, obs, act, alpha, k_noise, k_cand, k_sub):
        """Q-weighted noise estimation with the target critics (SPEC §3): (actor, opt, loss, w_max)."""
        a_t, ab, _ = dfn.noise_actions(k_noise, act)
        eps_star, am = self._actor_target(st.critic_target, obs, a_t, ab, alpha, k_cand, k_sub)
        logsnr = dfn.logsnr_from_alpha_bar(ab[..., 0])

        def actor_loss(p):
            pred = nets.noise_apply_factored(p, obs, a_t, logsnr)
            return jnp.mean((pred - eps_star) ** 2)

        aloss, agrad = jax.value_and_grad(actor_loss)(st.actor)
        aupd, actor_opt = self.actor_tx.update(agrad, st.actor_opt, st.actor)
        return optax.apply_updates(st.actor, aupd), actor_opt, aloss, am["w_max"]

    def sample(self, actor, obs, key):
        """a ~ pi(.|s) by DDPM with x0 clipping. obs (B, S) -> (B, d)."""
        T, d = self.cfg.diffusion_steps, self.act_dim
        h_obs = nets.noise_obs_features(actor, obs, d)                          # (B, H)
        h_t = nets.noise_time_features(actor, dfn.sampler_logsnr(T), d)         # (T, H)
        return dfn.ddpm_sample(lambda x, i: nets.noise_head(actor, h_obs + h_t[i], x),
                               key, (*obs.shape[:-1], d), T)

    def log_prob(self, actor, obs, a, key):
        """log pi(a|s) by seed Eq. 7. obs (B, S), a (B, d) -> (B,).

        The observation part of the first layer is computed once and the time part once per grid step;
        the blocked layout runs the grid steps one at a time (the (B*N, H) activations stay in cache).
        """
        c, d = self.cfg, self.act_dim
        h_obs = nets.noise_obs_features(actor, obs, d)[..., None, :]           # (B, 1, H)

        def eps_fn(a_t, logsnr):                                                # (B, N, d), ()
            return nets.noise_head(actor, h_obs + nets.noise_time_features(actor, logsnr, d), a_t)

        return dfn.log_prob(eps_fn, key, a, c.logprob_samples, c.logprob_steps, c.logprob_rule,
                            map_steps=self.chunk_logprob)

    def qne_chunk(self, B: int, K: int) -> int:
        """States per block of the QNE critic evaluation: the largest divisor of B with <= 8192 rows."""
        if not self.chunk_qne:
            return B
        target = max(1, 8192 // K)
        return max(d for d in range(1, min(B, target) + 1) if B % d == 0)

    def q_reduce(self, qs, key):
        """The ensemble rule of the critic target and the QNE weights: min over a random subset."""
        return nets.q_min_subset(qs, key, self.cfg.critic_subset)

    # ----------------------------------------------------------------------------------------
    def _rnd_step(self, rs: RNDState, obs):
        """Burda et al. (2018): normalise observations, bonus = ||f_hat(x) - f(x)||^2 / running std."""
        c = self.cfg
        obs_rms = rs.obs_rms.update(obs)
        x = jnp.clip((obs - obs_rms.mean) / jnp.sqrt(obs_rms.var + 1e-8), -5.0, 5.0)
        target = nets.rnd_apply(rs.target, x)

        def loss_fn(p):
            per = jnp.sum((nets.rnd_apply(p, x) - target) ** 2, axis=-1)
            return per.mean(), per

        (loss, per), grads = jax.value_and_grad(loss_fn, has_aux=True)(rs.predictor)
        raw = jax.lax.stop_gradient(per)
        bonus_rms = rs.bonus_rms.update(raw)
        bonus = raw / jnp.sqrt(bonus_rms.var + 1e-8) if c.rnd_norm == "std" else raw
        upd, opt = self.rnd_tx.update(grads, rs.predictor_opt, rs.predictor)
        new = RNDState(optax.apply_updates(rs.predictor, upd), opt, rs.target, obs_rms, bonus_rms)
        return new, bonus, {"explore/rnd_bonus": c.rnd_coef * bonus.mean(), "explore/rnd_bonus_raw": raw.mean(),
                            "explore/rnd_loss": loss}

    def _update(self, st: AgentState, batch: dict):
        """One gradient step of every component on one replay batch (SPEC §2-4, seed §4)."""
        self.trace_count += 1  # runs only while tracing: counts compilations
        c = self.cfg
        key, k_next, k_lp, k_sub, k_noise, k_cand, k_sub2 = jax.random.split(st.key, 7)
        obs, act, rew, nobs = batch["obs"], batch["action"], batch["reward"], batch["next_obs"]
        alpha = jnp.exp(st.log_alpha)
        m = {}

        rnd = st.rnd
        if c.rnd:
            rnd, bonus, rm = self._rnd_step(st.rnd, nobs)
            rew = rew + c.rnd_coef * bonus
            m.update(rm)

        # --- critic target: y = r + gamma mask (min_j Qbar_j(s', a') - alpha log pi(a'|s')) -----
        a_next, logp = self.next_action_logp(st.actor, nobs, k_next, k_lp, c.entropy_backup or c.auto_alpha)
        q_next = self.q_reduce(nets.critic_apply_factored(st.critic_target, nobs, a_next, self.loop_critics), k_sub)
        y = jax.lax.stop_gradient(soft_target(rew, batch["terminated"], q_next, logp, alpha, c.gamma,
                                              c.entropy_backup))

        def critic_loss(p):
            q = nets.critic_apply_factored(p, obs, act, self.loop_critics)               # (E, B)
            return jnp.sum(jnp.mean((q - y) ** 2, axis=-1)), q

        (closs, q), cgrad = jax.value_and_grad(critic_loss, has_aux=True)(st.critic)
        cupd, critic_opt = self.critic_tx.update(cgrad, st.critic_opt, st.critic)
        critic = optax.apply_updates(st.critic, cupd)

        # --- actor ----------------------------------------------------------------------------------
        actor, actor_opt, aloss, w_max = self.actor_step(st, obs, act, alpha, k_noise, k_cand, k_sub2)

        # --- temperature (seed Eq. 8): descend -alpha (log pi + H_target), reusing log pi(a'|s') -----
        log_alpha, alpha_opt = st.log_alpha, st.alpha_opt
        if c.auto_alpha:
            al, ag = jax.value_and_grad(alpha_loss)(st.log_alpha, logp, self.target_entropy)
            aup, alpha_opt = self.alpha_tx.update(ag, st.alpha_opt, st.log_alpha)
            log_alpha = optax.apply_updates(st.log_alpha, aup)
            m["temperature/alpha_loss"] = al

        target = optax.incremental_update(critic, st.critic_target, c.tau)

        m.update({
            "train/critic_loss": closs / c.critics,
            "train/actor_loss": aloss,
            "train/q_mean": q.mean(),
            "train/target_mean": y.mean(),
            "train/logp_next": logp.mean(),
            "train/entropy": -logp.mean(),
            "train/qne_weight_max": w_max,
            "temperature/alpha": alpha,
            "temperature/alpha_ratio": alpha / self.alpha_ref,
        })
        new = AgentState(actor=actor, actor_opt=actor_opt, critic=critic, critic_opt=critic_opt,
                         critic_target=target, log_alpha=log_alpha, alpha_opt=alpha_opt, rnd=rnd, key=key,
                         step=st.step + 1)
        # One flag for the host: every loss and every new parameter finite (checked after each update).
        m["ok"] = jnp.all(jnp.stack([jnp.all(jnp.isfinite(v)) for v in m.values()])) & self._all_finite(new)
        return new, m

    @staticmethod
    def _all_finite(tree):
        leaves = [x for x in jax.tree_util.tree_leaves(tree) if jnp.issubdtype(x.dtype, jnp.floating)]
        return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))

    def metric_names(self) -> list[str]:
        """Names of the metrics ``update`` returns (documented in docs/metrics.md)."""
        c = self.cfg
        names = ["train/critic_loss", "train/actor_loss", "train/q_mean", "train/target_mean", "train/logp_next",
                 "train/entropy", "train/qne_weight_max", "temperature/alpha", "temperature/alpha_ratio"]
        if c.auto_alpha:
            names.append("temperature/alpha_loss")
        if c.rnd:
            names += ["explore/rnd_bonus", "explore/rnd_bonus_raw", "explore/rnd_loss"]
        return names

    def _actor_target(self, target_params, obs, a_t, ab, alpha, k_cand, k_sub):
        """eps* of the actor loss: QNE (default), QSM or iDEM (SPEC §3)."""
        c = self.cfg
        if c.actor_target == "qsm":
            def q_at(a):
                return self.q_reduce(nets.critic_apply(target_params, obs, a), k_sub).sum()
            g = jax.grad(q_at)(a_t)
            return jax.lax.stop_gradient(dfn.qsm_target(g, ab, alpha)), {"w_max": jnp.asarray(0.0)}
        eps_k, a0 = dfn.qne_candidates(k_cand, a_t, ab, c.qne_candidates)                 # (B, K, d)
        h = nets.critic_obs_features(target_params, obs)[:, :, None, :]                  # (E, B, 1, H)

        def q_cand(h, a):
            return self.q_reduce(nets.critic_head(target_params, h, a, self.loop_critics), k_sub)  # (b, K)

        B, K = a0.shape[0], a0.shape[1]
        bc = self.qne_chunk(B, K)
        if bc < B:
            # Blocks of bc states (about 8k candidate rows) at a time: activations stay in cache.
            hs = jnp.moveaxis(h.reshape(h.shape[0], B // bc, bc, 1, h.shape[-1]), 1, 0)   # (n, E, bc, 1, H)
            qk = jax.lax.map(lambda x: q_cand(*x), (hs, a0.reshape(B // bc, bc, K, -1))).reshape(B, K)
        else:
            qk = q_cand(h, a0)
        eps_star, w = dfn.qne_target(qk, eps_k, alpha)
        if c.actor_target == "idem":
            gk = jax.grad(lambda a: q_cand(h, a).sum())(a0)
            eps_star = dfn.idem_target(gk, w, ab, alpha)
        return jax.lax.stop_gradient(eps_star), {"w_max": w.max(axis=-1).mean()}

    # ----------------------------------------------------------------------------------------
    def _act(self, st: AgentState, obs):
        """Exploration action for one observation (S,): one policy sample, or UCB over samples."""
        c = self.cfg
        key, k = jax.random.split(st.key)
        st = st.replace(key=key)
        if c.ucb_coef > 0:
            M = c.ucb_candidates
            o = jnp.broadcast_to(obs, (M, obs.shape[-1]))
            a = self.sample(st.actor, o, k)                                                 # (M, d)
            qs = nets.critic_apply_factored(st.critic, o, a)                              # (E, M)
            i, sd = ucb_select(qs, c.ucb_coef)
            return st, a[i], {"explore/ucb_bonus": c.ucb_coef * sd[i], "explore/q_std": sd.mean()}
        return st, self.sample(st.actor, obs[None], k)[0], {}

    def _act_eval(self, st: AgentState, obs, key):
        """Evaluation action (SPEC §5): best of ``eval_candidates`` samples by min target Q."""
        C = self.cfg.eval_candidates
        if C == 1:
            return self.sample(st.actor, obs[None], key)[0]
        o = jnp.broadcast_to(obs, (C, obs.shape[-1]))
        a = self.sample(st.actor, o, key)
        q = nets.critic_apply_factored(st.critic_target, o, a).min(axis=0)
        return a[jnp.argmax(q)]


def make_agent(cfg: Config, obs_dim: int, act_dim: int) -> Agent:
    """The agent class of ``cfg.algo``."""
    if cfg.algo == "sac":
        from .sac import SACAgent
        return SACAgent(cfg, obs_dim, act_dim)
    return Agent(cfg, obs_dim, act_dim)

"""The learner: one state pytree and pure, compiled functions of it, for any policy of ``policies``.

``Learner(cfg, obs_dim, act_dim)`` holds only static things (the configuration, the policy of
``cfg.algo``, the optimisers); everything that changes lives in :class:`AgentState`. ``init``,
``update``, ``act`` and ``act_eval`` are pure functions of that state, jitted once. ``update`` has no
host synchronisation and can be ``vmap``-ed over seeds. The learner owns what every policy shares: the
critic ensemble and its targets, the soft critic target, the temperature, RND, UCB acting and the
finiteness checks (docs/algorithm.md); the policy supplies sampling, log pi, the actor loss and the
evaluation action (the interface is documented in ``maxentdp.policies``).
"""

from __future__ import annotations

import functools
import importlib
import math
from collections import OrderedDict
from typing import Any, Optional

import flax.struct
import jax
import jax.numpy as jnp
import optax

from . import networks as nets
from . import policies
from .config import Config
from .metric_names import Q_STD, UCB_BONUS
from .policies.common import best_of


def soft_target(reward, terminated, q_next, logp_next, alpha, gamma: float, entropy_backup: bool = True):
    """The soft backup ``y = r + gamma (1 - terminated) (Qbar(s', a') - alpha log pi(a'|s'))``.

    Only a true termination stops bootstrapping; a time-limit truncation is stored as
    ``terminated = 0`` and bootstraps.
    """
    v = q_next - alpha * logp_next if entropy_backup else q_next
    return reward + gamma * (1.0 - terminated) * v


def alpha_loss(log_alpha, logp, target_entropy: float):
    """``J(alpha) = E[-alpha (log pi(a|s) + H_target)]`` with log pi held fixed (Haarnoja et al. 2018).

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
        m2 = self.var * self.count + bv * bc + delta**2 * self.count * bc / tot
        return RMS(mean, m2 / tot, tot)


@flax.struct.dataclass
class RNDState:
    predictor: Any
    predictor_opt: Any
    target: Any  # fixed at initialisation, never updated
    obs_rms: RMS
    bonus_rms: RMS


@flax.struct.dataclass
class AgentState:
    """Everything that changes; its field names are the checkpoint format (``agent.msgpack``)."""

    actor: Any  # policy parameters
    actor_opt: Any
    critic: Any  # ensemble parameters, leading axis E
    critic_opt: Any
    critic_target: Any
    log_alpha: jax.Array  # log temperature (fixed unless auto_alpha)
    alpha_opt: Any
    rnd: Optional[RNDState]
    key: jax.Array
    step: jax.Array  # number of updates done
    # The actor's and temperature's metrics of the last update that trained them: only under
    # --policy-delay > 1, where an update may skip them (None otherwise; checkpoints without it load).
    actor_metrics: Optional[Any] = None


def policy_class(algo: str) -> type:
    """The policy class of ``algo``, a key of ``policies.POLICIES`` (imported here, on first use)."""
    try:
        module, name = policies.POLICIES[algo].split(":")
    except KeyError:
        raise ValueError(f"unknown algorithm {algo!r}: choose from {', '.join(policies.POLICIES)}") from None
    return getattr(importlib.import_module(f"{policies.__name__}.{module}"), name)


#: ``Learner(layout=...)`` values.
LAYOUTS = ("auto", "blocked", "flat")


class Learner:
    """Static description of the learner; its methods are pure functions of :class:`AgentState`."""

    def __init__(
        self, cfg: Config, obs_dim: int, act_dim: int, layout: str = "auto", alpha_ref: Optional[float] = None
    ):
        """``layout`` picks how the hot paths are laid out, never what they compute (tests check both):
        ``"blocked"`` evaluates the log-probability one grid step at a time and QNE in blocks of ~8k
        candidate rows (activations stay in cache) and applies the critics one after the other;
        ``"flat"`` evaluates each as one big batch with the critics vmapped; ``"auto"`` is ``blocked``
        on a CPU, where it was measured faster, and ``flat`` on accelerators, which want big batches
        (not yet measured: ``benchmarks/update_step.py --layout`` compares them).

        ``alpha_ref`` is the reference temperature that the metric ``temperature/alpha_ratio`` divides
        by (training passes ``config.reference_temperature``); by default the configured temperature.
        """
        if layout not in LAYOUTS:
            raise ValueError(f"layout must be 'auto', 'blocked' or 'flat', not {layout!r}")
        if layout == "auto":
            layout = "blocked" if jax.default_backend() == "cpu" else "flat"
        self.layout = layout
        self.cfg = cfg.resolved()
        self.obs_dim, self.act_dim = int(obs_dim), int(act_dim)
        c = self.cfg
        self.policy = policy_class(c.algo)(c, self.obs_dim, self.act_dim, layout)
        self.actor_tx = optax.adam(optax.cosine_decay_schedule(c.actor_lr, c.actor_lr_decay_steps), b1=c.actor_beta1)
        self.critic_tx = optax.adam(c.critic_lr, b1=c.critic_beta1)
        self.crossq = c.critic_style == "crossq"
        self.alpha_tx = optax.adam(c.alpha_lr)
        self.rnd_tx = optax.adam(c.rnd_lr)
        self.target_entropy = float(-act_dim if c.target_entropy is None else c.target_entropy)
        self.alpha_ref = float(c.temperature if alpha_ref is None else alpha_ref)
        self.trace_count = 0
        self.loop_critics = layout == "blocked"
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

    @functools.cached_property
    def metric_names(self) -> tuple[str, ...]:
        """Names of the metrics ``update`` returns, in its order (documented in docs/metrics.md).

        Read off the update itself by tracing it on abstract inputs (``jax.eval_shape``; nothing is
        computed and ``trace_count``, which counts the update's compilations, is left as it was).
        """
        n = self.trace_count
        state = jax.eval_shape(self._init, jax.random.PRNGKey(0))
        B, f32 = self.cfg.batch_size, jnp.float32
        batch = {
            "obs": jax.ShapeDtypeStruct((B, self.obs_dim), f32),
            "action": jax.ShapeDtypeStruct((B, self.act_dim), f32),
            "reward": jax.ShapeDtypeStruct((B,), f32),
            "next_obs": jax.ShapeDtypeStruct((B, self.obs_dim), f32),
            "terminated": jax.ShapeDtypeStruct((B,), f32),
        }
        # a fresh function, so that this trace is not the jitted update's (whose compilations are counted)
        _, m = jax.eval_shape(lambda s, b: self._update(s, b), state, batch)
        self.trace_count = n
        return tuple(k for k in m if k != "ok")

    # ----------------------------------------------------------------------------------------
    def _init(self, key) -> AgentState:
        c = self.cfg
        ka, kc, kr, kt, key = jax.random.split(key, 5)
        actor = self.policy.init(ka)
        if self.crossq:
            critic = nets.norm_critic_init(kc, c.critics, self.obs_dim, self.act_dim, c.critic_hidden)
        else:
            critic = nets.critic_init(kc, c.critics, self.obs_dim, self.act_dim, c.critic_hidden)
        log_alpha = jnp.asarray(math.log(c.temperature), jnp.float32)
        rnd = None
        if c.rnd:
            pred = nets.rnd_init(kr, self.obs_dim, c.rnd_hidden, c.rnd_embed)
            rnd = RNDState(
                pred,
                self.rnd_tx.init(pred),
                nets.rnd_init(kt, self.obs_dim, c.rnd_hidden, c.rnd_embed),
                RMS.create((self.obs_dim,)),
                RMS.create(),
            )
        state = AgentState(
            actor=actor,
            actor_opt=self.actor_tx.init(actor.params if isinstance(actor, nets.NormMLP) else actor),
            critic=critic,
            critic_opt=self.critic_tx.init(critic.params if self.crossq else critic),
            critic_target=critic,
            log_alpha=log_alpha,
            alpha_opt=self.alpha_tx.init(log_alpha),
            rnd=rnd,
            key=key,
            step=jnp.zeros((), jnp.int32),
            actor_metrics=None,
        )
        if c.policy_delay > 1:
            # Zeros shaped as the actor's and temperature's metrics, read off the actor step on abstract inputs.
            B, f32 = c.batch_size, jnp.float32
            shapes = jax.eval_shape(
                lambda s, o, a, lp: self._actor_step(
                    s, s.critic, s.critic_target, o, a, jnp.exp(s.log_alpha), lp, (key, key, key)
                )[-1],
                state,
                jax.ShapeDtypeStruct((B, self.obs_dim), f32),
                jax.ShapeDtypeStruct((B, self.act_dim), f32),
                jax.ShapeDtypeStruct((B,), f32),
            )
            state = state.replace(actor_metrics=jax.tree_util.tree_map(lambda x: jnp.zeros(x.shape, x.dtype), shapes))
        return state

    def q_reduce(self, qs, key):
        """The ensemble rule of the critic target: min over a random subset of ``critic_subset`` critics."""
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
        return (
            new,
            bonus,
            {
                "explore/rnd_bonus": c.rnd_coef * bonus.mean(),
                "explore/rnd_bonus_raw": raw.mean(),
                "explore/rnd_loss": loss,
            },
        )

    def _update(self, st: AgentState, batch: dict):
        """One gradient step of every component on one replay batch: RND, critics, actor, temperature.

        Returns the new state and an ordered dict of named scalars (train/*, the policy's, temperature/*,
        explore/*) with ``ok``: every metric and every new parameter finite.
        """
        self.trace_count += 1  # runs only while tracing: counts compilations
        c, pi = self.cfg, self.policy
        key, k_next, k_lp, k_sub, k_noise, k_cand, k_sub2 = jax.random.split(st.key, 7)
        obs, act, rew, nobs = batch["obs"], batch["action"], batch["reward"], batch["next_obs"]
        alpha = jnp.exp(st.log_alpha)

        rnd, rnd_m = st.rnd, {}
        if c.rnd:
            rnd, bonus, rnd_m = self._rnd_step(st.rnd, nobs)
            rew = rew + c.rnd_coef * bonus

        # --- critic target: y = r + gamma mask (min_j Qbar_j(s', a') - alpha log pi(a'|s')) -----
        if c.entropy_backup or c.auto_alpha:
            a_next, logp = pi.sample_logp(st.actor, nobs, k_next, k_lp)
        else:
            a_next = pi.sample(st.actor, nobs, k_next)
            logp = jnp.zeros(nobs.shape[:-1])

        # The exact density is that of the sampler's unclipped output (docs/algorithm.md §6b): how often the
        # actions taken are not what it describes.
        clip_m = {}
        if c.logprob_rule == "exact" and c.algo != "sac":
            clip_m["train/clipped_next"] = jnp.mean(jnp.any(jnp.abs(a_next) >= 1.0, axis=-1))

        def target_of(q_next):
            return jax.lax.stop_gradient(
                soft_target(rew, batch["terminated"], q_next, logp, alpha, c.gamma, c.entropy_backup)
            )

        if self.crossq:
            # CrossQ (Bhatt et al. 2024): no target network; (s, a) and (s', a') go through the critics in
            # one batch, so that batch renormalisation sees their mixture, and Q(s', a') is held constant.
            B = obs.shape[0]

            def critic_loss(p):
                qq, stats = nets.norm_critic_train(
                    st.critic,
                    p,
                    jnp.concatenate([obs, nobs]),
                    jnp.concatenate([act, a_next]),
                    c.renorm_momentum,
                    c.renorm_warmup,
                    self.loop_critics,
                )
                q, y = qq[:, :B], target_of(self.q_reduce(jax.lax.stop_gradient(qq[:, B:]), k_sub))
                return jnp.sum(jnp.mean((q - y) ** 2, axis=-1)), (q, y, stats)

            (closs, (q, y, stats)), cgrad = jax.value_and_grad(critic_loss, has_aux=True)(st.critic.params)
            cupd, critic_opt = self.critic_tx.update(cgrad, st.critic_opt, st.critic.params)
            critic = nets.NormCritic(optax.apply_updates(st.critic.params, cupd), stats, st.critic.steps + 1)
            if c.weights_critic == "polyak":
                target = optax.incremental_update(critic, st.critic_target, c.tau).replace(steps=critic.steps)
            else:
                target = critic
            # The actor learns against the updated critics (inference mode), as in CrossQ.
            actor_critic, weights_critic = critic, target
        else:
            q_next = self.q_reduce(nets.critic_apply_factored(st.critic_target, nobs, a_next, self.loop_critics), k_sub)
            y = target_of(q_next)

            def critic_loss(p):
                q = nets.critic_apply_factored(p, obs, act, self.loop_critics)  # (E, B)
                return jnp.sum(jnp.mean((q - y) ** 2, axis=-1)), q

            (closs, q), cgrad = jax.value_and_grad(critic_loss, has_aux=True)(st.critic)
            cupd, critic_opt = self.critic_tx.update(cgrad, st.critic_opt, st.critic)
            critic = optax.apply_updates(st.critic, cupd)
            # The actor learns against the critics before this update.
            actor_critic, weights_critic = st.critic, st.critic_target

        # --- actor and temperature: every update, or every --policy-delay-th (Fujimoto et al. 2018) ------
        keys = (k_noise, k_cand, k_sub2)
        if c.policy_delay > 1:

            def train_actor(_):
                return self._actor_step(st, actor_critic, weights_critic, obs, act, alpha, logp, keys)

            def hold(_):
                return st.actor, st.actor_opt, st.log_alpha, st.alpha_opt, st.actor_metrics

            actor, actor_opt, log_alpha, alpha_opt, am = jax.lax.cond(
                st.step % c.policy_delay == 0, train_actor, hold, None
            )
        else:
            actor, actor_opt, log_alpha, alpha_opt, am = self._actor_step(
                st, actor_critic, weights_critic, obs, act, alpha, logp, keys
            )
        if not self.crossq:  # Polyak-averaged after the actor: the order the records were made in
            target = optax.incremental_update(critic, st.critic_target, c.tau)
        held, am = am, dict(am)
        aloss, alpha_m = am.pop("train/actor_loss"), {}
        if "temperature/alpha_loss" in am:
            alpha_m = {"temperature/alpha_loss": am.pop("temperature/alpha_loss")}

        m = OrderedDict(
            {
                "train/critic_loss": closs / c.critics,
                "train/actor_loss": aloss,
                "train/q_mean": q.mean(),
                "train/target_mean": y.mean(),
                "train/logp_next": logp.mean(),
                "train/entropy": -logp.mean(),
                **clip_m,
                **am,
                "temperature/alpha": alpha,
                "temperature/alpha_ratio": alpha / self.alpha_ref,
                **alpha_m,
                **rnd_m,
            }
        )
        new = AgentState(
            actor=actor,
            actor_opt=actor_opt,
            critic=critic,
            critic_opt=critic_opt,
            critic_target=target,
            log_alpha=log_alpha,
            alpha_opt=alpha_opt,
            rnd=rnd,
            key=key,
            step=st.step + 1,
            actor_metrics=None if c.policy_delay == 1 else held,
        )
        # One flag for the host: every loss and every new parameter finite (checked after each update).
        m["ok"] = jnp.all(jnp.stack([jnp.all(jnp.isfinite(v)) for v in m.values()])) & self._all_finite(new)
        return new, m

    def _actor_step(self, st: AgentState, critic, weights_critic, obs, act, alpha, logp, keys):
        """One step of the actor (the policy's loss against ``critic``, QNE's weights from ``weights_critic``)
        and of the temperature (descend -alpha (log pi + H_target), reusing log pi(a'|s') of the critic
        target). Returns the new actor, its optimiser state, log alpha, its optimiser state and the metrics."""
        c, pi = self.cfg, self.policy
        actor_loss, policy_m = pi.actor_loss(critic, weights_critic, obs, act, alpha, keys, actor=st.actor)
        if isinstance(st.actor, nets.NormMLP):  # trained parameters and running statistics (--actor-norm renorm)
            (aloss, stats), agrad = jax.value_and_grad(lambda p: actor_loss(st.actor.replace(params=p)), has_aux=True)(
                st.actor.params
            )
            aupd, actor_opt = self.actor_tx.update(agrad, st.actor_opt, st.actor.params)
            actor = nets.NormMLP(optax.apply_updates(st.actor.params, aupd), stats, st.actor.steps + 1)
        else:
            aloss, agrad = jax.value_and_grad(actor_loss)(st.actor)
            aupd, actor_opt = self.actor_tx.update(agrad, st.actor_opt, st.actor)
            actor = optax.apply_updates(st.actor, aupd)
        log_alpha, alpha_opt, m = st.log_alpha, st.alpha_opt, {"train/actor_loss": aloss, **policy_m}
        if c.auto_alpha:
            al, ag = jax.value_and_grad(alpha_loss)(st.log_alpha, logp, self.target_entropy)
            aup, alpha_opt = self.alpha_tx.update(ag, st.alpha_opt, st.log_alpha)
            log_alpha = optax.apply_updates(st.log_alpha, aup)
            m["temperature/alpha_loss"] = al
        return actor, actor_opt, log_alpha, alpha_opt, m

    @staticmethod
    def _all_finite(tree):
        leaves = [x for x in jax.tree_util.tree_leaves(tree) if jnp.issubdtype(x.dtype, jnp.floating)]
        return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))

    # ----------------------------------------------------------------------------------------
    def _act(self, st: AgentState, obs):
        """Exploration action for one observation (S,): one policy sample, or UCB over samples."""
        c = self.cfg
        key, k = jax.random.split(st.key)
        st = st.replace(key=key)
        if c.ucb_coef > 0:
            M = c.ucb_candidates
            o = jnp.broadcast_to(obs, (M, obs.shape[-1]))
            a = self.policy.sample(st.actor, o, k)  # (M, d)
            qs = nets.critic_apply_factored(st.critic, o, a)  # (E, M)
            i, sd = ucb_select(qs, c.ucb_coef)
            return st, a[i], {UCB_BONUS: c.ucb_coef * sd[i], Q_STD: sd.mean()}
        return st, self.policy.sample(st.actor, obs[None], k)[0], {}

    def _act_eval(self, st: AgentState, obs, key):
        """Evaluation action for one observation (S,): the policy's (docs/algorithm.md)."""
        return self.policy.eval_action(st.actor, st.critic_target, obs, key)

    def policy_action(self, st: AgentState, obs, key, candidates: Optional[int] = None):
        """An action for one observation (S,) -> (d,) outside training, a pure function to jit or vmap:
        ``candidates=None`` the evaluation action (as ``act_eval``), ``candidates=C`` the best of C policy
        samples by min target Q (1: one sample), for either policy (``maxentdp.load``'s ``act``)."""
        if candidates is None:
            return self._act_eval(st, obs, key)
        return self._at_precision(best_of)(self.policy, st.actor, st.critic_target, obs, key, candidates)

"""How much the cheap estimators lose, measured on a trained policy.

    python benchmarks/fidelity.py --run-dir RUN [--states 64] [--target-only] [--json]

``RUN`` is a run directory of a real training run (Hopper-v5 or HalfCheetah-v5, say): its newest
checkpoint gives the trained noise network and target critics, and its replay buffer the states.
States are drawn from the newest ``--recent`` transitions (where the policy now goes), and the
actions are the policy's own samples a ~ pi(.|s), as in the critic target. Five measurements:

1. **log pi (docs/algorithm.md §6)** for each (rule, N, T) of a grid that includes the paper's (paper rule,
   N = 50, T = 20), against a reference: the midpoint rule at ``--ref-T`` grid steps and
   ``--ref-N`` noise samples per step. The reference is shown to have converged by computing it
   also at half the grid steps (quadrature change) and with an independent noise draw (Monte-Carlo
   spread). Printed per setting: bias = mean over states of (estimate - reference), state bias = the
   rms over states of each state's mean error (less the Monte-Carlo noise of that mean): the part of the
   error that averaging over a batch does not remove; std = the estimate's standard deviation over
   independent noise draws (root-mean over states), rmse.
   Both rules integrate over the same truncated log-SNR range, so the reference measures the
   discretisation and Monte-Carlo error of the estimate, not the truncation.
2. **QNE target eps* (docs/algorithm.md §5)** for K candidates against K = ``--ref-K`` (8192), at the run's
   temperature, on (state, replay action, noise level) triples as in the actor update: relative
   error ||eps*_K - eps*_ref|| / ||eps*_ref|| (median and mean over triples; the mean is dominated by
   triples whose eps*_ref is near 0) and rel_rms = sqrt(sum ||eps*_K - eps*_ref||^2 / sum ||eps*_ref||^2)
   (the error relative to the target's typical size, what the actor's regression sees); from
   ``--qne-reps`` independent draws per triple, the estimator's bias (the relative distance of the
   draws' mean from the reference) and noise, and the projection of that mean on the reference (1 =
   unbiased; below 1 = eps* shrunk toward the proposal's 0, which trains a policy broader than
   exp(Q/alpha)); the effective sample size 1 / sum w^2 of the softmax weights, and the largest weight.
   The reference's own noise is shown by a second, independent K = 8192 estimate; the rows are
   measured against the mean of the two.
3. **The target itself: how far the policy is from exp(Q/alpha)** (``--target-samples`` M; 0 skips it).
   Per state, the Boltzmann policy p(a|s) = exp(Q(s,a)/alpha) / Z(s) on the action box, with Q the
   critic target's ensemble rule as in QNE (the min of the target critics), by self-normalised importance
   sampling (``adaptive_boltzmann``: M uniform actions, then ``--target-stages`` - 1 stages that draw M
   actions from a box-truncated normal fitted to the last stage's weights, mixed with 10 % uniform ones):
   log Z, the entropy H(p) = log Z - E_p[Q]/alpha, and the effective sample size of the last stage's
   weights (a small ESS means the estimate rests on a few actions and measures the sample, not p: at an ESS
   of 1 the entropy comes out near d log 2 - log M whatever p is).
   Against it the policy's own entropy H(pi) = -E log pi (the log pi reference of 1. at the policy's
   actions) and the divergence KL(pi || p) = E_pi[log pi - Q/alpha] + log Z >= 0 (SAC's policy loss is it up
   to log Z; 0 where a policy is the Boltzmann policy of its critic, which MaxEntDP's QNE fits), and the Q gap
   E_p[Q] - E_pi[Q] beside E_p[Q] - E_uniform[Q] (the gap of uniform actions). Shown to have converged by an
   independent draw of M and a draw of M/8.
   With ``--target-only`` (only this table) the run may also be a SAC run: its log pi is exact and its Q
   the online critics' min, which its policy loss uses.
4. **The sampler's own entropy** (``--sampler-samples`` M; 0 skips it), a check of log pi that does not use it:
   for each of the first ``--sampler-states`` states, M actions from the policy's sampler (at the run's
   ``diffusion_steps`` and, for a diffusion policy, at 10x as many), their entropy by two estimators that see only
   the actions (``sample_entropy``: the sum of the d marginal histogram entropies, an upper bound of the joint
   entropy, and the Kozachenko-Leonenko nearest-neighbour estimate), beside -E[log pi] at ``--sampler-logp`` of
   those actions per state (the log pi reference of 1.; a Gaussian policy's exact log pi; for a run with
   ``--sampler ddim|heun``, that sampler, and with ``--logprob-rule exact`` its own exact density of as many
   further draws, docs/algorithm.md §6b). The latter is the
   cross-entropy of the sampler's distribution and the density log pi describes: it equals the entropy only
   where the two are the same distribution and exceeds it otherwise (by their KL divergence), so a gap is what the
   entropy backup and the temperature's loss mistake for entropy. On a Gaussian (SAC) run the gap is 0 up to the
   estimators' own error, which that run measures.
   The 1-NN estimate is also computed on the first M/16 and M/4 of each state's actions (nested subsets of the
   same draw, ``knn_ladder``): its finite-sample bias shrinks as M grows, so a 1-NN estimate that falls toward
   -E[log pi] along the ladder measures its own bias, not a fault of log pi.
5. **Cost**: the jitted time of each estimate at the update's batch (``--batch``, 256) and its share
   of the paper preset's whole update, timed in the same process.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from maxentdp import checkpoint as ckpt
from maxentdp import diffusion as dfn
from maxentdp import envs
from maxentdp import networks as nets
from maxentdp.config import make_config
from maxentdp.learner import Learner
from maxentdp.rundir import read_run_config

sys.path.insert(0, str(Path(__file__).resolve().parent))
from update_step import random_batch  # noqa: E402

LOGPROB_GRID = [
    ("paper", 50, 20),
    ("paper", 8, 10),
    ("paper", 4, 10),
    ("midpoint", 50, 20),
    ("midpoint", 16, 20),
    ("midpoint", 8, 20),
    ("midpoint", 4, 20),
    ("midpoint", 16, 10),
    ("midpoint", 8, 10),
    ("midpoint", 4, 10),
    ("midpoint", 2, 10),
    ("midpoint", 8, 5),
    ("midpoint", 4, 5),
    ("midpoint", 1, 10),
]
QNE_KS = [16, 32, 64, 128, 500]


def _timed(f, *args, reps: int = 7) -> float:
    """Median wall time (ms) of a jitted call after its compiling one."""
    jax.block_until_ready(f(*args))
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(f(*args))
        ts.append(1e3 * (time.perf_counter() - t))
    return statistics.median(ts)


def boltzmann_estimate(q, log_proposal):
    """p(a) = exp(q(a)) / Z on the box [-1, 1]^d by self-normalised importance sampling, given q and the
    proposal's log density at M actions drawn from it (..., M): w = softmax(q - log proposal),
    log Z = logsumexp(q - log proposal) - log M, E_p[q] = sum w q, entropy H(p) = log Z - E_p[q],
    ESS = 1 / sum w^2. Returns (H, log Z, ESS, E_p[q]). From uniform actions (log proposal = -d log 2) the
    estimate of H is d log 2 - (log M - H(w)), never above the uniform policy's d log 2."""
    m, r = q.shape[-1], q - log_proposal
    lse = jax.scipy.special.logsumexp(r, axis=-1)
    w = jnp.exp(r - lse[..., None])
    log_z = lse - jnp.log(float(m))
    mean_q = jnp.sum(w * q, axis=-1)
    return log_z - mean_q, log_z, 1.0 / jnp.sum(w**2, axis=-1), mean_q


def adaptive_boltzmann(q_fn, key, d: int, M: int, stages: int = 4, uniform_share: float = 0.1, chunk: int = 4096):
    """``boltzmann_estimate`` of exp(q) for one state with a proposal adapted to it (adaptive importance
    sampling): stage 0 draws M uniform actions; each later stage fits a diagonal normal, truncated to the box,
    to the previous stage's weighted actions (mean, and the standard deviation widened 1.5x but at most 4x
    narrower than the previous stage's proposal)
    and draws M actions from the mixture ``uniform_share`` x uniform + the rest x that normal (the uniform part
    keeps every region of the box covered). The last stage's estimate is returned, with its ESS: where p is
    narrow (HalfCheetah's 6 dimensions), uniform actions alone leave an ESS near 1, and their entropy
    estimate is then about d log 2 - log M whatever p is. ``q_fn``: (n, d) -> (n,). Returns
    ``boltzmann_estimate``'s (H, log Z, ESS, E_p[q]) and the mean of q over the uniform actions."""
    log_u = -d * jnp.log(2.0)

    c = min(chunk, M)
    n_chunks = -(-M // c)

    def q_all(a):  # (M, d) -> (M,), ``c`` actions at a time; M is padded up to a multiple of c, the pad dropped
        padded = jnp.concatenate([a, jnp.zeros((n_chunks * c - M, d), a.dtype)])
        return jax.lax.map(q_fn, padded.reshape(n_chunks, c, d)).reshape(-1)[:M]

    def log_tn(a, mu, sd):  # log density of the box-truncated diagonal normal
        lo, hi = (-1.0 - mu) / sd, (1.0 - mu) / sd
        mass = jax.scipy.special.ndtr(hi) - jax.scipy.special.ndtr(lo)
        z = (a - mu) / sd
        return jnp.sum(-0.5 * z**2 - jnp.log(sd * jnp.sqrt(2 * jnp.pi) * jnp.maximum(mass, 1e-30)), axis=-1)

    keys = jax.random.split(key, stages)
    a = jax.random.uniform(keys[0], (M, d), minval=-1.0, maxval=1.0)
    logp = jnp.full((M,), log_u)
    q = q_all(a)
    mean_q_uniform = q.mean()
    sd = jnp.full((d,), 1.0 / jnp.sqrt(3.0))  # the uniform actions' spread
    for k in keys[1:]:
        w = jax.nn.softmax(q - logp)
        mu = jnp.sum(w[:, None] * a, axis=0)
        # at most 4x narrower than the last proposal: weights that rest on a few actions say little about p's width
        sd = jnp.maximum(1.5 * jnp.sqrt(jnp.sum(w[:, None] * (a - mu) ** 2, axis=0)), jnp.maximum(sd / 4, 0.005))
        kc, kn, ku = jax.random.split(k, 3)
        lo, hi = (-1.0 - mu) / sd, (1.0 - mu) / sd
        normal = mu + sd * jax.random.truncated_normal(kn, lo, hi, (M, d))
        uniform = jax.random.uniform(ku, (M, d), minval=-1.0, maxval=1.0)
        a = jnp.clip(jnp.where(jax.random.uniform(kc, (M, 1)) < uniform_share, uniform, normal), -1.0, 1.0)
        logp = jnp.logaddexp(jnp.log(uniform_share) + log_u, jnp.log1p(-uniform_share) + log_tn(a, mu, sd))
        q = q_all(a)
    return (*boltzmann_estimate(q, logp), mean_q_uniform)


def state_q(agent, critic, obs):
    """Q(s, .) at one state ``obs`` (S,) by the critic target's ensemble rule (the min over a fixed subset of
    ``critic``'s members; all of them at the defaults), the observation features computed once: (n, d) -> (n,)."""
    h = nets.critic_obs_features(critic, obs[None])  # (E, 1, H)
    key = jax.random.PRNGKey(0)  # the ensemble rule's subset
    return lambda a: agent.q_reduce(nets.critic_head(critic, h, a, agent.loop_critics), key)


def standard_error(x) -> float:
    """Standard error of the mean of ``x`` (sample std, ddof = 1, over sqrt(n)); NaN for fewer than two values."""
    x = np.asarray(x, np.float64)
    return float(x.std(ddof=1) / np.sqrt(len(x))) if len(x) > 1 else float("nan")


def sample_entropy(a: np.ndarray, bins: int = 40) -> tuple[float, float]:
    """Two estimates of the differential entropy (nats) of the distribution of samples ``a`` (M, d) on the box
    [-1, 1]^d that use nothing but the samples: (1) the sum over dimensions of each marginal's histogram entropy
    (``bins`` equal bins; an upper bound of the joint entropy up to the histograms' sampling error, because entropy
    is subadditive and averaging a density over bins only raises it), equal to the joint entropy where the
    dimensions are independent; (2) the Kozachenko-Leonenko 1-nearest-neighbour estimate (Kozachenko & Leonenko
    1987), H = d E[log r] + log V_d + psi(M) - psi(1) with r the distance to the nearest other sample and V_d the
    unit ball's volume (consistent, but biased at finite M: on the narrow 6-dimensional SAC policies of
    benchmarks/RESULTS.md it read 0.6-0.9 nats high at M = 4,000)."""
    from scipy.spatial import cKDTree
    from scipy.special import digamma, gammaln

    a = np.asarray(a, np.float64)
    m, d = a.shape
    width = 2.0 / bins
    marginal = 0.0
    for k in range(d):
        counts, _ = np.histogram(a[:, k], bins=bins, range=(-1.0, 1.0))
        pk = counts[counts > 0] / m
        marginal += float(-np.sum(pk * np.log(pk / width)))
    r = np.maximum(cKDTree(a).query(a, k=2)[0][:, 1], 1e-12)
    log_ball = 0.5 * d * np.log(np.pi) - gammaln(0.5 * d + 1.0)
    knn = float(d * np.mean(np.log(r)) + log_ball + digamma(m) - digamma(1))
    return marginal, knn


def knn_ladder(a: np.ndarray, parts: tuple[int, ...] = (16, 4, 1)) -> list[tuple[int, float]]:
    """The Kozachenko-Leonenko estimate of :func:`sample_entropy` on the first ``len(a) // p`` rows of ``a`` for each
    ``p`` of ``parts``: (sample count, estimate) pairs, the count rising. Nested subsets of one draw, so the
    estimates differ by the estimator's finite-sample behaviour, not by a new draw."""
    return [(len(a) // p, sample_entropy(a[: len(a) // p])[1]) for p in parts if len(a) // p >= 2]


class Checkpoint(NamedTuple):
    """A run's newest checkpoint, restored: its resolved config, the env's dimensions, the run's ``Learner``, the
    checkpoint's metadata, its train state and its host arrays (the replay buffer as ``replay/obs``, ...)."""

    cfg: object
    obs_dim: int
    act_dim: int
    agent: Learner
    meta: ckpt.CheckpointMeta
    state: object
    host: dict


def load_checkpoint(run_dir: Path, cfg) -> Checkpoint:
    """Restore the newest checkpoint of ``run_dir``, whose resolved config the caller has read (to refuse a wrong
    kind of run before loading), with its replay buffer (shared by fidelity.py and qne_floor.py)."""
    env = envs.make_env(cfg.env)
    obs_dim, act_dim = envs.env_dims(env)
    env.close()
    agent = Learner(cfg, obs_dim, act_dim)
    target = agent.init(jax.random.PRNGKey(cfg.seed))
    meta, state, host = ckpt.load_latest(Path(run_dir) / "checkpoints", target, with_host=True)
    return Checkpoint(cfg, obs_dim, act_dim, agent, meta, state, host)


def recent_indices(n: int, n_states: int, recent: int, seed: int) -> np.ndarray:
    """``n_states`` distinct indices among the newest ``recent`` of ``n`` replay transitions (at most ``n``)."""
    pool = np.arange(max(0, n - recent), n)
    return np.random.default_rng(seed).choice(pool, size=min(n_states, pool.size), replace=False)


class Fidelity:
    def __init__(self, run_dir: Path, n_states: int, recent: int, seed: int, target_only: bool = False):
        cfg = read_run_config(run_dir).resolved()
        if cfg.algo != "maxentdp" and not target_only:
            raise SystemExit(
                f"{run_dir} is a {cfg.algo} run: the log pi and QNE tables measure the diffusion policy's "
                "estimators and need a maxentdp run. Pass --target-only to measure its policy against exp(Q/alpha)."
            )
        c = load_checkpoint(run_dir, cfg)
        self.cfg, self.obs_dim, self.act_dim, self.agent, self.state = c.cfg, c.obs_dim, c.act_dim, c.agent, c.state
        self.step = c.meta.step
        idx = recent_indices(c.host["replay/obs"].shape[0], n_states, recent, seed)
        self.obs = jnp.asarray(c.host["replay/obs"][idx])
        self.replay_act = jnp.asarray(c.host["replay/action"][idx])
        self.key = jax.random.PRNGKey(seed)
        with nets.matmul_precision("float32"):
            self.act = jax.jit(self.agent.policy.sample)(self.state.actor, self.obs, jax.random.fold_in(self.key, 1))
        self.alpha = float(jnp.exp(self.state.log_alpha))
        # the Q that the policy update targets: QNE's weights use the target critics, SAC's loss the online ones
        self.policy_critic = self.state.critic_target if cfg.algo == "maxentdp" else self.state.critic

    # --- log pi --------------------------------------------------------------------------------
    def _logp_fn(self, N: int, T: int, rule: str):
        d, squash = self.act_dim, self.cfg.squash == "tanh"

        def f(actor, obs, a, key):
            h_obs = nets.noise_obs_features(actor, obs, d)[..., None, :]

            def eps_fn(a_t, logsnr):
                return nets.noise_head(actor, h_obs + nets.noise_time_features(actor, logsnr, d), a_t)

            with nets.matmul_precision("float32"):
                return dfn.log_prob(eps_fn, key, a, N, T, rule, map_steps=True, squash=squash)

        return jax.jit(f)

    def logp(self, N, T, rule, key):
        return np.asarray(self._logp_fn(N, T, rule)(self.state.actor, self.obs, self.act, key), np.float64)

    def logprob_table(self, ref_N: int, ref_T: int, reps: int, grid=LOGPROB_GRID) -> dict:
        k = jax.random.fold_in(self.key, 2)
        ref_fn = self._logp_fn(ref_N, ref_T, "midpoint")
        ref = np.asarray(ref_fn(self.state.actor, self.obs, self.act, jax.random.fold_in(k, 0)), np.float64)
        ref_b = np.asarray(ref_fn(self.state.actor, self.obs, self.act, jax.random.fold_in(k, 1)), np.float64)
        half = self.logp(ref_N, ref_T // 2, "midpoint", jax.random.fold_in(k, 2))
        conv = {
            "ref_rule": "midpoint",
            "ref_N": ref_N,
            "ref_T": ref_T,
            "ref_mean": float(ref.mean()),
            "ref_std_over_states": float(ref.std()),
            "ref_vs_independent_draw_rms": float(np.sqrt(np.mean((ref - ref_b) ** 2))),
            "ref_vs_half_T_mean": float(np.mean(half - ref)),
            "ref_vs_half_T_rms": float(np.sqrt(np.mean((half - ref) ** 2))),
        }
        ref = 0.5 * (ref + ref_b)
        self.ref_logp = ref  # log pi of the policy's actions, for the target table
        rows = []
        for rule, N, T in grid:
            f = self._logp_fn(N, T, rule)
            est = np.stack(
                [
                    np.asarray(f(self.state.actor, self.obs, self.act, jax.random.fold_in(k, 100 + r)), np.float64)
                    for r in range(reps)
                ]
            )  # (reps, S)
            err = est - ref[None]
            # the state-dependent part of the bias: rms over states of the mean error, less the noise of
            # that mean over ``reps`` draws (it does not average out over a batch the way the noise does)
            m2 = np.mean(err.mean(axis=0) ** 2) - np.mean(est.var(axis=0, ddof=1)) / reps
            rows.append(
                {
                    "rule": rule,
                    "N": N,
                    "T": T,
                    "bias": float(err.mean()),
                    "state_bias_rms": float(np.sqrt(max(m2, 0.0))),
                    "std": float(np.sqrt(np.mean(est.var(axis=0, ddof=1)))),
                    "rmse": float(np.sqrt(np.mean(err**2))),
                }
            )
        return {"convergence": conv, "rows": rows}

    # --- QNE -----------------------------------------------------------------------------------
    def _qne_fn(self, K: int):
        agent = self.agent

        def one(tparams, obs, a_t, ab, key):  # a single state
            kc, ks = jax.random.split(key)
            eps_k, a0 = dfn.qne_candidates(kc, a_t[None], ab[None], K)  # (1, K, d)
            h = nets.critic_obs_features(tparams, obs[None])[:, :, None, :]
            q = agent.q_reduce(nets.critic_head(tparams, h, a0, agent.loop_critics), ks)  # (1, K)
            eps, w = dfn.qne_target(q, eps_k, self.alpha)
            return eps[0], w[0]

        def f(tparams, obs, a_t, ab, keys):
            with nets.matmul_precision("float32"):
                eps, w = jax.lax.map(lambda x: one(tparams, *x), (obs, a_t, ab, keys))
            return eps, 1.0 / jnp.sum(w**2, axis=-1), w.max(axis=-1)

        return jax.jit(f)

    def qne_table(self, ref_K: int, draws: int, reps: int = 16) -> dict:
        k = jax.random.fold_in(self.key, 3)
        obs = jnp.repeat(self.obs, draws, axis=0)
        act = jnp.repeat(self.replay_act, draws, axis=0)
        a_t, ab, _ = dfn.noise_actions(jax.random.fold_in(k, 0), act)
        n = obs.shape[0]
        tp = self.state.critic_target

        def run(K, salt):
            keys = jax.random.split(jax.random.fold_in(k, salt), n)
            return [np.asarray(x, np.float64) for x in self._qne_fn(K)(tp, obs, a_t, ab, keys)]

        def rel(x):
            return np.linalg.norm(x - ref, axis=-1) / np.maximum(norm, 1e-8)

        ref, ess_ref, wmax_ref = run(ref_K, 1)
        ref_b, _, _ = run(ref_K, 2)
        norm = np.linalg.norm(ref, axis=-1)
        rb = rel(ref_b)
        out = {
            "ref_K": ref_K,
            "alpha": self.alpha,
            "triples": int(n),
            "ref_vs_independent_rel_rms": float(np.sqrt(np.sum((ref_b - ref) ** 2) / np.sum(ref**2))),
            "ref_vs_independent_median": float(np.median(rb)),
            "ref_vs_independent_mean": float(rb.mean()),
            "ref_ess_mean": float(ess_ref.mean()),
            "ref_w_max_mean": float(wmax_ref.mean()),
            "rows": [],
        }
        ref = 0.5 * (ref + ref_b)  # the rows are measured against the mean of the two reference draws
        norm, den = np.linalg.norm(ref, axis=-1), np.sum(ref**2)
        for K in QNE_KS:
            # ``reps`` independent draws per triple: their mean estimates E[eps*_K], whose distance from the
            # reference is the estimator's bias (self-normalised weights shrink eps* toward the proposal's 0)
            draws_K = [run(K, 1000 * K + r) for r in range(reps)]
            eps, ess, wmax = draws_K[0]
            e = np.stack([d[0] for d in draws_K])
            m, var = e.mean(0), e.var(0, ddof=1).sum(-1)
            bias2 = np.sum((m - ref) ** 2) - var.sum() / reps
            r = rel(eps)
            out["rows"].append(
                {
                    "K": K,
                    "rel_err_median": float(np.median(r)),
                    "rel_err_mean": float(r.mean()),
                    "rel_rms": float(np.sqrt(np.sum((eps - ref) ** 2) / den)),
                    "rel_bias": float(np.sqrt(max(bias2, 0.0) / den)),
                    "rel_noise": float(np.sqrt(var.sum() / den)),
                    "projection": float(np.sum(m * ref) / den),
                    "ess_mean": float(ess.mean()),
                    "ess_frac": float(ess.mean() / K),
                    "w_max_mean": float(wmax.mean()),
                    "w_max_p90": float(np.quantile(wmax, 0.9)),
                }
            )
        return out

    # --- the target itself ------------------------------------------------------------------------
    def _boltzmann_fn(self, M: int, chunk: int, stages: int):
        agent, d, alpha = self.agent, self.act_dim, self.alpha

        def one(tparams, obs, a_pi, key):  # a single state
            q = state_q(agent, tparams, obs)

            def q_over_alpha(a):  # (n, d) -> (n,)
                return q(a) / alpha

            entropy, log_z, ess, mean_q, mean_q_u = adaptive_boltzmann(q_over_alpha, key, d, M, stages, chunk=chunk)
            return entropy, log_z, ess, q_over_alpha(a_pi[None])[0], mean_q, mean_q_u

        def f(tparams, obs, a_pi, keys):
            with nets.matmul_precision("float32"):
                return jax.lax.map(lambda x: one(tparams, *x), (obs, a_pi, keys))

        return jax.jit(f)

    def exact_logp(self) -> None:
        """log pi of the policy's actions in closed form (the Gaussian policy), for the target table."""
        with nets.matmul_precision("float32"):
            f = jax.jit(self.agent.policy.log_prob)
            self.ref_logp = np.asarray(f(self.state.actor, self.obs, self.act), np.float64)

    def target_table(self, M: int, stages: int = 4, chunk: int = 4096) -> dict:
        """Measurement 3 of the module docstring; needs ``logprob_table`` (its reference log pi) or, for a
        Gaussian policy, ``exact_logp`` first."""
        k, n = jax.random.fold_in(self.key, 4), self.obs.shape[0]
        tp = self.policy_critic

        def run(m, salt):
            keys = jax.random.split(jax.random.fold_in(k, salt), n)
            f = self._boltzmann_fn(m, chunk, stages)
            return [np.asarray(x, np.float64) for x in f(tp, self.obs, self.act, keys)]

        h, log_z, ess, q_pi, mean_q, mean_q_u = run(M, 1)
        h_b, log_z_b, *_ = run(M, 2)
        h_small, *_ = run(max(M // 8, 1), 3)
        logp = self.ref_logp
        kl = logp - q_pi + log_z  # per state, one policy action each: an unbiased draw of KL(pi || p)
        se = standard_error
        return {
            "samples": M,
            "stages": stages,
            "alpha": self.alpha,
            "target_entropy_mean": float(h.mean()),
            "target_entropy_se": se(h),
            "target_entropy_independent_draw_rms": float(np.sqrt(np.mean((h - h_b) ** 2))),
            "target_entropy_eighth_M_minus_M": float(np.mean(h_small - h)),
            "log_z_independent_draw_rms": float(np.sqrt(np.mean((log_z - log_z_b) ** 2))),
            "ess_median": float(np.median(ess)),
            "ess_min": float(ess.min()),
            "policy_entropy_mean": float(-logp.mean()),
            "policy_entropy_se": se(logp),
            "kl_mean": float(kl.mean()),
            "kl_se": se(kl),
            # how much lower the policy's actions score than the Boltzmann policy's average, in units of Q
            "q_gap_mean": float(self.alpha * np.mean(mean_q - q_pi)),
            # E_p[Q] itself, the mean over states (benchmarks/qne_floor.py's mean Q of sampled actions reads against it)
            "target_mean_q": float(self.alpha * np.mean(mean_q)),
            # ... and how much better than uniform actions exp(Q/alpha) scores: the scale the gap is read against
            "q_gap_uniform_mean": float(self.alpha * np.mean(mean_q - mean_q_u)),
            "uniform_entropy": float(self.act_dim * np.log(2.0)),
        }

    # --- the sampler's own entropy ---------------------------------------------------------------
    def _draw_fn(self, T, ref_N: int, ref_T: int, n_logp: int):
        """Jitted (actor, obs (M, S), key) -> (actions (M, d), log pi of the first ``n_logp``): a diffusion
        policy's sampler at T steps with the log pi reference of measurement 1, a Gaussian policy's sample with
        its exact log pi (from the pre-tanh draw, so no clipping near the box's faces)."""
        if self.cfg.algo != "maxentdp":

            def gauss(actor, obs, key):
                a, lp = self.agent.policy.rsample(actor, obs, key)
                return a, lp[:n_logp]

            return jax.jit(gauss)
        d, sampler, exact = self.act_dim, self.cfg.sampler, self.cfg.logprob_rule == "exact"
        squash = self.cfg.squash == "tanh"
        # the level grid the sampler's network evaluations use (heun: T + 1 levels, the others: T steps)
        sp = self.cfg.sampler_spacing
        levels = dfn.sampler_levels(T, sp)
        logsnr = dfn.logsnr_from_alpha_bar(levels if sampler == "heun" else levels[1:])
        flow = {"ddim": dfn.ddim_sample, "heun": dfn.heun_sample, "dpm2m": dfn.dpm2m_sample}.get(sampler)

        def f(actor, obs, key):
            ks, kl = jax.random.split(key)
            h_obs = nets.noise_obs_features(actor, obs, d)
            h_t = nets.noise_time_features(actor, logsnr, d)

            def eps_at(h):  # the noise network at the states of the rows of h
                return lambda x, i: nets.noise_head(actor, h + h_t[i], x)

            with nets.matmul_precision("float32"):
                if flow is None:
                    a = dfn.ddpm_sample(eps_at(h_obs), ks, (*obs.shape[:-1], d), T, sp)
                else:
                    a = flow(eps_at(h_obs), ks, (*obs.shape[:-1], d), T, False, squash, sp)[0]
                    if exact:  # the sampler's own density, of n_logp further draws (their Jacobians are the cost)
                        return a, flow(eps_at(h_obs[:n_logp]), kl, (n_logp, d), T, True, squash, sp)[1]
            return a, self._logp_fn(ref_N, ref_T, "midpoint")(actor, obs[:n_logp], a[:n_logp], kl)

        return jax.jit(f)

    def sampler_table(self, M: int, n_states: int, n_logp: int, ref_N: int, ref_T: int, bins: int = 40) -> dict:
        """Measurement 4 of the module docstring."""
        k = jax.random.fold_in(self.key, 5)
        n_states, n_logp = min(n_states, self.obs.shape[0]), min(n_logp, M)
        diffusion = self.cfg.algo == "maxentdp"
        steps = [self.cfg.diffusion_steps, 10 * self.cfg.diffusion_steps] if diffusion else [None]
        rows = []
        for T in steps:
            draw = self._draw_fn(T, ref_N, ref_T, n_logp)
            marg, knn, xent, ladder = [], [], [], []
            for i in range(n_states):
                obs = jnp.broadcast_to(self.obs[i], (M, self.obs_dim))
                a, lp = draw(self.state.actor, obs, jax.random.fold_in(k, i))
                a = np.asarray(a)
                h_m, h_k = sample_entropy(a, bins)
                marg.append(h_m)
                knn.append(h_k)
                xent.append(-float(np.mean(np.asarray(lp, np.float64))))
                ladder.append(knn_ladder(a, (16, 4)) + [(M, h_k)])  # the full-M rung is h_k, computed above
            marg, knn, xent = (np.asarray(x) for x in (marg, knn, xent))
            by_m = np.asarray([[h for _, h in row] for row in ladder])  # (states, rungs)
            se = standard_error
            rows.append(
                {
                    "sampler_steps": T,
                    "marginal_sum_mean": float(marg.mean()),
                    "marginal_sum_se": se(marg),
                    "knn_mean": float(knn.mean()),
                    "knn_se": se(knn),
                    "cross_entropy_mean": float(xent.mean()),
                    "cross_entropy_se": se(xent),
                    # at least this much of -E[log pi] is not the sampler's entropy (the marginal sum bounds it)
                    "gap_mean": float(np.mean(xent - marg)),
                    "gap_se": se(xent - marg),
                    # the 1-NN estimate on M/16, M/4 and M of the same actions, and its excess over -E[log pi]
                    "knn_ladder": [
                        {
                            "samples": m,
                            "knn_mean": float(by_m[:, j].mean()),
                            "excess_mean": float(np.mean(by_m[:, j] - xent)),
                            "excess_se": se(by_m[:, j] - xent),
                        }
                        for j, (m, _) in enumerate(ladder[0])
                    ],
                }
            )
        if not diffusion:
            logp = "exact"
        elif self.cfg.logprob_rule == "exact":
            logp = "exact (the sampler's own density)"
        else:
            logp = f"midpoint N={ref_N} T={ref_T}"
        return {
            "samples": M,
            "states": n_states,
            "logp_actions": n_logp,
            "sampler": self.cfg.sampler if diffusion else "gaussian",
            "logp": logp,
            "bins": bins,
            "uniform_entropy": float(self.act_dim * np.log(2.0)),
            "rows": rows,
        }

    # --- cost ----------------------------------------------------------------------------------
    def cost_table(self, batch: int) -> dict:
        rng = np.random.default_rng(0)
        b = random_batch(rng, batch, self.obs_dim, self.act_dim)
        obs, act = jnp.asarray(b["obs"]), jnp.asarray(b["action"])
        actor, key = self.state.actor, jax.random.PRNGKey(0)
        paper = Learner(make_config("paper", env=self.cfg.env), self.obs_dim, self.act_dim)
        pst = paper.init(jax.random.PRNGKey(0))
        upd_ms = _timed(lambda s, x: paper.update(jax.tree_util.tree_map(jnp.copy, s), x)[1]["ok"], pst, b, reps=5)
        sample_ms = _timed(jax.jit(paper.policy.sample), actor, obs, key)
        lp, qne = [], []
        for rule, N, T in LOGPROB_GRID:
            ms = _timed(self._logp_fn(N, T, rule), actor, obs, act, key)
            lp.append({"rule": rule, "N": N, "T": T, "ms": ms, "share": ms / upd_ms})
        a_t, ab, _ = dfn.noise_actions(key, act)
        for K in QNE_KS:
            agent = self.agent
            chunk = max(1, 8192 // K)

            def f(tp, o, at, ab_, k_, K=K, chunk=chunk):
                with nets.matmul_precision("float32"):
                    eps_k, a0 = dfn.qne_candidates(k_, at, ab_, K)
                    h = nets.critic_obs_features(tp, o)[:, :, None, :]
                    B = o.shape[0]
                    bc = max(d for d in range(1, min(B, chunk) + 1) if B % d == 0)
                    hs = jnp.moveaxis(h.reshape(h.shape[0], B // bc, bc, 1, h.shape[-1]), 1, 0)
                    q = jax.lax.map(
                        lambda x: agent.q_reduce(  # noqa: B023  (traced at once)
                            nets.critic_head(tp, x[0], x[1], True), k_
                        ),
                        (hs, a0.reshape(B // bc, bc, K, -1)),
                    ).reshape(B, K)
                    return dfn.qne_target(q, eps_k, 0.1)[0]

            ms = _timed(jax.jit(f), self.state.critic_target, obs, a_t, ab, key)
            qne.append({"K": K, "ms": ms, "share": ms / upd_ms})
        return {"batch": batch, "paper_update_ms": upd_ms, "sampler_ms": sample_ms, "logprob": lp, "qne": qne}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run-dir", required=True, type=Path, help="a trained maxentdp run (its newest checkpoint)")
    p.add_argument("--states", type=int, default=64)
    p.add_argument("--recent", type=int, default=5000, help="states come from this many newest transitions")
    p.add_argument("--reps", type=int, default=8, help="independent noise draws per log-pi setting")
    p.add_argument("--ref-N", type=int, default=256)
    p.add_argument("--ref-T", type=int, default=400)
    p.add_argument("--ref-K", type=int, default=8192)
    p.add_argument("--qne-draws", type=int, default=4, help="noise levels per state for QNE")
    p.add_argument("--qne-reps", type=int, default=16, help="independent draws per triple for QNE's bias")
    p.add_argument(
        "--target-samples", type=int, default=32768, help="actions per state and stage for exp(Q/alpha) (0: skip)"
    )
    p.add_argument(
        "--target-stages", type=int, default=4, help="adaptive importance-sampling stages (1: uniform actions only)"
    )
    p.add_argument(
        "--sampler-samples", type=int, default=4000, help="sampler actions per state for its entropy (0: skip)"
    )
    p.add_argument("--sampler-states", type=int, default=16, help="states of the sampler's entropy")
    p.add_argument("--sampler-logp", type=int, default=8, help="of those actions, how many per state get log pi")
    p.add_argument("--batch", type=int, default=256, help="batch of the cost measurement")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-cost", action="store_true", help="skip the cost table (it compiles the paper's update)")
    p.add_argument(
        "--target-only",
        action="store_true",
        help="only the log pi reference, the target and the sampler tables (skips the log pi grid, QNE and the cost)",
    )
    p.add_argument("--json", action="store_true")
    a = p.parse_args()
    fd = Fidelity(a.run_dir, a.states, a.recent, a.seed, target_only=a.target_only)
    print(
        f"run {a.run_dir} | {fd.cfg.env} | checkpoint step {fd.step} | alpha {fd.alpha:.4g} | "
        f"{a.states} states from the newest {a.recent} transitions",
        flush=True,
    )
    if fd.cfg.algo != "maxentdp":  # --target-only on a Gaussian policy: its log pi is exact
        lp = None
        fd.exact_logp()
    else:
        lp = fd.logprob_table(a.ref_N, a.ref_T, a.reps, grid=[] if a.target_only else LOGPROB_GRID)
        _print_logprob(lp)
    q = None if a.target_only else fd.qne_table(a.ref_K, a.qne_draws, a.qne_reps)
    if q is not None:
        _print_qne(q)
    tgt = fd.target_table(a.target_samples, a.target_stages) if a.target_samples > 0 else None
    if tgt is not None:
        _print_target(tgt)
    smp = None
    if a.sampler_samples > 0:
        smp = fd.sampler_table(a.sampler_samples, a.sampler_states, a.sampler_logp, a.ref_N, a.ref_T)
        _print_sampler(smp)
    cost = None if a.no_cost or a.target_only else fd.cost_table(a.batch)
    if cost is not None:
        _print_cost(cost)
    if a.json:
        print(
            json.dumps(
                {
                    "run_dir": str(a.run_dir),
                    "env": fd.cfg.env,
                    "step": fd.step,
                    "alpha": fd.alpha,
                    "states": a.states,
                    "logprob": lp,
                    "qne": q,
                    "target": tgt,
                    "sampler": smp,
                    "cost": cost,
                }
            )
        )


def _print_logprob(lp: dict) -> None:
    c = lp["convergence"]
    print(
        f"\nlog pi reference: midpoint N={c['ref_N']} T={c['ref_T']}: mean {c['ref_mean']:.3f} nats "
        f"(std over states {c['ref_std_over_states']:.3f}); "
        f"independent draw rms {c['ref_vs_independent_draw_rms']:.4f}; "
        f"T/2 minus T: mean {c['ref_vs_half_T_mean']:+.4f}, rms {c['ref_vs_half_T_rms']:.4f}"
    )
    if not lp["rows"]:  # --target-only: the reference alone, no grid
        return
    print(f"{'rule':9s} {'N':>4s} {'T':>4s} {'bias':>8s} {'st.bias':>7s} {'std':>7s} {'rmse':>7s}")
    for r in lp["rows"]:
        print(
            f"{r['rule']:9s} {r['N']:4d} {r['T']:4d} {r['bias']:+8.3f} {r['state_bias_rms']:7.3f} {r['std']:7.3f} "
            f"{r['rmse']:7.3f}",
            flush=True,
        )


def _print_qne(q: dict) -> None:
    print(
        f"\nQNE reference: K={q['ref_K']} at alpha {q['alpha']:.4g} over {q['triples']} (s, a, t): second draw "
        f"rel. err median {q['ref_vs_independent_median']:.4f} mean {q['ref_vs_independent_mean']:.4f} "
        f"rms {q['ref_vs_independent_rel_rms']:.4f}; "
        f"ESS {q['ref_ess_mean']:.1f}, w_max {q['ref_w_max_mean']:.3f}"
    )
    print(
        f"{'K':>5s} {'relerr_med':>10s} {'relerr_mean':>11s} {'rel_rms':>7s} {'bias':>6s} {'noise':>6s} {'proj':>6s} "
        f"{'ESS':>7s} {'ESS/K':>6s} {'w_max':>6s} {'w_max_p90':>9s}"
    )
    for r in q["rows"]:
        print(
            f"{r['K']:5d} {r['rel_err_median']:10.4f} {r['rel_err_mean']:11.4f} {r['rel_rms']:7.4f} "
            f"{r['rel_bias']:6.3f} "
            f"{r['rel_noise']:6.3f} {r['projection']:6.3f} {r['ess_mean']:7.2f} "
            f"{r['ess_frac']:6.3f} {r['w_max_mean']:6.3f} {r['w_max_p90']:9.3f}",
            flush=True,
        )


def _print_target(t: dict) -> None:
    print(
        f"\nthe target exp(Q/alpha) at alpha {t['alpha']:.4g} from {t['samples']} actions per state and stage, "
        f"{t['stages']} stages "
        f"(ESS median {t['ess_median']:.1f}, min {t['ess_min']:.1f}; independent draw: entropy rms "
        f"{t['target_entropy_independent_draw_rms']:.3f}, log Z rms {t['log_z_independent_draw_rms']:.3f}; "
        f"M/8 minus M: entropy {t['target_entropy_eighth_M_minus_M']:+.3f})"
    )
    print(
        f"  entropy of exp(Q/alpha) {t['target_entropy_mean']:.3f} +- {t['target_entropy_se']:.3f} nats | "
        f"policy {t['policy_entropy_mean']:.3f} +- {t['policy_entropy_se']:.3f} | uniform {t['uniform_entropy']:.3f}"
    )
    print(
        f"  KL(pi || exp(Q/alpha)/Z) {t['kl_mean']:.3f} +- {t['kl_se']:.3f} nats | "
        f"E_p[Q] - Q(s, a~pi): {t['q_gap_mean']:.3f} (E_p[Q] - E_uniform[Q]: {t['q_gap_uniform_mean']:.3f}; "
        f"E_p[Q] {t['target_mean_q']:.3f})",
        flush=True,
    )


def _print_sampler(t: dict) -> None:
    print(
        f"\nthe sampler's entropy from {t['samples']} actions per state over {t['states']} states "
        f"(uniform {t['uniform_entropy']:.3f}); -E[log pi] ({t['logp']}) at {t['logp_actions']} of them per state"
    )
    print(f"{'steps':>5s} {'marginal sum':>14s} {'1-NN':>14s} {'-E[log pi]':>14s} {'gap >=':>14s}")
    for r in t["rows"]:
        steps = "-" if r["sampler_steps"] is None else str(r["sampler_steps"])
        print(
            f"{steps:>5s} {r['marginal_sum_mean']:7.3f} +-{r['marginal_sum_se']:5.3f} "
            f"{r['knn_mean']:7.3f} +-{r['knn_se']:5.3f} {r['cross_entropy_mean']:7.3f} +-{r['cross_entropy_se']:5.3f} "
            f"{r['gap_mean']:7.3f} +-{r['gap_se']:5.3f}",
            flush=True,
        )
    for r in t["rows"]:
        steps = "-" if r["sampler_steps"] is None else str(r["sampler_steps"])
        rungs = ", ".join(
            f"{x['samples']}: {x['knn_mean']:.3f} ({x['excess_mean']:+.3f} +-{x['excess_se']:.3f})"
            for x in r["knn_ladder"]
        )
        print(f"  steps {steps}: 1-NN by sample count (its excess over -E[log pi]) {rungs}", flush=True)


def _print_cost(cost: dict) -> None:
    print(
        f"\ncost at batch {cost['batch']}: paper update {cost['paper_update_ms']:.1f} ms, sampler (T=20) "
        f"{cost['sampler_ms']:.1f} ms"
    )
    for r in cost["logprob"]:
        print(f"  log pi {r['rule']:9s} N={r['N']:3d} T={r['T']:3d}: {r['ms']:7.2f} ms ({100 * r['share']:5.1f} %)")
    for r in cost["qne"]:
        print(f"  QNE K={r['K']:4d}: {r['ms']:7.2f} ms ({100 * r['share']:5.1f} %)")


if __name__ == "__main__":
    main()

"""``--squash tanh`` (docs/algorithm.md §6c): the diffusion on u = atanh(a), against closed forms."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import TINY_NETS, tiny_pendulum_learner
from maxentdp import diffusion as dfn
from maxentdp import networks as nets
from maxentdp.config import ConfigError, make_config, validate
from maxentdp.learner import Learner

MU = np.array([0.6, -0.3])
SIGMA = np.array([0.9, 0.5])  # wide: about a third of the first coordinate's mass lies beyond |u| = 1


def gaussian_eps(levels):
    """The exact denoiser of u ~ N(MU, diag SIGMA^2) at the alpha_bar values ``levels`` (indexed by the sampler)."""

    def eps(x, i):
        a = levels[i]
        return jnp.sqrt(1 - a) * (x - jnp.sqrt(a) * MU) / (a * SIGMA**2 + 1 - a)

    return eps


def test_tanh_log_det_is_log_one_minus_tanh_squared_and_finite_far_out():
    u = np.array([[-30.0, -2.0, 0.0], [0.3, 1.5, 40.0]])
    want = np.sum(np.log1p(-(np.tanh(np.clip(u, -5, 5)) ** 2)), axis=-1)  # exact where tanh is not rounded to 1
    got = np.asarray(dfn.tanh_log_det(jnp.asarray(u)))
    assert got[0] == pytest.approx(math.log(4.0) - 60.0 + np.log1p(-(np.tanh(2.0) ** 2)), rel=1e-5)
    assert got[1] == pytest.approx(np.log1p(-(np.tanh(0.3) ** 2)) + np.log1p(-(np.tanh(1.5) ** 2)) + math.log(4) - 80.0)
    assert np.all(np.isfinite(got)) and want.shape == got.shape
    assert float(dfn.squash_inverse(jnp.asarray(1.0))) == pytest.approx(dfn.U_BOUND, rel=1e-5)  # float32 atanh
    assert dfn.U_BOUND == pytest.approx(math.atanh(0.999))


def test_the_squashed_density_is_the_density_of_the_action_returned():
    """With a linear denoiser DDIM's output u is N(c, A^2) exactly (tests/test_exact_logprob.py), so the action
    a = tanh(u) has log pi(a) = log N(atanh a; c, A^2) - log(1 - a^2) in closed form (float64 here), and no action
    is clipped: the reported density is the density of the action taken, whatever the width."""
    T = 12
    ab_prev, ab = (np.asarray(v, np.float64) for v in dfn.sampler_grid(T))
    A, c = np.ones(2), np.zeros(2)
    for i in range(T - 1, -1, -1):
        a, ap = ab[i], ab_prev[i]
        k = np.sqrt(1 - a) / (a * SIGMA**2 + 1 - a)
        slope = np.sqrt(ap) * (1 - np.sqrt(1 - a) * k) / np.sqrt(a) + np.sqrt(1 - ap) * k
        shift = (np.sqrt(ap) * np.sqrt(1 - a) / np.sqrt(a) - np.sqrt(1 - ap)) * k * np.sqrt(a) * MU
        A, c = slope * A, slope * c + shift
    act, logp, clipped = dfn.ddim_sample(
        gaussian_eps(dfn.sampler_grid(T)[1]), jax.random.PRNGKey(1), (400, 2), T, True, True
    )
    a = np.asarray(act, np.float64)
    assert np.all(np.abs(a) < 1.0) and not bool(clipped.any())
    u = np.arctanh(a)
    want = np.sum(-0.5 * ((u - c) / A) ** 2 - np.log(np.abs(A)) - 0.5 * math.log(2 * math.pi) - np.log1p(-(a**2)), -1)
    np.testing.assert_allclose(np.asarray(logp), want, rtol=1e-4, atol=2e-3)
    # the same draws unsquashed: the same u, and the density of u without the Jacobian
    u2, logp_u, _ = dfn.ddim_sample(gaussian_eps(dfn.sampler_grid(T)[1]), jax.random.PRNGKey(1), (400, 2), T)
    inside = np.all(np.abs(np.asarray(u2)) < 1.0, axis=-1)
    np.testing.assert_allclose(np.asarray(u2)[inside], u[inside], atol=2e-4)
    np.testing.assert_allclose(
        np.asarray(logp), np.asarray(logp_u) - np.asarray(dfn.tanh_log_det(jnp.arctanh(act))), atol=2e-3
    )


def test_the_squashed_second_order_sampler_has_the_true_entropy():
    """H[tanh U] = H[U] + E[log(1 - tanh^2 U)] for U ~ N(MU, SIGMA^2) (the expectation by Gauss-Hermite
    quadrature): Heun at T = 20 with the exact denoiser is within 0.1 nats of it, as it is without the squash."""
    T = 20
    act, logp, _ = dfn.heun_sample(gaussian_eps(dfn.sampler_levels(T)), jax.random.PRNGKey(0), (4000, 2), T, True, True)
    x, w = np.polynomial.hermite_e.hermegauss(80)
    e_logdet = sum(np.sum(w * np.log1p(-(np.tanh(m + s * x) ** 2))) / np.sqrt(2 * np.pi) for m, s in zip(MU, SIGMA))
    true_entropy = float(np.sum(0.5 * np.log(2 * math.pi * math.e * SIGMA**2))) + e_logdet
    assert e_logdet < -0.4  # the squash matters at this width
    assert float(-logp.mean()) == pytest.approx(true_entropy, abs=0.1)


def two_mode_q(a):
    """Q / alpha of a two-mode Boltzmann target in the action box, one dimension."""
    return jax.scipy.special.logsumexp(jnp.stack([-((a - 0.7) ** 2) / 0.02, -((a + 0.5) ** 2) / 0.08]), axis=0)


@pytest.mark.parametrize("t", [0.15, 0.4, 0.7])
def test_squashed_qne_is_the_posterior_noise_of_the_boltzmann_policy_pulled_back_through_tanh(t):
    """The target of QNE in u: eps* = E[eps | u_t] under pi*(u) ∝ exp(Q(tanh u)/alpha) (1 - tanh^2 u), computed by
    quadrature on a fine grid of u_0 within the candidates' range, against the estimate with K = 20,000."""
    u_t = jnp.array([[-1.2], [-0.3], [0.2], [0.9], [1.8]])
    ab = dfn.alpha_bar(jnp.full((5, 1), t))
    eps_k, u0 = dfn.qne_candidates(jax.random.PRNGKey(3), u_t, ab, 20_000, bound=dfn.U_BOUND)
    got, w = dfn.squashed_qne_target(two_mode_q(jnp.tanh(u0[..., 0])), eps_k, u0, 1.0)
    g = np.linspace(-dfn.U_BOUND, dfn.U_BOUND, 20_001)
    for j in range(5):
        abj, ut = float(ab[j, 0]), float(u_t[j, 0])
        logw = np.asarray(two_mode_q(jnp.tanh(jnp.asarray(g)))) + np.log1p(-(np.tanh(g) ** 2))
        logw += -((ut - np.sqrt(abj) * g) ** 2) / (2 * (1 - abj))
        p = np.exp(logw - logw.max())
        want = np.sum(p * (ut - np.sqrt(abj) * g) / np.sqrt(1 - abj)) / p.sum()
        assert float(got[j, 0]) == pytest.approx(want, abs=0.03), (t, j)
    np.testing.assert_allclose(np.asarray(w.sum(-1)), 1.0, rtol=1e-5)


def test_squash_needs_a_deterministic_sampler_and_a_target_other_than_qne_mix():
    with pytest.raises(ConfigError, match="squash"):
        validate(make_config("lite", squash="tanh"))
    with pytest.raises(ConfigError, match="squash"):
        validate(make_config("lite", squash="tanh", sampler="ddim", actor_target="qne-mix"))
    for ok in ("qne", "qsm", "idem"):
        validate(make_config("lite", squash="tanh", sampler="ddim", logprob_rule="exact", actor_target=ok))
        validate(make_config("lite", squash="tanh", sampler="ddim", actor_target=ok, clip_target=True))
    validate(make_config("lite", squash="tanh", sampler="heun"))


def test_the_learner_trains_on_u_and_scores_what_it_samples():
    """One update with the squash and the gradient target (the squashed QNE weights and the score of pi*(u) in
    one program): finite with replay actions on the box's edges, and sampled actions with a finite density, and
    Eq. 7 of given actions (the midpoint rule in u) finite. (An untrained network sends u far out, x_T / sqrt(ab_T)
    ~ 100, which tanh rounds to +-1 in float32: the density is then that of a point near the corner, very large.)"""
    agent, st, obs, k = tiny_pendulum_learner(sampler="ddim", logprob_rule="exact", squash="tanh", actor_target="idem")
    a, logp = agent.policy.sample_logp(st.actor, obs, k, k)
    assert bool(jnp.all(jnp.abs(a) <= 1.0)) and bool(jnp.all(jnp.isfinite(logp)))
    given = agent.policy.log_prob(st.actor, obs, a, k)
    assert given.shape == (8,) and bool(jnp.all(jnp.isfinite(given)))
    batch = {
        "obs": obs,
        "action": jnp.array([[-1.0], [1.0], [0.0], [0.5], [-0.2], [0.99], [-0.999], [0.3]]),  # box edges included
        "reward": obs[:, 0],
        "next_obs": obs,
        "terminated": jnp.zeros(8),
    }
    before = jax.tree_util.tree_map(jnp.copy, st.actor)  # the update donates its state
    st1, m = agent.update(st, batch)
    assert bool(m["ok"]) and float(m["train/actor_loss"]) > 0 and math.isfinite(float(m["train/logp_next"]))
    moved = jax.tree_util.tree_map(lambda x, y: float(jnp.max(jnp.abs(x - y))), st1.actor, before)
    assert max(jax.tree_util.tree_leaves(moved)) > 0


def test_the_squashed_score_targets_are_the_chain_rule_and_tanh_s_pull_toward_zero():
    """qsm with --squash tanh: eps* = -sqrt(1-ab) grad_u log pi*(u_t) with grad_u log pi*(u) = (1 - a^2) grad_a Q(a)
    / alpha - 2a at a = tanh(u) (docs/algorithm.md §6c), against grad_a Q of the same critics taken separately."""
    cfg = make_config(
        "paper", **{**TINY_NETS, "env": "Pendulum-v1", "qne_candidates": 8}, sampler="ddim", squash="tanh"
    )
    alpha = 0.3
    agent = Learner(dataclasses.replace(cfg, actor_target="qsm"), 3, 2)
    st = agent.init(jax.random.PRNGKey(0))
    obs = jax.random.normal(jax.random.PRNGKey(1), (6, 3))
    u_t = 1.5 * jax.random.normal(jax.random.PRNGKey(2), (6, 2))
    ab = jnp.full((6, 1), 0.6)
    k = jax.random.PRNGKey(3)
    eps, _ = agent.policy.actor_target(st.critic_target, obs, u_t, ab, alpha, k, k)
    a = jnp.tanh(u_t)

    def q(a):  # the min over both critics (the policy's ensemble rule with --critic-subset 2 of 2)
        return jnp.min(nets.critic_apply(st.critic_target, obs, a), axis=0).sum()

    score = (1 - a**2) * jax.grad(q)(a) / alpha - 2 * a
    assert float(jnp.abs(2 * a).max()) > 0.5  # the pull toward zero is a visible part of the target here
    np.testing.assert_allclose(np.asarray(eps), np.asarray(-jnp.sqrt(1 - ab) * score), rtol=1e-4, atol=1e-5)


def test_clip_target_holds_the_posterior_mean_of_u_in_the_candidates_range():
    """--clip-target with --squash tanh: the implied E[u_0|u_t] = (u_t - sqrt(1-ab) eps*) / sqrt(ab) is clipped to
    +-U_BOUND (3.80): a mean inside is kept, one outside lands on the bound; through the policy, idem's target at the
    noisiest levels (its eps* scaled by sqrt(1-ab)/sqrt(ab) ~ 100) then implies a mean within the range."""
    ab = jnp.array([[0.5], [0.5], [1e-4]])
    u_t = jnp.array([[0.3], [0.3], [0.8]])
    eps = jnp.array([[0.1], [-9.0], [-300.0]])
    out = dfn.clip_target_to_box(eps, u_t, ab, dfn.U_BOUND)
    mean = (u_t - jnp.sqrt(1 - ab) * out) / jnp.sqrt(ab)
    assert float(out[0, 0]) == pytest.approx(0.1, abs=1e-6)
    assert float(mean[1, 0]) == pytest.approx(dfn.U_BOUND, rel=1e-5)
    assert float(mean[2, 0]) == pytest.approx(dfn.U_BOUND, rel=1e-4)
    cfg = make_config(
        "paper",
        **{**TINY_NETS, "env": "Pendulum-v1", "qne_candidates": 8},
        sampler="ddim",
        squash="tanh",
        actor_target="idem",
    )
    obs = jax.random.normal(jax.random.PRNGKey(1), (64, 3))
    u_t = jax.random.normal(jax.random.PRNGKey(2), (64, 2))
    ab = jnp.full((64, 1), 1e-4)
    k = jax.random.PRNGKey(3)
    means = {}
    for clip in (False, True):
        agent = Learner(dataclasses.replace(cfg, clip_target=clip), 3, 2)
        st = agent.init(jax.random.PRNGKey(0))
        eps, _ = agent.policy.actor_target(st.critic_target, obs, u_t, ab, 0.05, k, k)
        means[clip] = float(jnp.abs((u_t - jnp.sqrt(1 - ab) * eps) / jnp.sqrt(ab)).max())
    assert means[False] > 2 * dfn.U_BOUND and means[True] <= dfn.U_BOUND * (1 + 1e-4)

"""QNE with a mixture proposal (``--actor-target qne-mix``), against closed forms: Tweedie's moments of a Gaussian,
and the exact posterior noise of a two-mode policy narrower than K candidates around a_t can resolve."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from maxentdp import diffusion as dfn


@pytest.mark.parametrize("t", [0.05, 0.3, 0.6, 0.9])
def test_tweedie_moments_of_a_gaussian_are_its_posterior_moments(t):
    """a_0 ~ N(mu, s^2): eps(a_t) = sqrt(1-ab) (a_t - sqrt(ab) mu) / v with v = ab s^2 + 1 - ab, and the posterior
    is N(mu + sqrt(ab) s^2 (a_t - sqrt(ab) mu) / v, (1-ab) s^2 / v) per dimension."""
    mu, s = jnp.array([0.3, -0.2, 0.0]), jnp.array([0.15, 0.2, 0.5])
    ab = dfn.alpha_bar(jnp.full((5, 1), t))
    v = ab * s**2 + 1 - ab
    a_t = jax.random.normal(jax.random.PRNGKey(3), (5, 3))

    def eps_fn(x):
        return jnp.sqrt(1 - ab) * (x - jnp.sqrt(ab) * mu) / v

    mean, var = dfn.tweedie_moments(eps_fn, a_t, ab)
    np.testing.assert_allclose(mean, mu + jnp.sqrt(ab) * s**2 * (a_t - jnp.sqrt(ab) * mu) / v, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(var, (1 - ab) * s**2 / v, rtol=1e-4, atol=1e-7)


def test_log_mass_is_accurate_in_both_tails():
    from scipy.stats import norm

    lo = jnp.array([-1.0, 8.0, -30.0, 0.5, -12.0])
    hi = jnp.array([1.0, 9.0, -29.0, 0.6, 12.0])
    want = [np.log(norm.cdf(b) - norm.cdf(a)) if a < 5 else np.log(norm.sf(a) - norm.sf(b)) for a, b in zip(lo, hi)]
    want[2] = np.log(norm.cdf(-29.0) - norm.cdf(-30.0))
    np.testing.assert_allclose(dfn._log_mass(lo, hi), want, rtol=1e-4, atol=1e-12)


C = jnp.array([[0.5, 0.4], [-0.5, -0.4]])


def two_mode_case(t: float, sig: float, B: int = 64, seed: int = 0):
    """States a_t of the even two-mode policy N(c_1, sig^2) + N(c_2, sig^2), the exact posterior noise
    E[eps | a_t] of its Boltzmann target (Q / alpha = log of the mixture) and the mixture's exact denoiser."""
    ab = dfn.alpha_bar(jnp.full((B, 1), t))
    k0, k1, k2 = jax.random.split(jax.random.PRNGKey(seed + int(100 * t)), 3)
    mode = jax.random.bernoulli(k0, 0.5, (B,)).astype(jnp.int32)
    a0 = C[mode] + sig * jax.random.normal(k1, (B, 2))
    a_t = jnp.sqrt(ab) * a0 + jnp.sqrt(1 - ab) * jax.random.normal(k2, (B, 2))
    v = ab * sig**2 + 1 - ab

    def denoiser(x):  # the optimal eps of the mixture: the posterior-weighted noise of each mode
        r = jax.nn.softmax(-jnp.sum((x[:, None, :] - jnp.sqrt(ab)[:, None, :] * C) ** 2, -1) / (2 * v), axis=-1)
        per_mode = jnp.sqrt(1 - ab)[:, None, :] * (x[:, None, :] - jnp.sqrt(ab)[:, None, :] * C) / v[:, None, :]
        return jnp.sum(r[..., None] * per_mode, axis=1)

    return a_t, ab, denoiser(a_t), denoiser


def q_over_alpha(a, sig):
    return jax.scipy.special.logsumexp(-jnp.sum((a[..., None, :] - C) ** 2, -1) / (2 * sig**2), axis=-1)


def targets(a_t, ab, model, K, sig, key, width=1.5):
    """(QNE's eps*, the mixture proposal's eps*) at alpha = 1 with Q = q_over_alpha."""
    kq, km = jax.random.split(key)
    eps_k, cand = dfn.qne_candidates(kq, a_t, ab, K)
    qne, _ = dfn.qne_target(q_over_alpha(cand, sig), eps_k, 1.0)
    mean, std = dfn.mixture_proposal(*dfn.tweedie_moments(model, a_t, ab), ab, width)
    eps_k, cand, corr = dfn.mixture_candidates(km, a_t, ab, mean, std, K)
    mix, _ = dfn.mixture_qne_target(q_over_alpha(cand, sig), eps_k, corr, 1.0)
    return qne, mix


def gaussian_denoiser(ab, mu, s):
    """The optimal eps of a_0 ~ N(mu, s^2 I) (the closed form of the first test)."""
    return lambda x: jnp.sqrt(1 - ab) * (x - jnp.sqrt(ab) * mu) / (ab * s**2 + 1 - ab)


@pytest.mark.parametrize("t", [0.1, 0.3, 0.6, 0.9])
@pytest.mark.parametrize("policy_s", [0.02, 0.1])
def test_the_mixture_target_reaches_a_narrow_posterior_that_k_candidates_around_a_t_miss(t, policy_s):
    """Q / alpha = -|a - c|^2 / (2 sig^2), sig = 0.02, d = 3: the target posterior of a_0 given a_t is the Gaussian
    product N(c, sig^2) N(a_t / sqrt(ab), (1-ab)/ab), whose mean is closed form. K = 32 candidates around a_t
    land near c only by chance (QNE's floor, set by K and the width of a_t's neighbourhood). The mixture's half
    comes from the current policy's own posterior (its denoiser's Tweedie moments), so its error scales with the
    policy's width, not the neighbourhood's: a policy already as narrow as the target (policy_s = sig, the fixed
    point) is held there, where QNE's target pulls it wide; a policy 5x wider and off-centre gets a target 3x
    closer than QNE's wherever the neighbourhood is wider than the policy."""
    c, sig, B, K = jnp.array([0.3, -0.2, 0.1]), 0.02, 128, 32
    ab = dfn.alpha_bar(jnp.full((B, 1), t))
    k0, k1, k2 = jax.random.split(jax.random.PRNGKey(int(100 * t)), 3)
    policy_mu = c + (0.0 if policy_s == sig else 0.05)
    a0 = policy_mu + policy_s * jax.random.normal(k0, (B, 3))
    a_t = jnp.sqrt(ab) * a0 + jnp.sqrt(1 - ab) * jax.random.normal(k1, (B, 3))
    st2 = (1 - ab) / ab
    post_mean = (c / sig**2 + a_t / jnp.sqrt(ab) / st2) / (1 / sig**2 + 1 / st2)

    def q_over_alpha_1(a):
        return -jnp.sum((a - c) ** 2, -1) / (2 * sig**2)

    kq, km = jax.random.split(k2)
    eps_k, cand = dfn.qne_candidates(kq, a_t, ab, K)
    qne, _ = dfn.qne_target(q_over_alpha_1(cand), eps_k, 1.0)
    model = gaussian_denoiser(ab, policy_mu, policy_s)
    mean, std = dfn.mixture_proposal(*dfn.tweedie_moments(model, a_t, ab), ab, 1.5)
    eps_k, cand, corr = dfn.mixture_candidates(km, a_t, ab, mean, std, K)
    mix, _ = dfn.mixture_qne_target(q_over_alpha_1(cand), eps_k, corr, 1.0)
    # compared as the posterior means they imply (eps* scales the mean's error by sqrt(ab / (1-ab)))
    to_mean = lambda e: (a_t - jnp.sqrt(1 - ab) * e) / jnp.sqrt(ab)  # noqa: E731
    err_qne = float(np.mean(np.abs(to_mean(qne) - post_mean)))
    err_mix = float(np.mean(np.abs(to_mean(mix) - post_mean)))
    if policy_s == sig:
        assert err_mix < sig / 2 and (t < 0.3 or err_qne > 2 * sig), (err_mix, err_qne)
    elif t >= 0.3:  # where a_t's neighbourhood (sigma_t) is wider than the policy
        assert err_mix < err_qne / 3, (err_mix, err_qne)
    else:
        assert err_mix < 1.1 * err_qne, (err_mix, err_qne)


@pytest.mark.slow  # ~24 s on 2 cores: beyond the fast tier's budget
@pytest.mark.parametrize("t", [0.3, 0.6, 0.8])
def test_on_a_two_mode_posterior_the_mixture_target_is_consistent_and_no_worse_than_qne(t):
    """Modes of width 0.1 (a diagonal Gaussian proposal cannot fit two of them at once): with the mixture's exact
    denoiser as the policy, the target converges to the exact posterior noise, and at K = 32 it is no worse than
    QNE's (the defensive half keeps QNE's own candidates)."""
    sig = 0.1
    a_t, ab, exact, model = two_mode_case(t, sig)
    qne, mix = targets(a_t, ab, model, 32, sig, jax.random.PRNGKey(1))
    err_qne, err_mix = np.mean(np.abs(qne - exact)), np.mean(np.abs(mix - exact))
    assert err_mix < 1.1 * err_qne, (err_mix, err_qne)
    _, mix_big = targets(a_t, ab, model, 16384, sig, jax.random.PRNGKey(2))
    err = np.abs(np.asarray(mix_big - exact))
    assert np.median(err) < 0.03 and np.mean(err) < 0.06, (np.median(err), np.mean(err))


def test_a_wrong_policy_proposal_is_corrected_by_the_defensive_half():
    """A denoiser of the wrong distribution (one narrow mode at (-0.8, 0.8), far from both of the target's) puts
    half the candidates where the target has no mass: the weights discount them, and with many candidates the
    target is the exact posterior noise again (what plain QNE converges to)."""
    sig, t = 0.1, 0.6
    a_t, ab, exact, _ = two_mode_case(t, sig, seed=5)
    wrong_mu, wrong_s = jnp.array([-0.8, 0.8]), 0.05

    def wrong(x):
        return jnp.sqrt(1 - ab) * (x - jnp.sqrt(ab) * wrong_mu) / (ab * wrong_s**2 + 1 - ab)

    _, mix = targets(a_t, ab, wrong, 20000, sig, jax.random.PRNGKey(4))
    err = np.abs(np.asarray(mix - exact))
    assert np.median(err) < 0.03 and np.mean(err) < 0.06, (np.median(err), np.mean(err))


def test_with_no_second_half_it_is_qne():
    a_t = jnp.array([[0.2, -0.1]])
    ab = dfn.alpha_bar(jnp.array([[0.5]]))
    key = jax.random.PRNGKey(0)
    eps_k, cand, corr = dfn.mixture_candidates(key, a_t, ab, jnp.zeros((1, 2)), jnp.ones((1, 2)), 1)
    np.testing.assert_allclose(corr - corr[..., :1], 0.0, atol=1e-6)
    k1, _ = jax.random.split(key)
    eps_q, cand_q = dfn.qne_candidates(k1, a_t, ab, 1)
    np.testing.assert_allclose(eps_k, eps_q, atol=1e-6)
    np.testing.assert_allclose(cand, cand_q, atol=1e-6)


@pytest.mark.slow  # ~25 s on 2 cores: beyond the fast tier's budget
def test_the_learner_trains_with_the_mixture_target():
    """--actor-target qne-mix through the learner's update (the policy's own parameters reach the target): finite,
    weights that are probabilities, and the actor moves; the same update with the plain target differs."""
    from conftest import TINY_NETS
    from maxentdp.config import make_config
    from maxentdp.learner import Learner

    k = jax.random.split(jax.random.PRNGKey(0), 4)
    b = {
        "obs": jax.random.normal(k[0], (16, 3)),
        "action": jnp.tanh(jax.random.normal(k[1], (16, 2))),
        "reward": jax.random.normal(k[2], (16,)),
        "next_obs": jax.random.normal(k[3], (16, 3)),
        "terminated": jnp.zeros((16,)),
    }
    out = {}
    for target in ("qne", "qne-mix"):
        agent = Learner(make_config("paper", **TINY_NETS, env="Pendulum-v1", actor_target=target), 3, 2)
        st = agent.init(jax.random.PRNGKey(1))
        before = jax.tree_util.tree_map(jnp.copy, st.actor)
        st1, m = agent.update(st, b)
        assert bool(m["ok"]) and 1 / 8 - 1e-6 <= float(m["train/qne_weight_max"]) <= 1 + 1e-6
        moved = jax.tree_util.tree_map(lambda x, y: float(jnp.max(jnp.abs(x - y))), st1.actor, before)
        assert max(jax.tree_util.tree_leaves(moved)) > 0
        out[target] = float(m["train/actor_loss"])
    assert out["qne"] != out["qne-mix"]


def test_clip_target_holds_the_implied_posterior_mean_in_the_box():
    """--clip-target: eps* <-> mean = (a_t - sqrt(1-ab) eps*) / sqrt(ab); a mean inside the box is kept (to rounding),
    one outside is clipped onto it, and QNE's target (a convex combination of box candidates) is inside already."""
    ab = dfn.alpha_bar(jnp.array([[0.2], [0.7], [0.95]]))
    a_t = jnp.array([[0.1, -0.3], [0.5, 0.2], [-1.2, 2.0]])
    inside = jnp.array([[0.3, -0.9], [-0.2, 0.6], [0.0, 0.99]])
    eps_in = (a_t - jnp.sqrt(ab) * inside) / jnp.sqrt(1 - ab)
    np.testing.assert_allclose(dfn.clip_target_to_box(eps_in, a_t, ab), eps_in, rtol=1e-5, atol=1e-5)
    outside = jnp.array([[3.0, -0.5], [-7.0, 40.0], [0.2, -1.5]])
    eps_out = (a_t - jnp.sqrt(ab) * outside) / jnp.sqrt(1 - ab)
    got = dfn.clip_target_to_box(eps_out, a_t, ab)
    want_mean = jnp.clip(outside, -1.0, 1.0)
    np.testing.assert_allclose((a_t - jnp.sqrt(1 - ab) * got) / jnp.sqrt(ab), want_mean, rtol=1e-5, atol=1e-5)
    eps_k, cand = dfn.qne_candidates(jax.random.PRNGKey(0), a_t, ab, 64)
    qne, _ = dfn.qne_target(jax.random.normal(jax.random.PRNGKey(1), cand.shape[:-1]), eps_k, 0.1)
    np.testing.assert_allclose(dfn.clip_target_to_box(qne, a_t, ab), qne, rtol=1e-4, atol=1e-4)


@pytest.mark.slow  # ~11 s on 2 cores: beyond the fast tier's budget
def test_a_clipped_gradient_target_stays_on_the_noise_scale():
    """iDEM's target scales with grad Q / alpha; clipped, the implied mean of every target lies in the box, so that
    |eps*| <= (|a_t| + sqrt(ab)) / sqrt(1 - ab) per dimension."""
    from conftest import TINY_NETS
    from maxentdp.config import make_config
    from maxentdp.learner import Learner

    obs = jax.random.normal(jax.random.PRNGKey(0), (16, 3))
    act = jnp.tanh(jax.random.normal(jax.random.PRNGKey(1), (16, 2)))
    for clip in (False, True):
        cfg = make_config("paper", **TINY_NETS, env="Pendulum-v1", actor_target="idem", clip_target=clip)
        agent = Learner(cfg, 3, 2)
        st = agent.init(jax.random.PRNGKey(2))
        a_t, ab, _ = dfn.noise_actions(jax.random.PRNGKey(3), act)
        eps, _ = agent.policy.actor_target(st.critic_target, obs, a_t, ab, 1e-3, jax.random.PRNGKey(4), None)
        mean = (a_t - jnp.sqrt(1 - ab) * eps) / jnp.sqrt(ab)
        if clip:
            assert float(jnp.max(jnp.abs(mean))) <= 1.0 + 1e-4
        else:  # alpha = 1e-3 makes the unclipped target leave the box
            assert float(jnp.max(jnp.abs(mean))) > 1.5

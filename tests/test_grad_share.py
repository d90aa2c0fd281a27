"""``--grad-share`` (docs/algorithm.md §5): iDEM's gradient target blended with QNE's, against closed forms."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import tiny_pendulum_learner, two_mode_posterior_noise, two_mode_q
from maxentdp import diffusion as dfn
from maxentdp.config import ConfigError, make_config, validate

ALPHA, SIG = 0.3, 0.1
MODES = jnp.array([[0.5, 0.4], [-0.5, -0.4]])  # the two-mode policy of tests/test_diffusion.py's QNE check


def two_mode_targets(t, K=20000, B=64):
    """QNE's and iDEM's targets from the same K candidates at noise level t, and the exact posterior noise."""
    ab = dfn.alpha_bar(jnp.full((B, 1), t))
    k0, k1, k2, k3 = jax.random.split(jax.random.PRNGKey(int(t * 100) + 3), 4)
    a0 = MODES[jax.random.bernoulli(k0, 0.5, (B,)).astype(jnp.int32)] + SIG * jax.random.normal(k1, (B, 2))
    a_t = jnp.sqrt(ab) * a0 + jnp.sqrt(1 - ab) * jax.random.normal(k2, (B, 2))
    eps_k, cand = dfn.qne_candidates(k3, a_t, ab, K)
    qne, w = dfn.qne_target(two_mode_q(cand, MODES, SIG, ALPHA), eps_k, ALPHA)
    grad = jax.grad(lambda a: two_mode_q(a, MODES, SIG, ALPHA).sum())(cand)
    return qne, dfn.idem_target(grad, w, ab, ALPHA), two_mode_posterior_noise(a_t, ab, MODES, SIG)[0]


def target(**options):
    """The policy's actor target eps* of a tiny Pendulum learner with ``options``, on fixed noised actions and keys."""
    agent, st, obs, k = tiny_pendulum_learner(**options)
    act = jnp.tanh(jax.random.normal(jax.random.PRNGKey(1), (obs.shape[0], agent.act_dim)))
    a_t, ab, _ = dfn.noise_actions(jax.random.PRNGKey(3), act)
    return agent.policy.actor_target(st.critic_target, obs, a_t, ab, 0.05, jax.random.PRNGKey(4), None)[0]


def errors(est, exact):
    err = np.abs(np.asarray(est - exact))
    return float(np.median(err)), float(np.mean(err))


@pytest.mark.parametrize("t", [0.02, 0.05, 0.1])
def test_idem_and_its_blend_with_qne_match_the_exact_posterior_noise_of_a_two_mode_policy(t):
    qne, idem, exact = two_mode_targets(t)
    signal = dfn.blend_targets(qne, idem, dfn.alpha_bar(jnp.full((qne.shape[0], 1), t)))  # --grad-share-schedule
    for est in (qne, idem, dfn.blend_targets(qne, idem, 0.5), dfn.blend_targets(qne, idem, 0.25), signal):
        median, mean = errors(est, exact)
        assert median < 0.03 and mean < 0.06, (median, mean)
    # the blend is the convex combination, by hand
    np.testing.assert_allclose(dfn.blend_targets(qne, idem, 0.25), 0.75 * qne + 0.25 * idem, rtol=1e-6)


def test_idem_s_error_grows_with_the_noise_level_and_the_blend_halves_it():
    """iDEM's summands are the Boltzmann score (about 1/sig per dimension near a mode) times sqrt(1 - ab)/sqrt(ab):
    at t = 0.3 and K = 20,000 its Monte-Carlo error is several times QNE's, whose summands are the noises
    themselves; a blend with share s carries about s of it."""
    qne, idem, exact = two_mode_targets(0.3)
    e_qne, e_idem, e_half = (errors(x, exact)[0] for x in (qne, idem, dfn.blend_targets(qne, idem, 0.5)))
    assert e_idem > 3 * e_qne, (e_idem, e_qne)
    assert e_half < 0.7 * e_idem, (e_half, e_idem)


def test_the_policy_blends_the_two_targets_of_the_same_candidates():
    """Through the policy's actor target, with the same keys: --grad-share s gives (1 - s) QNE + s iDEM, each as its
    own --actor-target computes it; --grad-share 1 is iDEM itself."""

    qne, idem = target(actor_target="qne"), target(actor_target="idem")
    assert float(jnp.max(jnp.abs(qne - idem))) > 1e-3  # the two targets differ, so the blend is a real test
    np.testing.assert_array_equal(target(actor_target="idem", grad_share=1.0), idem)
    blend = target(actor_target="idem", grad_share=0.3)
    np.testing.assert_allclose(blend, 0.7 * qne + 0.3 * idem, rtol=1e-5, atol=1e-6)
    # --grad-share-schedule signal: the share of each sample is s * alpha_bar_t of its own noise level
    ab = np.asarray(dfn.noise_actions(jax.random.PRNGKey(3), jnp.zeros((qne.shape[0], 1)))[1])
    assert ab.min() < 0.2 and ab.max() > 0.8  # noise levels on both sides, so the schedule is tested
    signal = target(actor_target="idem", grad_share=0.6, grad_share_schedule="signal")
    np.testing.assert_allclose(signal, (1 - 0.6 * ab) * qne + 0.6 * ab * idem, rtol=1e-5, atol=1e-6)


def test_grad_share_is_a_share():
    validate(make_config("lite", actor_target="idem", grad_share=0.5))
    validate(make_config("lite", actor_target="idem", grad_share=0.0))
    with pytest.raises(ConfigError, match="grad-share"):
        validate(make_config("lite", actor_target="idem", grad_share=1.5))


def test_bound_target_by_hand():
    """--grad-bound c: eps*_QNE + clip(eps*_grad - eps*_QNE, -c, c), one number at a time."""
    qne = jnp.array([[0.5, -1.0, 0.0]])
    grad = jnp.array([[3.0, -1.2, -0.7]])
    np.testing.assert_allclose(dfn.bound_target(qne, grad, 0.5), [[1.0, -1.2, -0.5]], rtol=1e-6)
    np.testing.assert_allclose(dfn.bound_target(qne, grad, 10.0), grad, rtol=1e-6)


@pytest.mark.parametrize("t", [0.02, 0.05, 0.1])
def test_the_bounded_target_keeps_idem_s_accuracy_where_the_two_agree(t):
    """Both targets estimate the same posterior noise, so where they agree within c the bound changes nothing:
    the bounded target is as close to the exact posterior noise of the two-mode policy as iDEM's."""
    qne, idem, exact = two_mode_targets(t)
    bounded = dfn.bound_target(qne, idem, 0.5)
    median, mean = errors(bounded, exact)
    assert median < 0.03 and mean < 0.06, (median, mean)


def test_the_bound_cuts_idem_s_error_at_high_noise():
    """At t = 0.3 iDEM's Monte-Carlo error is several times QNE's; held within 0.05 of QNE's target its error
    is at most QNE's plus the bound, and below iDEM's own."""
    qne, idem, exact = two_mode_targets(0.3)
    e_qne, e_idem = errors(qne, exact)[1], errors(idem, exact)[1]
    e_bound = errors(dfn.bound_target(qne, idem, 0.05), exact)[1]
    assert e_bound <= e_qne + 0.05 + 1e-6 and e_bound < e_idem, (e_bound, e_qne, e_idem)


def test_the_policy_bounds_the_gradient_target_around_qne_s():
    """Through the policy's actor target, with the same keys: --grad-bound c gives QNE's target plus iDEM's
    difference from it clipped to +-c per dimension; a bound no difference reaches gives iDEM itself."""

    qne, idem = target(actor_target="qne"), target(actor_target="idem")
    c = 0.5 * float(jnp.max(jnp.abs(idem - qne)))  # half the largest difference: some entries are clipped
    assert c > 1e-3
    bounded = target(actor_target="idem", grad_bound=c)
    np.testing.assert_allclose(bounded, qne + jnp.clip(idem - qne, -c, c), rtol=1e-5, atol=1e-6)
    assert float(jnp.max(jnp.abs(bounded - qne))) <= c * (1 + 1e-5)
    np.testing.assert_allclose(target(actor_target="idem", grad_bound=1e6), idem, rtol=1e-6, atol=1e-7)
    # with a share, the bound applies to the blend
    blend = target(actor_target="idem", grad_share=0.3)
    np.testing.assert_allclose(
        target(actor_target="idem", grad_share=0.3, grad_bound=c),
        qne + jnp.clip(blend - qne, -c, c),
        rtol=1e-5,
        atol=1e-6,
    )


def test_grad_bound_is_positive():
    validate(make_config("lite", actor_target="idem", grad_bound=1.0))
    for bad in (0.0, -1.0):
        with pytest.raises(ConfigError, match="grad-bound"):
            validate(make_config("lite", actor_target="idem", grad_bound=bad))

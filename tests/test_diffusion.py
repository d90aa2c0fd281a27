"""The diffusion mathematics against hand computations and closed forms (docs/algorithm.md §1, §3, §5, §6)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import two_mode_posterior_noise, two_mode_q
from maxentdp import diffusion as dfn

# Eq. 7 compiled as one program, as training runs it: op by op, most of these tests' time went into compiling each
# primitive for each shape (the numbers agree to float rounding).
log_prob = jax.jit(dfn.log_prob, static_argnums=(0, 3, 4, 5), static_argnames="map_steps")

# ---------------------------------------------------------------------------------------------
# Closed forms: a Gaussian policy N(mu, sig^2 I) well inside the box. Its noisy marginals
# are N(sqrt(ab) mu, (ab sig^2 + 1 - ab) I), so the optimal noise prediction is
# E[eps | a_t] = sqrt(1 - ab) (a_t - sqrt(ab) mu) / (ab sig^2 + 1 - ab).
# ---------------------------------------------------------------------------------------------


def gauss_eps(mu, sig):
    def eps_fn(a_t, logsnr):
        ab = jax.nn.sigmoid(logsnr)[..., None]
        return jnp.sqrt(1 - ab) * (a_t - jnp.sqrt(ab) * mu) / (ab * sig**2 + 1 - ab)

    return eps_fn


def gauss_logpdf(a, mu, sig):
    d = a.shape[-1]
    return -0.5 * d * np.log(2 * np.pi * sig**2) - np.sum((a - mu) ** 2, -1) / (2 * sig**2)


def policy_samples(mu, sig, n, key=1):
    z = jax.random.truncated_normal(jax.random.PRNGKey(key), -2.5, 2.5, (n, mu.shape[0]))
    return mu + sig * z


def test_schedule_hand_values():
    # cos((t+s)/(1+s) pi/2)^2 / cos(s/(1+s) pi/2)^2, evaluated by hand (python math) once.
    t = jnp.array([0.0, 1e-3, 0.25, 0.5, 0.9946])
    expect = [1.0, 0.9999587157751781, 0.8470121613269047, 0.4938435904406378, 7.082122865223444e-05]
    np.testing.assert_allclose(dfn.alpha_bar(t), expect, rtol=2e-5)
    np.testing.assert_allclose(
        dfn.logsnr_from_alpha_bar(dfn.alpha_bar(t[1:])),
        [10.094988811460121, 1.7113566202316002, -0.024626882811514254, -9.555280938750126],
        rtol=1e-3,
        atol=1e-3,
    )
    ab_prev, ab = dfn.sampler_grid(20)
    assert ab.shape == (20,) and ab_prev.shape == (20,)
    np.testing.assert_allclose(ab_prev[1:], ab[:-1])
    assert np.all(np.diff(np.asarray(ab)) < 0)  # noise grows along the grid
    np.testing.assert_allclose(ab_prev[0], 0.9999587157751781, rtol=1e-6)
    np.testing.assert_allclose(ab[-1], 7.082122865223444e-05, rtol=1e-3)


def test_sampler_shapes_clipping_determinism():
    # A predictor that pushes x0 far outside the box: every output must still be clipped to [-1, 1].
    def wild(x, i):
        return -5.0 * jnp.ones_like(x)

    key = jax.random.PRNGKey(3)
    a = dfn.ddpm_sample(wild, key, (7, 3), 20)
    assert a.shape == (7, 3)
    assert float(jnp.max(jnp.abs(a))) <= 1.0
    b = dfn.ddpm_sample(wild, key, (7, 3), 20)
    np.testing.assert_array_equal(a, b)
    c = dfn.ddpm_sample(lambda x, i: jnp.zeros_like(x), jax.random.PRNGKey(4), (7, 3), 20)
    assert not np.allclose(a, c)
    jitted = jax.jit(lambda k: dfn.ddpm_sample(wild, k, (7, 3), 20))(key)
    np.testing.assert_allclose(a, jitted, atol=1e-6)


def test_sampler_draws_the_gaussian_policy():
    # With the exact predictor of N(mu, sig^2) the sampler's output has that mean and spread.
    mu, sig = jnp.array([0.3, -0.2]), 0.15

    def eps_fn(x, i):
        return gauss_eps(mu, sig)(x, dfn.sampler_logsnr(50)[i])

    a = dfn.ddpm_sample(eps_fn, jax.random.PRNGKey(0), (20000, 2), 50)
    np.testing.assert_allclose(a.mean(0), mu, atol=0.01)
    # DDPM with the "large" variance beta at T = 50 adds some spread; it must stay close.
    np.testing.assert_allclose(a.std(0), sig, rtol=0.2)


@pytest.mark.slow  # ~29 s on 2 cores: beyond the fast tier's budget
@pytest.mark.parametrize("sig,d", [(0.1, 2), (0.2, 1), (0.15, 3)])
def test_logprob_paper_rule_converges_as_T_grows(sig, d):
    mu = jnp.full((d,), 0.1)
    a = policy_samples(mu, sig, 256)
    true = gauss_logpdf(np.asarray(a), np.asarray(mu), sig).mean()
    bias = []
    for T in (20, 50, 200, 1000):
        est = log_prob(gauss_eps(mu, sig), jax.random.PRNGKey(0), a, 50, T, "paper")
        bias.append(abs(float(est.mean()) - true))
    assert bias[0] > 0.1  # the known bias of the one-end rule at T = 20 ...
    assert all(b1 > b2 for b1, b2 in zip(bias, bias[1:])), bias  # ... shrinks as T grows ...
    assert bias[-1] < 0.06, bias  # ... and the limit is right


@pytest.mark.parametrize("sig,d", [(0.1, 2), (0.2, 1), (0.15, 3), (0.1, 6)])
def test_logprob_midpoint_rule_is_accurate_at_T20(sig, d):
    mu = jnp.full((d,), -0.1)
    a = policy_samples(mu, sig, 256)
    true = gauss_logpdf(np.asarray(a), np.asarray(mu), sig).mean()
    mid = log_prob(gauss_eps(mu, sig), jax.random.PRNGKey(0), a, 50, 20, "midpoint").mean()
    paper = log_prob(gauss_eps(mu, sig), jax.random.PRNGKey(0), a, 50, 20, "paper").mean()
    assert abs(float(mid) - true) < 0.06 * d
    assert abs(float(mid) - true) < abs(float(paper) - true)


def test_logprob_narrow_policy_sigma_0p1_d2():
    # docs/algorithm.md §6: at T = 20, N = 50 the paper rule is off by over a nat, the midpoint rule is not.
    mu, sig = jnp.array([0.2, -0.1]), 0.1
    a = policy_samples(mu, sig, 512)
    true = gauss_logpdf(np.asarray(a), np.asarray(mu), sig).mean()
    paper = float(log_prob(gauss_eps(mu, sig), jax.random.PRNGKey(0), a, 50, 20, "paper").mean())
    mid = float(log_prob(gauss_eps(mu, sig), jax.random.PRNGKey(0), a, 50, 20, "midpoint").mean())
    assert true - paper > 0.5
    assert abs(mid - true) < 0.05


def test_logprob_monte_carlo_error_shrinks_with_N():
    mu, sig = jnp.array([0.0, 0.1]), 0.2
    a = policy_samples(mu, sig, 128)
    true = gauss_logpdf(np.asarray(a), np.asarray(mu), sig)
    errs = []
    for N in (4, 50, 400):
        est = np.asarray(log_prob(gauss_eps(mu, sig), jax.random.PRNGKey(5), a, N, 200, "midpoint"))
        errs.append(np.sqrt(np.mean((est - true) ** 2)))
    assert errs[0] > errs[1] > errs[2], errs
    assert errs[2] < 0.1


def truncated_normal_mean(lo, hi):
    """E[Z | lo < Z < hi] for Z ~ N(0, 1), accurate in float32 in either tail: reflected so that hi >= |lo|, then
    (phi(lo) - phi(hi)) / (Phi(hi) - Phi(lo)) directly when lo <= 0 and through Mills' ratio Q/phi (its continued
    fraction above 5) when the interval lies in the upper tail. (jax.scipy.special.erfcx would do, but JAX 0.10's
    float32 erfcx returns 0 on [9.19, 9.42].)"""
    from jax.scipy.special import ndtr

    def mills(x):  # Q(x) / phi(x), x >= 0
        t = jnp.maximum(x, 5.0)
        cf = t
        for k in range(40, 0, -1):
            cf = t + k / cf
        direct = ndtr(-x) * np.sqrt(2 * np.pi) * jnp.exp(0.5 * jnp.minimum(x, 5.0) ** 2)
        return jnp.where(x > 5.0, 1.0 / cf, direct)

    flip = lo + hi < 0
    L, U = jnp.where(flip, -hi, lo), jnp.where(flip, -lo, hi)
    D = jnp.exp(-0.5 * (U - L) * (U + L))  # phi(U) / phi(L), in (0, 1]
    Ln = jnp.minimum(L, 0.0)
    body = jnp.exp(-0.5 * Ln**2) / np.sqrt(2 * np.pi) * (1 - D) / (ndtr(U) - ndtr(Ln))
    tail = (1 - D) / (mills(jnp.maximum(L, 0.0)) - mills(U) * D)
    m = jnp.where(L > 0, tail, body)
    return jnp.where(flip, -m, m)


def uniform_eps(a_t, logsnr):
    """The optimal noise prediction E[eps | a_t] for a_0 uniform on [-1, 1]^d. Given a_t, a_0 uniform makes eps a
    standard normal restricted to the noises that put a_0 = (a_t - sqrt(1-ab) eps) / sqrt(ab) in the box, i.e.
    truncated to [(a_t - sqrt(ab)) / sqrt(1-ab), (a_t + sqrt(ab)) / sqrt(1-ab)] per coordinate; this is its mean."""
    ab = jax.nn.sigmoid(logsnr)[..., None]
    s1 = jnp.sqrt(1 - ab)
    return truncated_normal_mean((a_t - jnp.sqrt(ab)) / s1, (a_t + jnp.sqrt(ab)) / s1)


@pytest.mark.slow  # ~11 s on 2 cores: beyond the fast tier's budget
def test_uniform_noise_prediction_is_the_truncated_normal_mean():
    # the closed-form predictor of the next test against scipy (float64), at every noise level of the estimator
    from scipy import stats

    a_t = np.random.default_rng(0).normal(size=(4000, 1)).astype(np.float32) * 3
    for lsnr in (-9.56, -3.0, 0.0, 3.0, 6.0, 10.09):
        ab = float(jax.nn.sigmoid(jnp.float32(lsnr)))
        lo, hi = (a_t - np.sqrt(ab)) / np.sqrt(1 - ab), (a_t + np.sqrt(ab)) / np.sqrt(1 - ab)
        ref = stats.truncnorm(lo.astype(np.float64), hi.astype(np.float64)).mean()
        got = np.asarray(jax.jit(uniform_eps)(jnp.asarray(a_t), jnp.float32(lsnr)))
        np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-4, err_msg=f"log-SNR {lsnr}")


@pytest.mark.slow  # ~25 s on 2 cores: beyond the fast tier's budget
@pytest.mark.parametrize("d", [1, 3])
def test_logprob_shapes_and_uniform_limit(d):
    # With the exact noise prediction of the uniform policy on [-1, 1]^d, Eq. 7 must give its log density,
    # -d log 2, at every action (the identity of docs/algorithm.md §6 holds pointwise), over leading batch axes.
    true = -d * np.log(2.0)
    a = jax.random.uniform(jax.random.PRNGKey(1), (4, 64, d), minval=-0.9, maxval=0.9)
    mid = log_prob(uniform_eps, jax.random.PRNGKey(0), a, 50, 20, "midpoint")
    assert mid.shape == (4, 64)
    assert abs(float(mid.mean()) - true) < 0.03 * d
    paper = log_prob(uniform_eps, jax.random.PRNGKey(0), a, 50, 200, "paper")  # its bias: 0.007 (d=1)
    assert paper.shape == (4, 64)
    assert abs(float(paper.mean()) - true) < 0.02 * d
    # each action's own estimate, with more noise samples: only Monte Carlo noise is left around -d log 2
    each = np.asarray(log_prob(uniform_eps, jax.random.PRNGKey(2), a[0, :32], 1000, 50, "midpoint"))
    assert each.shape == (32,)
    assert np.sqrt(np.mean((each - true) ** 2)) < 0.05 * d, each - true
    # a predictor of another density gives another number (the zero prediction: a flat density on all of R^d)
    zero = log_prob(lambda x, l: jnp.zeros_like(x), jax.random.PRNGKey(0), a, 50, 20, "midpoint")
    assert float(zero.mean()) - true < -0.3 * d


@pytest.mark.slow  # ~12 s on 2 cores: beyond the fast tier's budget
@pytest.mark.parametrize("t", [0.05, 0.3, 0.6, 0.9])
def test_qne_matches_the_boltzmann_noise(t):
    # Q(a) = -alpha ||a - c||^2 / (2 sig^2): the Boltzmann policy exp(Q/alpha) is N(c, sig^2), well inside
    # the box, and the exact target noise is E[eps | a_t] under that policy.
    alpha, sig, c = 0.3, 0.1, jnp.array([0.25, -0.3])
    B, K = 64, 20000
    ab = dfn.alpha_bar(jnp.full((B, 1), t))
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(int(t * 100)), 3)
    a0 = c + sig * jax.random.normal(k1, (B, 2))
    a_t = jnp.sqrt(ab) * a0 + jnp.sqrt(1 - ab) * jax.random.normal(k2, (B, 2))
    eps_k, cand = dfn.qne_candidates(k3, a_t, ab, K)
    assert cand.shape == (B, K, 2) and float(jnp.max(jnp.abs(cand))) <= 1.0
    q = -alpha * jnp.sum((cand - c) ** 2, -1) / (2 * sig**2)
    est, w = dfn.qne_target(q, eps_k, alpha)
    exact = jnp.sqrt(1 - ab) * (a_t - jnp.sqrt(ab) * c) / (ab * sig**2 + 1 - ab)
    np.testing.assert_allclose(w.sum(-1), 1.0, rtol=1e-5)
    err = np.abs(np.asarray(est - exact))
    assert np.median(err) < 0.03, np.median(err)
    assert np.mean(err) < 0.06


@pytest.mark.parametrize("t", [0.05, 0.3, 0.6, 0.9])
def test_qne_matches_the_exact_posterior_noise_of_a_two_mode_policy(t):
    """Q / alpha = log(N(a; c1, sig^2 I) + N(a; c2, sig^2 I)): the Boltzmann policy is an even two-mode mixture,
    and the exact target noise is E[eps | a_t] = sum_i r_i(a_t) sqrt(1-ab) (a_t - sqrt(ab) c_i) / (ab sig^2 + 1 - ab)
    with the posterior responsibilities r_i(a_t) proportional to N(a_t; sqrt(ab) c_i, (ab sig^2 + 1 - ab) I)."""
    alpha, sig = 0.3, 0.1
    c = jnp.array([[0.5, 0.4], [-0.5, -0.4]])
    B, K = 64, 20000
    ab = dfn.alpha_bar(jnp.full((B, 1), t))
    k0, k1, k2, k3 = jax.random.split(jax.random.PRNGKey(int(t * 100) + 7), 4)
    mode = jax.random.bernoulli(k0, 0.5, (B,)).astype(jnp.int32)
    a0 = c[mode] + sig * jax.random.normal(k1, (B, 2))
    a_t = jnp.sqrt(ab) * a0 + jnp.sqrt(1 - ab) * jax.random.normal(k2, (B, 2))
    eps_k, cand = dfn.qne_candidates(k3, a_t, ab, K)
    est, _ = dfn.qne_target(two_mode_q(cand, c, sig, alpha), eps_k, alpha)
    exact, r, per_mode = two_mode_posterior_noise(a_t, ab, c, sig)
    err = np.abs(np.asarray(est - exact))
    assert np.median(err) < 0.03, np.median(err)
    assert np.mean(err) < 0.06
    # both modes matter: at the noisier levels some states are explained by both (0.1 < r < 0.9) ...
    if t >= 0.6:
        assert float(jnp.mean((r[:, 0] > 0.1) & (r[:, 0] < 0.9))) > 0.1
    # ... and a one-mode answer (the nearer mode's noise alone) is measurably worse there
    nearest = per_mode[jnp.arange(B), jnp.argmax(r, axis=-1)]
    if t >= 0.6:
        assert np.mean(np.abs(np.asarray(nearest - exact))) > 2 * np.mean(err)


def test_qne_candidates_are_truncated_to_the_box():
    a_t = jnp.array([[3.0, -3.0], [0.0, 0.5]])
    ab = dfn.alpha_bar(jnp.array([[0.9], [0.2]]))
    eps_k, cand = dfn.qne_candidates(jax.random.PRNGKey(0), a_t, ab, 1000)
    assert bool(jnp.all(jnp.isfinite(eps_k)))
    # a_0^k = (a_t + sqrt(1-ab) eps^k)/sqrt(ab) lies in the box without clipping (truncation did it).
    raw = (a_t[:, None, :] + jnp.sqrt(1 - ab)[:, None, :] * eps_k) / jnp.sqrt(ab)[:, None, :]
    assert float(jnp.max(jnp.abs(raw))) <= 1.0 + 1e-3
    np.testing.assert_allclose(raw, cand, atol=1e-3)


def test_qne_sign_convention():
    # One candidate with all the weight: eps* = -eps^k, the noise that carries a_0^k to a_t.
    eps_k = jnp.array([[[0.5, -1.0], [2.0, 2.0]]])
    q = jnp.array([[10.0, -10.0]])
    est, _ = dfn.qne_target(q, eps_k, 0.01)
    np.testing.assert_allclose(est, [[-0.5, 1.0]], atol=1e-6)

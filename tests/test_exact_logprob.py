"""The deterministic samplers' exact log-density (``--sampler ddim|heun --logprob-rule exact``) against closed forms."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import TINY_NETS, tiny_pendulum_learner
from maxentdp import diffusion as dfn
from maxentdp import rng
from maxentdp.config import ConfigError, make_config, validate
from maxentdp.learner import Learner

MU = np.array([0.2, -0.2])
SIGMA = np.array([0.15, 0.2])


def gaussian_eps(T):
    """The exact denoiser of N(MU, diag SIGMA^2): E[eps | x_t] = sqrt(1-ab) (x - sqrt(ab) MU) / (ab SIGMA^2 + 1-ab)."""
    ab = dfn.sampler_grid(T)[1]

    def eps(x, i):
        a = ab[i]
        return jnp.sqrt(1 - a) * (x - jnp.sqrt(a) * MU) / (a * SIGMA**2 + 1 - a)

    return eps


def test_gaussian_policy_with_its_exact_denoiser_has_the_true_entropy():
    """At T = 100 steps DDIM's output is within 0.1 nats of the Gaussian (measured: 0.07 nats narrower; at T = 20,
    0.36 nats narrower -- DDIM is a first-order solver, docs/algorithm.md §6b). The density stays exact for the
    sampler's own output at any T (next test)."""
    T = 100
    a, logp, clipped = dfn.ddim_sample(gaussian_eps(T), jax.random.PRNGKey(0), (4000, 2), T)
    true_entropy = float(np.sum(0.5 * np.log(2 * math.pi * math.e * SIGMA**2)))
    assert float(clipped.mean()) < 0.005  # 4 standard deviations inside the bounds
    assert float(-logp.mean()) == pytest.approx(true_entropy, abs=0.1)
    np.testing.assert_allclose(np.asarray(a).mean(0), MU, atol=0.02)
    np.testing.assert_allclose(np.asarray(a).std(0), SIGMA, rtol=0.06)


def test_exact_density_is_the_density_of_the_linear_map_it_computes():
    """With a linear denoiser every DDIM step is x -> A_i x + c_i, so the output is N(c, A^2) exactly: the
    returned log pi must be that Gaussian's log-density at each returned sample (computed here in float64)."""
    T = 12
    ab_prev, ab = (np.asarray(v, np.float64) for v in dfn.sampler_grid(T))
    A, c = np.ones(2), np.zeros(2)
    for i in range(T - 1, -1, -1):
        a, ap = ab[i], ab_prev[i]
        k = np.sqrt(1 - a) / (a * SIGMA**2 + 1 - a)  # eps = k (x - sqrt(a) MU)
        slope = np.sqrt(ap) * (1 - np.sqrt(1 - a) * k) / np.sqrt(a) + np.sqrt(1 - ap) * k
        shift = (np.sqrt(ap) * np.sqrt(1 - a) / np.sqrt(a) - np.sqrt(1 - ap)) * k * np.sqrt(a) * MU
        A, c = slope * A, slope * c + shift
    a, logp, _ = dfn.ddim_sample(gaussian_eps(T), jax.random.PRNGKey(1), (50, 2), T)
    x = np.asarray(a, np.float64)
    want = np.sum(-0.5 * ((x - c) / A) ** 2 - np.log(np.abs(A)) - 0.5 * math.log(2 * math.pi), axis=-1)
    np.testing.assert_allclose(np.asarray(logp), want, rtol=1e-4, atol=1e-3)


@pytest.mark.slow  # ~15 s on 2 cores: beyond the fast tier's budget
def test_exact_density_equals_the_jacobian_of_the_whole_sampler_for_a_nonlinear_network():
    """For a nonlinear noise network the step-by-step change of variables equals log N(z) - log|det dA/dz| of the
    whole map z -> a, differentiated at once (an independent computation of the same quantity)."""
    d, T = 3, 6
    w1 = jax.random.normal(jax.random.PRNGKey(2), (d + 1, 16)) * 0.7
    w2 = jax.random.normal(jax.random.PRNGKey(3), (16, d)) * 0.3
    lsnr = dfn.sampler_logsnr(T)

    def eps(x, i):
        h = jnp.tanh(jnp.concatenate([x, jnp.broadcast_to(lsnr[i] / 10, x.shape[:-1] + (1,))], -1) @ w1)
        return h @ w2 + 0.5 * x

    key = jax.random.PRNGKey(4)
    a, logp, clipped = dfn.ddim_sample(eps, key, (5, d), T)

    def whole(z1):  # one state's map z -> unclipped output, by the same steps without Jacobians
        ab_prev, ab = dfn.sampler_grid(T)
        x = z1
        for i in range(T - 1, -1, -1):
            e = eps(x[None], i)[0]
            x = jnp.sqrt(ab_prev[i]) * (x - jnp.sqrt(1 - ab[i]) * e) / jnp.sqrt(ab[i]) + jnp.sqrt(1 - ab_prev[i]) * e
        return x

    z = rng.normal(key, (5, d))  # the sampler's starting noise, redrawn from the same key
    outs = jax.vmap(whole)(z)
    np.testing.assert_allclose(np.asarray(jnp.clip(outs, -1, 1)), np.asarray(a), rtol=1e-5, atol=1e-5)
    ref = jax.vmap(
        lambda z1: -0.5 * z1 @ z1 - 0.5 * d * math.log(2 * math.pi) - jnp.linalg.slogdet(jax.jacfwd(whole)(z1))[1]
    )(z)
    np.testing.assert_allclose(np.asarray(logp), np.asarray(ref), rtol=1e-4, atol=1e-4)
    assert clipped.shape == (5,)


def gaussian_eps_levels(T):
    """The same exact denoiser, indexed by the sampler's levels (``diffusion.heun_sample``)."""
    levels = dfn.sampler_levels(T)

    def eps(x, j):
        a = levels[j]
        return jnp.sqrt(1 - a) * (x - jnp.sqrt(a) * MU) / (a * SIGMA**2 + 1 - a)

    return eps


def test_the_second_order_sampler_has_the_true_entropy_at_twenty_steps():
    """Heun's method at the policy's T = 20: within 0.1 nats of the Gaussian's entropy (measured: 0.06 nats wider),
    where DDIM at the same T is 0.36 nats narrower; the sample moments follow."""
    T = 20
    true_entropy = float(np.sum(0.5 * np.log(2 * math.pi * math.e * SIGMA**2)))
    a, logp, clipped = dfn.heun_sample(gaussian_eps_levels(T), jax.random.PRNGKey(0), (4000, 2), T)
    assert float(clipped.mean()) < 0.005
    assert float(-logp.mean()) == pytest.approx(true_entropy, abs=0.1)
    np.testing.assert_allclose(np.asarray(a).mean(0), MU, atol=0.02)
    np.testing.assert_allclose(np.asarray(a).std(0), SIGMA, rtol=0.06)
    _, logp_ddim, _ = dfn.ddim_sample(gaussian_eps(T), jax.random.PRNGKey(0), (4000, 2), T)
    assert true_entropy - float(-logp_ddim.mean()) > 0.3  # the first-order sampler's error at this T


def test_the_second_order_density_is_the_density_of_the_linear_map_it_computes():
    """With a linear denoiser each Heun step is affine too: the output is N(c, A^2), computed here in float64 from
    the step's own formula, and the returned log pi is that density at every returned sample."""
    T = 8
    levels = np.asarray(dfn.sampler_levels(T), np.float64)
    A, c = np.ones(2), np.zeros(2)

    def ddim_affine(x_slope, x_shift, a, ap, e_slope, e_shift):  # y = ddim(x, e) with x, e affine in the input
        ky = np.sqrt(ap) / np.sqrt(a)
        ke = np.sqrt(1 - ap) - ky * np.sqrt(1 - a)
        return ky * x_slope + ke * e_slope, ky * x_shift + ke * e_shift

    for i in range(T - 1, -1, -1):
        a, ap = levels[i + 1], levels[i]

        def eps_affine(slope, shift, lv):  # eps = k (x - sqrt(lv) MU), x = slope z + shift
            k = np.sqrt(1 - lv) / (lv * SIGMA**2 + 1 - lv)
            return k * slope, k * (shift - np.sqrt(lv) * MU)

        e1 = eps_affine(A, c, a)
        y = ddim_affine(A, c, a, ap, *e1)
        e2 = eps_affine(*y, ap)
        A, c = ddim_affine(A, c, a, ap, 0.5 * (e1[0] + e2[0]), 0.5 * (e1[1] + e2[1]))
    a, logp, _ = dfn.heun_sample(gaussian_eps_levels(T), jax.random.PRNGKey(1), (50, 2), T)
    x = np.asarray(a, np.float64)
    want = np.sum(-0.5 * ((x - c) / A) ** 2 - np.log(np.abs(A)) - 0.5 * math.log(2 * math.pi), axis=-1)
    np.testing.assert_allclose(np.asarray(logp), want, rtol=1e-4, atol=1e-3)


def gaussian_eps_grid(T, spacing):
    """The exact denoiser of N(MU, diag SIGMA^2) at grid step i of ``spacing``'s grid (level i + 1)."""
    ab = dfn.sampler_grid(T, spacing)[1]

    def eps(x, i):
        a = ab[i]
        return jnp.sqrt(1 - a) * (x - jnp.sqrt(a) * MU) / (a * SIGMA**2 + 1 - a)

    return eps


def test_the_t_grid_is_the_paper_grid_and_the_logsnr_grid_shares_its_ends_with_even_steps():
    """``sampler_levels(T, "t")`` is alpha_bar on linspace(1e-3, T_end) exactly (the paper's grid, bit for bit); the
    log-SNR grid has the same two end levels and equal log-SNR steps between them."""
    T = 10
    t_grid = dfn.alpha_bar(jnp.linspace(dfn.T_MIN, dfn.T_END, T + 1))
    np.testing.assert_array_equal(np.asarray(dfn.sampler_levels(T, "t")), np.asarray(t_grid))
    np.testing.assert_array_equal(np.asarray(dfn.sampler_grid(T)[1]), np.asarray(t_grid[1:]))
    lv = np.asarray(dfn.sampler_levels(T, "logsnr"), np.float64)
    np.testing.assert_allclose(lv[[0, -1]], np.asarray(t_grid, np.float64)[[0, -1]], rtol=1e-4)  # float32 cos
    steps = np.diff(np.log(lv / (1 - lv)))
    np.testing.assert_allclose(steps, steps[0], rtol=1e-3)
    assert steps[0] < 0  # level 0 is the cleanest
    with pytest.raises(ValueError, match="spacing"):
        dfn.sampler_levels(T, "karras")


def test_the_multistep_sampler_has_the_true_entropy_at_ten_steps_on_the_logsnr_grid():
    """DPM-Solver++(2M) at T = 10 on the log-SNR grid with the exact denoiser of the Gaussian: within 0.1 nats of
    its entropy (measured: 0.06 nats wider), where DDIM on the same grid is 0.49 and on the t grid 0.76 nats
    narrower (DDIM is first order; docs/algorithm.md §6b); the sample moments follow."""
    T = 10
    true_entropy = float(np.sum(0.5 * np.log(2 * math.pi * math.e * SIGMA**2)))
    key, shape = jax.random.PRNGKey(0), (4000, 2)
    a, logp, clipped = dfn.dpm2m_sample(gaussian_eps_grid(T, "logsnr"), key, shape, T, spacing="logsnr")
    assert float(clipped.mean()) < 0.005
    assert float(-logp.mean()) == pytest.approx(true_entropy, abs=0.1)
    np.testing.assert_allclose(np.asarray(a).mean(0), MU, atol=0.02)
    np.testing.assert_allclose(np.asarray(a).std(0), SIGMA, rtol=0.06)
    for spacing, at_least in (("logsnr", 0.4), ("t", 0.6)):
        _, lp, _ = dfn.ddim_sample(gaussian_eps_grid(T, spacing), key, shape, T, spacing=spacing)
        assert true_entropy - float(-lp.mean()) > at_least


@pytest.mark.parametrize("spacing", ["t", "logsnr"])
def test_the_multistep_density_is_the_density_of_the_linear_map_it_computes(spacing):
    """With a linear denoiser D(x) = kD x + bD each DPM-Solver++(2M) step is affine in the starting noise, through x
    and the previous step's D alike: the output is N(c, A^2), computed here in float64 from the step's formula
    (Lu et al. 2022b, Algorithm 2), and the returned log pi is that density at every returned sample."""
    T = 8
    lv = np.asarray(dfn.sampler_levels(T, spacing), np.float64)
    m, sd = np.sqrt(lv), np.sqrt(1 - lv)
    lam = np.log(m / sd)
    x, prev, h_prev = (np.ones(2), np.zeros(2)), None, None  # (slope, shift) of x and of the previous D in z
    for i in range(T - 1, -1, -1):
        a = lv[i + 1]
        den = a * SIGMA**2 + 1 - a
        kd, bd = (1 - sd[i + 1] ** 2 / den) / m[i + 1], sd[i + 1] ** 2 * MU / den  # D = kd x + bd
        d_now = (kd * x[0], kd * x[1] + bd)
        h = lam[i] - lam[i + 1]
        if prev is None:
            D = d_now
        else:
            r = h_prev / h
            D = tuple((1 + 1 / (2 * r)) * u - 1 / (2 * r) * v for u, v in zip(d_now, prev))
        x = tuple(sd[i] / sd[i + 1] * u + m[i] * (1 - np.exp(-h)) * v for u, v in zip(x, D))
        prev, h_prev = d_now, h
    (A, c) = x
    a, logp, _ = dfn.dpm2m_sample(gaussian_eps_grid(T, spacing), jax.random.PRNGKey(1), (50, 2), T, spacing=spacing)
    y = np.asarray(a, np.float64)
    want = np.sum(-0.5 * ((y - c) / A) ** 2 - np.log(np.abs(A)) - 0.5 * math.log(2 * math.pi), axis=-1)
    np.testing.assert_allclose(np.asarray(logp), want, rtol=1e-4, atol=1e-3)


def test_the_multistep_density_equals_the_jacobian_of_the_whole_sampler_for_a_nonlinear_network():
    """For a nonlinear noise network the density carried through DPM-Solver++(2M)'s steps (whose Jacobians run
    through the previous step's prediction too) equals log N(z) - log|det dA/dz| of the whole map z -> a, written
    out here step by step and differentiated at once."""
    d, T = 3, 5
    w1 = jax.random.normal(jax.random.PRNGKey(2), (d + 1, 16)) * 0.7
    w2 = jax.random.normal(jax.random.PRNGKey(3), (16, d)) * 0.3
    lv = dfn.sampler_levels(T, "logsnr")
    lsnr = dfn.logsnr_from_alpha_bar(lv[1:])

    def eps(x, i):
        h = jnp.tanh(jnp.concatenate([x, jnp.broadcast_to(lsnr[i] / 10, x.shape[:-1] + (1,))], -1) @ w1)
        return h @ w2 + 0.5 * x

    key = jax.random.PRNGKey(4)
    a, logp, _ = dfn.dpm2m_sample(eps, key, (5, d), T, spacing="logsnr")
    m, sd = jnp.sqrt(lv), jnp.sqrt(1 - lv)
    lam = jnp.log(m / sd)

    def whole(z1):  # one state's map z -> unclipped output
        x, prev, h_prev = z1, None, None
        for i in range(T - 1, -1, -1):
            x0 = (x - sd[i + 1] * eps(x[None], i)[0]) / m[i + 1]
            h = lam[i] - lam[i + 1]
            D = x0 if prev is None else (1 + h / (2 * h_prev)) * x0 - h / (2 * h_prev) * prev
            x, prev, h_prev = sd[i] / sd[i + 1] * x + m[i] * (1 - jnp.exp(-h)) * D, x0, h
        return x

    z = rng.normal(key, (5, d))  # the sampler's starting noise, redrawn from the same key
    np.testing.assert_allclose(np.asarray(jnp.clip(jax.vmap(whole)(z), -1, 1)), np.asarray(a), rtol=1e-5, atol=1e-5)
    ref = jax.vmap(
        lambda z1: -0.5 * z1 @ z1 - 0.5 * d * math.log(2 * math.pi) - jnp.linalg.slogdet(jax.jacfwd(whole)(z1))[1]
    )(z)
    np.testing.assert_allclose(np.asarray(logp), np.asarray(ref), rtol=1e-4, atol=1e-4)


def test_exact_rule_needs_a_deterministic_sampler():
    with pytest.raises(ConfigError, match="logprob-rule"):
        validate(make_config("paper", logprob_rule="exact"))
    validate(make_config("paper", logprob_rule="exact", sampler="ddim"))
    validate(make_config("paper", logprob_rule="exact", sampler="heun"))
    validate(make_config("paper", logprob_rule="exact", sampler="dpm2m", sampler_spacing="logsnr"))


@pytest.mark.slow  # ~27 s on 2 cores: beyond the fast tier's budget
@pytest.mark.parametrize("sampler", ["ddim", "heun", "dpm2m"])
def test_learner_trains_with_the_exact_rule_and_samples_what_it_scores(sampler):
    agent, st, obs, k = tiny_pendulum_learner(sampler=sampler, logprob_rule="exact", sampler_spacing="logsnr")
    a, logp = agent.policy.sample_logp(st.actor, obs, k, k)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(agent.policy.sample(st.actor, obs, k)))
    assert logp.shape == (8,) and bool(jnp.all(jnp.isfinite(logp)))
    batch = {
        "obs": obs,
        "action": jnp.tanh(obs[:, :1]),
        "reward": obs[:, 0],
        "next_obs": obs[::-1],
        "terminated": jnp.zeros(8),
    }
    _, m = agent.update(st, batch)
    assert bool(m["ok"]) and float(m["train/logp_next"]) == pytest.approx(float(logp[::-1].mean()), abs=5.0)
    assert 0.0 <= float(m["train/clipped_next"]) <= 1.0


def test_the_clipped_share_is_read_off_the_actions_and_logged_with_the_exact_rule_only():
    """The learner's ``train/clipped_next`` counts the actions on the box's boundary: exactly the sampler's own
    record of the outputs it clipped (an unclipped output at exactly +-1 has probability 0)."""

    _, ab = dfn.sampler_grid(10)

    def eps_fn(x, i):  # the exact denoiser of N(0, 0.7^2 I): about 39 % of its samples leave the box [-1, 1]^3
        return jnp.sqrt(1 - ab[i]) * x / (ab[i] * 0.49 + 1 - ab[i])

    a, _, clipped = dfn.ddim_sample(eps_fn, jax.random.PRNGKey(3), (2000, 3), 10)
    on_edge = jnp.any(jnp.abs(a) >= 1.0, axis=-1)
    assert 0.05 < float(clipped.mean()) < 0.95
    np.testing.assert_array_equal(np.asarray(on_edge), np.asarray(clipped))
    names = {
        r: Learner(make_config("fast", **TINY_NETS, **o), 3, 1).metric_names
        for r, o in (("exact", dict(sampler="ddim", logprob_rule="exact")), ("midpoint", dict(sampler="ddim")))
    }
    assert "train/clipped_next" in names["exact"] and "train/clipped_next" not in names["midpoint"]

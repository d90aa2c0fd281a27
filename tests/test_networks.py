"""Networks: architecture of docs/algorithm.md §2 and §4, and every fast path equal to its reference."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from maxentdp import networks as nets


def test_mish_equals_reference_and_its_gradient():
    x = jnp.linspace(-100.0, 100.0, 40001)
    np.testing.assert_allclose(nets.mish(x), nets.mish_reference(x), atol=3e-6, rtol=1e-5)
    g = jax.vmap(jax.grad(nets.mish))(x)
    g_ref = jax.vmap(jax.grad(nets.mish_reference))(x)
    np.testing.assert_allclose(g, g_ref, atol=1e-5)
    assert bool(jnp.all(jnp.isfinite(g)))


def test_bounded_exp_against_float64_and_its_derivative():
    x = jnp.linspace(-80.0, 20.0, 400001)
    exact = np.exp(np.asarray(x, np.float64))
    rel = np.abs(np.asarray(nets.exp_bounded(x), np.float64) - exact) / exact
    assert rel.max() < 5e-7, rel.max()  # float32 eps is 1.2e-7; jnp.exp reaches ~8e-8 here
    np.testing.assert_allclose(jax.vmap(jax.grad(nets.exp_bounded))(x), nets.exp_bounded(x), rtol=0)


def test_noise_net_architecture():
    p = nets.noise_init(jax.random.PRNGKey(0), obs_dim=17, act_dim=6)
    assert p["fourier"].shape == (32, 1)
    assert abs(float(p["fourier"].std()) - 0.2) < 0.08
    assert [l["kernel"].shape for l in p["time"]] == [(64, 128), (128, 128)]
    assert [l["kernel"].shape for l in p["main"]] == [(6 + 17 + 128, 256), (256, 256), (256, 6)]
    # Xavier-uniform: bound sqrt(6 / (fan_in + fan_out)); zero biases.
    k = p["main"][1]["kernel"]
    assert float(jnp.max(jnp.abs(k))) <= np.sqrt(6 / 512) + 1e-6
    assert float(jnp.max(jnp.abs(p["main"][1]["bias"]))) == 0.0


@pytest.mark.slow  # ~11 s on 2 cores: beyond the fast tier's budget
def test_noise_factored_equals_reference():
    key = jax.random.PRNGKey(1)
    p = nets.noise_init(key, 5, 3, hidden=(64, 64), time_hidden=(32, 32), fourier=16)
    k1, k2, k3 = jax.random.split(key, 3)
    obs = jax.random.normal(k1, (4, 1, 5))
    a = jax.random.normal(k2, (4, 7, 3))
    ls = jax.random.normal(k3, (4, 7)) * 5
    ref = nets.noise_apply(p, obs, a, ls)
    fast = nets.noise_apply_factored(p, obs, a, ls)
    assert ref.shape == (4, 7, 3)
    np.testing.assert_allclose(fast, ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(jax.jit(nets.noise_apply_factored)(p, obs, a, ls), ref, rtol=1e-5, atol=1e-5)


def test_critic_ensemble_factored_equals_reference_and_members_differ():
    p = nets.critic_init(jax.random.PRNGKey(2), 5, obs_dim=4, act_dim=2, hidden=(32, 32))
    assert p[0]["kernel"].shape == (5, 6, 32) and p[-1]["kernel"].shape == (5, 32, 1)
    obs = jax.random.normal(jax.random.PRNGKey(3), (8, 4))
    act = jax.random.uniform(jax.random.PRNGKey(4), (8, 10, 2))
    ref = nets.critic_apply(p, obs[:, None, :], act)
    h = nets.critic_obs_features(p, obs)[:, :, None, :]
    fast = nets.critic_head(p, h, act)
    assert ref.shape == (5, 8, 10)
    np.testing.assert_allclose(fast, ref, rtol=1e-5, atol=1e-5)
    # The members one after the other (the CPU layout): the same numbers as the vmapped members.
    np.testing.assert_array_equal(
        jax.jit(nets.critic_head, static_argnums=3)(p, h, act, True),
        jax.jit(nets.critic_head, static_argnums=3)(p, h, act, False),
    )
    np.testing.assert_allclose(nets.critic_apply_factored(p, obs, act[:, 0]), ref[:, :, 0], rtol=1e-5, atol=1e-5)
    assert float(jnp.std(ref, axis=0).mean()) > 1e-3  # independently initialised members


def test_q_min_subset():
    qs = jnp.array([[1.0, 5.0], [2.0, 0.0], [3.0, 4.0]])
    np.testing.assert_array_equal(nets.q_min_subset(qs, jax.random.PRNGKey(0), 3), [1.0, 0.0])
    np.testing.assert_array_equal(nets.q_min_subset(qs[:2], jax.random.PRNGKey(0), 2), [1.0, 0.0])
    # A subset of 2 out of 3 is the min over two distinct members.
    pairs = {(1.0, 0.0), (1.0, 4.0), (2.0, 0.0)}
    seen = {tuple(np.asarray(nets.q_min_subset(qs, jax.random.PRNGKey(i), 2)).tolist()) for i in range(40)}
    assert seen <= pairs and len(seen) >= 2

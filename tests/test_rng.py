"""The classic-stream draws of maxentdp.rng: equal to jax.random's, and the right distributions."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from maxentdp import rng

KEY = jax.random.PRNGKey(42)
_classic = getattr(jax, "threefry_partitionable", None)
needs_flag = pytest.mark.skipif(_classic is None, reason="this JAX has no threefry_partitionable switch")


@needs_flag
@pytest.mark.parametrize("shape", [(7,), (3, 5, 2), (256, 20, 50, 6)])
def test_equals_jax_random_on_the_classic_stream(shape):
    lo = -0.5 - jax.random.uniform(jax.random.PRNGKey(1), shape[:-1] + (1,))
    hi = lo + 2.0 * jax.random.uniform(jax.random.PRNGKey(2), shape[:-1] + (1,))
    with _classic(False):
        ref = jax.jit(
            lambda k: (
                jax.random.bits(k, shape),
                jax.random.uniform(k, shape, minval=-2.0, maxval=3.0),
                jax.random.normal(k, shape),
                jax.random.truncated_normal(k, jnp.broadcast_to(lo, shape), jnp.broadcast_to(hi, shape), shape),
            )
        )(KEY)
    got = jax.jit(
        lambda k: (
            rng.bits(k, shape),
            rng.uniform(k, shape, -2.0, 3.0),
            rng.normal(k, shape),
            rng.truncated_normal(k, jnp.broadcast_to(lo, shape), jnp.broadcast_to(hi, shape), shape),
        )
    )(KEY)
    for name, r, g in zip(["bits", "uniform", "normal", "truncated_normal"], ref, got):
        assert r.dtype == g.dtype and r.shape == g.shape, name
        np.testing.assert_array_equal(np.asarray(r), np.asarray(g), err_msg=name)
    # Bounds passed unbroadcast (one error function per bound, not per draw): the same numbers up to
    # the last bit of the error function, which XLA evaluates on a different code path.
    unb = jax.jit(lambda k: rng.truncated_normal(k, lo, hi, shape))(KEY)
    np.testing.assert_allclose(unb, got[3], rtol=0, atol=1e-6)


def test_typed_keys_give_the_same_draws():
    typed = jax.random.wrap_key_data(KEY, impl="threefry2x32")
    np.testing.assert_array_equal(rng.normal(typed, (5, 3)), rng.normal(KEY, (5, 3)))


def test_distributions():
    # Whatever JAX's flags: the draws are N(0, 1), U(a, b) and the truncated normal (KS tests).
    n = 200_000
    x = np.asarray(rng.normal(KEY, (n,)))
    assert stats.kstest(x, "norm").pvalue > 1e-3
    u = np.asarray(rng.uniform(jax.random.PRNGKey(3), (n,), -2.0, 3.0))
    assert u.min() >= -2.0 and u.max() < 3.0
    assert stats.kstest(u, stats.uniform(-2.0, 5.0).cdf).pvalue > 1e-3
    t = np.asarray(rng.truncated_normal(jax.random.PRNGKey(4), -0.3, 1.7, (n,)))
    assert t.min() > -0.3 and t.max() < 1.7
    assert stats.kstest(t, stats.truncnorm(-0.3, 1.7).cdf).pvalue > 1e-3
    # Different keys, different draws; consecutive elements are not correlated.
    assert not np.array_equal(x[:100], np.asarray(rng.normal(jax.random.PRNGKey(43), (100,))))
    assert abs(np.corrcoef(x[:-1], x[1:])[0, 1]) < 0.01


def test_vmap_over_keys_matches_a_loop():
    keys = jax.random.split(KEY, 3)
    batched = jax.vmap(lambda k: rng.normal(k, (4, 6)))(keys)
    for i in range(3):
        np.testing.assert_array_equal(batched[i], rng.normal(keys[i], (4, 6)))

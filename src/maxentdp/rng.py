"""The update's bulk random draws, on the classic (flat-counter) Threefry stream.

An update at the paper configuration draws about 3 million numbers (the 256 x 20 x 50 x d noises of
the log-probability estimate, the 256 x 500 x d truncated-normal QNE candidates). JAX's default
Threefry stream (``jax_threefry_partitionable``, the default since JAX 0.5) hashes a 64-bit counter per
output element and keeps one word of the two the hash makes; that is what lets it shard, and on a CPU
it makes a normal draw of that size ~4x dearer than the classic stream, which hashes a flat counter
and keeps both words (measured in ``benchmarks/RESULTS.md``). These functions are
``jax.random.bits / uniform / normal / truncated_normal`` computed on the classic stream: the same
Threefry-2x32 hash of the same key (``jax.extend.random.threefry_2x32``), the same bit-to-float
conversion and the same inverse-CDF transforms, so each equals its ``jax.random`` namesake under
``jax.threefry_partitionable(False)`` bit for bit (``tests/test_rng.py``), whatever the global flag
says. Keys are raw ``uint32[2]`` keys (``jax.random.PRNGKey``) or typed threefry keys.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.extend.random import threefry_2x32

_SQRT2 = np.float32(np.sqrt(2.0))


def _key_data(key):
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        return jax.random.key_data(key)
    return key


def bits(key, shape) -> jax.Array:
    """uint32 random bits of ``shape``: Threefry-2x32 of the counter 0 .. n-1."""
    shape = tuple(shape)
    n = math.prod(shape)
    if n >= 2**32:
        raise ValueError(f"maxentdp.rng draws fewer than 2**32 numbers at once, not {n}")
    k = _key_data(key)
    return threefry_2x32((k[0], k[1]), lax.iota(np.uint32, n)).reshape(shape)


def uniform(key, shape, minval=0.0, maxval=1.0) -> jax.Array:
    """float32 uniform on [minval, maxval): 23 random mantissa bits, as ``jax.random.uniform``."""
    shape = tuple(shape)
    minval = jnp.asarray(minval, jnp.float32)
    maxval = jnp.asarray(maxval, jnp.float32)
    b = bits(key, shape)
    floats = lax.bitcast_convert_type((b >> np.uint32(9)) | np.uint32(0x3F800000), jnp.float32) - np.float32(1.0)
    return jnp.maximum(minval, floats * (maxval - minval) + minval)


def normal(key, shape) -> jax.Array:
    """Standard normal float32: sqrt(2) erfinv(u), u uniform on (-1, 1), as ``jax.random.normal``."""
    lo = np.nextafter(np.float32(-1.0), np.float32(0.0))
    return _SQRT2 * lax.erf_inv(uniform(key, shape, lo, np.float32(1.0)))


def truncated_normal(key, lower, upper, shape) -> jax.Array:
    """Standard normal truncated to (lower, upper), by inverse CDF, as ``jax.random.truncated_normal``.

    ``lower`` and ``upper`` broadcast against ``shape``; pass them unbroadcast (for instance one bound per
    state and action dimension for K candidates) and the two error functions run once per bound, not
    once per draw.
    """
    lower = jnp.asarray(lower, jnp.float32)
    upper = jnp.asarray(upper, jnp.float32)
    a = lax.erf(lower / _SQRT2)
    b = lax.erf(upper / _SQRT2)
    out = _SQRT2 * lax.erf_inv(uniform(key, shape, a, b))
    lo = lax.nextafter(lax.stop_gradient(lower), jnp.full_like(lower, np.inf))
    hi = lax.nextafter(lax.stop_gradient(upper), jnp.full_like(upper, -np.inf))
    return jnp.clip(out, lo, hi)

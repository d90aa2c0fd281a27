"""The diffusion mathematics, as pure functions (MaxEntDP, Dong et al. 2025; docs/algorithm.md §1, §3, §5, §6).

Nothing here knows about networks: a noise predictor is passed in as a function, so the same
code serves the real policy, the factored fast path and the closed-form test predictors. Noise
is drawn with :mod:`maxentdp.rng` (``jax.random``'s distributions on the cheaper classic Threefry
stream).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from maxentdp import rng

T_MIN = 1e-3
T_END = 0.9946
S = 0.008


def log_mean_coeff(t):
    """log m(t) of the cosine VP schedule (Nichol & Dhariwal 2021; docs/algorithm.md §1); alpha_bar(t) = m(t)^2."""
    return jnp.log(jnp.cos((t + S) / (1 + S) * math.pi / 2)) - math.log(math.cos(S / (1 + S) * math.pi / 2))


def alpha_bar(t):
    return jnp.exp(2.0 * log_mean_coeff(t))


def logsnr_from_alpha_bar(ab):
    """log-SNR = log(ab / (1 - ab)), so ab = sigmoid(log-SNR)."""
    return jnp.log(ab) - jnp.log1p(-ab)


def sampler_grid(T: int):
    """(alpha_bar_prev, alpha_bar) of steps i = 0..T-1 on ``t_i = linspace(1e-3, T_end, T+1)``."""
    t = jnp.linspace(T_MIN, T_END, T + 1)
    ab = alpha_bar(t)
    return ab[:-1], ab[1:]


def ddpm_sample(eps_fn, key, shape, T: int):
    """DDPM ancestral sampling with x0 clipping (Ho et al. 2020; docs/algorithm.md §3).

    ``eps_fn(a_t, i)`` predicts the noise at grid step ``i`` (an int32 tracer); ``shape`` is
    ``(..., d)``. Runs as one ``lax.scan`` from i = T-1 down to 0 and returns actions in [-1, 1].
    """
    ab_prev, ab = sampler_grid(T)
    k0, kz = jax.random.split(key)
    x = rng.normal(k0, shape)
    zs = rng.normal(kz, (T, *shape))

    def step(x, i):
        a, ap = ab[i], ab_prev[i]
        eps = eps_fn(x, i)
        x0 = jnp.clip((x - jnp.sqrt(1 - a) * eps) / jnp.sqrt(a), -1.0, 1.0)
        b = 1.0 - a / ap
        mean = jnp.sqrt(ap) * b / (1 - a) * x0 + jnp.sqrt(1 - b) * (1 - ap) / (1 - a) * x
        x = mean + jnp.where(i > 0, jnp.sqrt(b), 0.0) * zs[i]
        return x, None

    x, _ = jax.lax.scan(step, x, jnp.arange(T - 1, -1, -1))
    return jnp.clip(x, -1.0, 1.0)


def ddim_sample(eps_fn, key, shape, T: int, with_logp: bool = True):
    """Deterministic DDIM sampling and the exact log-density of its output (docs/algorithm.md §6b).

    DDIM with eta = 0 (Song, Meng and Ermon 2021, Eq. 12) on the sampler grid of :func:`ddpm_sample`:
    from x_T ~ N(0, I), step i maps x to ``sqrt(ab_prev) x0_hat + sqrt(1 - ab_prev) eps(x, i)`` with
    ``x0_hat = (x - sqrt(1 - ab) eps(x, i)) / sqrt(ab)`` (no clipping inside, so the map is smooth). The
    output's density follows from the change of variables through the T steps (Chen et al. 2018;
    Song et al. 2021 use its continuous limit for the probability-flow ODE):

        log pi(a) = log N(x_T; 0, I) - sum_i log |det d x_{i-1} / d x_i|,

    each Jacobian d x d from d forward-mode products of the step (d <= 17 for MuJoCo). Exact for the
    sampler's own samples, whatever the noise network; the returned actions are clipped to [-1, 1] and
    the density is that of the unclipped output (the fraction clipped is the third result).
    ``eps_fn(x, i)`` as in :func:`ddpm_sample`; shape ``(..., d)`` -> (a, log pi (...), clipped (...)).
    ``with_logp=False`` skips the Jacobians (log pi is then None).
    """
    ab_prev, ab = sampler_grid(T)
    d = shape[-1]
    x = rng.normal(key, shape)
    logp = jnp.sum(-0.5 * x * x, axis=-1) - 0.5 * d * math.log(2 * math.pi)
    basis = jnp.eye(d, dtype=x.dtype)

    def step(carry, i):
        x, logp = carry
        a, ap = ab[i], ab_prev[i]

        def f(x):
            eps = eps_fn(x, i)
            return jnp.sqrt(ap) * (x - jnp.sqrt(1 - a) * eps) / jnp.sqrt(a) + jnp.sqrt(1 - ap) * eps

        y = f(x)
        if not with_logp:
            return (y, logp), None
        # column k of every row's Jacobian: the step's directional derivative along e_k (rows are independent)
        cols = jax.vmap(lambda v: jax.jvp(f, (x,), (jnp.broadcast_to(v, x.shape),))[1])(basis)  # (d, ..., d)
        jac = jnp.moveaxis(cols, 0, -1)  # (..., d_out, d_in)
        return (y, logp - jnp.linalg.slogdet(jac)[1]), None

    (x, logp), _ = jax.lax.scan(step, (x, logp), jnp.arange(T - 1, -1, -1))
    clipped = jnp.any(jnp.abs(x) > 1.0, axis=-1)
    return jnp.clip(x, -1.0, 1.0), (logp if with_logp else None), clipped


def sampler_logsnr(T: int):
    """log-SNR at which :func:`ddpm_sample` evaluates step i (the ``alpha_bar`` end of the step)."""
    return logsnr_from_alpha_bar(sampler_grid(T)[1])


# --------------------------------------------------------------------------------------------
# Log-probability estimate (Dong et al. 2025; docs/algorithm.md §6)
# --------------------------------------------------------------------------------------------


def logprob_grid(T: int, rule: str = "paper"):
    """Evaluation points ``alpha_bar_i`` and quadrature weights ``w_i`` of the Eq. 7 sum.

    ``paper``: Dong et al.'s rule, step i of the sampler grid evaluated at its ``alpha_bar`` end with
    ``w_i = (ab_prev - ab) / (2 ab (1 - ab))`` (the log-SNR width of the step over 2, to first order).
    ``midpoint``: the same end points, an even log-SNR grid, each interval evaluated at its
    midpoint and weighted by half its log-SNR width (the integrand of Eq. 6 per unit log-SNR is
    ``(d*ab - E||eps - eps*||^2) / 2``).
    """
    if rule == "paper":
        ab_prev, ab = sampler_grid(T)
        return ab, (ab_prev - ab) / (2.0 * ab * (1.0 - ab))
    if rule == "midpoint":
        lo = logsnr_from_alpha_bar(alpha_bar(jnp.asarray(T_END)))
        hi = logsnr_from_alpha_bar(alpha_bar(jnp.asarray(T_MIN)))
        edges = jnp.linspace(lo, hi, T + 1)
        mid = 0.5 * (edges[1:] + edges[:-1])
        return jax.nn.sigmoid(mid), 0.5 * (edges[1:] - edges[:-1])
    raise ValueError(f"unknown log-probability rule {rule!r}")


def clipped_eps(a_t, eps_hat, ab):
    """The noise implied by the clipped x0 estimate: (a_t - sqrt(ab) clip(x0)) / sqrt(1 - ab)."""
    x0 = jnp.clip((a_t - jnp.sqrt(1 - ab) * eps_hat) / jnp.sqrt(ab), -1.0, 1.0)
    return (a_t - jnp.sqrt(ab) * x0) / jnp.sqrt(1 - ab)


def log_prob(eps_fn, key, a, N: int, T: int, rule: str = "paper", map_steps: bool = False):
    """Estimate log pi(a|s) by MaxEntDP's estimate (Dong et al. 2025; docs/algorithm.md §6).

    ``a`` is ``(..., d)``. The estimate is a sum over the T grid steps of ``logprob_grid``; step i
    draws its N noises ``eps ~ N(0, I)`` of shape ``(..., N, d)`` from ``fold_in(key, i)`` and calls
    ``eps_fn(a_t, logsnr)`` with that step's noisy actions ``a_t`` ``(..., N, d)`` and its log-SNR (a
    scalar). The steps run as one batch (``vmap``) or, with ``map_steps``, one after the other
    (``lax.map``: each step's activations stay in cache and no (..., T, N, d) array is ever made);
    the two give the same numbers. Returns ``(...)``.
    """
    d = a.shape[-1]
    ab, w = logprob_grid(T, rule)

    def step(i, abi, lsnr):
        eps = rng.normal(jax.random.fold_in(key, i), (*a.shape[:-1], N, d))
        a_t = jnp.sqrt(abi) * a[..., None, :] + jnp.sqrt(1 - abi) * eps  # (..., N, d)
        eps_t = clipped_eps(a_t, eps_fn(a_t, lsnr), abi)
        return jnp.mean(jnp.sum((eps - eps_t) ** 2, axis=-1), axis=-1)  # (...)

    xs = (jnp.arange(T), ab, logsnr_from_alpha_bar(ab))
    err = jax.lax.map(lambda x: step(*x), xs) if map_steps else jax.vmap(step)(*xs)  # (T, ...)
    err = jnp.moveaxis(err, 0, -1)  # (..., T)
    return -0.5 * d * math.log(2 * math.pi * math.e) + jnp.sum(w * (d * ab - err), axis=-1)


# --------------------------------------------------------------------------------------------
# Actor targets (QNE, Dong et al. 2025; QSM; iDEM: docs/algorithm.md §5)
# --------------------------------------------------------------------------------------------


def noise_actions(key, a):
    """Step 1 of QNE: t ~ U(1e-3, T_end), a_t = sqrt(ab) a + sqrt(1 - ab) eps. Returns (a_t, ab, eps)."""
    kt, ke = jax.random.split(key)
    t = rng.uniform(kt, (*a.shape[:-1], 1), T_MIN, T_END)
    ab = alpha_bar(t)
    eps = rng.normal(ke, a.shape)
    return jnp.sqrt(ab) * a + jnp.sqrt(1 - ab) * eps, ab, eps


def qne_candidates(key, a_t, ab, K: int):
    """Step 2 of QNE: K clean candidates around a_t with truncated-normal noise.

    ``a_0^k = (a_t + sqrt(1 - ab) eps^k) / sqrt(ab)`` with eps^k standard normal truncated so that
    a_0^k lies in [-1, 1]^d; where the truncated draw is not finite, a clipped standard normal.
    a_t (..., d), ab (..., 1) -> eps^k (..., K, d), a_0^k (..., K, d).
    """
    sab, s1ab = jnp.sqrt(ab)[..., None, :], jnp.sqrt(1 - ab)[..., None, :]
    x = a_t[..., None, :]
    lo = (-sab - x) / s1ab
    hi = (sab - x) / s1ab
    shape = (*a_t.shape[:-1], K, a_t.shape[-1])
    k1, k2 = jax.random.split(key)
    # Bounds go in unbroadcast, (..., 1, d): the error functions run once per state, not per candidate.
    eps_k = rng.truncated_normal(k1, lo, hi, shape)
    fallback = jnp.clip(rng.normal(k2, shape), lo, hi)
    eps_k = jnp.where(jnp.isfinite(eps_k), eps_k, fallback)
    a0 = jnp.clip((x + s1ab * eps_k) / sab, -1.0, 1.0)
    return eps_k, a0


def qne_target(q_values, eps_k, alpha):
    """Steps 3-4 of QNE (Dong et al. 2025; docs/algorithm.md §5): eps* = -sum_k softmax_k(Q_k / alpha) eps^k.

    q_values (..., K), eps_k (..., K, d) -> eps* (..., d), weights (..., K).
    """
    w = jax.nn.softmax(q_values / alpha, axis=-1)
    return -jnp.sum(w[..., None] * eps_k, axis=-2), w


def qsm_target(grad_q_at, ab, alpha):
    """Q-score matching: eps* = -sqrt(1 - ab) grad_a Q(s, a_t) / alpha."""
    return -jnp.sqrt(1 - ab) * grad_q_at / alpha


def idem_target(grad_q_k, w, ab, alpha):
    """iDEM: the softmax-weighted candidate gradients, eps* = -(sqrt(1-ab)/sqrt(ab)) sum_k w_k grad Q(a_0^k) / alpha."""
    score = jnp.sum(w[..., None] * grad_q_k, axis=-2) / alpha / jnp.sqrt(ab)
    return -jnp.sqrt(1 - ab) * score

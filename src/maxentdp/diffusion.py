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


SPACINGS = ("t", "logsnr")


def sampler_levels(T: int, spacing: str = "t"):
    """alpha_bar at the T + 1 levels of the sampler grid, from the cleanest (level 0, t = 1e-3) to the noisiest
    (level T, t = T_end); step i of the samplers goes from level i + 1 to level i (docs/algorithm.md §3).

    ``spacing="t"``: the levels evenly spaced in the cosine schedule's time, ``t_j = linspace(1e-3, T_end, T+1)``
    (the paper's grid). ``spacing="logsnr"``: the same two end levels, and the levels in between evenly spaced in
    the log-SNR log(ab / (1 - ab)), the grid of DPM-Solver (Lu et al. 2022a): every step then shrinks the
    noise scale sqrt((1 - ab) / ab) by the same factor, so a few-step sampler spends as many steps where that
    scale is below a narrow policy's width as above it. Either grid is a constant of the compiled sampler."""
    if spacing == "t":
        return alpha_bar(jnp.linspace(T_MIN, T_END, T + 1))
    if spacing != "logsnr":
        raise ValueError(f"spacing must be one of {SPACINGS}, got {spacing!r}")
    # in float64 on the host: log-SNR = -log(1/ab - 1) = -log(expm1(-2 log m(t))) keeps the clean end exact
    ends = [-math.log(math.expm1(-2.0 * _log_mean_coeff_host(t))) for t in (T_MIN, T_END)]
    return jnp.asarray([1.0 / (1.0 + math.exp(-(ends[0] + j / T * (ends[1] - ends[0])))) for j in range(T + 1)])


def _log_mean_coeff_host(t: float) -> float:
    """:func:`log_mean_coeff` in float64 on the host."""
    return math.log(math.cos((t + S) / (1 + S) * math.pi / 2)) - math.log(math.cos(S / (1 + S) * math.pi / 2))


def sampler_grid(T: int, spacing: str = "t"):
    """(alpha_bar_prev, alpha_bar) of steps i = 0..T-1: the levels i and i + 1 of :func:`sampler_levels`."""
    ab = sampler_levels(T, spacing)
    return ab[:-1], ab[1:]


def ddpm_sample(eps_fn, key, shape, T: int, spacing: str = "t"):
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


def ddim_sample(eps_fn, key, shape, T: int, with_logp: bool = True, squash: bool = False, spacing: str = "t"):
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
    ``with_logp=False`` skips the Jacobians (log pi is then None). ``squash=True`` returns tanh of the output and
    its density instead (:func:`_flow`; docs/algorithm.md §6c). ``spacing``: the grid of :func:`sampler_levels`.
    """
    ab_prev, ab = sampler_grid(T, spacing)

    def step(x, i):
        a, ap = ab[i], ab_prev[i]
        eps = eps_fn(x, i)
        return jnp.sqrt(ap) * (x - jnp.sqrt(1 - a) * eps) / jnp.sqrt(a) + jnp.sqrt(1 - ap) * eps

    return _flow(step, key, shape, T, with_logp, squash)


def _jacobian_columns(f, x):
    """f(x) and, for a map that treats each row of x (..., d) on its own, every row's Jacobian by columns:
    cols[k] = d f / d x_k, the directional derivative along e_k, from d forward-mode products (the value once)."""
    basis = jnp.eye(x.shape[-1], dtype=x.dtype)
    return jax.vmap(lambda v: jax.jvp(f, (x,), (jnp.broadcast_to(v, x.shape),)), out_axes=(None, 0))(basis)


def _flow(step, key, shape, T: int, with_logp: bool, squash: bool = False):
    """x_T ~ N(0, I) through the deterministic maps ``step(x, i)``, i = T-1 .. 0, and the log-density of the output
    by the change of variables: log N(x_T) - sum_i log |det d step / dx|, each d x d Jacobian from d forward-mode
    products (rows are independent). -> (output clipped to [-1, 1], log pi or None, clipped).

    ``squash=True``: the output u goes through tanh instead of the clip, and its density through tanh's Jacobian,
    log pi(tanh u) = log p(u) - :func:`tanh_log_det` (u) (docs/algorithm.md §6c), so the density is that of the
    action returned; "clipped" then marks the outputs that tanh rounds to +-1 in floating point."""
    d = shape[-1]
    x = rng.normal(key, shape)
    logp = jnp.sum(-0.5 * x * x, axis=-1) - 0.5 * d * math.log(2 * math.pi)

    def scan_step(carry, i):
        x, logp = carry
        y = step(x, i)  # the value as computed without the Jacobian, so that both paths sample the same actions
        if not with_logp:
            return (y, logp), None
        cols = _jacobian_columns(lambda x: step(x, i), x)[1]
        jac = jnp.moveaxis(cols, 0, -1)  # (..., d_out, d_in)
        return (y, logp - jnp.linalg.slogdet(jac)[1]), None

    (x, logp), _ = jax.lax.scan(scan_step, (x, logp), jnp.arange(T - 1, -1, -1))
    return _flow_output(x, logp if with_logp else None, squash)


def _flow_output(x, logp, squash: bool):
    """A deterministic sampler's output x and its log-density (or None) -> (action, log pi or None, clipped): x
    clipped to the box, or with ``squash`` tanh(x) and the density through tanh (see :func:`_flow`)."""
    if squash:
        a = jnp.tanh(x)
        return a, (None if logp is None else logp - tanh_log_det(x)), jnp.any(jnp.abs(a) >= 1.0, axis=-1)
    return jnp.clip(x, -1.0, 1.0), logp, jnp.any(jnp.abs(x) > 1.0, axis=-1)


def heun_sample(eps_fn, key, shape, T: int, with_logp: bool = True, squash: bool = False, spacing: str = "t"):
    """Deterministic second-order sampling and the exact log-density of its output (docs/algorithm.md §6b).

    Heun's method on the probability-flow ODE in DDIM's coordinates (Karras et al. 2022, Algorithm 1: in
    x / sqrt(ab) against sigma = sqrt((1-ab)/ab) the ODE is d(x/sqrt(ab)) = eps d sigma, and DDIM is its Euler
    step): step i from level i + 1 to level i of :func:`sampler_levels` takes the DDIM step with the noise
    prediction at both ends averaged, ``eps = (eps(x, i+1) + eps(x_ddim, i)) / 2``, the last step included.
    ``eps_fn(x, j)`` predicts the noise at *level* j (0..T), unlike :func:`ddim_sample`'s grid steps. The density
    is the change of variables through the T steps, each Jacobian from d forward-mode products through both
    evaluations. Two network evaluations per step; with an exact Gaussian denoiser its output is within 0.1
    nats of the Gaussian's entropy at T = 20, where DDIM's is 0.36 nats narrower (tests/test_exact_logprob.py).
    shape ``(..., d)`` -> (a clipped to [-1, 1], log pi (...) of the unclipped output or None, clipped (...));
    ``squash`` and ``spacing`` as in :func:`ddim_sample`."""
    levels = sampler_levels(T, spacing)

    def step(x, i):
        a, ap = levels[i + 1], levels[i]

        def ddim(x, e):
            return jnp.sqrt(ap) * (x - jnp.sqrt(1 - a) * e) / jnp.sqrt(a) + jnp.sqrt(1 - ap) * e

        e1 = eps_fn(x, i + 1)
        return ddim(x, 0.5 * (e1 + eps_fn(ddim(x, e1), i)))

    return _flow(step, key, shape, T, with_logp, squash)


def dpm2m_sample(eps_fn, key, shape, T: int, with_logp: bool = True, squash: bool = False, spacing: str = "t"):
    """Deterministic multistep second-order sampling and the exact log-density of its output (docs/algorithm.md §6b).

    DPM-Solver++(2M) (Lu et al. 2022b, Algorithm 2) on the probability-flow ODE, in the data prediction
    ``D(x, i) = (x - sqrt(1 - ab) eps(x, i)) / sqrt(ab)``, one network evaluation per step like DDIM: with
    ``s = sqrt(1 - ab)``, ``m = sqrt(ab)`` and ``l = log(m / s)`` at the levels of :func:`sampler_levels`, step i
    from level i + 1 to level i is

        x <- (s_i / s_{i+1}) x - m_i (exp(-h_i) - 1) D_i,   h_i = l_i - l_{i+1},
        D_i = (1 + 1/(2 r_i)) D(x, i) - 1/(2 r_i) D_prev,   r_i = h_{i+1} / h_i,

    with D_prev the previous step's D(x, i + 1) and D_i = D(x, i) on the first step (which is then DDIM's step);
    the last step is second order too. With the exact denoiser of a Gaussian of width 0.02-1 on the log-SNR grid,
    its output at T = 10 is within 0.04 nats per dimension of the Gaussian's entropy, where DDIM's is 0.17-0.25
    narrower on that grid and 0.6-0.9 on the t grid at widths 0.02-0.1 (docs/algorithm.md §6b;
    tests/test_exact_logprob.py). The step depends on the previous
    state through D_prev, so the density is the change of variables through the whole map x_T -> x_0, whose
    d x d Jacobians dx/dx_T and dD_prev/dx_T are carried forward (d forward-mode products of the network per
    step, as for DDIM): log pi = log N(x_T; 0, I) - log |det dx_0/dx_T|. ``eps_fn(x, i)`` as in
    :func:`ddim_sample` (grid step i: level i + 1); ``squash`` and ``spacing`` as there."""
    levels = sampler_levels(T, spacing)
    m, sd = jnp.sqrt(levels), jnp.sqrt(1.0 - levels)
    lam = jnp.log(m) - jnp.log(sd)
    h = lam[:-1] - lam[1:]  # h[i] > 0: step i's increase of lambda
    r = jnp.concatenate([h[1:] / h[:-1], jnp.ones(1)])  # r[i] = h[i+1] / h[i]; unused on the first step, i = T-1
    first = jnp.arange(T) == T - 1
    c_new = jnp.where(first, 1.0, 1.0 + 0.5 / r)
    c_old = jnp.where(first, 0.0, 0.5 / r)
    decay, gain = sd[:-1] / sd[1:], -m[:-1] * jnp.expm1(-h)  # x <- decay x + gain D

    def denoise(x, i):
        return (x - sd[i + 1] * eps_fn(x, i)) / m[i + 1]

    d = shape[-1]
    x = rng.normal(key, shape)
    logp0 = jnp.sum(-0.5 * x * x, axis=-1) - 0.5 * d * math.log(2 * math.pi)

    def step(x, prev, i):
        x0 = denoise(x, i)  # the value as computed without the Jacobian, so that both paths sample the same actions
        return decay[i] * x + gain[i] * (c_new[i] * x0 - c_old[i] * prev), x0

    def scan_step(carry, i):
        y, x0 = step(*carry[:2], i)
        if not with_logp:
            return (y, x0), None
        x, _, jx, jprev = carry
        cols = _jacobian_columns(lambda x: denoise(x, i), x)[1]  # (d_in, ..., d_out): dD/dx by columns
        jd = jnp.moveaxis(cols, 0, -1) @ jx  # dD/dx_T = dD/dx . dx/dx_T
        return (y, x0, decay[i] * jx + gain[i] * (c_new[i] * jd - c_old[i] * jprev), jd), None

    carry = (x, jnp.zeros_like(x))
    if with_logp:
        eye = jnp.broadcast_to(jnp.eye(d, dtype=x.dtype), (*shape, d))  # dx_T/dx_T, (..., d_out, d_in)
        carry = (*carry, eye, jnp.zeros_like(eye))
    out, _ = jax.lax.scan(scan_step, carry, jnp.arange(T - 1, -1, -1))
    logp = logp0 - jnp.linalg.slogdet(out[2])[1] if with_logp else None
    return _flow_output(out[0], logp, squash)


def sampler_logsnr(T: int, spacing: str = "t"):
    """log-SNR at which :func:`ddpm_sample` evaluates step i (the ``alpha_bar`` end of the step)."""
    return logsnr_from_alpha_bar(sampler_grid(T, spacing)[1])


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


def log_prob(eps_fn, key, a, N: int, T: int, rule: str = "paper", map_steps: bool = False, squash: bool = False):
    """Estimate log pi(a|s) by MaxEntDP's estimate (Dong et al. 2025; docs/algorithm.md §6).

    ``a`` is ``(..., d)``. The estimate is a sum over the T grid steps of ``logprob_grid``; step i
    draws its N noises ``eps ~ N(0, I)`` of shape ``(..., N, d)`` from ``fold_in(key, i)`` and calls
    ``eps_fn(a_t, logsnr)`` with that step's noisy actions ``a_t`` ``(..., N, d)`` and its log-SNR (a
    scalar). The steps run as one batch (``vmap``) or, with ``map_steps``, one after the other
    (``lax.map``: each step's activations stay in cache and no (..., T, N, d) array is ever made);
    the two give the same numbers. ``squash=True`` (a model of u = atanh(a), ``--squash tanh``): the estimate of
    log p(u) at u = atanh(a), with the network's noise as it is (no x0 clipping to [-1, 1]), minus tanh's
    log-Jacobian (docs/algorithm.md §6c). Returns ``(...)``.
    """
    if squash:
        u = squash_inverse(a, SCORE_BOUND)
        return _log_prob_estimate(eps_fn, key, u, N, T, rule, map_steps, clip_x0=False) - tanh_log_det(u)
    return _log_prob_estimate(eps_fn, key, a, N, T, rule, map_steps, clip_x0=True)


def _log_prob_estimate(eps_fn, key, a, N: int, T: int, rule: str, map_steps: bool, clip_x0: bool):
    """:func:`log_prob`'s sum, with the x0 clipping of the noise predictions or without."""
    d = a.shape[-1]
    ab, w = logprob_grid(T, rule)

    def step(i, abi, lsnr):
        eps = rng.normal(jax.random.fold_in(key, i), (*a.shape[:-1], N, d))
        a_t = jnp.sqrt(abi) * a[..., None, :] + jnp.sqrt(1 - abi) * eps  # (..., N, d)
        eps_hat = eps_fn(a_t, lsnr)
        eps_t = clipped_eps(a_t, eps_hat, abi) if clip_x0 else eps_hat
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


def qne_candidates(key, a_t, ab, K: int, bound: float = 1.0):
    """Step 2 of QNE: K clean candidates around a_t with truncated-normal noise.

    ``a_0^k = (a_t + sqrt(1 - ab) eps^k) / sqrt(ab)`` with eps^k standard normal truncated so that
    a_0^k lies in [-1, 1]^d (``[-bound, bound]^d``); where the truncated draw is not finite, a clipped standard
    normal. a_t (..., d), ab (..., 1) -> eps^k (..., K, d), a_0^k (..., K, d).
    """
    sab, s1ab = jnp.sqrt(ab)[..., None, :], jnp.sqrt(1 - ab)[..., None, :]
    x = a_t[..., None, :]
    edge = sab if bound == 1.0 else bound * sab
    lo = (-edge - x) / s1ab
    hi = (edge - x) / s1ab
    shape = (*a_t.shape[:-1], K, a_t.shape[-1])
    k1, k2 = jax.random.split(key)
    # Bounds go in unbroadcast, (..., 1, d): the error functions run once per state, not per candidate.
    eps_k = rng.truncated_normal(k1, lo, hi, shape)
    fallback = jnp.clip(rng.normal(k2, shape), lo, hi)
    eps_k = jnp.where(jnp.isfinite(eps_k), eps_k, fallback)
    a0 = jnp.clip((x + s1ab * eps_k) / sab, -bound, bound)
    return eps_k, a0


def qne_target(q_values, eps_k, alpha):
    """Steps 3-4 of QNE (Dong et al. 2025; docs/algorithm.md §5): eps* = -sum_k softmax_k(Q_k / alpha) eps^k.

    q_values (..., K), eps_k (..., K, d) -> eps* (..., d), weights (..., K).
    """
    w = jax.nn.softmax(q_values / alpha, axis=-1)
    return -jnp.sum(w[..., None] * eps_k, axis=-2), w


# ------------------------------------------------------------------------------------------------
# QNE with a mixture proposal (--actor-target qne-mix; docs/algorithm.md §5b)
# ------------------------------------------------------------------------------------------------


def tweedie_moments(eps_fn, a_t, ab):
    """The posterior mean and per-dimension variance of a_0 given a_t under the model whose noise prediction is
    ``eps_fn`` (Tweedie's formula, Efron 2011, to second order as in Meng et al. 2021):

        E[a_0 | a_t] = (a_t - sqrt(1-ab) eps(a_t)) / sqrt(ab),
        Var[a_0 | a_t]_ii = (1-ab)/ab * (1 - sqrt(1-ab) d eps_i / d a_t,i).

    The Jacobian's diagonal comes from d forward-mode derivatives of ``eps_fn``. a_t (..., d), ab (..., 1) ->
    mean (..., d), var (..., d) (the variance as computed: it may be negative or exceed (1-ab)/ab where the
    model is not the denoiser of any distribution)."""
    eps, cols = _jacobian_columns(eps_fn, a_t)  # cols[j] = d eps / d a_t,j
    jac_diag = jnp.diagonal(cols, axis1=0, axis2=-1)  # (..., d): d eps_i / d a_t,i
    mean = (a_t - jnp.sqrt(1 - ab) * eps) / jnp.sqrt(ab)
    var = (1 - ab) / ab * (1 - jnp.sqrt(1 - ab) * jac_diag)
    return mean, var


def _log_mass(lo, hi):
    """log(Phi(hi) - Phi(lo)) for lo < hi, accurate in either tail (the interval reflected into the lower one)."""
    flip = lo > 0
    a, b = jnp.where(flip, -hi, lo), jnp.where(flip, -lo, hi)
    la, lb = jax.scipy.special.log_ndtr(a), jax.scipy.special.log_ndtr(b)
    return lb + jnp.log1p(-jnp.exp(jnp.minimum(la - lb, 0.0)))


def mixture_candidates(key, a_t, ab, mean, std, K: int):
    """QNE's candidates from a two-part proposal (defensive importance sampling, Hesterberg 1995): K - K//2 of
    QNE's own (:func:`qne_candidates`: N(a_t / sqrt(ab), (1-ab)/ab I) truncated to the box) and K//2 from
    N(mean, diag(std^2)) truncated to the box (``mean`` is clipped into it first).

    Returns eps^k (..., K, d) (QNE's convention, a_0^k = (a_t + sqrt(1-ab) eps^k) / sqrt(ab)), a_0^k (..., K, d)
    and log N(a_t; sqrt(ab) a_0^k, (1-ab) I) - log q(a_0^k) (..., K) up to a per-state constant, with q the
    mixture density of the whole pool (the balance heuristic, Veach and Guibas 1995): the term that turns QNE's
    weights softmax(Q/alpha) into the importance weights of this proposal (:func:`mixture_qne_target`)."""
    k1, k2 = jax.random.split(key)
    K2 = K // 2
    K1 = K - K2
    eps1, a1 = qne_candidates(k1, a_t, ab, K1)
    sab, s1ab = jnp.sqrt(ab)[..., None, :], jnp.sqrt(1 - ab)[..., None, :]
    m = jnp.clip(mean, -1.0, 1.0)[..., None, :]
    sd = std[..., None, :]
    lo2, hi2 = (-1.0 - m) / sd, (1.0 - m) / sd
    z2 = rng.truncated_normal(k2, lo2, hi2, (*a_t.shape[:-1], K2, a_t.shape[-1]))
    a2 = jnp.clip(m + sd * jnp.where(jnp.isfinite(z2), z2, 0.0), -1.0, 1.0)
    a0 = jnp.concatenate([a1, a2], axis=-2)
    x = a_t[..., None, :]
    eps_k = jnp.concatenate([eps1, (sab * a2 - x) / s1ab], axis=-2)  # QNE's convention for the policy's half too
    sigma_t = s1ab / sab
    lo1, hi1 = (-sab - x) / s1ab, (sab - x) / s1ab  # QNE's truncation bounds, in units of its noise
    # log densities in a_0, each truncated to the box (the common -d/2 log 2 pi dropped from both)
    log_phi1 = jnp.sum(-0.5 * eps_k**2 - jnp.log(sigma_t), axis=-1)
    log_q1 = log_phi1 - jnp.sum(_log_mass(lo1, hi1), axis=-1)
    z = (a0 - m) / sd
    log_q2 = jnp.sum(-0.5 * z**2 - jnp.log(sd), axis=-1) - jnp.sum(_log_mass(lo2, hi2), axis=-1)
    log_q = jnp.logaddexp(math.log(K1 / K) + log_q1, math.log(K2 / K) + log_q2) if K2 else log_q1
    return eps_k, a0, log_phi1 - log_q


def mixture_qne_target(q_values, eps_k, log_correction, alpha):
    """QNE's eps* with importance weights: eps* = -sum_k w_k eps^k, w = softmax(Q_k / alpha + log_correction)
    (``log_correction`` from :func:`mixture_candidates`; all zeros gives :func:`qne_target`).

    q_values, log_correction (..., K), eps_k (..., K, d) -> eps* (..., d), weights (..., K)."""
    w = jax.nn.softmax(q_values / alpha + log_correction, axis=-1)
    return -jnp.sum(w[..., None] * eps_k, axis=-2), w


def mixture_proposal(tweedie_mean, tweedie_var, ab, width: float, min_std: float = 1e-3):
    """The second half of the mixture proposal: N(E[a_0|a_t], width^2 Var[a_0|a_t]) from :func:`tweedie_moments`,
    the variance held between min_std^2 (in action units, of a box [-1, 1]) and QNE's own (1-ab)/ab.
    -> mean, std (..., d)."""
    var = jnp.clip(tweedie_var, min_std**2, (1 - ab) / ab)
    return tweedie_mean, width * jnp.sqrt(var)


def clip_target_to_box(eps_star, a_t, ab, bound: float = 1.0):
    """eps* whose implied posterior mean E[a_0 | a_t] = (a_t - sqrt(1-ab) eps*) / sqrt(ab) (Tweedie) is held in the
    action box [-1, 1]^d, where every policy's actions lie, so its true posterior mean does too: the mean is
    clipped and eps* recomputed from it, ``(a_t - sqrt(ab) clip(mean)) / sqrt(1-ab)`` (the x0 clipping of the DDPM
    sampler, docs/algorithm.md §3, applied to the target). A target already inside is unchanged; QNE's always is
    (a convex combination of candidates in the box). ``bound``: the box [-bound, bound]^d (with ``--squash tanh``
    the candidates' range of u, :data:`U_BOUND`). (..., d) -> (..., d)."""
    mean = (a_t - jnp.sqrt(1 - ab) * eps_star) / jnp.sqrt(ab)
    return (a_t - jnp.sqrt(ab) * jnp.clip(mean, -bound, bound)) / jnp.sqrt(1 - ab)


def qsm_target(grad_q_at, ab, alpha):
    """Q-score matching: eps* = -sqrt(1 - ab) grad_a Q(s, a_t) / alpha."""
    return -jnp.sqrt(1 - ab) * grad_q_at / alpha


def idem_target(grad_q_k, w, ab, alpha):
    """iDEM: the softmax-weighted candidate gradients, eps* = -(sqrt(1-ab)/sqrt(ab)) sum_k w_k grad Q(a_0^k) / alpha."""
    score = jnp.sum(w[..., None] * grad_q_k, axis=-2) / alpha / jnp.sqrt(ab)
    return -jnp.sqrt(1 - ab) * score


def blend_targets(eps_qne, eps_idem, share: float):
    """``--grad-share``: (1 - share) eps*_QNE + share eps*_iDEM. Both estimate the same posterior noise
    E[eps | a_t] of the Boltzmann policy (QNE from the candidates' noises, iDEM from their Q-gradients, by the
    score identity; docs/algorithm.md §5), so any convex blend is consistent in K too; at finite K it mixes QNE's
    floor (a convex combination of the candidates' noises) with iDEM's Monte-Carlo error, which grows with the
    noise level."""
    return (1.0 - share) * eps_qne + share * eps_idem


def bound_target(eps_qne, eps_grad, c: float):
    """``--grad-bound c``: the gradient target held within c of QNE's per dimension, ``eps_qne + clip(eps_grad -
    eps_qne, -c, c)``. In the implied posterior mean (a_t - sqrt(1-ab) eps*)/sqrt(ab) (Tweedie) this is a move of
    at most c * sqrt(1-ab)/sqrt(ab) from QNE's, c times the spread of the candidates QNE draws around
    a_t/sqrt(ab): a trust region around a target anchored at the noised replay actions, whatever the size of
    grad Q/alpha. Where the two targets agree within c (as both are consistent in K) nothing changes."""
    return eps_qne + jnp.clip(eps_grad - eps_qne, -c, c)


# ------------------------------------------------------------------------------------------------
# Squashing by tanh (--squash tanh; docs/algorithm.md §6c)
# ------------------------------------------------------------------------------------------------

# Replay actions are held within +-REPLAY_BOUND before atanh, so the model's u of a replay action and QNE's
# candidates lie within +-atanh(REPLAY_BOUND) = +-3.80; given actions are scored within +-(1 - 1e-6) (u <= 7.25).
REPLAY_BOUND = 0.999
SCORE_BOUND = 1.0 - 1e-6
U_BOUND = math.atanh(REPLAY_BOUND)


def tanh_log_det(u):
    """log |det d tanh(u) / du| = sum_i log(1 - tanh(u_i)^2), written 2 (log 2 - u - softplus(-2u)) so that it is
    finite for any u (the form of SAC's squashing, Haarnoja et al. 2018, Appendix C). (..., d) -> (...)."""
    return jnp.sum(2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u)), axis=-1)


def squash_inverse(a, bound: float = REPLAY_BOUND):
    """u = atanh(a) of actions a in the box, held within +-bound first (atanh(+-1) is infinite)."""
    return jnp.arctanh(jnp.clip(a, -bound, bound))


def squashed_qne_target(q_values, eps_k, u0, alpha):
    """QNE in u = atanh(a) (docs/algorithm.md §6c): the target density of u is the Boltzmann policy of the action
    pulled back through tanh, pi*(u) ∝ exp(Q(s, tanh u) / alpha) |det d tanh / du|, so the candidates' weights gain
    the log-Jacobian: eps* = -sum_k w_k eps^k, w = softmax(Q_k / alpha + tanh_log_det(u_0^k)).

    q_values (..., K) at a = tanh(u_0^k), eps_k (..., K, d), u0 (..., K, d) -> eps* (..., d), weights (..., K)."""
    return mixture_qne_target(q_values, eps_k, tanh_log_det(u0), alpha)

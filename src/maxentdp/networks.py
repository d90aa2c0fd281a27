"""Networks as pure functions on parameter pytrees (docs/algorithm.md §2, §4, §8).

* the noise-prediction network ``eps_phi(s, a_t, log-SNR)``: learnable Fourier time features
  (W ~ N(0, 0.2^2)), a mish time MLP, then a mish MLP on ``concat[a_t, s, time-embedding]``;
* a critic ensemble ``Q_j(s, a)``: E ReLU MLPs whose parameters carry a leading ensemble axis
  and are applied with one ``vmap``;
* the RND target/predictor MLPs.

Each network has a *reference* apply (literally the concatenation of docs/algorithm.md §2) and a *factored*
apply used on the hot paths: the first layer of ``concat[a, s, temb] @ W`` equals
``a @ W_a + s @ W_s + temb @ W_t``, and the ``s`` and ``temb`` parts do not change across the K
QNE candidates or the N x T log-probability samples, so they are computed once and broadcast.
``tests/test_networks.py`` checks that both paths agree.
"""

from __future__ import annotations

import contextlib
import contextvars
from collections.abc import Sequence
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp

from .config import MATMUL_PRECISIONS

_xavier = jax.nn.initializers.xavier_uniform()

_precision = contextvars.ContextVar("maxentdp_matmul_precision", default="float32")


@contextlib.contextmanager
def matmul_precision(name: str):
    """Trace-time context: every :func:`matmul` traced inside it uses precision ``name``.

    ``float32`` (the default, the paper's arithmetic) asks XLA for true float32 products
    (``Precision.HIGHEST``): without it JAX computes float32 products on recent NVIDIA GPUs with
    TensorFloat-32 (10 mantissa bits), so the same configuration would compute different numbers
    on a CPU and a GPU. ``tensorfloat32`` allows TF32 on GPUs that have it (a CPU computes float32).
    ``bfloat16`` rounds both operands to bfloat16 (8 mantissa bits) and accumulates in float32, on
    every platform (explicit casts). The agent traces its jitted functions inside this context.
    """
    if name not in MATMUL_PRECISIONS:
        raise ValueError(f"matmul precision must be one of {MATMUL_PRECISIONS}, not {name!r}")
    token = _precision.set(name)
    try:
        yield
    finally:
        _precision.reset(token)


def matmul(x, w):
    """``x @ w`` at the precision of the enclosing :func:`matmul_precision` (float32 outside one)."""
    p = _precision.get()
    if p == "bfloat16":
        return jnp.matmul(x.astype(jnp.bfloat16), w.astype(jnp.bfloat16), preferred_element_type=jnp.float32)
    return jnp.matmul(x, w, precision="highest" if p == "float32" else "high")


def mish_reference(x):
    """mish(x) = x tanh(softplus(x)) (Misra 2019), literally."""
    return x * jnp.tanh(jax.nn.softplus(x))


@jax.custom_jvp
def exp_bounded(x):
    """e^x for float32 x in [-80, 20] in a few multiply-adds, within 2.4e-7 relative (about two ulp; tested).

    Cody-Waite reduction x = k ln 2 + r (|r| <= ln 2 / 2, ln 2 split in two so that r is exact to
    float32), e^r by its degree-6 Taylor polynomial (remainder |r|^7 / 7! < 1.2e-7), and 2^k added to
    the exponent bits (k in [-116, 29] keeps the result a normal float). XLA's general ``exp`` spends
    more on the range checks this bounded input does not need; inside the paper update this version
    makes the update cheaper on a CPU (measured in benchmarks/RESULTS.md). Its derivative is e^x.
    Outside [-80, 20] the result is wrong: callers clip (a NaN input gives garbage, so :func:`mish`
    keeps NaN through its ``x`` terms).
    """
    k = jnp.round(x * 1.4426950408889634)
    r = (x - k * 0.693145751953125) - k * 1.428606765330187e-06
    p = 1.0 + r * (1.0 + r * (0.5 + r * (1 / 6 + r * (1 / 24 + r * (1 / 120 + r * (1 / 720))))))
    bits = jax.lax.bitcast_convert_type(p, jnp.int32) + (k.astype(jnp.int32) << 23)
    return jax.lax.bitcast_convert_type(bits, jnp.float32)


@exp_bounded.defjvp
def _exp_bounded_jvp(primals, tangents):
    y = exp_bounded(primals[0])
    return y, y * tangents[0]


def mish(x):
    """mish with one exp: tanh(log(1 + n)) = n(n+2) / (n(n+2) + 2) = 1 - 2 / (n(n+2) + 2), n = e^x.

    So mish(x) = x - 2x / (n(n+2) + 2). Same function as :func:`mish_reference` (max abs difference
    ~2e-6 in float32, tested), one exp and one division. The exponent is clipped to [-80, 20]: beyond 20
    the correction 2x / (n(n+2) + 2) is below 1e-16 x, so the result is x to float32 precision; below
    -80 n is below 2e-35 and the result is x n = 0 to float32 precision. The exp is
    :func:`exp_bounded`.
    """
    n = exp_bounded(jnp.clip(x, -80.0, 20.0))
    return x - 2.0 * x / (n * (n + 2.0) + 2.0)


def dense_init(key, n_in: int, n_out: int) -> dict:
    return {"kernel": _xavier(key, (n_in, n_out), jnp.float32), "bias": jnp.zeros((n_out,), jnp.float32)}


def mlp_init(key, sizes: Sequence[int]) -> list:
    keys = jax.random.split(key, len(sizes) - 1)
    return [dense_init(k, a, b) for k, a, b in zip(keys, sizes[:-1], sizes[1:])]


def mlp_apply(layers: list, x, act, activate_final: bool = False):
    for i, layer in enumerate(layers):
        x = matmul(x, layer["kernel"]) + layer["bias"]
        if i < len(layers) - 1 or activate_final:
            x = act(x)
    return x


# --------------------------------------------------------------------------------------------
# Noise-prediction network
# --------------------------------------------------------------------------------------------


def noise_init(key, obs_dim: int, act_dim: int, hidden=(256, 256), time_hidden=(128, 128), fourier=64) -> dict:
    kf, kt, km = jax.random.split(key, 3)
    temb = time_hidden[-1]
    return {
        # Learnable Fourier features: cos and sin of 2*pi*x*W^T, W ~ N(0, 0.2^2), shape (fourier/2, 1).
        "fourier": 0.2 * jax.random.normal(kf, (fourier // 2, 1), jnp.float32),
        "time": mlp_init(kt, (fourier, *time_hidden)),
        "main": mlp_init(km, (act_dim + obs_dim + temb, *hidden, act_dim)),
    }


def time_embedding(params: dict, logsnr):
    """(...,) log-SNR -> (..., temb). Fourier features then an MLP with a linear last layer."""
    f = 2.0 * jnp.pi * logsnr[..., None] * params["fourier"][:, 0]
    x = jnp.concatenate([jnp.cos(f), jnp.sin(f)], axis=-1)
    return mlp_apply(params["time"], x, mish)


def noise_apply(params: dict, obs, a_t, logsnr):
    """Reference eps_phi(s, a_t, log-SNR): the MLP on concat[a_t, s, temb] (docs/algorithm.md §2).

    obs (..., S), a_t (..., d), logsnr (...) broadcastable against each other's batch shape.
    """
    temb = time_embedding(params, logsnr)
    shape = jnp.broadcast_shapes(obs.shape[:-1], a_t.shape[:-1], temb.shape[:-1])
    x = jnp.concatenate(
        [
            jnp.broadcast_to(a_t, shape + a_t.shape[-1:]),
            jnp.broadcast_to(obs, shape + obs.shape[-1:]),
            jnp.broadcast_to(temb, shape + temb.shape[-1:]),
        ],
        axis=-1,
    )
    return mlp_apply(params["main"], x, mish)


def _split_first(params: dict, act_dim: int):
    w = params["main"][0]["kernel"]
    obs_dim = w.shape[0] - act_dim - params["time"][-1]["kernel"].shape[1]
    return w[:act_dim], w[act_dim : act_dim + obs_dim], w[act_dim + obs_dim :]


def noise_obs_features(params: dict, obs, act_dim: int):
    """The observation part of the first layer plus its bias: (..., S) -> (..., H)."""
    _, w_s, _ = _split_first(params, act_dim)
    return matmul(obs, w_s) + params["main"][0]["bias"]


def noise_time_features(params: dict, logsnr, act_dim: int):
    """The time-embedding part of the first layer: (...,) -> (..., H)."""
    _, _, w_t = _split_first(params, act_dim)
    return matmul(time_embedding(params, logsnr), w_t)


def noise_head(params: dict, h0, a_t):
    """The rest of eps_phi given the precomputed ``h0 = s@W_s + temb@W_t + b`` (broadcastable)."""
    w_a, _, _ = _split_first(params, a_t.shape[-1])
    x = mish(matmul(a_t, w_a) + h0)
    return mlp_apply(params["main"][1:], x, mish)


def noise_apply_factored(params: dict, obs, a_t, logsnr):
    """Same value as :func:`noise_apply`, computed through the factored first layer."""
    d = a_t.shape[-1]
    h0 = noise_obs_features(params, obs, d) + noise_time_features(params, logsnr, d)
    return noise_head(params, h0, a_t)


# --------------------------------------------------------------------------------------------
# Critic ensemble
# --------------------------------------------------------------------------------------------


def critic_init(key, n: int, obs_dim: int, act_dim: int, hidden=(256, 256)) -> list:
    """E critics stacked on a leading axis of every leaf."""
    return jax.vmap(lambda k: mlp_init(k, (obs_dim + act_dim, *hidden, 1)))(jax.random.split(key, n))


def critic_apply(params: list, obs, act):
    """Reference Q_j(s, a) for every member: (..., S), (..., d) -> (E, ...).

    Every critic function here also takes a :class:`NormCritic` (CrossQ's critics), which it applies in
    inference mode (running statistics); the choice is made at trace time from the parameters' type.
    """
    if isinstance(params, NormCritic):
        return _norm_critic_apply(params, obs, act)

    return jax.vmap(lambda p: mlp_apply(p, concat_sa(obs, act), jax.nn.relu)[..., 0])(params)


def critic_obs_features(params: list, obs):
    """Observation part of every member's first layer plus bias: (..., S) -> (E, ..., H)."""
    if isinstance(params, NormCritic):
        return _norm_critic_obs_features(params, obs)
    s = obs.shape[-1]
    return jax.vmap(lambda p: matmul(obs, p[0]["kernel"][:s]) + p[0]["bias"])(params)


def critic_head(params: list, h0, act, loop: bool = False):
    """Q_j from precomputed observation features h0 (E, ..., H) and actions (..., d) -> (E, ...).

    ``loop=False`` maps the members with ``vmap`` (one batched matrix product per layer); ``loop=True``
    applies them one after the other (E plain products per layer). Same values; on a CPU XLA's plain
    products are faster than its batched one (measured for QNE's candidates in ``benchmarks/RESULTS.md``),
    so the agent loops there.
    """
    if isinstance(params, NormCritic):
        return _norm_critic_head(params, h0, act, loop)

    def one(p, h):
        d = act.shape[-1]
        x = jax.nn.relu(matmul(act, p[0]["kernel"][-d:]) + h)
        return mlp_apply(p[1:], x, jax.nn.relu)[..., 0]

    return _map_members(one, jax.tree_util.tree_leaves(params)[0].shape[0], loop, params, h0)


def critic_apply_factored(params: list, obs, act, loop: bool = False):
    return critic_head(params, critic_obs_features(params, obs), act, loop)


def q_min_subset(qs, key, subset: int):
    """Min over a random subset of ``subset`` ensemble members (REDQ); qs (E, ...) -> (...).

    With ``subset == E`` (in particular the paper's two critics) this is the plain min, and no
    randomness is used.
    """
    e = qs.shape[0]
    if subset >= e:
        return qs.min(axis=0)
    idx = jax.random.choice(key, e, (subset,), replace=False)
    return qs[idx].min(axis=0)


# --------------------------------------------------------------------------------------------
# RND
# --------------------------------------------------------------------------------------------


def rnd_init(key, obs_dim: int, hidden, embed: int) -> list:
    return mlp_init(key, (obs_dim, *hidden, embed))


def rnd_apply(params: list, obs):
    return mlp_apply(params, obs, jax.nn.relu)


# --------------------------------------------------------------------------------------------
# Critic ensemble with batch renormalisation (CrossQ)
# --------------------------------------------------------------------------------------------

#: Batch renormalisation's constants (Ioffe 2017): variance offset and the clips of r and d.
RENORM_EPS, RENORM_R_MAX, RENORM_D_MAX = 1e-3, 3.0, 5.0


@flax.struct.dataclass
class NormCritic:
    """A critic ensemble with batch renormalisation (Ioffe 2017) on its input and after every hidden
    activation, as in CrossQ (Bhatt et al. 2024; docs/algorithm.md §12). Every leaf has the leading
    ensemble axis E.

    ``params`` (trained): ``{"layers": [dense, ...], "norms": [{"scale", "bias"}, ...]}`` with one norm
    for the input ``concat[s, a]`` and one per hidden layer. ``stats`` (not trained): the running
    ``{"mean", "var"}`` of every norm's input. ``steps`` (E,): training batches the statistics have seen.
    """

    params: Any
    stats: Any
    steps: jax.Array


def norm_critic_init(key, n: int, obs_dim: int, act_dim: int, hidden=(1024, 1024)) -> NormCritic:
    sizes = (obs_dim + act_dim, *hidden)
    params = jax.vmap(lambda k: norm_mlp_layers_init(k, (*sizes, 1)))(jax.random.split(key, n))
    stats = [{"mean": jnp.zeros((n, m), jnp.float32), "var": jnp.ones((n, m), jnp.float32)} for m in sizes]
    return NormCritic(params, stats, jnp.zeros((n,), jnp.int32))


def renorm_inference(norm: dict, stats: dict, x):
    """A batch-renormalisation layer in inference mode: ``(x - mu) / sqrt(var + eps) * scale + bias`` with the
    running statistics, a fixed per-feature affine map (so it factors like the first layer)."""
    return (x - stats["mean"]) * (norm["scale"] * jax.lax.rsqrt(stats["var"] + RENORM_EPS)) + norm["bias"]


def renorm_train(norm: dict, stats: dict, steps, x, momentum: float, warmup: int):
    """A batch-renormalisation layer in training mode (Ioffe 2017, Algorithm 1) on a batch x (N, m).

    With the batch's mean mu_B and variance var_B (biased) and the running mu, var:
    ``r = clip(sigma_B / sigma, 1/3, 3)`` and ``d = clip((mu_B - mu) / sigma, -5, 5)``, both held constant
    in the gradient, and ``x_hat = (x - mu_B) / sigma_B * r + d`` (sigma = sqrt(var + eps)). Before ``warmup``
    training batches ``r = 1, d = 0``: plain batch normalisation (Ioffe and Szegedy 2015). Returns
    ``scale * x_hat + bias`` and the running statistics moved toward the batch's by ``1 - momentum``.
    """
    mu_b = x.mean(axis=0)
    var_b = jnp.maximum((x * x).mean(axis=0) - mu_b * mu_b, 0.0)
    sigma_b = jnp.sqrt(var_b + RENORM_EPS)
    sigma = jnp.sqrt(stats["var"] + RENORM_EPS)
    r = jax.lax.stop_gradient(jnp.clip(sigma_b / sigma, 1.0 / RENORM_R_MAX, RENORM_R_MAX))
    d = jax.lax.stop_gradient(jnp.clip((mu_b - stats["mean"]) / sigma, -RENORM_D_MAX, RENORM_D_MAX))
    warm = steps >= warmup
    x_hat = (x - mu_b) / sigma_b * jnp.where(warm, r, 1.0) + jnp.where(warm, d, 0.0)
    new = {
        "mean": momentum * stats["mean"] + (1.0 - momentum) * jax.lax.stop_gradient(mu_b),
        "var": momentum * stats["var"] + (1.0 - momentum) * jax.lax.stop_gradient(var_b),
    }
    return norm["scale"] * x_hat + norm["bias"], new


def _members(tree, j):
    return jax.tree_util.tree_map(lambda x: x[j], tree)


def _map_members(one, n: int, loop: bool, *trees):
    """``one`` applied to every member's slice of ``trees`` (leading axis E): vmapped, or one after the other."""
    if not loop:
        return jax.vmap(one)(*trees)
    outs = [one(*(_members(t, j) for t in trees)) for j in range(n)]
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *outs)


def norm_mlp_layers_init(key, sizes: Sequence[int]) -> dict:
    """``{"layers", "norms"}`` of a ReLU MLP ``sizes[0] -> ... -> sizes[-1]`` with a batch-renormalisation layer
    on its input and after every hidden activation (scale 1, offset 0)."""
    return {
        "layers": mlp_init(key, sizes),
        "norms": [{"scale": jnp.ones((m,), jnp.float32), "bias": jnp.zeros((m,), jnp.float32)} for m in sizes[:-1]],
    }


def norm_mlp_train(p: dict, stats: list, steps, x, momentum: float, warmup: int):
    """One renormalised ReLU MLP (:func:`norm_mlp_layers_init`) in training mode on a batch x (N, m): its
    output and the new running statistics of every norm (:func:`renorm_train`)."""
    new = []
    for i, layer in enumerate(p["layers"]):
        if i < len(p["norms"]):
            x, st = renorm_train(p["norms"][i], stats[i], steps, x, momentum, warmup)
            new.append(st)
        x = matmul(x, layer["kernel"]) + layer["bias"]
        if i < len(p["layers"]) - 1:
            x = jax.nn.relu(x)
    return x, new


def norm_mlp_inference(p: dict, stats: list, x):
    """The same MLP in inference mode (every norm the fixed affine map of :func:`renorm_inference`)."""
    for i, layer in enumerate(p["layers"]):
        x = matmul(renorm_inference(p["norms"][i], stats[i], x), layer["kernel"]) + layer["bias"]
        if i < len(p["layers"]) - 1:
            x = jax.nn.relu(x)
    return x


def norm_critic_train(critic: NormCritic, params, obs, act, momentum: float, warmup: int, loop: bool = False):
    """Q_j(s, a) of every member in training mode on one batch (N, S), (N, d) -> (E, N), and the new
    running statistics. CrossQ passes ``concat`` of the replay batch and the next states with their
    policy actions, so that both are normalised with the statistics of their mixture."""

    def one(p, s, n):
        x, new = norm_mlp_train(p, s, n, concat_sa(obs, act), momentum, warmup)
        return x[..., 0], new

    return _map_members(one, critic.steps.shape[0], loop, params, critic.stats, critic.steps)


@flax.struct.dataclass
class NormMLP:
    """One renormalised MLP with its running statistics (the Gaussian actor under ``--actor-norm renorm``, as
    CrossQ's actor; docs/algorithm.md §12): ``params`` (trained) as :func:`norm_mlp_layers_init`, ``stats`` the
    running ``{"mean", "var"}`` of every norm's input, ``steps`` the training batches they have seen."""

    params: Any
    stats: Any
    steps: jax.Array


def norm_mlp_init(key, sizes: Sequence[int]) -> NormMLP:
    stats = [{"mean": jnp.zeros((m,), jnp.float32), "var": jnp.ones((m,), jnp.float32)} for m in sizes[:-1]]
    return NormMLP(norm_mlp_layers_init(key, sizes), stats, jnp.zeros((), jnp.int32))


def concat_sa(obs, act):
    """``concat[s, a]`` with the batch shapes of both broadcast together: (..., S), (..., d) -> (..., S + d)."""
    shape = jnp.broadcast_shapes(obs.shape[:-1], act.shape[:-1])
    return jnp.concatenate(
        [jnp.broadcast_to(obs, shape + obs.shape[-1:]), jnp.broadcast_to(act, shape + act.shape[-1:])], axis=-1
    )


def _norm_critic_apply(critic: NormCritic, obs, act):
    """Reference Q_j(s, a) in inference mode: (..., S), (..., d) -> (E, ...)."""

    return jax.vmap(lambda p, s: norm_mlp_inference(p, s, concat_sa(obs, act))[..., 0])(critic.params, critic.stats)


def _norm_critic_obs_features(critic: NormCritic, obs):
    s = obs.shape[-1]

    def one(p, st):
        n0 = jax.tree_util.tree_map(lambda x: x[:s], p["norms"][0])
        x = renorm_inference(n0, jax.tree_util.tree_map(lambda x: x[:s], st[0]), obs)
        return matmul(x, p["layers"][0]["kernel"][:s]) + p["layers"][0]["bias"]

    return jax.vmap(one)(critic.params, critic.stats)


def _norm_critic_head(critic: NormCritic, h0, act, loop: bool):
    d = act.shape[-1]

    def one(p, st, h):
        n0 = jax.tree_util.tree_map(lambda x: x[-d:], p["norms"][0])
        a = renorm_inference(n0, jax.tree_util.tree_map(lambda x: x[-d:], st[0]), act)
        x = jax.nn.relu(matmul(a, p["layers"][0]["kernel"][-d:]) + h)
        rest = {"layers": p["layers"][1:], "norms": p["norms"][1:]}
        return norm_mlp_inference(rest, st[1:], x)[..., 0]

    return _map_members(one, critic.steps.shape[0], loop, critic.params, critic.stats, h0)

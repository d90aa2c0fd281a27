"""The learner and its policies: critic target, compile-once update, exploration extensions, save/load."""

import json
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import serialization

from conftest import TINY_NETS
from maxentdp import diffusion as dfn
from maxentdp import networks as nets
from maxentdp.config import make_config
from maxentdp.learner import RMS, Learner, alpha_loss, soft_target, ucb_select

OBS, ACT = 5, 2
TINY = dict(TINY_NETS, env="Pendulum-v1", rnd_hidden=(32,), rnd_embed=8, steps=100, start_steps=20)


def tiny(**kw):
    return make_config("paper", **{**TINY, **kw})


def batch(key=0, B=16, term=None):
    r = np.random.default_rng(key)
    return {
        "obs": r.normal(size=(B, OBS)).astype(np.float32),
        "action": r.uniform(-1, 1, (B, ACT)).astype(np.float32),
        "reward": r.normal(size=B).astype(np.float32),
        "next_obs": r.normal(size=(B, OBS)).astype(np.float32),
        "terminated": (np.zeros(B) if term is None else term).astype(np.float32),
    }


def test_soft_target_by_hand():
    r = jnp.array([1.0, 2.0, -1.0])
    term = jnp.array([0.0, 1.0, 0.0])  # the third transition was *truncated*: it still bootstraps
    q = jnp.array([10.0, 10.0, 4.0])
    lp = jnp.array([-2.0, 5.0, 1.0])
    y = soft_target(r, term, q, lp, 0.5, 0.9)
    # 1 + 0.9 (10 + 1) ; 2 (terminal) ; -1 + 0.9 (4 - 0.5)
    np.testing.assert_allclose(y, [10.9, 2.0, 2.15], rtol=1e-6)
    y0 = soft_target(r, term, q, lp, 0.5, 0.9, entropy_backup=False)
    np.testing.assert_allclose(y0, [10.0, 2.0, 2.6], rtol=1e-6)


@pytest.mark.slow  # ~20 s on 2 cores: beyond the fast tier's budget
def test_update_compiles_once_and_changes_everything():
    ag = Learner(tiny(auto_alpha=True, rnd=True), OBS, ACT)
    st = ag.init(jax.random.PRNGKey(0))
    a0 = jax.tree_util.tree_map(np.asarray, st.actor)
    c0 = jax.tree_util.tree_map(np.asarray, st.critic)
    la0 = float(st.log_alpha)
    for i in range(6):
        st, m = ag.update(st, batch(i))
    assert ag.trace_count == 1
    assert int(st.step) == 6 and bool(m["ok"])
    assert not np.allclose(a0["main"][0]["kernel"], st.actor["main"][0]["kernel"])
    assert not np.allclose(c0[0]["kernel"], st.critic[0]["kernel"])
    assert float(st.log_alpha) != la0
    assert list(ag.metric_names) == [k for k in m if k != "ok"]  # the update's order, once
    assert ag.trace_count == 1


def test_metric_names_come_from_the_update_in_the_format_1_column_order():
    # The names are read off the update (no hand-written list); their order is metrics.csv's, as in the
    # committed format-1 run; reading them neither compiles nor counts as a compilation of the update.
    from pathlib import Path

    from maxentdp.rundir import read_run_config

    fixture = Path(__file__).parent / "fixtures" / "run_v1"
    info = json.loads((fixture / "config.json").read_text())
    ag = Learner(read_run_config(fixture), info["obs_dim"], info["act_dim"])
    header = (fixture / "metrics.csv").read_text().splitlines()[0].split(",")
    assert list(ag.metric_names) == header[1 : header.index("train/episode_return")]
    full = Learner(tiny(auto_alpha=True, rnd=True), OBS, ACT)
    assert full.metric_names[-4:] == (
        "temperature/alpha_loss",
        "explore/rnd_bonus",
        "explore/rnd_bonus_raw",
        "explore/rnd_loss",
    )
    assert full.trace_count == 0
    full.update(full.init(jax.random.PRNGKey(0)), batch(0))
    assert full.trace_count == 1


@pytest.mark.slow  # ~13 s on 2 cores: beyond the fast tier's budget
def test_update_target_uses_min_of_two_target_critics():
    # Make critic 1's target output much larger than critic 0's: the critic target must follow the min.
    ag = Learner(tiny(entropy_backup=False), OBS, ACT)
    st = ag.init(jax.random.PRNGKey(1))
    tgt = jax.tree_util.tree_map(lambda x: x, st.critic_target)
    tgt[-1]["bias"] = tgt[-1]["bias"].at[0, 0].set(100.0).at[1, 0].set(-100.0)
    st = st.replace(critic_target=tgt)
    b = batch(3)
    st2, m = ag.update(st, b)
    # target_mean = mean(r) + gamma * mean(min_j Qbar_j) ; min is member 1 (bias -100)
    assert float(m["train/target_mean"]) < float(np.mean(b["reward"])) - 0.99 * 90


def test_ucb_select_by_hand():
    qs = jnp.array([[1.0, 2.0, 0.0], [1.0, 2.0, 3.0]])  # (E=2, M=3): means 1, 2, 1.5 ; stds 0, 0, 1.5
    i0, _ = ucb_select(qs, 0.0)
    i1, sd = ucb_select(qs, 1.0)
    assert int(i0) == 1  # mean only
    assert int(i1) == 2  # 1.5 + 1.5 > 2
    np.testing.assert_allclose(sd, [0.0, 0.0, 1.5])


@pytest.mark.slow  # ~21 s on 2 cores: beyond the fast tier's budget
def test_ucb_zero_is_the_baseline_and_positive_picks_the_best_candidate():
    obs = jnp.asarray(np.random.default_rng(0).normal(size=OBS), jnp.float32)
    base = Learner(tiny(), OBS, ACT)
    st = base.init(jax.random.PRNGKey(0))
    _, a_base, info = base.act(st, obs)
    assert info == {}
    k = jax.random.split(st.key)[1]
    np.testing.assert_array_equal(a_base, base.policy.sample(st.actor, obs[None], k)[0])
    zero = Learner(tiny(ucb_coef=0.0, critics=2), OBS, ACT)
    np.testing.assert_array_equal(zero.act(st, obs)[1], a_base)

    ucb = Learner(tiny(ucb_coef=0.7, ucb_candidates=6, critics=5), OBS, ACT)
    st5 = ucb.init(jax.random.PRNGKey(0))
    _, a, info = ucb.act(st5, obs)
    k = jax.random.split(st5.key)[1]
    cands = ucb.policy.sample(st5.actor, jnp.broadcast_to(obs, (6, OBS)), k)
    qs = nets.critic_apply(st5.critic, jnp.broadcast_to(obs, (6, OBS)), cands)
    score = qs.mean(0) + 0.7 * qs.std(0)
    np.testing.assert_allclose(a, cands[int(jnp.argmax(score))], atol=1e-6)
    np.testing.assert_allclose(info["explore/ucb_bonus"], 0.7 * qs.std(0)[int(jnp.argmax(score))], rtol=1e-4)


def test_alpha_gradient_by_hand():
    logp = jnp.array([1.0, 3.0])  # entropy -2 ; target -1 -> entropy below target
    g = jax.grad(alpha_loss)(jnp.log(0.5), logp, -1.0)
    # dJ/dlog_alpha = -alpha * (mean(logp) + H) = -0.5 * (2 - 1)
    np.testing.assert_allclose(g, -0.5, rtol=1e-6)
    np.testing.assert_allclose(jax.grad(alpha_loss)(jnp.log(2.0), jnp.array([-4.0]), -1.0), 10.0, rtol=1e-6)


@pytest.mark.parametrize("sig,direction", [(0.05, +1), (0.6, -1)])
def test_autotuning_moves_alpha_toward_the_target_entropy(sig, direction):
    # A 2-d Gaussian policy with the exact noise predictor: entropy d/2 log(2 pi e sig^2).
    # sig = 0.05 -> entropy -3.2 < target -2 : alpha must rise ; sig = 0.6 -> 1.82 > -2 : alpha must fall.
    import optax

    mu = jnp.zeros(2)

    def eps_fn(a_t, logsnr):
        ab = jax.nn.sigmoid(logsnr)[..., None]
        return jnp.sqrt(1 - ab) * (a_t - jnp.sqrt(ab) * mu) / (ab * sig**2 + 1 - ab)

    a = jnp.clip(sig * jax.random.normal(jax.random.PRNGKey(0), (256, 2)), -0.99, 0.99)
    logp = dfn.log_prob(eps_fn, jax.random.PRNGKey(1), a, 20, 20, "midpoint")
    la = jnp.log(0.1)
    tx = optax.adam(1e-2)
    opt = tx.init(la)
    for _ in range(20):
        g = jax.grad(alpha_loss)(la, logp, -2.0)
        u, opt = tx.update(g, opt)
        la = la + u
    assert np.sign(float(la) - np.log(0.1)) == direction


def test_rms_update_matches_numpy():
    r = np.random.default_rng(0)
    x1, x2 = r.normal(2.0, 3.0, (50, 3)), r.normal(-1.0, 0.5, (70, 3))
    rms = RMS.create((3,)).update(jnp.asarray(x1)).update(jnp.asarray(x2))
    allx = np.concatenate([x1, x2])
    np.testing.assert_allclose(rms.mean, allx.mean(0), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(rms.var, allx.var(0), rtol=1e-3)
    np.testing.assert_allclose(rms.count, 120.0001, rtol=1e-6)


def test_rnd_bonus_falls_on_seen_observations_and_target_is_fixed():
    ag = Learner(tiny(rnd=True, rnd_norm="none", rnd_lr=1e-3), OBS, ACT)
    st = ag.init(jax.random.PRNGKey(0))
    rs = st.rnd
    tgt0 = jax.tree_util.tree_map(np.asarray, rs.target)
    r = np.random.default_rng(0)
    seen = jnp.asarray(r.normal(size=(64, OBS)), jnp.float32)
    novel = jnp.asarray(r.normal(size=(64, OBS)) + 4.0, jnp.float32)
    step = jax.jit(ag._rnd_step)
    _, b_first, _ = step(rs, seen)
    for _ in range(300):
        rs, b, _ = step(rs, seen)
    _, b_novel, _ = jax.jit(lambda s, o: ag._rnd_step(s, o))(rs, novel)
    assert float(b.mean()) < 0.3 * float(b_first.mean())
    assert float(b_novel.mean()) > 3 * float(b.mean())
    for x, y in zip(jax.tree_util.tree_leaves(tgt0), jax.tree_util.tree_leaves(rs.target)):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_allclose(rs.obs_rms.mean, np.asarray(seen).mean(0), atol=1e-3)


def test_rnd_std_normalisation_divides_by_running_std():
    ag = Learner(tiny(rnd=True, rnd_norm="std"), OBS, ACT)
    st = ag.init(jax.random.PRNGKey(0))
    obs = jnp.asarray(np.random.default_rng(1).normal(size=(32, OBS)), jnp.float32)
    new, bonus, m = ag._rnd_step(st.rnd, obs)
    raw = m["explore/rnd_bonus_raw"]
    np.testing.assert_allclose(bonus.mean(), raw / np.sqrt(float(new.bonus_rms.var) + 1e-8), rtol=1e-4)


SAVE_LOAD = textwrap.dedent("""
    import sys, json, jax, numpy as np
    from flax import serialization
    sys.path.insert(0, {tests!r})
    from test_agent import tiny, batch, OBS, ACT
    from maxentdp.learner import Learner
    ag = Learner(tiny(auto_alpha=True, rnd=True), OBS, ACT)
    st = serialization.from_bytes(ag.init(jax.random.PRNGKey(9)), open({path!r}, 'rb').read())
    _, a, _ = ag.act(st, jax.numpy.ones(OBS))
    st, m = ag.update(st, batch(7))
    print(json.dumps({{"a": np.asarray(a).tolist(), "crit": float(m["train/critic_loss"]),
                      "k": np.asarray(st.actor["main"][0]["kernel"]).ravel()[:5].tolist()}}))
""")


@pytest.mark.slow  # ~14 s on 2 cores: beyond the fast tier's budget
def test_save_load_in_a_fresh_process_gives_the_same_action_and_update(tmp_path):
    ag = Learner(tiny(auto_alpha=True, rnd=True), OBS, ACT)
    st = ag.init(jax.random.PRNGKey(0))
    for i in range(3):
        st, _ = ag.update(st, batch(i))
    path = tmp_path / "agent.msgpack"
    path.write_bytes(serialization.to_bytes(st))
    _, a, _ = ag.act(st, jnp.ones(OBS))
    st2, m = ag.update(st, batch(7))
    import os

    out = subprocess.run(
        [sys.executable, "-c", SAVE_LOAD.format(tests=os.path.dirname(__file__), path=str(path))],
        capture_output=True,
        text=True,
        check=True,
    )
    got = json.loads(out.stdout.strip().splitlines()[-1])
    np.testing.assert_array_equal(np.asarray(a), np.asarray(got["a"], np.float32))
    assert got["crit"] == float(m["train/critic_loss"])
    np.testing.assert_array_equal(
        np.asarray(st2.actor["main"][0]["kernel"]).ravel()[:5], np.asarray(got["k"], np.float32)
    )


@pytest.mark.slow  # ~12 s on 2 cores: beyond the fast tier's budget
def test_chunked_logprob_equals_the_unchunked_reference():
    ag = Learner(tiny(logprob_samples=5, logprob_steps=6), OBS, ACT)
    st = ag.init(jax.random.PRNGKey(0))
    obs = jnp.asarray(np.random.default_rng(0).normal(size=(7, OBS)), jnp.float32)
    a = jnp.asarray(np.random.default_rng(1).uniform(-1, 1, (7, ACT)), jnp.float32)
    ag.policy.chunk_logprob = True
    fast = ag.policy.log_prob(st.actor, obs, a, jax.random.PRNGKey(2))
    ag.policy.chunk_logprob = False
    plain = ag.policy.log_prob(st.actor, obs, a, jax.random.PRNGKey(2))
    # and both against the literal reference: concat-input network and the same noise
    ref = dfn.log_prob(
        lambda x, l: nets.noise_apply(st.actor, obs[:, None, :], x, l), jax.random.PRNGKey(2), a, 5, 6, "paper"
    )
    np.testing.assert_allclose(fast, plain, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(fast, ref, rtol=1e-5, atol=1e-4)


@pytest.mark.slow  # ~47 s on 2 cores: beyond the fast tier's budget
@pytest.mark.parametrize("extra", [{}, {"critics": 5, "critic_subset": 2, "ucb_coef": 0.1, "auto_alpha": True}])
def test_blocked_and_flat_layouts_make_the_same_update(extra):
    # The CPU layout (log-probability per grid step, QNE in blocks of candidates, critics one after the
    # other) against the accelerator layout (one batch each, critics vmapped): same state, batch and key.
    c = tiny(qne_candidates=1024, logprob_samples=4, logprob_steps=5, batch_size=16, **extra)
    blocked, flat = Learner(c, OBS, ACT, layout="blocked"), Learner(c, OBS, ACT, layout="flat")
    assert blocked.policy.qne_chunk(16, 1024) == 8 and flat.policy.qne_chunk(16, 1024) == 16  # two blocks of 8
    assert blocked.loop_critics and blocked.policy.chunk_logprob and blocked.policy.loop_critics
    assert not (flat.loop_critics or flat.policy.chunk_logprob or flat.policy.loop_critics)
    st = blocked.init(jax.random.PRNGKey(0))
    b = batch(3)
    s1, m1 = jax.jit(blocked._update)(st, b)
    s2, m2 = jax.jit(flat._update)(st, b)
    for k in m1:
        np.testing.assert_allclose(m1[k], m2[k], rtol=2e-5, atol=2e-5, err_msg=k)
    for x, y in zip(jax.tree_util.tree_leaves(s1), jax.tree_util.tree_leaves(s2)):
        np.testing.assert_allclose(x, y, rtol=2e-5, atol=2e-6)


@pytest.mark.slow  # ~100 s on 2 cores: it compiles the update over two seeds in both layouts
def test_seeds_mapped_one_after_the_other_equal_the_vmapped_seeds():
    # update_many / act_many: lax.map over the seed axis (blocked layout) against vmap (flat layout).
    c = tiny(critics=3, ucb_coef=0.1)
    blocked, flat = Learner(c, OBS, ACT, layout="blocked"), Learner(c, OBS, ACT, layout="flat")
    states = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[blocked.init(jax.random.PRNGKey(i)) for i in (0, 5)])
    b = {k: np.stack([v, v[::-1]]) for k, v in batch(1).items()}
    s1, m1 = blocked.update_many(jax.tree_util.tree_map(jnp.copy, states), b)
    s2, m2 = flat.update_many(jax.tree_util.tree_map(jnp.copy, states), b)
    for k in m1:
        np.testing.assert_allclose(m1[k], m2[k], rtol=2e-5, atol=2e-5, err_msg=k)
    obs = jnp.ones((2, OBS))
    _, a1, i1 = blocked.act_many(s1, obs)
    _, a2, i2 = flat.act_many(s1, obs)
    assert a1.shape == (2, ACT)
    np.testing.assert_allclose(a1, a2, rtol=1e-5, atol=1e-5)


def test_unknown_layout_is_refused():
    with pytest.raises(ValueError, match="layout"):
        Learner(tiny(), OBS, ACT, layout="sideways")


def test_fast_sampler_equals_the_reference_network():
    ag = Learner(tiny(), OBS, ACT)
    st = ag.init(jax.random.PRNGKey(0))
    obs = jnp.asarray(np.random.default_rng(0).normal(size=(9, OBS)), jnp.float32)
    T = ag.cfg.diffusion_steps
    ls = dfn.sampler_logsnr(T)
    ref = dfn.ddpm_sample(
        lambda x, i: nets.noise_apply(st.actor, obs, x, jnp.full(x.shape[:-1], ls[i])),
        jax.random.PRNGKey(4),
        (9, ACT),
        T,
    )
    np.testing.assert_allclose(ag.policy.sample(st.actor, obs, jax.random.PRNGKey(4)), ref, atol=1e-5)


@pytest.mark.slow  # ~24 s on 2 cores: beyond the fast tier's budget
@pytest.mark.parametrize("K", [16, 2048])  # 2048 candidates -> blocks of 4 states (the chunked path)
def test_qne_fast_path_equals_reference(K):
    ag = Learner(tiny(qne_candidates=K), OBS, ACT)
    assert (ag.policy.qne_chunk(16, K) < 16) == (K == 2048)
    st = ag.init(jax.random.PRNGKey(0))
    b = batch(1)
    obs, act = jnp.asarray(b["obs"]), jnp.asarray(b["action"])
    a_t, ab, _ = dfn.noise_actions(jax.random.PRNGKey(5), act)
    fast, _ = ag.policy.actor_target(st.critic_target, obs, a_t, ab, 0.05, jax.random.PRNGKey(6), jax.random.PRNGKey(7))
    eps_k, a0 = dfn.qne_candidates(jax.random.PRNGKey(6), a_t, ab, K)
    q = nets.critic_apply(st.critic_target, obs[:, None, :], a0).min(axis=0)
    ref, _ = dfn.qne_target(q, eps_k, 0.05)
    np.testing.assert_allclose(fast, ref, rtol=1e-4, atol=1e-5)


@pytest.mark.slow  # ~29 s on 2 cores: beyond the fast tier's budget
def test_sac_policy_density_and_update():
    from maxentdp.policies.gaussian import GaussianPolicy

    ag = Learner(tiny(algo="sac"), OBS, ACT)
    assert isinstance(ag.policy, GaussianPolicy) and ag.cfg.auto_alpha  # SAC always tunes its temperature
    st = ag.init(jax.random.PRNGKey(0))
    obs = jnp.asarray(np.random.default_rng(0).normal(size=(64, OBS)), jnp.float32)
    a, logp = ag.policy.rsample(st.actor, obs, jax.random.PRNGKey(1))
    assert float(jnp.max(jnp.abs(a))) < 1.0
    # the change-of-variables density of the sample equals the density evaluated at the action
    np.testing.assert_allclose(ag.policy.log_prob(st.actor, obs, a, None), logp, rtol=1e-3, atol=1e-3)
    # and integrates to one: a 1-d check on a grid for one state
    ag1 = Learner(tiny(algo="sac"), OBS, 1)
    st1 = ag1.init(jax.random.PRNGKey(2))
    grid = jnp.linspace(-0.9999, 0.9999, 20001)[:, None]
    dens = jnp.exp(ag1.policy.log_prob(st1.actor, jnp.broadcast_to(obs[0], (20001, OBS)), grid, None))
    assert abs(float(jnp.trapezoid(dens, grid[:, 0])) - 1.0) < 0.01
    for i in range(3):
        st, m = ag.update(st, batch(i))
    assert ag.trace_count == 1 and bool(m["ok"])
    assert list(ag.metric_names) == [k for k in m if k != "ok"]


def _dot_lines(agent, st, b):
    text = jax.jit(agent._update).lower(st, b).as_text()
    return [line for line in text.splitlines() if "stablehlo.dot_general" in line]


@pytest.mark.slow  # ~12 s on 2 cores: beyond the fast tier's budget
@pytest.mark.parametrize(
    "precision,marker", [("float32", "precision = [HIGHEST, HIGHEST]"), ("tensorfloat32", "precision = [HIGH, HIGH]")]
)
def test_every_product_of_the_update_carries_the_configured_precision(precision, marker):
    # float32 (the default) must be *asked for*: JAX's default precision computes float32 products with
    # TF32 on recent NVIDIA GPUs. The lowered update is the same program on every platform, so this CPU
    # test checks what a GPU would be told, backward passes included.
    ag = Learner(tiny(auto_alpha=True, critics=3, matmul_precision=precision), OBS, ACT)
    lines = _dot_lines(ag, ag.init(jax.random.PRNGKey(0)), batch(0))
    assert len(lines) > 20
    assert all(marker in line for line in lines), [x for x in lines if marker not in x][:3]


@pytest.mark.slow  # ~34 s on 2 cores: beyond the fast tier's budget
def test_bfloat16_products_round_the_operands_and_stay_close_to_float32():
    c32, c16 = tiny(), tiny(matmul_precision="bfloat16")
    a32, a16 = Learner(c32, OBS, ACT), Learner(c16, OBS, ACT)
    st = a32.init(jax.random.PRNGKey(0))
    lines = _dot_lines(a16, st, batch(0))

    def bf16_products(lines):  # bf16 operands, float32 results
        return [x for x in lines if "xbf16>, tensor<" in x and x.rstrip().endswith("xf32>")]

    assert bf16_products(lines), lines[:3]
    sac = Learner(tiny(algo="sac", matmul_precision="bfloat16"), OBS, ACT)  # the SAC baseline: the same products
    assert bf16_products(_dot_lines(sac, sac.init(jax.random.PRNGKey(0)), batch(0)))
    b = batch(0)
    s32, m32 = jax.jit(a32._update)(st, b)
    s16, m16 = jax.jit(a16._update)(st, b)
    assert float(m32["train/critic_loss"]) != float(m16["train/critic_loss"])  # the setting took effect
    for k in ("train/critic_loss", "train/actor_loss", "train/q_mean", "train/logp_next"):
        np.testing.assert_allclose(m16[k], m32[k], rtol=3e-2, atol=3e-2, err_msg=k)
    # Outside any agent function the networks compute in float32.
    x, w = jnp.linspace(-1, 1, 12).reshape(3, 4), jnp.linspace(0, 1, 20).reshape(4, 5)
    np.testing.assert_allclose(nets.matmul(x, w), np.asarray(x) @ np.asarray(w), rtol=1e-6)
    with pytest.raises(ValueError, match="matmul precision"):
        with nets.matmul_precision("float16"):
            pass

"""CrossQ's critics (Bhatt et al. 2024): batch renormalisation against hand computations, the factored inference
path against the reference, and the learner's update without target networks and with a policy delay."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import TINY_NETS
from maxentdp import checkpoint
from maxentdp import networks as nets
from maxentdp.config import ConfigError, make_config, validate
from maxentdp.learner import Learner

EPS = nets.RENORM_EPS


def test_renorm_is_batch_norm_during_warmup():
    x = jax.random.normal(jax.random.PRNGKey(0), (64, 5)) * 3.0 + 2.0
    norm = {"scale": jnp.full((5,), 2.0), "bias": jnp.full((5,), 0.5)}
    stats = {"mean": jnp.full((5,), 7.0), "var": jnp.full((5,), 9.0)}  # ignored before the warm-up ends
    y, new = nets.renorm_train(norm, stats, jnp.asarray(3), x, momentum=0.9, warmup=10)
    xn = np.asarray(x, np.float64)
    mu, var = xn.mean(0), xn.var(0)
    np.testing.assert_allclose(np.asarray(y), 2.0 * (xn - mu) / np.sqrt(var + EPS) + 0.5, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(new["mean"]), 0.9 * 7.0 + 0.1 * mu, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(new["var"]), 0.9 * 9.0 + 0.1 * var, rtol=1e-5)


def test_renorm_after_warmup_by_hand_with_clipped_r_and_d():
    # one feature with running (mu, var) = (0, 1) and a batch of mean 10 and std 0.1: r = 0.1 / 1 -> clipped to 1/3,
    # d = 10 / 1 -> clipped to 5; a second feature inside the clips.
    base = np.array([-1.0, 1.0] * 8)
    x = np.stack([10.0 + 0.1 * base, 0.5 + 2.0 * base], axis=1).astype(np.float32)
    norm = {"scale": jnp.ones(2), "bias": jnp.zeros(2)}
    stats = {"mean": jnp.array([0.0, 0.0]), "var": jnp.array([1.0, 1.0])}
    y, _ = nets.renorm_train(norm, stats, jnp.asarray(10), jnp.asarray(x), momentum=0.99, warmup=10)
    mu, var = x.astype(np.float64).mean(0), x.astype(np.float64).var(0)
    sb, s = np.sqrt(var + EPS), np.sqrt(1.0 + EPS)
    r = np.clip(sb / s, 1 / 3, 3)
    d = np.clip((mu - 0.0) / s, -5, 5)
    assert r[0] == pytest.approx(1 / 3) and d[0] == pytest.approx(5.0)
    assert 1 / 3 < r[1] < 3 and -5 < d[1] < 5
    np.testing.assert_allclose(np.asarray(y), (x - mu) / sb * r + d, rtol=1e-4, atol=1e-4)


def test_renorm_r_and_d_carry_no_gradient():
    """With r, d held constant the Jacobian is batch norm's times r (Ioffe 2017): the gradient of sum(w * y)
    equals r times batch norm's gradient."""
    x = jax.random.normal(jax.random.PRNGKey(1), (32, 3)) * 2.0 + 1.0
    w = jax.random.normal(jax.random.PRNGKey(2), (32, 3))
    norm = {"scale": jnp.ones(3), "bias": jnp.zeros(3)}
    stats = {"mean": jnp.zeros(3), "var": jnp.full((3,), 2.0)}

    def f(x, steps):
        return jnp.sum(w * nets.renorm_train(norm, stats, jnp.asarray(steps), x, 0.99, warmup=5)[0])

    g_bn, g_rn = jax.grad(f)(x, 0), jax.grad(f)(x, 5)
    r = np.clip(np.sqrt(np.asarray(x).var(0) + EPS) / np.sqrt(2.0 + EPS), 1 / 3, 3)
    np.testing.assert_allclose(np.asarray(g_rn), np.asarray(g_bn) * r, rtol=1e-4, atol=1e-5)


def test_inference_mode_is_the_running_statistics_affine_map():
    norm = {"scale": jnp.array([2.0]), "bias": jnp.array([1.0])}
    stats = {"mean": jnp.array([3.0]), "var": jnp.array([4.0])}
    y = nets.renorm_inference(norm, stats, jnp.array([[5.0]]))
    assert float(y[0, 0]) == pytest.approx(2.0 * (5.0 - 3.0) / np.sqrt(4.0 + EPS) + 1.0, rel=1e-6)


def _trained_norm_critic(E=2, S=3, d=2, hidden=(16, 8)):
    c = nets.norm_critic_init(jax.random.PRNGKey(0), E, S, d, hidden)
    # move the statistics and the scales off their initial values, so that every term is exercised
    for _ in range(3):
        o = jax.random.normal(jax.random.PRNGKey(len(str(c.steps))), (40, S)) * 2 + 1
        a = jnp.tanh(jax.random.normal(jax.random.PRNGKey(7), (40, d)))
        _, stats = nets.norm_critic_train(c, c.params, o, a, 0.5, warmup=1)
        c = nets.NormCritic(c.params, stats, c.steps + 1)
    params = jax.tree_util.tree_map(lambda x: x * 1.1 + 0.01, c.params)
    return nets.NormCritic(params, c.stats, c.steps)


@pytest.mark.slow  # ~24 s on 2 cores: beyond the fast tier's budget
@pytest.mark.parametrize("loop", [False, True])
def test_factored_inference_path_equals_the_reference(loop):
    c = _trained_norm_critic()
    obs = jax.random.normal(jax.random.PRNGKey(3), (5, 3))
    a = jnp.tanh(jax.random.normal(jax.random.PRNGKey(4), (5, 7, 2)))  # K = 7 candidates per state
    ref = nets.critic_apply(c, obs[:, None, :], a)
    fast = nets.critic_head(c, nets.critic_obs_features(c, obs)[:, :, None, :], a, loop)
    assert ref.shape == (2, 5, 7)
    np.testing.assert_allclose(np.asarray(fast), np.asarray(ref), rtol=1e-5, atol=1e-5)


@pytest.mark.slow  # ~14 s on 2 cores: beyond the fast tier's budget
def test_training_mode_with_the_batch_statistics_equals_inference_mode():
    """After warm-up, with running statistics equal to the batch's, r = 1 and d = 0 (up to eps), so training mode
    computes what inference mode does -- the two paths are one network."""
    c = _trained_norm_critic(E=1)
    obs = jax.random.normal(jax.random.PRNGKey(5), (64, 3))
    a = jnp.tanh(jax.random.normal(jax.random.PRNGKey(6), (64, 2)))
    # statistics of every layer's input on this very batch: momentum 0 copies them in one pass per layer
    for _ in range(len(c.stats)):
        _, stats = nets.norm_critic_train(c, c.params, obs, a, 0.0, warmup=10**9)
        c = nets.NormCritic(c.params, stats, c.steps)
    c = nets.NormCritic(c.params, c.stats, jnp.full_like(c.steps, 10))
    q_train, _ = nets.norm_critic_train(c, c.params, obs, a, 0.99, warmup=10)
    np.testing.assert_allclose(np.asarray(q_train), np.asarray(nets.critic_apply(c, obs, a)), rtol=1e-3, atol=1e-3)


def tiny(**kw):
    return make_config("paper", **{**TINY_NETS, "env": "Pendulum-v1", "critic_style": "crossq", **kw})


def batch(key=0, B=16, S=3, d=1):
    k = jax.random.split(jax.random.PRNGKey(key), 4)
    return {
        "obs": jax.random.normal(k[0], (B, S)),
        "action": jnp.tanh(jax.random.normal(k[1], (B, d))),
        "reward": jax.random.normal(k[2], (B,)),
        "next_obs": jax.random.normal(k[3], (B, S)),
        "terminated": jnp.zeros((B,)),
    }


def _copy(tree):
    """A copy that survives the update's donation of its input state."""
    return jax.tree_util.tree_map(jnp.copy, tree)


def _leaves_equal(a, b) -> bool:
    return all(bool(jnp.array_equal(x, y)) for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


@pytest.mark.slow  # ~28 s on 2 cores: beyond the fast tier's budget
@pytest.mark.parametrize("algo", ["sac", "maxentdp"])
def test_crossq_update_has_no_target_network_and_moves_the_statistics(algo):
    agent = Learner(tiny(algo=algo), 3, 1)
    st = agent.init(jax.random.PRNGKey(0))
    assert isinstance(st.critic, nets.NormCritic)
    st1, m = agent.update(st, batch())
    assert bool(m["ok"]) and int(st1.critic.steps[0]) == 1
    assert st1.critic_target is not None and _leaves_equal(st1.critic_target, st1.critic)  # 'online': no copy
    assert not _leaves_equal(st1.critic.stats, agent.init(jax.random.PRNGKey(0)).critic.stats)
    st2, _ = agent.update(st1, batch(1))
    assert agent.trace_count == 1 and int(st2.critic.steps[0]) == 2


def test_crossq_target_is_the_joint_batch_soft_backup():
    """y = r + gamma (min_j Q_j(s', a') - alpha log pi(a'|s')) with Q from the joint-batch forward pass (training
    mode) and the train/target_mean metric reports its mean."""
    cfg = tiny(algo="sac")
    agent = Learner(cfg, 3, 1)
    st = agent.init(jax.random.PRNGKey(0))
    b = batch()
    _, m = agent.update(_copy(st), b)
    key, k_next, k_lp, k_sub, *_ = jax.random.split(st.key, 7)
    a_next, logp = agent.policy.sample_logp(st.actor, b["next_obs"], k_next, k_lp)
    c = agent.cfg
    qq, _ = nets.norm_critic_train(
        st.critic,
        st.critic.params,
        jnp.concatenate([b["obs"], b["next_obs"]]),
        jnp.concatenate([b["action"], a_next]),
        c.renorm_momentum,
        c.renorm_warmup,
    )
    y = b["reward"] + c.gamma * (qq[:, 16:].min(axis=0) - c.temperature * logp)
    assert float(m["train/target_mean"]) == pytest.approx(float(y.mean()), rel=1e-4, abs=1e-4)


@pytest.mark.slow  # ~13 s on 2 cores: beyond the fast tier's budget
def test_polyak_weights_critic_is_a_slow_copy():
    agent = Learner(tiny(weights_critic="polyak"), 3, 1)
    st = agent.init(jax.random.PRNGKey(0))
    st1, _ = agent.update(_copy(st), batch())
    tau = agent.cfg.tau
    for t, c0, c1 in zip(*(jax.tree_util.tree_leaves(x.params) for x in (st1.critic_target, st.critic, st1.critic))):
        np.testing.assert_allclose(np.asarray(t), np.asarray((1 - tau) * c0 + tau * c1), rtol=1e-5, atol=1e-7)


@pytest.mark.slow  # ~13 s on 2 cores: beyond the fast tier's budget
def test_policy_delay_trains_the_actor_every_third_update_and_holds_its_metrics():
    agent = Learner(tiny(algo="sac", policy_delay=3, auto_alpha=True), 3, 1)
    st = agent.init(jax.random.PRNGKey(0))
    seen, losses = [], []
    for i in range(4):
        new, m = agent.update(_copy(st), batch(i))
        seen.append((not _leaves_equal(new.actor, st.actor), not _leaves_equal(new.log_alpha, st.log_alpha)))
        losses.append((float(m["train/actor_loss"]), float(m["temperature/alpha_loss"])))
        st = new
    assert seen == [(True, True), (False, False), (False, False), (True, True)]
    # the skipped updates report the metrics of update 0's actor step; update 3 its own
    assert losses[1] == losses[0] == losses[2] != losses[3]
    assert agent.trace_count == 1


@pytest.mark.slow  # ~9 s on 2 cores: beyond the fast tier's budget
def test_crossq_state_round_trips_through_a_checkpoint(tmp_path):
    agent = Learner(tiny(algo="sac", policy_delay=2), 3, 1)
    st, _ = agent.update(agent.init(jax.random.PRNGKey(0)), batch())
    checkpoint.save(tmp_path, checkpoint.CheckpointMeta(1), st, {"x": np.zeros(1)}, keep=1)
    _, back, _ = checkpoint.load_latest(tmp_path, agent.init(jax.random.PRNGKey(1)))[:3]
    assert _leaves_equal(back, st)


def test_beta1_options_default_to_adams_and_are_validated():
    assert make_config("paper").critic_beta1 == 0.9 == make_config("paper").actor_beta1
    with pytest.raises(ConfigError, match="critic-beta1"):
        validate(make_config("paper", critic_beta1=1.0))
    with pytest.raises(ConfigError, match="policy-delay"):
        validate(make_config("paper", policy_delay=0))


@pytest.mark.slow  # ~16 s on 2 cores: beyond the fast tier's budget
def test_renorm_actor_trains_its_statistics_and_acts_with_them(tmp_path):
    """--actor-norm renorm (CrossQ's actor): the actor loss runs in training mode and moves the running
    statistics by the batch's (momentum m: mu <- m mu + (1 - m) mean(obs) on the input norm); acting, the
    critic target's next actions and evaluation use inference mode; the state round-trips a checkpoint."""
    agent = Learner(tiny(algo="sac", actor_norm="renorm"), 3, 1)
    st = agent.init(jax.random.PRNGKey(0))
    assert isinstance(st.actor, nets.NormMLP) and int(st.actor.steps) == 0
    b = batch()
    st1, m = agent.update(_copy(st), b)
    assert bool(m["ok"]) and int(st1.actor.steps) == 1
    mom = agent.cfg.renorm_momentum
    expect = mom * np.zeros(3) + (1 - mom) * np.asarray(b["obs"]).mean(0)
    np.testing.assert_allclose(np.asarray(st1.actor.stats[0]["mean"]), expect, rtol=1e-5, atol=1e-7)
    # inference mode is the per-feature affine map of the running statistics
    o = jnp.asarray([[0.3, -1.0, 2.0]])
    mu = agent.policy.dist(st1.actor, o)[0]
    x = o
    for i, layer in enumerate(st1.actor.params["layers"]):
        x = nets.renorm_inference(st1.actor.params["norms"][i], st1.actor.stats[i], x) @ layer["kernel"] + layer["bias"]
        x = jax.nn.relu(x) if i < len(st1.actor.params["layers"]) - 1 else x
    np.testing.assert_allclose(np.asarray(mu), np.asarray(x[:, :1]), rtol=1e-5, atol=1e-6)
    checkpoint.save(tmp_path, checkpoint.CheckpointMeta(1), st1, {"x": np.zeros(1)}, keep=1)
    _, back, _ = checkpoint.load_latest(tmp_path, agent.init(jax.random.PRNGKey(1)))[:3]
    assert _leaves_equal(back, st1)
    with pytest.raises(ConfigError, match="actor-norm"):
        validate(make_config("paper", actor_norm="renorm"))


def test_a_sac_checkpoint_holding_a_retired_metric_resumes(tmp_path):
    """Older versions held SAC's always-0 train/qne_weight_max among the actor metrics of --policy-delay > 1; such a
    checkpoint still loads (the held metric is dropped), and the state's arrays are the checkpoint's."""
    agent = Learner(tiny(algo="sac", policy_delay=3), 3, 1)
    st, _ = agent.update(agent.init(jax.random.PRNGKey(0)), batch())
    assert "train/qne_weight_max" not in st.actor_metrics
    old = st.replace(actor_metrics={**st.actor_metrics, "train/qne_weight_max": jnp.asarray(0.0)})
    checkpoint.save(tmp_path, checkpoint.CheckpointMeta(1), old, {"x": np.zeros(1)}, keep=1)
    _, back, _ = checkpoint.load_latest(tmp_path, agent.init(jax.random.PRNGKey(1)))[:3]
    assert _leaves_equal(back, st)

"""The multi-goal task (Haarnoja et al. 2017) against hand computations, its figure and record on tiny runs, and
(slow) the coverage target of docs/multigoal.md on a real training run."""

import csv
import math

import gymnasium as gym
import numpy as np
import pytest

import maxentdp
from conftest import TINY, for_sac, import_benchmark
from maxentdp import cli, experiments
from maxentdp.multigoal import ENV_ID, GOALS, HORIZON, MultiGoalEnv, goal_label
from maxentdp.report import multigoal as mg


def at_origin(**kw):
    """The task started exactly at the origin (no initial jitter)."""
    env = MultiGoalEnv(init_sigma=0.0, **kw)
    obs, info = env.reset(seed=0)
    assert np.array_equal(obs, [0.0, 0.0]) and info["goal"] == -1
    return env


# --------------------------------------------------------------------------------------------
# The environment
# --------------------------------------------------------------------------------------------


def test_registered_on_import_with_the_original_horizon():
    spec = gym.spec(ENV_ID)
    assert spec.max_episode_steps == HORIZON == 30
    env = gym.make(ENV_ID)
    assert isinstance(env.unwrapped, MultiGoalEnv)
    maxentdp._register_envs()  # a second registration is a no-op, not a warning or an error
    assert gym.spec(ENV_ID).max_episode_steps == 30


def test_spaces_and_goals_of_the_original():
    env = MultiGoalEnv()
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    assert np.array_equal(env.observation_space.low, [-7, -7]) and np.array_equal(env.observation_space.high, [7, 7])
    assert env.observation_space.dtype == np.float32
    assert np.array_equal(env.goal_positions, [[5, 0], [-5, 0], [0, 5], [0, -5]])
    assert [goal_label(g) for g in GOALS] == ["5:0", "-5:0", "0:5", "0:-5"]


def test_reward_at_known_points():
    env = at_origin()
    # standing still at the origin: every goal at distance 5, no action cost
    assert env.compute_reward([0.0, 0.0], [0.0, 0.0]) == -25.0
    # one unit step towards (5, 0): action cost 30 * 1, distance cost (5 - 1)^2 = 16
    obs, r, term, trunc, info = env.step(np.array([1.0, 0.0], np.float32))
    assert np.array_equal(obs, [1.0, 0.0]) and r == -46.0 and not term and not trunc and info["goal"] == -1
    # then (0, 0.5): cost 30 * 0.25 = 7.5; the nearest goal (5, 0) at squared distance 16 + 0.25
    obs, r, *_ = env.step(np.array([0.0, 0.5], np.float32))
    assert np.array_equal(obs, [1.0, 0.5]) and r == -(7.5 + 16.25)


def test_actions_are_clipped_to_the_bounds():
    env = at_origin()
    obs, r, *_ = env.step(np.array([3.0, -0.5]))  # clipped to (1, -0.5): cost 30 * 1.25 = 37.5, distance 16.25
    assert np.array_equal(obs, [1.0, -0.5]) and r == -(37.5 + 16.25)
    # a larger vel_bound clips there instead (the constructor's parameter)
    env = at_origin(vel_bound=2.0)
    obs, r, *_ = env.step(np.array([3.0, 0.0]))
    assert np.array_equal(obs, [2.0, 0.0]) and r == -(30 * 4.0 + 9.0)


def test_positions_are_clipped_to_the_box():
    env = at_origin()
    for _ in range(8):  # the diagonal passes no goal: min_g |(k, k) - g| >= 3.5
        obs, r, term, *_ = env.step(np.array([1.0, 1.0]))
        assert not term
    assert np.array_equal(obs, [7.0, 7.0])  # (8, 8) clipped to the box [-7, 7]^2
    assert r == -(60.0 + (2.0**2 + 7.0**2))  # action cost 30 * 2, nearest goal (5, 0) or (0, 5): 4 + 49


def test_termination_at_a_goal_strictly_inside_the_threshold():
    env = at_origin()
    for _ in range(3):
        obs, r, term, _, _ = env.step(np.array([0.0, -1.0]))
        assert not term
    obs, r, term, _, info = env.step(np.array([0.0, -1.0]))  # at (0, -4): distance exactly 1, not < 1
    assert np.array_equal(obs, [0.0, -4.0]) and not term and r == -31.0 and info["goal"] == -1
    obs, r, term, trunc, info = env.step(np.array([0.0, -1.0]))  # at (0, -5): the goal
    assert term and not trunc and info["goal"] == 3 and r == -30.0 + 10.0
    # the goal bonus and the cost coefficients are the constructor's
    env = at_origin(goal_reward=0.0, actuation_cost_coeff=1.0, distance_cost_coeff=2.0)
    for _ in range(5):
        obs, r, term, _, info = env.step(np.array([-1.0, 0.0]))
    assert term and info["goal"] == 1 and r == -1.0


def test_time_limit_of_the_registered_task():
    env = gym.make(ENV_ID)
    env.reset(seed=0)
    for t in range(1, HORIZON + 1):
        _, _, term, trunc, _ = env.step(np.zeros(2, np.float32))  # staying near the origin reaches no goal
        assert not term and trunc == (t == HORIZON)


def test_seeding_and_the_initial_state():
    env = MultiGoalEnv()
    a = [env.reset(seed=s)[0] for s in (0, 1, 0)]
    assert np.array_equal(a[0], a[2]) and not np.array_equal(a[0], a[1])
    starts = np.stack([env.reset(seed=s)[0] for s in range(400)])
    # init_sigma = 0.1 around the origin: the sample std is 0.1 within sampling error (400 draws: ~3.5 %)
    assert np.all(np.abs(starts.std(axis=0) - 0.1) < 0.015) and np.all(np.abs(starts.mean(axis=0)) < 0.015)
    # dynamics noise comes from the same seeded generator
    env = MultiGoalEnv(dynamics_sigma=0.3)
    runs = []
    for _ in range(2):
        env.reset(seed=5)
        runs.append(np.stack([env.step(np.array([0.5, 0.0]))[0] for _ in range(3)]))
    assert np.array_equal(runs[0], runs[1]) and not np.allclose(np.diff(runs[0][:, 1]), 0.0)


def test_bad_parameters_are_refused():
    with pytest.raises(ValueError, match="goal_positions"):
        MultiGoalEnv(goal_positions=[1, 2, 3])
    with pytest.raises(ValueError, match="vel_bound"):
        MultiGoalEnv(vel_bound=0.0)


def test_check_env_passes(capsys):
    assert cli.main(["check-env", ENV_ID]) == 0
    out = capsys.readouterr().out
    assert "[FAIL]" not in out and "[warn]" not in out and "ready for maxentdp train" in out
    assert "gymnasium check_env: passed\n" in out  # Gymnasium's own checker, without a warning


# --------------------------------------------------------------------------------------------
# The measurements, the record and the figure
# --------------------------------------------------------------------------------------------


def test_knn_entropy_against_closed_forms():
    rng = np.random.default_rng(0)
    # Gaussian N(0, s^2 I_2): H = log(2 pi e s^2); uniform on [-1, 1]^2: H = log 4
    for s in (0.1, 0.5):
        h = mg.knn_entropy(rng.normal(0.0, s, (4000, 2)))
        assert abs(h - math.log(2 * math.pi * math.e * s**2)) < 0.06, (s, h)
    assert abs(mg.knn_entropy(rng.uniform(-1, 1, (4000, 2))) - math.log(4.0)) < 0.06
    # an atom (coinciding samples) has no density
    assert mg.knn_entropy(np.zeros((10, 2))) == -math.inf


def test_coverage_and_goals_covered():
    assert mg.coverage([0, 0, 3, -1, 2, 2, 2], 4) == [2, 0, 3, 1, 1]
    counts = {"5:0": 40, "-5:0": 10, "0:5": 9, "0:-5": 31, "none": 10}
    assert mg.goals_covered(counts, 100) == 3  # 9 of 100 is under 10 %; `none` never counts


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory):
    """Two tiny runs of the task laid out as a sweep writes them (<dir>/<env>/<variant>/seed<k>)."""
    root = tmp_path_factory.mktemp("multigoal-runs")
    env_dir = root / "maxentdp_MultiGoal-v0"
    kw = dict(TINY, env=ENV_ID, steps=150, eval_every=150, checkpoint_every=150)
    maxentdp.train(preset="fast", run_dir=env_dir / "maxentdp" / "seed0", seed=0, progress=False, quiet=True, **kw)
    maxentdp.train(
        preset="fast", run_dir=env_dir / "sac" / "seed0", seed=0, algo="sac", progress=False, quiet=True, **for_sac(kw)
    )
    return root


@pytest.mark.slow  # ~47 s on 2 cores: beyond the fast tier's budget
def test_rollouts_of_a_trained_policy_end_as_the_env_says(tiny_runs):
    run = tiny_runs / "maxentdp_MultiGoal-v0" / "maxentdp" / "seed0"
    policy = maxentdp.load(run)
    ro = mg.rollouts(policy, episodes=6, seed=1)
    env = MultiGoalEnv()
    assert len(ro.paths) == 6 and ro.goals.shape == (6,)
    for path, g in zip(ro.paths, ro.goals):
        assert 2 <= len(path) <= HORIZON + 1 and np.all(np.abs(np.diff(path, axis=0)) <= 1.0 + 1e-6)
        assert g == env.reached_goal(path[-1]) and np.all(env.reached_goal(path[:-1]) == -1)
        assert g >= 0 or len(path) == HORIZON + 1
    again = mg.rollouts(maxentdp.load(run), episodes=6, seed=1)
    assert all(np.array_equal(a, b) for a, b in zip(ro.paths, again.paths))
    a = mg.action_samples(policy, (0.0, 0.0), n=7)
    assert a.shape == (7, 2) and np.all(np.abs(a) <= 1.0)


@pytest.mark.slow  # ~11 s on 2 cores: beyond the fast tier's budget
def test_figure_and_record_from_runs(tiny_runs, tmp_path, capsys):
    out, rec = tmp_path / "fig" / "multigoal.png", tmp_path / "multigoal.csv"
    argv = ["multigoal-figure", str(tiny_runs), "--out", str(out), "--csv", str(rec), "--episodes", "5"]
    assert cli.main([*argv, "--samples", "20"]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with open(rec, newline="") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == ["variant", "seed", "goal", "episodes"]
    # MaxEntDP first; runs outside a sweep are named as `maxentdp report` names them (a sweep's trial.json names
    # its own)
    assert [(r["variant"], r["goal"]) for r in rows] == [
        (v, g) for v in ("vanilla", "sac-vanilla") for g in ("5:0", "-5:0", "0:5", "0:-5", "none")
    ]
    record = mg.read_record(rec)
    assert all(sum(c.values()) == 5 for c in record.values())
    assert "vanilla seed 0: episodes per goal" in capsys.readouterr().out


def test_figure_command_refuses_bad_input(tiny_runs, tmp_path, capsys):
    assert cli.main(["multigoal-figure", str(tiny_runs), "--out", str(tmp_path / "f.pdf")]) == 2
    assert "PNG" in capsys.readouterr().err
    assert cli.main(["multigoal-figure", str(tmp_path / "nothing"), "--out", str(tmp_path / "f.png")]) == 2
    assert "not a directory" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert cli.main(["multigoal-figure", str(tmp_path / "empty"), "--out", str(tmp_path / "f.png")]) == 2
    assert "No run of maxentdp/MultiGoal-v0" in capsys.readouterr().err


@pytest.mark.slow  # 231 s alone on the 2-core VM: the experiment's own MaxEntDP trial
def test_maxentdp_heads_for_at_least_three_goals(tmp_path):
    """The target of docs/multigoal.md on seed 0 of the `multigoal` experiment's MaxEntDP trial, as the sweep runs it
    (6,000 steps, α = 12, 256 x 256 critics): ≥ 10 of 100 rollouts from the origin end at each of at least three
    goals. The cheapest configuration measured to meet it in all three seeds (docs/multigoal.md): with 128 x 128
    critics seed 1 ends at two goals, with 64 x 64 seed 0 does."""
    (trial,) = experiments.load("multigoal", seeds=[0], only=["*/maxentdp-alpha12"]).trials
    assert trial.config.algo == "maxentdp" and trial.config.critic_hidden == (256, 256)
    experiments.write_config_file(trial.config, tmp_path / "trial.json")
    run = tmp_path / "run"
    maxentdp.train(config=tmp_path / "trial.json", run_dir=run, progress=False, quiet=True)
    r = mg.analyse(run, "maxentdp-alpha12", 0, episodes=100, samples=50)
    assert r.step == 6_000
    labels = [goal_label(g) for g in GOALS] + ["none"]
    counts = dict(zip(labels, mg.coverage(r.rollouts.goals, len(GOALS))))
    assert sum(counts.values()) == 100
    assert mg.goals_covered(counts, 100) >= 3, counts


def test_critic_benchmark_sectors_and_boltzmann_by_hand(tiny_runs, capsys):
    """benchmarks/multigoal_critic.py: the goal sectors by hand; the Boltzmann policy's entropy is that of the
    uniform density (log 4) at an infinite temperature and its weights are exp(Q/α) normalised; the script runs."""
    mc = import_benchmark("multigoal_critic")
    acts = np.array([[1.0, 0.1], [-0.5, 0.0], [0.2, 0.9], [0.0, -1.0], [0.6, 0.6]])
    assert mc.sector_shares((0, 0), acts) == [0.2, 0.2, 0.2, 0.2]  # (0.6, 0.6) heads at 45°: in no sector
    assert mc.sector_shares((0, 0), acts, [0.5, 0.1, 0.1, 0.2, 0.1]) == pytest.approx([0.5, 0.1, 0.1, 0.2])
    assert mc.sector_shares((4.0, 0.0), np.array([[1.0, 0.0]]))[0] == 1.0  # toward (5, 0) from (4, 0)
    run = tiny_runs / "maxentdp_MultiGoal-v0" / "maxentdp" / "seed0"
    policy = maxentdp.load(run)
    h, w, grid = mc.boltzmann(policy, (0.0, 0.0), 1e12, 41)
    assert h == pytest.approx(math.log(4.0), abs=0.06) and grid.shape == (41 * 41, 2)  # lattice ends: cells 1/4, 1/2
    h2, w2, _ = mc.boltzmann(policy, (0.0, 0.0), 2.0, 41)
    import jax.numpy as jnp

    from maxentdp import networks as nets

    obs = np.zeros((len(grid), 2), np.float32)
    q = np.asarray(jnp.min(nets.critic_apply(policy._state.critic_target, obs, grid), 0))
    ref = np.exp((q - q.max()) / 2.0)
    assert np.allclose(w2, ref / ref.sum(), rtol=1e-4) and h2 <= h + 1e-6
    mc.main([str(run), "--grid", "21", "--samples", "30"])
    out = capsys.readouterr().out
    assert out.count("Boltzmann H") == 3 and "shares: Boltzmann" in out

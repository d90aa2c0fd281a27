"""The host loop: truncation vs termination, determinism, resume equality, run-dir contents."""

import csv
import json
import os
from importlib.metadata import version

import jax
import numpy as np
import pytest

from conftest import TINY, tb_events
from maxentdp import checkpoint as ckpt
from maxentdp import provenance
from maxentdp.config import make_config
from maxentdp.errors import RunDirError
from maxentdp.trainer import resume, train


def cfg(**kw):
    return make_config("paper", **{**TINY, "env": "InvertedPendulum-v5", "steps": 300, **kw})


def latest_agent_bytes(run_dir):
    return (ckpt.list_checkpoints(run_dir / "checkpoints")[-1] / "agent.msgpack").read_bytes()


def test_truncation_is_not_termination(tmp_path):
    import broken_envs  # noqa: F401  registers Truncating-v0

    c = cfg(env="Truncating-v0", steps=120, eval_episodes=0)
    train(c, tmp_path / "run", progress=False, quiet=True)
    meta = json.loads((ckpt.list_checkpoints(tmp_path / "run" / "checkpoints")[-1] / "meta.json").read_text())
    with np.load(ckpt.list_checkpoints(tmp_path / "run" / "checkpoints")[-1] / "host.npz") as z:
        obs, nobs, term, _act = z["replay/obs"], z["replay/next_obs"], z["replay/terminated"], z["replay/action"]
    # step 7 of an episode whose first action was positive terminated; step 5 of the others truncated.
    ends7 = nobs[:, 0] == 7
    truncated = np.zeros(len(obs), bool)
    truncated[:-1] = (nobs[:-1, 0] == 5) & (obs[1:, 0] == 0)  # the next stored step starts a new episode
    assert ends7.any() and truncated.sum() >= 3  # both kinds of ending, several times (~18 episodes)
    assert np.all(term[ends7] == 1.0)
    assert np.all(term[truncated] == 0.0)  # truncations bootstrap ...
    assert np.all(term[~ends7] == 0.0)  # ... like every other non-terminal step
    assert np.all(obs[1:][ends7[:-1], 0] == 0)  # after a termination the next episode starts afresh
    # (the very last stored step may or may not have ended an episode: no next step to tell)
    assert meta["host"]["episodes"] - int(ends7.sum() + truncated.sum()) in (0, 1)


@pytest.mark.slow  # ~20 s on 2 cores: beyond the fast tier's budget
def test_run_dir_contents_and_metrics(tmp_path):
    rd = tmp_path / "run"
    s = train(cfg(rnd=True, auto_alpha=True), rd, progress=False, quiet=True)
    info = json.loads((rd / "config.json").read_text())
    assert info["config"]["env"] == "InvertedPendulum-v5" and info["resolved"]["temperature"] == 0.05
    assert info["package_version"] and "git_commit" in info
    # what decides the numbers besides the seed: the installed versions and the machine
    assert info["packages"]["jax"] == version("jax") and info["packages"]["mujoco"] == version("mujoco")
    assert info["machine"]["cpu"] and info["machine"]["jax_backend"] == jax.default_backend()
    assert info["machine"]["xla_flags"] == os.environ.get("XLA_FLAGS", "")
    assert info["machine"]["cpu_isa"] == provenance.cpu_isa() and set(provenance.cpu_isa()) <= set(provenance.ISA)
    rows = list(csv.DictReader(open(rd / "metrics.csv")))
    steps = [int(r["step"]) for r in rows]
    assert steps == sorted(steps)
    ev = [r for r in rows if r["eval/return_mean"]]
    assert [int(r["step"]) for r in ev] == [100, 200, 300]
    assert all(float(r["eval/return_std"]) >= 0 for r in ev)
    tr = [r for r in rows if r["train/critic_loss"]]
    assert tr and all(r["temperature/alpha"] and r["explore/rnd_bonus"] for r in tr)
    assert list((rd / "tb").glob("events.out.tfevents.*"))
    assert [p.name for p in ckpt.list_checkpoints(rd / "checkpoints")] == ["step_000000200", "step_000000300"]
    assert s["compiles"] == 1
    wall = [line.split(",") for line in (rd / "wall.csv").read_text().splitlines()]
    assert wall[0] == ["step", "wall_s"] and [int(w[0]) for w in wall[1:]] == [100, 200, 300]
    secs = [float(w[1]) for w in wall[1:]]
    assert 0 < secs[0] <= secs[1] <= secs[2] <= s["wall_s"]


@pytest.mark.slow  # ~10 s on 2 cores: beyond the fast tier's budget
def test_same_seed_same_run_different_seed_differs(tmp_path):
    train(cfg(steps=200), tmp_path / "a", progress=False, quiet=True)
    train(cfg(steps=200), tmp_path / "b", progress=False, quiet=True)
    train(cfg(steps=200, seed=1), tmp_path / "c", progress=False, quiet=True)
    assert (tmp_path / "a/metrics.csv").read_text() == (tmp_path / "b/metrics.csv").read_text()
    assert latest_agent_bytes(tmp_path / "a") == latest_agent_bytes(tmp_path / "b")
    assert latest_agent_bytes(tmp_path / "a") != latest_agent_bytes(tmp_path / "c")


@pytest.mark.slow  # ~60 s on 2 cores: beyond the fast tier's budget
@pytest.mark.parametrize("extra", [{}, {"rnd": True, "auto_alpha": True, "critics": 3, "ucb_coef": 0.5}])
def test_resume_continues_exactly(tmp_path, extra):
    train(cfg(**extra), tmp_path / "full", progress=False, quiet=True)
    train(cfg(steps=200, **extra), tmp_path / "part", progress=False, quiet=True)
    resume(tmp_path / "part", overrides={"steps": 300}, progress=False, quiet=True)
    assert latest_agent_bytes(tmp_path / "full") == latest_agent_bytes(tmp_path / "part")
    assert (tmp_path / "full/metrics.csv").read_text() == (tmp_path / "part/metrics.csv").read_text()
    # wall.csv continues the first process's wall time (it is not reproducible, so kept out of metrics.csv)
    part = [line.split(",") for line in (tmp_path / "part/wall.csv").read_text().splitlines()[1:]]
    assert [int(w[0]) for w in part] == [100, 200, 300] and float(part[2][1]) >= float(part[1][1])


def test_resume_refuses_structural_change(tmp_path):
    train(cfg(steps=200), tmp_path / "r", progress=False, quiet=True)
    with pytest.raises(RunDirError, match="critics: 2 -> 4"):
        resume(tmp_path / "r", overrides={"critics": 4}, progress=False, quiet=True)


def tb_tags(run_dir):
    return {v.tag for ev in tb_events(run_dir) for v in ev.summary.value}


#: The extensions' metrics: each must be logged (metrics.csv and TensorBoard) when its option is on. The one-update
#: tests of each extension alone are in the fast tier (tests/test_agent.py); here all three run together, once.
EXTENSIONS = (
    {"auto_alpha": True, "rnd": True, "critics": 5, "ucb_coef": 0.1},
    [
        "temperature/alpha",
        "temperature/alpha_loss",
        "temperature/alpha_ratio",
        "train/entropy",
        "explore/rnd_bonus",
        "explore/rnd_bonus_raw",
        "explore/rnd_loss",
        "explore/ucb_bonus",
        "explore/q_std",
    ],
)


@pytest.mark.slow  # ~30 s on 2 cores: beyond the fast tier's budget
def test_the_extensions_log_checkpoint_and_resume(tmp_path):
    extra, names = EXTENSIONS
    rd = tmp_path / "run"
    train(cfg(steps=200, **extra), rd, progress=False, quiet=True)
    rows = list(csv.DictReader(open(rd / "metrics.csv")))
    # rows after the first policy-driven log window (the UCB bonus needs acting steps in its window)
    trained = [r for r in rows if r["train/critic_loss"] and int(r["step"]) > TINY["start_steps"]]
    assert trained
    for n in names:
        assert all(r[n] != "" and np.isfinite(float(r[n])) for r in trained), n
    assert set(names) <= tb_tags(rd)
    assert float(trained[-1]["explore/ucb_bonus"]) > 0
    assert len({r["temperature/alpha"] for r in trained}) > 1  # the temperature moves
    resume(rd, overrides={"steps": 300}, progress=False, quiet=True)
    rows = list(csv.DictReader(open(rd / "metrics.csv")))
    assert int(rows[-1]["step"]) == 300 and ckpt.list_checkpoints(rd / "checkpoints")[-1].name == "step_000000300"


@pytest.mark.slow  # ~22 s on 2 cores: beyond the fast tier's budget
def test_collapsing_temperature_is_noticed_once_per_seed(tmp_path, capsys):
    """--auto-alpha whose target entropy is far below the policy's: alpha falls without end, and each seed says so
    once (at alpha_lr 3, one seed's alpha was 7e-9 of its start at step 100 and stayed there: one notice although
    the rows of steps 150 and 200 are below ALPHA_COLLAPSE too). A target far above (and a slower step, so that
    the rising alpha stays finite): alpha rises, no notice."""
    from maxentdp.trainer import ALPHA_COLLAPSE

    fast_alpha = dict(steps=200, auto_alpha=True, alpha_lr=3.0, eval_episodes=0)
    train(cfg(**fast_alpha, target_entropy=-50.0), tmp_path / "low", seeds=[0, 1], progress=False)
    err = capsys.readouterr().err
    assert err.count("the learned temperature alpha is") == 2, err
    for seed in (0, 1):
        assert f"seed{seed}: at step" in err
        alphas = [float(r["temperature/alpha"]) for r in csv.DictReader(open(tmp_path / f"low/seed{seed}/metrics.csv"))]
        assert alphas[-1] < ALPHA_COLLAPSE * alphas[0] and alphas[-2] < ALPHA_COLLAPSE * alphas[0]
    train(cfg(**{**fast_alpha, "alpha_lr": 0.02}, target_entropy=10.0), tmp_path / "high", progress=False)
    assert "the learned temperature alpha is" not in capsys.readouterr().err
    alphas = [float(r["temperature/alpha"]) for r in csv.DictReader(open(tmp_path / "high/metrics.csv"))]
    assert alphas[-1] > alphas[0]


def test_resume_with_fewer_steps_than_done_is_refused(tmp_path):
    from maxentdp.errors import ConfigError

    train(cfg(steps=200), tmp_path / "r", progress=False, quiet=True)
    before = (tmp_path / "r/metrics.csv").read_text()
    with pytest.raises(ConfigError, match="below the step 200"):
        resume(tmp_path / "r", overrides={"steps": 150}, progress=False, quiet=True)
    assert (tmp_path / "r/metrics.csv").read_text() == before
    # resuming a finished run without --steps is a no-op, and changes nothing
    s = resume(tmp_path / "r", overrides={}, progress=False, quiet=True)
    assert s["steps"] == 200 and (tmp_path / "r/metrics.csv").read_text() == before

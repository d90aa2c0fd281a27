"""The Python API: maxentdp.train / maxentdp.load / Policy.act, and the README's example as written."""

import re
import shutil
from pathlib import Path

import numpy as np
import pytest

import maxentdp
from conftest import TINY
from maxentdp import checkpoint as ckpt
from maxentdp.errors import CheckpointError, ConfigError, RunDirError

README = Path(__file__).resolve().parent.parent / "README.md"
FIXTURE = Path(__file__).parent / "fixtures" / "run_v1"


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    rd = tmp_path_factory.mktemp("api") / "ip"
    r = maxentdp.train(
        env="InvertedPendulum-v5",
        steps=150,
        run_dir=str(rd),
        progress=False,
        quiet=True,
        **{**TINY, "eval_episodes": 1},
    )
    return r


@pytest.mark.slow  # ~15 s on 2 cores: beyond the fast tier's budget
def test_train_returns_the_run_and_load_acts(tiny_run):
    assert tiny_run["steps"] == 150 and np.isfinite(tiny_run["last_eval_return"])
    policy = maxentdp.load(tiny_run["run_dir"])
    assert policy.step == 150 and policy.env_id == "InvertedPendulum-v5"
    assert policy.action_space.shape == (1,) and policy.action_space.high[0] == 3.0  # the env's own bounds
    one = policy.act(np.zeros(4))
    assert one.shape == (1,) and one.dtype == np.float32
    batch = policy.act(np.zeros((6, 4)), candidates=1)
    assert batch.shape == (6, 1) and len(np.unique(batch)) > 1  # independent samples per row
    assert np.all(np.abs(batch) <= 3.0) and np.any(np.abs(batch) > 1.0)  # rescaled from [-1, 1] to [-3, 3]
    assert policy.act(np.zeros((2, 4)), candidates=4).shape == (2, 1)
    # the same seed gives the same actions; the policy's key advances between calls
    again = maxentdp.load(tiny_run["run_dir"])
    assert np.array_equal(again.act(np.zeros(4)), one)
    with pytest.raises(ValueError, match=r"shape \(4,\) or a batch of shape \(B, 4\)"):
        policy.act(np.zeros(3))
    with pytest.raises(ValueError, match="candidates must be a positive integer"):
        policy.act(np.zeros(4), candidates=0)


@pytest.mark.slow  # ~10 s on 2 cores: beyond the fast tier's budget
def test_act_maps_actions_as_training_does(tiny_run):
    """Policy.act(candidates=1) = the rescaled policy sample that the trainer would send to the env."""
    import jax

    policy = maxentdp.load(tiny_run["run_dir"], seed=3)
    obs = np.linspace(-0.1, 0.1, 8).reshape(2, 4).astype(np.float32)
    k = jax.random.split(jax.random.PRNGKey(3))[1]
    raw = np.asarray(
        jax.vmap(lambda o, kk: policy._agent.policy.sample(policy._state.actor, o[None], kk)[0])(
            obs, jax.random.split(k, 2)
        )
    )
    assert np.allclose(policy.act(obs, candidates=1), 3.0 * raw, atol=1e-6)


def test_train_refuses_bad_options_as_the_cli_does(tmp_path):
    rd = tmp_path / "never"
    with pytest.raises(ConfigError, match="Unknown option 'stepz'. Did you mean 'steps'"):
        maxentdp.train(env="InvertedPendulum-v5", stepz=100, run_dir=rd)
    with pytest.raises(ConfigError, match=r"Invalid steps='100' \(--steps\): expected an integer"):
        maxentdp.train(env="InvertedPendulum-v5", steps="100", run_dir=rd)
    with pytest.raises(ConfigError, match=r"Invalid --batch-size=0"):  # the CLI's own message
        maxentdp.train(env="InvertedPendulum-v5", batch_size=0, run_dir=rd)
    with pytest.raises(ConfigError, match="expected a list of integers"):
        maxentdp.train(env="InvertedPendulum-v5", actor_hidden="256,256", run_dir=rd)
    with pytest.raises(maxentdp.errors.EnvError, match="Unknown environment id"):
        maxentdp.train(env="NoSuchEnv-v9", run_dir=rd)
    assert not rd.exists()


@pytest.mark.slow  # ~11 s on 2 cores: beyond the fast tier's budget
def test_load_refuses_foreign_missing_and_newer_dirs(tmp_path):
    with pytest.raises(RunDirError, match="does not exist"):
        maxentdp.load(tmp_path / "missing")
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(RunDirError, match="not a maxentdp run directory"):
        maxentdp.load(foreign)
    newer = tmp_path / "newer"
    shutil.copytree(FIXTURE, newer)
    latest = ckpt.list_checkpoints(newer / "checkpoints")[-1]
    import json

    meta = json.loads((latest / "meta.json").read_text())
    meta["format_version"] = 99
    (latest / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="format version 99.*Upgrade maxentdp"):
        maxentdp.load(newer)
    # the committed format-1 run (written before the video and W&B options existed) still loads
    assert maxentdp.load(FIXTURE).act(np.zeros(4)).shape == (1,)


def test_the_trainer_module_and_the_api_function_coexist():
    import types

    import maxentdp.trainer
    from maxentdp.evaluation import evaluate_run  # noqa: F401

    assert callable(maxentdp.train) and not isinstance(maxentdp.train, types.ModuleType) and callable(maxentdp.load)
    assert isinstance(maxentdp.trainer, types.ModuleType) and maxentdp.train is not maxentdp.trainer.train


@pytest.mark.slow  # ~11 s on 2 cores: beyond the fast tier's budget
def test_readme_example(tmp_path, monkeypatch):
    """The README's Python block, run as written, with tiny networks and step counts injected into its
    train() call (its other lines run unchanged) so that it takes seconds."""
    text = README.read_text()
    block = re.search(
        r"<!-- tested by tests/test_api.py::test_readme_example.*?-->\n```python\n(.*?)```", text, re.S
    ).group(1)
    real = maxentdp.train

    def tiny_train(**kw):
        return real(**{**kw, **TINY, "steps": 120, "eval_episodes": 1, "progress": False, "quiet": True})

    monkeypatch.setattr(maxentdp, "train", tiny_train)
    monkeypatch.chdir(tmp_path)
    exec(compile(block, str(README), "exec"), {})
    assert (tmp_path / "runs" / "notebook" / "metrics.csv").exists()

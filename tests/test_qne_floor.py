"""Smoke test of benchmarks/qne_floor.py (the K measurement) on the committed tiny run.

Its numbers are measurements, not asserted here; this checks that it runs end to end on a real checkpoint and
reports every K's curve with entropies no larger than the uniform policy's and QNE weights that are
probabilities.
"""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import import_benchmark

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = str(ROOT / "benchmarks" / "qne_floor.py")


@pytest.mark.slow
def test_qne_floor_runs_on_a_checkpoint(tmp_path):
    run = tmp_path / "run"
    shutil.copytree(ROOT / "tests" / "fixtures" / "run_v1", run)
    cmd = [sys.executable, SCRIPT, "--run-dir", str(run), "--K", "4,8", "--updates", "4", "--every", "2"]
    cmd += ["--targets", "qne,qne-mix"]
    cmd += ["--states", "2", "--samples", "64", "--recent", "60", "--alpha", "0.1", "--json"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert out["env"] == "InvertedPendulum-v5" and out["step"] == 60 and out["alpha"] == 0.1
    assert [(r["target"], r["K"]) for r in out["rows"]] == [("qne", 4), ("qne", 8), ("qne-mix", 4), ("qne-mix", 8)]
    for r in out["rows"]:
        assert [c["updates"] for c in r["curve"]] == [2, 4]
        for c in r["curve"]:
            assert c["entropy"] <= out["uniform_entropy"] + 1e-9 and np.isfinite(c["entropy_se"])
            assert 1.0 / r["K"] - 1e-6 <= c["w_max"] <= 1.0 + 1e-6
            assert np.isfinite(c["mean_q"])
    assert out["start_entropy"] <= out["uniform_entropy"] + 1e-9 and np.isfinite(out["start_mean_q"])


@pytest.mark.slow
def test_qne_floor_samples_the_checkpoint_with_other_step_counts(tmp_path):
    """``--sampler-steps`` with ``--updates 0``: the checkpoint's network at other T, no training; at the run's own T
    (the fixture's 4) the same actions as the checkpoint's own measurement, so the same numbers."""
    run = tmp_path / "run"
    shutil.copytree(ROOT / "tests" / "fixtures" / "run_v1", run)
    cmd = [sys.executable, SCRIPT, "--run-dir", str(run), "--sampler-steps", "2,4", "--updates", "0"]
    cmd += ["--states", "2", "--samples", "64", "--recent", "60", "--json"]
    run_kw = dict(capture_output=True, text=True, timeout=600)
    done = subprocess.run(cmd, **run_kw)
    assert done.returncode == 0, done.stderr[-3000:]
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert out["rows"] == [] and [r["steps"] for r in out["sampler_steps"]] == [2, 4]
    two, own = out["sampler_steps"]
    assert own["entropy"] == out["start_entropy"] and own["mean_q"] == out["start_mean_q"]
    assert two["entropy"] != own["entropy"] and two["entropy"] <= out["uniform_entropy"] + 1e-9
    assert own["sampler"] == two["sampler"] == "ddpm"  # the fixture's own sampler
    both = subprocess.run([*cmd[:4], "--sampler-steps", "2", "--samplers", "ddim,heun", *cmd[6:]], **run_kw)
    assert both.returncode == 0, both.stderr[-3000:]
    rows = json.loads(both.stdout.strip().splitlines()[-1])["sampler_steps"]
    assert [(r["sampler"], r["steps"]) for r in rows] == [("ddim", 2), ("heun", 2)]
    assert rows[0]["entropy"] != rows[1]["entropy"]  # two deterministic samplers of one network differ at T = 2
    bad = subprocess.run([*cmd[:4], "--sampler-steps", "0"], capture_output=True, text=True, timeout=120)
    assert bad.returncode != 0 and "--sampler-steps takes positive" in bad.stderr
    bad = subprocess.run([*cmd[:4], "--samplers", "euler"], capture_output=True, text=True, timeout=120)
    assert bad.returncode != 0 and "--samplers takes ddim, heun, dpm2m or ddpm" in bad.stderr
    bad = subprocess.run([*cmd[:4], "--spacings", "t,cosine"], capture_output=True, text=True, timeout=120)
    assert bad.returncode != 0 and "--spacings takes t or logsnr" in bad.stderr and "'t,cosine'" in bad.stderr


def test_make_q_is_the_min_of_the_target_critics():
    """The mean Q it reports is QNE's: the min over the target critics of Q(s, a), at one state."""
    import jax
    import jax.numpy as jnp

    from maxentdp import networks as nets
    from maxentdp.rundir import read_run_config

    qne_floor = import_benchmark("qne_floor")
    run = ROOT / "tests" / "fixtures" / "run_v1"
    cfg = read_run_config(run).resolved()
    c = qne_floor.load_checkpoint(run, cfg)
    obs = jnp.asarray(c.host["replay/obs"][:1])[0]
    a = jax.random.uniform(jax.random.PRNGKey(3), (5, c.act_dim), minval=-1.0, maxval=1.0)
    got = qne_floor.make_q(c.agent, c.state.critic_target)(obs, a)
    per_member = nets.critic_apply_factored(c.state.critic_target, jnp.broadcast_to(obs, (5, obs.shape[0])), a)
    assert per_member.shape[0] >= 2  # twin critics: the min is not a single member's value
    np.testing.assert_allclose(np.asarray(got), np.asarray(per_member.min(axis=0)), rtol=1e-5, atol=1e-5)

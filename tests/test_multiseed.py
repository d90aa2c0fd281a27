"""``--seeds``: several seeds in one process with one vmapped update, each matching its single run."""

import csv
import json

import numpy as np
import pytest

from maxentdp import checkpoint as ckpt
from maxentdp.errors import ConfigError
from maxentdp.trainer import resume, train
from test_train import cfg

# all three extensions on, so that every part of the state goes through the vmapped update
EXTRA = dict(steps=200, auto_alpha=True, rnd=True, critics=3, ucb_coef=0.1)


def rows(run_dir):
    return list(csv.DictReader(open(run_dir / "metrics.csv")))


def assert_rows_close(a, b, rtol=1e-3, atol=1e-4):
    assert [r["step"] for r in a] == [r["step"] for r in b]
    assert list(a[0]) == list(b[0])  # the same columns
    for ra, rb in zip(a, b):
        for k in ra:
            if ra[k] == "" or rb[k] == "":
                assert ra[k] == rb[k], (ra["step"], k)
            else:
                np.testing.assert_allclose(
                    float(ra[k]), float(rb[k]), rtol=rtol, atol=atol, err_msg=f"step {ra['step']} {k}"
                )


@pytest.mark.slow  # ~100 s on 2 cores: three trainings with all three extensions, and a resume
def test_seeds_match_separate_runs_and_resume(tmp_path):
    multi = train(cfg(**{**EXTRA, "steps": 100}), tmp_path / "multi", seeds=[0, 3], progress=False, quiet=True)
    assert multi["compiles"] == 1 and multi["seeds"] == [0, 3]
    assert json.loads((tmp_path / "multi" / "seeds.json").read_text())["seeds"] == [0, 3]
    # a multi-seed directory resumes as a whole (step 100 is a log, eval and checkpoint step of the
    # uninterrupted single runs too), and each seed dir is an ordinary run directory
    resume(tmp_path / "multi", overrides={"steps": 200}, progress=False, quiet=True)
    for seed in (0, 3):
        single = tmp_path / f"single{seed}"
        train(cfg(**EXTRA, seed=seed), single, progress=False, quiet=True)
        mine = tmp_path / "multi" / f"seed{seed}"
        assert sorted(p.name for p in mine.iterdir()) == sorted(p.name for p in single.iterdir())
        a, b = json.loads((mine / "config.json").read_text()), json.loads((single / "config.json").read_text())
        assert a["resolved"] == b["resolved"] and a["resolved"]["seed"] == seed
        ra, rb = rows(mine), rows(single)
        assert_rows_close(ra, rb)
        assert any(r["eval/return_mean"] for r in ra) and any(r["explore/ucb_bonus"] for r in ra)
        # checkpoints hold the same replay (same actions to tolerance) and load as single runs
        ca, cb = ckpt.list_checkpoints(mine / "checkpoints")[-1], ckpt.list_checkpoints(single / "checkpoints")[-1]
        assert ca.name == cb.name == "step_000000200"
        with np.load(ca / "host.npz") as za, np.load(cb / "host.npz") as zb:
            np.testing.assert_allclose(za["replay/action"], zb["replay/action"], rtol=1e-3, atol=1e-4)
    # the seeds differ from each other
    r0, r3 = rows(tmp_path / "multi" / "seed0"), rows(tmp_path / "multi" / "seed3")
    assert r0[-2]["train/critic_loss"] and r0[-2]["train/critic_loss"] != r3[-2]["train/critic_loss"]


def test_seeds_input_checks(tmp_path):
    with pytest.raises(ConfigError, match="distinct"):
        train(cfg(), tmp_path / "x", seeds=[1, 1], progress=False, quiet=True)
    assert not (tmp_path / "x").exists()

"""The report's study features: the extension study's numbers only at its budget, every evaluation as CSV, steps to a
return threshold; the sweep's trial order and progress lines; train's wall.csv."""

import csv
import math

import pytest

from maxentdp import experiments
from maxentdp.cli import main
from maxentdp.errors import ConfigError
from maxentdp.report import build_report, parse_thresholds
from maxentdp.rundir import append_wall
from test_report import PAPER, make_run, seed_number


def _tree(root):
    # Hopper at the extension study's 1e6 configured steps (incomplete), two seeds; HalfCheetah at 300, SAC and vanilla
    steps = PAPER["seed_table1"]["steps"]
    make_run(root, "h/s0", [(100, 500.0), (200, 1200.0), (300, 900.0)], env="Hopper-v5", seed=0, steps=steps)
    make_run(root, "h/s1", [(100, 100.0), (200, 300.0), (300, 400.0)], env="Hopper-v5", seed=1, steps=steps)
    make_run(
        root, "c/s0", [(100, 2000.0), (200, 3100.0), (300, 3500.0)], env="HalfCheetah-v5", seed=0, steps=300, algo="sac"
    )
    make_run(root, "c/v0", [(100, 1000.0), (200, 3000.0), (300, 2500.0)], env="HalfCheetah-v5", seed=0, steps=300)
    make_run(root, "c/v1", [(100, 1000.0), (200, 2900.0), (300, 3300.0)], env="HalfCheetah-v5", seed=1, steps=300)
    append_wall(root / "c/v0", 100, 10.0)
    append_wall(root / "c/v0", 200, 20.0)
    append_wall(root / "c/v0", 300, 30.0)
    append_wall(root / "c/v1", 300, 61.0)
    append_wall(root / "c/v1", 300, 66.0)  # a resumed run wrote the step again: the last one counts


def test_seed_numbers_only_at_the_seed_budget_evaluations_csv_and_thresholds(tmp_path):
    _tree(tmp_path / "runs")
    res = build_report(
        tmp_path / "runs",
        tmp_path / "out",
        n_bootstrap=100,
        figures=False,
        thresholds={"Hopper-v5": 1000, "HalfCheetah-v5": 3000},
    )
    rows = {(r["task"], r["variant"]): r for r in res["rows"]}
    assert rows[("Hopper-v5", "vanilla")]["seed_mean"] == seed_number("Hopper", "vanilla")[0]  # at 1e6 steps
    assert rows[("Hopper-v5", "vanilla")]["mean"] == pytest.approx((900 + 400) / 2)
    assert math.isnan(rows[("HalfCheetah-v5", "vanilla")]["seed_mean"])  # 300 steps: not comparable
    with open(tmp_path / "out" / "evaluations.csv", newline="") as f:
        ev = list(csv.DictReader(f))
    assert list(ev[0]) == ["env", "variant", "seed", "step", "return_mean", "wall_s"]
    assert len(ev) == 15
    v0 = [
        (int(r["step"]), float(r["return_mean"]), r["wall_s"])
        for r in ev
        if r["env"] == "HalfCheetah-v5" and r["variant"] == "vanilla" and r["seed"] == "0"
    ]
    assert v0 == [(100, 1000.0, "10.0"), (200, 3000.0, "20.0"), (300, 2500.0, "30.0")]
    assert {r["wall_s"] for r in ev if r["env"] == "Hopper-v5"} == {""}
    thr = {(r["task"], r["variant"]): r for r in res["threshold_rows"]}
    h = thr[("Hopper-v5", "vanilla")]
    assert (h["reached"], h["n"], h["median_steps"]) == (1, 2, 200.0)
    assert h["per_seed"] == [(0, 200, 300), (1, None, 300)]
    c = thr[("HalfCheetah-v5", "vanilla")]
    assert (c["reached"], c["median_steps"], c["median_wall_s"]) == (2, 250.0, pytest.approx(43.0))
    assert thr[("HalfCheetah-v5", "sac-vanilla")]["median_steps"] == 200.0
    md = (tmp_path / "out" / "report.md").read_text()
    assert "## Steps to return" in md and "| Hopper-v5 | 1000 | Vanilla | 1/2 | 200 |" in md
    assert "1: – [300]" in md
    assert (tmp_path / "out" / "steps_to_return.md").is_file()
    # a report without thresholds removes an earlier steps_to_return.md
    build_report(tmp_path / "runs", tmp_path / "out", n_bootstrap=100, figures=False)
    assert not (tmp_path / "out" / "steps_to_return.md").exists()


@pytest.mark.parametrize("bad", ["Hopper-v5", "=100", "Hopper-v5=abc", "Hopper-v5=nan"])
def test_bad_threshold_is_one_paragraph(bad, tmp_path, capsys):
    with pytest.raises(ConfigError, match="ENV=RETURN"):
        parse_thresholds([bad])
    _tree(tmp_path / "runs")
    assert main(["report", str(tmp_path / "runs"), "--out", str(tmp_path / "out"), "--threshold", bad]) == 2
    assert "Traceback" not in capsys.readouterr().err and not (tmp_path / "out").exists()


def test_cli_prints_steps_to_return(tmp_path, capsys):
    _tree(tmp_path / "runs")
    assert (
        main(
            [
                "report",
                str(tmp_path / "runs"),
                "--out",
                str(tmp_path / "out"),
                "--bootstrap",
                "100",
                "--threshold",
                "HalfCheetah-v5=3000",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "Steps to return" in out and "| HalfCheetah-v5 | 3000 | Vanilla | 2/2 | 250 |" in out


def test_mujoco_100k_and_seed_order():
    exp = experiments.load("mujoco-100k")
    assert len(exp.trials) == (3 * 2 + 2) * 3
    assert {t.config.preset for t in exp.trials} == {"lite"} and {t.config.steps for t in exp.trials} == {100_000}
    sac = [t for t in exp.trials if t.variant == "sac"]
    assert {t.env for t in sac} == {"Hopper-v5", "HalfCheetah-v5", "Walker2d-v5"}
    assert all(t.config.algo == "sac" for t in sac)
    auto = [t for t in exp.trials if t.variant == "auto-alpha"]
    assert {t.env for t in auto} == {"Hopper-v5", "HalfCheetah-v5"} and all(t.config.auto_alpha for t in auto)
    # grid order: a task-variant's seeds together; seed order: every seed 0 first, the grid's order kept
    assert [t.seed for t in exp.trials[:3]] == [0, 1, 2]
    by_seed = experiments.load("mujoco-100k", order="seed", seeds=[0, 1], only=["*/vanilla", "*/sac"])
    assert [t.key for t in by_seed.trials[:6]] == [
        "Hopper-v5/vanilla/seed0",
        "Hopper-v5/sac/seed0",
        "HalfCheetah-v5/vanilla/seed0",
        "HalfCheetah-v5/sac/seed0",
        "Walker2d-v5/vanilla/seed0",
        "Walker2d-v5/sac/seed0",
    ]
    assert {t.seed for t in by_seed.trials[6:]} == {1} and len(by_seed.trials) == 12
    with pytest.raises(ConfigError, match="order"):
        experiments.load("mujoco-100k", order="random")

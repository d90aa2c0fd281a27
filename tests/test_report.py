"""`maxentdp report` on synthetic run directories with known numbers: table, CSV, figures, safety, CLI."""

import csv
import dataclasses
import functools
import itertools
import json
import math
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import trim_mean

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from maxentdp.cli import main
from maxentdp.config import Config
from maxentdp.errors import ConfigError, RunDirError
from maxentdp.learner import Learner
from maxentdp.metric_names import EVAL_COLUMNS
from maxentdp.report import REPORT_MARKER, build_report, collect_runs, iqm_ci, variant_label, variant_name

FIXTURE = Path(__file__).parent / "fixtures" / "run_v1"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PACKAGE = Path(__file__).parent.parent / "src" / "maxentdp"
#: The published numbers, read here without the package's reader (data/paper.toml).
PAPER = tomllib.loads((PACKAGE / "data" / "paper.toml").read_text())


def seed_number(env: str, variant: str) -> tuple:
    """The extension study's (mean, std) of an environment name and variant, as the data file gives it."""
    v = PAPER["seed_table1"][env][variant]
    return v[0], (v[1] if len(v) > 1 else None)


@functools.cache
def columns(cfg: Config) -> list:
    """The exact column layout `maxentdp train` writes for this configuration (the update's metric names
    are read off the learner, as `maxentdp train` does; the dimensions do not change them)."""
    cols = [*Learner(cfg, 3, 1).metric_names, "train/episode_return", "train/episode_length", "train/episodes"]
    if cfg.ucb_coef > 0:
        cols += ["explore/ucb_bonus", "explore/q_std"]
    return ["step", *cols, *EVAL_COLUMNS]


def make_run(
    root: Path, rel: str, evals, steps: int = None, trial: dict = None, log_every: int = 50, machine=None, **kw
) -> Path:
    """A run directory whose evaluation rows are ``evals`` = [(step, return), ...]."""
    steps = steps if steps is not None else evals[-1][0]
    cfg = Config(steps=steps, log_every=log_every, **kw)
    run = root / rel
    run.mkdir(parents=True)
    info = {
        "config": cfg.to_dict(),
        "resolved": cfg.resolved().to_dict(),
        "package_version": "0.1.0",
        "git_commit": None,
        "git_dirty": None,
        **({"machine": machine} if machine is not None else {}),
    }
    (run / "config.json").write_text(json.dumps(info, indent=1))
    if trial is not None:
        (run / "trial.json").write_text(json.dumps(trial))
    # the task and the budget change no column: runs of one variant share one trace of the update
    cols = columns(dataclasses.replace(cfg, env=Config().env, steps=Config().steps))
    ev = dict(evals)
    with open(run / "metrics.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols, restval="")
        w.writeheader()
        for t in range(log_every, max(ev) + 1, log_every):
            w.writerow({"step": t, **{c: repr(0.5 + t / 1000) for c in cols[1:-3]}})
            if t in ev:
                w.writerow(
                    {
                        "step": t,
                        "eval/return_mean": repr(float(ev[t])),
                        "eval/return_std": "1.0",
                        "eval/length_mean": "1000.0",
                    }
                )
    return run


def evals_ending(final: float, last: int = 300, every: int = 100):
    return [(s, final * s / last) for s in range(every, last + 1, every)]


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    """Two tasks, every figure's ingredients, one incomplete run and three unusable ones."""
    root = tmp_path_factory.mktemp("runs")
    for seed, final in enumerate([1, 2, 3, 4, 100]):
        make_run(root, f"t1/HalfCheetah-v5/vanilla/seed{seed}", evals_ending(final), env="HalfCheetah-v5", seed=seed)
    for seed in range(2):
        make_run(
            root,
            f"t1/HalfCheetah-v5/auto-alpha+rnd/seed{seed}",
            evals_ending(10 + seed),
            env="HalfCheetah-v5",
            seed=seed,
            auto_alpha=True,
            rnd=True,
        )
        make_run(
            root,
            f"t1/Swimmer-v5/ucb/seed{seed}",
            evals_ending(40 + 2 * seed),
            env="Swimmer-v5",
            seed=seed,
            ucb_coef=0.1,
            critics=5,
        )
        make_run(root, f"t1/Swimmer-v5/vanilla/seed{seed}", evals_ending(50 + seed), env="Swimmer-v5", seed=seed)
    # incomplete: configured for 400 steps, evaluated up to 300
    make_run(root, "t1/Swimmer-v5/rnd/seed0", evals_ending(70), steps=400, env="Swimmer-v5", rnd=True)
    # a custom task with a single seed and a sweep-given variant name
    make_run(
        root,
        "other/Pendulum-v1/custom/seed0",
        evals_ending(-150.0),
        env="Pendulum-v1",
        trial={"experiment": "other", "env": "Pendulum-v1", "variant": "my-variant", "seed": 0, "steps": 300},
    )
    bad = root / "broken/badjson"
    bad.mkdir(parents=True)
    (bad / "config.json").write_text("{not json")
    nometrics = make_run(root, "broken/nometrics", evals_ending(1.0), env="Swimmer-v5")
    (nometrics / "metrics.csv").unlink()
    shutil.copytree(FIXTURE, root / "broken/noevals")  # a real run with eval_episodes 0
    # ignored: a backup of `train --overwrite` and anything under checkpoints/
    make_run(root, "t1/Swimmer-v5/vanilla/seed0.old-20250101-000000", evals_ending(999.0), env="Swimmer-v5")
    make_run(root, "t1/Swimmer-v5/vanilla/seed1/checkpoints/x", evals_ending(999.0), env="Swimmer-v5")
    return root


@pytest.fixture(scope="module")
def report(tree, tmp_path_factory):
    out = tmp_path_factory.mktemp("rep") / "report"
    return out, build_report(tree, out, n_bootstrap=200)


def rows_by(res):
    return {(r["task"], r["variant"]): r for r in res["rows"]}


def test_variant_names_and_labels():
    def name(**kw):
        return variant_name(Config(**kw).resolved().to_dict())

    assert name() == "vanilla"
    assert name(rnd=True) == "rnd"
    assert name(auto_alpha=True) == "auto-alpha"
    assert name(auto_alpha=True, rnd=True) == "auto-alpha+rnd"
    assert name(ucb_coef=0.01, critics=5) == "ucb-0.01-n5"
    assert name(ucb_coef=0.1, critics=10) == "ucb-0.1-n10"
    assert name(algo="sac") == "sac-vanilla"  # SAC always learns alpha: not repeated in the name
    assert name(algo="sac", rnd=True) == "sac-rnd"
    assert variant_label("vanilla") == "Vanilla"
    assert variant_label("auto-alpha+rnd") == "Auto-alpha + RND"
    assert variant_label("ucb-0.01-n5") == "UCB λ=0.01, N=5"
    assert variant_label("sac-vanilla") == "SAC"
    assert variant_label("something-else") == "something-else"


def test_collect_runs_finds_every_run_and_the_reasons(tree):
    runs = collect_runs(tree)
    rels = {r.rel for r in runs}
    assert len(runs) == 5 + 2 * 3 + 1 + 1 + 3
    assert not any(".old-" in r or "checkpoints" in r for r in rels)
    skip = {r.rel: r.skip for r in runs if r.skip}
    assert set(skip) == {"broken/badjson", "broken/nometrics", "broken/noevals"}
    assert "config.json" in skip["broken/badjson"] and "metrics.csv" in skip["broken/nometrics"]
    assert "evaluation" in skip["broken/noevals"]
    custom = next(r for r in runs if r.env == "Pendulum-v1")
    assert custom.variant == "my-variant" and custom.experiment == "other"  # trial.json wins


def test_table_numbers(report):
    _, res = report
    rows = rows_by(res)
    finals = np.array([1, 2, 3, 4, 100.0])  # the last evaluations of the tree's five HalfCheetah vanilla seeds
    r = rows[("HalfCheetah-v5", "vanilla")]
    assert r["n"] == 5 and r["label"] == "Vanilla" and r["finals"] == list(finals)
    assert r["mean"] == pytest.approx(sum(finals) / 5)
    assert r["std"] == pytest.approx(math.sqrt(sum((x - 22.0) ** 2 for x in finals) / 4))
    assert r["iqm"] == pytest.approx((2 + 3 + 4) / 3)  # 25% trimmed from each end of 5 values: the middle 3
    assert r["iqm"] == pytest.approx(trim_mean(finals, 0.25))
    assert r["iqm_lo"] <= 3.0 <= r["iqm_hi"] and r["iqm_lo"] >= 1 and r["iqm_hi"] <= 100
    # these runs are configured for 300 steps, not the extension study's 1e6: its numbers are not shown beside them
    # (tests/test_report_study.py checks them beside 1e6-step runs)
    assert math.isnan(r["seed_mean"]) and math.isnan(r["seed_std"]) and math.isnan(r["diff"])
    assert not r["incomplete"]
    r = rows[("HalfCheetah-v5", "auto-alpha+rnd")]
    assert r["mean"] == pytest.approx(10.5) and math.isnan(r["seed_mean"])
    r = rows[("Swimmer-v5", "ucb-0.1-n5")]
    assert r["mean"] == pytest.approx(41.0) and math.isnan(r["seed_mean"]) and math.isnan(r["diff"])
    r = rows[("Pendulum-v1", "my-variant")]  # one seed, unknown to the extension study
    assert r["n"] == 1 and r["mean"] == pytest.approx(-150.0)
    assert math.isnan(r["std"]) and math.isnan(r["iqm_lo"]) and math.isnan(r["seed_mean"]) and math.isnan(r["diff"])
    # the extension study's order of tasks and variants, then the others
    assert [(r["task"], r["variant"]) for r in res["rows"]] == [
        ("HalfCheetah-v5", "vanilla"),
        ("HalfCheetah-v5", "auto-alpha+rnd"),
        ("Swimmer-v5", "vanilla"),
        ("Swimmer-v5", "rnd"),
        ("Swimmer-v5", "ucb-0.1-n5"),
        ("Pendulum-v1", "my-variant"),
    ]
    assert res["runs"] == 13 and res["found"] == 16


def test_incomplete_and_skipped_are_reported(report):
    out, res = report
    r = rows_by(res)[("Swimmer-v5", "rnd")]
    assert r["incomplete"] == 1 and r["min_step"] == 300 and r["steps"] == 400
    assert r["mean"] == pytest.approx(70.0)  # still included
    md = (out / "report.md").read_text()
    assert "70.0 (–) †" in md and "step 300 of 400" in md
    assert "`t1/Swimmer-v5/rnd/seed0`: last evaluation at step 300 of 400" in md
    assert len(res["skipped"]) == 3
    for rel in ("broken/badjson", "broken/nometrics", "broken/noevals"):
        assert f"`{rel}`" in md


def test_final_evals_averages_the_last_k(tmp_path):
    make_run(
        tmp_path / "runs",
        "a",
        [(100, 10.0), (200, 20.0), (300, 60.0)],
        env="Hopper-v5",
        steps=PAPER["seed_table1"]["steps"],
    )
    seed_mean, seed_std = seed_number("Hopper", "vanilla")
    for k, want in [(1, 60.0), (2, (20 + 60) / 2), (5, (10 + 20 + 60) / 3)]:
        res = build_report(tmp_path / "runs", tmp_path / f"out{k}", final_evals=k, n_bootstrap=100, figures=False)
        r = res["rows"][0]
        assert r["mean"] == pytest.approx(want)
        # configured for the extension study's budget: its numbers are shown beside the run
        assert (r["seed_mean"], r["seed_std"]) == (seed_mean, seed_std) and r["diff"] == pytest.approx(want - seed_mean)
    md = (tmp_path / "out2" / "table1.md").read_text()
    assert "last 2 evaluations" in md and f"| {seed_mean:.1f} ({seed_std:.1f}) | {40 - seed_mean:+.1f} |" in md


def test_report_names_the_machines_of_the_runs(tmp_path):
    """Wall times compare only on one machine: report.md counts the runs of each recorded CPU (runs written before
    config.json had `machine` count as "not recorded"), and says nothing of machines when none is recorded."""
    for rel, machine in [("a/seed0", {"cpu": "CPU A", "jax_backend": "cpu"}), ("a/seed1", None)]:
        make_run(tmp_path / "runs", rel, evals_ending(5.0), env="Hopper-v5", machine=machine, seed=int(rel[-1]))
    build_report(tmp_path / "runs", tmp_path / "out", n_bootstrap=100, figures=False)
    assert (
        "machines (a wall time compares only within one): CPU A (cpu) × 1, not recorded × 1."
        in (tmp_path / "out" / "report.md").read_text()
    )
    shutil.rmtree(tmp_path / "runs" / "a" / "seed0")
    build_report(tmp_path / "runs", tmp_path / "out", n_bootstrap=100, figures=False)
    assert "machines (a wall time" not in (tmp_path / "out" / "report.md").read_text()


def test_seed_numbers_come_from_the_data_file(tmp_path):
    """Every seed number the data file holds is printed beside 1e6-step runs of its task and variant; a UCB row
    has no std. config's temperatures are the same file's; the file ships in the wheel (package data)."""
    from maxentdp.config import PAPER_TEMPERATURES, paper_temperature

    steps = PAPER["seed_table1"]["steps"]
    tasks = {k: v for k, v in PAPER["seed_table1"].items() if isinstance(v, dict)}
    assert set(tasks) == {"HalfCheetah", "Swimmer", "Hopper", "Walker2d", "Ant", "Humanoid"}
    opts = {
        "vanilla": {},
        "rnd": dict(rnd=True),
        "auto-alpha": dict(auto_alpha=True),
        "auto-alpha+rnd": dict(auto_alpha=True, rnd=True),
    }
    runs = tmp_path / "runs"
    for task, row in tasks.items():
        for variant in row:
            kw = opts.get(variant)
            if kw is None:  # ucb-<coef>-n<critics>
                _, coef, critics = variant.split("-")
                kw = dict(ucb_coef=float(coef), critics=int(critics[1:]))
            make_run(runs, f"{task}/{variant}", [(100, 1.0)], steps=steps, env=f"{task}-v5", **kw)
    res = build_report(runs, tmp_path / "out", n_bootstrap=100, figures=False)
    got = {(r["task"], r["variant"]): (r["seed_mean"], r["seed_std"]) for r in res["rows"]}
    want = {(f"{t}-v5", v): seed_number(t, v) for t, row in tasks.items() for v in row}
    assert set(got) == set(want) and len(want) == 30
    for k, (mean, std) in want.items():
        assert got[k][0] == mean and (math.isnan(got[k][1]) if std is None else got[k][1] == std)
    no_std = [v for (_, v), (_, s) in want.items() if s is None]
    assert no_std and all(v.startswith("ucb-") for v in no_std)
    assert PAPER_TEMPERATURES == PAPER["temperatures"]
    assert paper_temperature("Hopper-v5") == PAPER["temperatures"]["Hopper"]
    pyproject = tomllib.loads((PACKAGE.parent.parent / "pyproject.toml").read_text())
    patterns = pyproject["tool"]["setuptools"]["package-data"]["maxentdp"]
    assert any(PACKAGE / "data" / "paper.toml" in PACKAGE.glob(p) for p in patterns)


def test_iqm_bootstrap_ci_against_the_exact_bootstrap_distribution():
    """The percentile CI of the IQM lies where the exact bootstrap distribution (all 5^5 equally likely resamples
    of 5 seeds, enumerated) puts its 2.5% and 97.5% quantiles; degenerate cases as documented."""
    x = [1.0, 2.0, 3.0, 4.0, 100.0]
    dist = np.sort([np.mean(sorted(s)[1:4]) for s in itertools.product(x, repeat=5)])  # IQM of 5 = middle 3
    lo, hi = iqm_ci(x, n_resamples=20000)

    def quantile(q):
        return dist[int(q * (len(dist) - 1))]

    assert quantile(0.015) <= lo <= quantile(0.035) and quantile(0.965) <= hi <= quantile(0.985)
    assert lo < np.mean(sorted(x)[1:4]) < hi
    assert iqm_ci([5.0, 5.0, 5.0]) == (5.0, 5.0)
    assert all(math.isnan(v) for v in iqm_ci([5.0]))


def test_csv_parses_back_to_the_same_numbers(report):
    out, res = report
    with open(out / "table1.csv", newline="") as f:
        lines = list(csv.DictReader(f))
    assert len(lines) == len(res["rows"])
    for line, row in zip(lines, res["rows"]):
        assert (line["task"], line["variant"], int(line["n"])) == (row["task"], row["variant"], row["n"])
        for k in ("mean", "std", "iqm", "iqm_lo", "iqm_hi", "seed_mean", "seed_std", "diff"):
            if math.isnan(row[k]):
                assert line[k] == ""
            else:
                assert float(line[k]) == row[k]


def test_figures_and_report_md(report):
    import matplotlib.image as mpimg

    out, res = report
    for name in ("fig1_learning_curves", "fig2_ucb", "fig3_alpha_rnd"):
        png, pdf = out / f"{name}.png", out / f"{name}.pdf"
        assert str(png) in res["files"] and str(pdf) in res["files"]
        assert png.read_bytes()[:8] == PNG_SIGNATURE
        img = mpimg.imread(png)
        assert img.ndim >= 2 and img.shape[0] > 100 and img.shape[1] > 100
        assert pdf.read_bytes()[:4] == b"%PDF"
    md = (out / "report.md").read_text()
    assert md.splitlines()[0] == REPORT_MARKER
    for name in ("fig1_learning_curves", "fig2_ucb", "fig3_alpha_rnd"):
        assert f"]({name}.png)" in md
    assert "| HalfCheetah-v5 | Vanilla | 5 | 22.0 (" in md
    assert f"{seed_number('HalfCheetah', 'vanilla')[0]:.1f}" not in md  # a 300-step budget: no seed numbers
    assert "UCB λ=0.1, N=5" in md and "-v3" in md and "1e6" in md and "ddof = 1" in md
    assert (out / "table1.md").read_text() in md


def test_rerun_into_an_earlier_report_and_figure2_skipped(report, tmp_path):
    out, _ = report
    runs = tmp_path / "runs"
    make_run(runs, "HalfCheetah-v5/vanilla/seed0", evals_ending(5.0), env="HalfCheetah-v5")
    make_run(runs, "HalfCheetah-v5/vanilla/seed1", [(100, 1.0), (250, 7.0)], env="HalfCheetah-v5", seed=1)
    mine = tmp_path / "copy"
    shutil.copytree(out, mine)
    (mine / "keep.txt").write_text("user file")
    res = build_report(runs, mine, n_bootstrap=100)
    assert res["runs"] == 2 and [r["variant"] for r in res["rows"]] == ["vanilla"]
    assert not (mine / "fig2_ucb.png").exists() and not (mine / "fig2_ucb.pdf").exists()
    assert (mine / "fig1_learning_curves.png").stat().st_size > 0
    assert (mine / "fig3_alpha_rnd.png").stat().st_size > 0  # both panels say there is no data
    md = (mine / "report.md").read_text()
    assert "Figure 2 was not drawn" in md and "fig2_ucb.png" not in md
    assert (mine / "keep.txt").read_text() == "user file"


def test_refuses_a_foreign_out_dir(tree, tmp_path):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("precious")
    (out / "report.md").write_text("# my own report\n")
    with pytest.raises(RunDirError, match="does not hold an earlier maxentdp report"):
        build_report(tree, out, n_bootstrap=100)
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt", "report.md"]
    assert (out / "notes.txt").read_text() == "precious" and (out / "report.md").read_text() == "# my own report\n"


def test_bad_arguments(tree, tmp_path):
    with pytest.raises(ConfigError, match="final-evals"):
        build_report(tree, tmp_path / "o", final_evals=0)
    with pytest.raises(ConfigError, match="bootstrap"):
        build_report(tree, tmp_path / "o", n_bootstrap=50)
    with pytest.raises(RunDirError, match="does not exist"):
        build_report(tmp_path / "nope", tmp_path / "o")
    assert not (tmp_path / "o").exists()


def test_empty_runs_dir_is_one_paragraph(tmp_path):
    (tmp_path / "runs" / "sub").mkdir(parents=True)
    with pytest.raises(RunDirError) as e:
        build_report(tmp_path / "runs", tmp_path / "out")
    msg = str(e.value)
    assert "No run directories found" in msg and "config.json" in msg and "\n" not in msg
    assert not (tmp_path / "out").exists()


def test_cli(tmp_path, capsys):
    runs = tmp_path / "runs"
    make_run(runs, "Swimmer-v5/vanilla/seed0", evals_ending(45.0), env="Swimmer-v5")
    out = tmp_path / "out"
    assert main(["report", str(runs), "--out", str(out), "--bootstrap", "100"]) == 0
    printed = capsys.readouterr().out
    assert "| Swimmer-v5 | Vanilla | 1 | 45.0 (–) |" in printed and str(out / "report.md") in printed
    assert (out / "report.md").exists() and (out / "table1.csv").exists()
    assert main(["report", str(tmp_path / "missing"), "--out", str(tmp_path / "o2")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("maxentdp: error: RUNS_DIR") and "does not exist" in err and "Traceback" not in err
    assert main(["report", str(runs), "--out", str(tmp_path / "o3"), "--final-evals", "0"]) == 2
    assert "--final-evals" in capsys.readouterr().err


# --------------------------------------------------------------------------------------------
# --evaluations: an earlier report's evaluations.csv read back
# --------------------------------------------------------------------------------------------

CSV_HEADER = "env,variant,seed,step,return_mean,wall_s\n"


def test_evaluations_csv_round_trip(report, tmp_path):
    """A report made from nothing but the first report's evaluations.csv has the same table (the budget
    of a CSV run is its task's largest step, so only the 400-step Swimmer run's † is lost) and writes
    the same evaluations.csv again."""
    out, res = report
    again = build_report(None, tmp_path / "again", n_bootstrap=200, evaluations=[out / "evaluations.csv"])
    assert again["runs"] == res["runs"] and again["found"] == 0 and again["from_csv"] == res["runs"]
    assert [(r["task"], r["variant"]) for r in again["rows"]] == [(r["task"], r["variant"]) for r in res["rows"]]
    for new, old in zip(again["rows"], res["rows"]):
        for k in ("n", "finals", "mean", "std", "iqm", "iqm_lo", "iqm_hi"):
            assert new[k] == old[k] or (k != "finals" and math.isnan(new[k]) and math.isnan(old[k])), k
    assert rows_by(res)[("Swimmer-v5", "rnd")]["incomplete"] == 1
    assert rows_by(again)[("Swimmer-v5", "rnd")]["incomplete"] == 0
    assert (tmp_path / "again" / "evaluations.csv").read_text() == (out / "evaluations.csv").read_text()
    md = (tmp_path / "again" / "report.md").read_text()
    assert "no run directories; 13 runs in the evaluations files, 13 used" in md
    assert (tmp_path / "again" / "fig1_learning_curves.png").read_bytes()[:8] == PNG_SIGNATURE
    assert (tmp_path / "again" / "fig2_ucb.png").exists()  # the ucb variant is known by its name


def test_evaluations_csv_merges_with_run_dirs(tmp_path):
    """Each task/variant/seed is counted once, from the copy evaluated furthest (a run directory on a
    tie); the other copy is listed as superseded. A CSV run stopped early is incomplete against its
    task's budget, and its wall times count for steps to return."""
    runs = tmp_path / "runs"
    make_run(runs, "Hopper-v5/vanilla/seed0", [(100, 1.0), (200, 2.0)], env="Hopper-v5", seed=0)  # restarted
    make_run(runs, "Hopper-v5/vanilla/seed1", [(100, 5.0), (200, 6.0), (300, 7.0)], env="Hopper-v5", seed=1)
    make_run(runs, "Hopper-v5/vanilla/seed2", [(100, 9.0), (200, 9.5), (300, 10.0)], env="Hopper-v5", seed=2)
    old = tmp_path / "old.csv"
    old.write_text(
        CSV_HEADER
        + "".join(f"Hopper-v5,vanilla,0,{s},{s / 10},{s / 2}\n" for s in (100, 200, 300))  # finished: wins
        + "Hopper-v5,vanilla,1,100,99.0,\n"  # behind the run directory: superseded
        + "".join(f"Hopper-v5,vanilla,2,{s},{s},\n" for s in (100, 200, 300))  # a tie: the directory wins
        + "Hopper-v5,vanilla,3,100,4.0,60\n"  # only here, stopped at 100 of 300: incomplete
    )
    res = build_report(runs, tmp_path / "out", n_bootstrap=100, evaluations=[old], thresholds={"Hopper-v5": 20})
    (row,) = res["rows"]
    assert row["n"] == 4 and row["finals"] == [30.0, 7.0, 10.0, 4.0]
    assert row["incomplete"] == 1 and row["min_step"] == 100 and row["steps"] == 300
    assert res["found"] == 3 and res["from_csv"] == 2
    assert sorted(d["path"] for d in res["superseded"]) == [
        "Hopper-v5/vanilla/seed0",
        "old.csv: Hopper-v5/vanilla/seed1",
        "old.csv: Hopper-v5/vanilla/seed2",
    ]
    (thr,) = res["threshold_rows"]
    assert thr["per_seed"][0] == (0, 200, 300) and thr["median_wall_s"] == 100.0  # seed 0: 2.0 ... 20 at 200
    md = (tmp_path / "out" / "report.md").read_text()
    assert "## Superseded copies" in md and "Repeated seeds" not in md
    assert "`old.csv: Hopper-v5/vanilla/seed3`: last evaluation at step 100 of 300" in md


@pytest.mark.parametrize(
    "text, match",
    [
        ("env,variant,seed,step\nHopper-v5,vanilla,0,100\n", "lacks the column.s. return_mean"),
        (CSV_HEADER, "has no rows"),
        (CSV_HEADER + "Hopper-v5,vanilla,0,100,1.0,\nHopper-v5,vanilla,0,oops,1.0,\n", "line 3 is not a valid"),
        (CSV_HEADER + "Hopper-v5,vanilla,0,100,nan,\n", "line 2 is not a valid"),
        (CSV_HEADER + "Hopper-v5,vanilla,0,100,1.0,\nHopper-v5,vanilla,0,100,2.0,\n", "line 3 repeats step 100"),
    ],
)
def test_bad_evaluations_csv_is_one_paragraph(tmp_path, text, match):
    bad = tmp_path / "bad.csv"
    bad.write_text(text)
    with pytest.raises(ConfigError, match=match) as e:
        build_report(None, tmp_path / "out", evaluations=[bad])
    assert "\n" not in str(e.value) and "evaluations.csv written by `maxentdp report`" in str(e.value)
    assert not (tmp_path / "out").exists()


def test_evaluations_cli(tmp_path, capsys):
    ev = tmp_path / "ev.csv"
    ev.write_text(CSV_HEADER + "Swimmer-v5,vanilla,0,100,20.0,\nSwimmer-v5,vanilla,0,200,45.0,\n")
    assert main(["report", "--evaluations", str(ev), "--out", str(tmp_path / "o"), "--bootstrap", "100"]) == 0
    assert "| Swimmer-v5 | Vanilla | 1 | 45.0 (–) |" in capsys.readouterr().out
    assert main(["report", "--out", str(tmp_path / "o2")]) == 2
    err = capsys.readouterr().err
    assert "Nothing to report" in err and "--evaluations" in err and "Traceback" not in err
    assert main(["report", "--evaluations", str(tmp_path / "missing.csv"), "--out", str(tmp_path / "o3")]) == 2
    err = capsys.readouterr().err
    assert "missing.csv does not exist" in err and "Traceback" not in err
    assert not (tmp_path / "o2").exists() and not (tmp_path / "o3").exists()


def test_the_report_says_which_metrics_each_policy_writes(tmp_path):
    """SAC has no QNE weights: its runs have no train/qne_weight_max column, and the report says so instead of
    reading the absence as zeros."""
    make_run(tmp_path / "runs", "a/maxentdp", evals_ending(10.0), env="Pendulum-v1", seed=0)
    make_run(tmp_path / "runs", "a/sac", evals_ending(20.0), env="Pendulum-v1", seed=0, algo="sac")
    text = Path(build_report(tmp_path / "runs", tmp_path / "out", figures=False)["report"]).read_text()
    part = text[text.index("## Metrics by policy") :].split("\n\n")[1]
    line = {ln.split("`")[1]: ln for ln in part.splitlines()}
    assert "without" in line["--algo sac"] and "train/qne_weight_max" in line["--algo sac"]
    # SAC always tunes its temperature; this MaxEntDP run does not, so it lacks that metric, and nothing else
    assert line["--algo maxentdp"].split("): ")[-1] == "`temperature/alpha_loss`"

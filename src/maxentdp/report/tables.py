"""Table 1 (markdown and CSV), every evaluation as CSV, and the steps-to-return table."""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Optional

import numpy as np

from .. import paper
from ..config import env_base_name
from ..errors import ConfigError
from .runs import EVAL_COL, Run, variant_label
from .stats import NAN, iqm, iqm_ci

#: The extension study's final returns (data/paper.toml): mean (std) over seeds at SEED_STEPS steps on MuJoCo -v3,
#: keyed by (environment name without version, variant). The UCB rows report no std (None).
SEED_RESULTS: dict[tuple[str, str], tuple[float, Optional[float]]] = paper.seed_table1()
#: The extension study's budget: its numbers are shown only beside runs configured for this many steps.
SEED_STEPS = paper.seed_table1_steps()

DASH = "–"
INCOMPLETE_MARK = "†"


def table_rows(groups: dict[tuple[str, str], list[Run]], final_evals: int = 1, n_bootstrap: int = 2000) -> list[dict]:
    """One dict per (task, variant); missing numbers are NaN."""
    rows = []
    for (task, variant), runs in groups.items():
        x = np.array([r.final(final_evals) for r in runs])
        seed_mean, seed_std = SEED_RESULTS.get((env_base_name(task), variant), (NAN, NAN))
        if max(r.steps for r in runs) != SEED_STEPS:  # another budget: the study's number compares nothing
            seed_mean, seed_std = NAN, NAN
        seed_std = NAN if seed_std is None else seed_std
        mean = float(np.mean(x))
        lo, hi = iqm_ci(x, n_bootstrap)
        incomplete = [r for r in runs if r.incomplete]
        rows.append(
            {
                "task": task,
                "variant": variant,
                "label": variant_label(variant),
                "n": len(runs),
                "mean": mean,
                "std": float(np.std(x, ddof=1)) if len(x) >= 2 else NAN,
                "iqm": float(iqm(x)),
                "iqm_lo": lo,
                "iqm_hi": hi,
                "seed_mean": float(seed_mean),
                "seed_std": float(seed_std),
                "diff": mean - seed_mean,
                "incomplete": len(incomplete),
                "min_step": min(r.last_step for r in runs),
                "steps": max(r.steps for r in runs),
                "finals": [float(v) for v in x],
                "seeds": [r.seed for r in runs],
            }
        )
    return rows


def _fmt(x: float, signed: bool = False) -> str:
    if x is None or not math.isfinite(x):
        return DASH
    return f"{x:+.1f}" if signed else f"{x:.1f}"


def table_caption(final_evals: int, n_bootstrap: int) -> str:
    last = "the evaluation at its last step" if final_evals == 1 else f"its last {final_evals} evaluations"
    return (
        f"**Table 1.** Final evaluation return per task and variant. A run's *final* return is the mean of "
        f"`eval/return_mean` over {last}; the table gives the mean (sample std, ddof = 1) of the final "
        f"returns over the n seeds and their IQM (interquartile mean, the 25%-trimmed mean) with a 95% "
        f'percentile-bootstrap CI over seeds ({n_bootstrap} resamples). "Extension study" is the extension '
        f"study's mean (std) on MuJoCo -v3 at 1e6 steps (no std was reported for UCB), shown only for runs "
        f"configured for 1e6 steps (– otherwise); it was run on -v3 environments, so differences at other "
        f"environment versions are not like-for-like. {INCOMPLETE_MARK} = at least one seed stopped before its "
        f"configured steps (see the notes below the table)."
    )


def table_markdown(rows: list[dict], final_evals: int, n_bootstrap: int) -> str:
    lines = [
        table_caption(final_evals, n_bootstrap),
        "",
        "| Task | Variant | n | Final mean (std) | IQM [95% CI] | Extension study (-v3, 1e6) | Ours − study |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    notes = []
    for r in rows:
        cell = f"{_fmt(r['mean'])} ({_fmt(r['std'])})"
        if r["incomplete"]:
            cell += f" {INCOMPLETE_MARK}"
            notes.append(
                f"{INCOMPLETE_MARK} {r['task']} / {r['label']}: {r['incomplete']} of {r['n']} seeds "
                f"incomplete; lowest last evaluation at step {r['min_step']} of {r['steps']}."
            )
        ci = DASH if not math.isfinite(r["iqm_lo"]) else f"{_fmt(r['iqm_lo'])}, {_fmt(r['iqm_hi'])}"
        seed = _fmt(r["seed_mean"]) + (f" ({_fmt(r['seed_std'])})" if math.isfinite(r["seed_std"]) else "")
        lines.append(
            f"| {r['task']} | {r['label']} | {r['n']} | {cell} | {_fmt(r['iqm'])} [{ci}] | {seed} | "
            f"{_fmt(r['diff'], signed=True)} |"
        )
    if not rows:
        lines.append("| – | – | 0 | – | – | – | – |")
    if notes:
        lines += [""] + [n + "  " for n in notes[:-1]] + notes[-1:]
    return "\n".join(lines) + "\n"


CSV_COLUMNS = (
    "task",
    "variant",
    "label",
    "n",
    "mean",
    "std",
    "iqm",
    "iqm_lo",
    "iqm_hi",
    "seed_mean",
    "seed_std",
    "diff",
    "incomplete",
    "min_step",
    "steps",
)


def write_table_csv(rows: list[dict], path: Path) -> None:
    """Plain numbers (``repr`` of floats), empty cells for missing values, one header line."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CSV_COLUMNS)
        for r in rows:
            w.writerow([_csv_cell(r[c]) for c in CSV_COLUMNS])


def _csv_cell(v) -> str:
    if isinstance(v, (float, np.floating)):
        return repr(float(v)) if math.isfinite(v) else ""
    return str(v)


EVALS_COLUMNS = ("env", "variant", "seed", "step", "return_mean", "wall_s")


def write_evaluations_csv(groups: dict[tuple[str, str], list[Run]], path: Path) -> None:
    """One row per evaluation of every used run: env, variant, seed, step, return_mean and wall_s (the
    run's training wall time at that evaluation from its wall.csv; empty where the run has none)."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(EVALS_COLUMNS)
        for (task, variant), runs in groups.items():
            for r in runs:
                for step, ret in zip(*r.series[EVAL_COL]):
                    wall = r.wall.get(int(step))
                    w.writerow(
                        [
                            task,
                            variant,
                            "" if r.seed is None else r.seed,
                            int(step),
                            repr(float(ret)),
                            "" if wall is None else f"{wall:.1f}",
                        ]
                    )


def parse_thresholds(items) -> dict[str, float]:
    """``["Hopper-v5=1000", ...]`` -> {env: return}; a clear error for anything else."""
    out = {}
    for item in items or []:
        env, sep, value = str(item).partition("=")
        try:
            x = float(value)
            ok = bool(sep and env.strip()) and math.isfinite(x)
        except ValueError:
            ok = False
        if not ok:
            raise ConfigError(
                f"Invalid --threshold {item!r}: write ENV=RETURN, e.g. --threshold Hopper-v5=1000 "
                "(repeat the option for several tasks)."
            )
        out[env.strip()] = x
    return out


def first_reach(run: Run, threshold: float) -> Optional[int]:
    """The first evaluation step whose ``eval/return_mean`` is at least ``threshold`` (None if none)."""
    steps, vals = run.series[EVAL_COL]
    hit = np.nonzero(vals >= threshold)[0]
    return int(steps[hit[0]]) if len(hit) else None


def threshold_rows(groups: dict[tuple[str, str], list[Run]], thresholds: dict[str, float]) -> list[dict]:
    """Per (task, variant) with a threshold: each seed's steps to reach it, and the median over seeds
    (runs that never reached it count as not reached; the median is over the seeds that did)."""
    rows = []
    for (task, variant), runs in groups.items():
        if task not in thresholds:
            continue
        per = [(r.seed, first_reach(r, thresholds[task]), r.last_step) for r in runs]
        hits = [s for _, s, _ in per if s is not None]
        walls = [r.wall.get(s) for r, (_, s, _) in zip(runs, per) if s is not None]
        rows.append(
            {
                "task": task,
                "variant": variant,
                "label": variant_label(variant),
                "threshold": thresholds[task],
                "n": len(runs),
                "reached": len(hits),
                "median_steps": float(np.median(hits)) if hits else NAN,
                "median_wall_s": float(np.median(walls)) if hits and None not in walls else NAN,
                "per_seed": per,
            }
        )
    return rows


def threshold_markdown(rows: list[dict]) -> str:
    lines = [
        "**Steps to return.** Environment steps until an evaluation (`eval/return_mean`) first reaches the "
        "threshold: median over the seeds that reached it, and each seed's step (– = not reached by its "
        "last evaluation, given in brackets). Wall time is each run's own training wall clock from its "
        "`wall.csv` and compares nothing across runs that shared a machine with other work.",
        "",
        "| Task | Threshold | Variant | reached | median steps | median wall (min) | per seed |",
        "|---|---:|---|---:|---:|---:|---|",
    ]
    for r in rows:
        seeds = ", ".join(
            f"{s}: {DASH if hit is None else hit}" + ("" if hit is not None else f" [{last}]")
            for s, hit, last in r["per_seed"]
        )
        wall = DASH if not math.isfinite(r["median_wall_s"]) else f"{r['median_wall_s'] / 60:.1f}"
        steps = DASH if not math.isfinite(r["median_steps"]) else f"{r['median_steps']:.0f}"
        lines.append(
            f"| {r['task']} | {r['threshold']:g} | {r['label']} | {r['reached']}/{r['n']} | {steps} | "
            f"{wall} | {seeds} |"
        )
    if not rows:
        lines.append("| – | – | – | – | – | – | no run of a task with a threshold |")
    return "\n".join(lines) + "\n"

"""Reading runs: every run directory under a directory (found by :func:`maxentdp.rundir.find_run_dirs`),
its configuration, sweep trial and metrics, its variant's name and label; the runs of an earlier report's
``evaluations.csv``; merging the two, and grouping by task and variant."""

from __future__ import annotations

import csv
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from .. import rundir
from ..config import env_base_name
from ..errors import ConfigError, RunDirError
from ..metric_names import EVAL_RETURN, RND_BONUS, UCB_BONUS

EVAL_COL = EVAL_RETURN
ALPHA_COL = "temperature/alpha_ratio"
RND_COL = RND_BONUS
UCB_COL = UCB_BONUS

# The extension study's order of tasks and variants (table rows and figure legends).
TASK_ORDER = ("HalfCheetah", "Swimmer", "Hopper", "Walker2d", "Ant", "Humanoid")
VARIANT_ORDER = (
    "vanilla",
    "rnd",
    "auto-alpha",
    "auto-alpha+rnd",
    "ucb-0.01-n5",
    "ucb-0.1-n5",
    "ucb-0.2-n5",
    "ucb-0.4-n5",
    "ucb-0.1-n10",
)


# --------------------------------------------------------------------------------------------
# Variants
# --------------------------------------------------------------------------------------------


def variant_name(resolved: dict) -> str:
    """Variant of a run from its resolved configuration, e.g. ``"auto-alpha+rnd"``, ``"ucb-0.1-n5"``.

    Parts in this order: ``auto-alpha``, ``rnd``, ``ucb-<coef>-n<critics>``, joined by ``+``;
    ``vanilla`` when none. SAC runs are prefixed ``sac-``; their temperature is always learned
    (``--algo sac`` resolves ``auto_alpha`` to true), so ``auto-alpha`` is not repeated for them:
    plain SAC is ``sac-vanilla``.
    """
    sac = resolved.get("algo", "maxentdp") == "sac"
    parts = []
    if resolved.get("auto_alpha") and not sac:
        parts.append("auto-alpha")
    if resolved.get("rnd"):
        parts.append("rnd")
    ucb = float(resolved.get("ucb_coef") or 0.0)
    if ucb > 0:
        parts.append(f"ucb-{ucb:g}-n{int(resolved.get('critics', 2))}")
    name = "+".join(parts) or "vanilla"
    return f"sac-{name}" if sac else name


def _part_label(part: str) -> Optional[str]:
    if part in ("auto-alpha", "rnd"):
        return {"auto-alpha": "Auto-alpha", "rnd": "RND"}[part]
    m = re.fullmatch(r"ucb-([0-9.eE-]+)-n(\d+)", part)
    return f"UCB λ={m.group(1)}, N={m.group(2)}" if m else None


def _core_label(variant: str) -> Optional[str]:
    if variant == "vanilla":
        return "Vanilla"
    labels = [_part_label(p) for p in variant.split("+")]
    return None if None in labels else " + ".join(labels)


def variant_label(variant: str) -> str:
    """Display label: ``"auto-alpha+rnd" -> "Auto-alpha + RND"``, ``"ucb-0.1-n5" -> "UCB λ=0.1, N=5"``."""
    if variant in ("sac", "sac-vanilla"):
        return "SAC"
    if variant.startswith("sac-"):
        core = _core_label(variant[4:])
        return variant if core is None else f"SAC + {core}"
    core = _core_label(variant)
    return variant if core is None else core


def variant_key(variant: str) -> tuple:
    """Sort key of a variant: the extension study's order, then the others by name."""
    return (VARIANT_ORDER.index(variant), "") if variant in VARIANT_ORDER else (len(VARIANT_ORDER), variant)


def _task_key(task: str) -> tuple:
    base = env_base_name(task)
    return (TASK_ORDER.index(base) if base in TASK_ORDER else len(TASK_ORDER), base, task)


# --------------------------------------------------------------------------------------------
# Reading run directories
# --------------------------------------------------------------------------------------------


@dataclass
class Run:
    """One run: a run directory, or (``source == "csv"``) one task/variant/seed of an earlier report's
    ``evaluations.csv``, which has evaluations only. ``skip`` is the reason it cannot be used (None when it can)."""

    path: Path
    rel: str  # path relative to RUNS_DIR (for display)
    skip: Optional[str] = None
    env: str = ""
    variant: str = ""
    seed: Optional[int] = None
    steps: int = 0  # configured (resolved) total steps
    experiment: Optional[str] = None
    resolved: dict = field(default_factory=dict)
    package_version: Optional[str] = None
    machine: Optional[str] = None  # "CPU model (backend)" from config.json's `machine`; None before it was recorded
    series: dict = field(default_factory=dict)  # column -> (steps array, values array), finite cells only
    wall: dict = field(default_factory=dict)  # evaluation step -> training wall seconds so far (wall.csv)
    source: str = "dir"  # "dir": a run directory; "csv": rows of an evaluations.csv

    @property
    def eval_steps(self) -> np.ndarray:
        return self.series[EVAL_COL][0]

    @property
    def last_step(self) -> int:
        return int(self.eval_steps[-1])

    @property
    def incomplete(self) -> bool:
        return self.last_step < self.steps

    @property
    def is_ucb(self) -> bool:
        if self.source == "csv":  # no configuration: the variant's name says it (see variant_name)
            return any(p.startswith("ucb-") for p in self.variant.removeprefix("sac-").split("+"))
        return float(self.resolved.get("ucb_coef") or 0.0) > 0

    def final(self, k: int) -> float:
        """Mean ``eval/return_mean`` of the last ``k`` evaluations (all of them if there are fewer)."""
        return float(np.mean(self.series[EVAL_COL][1][-k:]))


def _read_json(path: Path) -> dict:
    with open(path) as f:
        d = json.load(f)
    if not isinstance(d, dict):
        raise ValueError("not a JSON object")
    return d


def load_run(run_dir: Path, runs_dir: Path) -> Run:
    """Read one run directory; never raises (an unusable run comes back with ``skip`` set)."""
    run = Run(path=run_dir, rel=str(run_dir.relative_to(runs_dir)) if run_dir != runs_dir else ".")
    try:
        manifest = rundir.read_manifest(run_dir)
    except (OSError, ValueError, KeyError, TypeError) as e:
        run.skip = f"{rundir.CONFIG_FILE} cannot be read ({e})"
        return run
    resolved = manifest.resolved
    if "env" not in resolved:
        run.skip = "config.json has no 'resolved' configuration with an 'env' (not written by `maxentdp train`)"
        return run
    trial = {}
    if (run_dir / rundir.TRIAL_FILE).is_file():
        try:
            trial = _read_json(run_dir / rundir.TRIAL_FILE)
        except (OSError, ValueError):
            trial = {}  # the variant is then derived from config.json
    run.resolved, run.env = resolved, str(resolved["env"])
    run.variant = str(trial.get("variant") or variant_name(resolved))
    run.seed = resolved.get("seed", trial.get("seed"))
    run.steps = int(resolved.get("steps") or trial.get("steps") or 0)
    run.experiment = trial.get("experiment")
    run.package_version = manifest.package_version or None
    machine = manifest.made_with.get("machine")
    if isinstance(machine, dict) and machine.get("cpu"):
        run.machine = f"{machine['cpu']} ({machine.get('jax_backend', '?')})"
    if not (run_dir / rundir.METRICS_FILE).is_file():
        run.skip = f"no {rundir.METRICS_FILE} (the run never started logging)"
        return run
    try:
        run.series = rundir.read_metrics(run_dir)
    except (OSError, ValueError, UnicodeDecodeError) as e:
        run.skip = f"{rundir.METRICS_FILE} cannot be read ({e})"
        return run
    run.wall = rundir.read_wall(run_dir)
    if EVAL_COL not in run.series or not len(run.series[EVAL_COL][0]):
        run.skip = (
            "no evaluation rows in metrics.csv (eval_episodes is 0, or the run stopped before its first evaluation)"
        )
    return run


def collect_runs(runs_dir) -> list[Run]:
    """Every run directory under ``runs_dir``, read; unusable ones have ``skip`` set to the reason."""
    runs_dir = Path(runs_dir)
    return [load_run(d, runs_dir) for d in rundir.find_run_dirs(runs_dir)]


#: The columns an evaluations.csv must have (``wall_s`` may be missing or empty).
CSV_REQUIRED = ("env", "variant", "seed", "step", "return_mean")


def _csv_error(path: Path, what: str, option: str) -> ConfigError:
    return ConfigError(
        f"{option} {path}: {what}. The file must be an evaluations.csv written by `maxentdp report` "
        f"(header {', '.join(CSV_REQUIRED)}, wall_s; one row per evaluation); pass that file, or leave "
        f"{option} out."
    )


def load_evaluations_csv(path, option: str = "--evaluations") -> list[Run]:
    """The runs in an ``evaluations.csv`` written by an earlier report, one per (env, variant, seed).

    This is how a study outlives its run directories (a lost machine, a deleted checkpoint tree): the
    report's CSV is the study's record, and a later report reads it back. Such a run has evaluations and
    wall times only, no configuration or training metrics, so it counts in Table 1, Figure 1 and steps to
    return but not in Figures 2-3. Its configured budget is not in the file: it is taken as the largest
    step of its task in the file (a study gives every trial of a task one budget), so a run that stopped
    early is marked incomplete. Malformed files raise :class:`ConfigError`, a missing one :class:`RunDirError`
    (``option`` is the command-line option their message names).
    """
    path = Path(path)
    if not path.is_file():
        raise RunDirError(
            f"{option} {path} does not exist or is not a file. Pass the evaluations.csv that an "
            "earlier `maxentdp report` wrote into its --out directory."
        )
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
            header = rows[0].keys() if rows else []
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise _csv_error(path, f"cannot be read ({e})", option) from None
    missing = [c for c in CSV_REQUIRED if c not in header]
    if not rows or missing:
        raise _csv_error(path, "has no rows" if not rows else f"lacks the column(s) {', '.join(missing)}", option)
    evals: dict[tuple, dict[int, tuple]] = {}
    for line, row in enumerate(rows, start=2):
        try:
            seed = None if not (row["seed"] or "").strip() else int(row["seed"])
            step, ret = int(row["step"]), float(row["return_mean"])
            wall = float(row["wall_s"]) if (row.get("wall_s") or "").strip() else None
            if not row["env"] or not row["variant"] or not math.isfinite(ret):
                raise ValueError
        except (TypeError, ValueError):
            raise _csv_error(path, f"line {line} is not a valid evaluation ({dict(row)})", option) from None
        per = evals.setdefault((row["env"], row["variant"], seed), {})
        if step in per:
            raise _csv_error(
                path, f"line {line} repeats step {step} of {row['env']} / {row['variant']} seed {seed}", option
            )
        per[step] = (ret, wall)
    budget: dict[str, int] = {}
    for (env, _, _), per in evals.items():
        budget[env] = max(budget.get(env, 0), max(per))
    runs = []
    for (env, variant, seed), per in evals.items():
        steps = np.array(sorted(per), dtype=np.int64)
        vals = np.array([per[s][0] for s in steps], dtype=np.float64)
        runs.append(
            Run(
                path=path,
                rel=f"{path.name}: {env}/{variant}/seed{'' if seed is None else seed}",
                env=env,
                variant=variant,
                seed=seed,
                steps=budget[env],
                series={EVAL_COL: (steps, vals)},
                wall={int(s): per[s][1] for s in steps if per[s][1] is not None},
                source="csv",
            )
        )
    return runs


def merge_runs(dir_runs: list[Run], csv_runs: list[Run]) -> tuple[list[Run], list[tuple[Run, Run]]]:
    """Run directories and evaluations-CSV runs as one list, with each (env, variant, seed) counted once: the
    copy whose last evaluation is latest wins (a run directory on a tie, then the first in path order, then
    the earlier file), so an old record never hides newer progress and a restarted run never hides a
    finished record. Two run directories of one task, variant and seed (a copied directory, a rerun) are not
    two independent seeds either: the same rule keeps one. Returns (runs, [(superseded, kept), ...])."""
    usable = [r for r in dir_runs if r.skip is None]
    by_key: dict[tuple, list[Run]] = {}
    for r in usable + csv_runs:
        by_key.setdefault((r.env, r.variant, r.seed), []).append(r)
    dropped: list[tuple[Run, Run]] = []
    for rs in by_key.values():
        best = max(rs, key=lambda r: r.last_step)  # the first of the latest: dirs (in path order) before CSVs
        dropped += [(r, best) for r in rs if r is not best]
    gone = {id(r) for r, _ in dropped}
    return [r for r in dir_runs + csv_runs if id(r) not in gone], dropped


def group_runs(runs: list[Run]) -> dict[tuple[str, str], list[Run]]:
    """Usable runs by (task, variant), in the extension study's order."""
    groups: dict[tuple[str, str], list[Run]] = {}
    for r in runs:
        if r.skip is None:
            groups.setdefault((r.env, r.variant), []).append(r)
    order = sorted(groups, key=lambda k: (_task_key(k[0]), variant_key(k[1])))
    return {k: sorted(groups[k], key=lambda r: (r.seed if isinstance(r.seed, int) else -1, r.rel)) for k in order}

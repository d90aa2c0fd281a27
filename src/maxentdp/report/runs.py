"""Reading runs: every run directory under a directory (found by :func:`maxentdp.rundir.find_run_dirs`),
its configuration, sweep trial and metrics, its variant's name and label, and grouping by task and variant."""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from .. import rundir
from ..config import env_base_name
from ..logger import EVAL_COLUMNS

EVAL_COL = EVAL_COLUMNS[0]  # "eval/return_mean"
ALPHA_COL = "temperature/alpha_ratio"
RND_COL = "explore/rnd_bonus"
UCB_COL = "explore/ucb_bonus"

# The seed report's order of tasks and variants (table rows and figure legends).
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
    """Sort key of a variant: the seed report's order, then the others by name."""
    return (VARIANT_ORDER.index(variant), "") if variant in VARIANT_ORDER else (len(VARIANT_ORDER), variant)


def _task_key(task: str) -> tuple:
    base = env_base_name(task)
    return (TASK_ORDER.index(base) if base in TASK_ORDER else len(TASK_ORDER), base, task)


# --------------------------------------------------------------------------------------------
# Reading run directories
# --------------------------------------------------------------------------------------------


@dataclass
class Run:
    """One run directory. ``skip`` is the reason it cannot be used (None when it can)."""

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
    series: dict = field(default_factory=dict)  # column -> (steps array, values array), finite cells only
    wall: dict = field(default_factory=dict)  # evaluation step -> training wall seconds so far (wall.csv)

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
        info = _read_json(run_dir / rundir.CONFIG_FILE)
    except (OSError, ValueError) as e:
        run.skip = f"{rundir.CONFIG_FILE} cannot be read ({e})"
        return run
    resolved = info.get("resolved")
    if not isinstance(resolved, dict) or "env" not in resolved:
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
    run.package_version = info.get("package_version")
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


def group_runs(runs: list[Run]) -> dict[tuple[str, str], list[Run]]:
    """Usable runs by (task, variant), in the seed report's order."""
    groups: dict[tuple[str, str], list[Run]] = {}
    for r in runs:
        if r.skip is None:
            groups.setdefault((r.env, r.variant), []).append(r)
    order = sorted(groups, key=lambda k: (_task_key(k[0]), variant_key(k[1])))
    return {k: sorted(groups[k], key=lambda r: (r.seed if isinstance(r.seed, int) else -1, r.rel)) for k in order}

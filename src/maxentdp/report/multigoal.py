"""``maxentdp multigoal-figure``: the multi-goal picture and record from trained runs (docs/multigoal.md).

For each run of ``maxentdp/MultiGoal-v0`` under a directory, the trained policy is loaded with
:func:`maxentdp.load` and

* rolled out for ``episodes`` episodes from the task's initial state (the origin, with the task's
  ``init_sigma`` jitter), acting with one policy sample per step (``Policy.act(obs, candidates=1)``: the
  stochastic policy that was trained, for MaxEntDP and SAC alike);
* sampled ``samples`` times at the origin and at two other states (those of the authors' plotter:
  :data:`maxentdp.multigoal.PLOT_STATES`), with the Kozachenko-Leonenko entropy estimate of each cloud.

The record is one row per (variant, seed, goal) with the number of episodes that ended at that goal
(``goal = none``: the episode reached no goal within the time limit); the figure draws one seed per variant:
its rollouts over the contours of the distance cost and its action samples at the three states.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from .. import rundir
from ..errors import ConfigError, RunDirError
from ..multigoal import ENV_ID, PLOT_STATES, MultiGoalEnv, goal_label
from .runs import load_run

NONE = "none"
RECORD_COLUMNS = ("variant", "seed", "goal", "episodes")


# --------------------------------------------------------------------------------------------
# Measurements
# --------------------------------------------------------------------------------------------


def knn_entropy(x) -> float:
    """Differential entropy (nats) of the distribution of samples ``x`` (M, d) by the Kozachenko-Leonenko
    1-nearest-neighbour estimate (Kozachenko & Leonenko 1987; Kraskov et al. 2004, Eq. 20 with k = 1):
    H = psi(M) - psi(1) + log V_d + (d / M) sum_i log r_i, with r_i the Euclidean distance from sample i to
    its nearest other sample and V_d = pi^(d/2) / Gamma(d/2 + 1) the volume of the unit ball.

    Samples that coincide (an atom: actions clipped onto a corner of the box) have no density; the estimate
    is then -inf, which is what the entropy of such a distribution is."""
    from scipy.spatial import cKDTree
    from scipy.special import digamma, gammaln

    x = np.asarray(x, np.float64)
    if x.ndim != 2 or len(x) < 2:
        raise ValueError(f"knn_entropy needs at least two samples of shape (M, d), got shape {x.shape}.")
    m, d = x.shape
    r = cKDTree(x).query(x, k=2)[0][:, 1]
    if np.any(r == 0):
        return -math.inf
    log_ball = 0.5 * d * math.log(math.pi) - float(gammaln(0.5 * d + 1.0))
    return float(digamma(m) - digamma(1) + log_ball + d * np.mean(np.log(r)))


@dataclass
class Rollouts:
    """``paths[i]``: the positions (n_i + 1, 2) of episode i, its initial one first; ``goals[i]``: the index
    of the goal it ended at, -1 for none."""

    paths: list
    goals: np.ndarray


def rollouts(policy, episodes: int = 100, seed: int = 0, candidates: int = 1, env_kwargs=None) -> Rollouts:
    """``episodes`` episodes of ``policy`` (a :class:`maxentdp.api.Policy`) from the task's initial state,
    episode i reset with seed ``seed * 100_003 + i``; all episodes step together (one batched ``act`` per
    step, always of ``episodes`` observations, so that it compiles once)."""
    import gymnasium as gym

    envs = [gym.make(ENV_ID, disable_env_checker=True, **(env_kwargs or {})) for _ in range(episodes)]
    try:
        obs = np.stack([e.reset(seed=seed * 100_003 + i)[0] for i, e in enumerate(envs)])
        paths = [[o.copy()] for o in obs]
        goals = np.full(episodes, -1)
        live = np.ones(episodes, bool)
        while live.any():
            acts = policy.act(obs, candidates=candidates)
            for i in np.flatnonzero(live):
                o, _, term, trunc, info = envs[i].step(acts[i])
                obs[i] = o
                paths[i].append(o.copy())
                if term or trunc:
                    live[i] = False
                    goals[i] = info["goal"]
        return Rollouts([np.stack(p) for p in paths], goals)
    finally:
        for e in envs:
            e.close()


def coverage(goals, n_goals: int) -> list[int]:
    """Episodes ending at each goal (in the task's order), then at none: ``n_goals + 1`` counts."""
    goals = np.asarray(goals)
    return [int(np.sum(goals == g)) for g in range(n_goals)] + [int(np.sum(goals < 0))]


def action_samples(policy, state, n: int = 500, candidates: int = 1) -> np.ndarray:
    """``n`` actions of ``policy`` at one state: (n, 2)."""
    return np.asarray(policy.act(np.tile(np.asarray(state, np.float32), (n, 1)), candidates=candidates))


# --------------------------------------------------------------------------------------------
# Runs
# --------------------------------------------------------------------------------------------


@dataclass
class Result:
    """What one run's policy did: its rollouts, and its action samples and their entropy at each state."""

    variant: str
    seed: int
    run_dir: Path
    algo: str
    temperature: Optional[float]
    step: int
    rollouts: Rollouts
    states: tuple = PLOT_STATES
    samples: list = field(default_factory=list)
    entropies: list = field(default_factory=list)

    @property
    def label(self) -> str:
        if self.algo == "sac":
            return "SAC (tanh-Gaussian)"
        return "MaxEntDP (diffusion)" + (f", α = {self.temperature:g}" if self.temperature is not None else "")


def find_runs(runs_dir) -> list[tuple[str, int, Path]]:
    """(variant, seed, run directory) of every run of the multi-goal task under ``runs_dir``: MaxEntDP's
    variants first, then SAC's, each by name and seed."""
    runs_dir = Path(runs_dir)
    if not runs_dir.is_dir():
        raise RunDirError(
            f"{runs_dir} is not a directory. Give the directory the runs were written to, e.g. "
            "`maxentdp sweep multigoal --runs-dir runs/` writes them under runs/multigoal."
        )
    found = []
    for d in rundir.find_run_dirs(runs_dir):
        run = load_run(d, runs_dir)
        if run.env == ENV_ID and run.resolved:
            found.append((run.resolved.get("algo") == "sac", run.variant, int(run.seed or 0), d))
    if not found:
        raise RunDirError(
            f"No run of {ENV_ID} under {runs_dir}. Train them first, e.g. "
            f"`maxentdp sweep multigoal --runs-dir {runs_dir}`."
        )
    return [t[1:] for t in sorted(found, key=lambda t: t[:3])]


def analyse(
    run_dir, variant: str, seed: int, episodes: int = 100, samples: int = 500, states=PLOT_STATES, draw_seed: int = 0
) -> Result:
    """Load ``run_dir``'s policy (:func:`maxentdp.load`) and measure it (the module's docstring)."""
    from ..api import load

    policy = load(run_dir, seed=draw_seed)
    ro = rollouts(policy, episodes, seed=draw_seed)
    clouds = [action_samples(policy, s, samples) for s in states]
    cfg = policy.config
    return Result(
        variant=variant,
        seed=seed,
        run_dir=Path(run_dir),
        algo=cfg.algo,
        temperature=None if cfg.algo == "sac" or cfg.auto_alpha else cfg.temperature,
        step=policy.step,
        rollouts=ro,
        states=tuple(tuple(map(float, s)) for s in states),
        samples=clouds,
        entropies=[knn_entropy(c) for c in clouds],
    )


def record_rows(results: list[Result]) -> list[dict]:
    """The record's rows: per result, one per goal (the task's order) and one for ``none``."""
    labels = [goal_label(g) for g in MultiGoalEnv().goal_positions] + [NONE]
    rows = []
    for r in results:
        for label, n in zip(labels, coverage(r.rollouts.goals, len(labels) - 1)):
            rows.append({"variant": r.variant, "seed": r.seed, "goal": label, "episodes": n})
    return rows


def write_record(results: list[Result], path) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=RECORD_COLUMNS, lineterminator="\n")
        w.writeheader()
        w.writerows(record_rows(results))


def read_record(path) -> dict[tuple[str, int], dict[str, int]]:
    """A record back as ``{(variant, seed): {goal: episodes}}``."""
    out: dict = {}
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            out.setdefault((row["variant"], int(row["seed"])), {})[row["goal"]] = int(row["episodes"])
    return out


def goals_covered(counts: dict[str, int], episodes: int, share: float = 0.10) -> int:
    """How many goals (not ``none``) received at least ``share`` of the ``episodes``."""
    return sum(1 for g, n in counts.items() if g != NONE and n >= share * episodes)


# --------------------------------------------------------------------------------------------
# The figure
# --------------------------------------------------------------------------------------------


def draw_figure(results: list[Result], path) -> Path:
    """One row per result: its rollouts over the distance cost's contours, then its actions at each state."""
    from .figures import pyplot

    plt = pyplot()
    env = MultiGoalEnv()
    n_states = max(len(r.states) for r in results)
    fig, axes = plt.subplots(
        len(results),
        1 + n_states,
        figsize=(4.2 + 3.0 * n_states, 4.2 * len(results)),
        squeeze=False,
        gridspec_kw={"width_ratios": [1.4] + [1.0] * n_states},
    )
    lo, hi = env.xlim, env.ylim
    xs, ys = np.linspace(lo[0], lo[1], 281), np.linspace(hi[0], hi[1], 281)
    X, Y = np.meshgrid(xs, ys)
    cost = env.distance_cost_coeff * np.min(env.goal_distances(np.stack([X, Y], -1)) ** 2, axis=-1)
    colors = plt.get_cmap("tab10")
    labels = [goal_label(g) for g in env.goal_positions]
    for row, r in zip(axes, results):
        ax = row[0]
        cs = ax.contour(X, Y, cost, levels=np.arange(2.5, 50, 5.0), cmap="Greys", linewidths=0.6, alpha=0.8)
        ax.clabel(cs, cs.levels[::2], inline=True, fontsize=6, fmt="%.0f")
        for xy, g in zip(r.rollouts.paths, r.rollouts.goals):
            ax.plot(xy[:, 0], xy[:, 1], color=colors(g) if g >= 0 else "0.45", lw=0.6, alpha=0.55)
        counts = coverage(r.rollouts.goals, len(env.goal_positions))
        for i, (gx, gy) in enumerate(env.goal_positions):
            ax.add_patch(plt.Circle((gx, gy), env.goal_threshold, fill=False, color=colors(i), lw=1.4))
            ax.annotate(
                str(counts[i]), (gx, gy), ha="center", va="center", fontsize=9, fontweight="bold", color=colors(i)
            )
        ax.set_xlim(lo)
        ax.set_ylim(hi)
        ax.set_aspect("equal")
        ax.set_title(
            f"{r.label}\n{r.variant}, seed {r.seed}, step {r.step:,}: {len(r.rollouts.paths)} rollouts"
            + (f", {counts[-1]} at no goal" if counts[-1] else ""),
            fontsize=9,
        )
        ax.set_xlabel("x")
        ax.set_ylabel("y")
        for ax, s, a, h in zip(row[1:], r.states, r.samples, r.entropies):
            for i, g in enumerate(env.goal_positions):  # the direction of each goal, for orientation
                v = (g - np.asarray(s)) / max(np.linalg.norm(g - np.asarray(s)), 1e-9)
                ax.plot([0, 1.35 * v[0]], [0, 1.35 * v[1]], color=colors(i), lw=0.8, ls="--", alpha=0.6)
            ax.add_patch(plt.Rectangle((-1, -1), 2, 2, fill=False, color="0.5", lw=0.8))
            ax.scatter(a[:, 0], a[:, 1], s=4, color="k", alpha=0.45, lw=0)
            ax.set_xlim(-1.4, 1.4)
            ax.set_ylim(-1.4, 1.4)
            ax.set_aspect("equal")
            ax.set_title(f"{len(a)} actions at s = ({s[0]:g}, {s[1]:g})\nentropy ≈ {h:.2f} nats", fontsize=9)
            ax.set_xlabel("a_x")
            ax.set_ylabel("a_y")
    handles = [plt.Line2D([], [], color=colors(i), lw=1.5, label=f"goal {lab}") for i, lab in enumerate(labels)]
    handles.append(plt.Line2D([], [], color="0.45", lw=1.5, label="no goal"))
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=8, frameon=False)
    fig.suptitle(
        f"{ENV_ID} (Haarnoja et al. 2017): rollouts over the distance cost min_g |s - g|², and sampled actions",
        fontsize=11,
    )
    fig.tight_layout(rect=(0, 0.03, 1, 0.97))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# --------------------------------------------------------------------------------------------
# The command
# --------------------------------------------------------------------------------------------


def add_parser(sub) -> None:
    """The ``multigoal-figure`` subcommand's arguments (registered by :mod:`maxentdp.cli`)."""
    p = sub.add_parser(
        "multigoal-figure",
        help="the multi-goal picture (rollouts and action samples per method) and its coverage record",
        description=(
            f"Load every {ENV_ID} run under RUNS_DIR (e.g. runs/multigoal of `maxentdp sweep multigoal`), roll "
            "its policy out from the origin and sample its actions at three states; write the figure (PNG, one "
            "seed per variant) and the record (CSV: variant,seed,goal,episodes). See docs/multigoal.md."
        ),
    )
    p.add_argument("runs_dir", help="a directory holding run directories of the multi-goal task (any depth)")
    p.add_argument("--out", required=True, help="the figure's PNG file (written; an existing file is replaced)")
    p.add_argument("--csv", default=None, help="also write the record here (CSV: variant,seed,goal,episodes)")
    p.add_argument("--episodes", type=int, default=100, help="rollouts per run (default 100)")
    p.add_argument("--samples", type=int, default=500, help="sampled actions per state (default 500)")
    p.add_argument(
        "--figure-seed",
        type=int,
        default=None,
        help="the training seed drawn in the figure (default: each variant's lowest); the record has every seed",
    )


def cli_multigoal_figure(args) -> int:
    out = Path(args.out)
    if out.suffix.lower() != ".png":
        raise ConfigError(f"--out {out}: the figure is written as PNG; give a file name ending in .png.")
    if args.csv is not None and Path(args.csv).suffix.lower() != ".csv":
        raise ConfigError(f"--csv {args.csv}: give a file name ending in .csv.")
    if args.episodes < 1 or args.samples < 2:
        raise ConfigError(
            f"--episodes {args.episodes} / --samples {args.samples}: roll out at least one episode and draw at "
            "least two samples (the entropy estimate needs two)."
        )
    runs = find_runs(args.runs_dir)
    results = []
    for variant, seed, d in runs:
        r = analyse(d, variant, seed, episodes=args.episodes, samples=args.samples)
        counts = coverage(r.rollouts.goals, len(MultiGoalEnv().goal_positions))
        print(
            f"{variant} seed {seed}: episodes per goal {counts[:-1]}, none {counts[-1]}; "
            f"entropy at the origin {r.entropies[0]:.2f} nats ({d})"
        )
        results.append(r)
    shown = []
    for variant in dict.fromkeys(r.variant for r in results):
        mine = [r for r in results if r.variant == variant]
        pick = [r for r in mine if args.figure_seed is None or r.seed == args.figure_seed]
        if pick:
            shown.append(pick[0])
    if not shown:
        raise ConfigError(f"--figure-seed {args.figure_seed}: no run has that seed; leave it out for the lowest.")
    print(f"figure: {draw_figure(shown, out)}")
    if args.csv is not None:
        write_record(results, args.csv)
        print(f"record: {args.csv}")
    return 0

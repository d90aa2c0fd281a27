"""Figures 1-3 of the report (PNG and PDF), drawn with matplotlib (imported only when a figure is drawn)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .runs import ALPHA_COL, EVAL_COL, RND_COL, UCB_COL, Run, variant_key, variant_label
from .stats import mean_curve

FIGURES = ("fig1_learning_curves", "fig2_ucb", "fig3_alpha_rnd")


def pyplot():
    """matplotlib's pyplot on the file-only Agg backend (the figures are written, never shown)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _steps_formatter():
    from matplotlib.ticker import FuncFormatter

    def f(x, _):
        if abs(x) >= 1e6:
            return f"{x / 1e6:g}M"
        if abs(x) >= 1e3:
            return f"{x / 1e3:g}k"
        return f"{x:g}"

    return FuncFormatter(f)


def _variant_colors(variants) -> dict[str, tuple]:
    plt = pyplot()
    cmap = plt.get_cmap("tab10")
    ordered = sorted(set(variants), key=variant_key)
    return {v: cmap(i % 10) for i, v in enumerate(ordered)}


def _plot_group(ax, runs: list[Run], column: str, label: str, color, band: bool = True, **kw) -> bool:
    c = mean_curve([r.series[column] for r in runs if column in r.series])
    if c is None:
        return False
    x, m, s = c
    if len(x) == 1:  # a run with one evaluation so far: a line of one point would not show
        kw = {"marker": "o", **kw}
    ax.plot(x, m, color=color, label=f"{label} (n={len(runs)})", lw=1.6, **kw)
    if band and len(runs) > 1:
        ax.fill_between(x, m - s, m + s, color=color, alpha=0.2, lw=0)
    return True


def _style(ax, title: str, ylabel: str, legend: bool = True) -> None:
    ax.set_title(title)
    ax.set_xlabel("environment steps")
    ax.set_ylabel(ylabel)
    ax.xaxis.set_major_formatter(_steps_formatter())
    ax.grid(alpha=0.3)
    if legend and ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8, loc="best")


def _empty(ax, title: str, text: str) -> None:
    ax.set_title(title)
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, fontsize=11, color="0.4")
    ax.set_xticks([])
    ax.set_yticks([])


def _grid(plt, n: int, ncols_max: int = 3):
    ncols = min(ncols_max, n)
    nrows = math.ceil(n / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(5.2 * ncols, 3.8 * nrows), squeeze=False)
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    return fig, list(axes.flat[:n])


def _save(fig, out_dir: Path, name: str) -> list[Path]:
    plt = pyplot()
    paths = [out_dir / f"{name}.png", out_dir / f"{name}.pdf"]
    fig.tight_layout()
    for p in paths:
        fig.savefig(p, dpi=130 if p.suffix == ".png" else None)
    plt.close(fig)
    return paths


def _suptitle(fig, text: str, ncols: int) -> None:
    """A figure title that fits: a one-column figure gets its parenthesis on a second line."""
    fig.suptitle(text.replace(" (", "\n(", 1) if ncols == 1 else text, fontsize=12)


def _tasks(groups) -> list[str]:
    return list(dict.fromkeys(t for t, _ in groups))


def figure_learning_curves(groups, out_dir: Path) -> list[Path]:
    """Figure 1: evaluation return vs steps, one subplot per task, one line per non-UCB variant."""
    plt = pyplot()
    sel = {k: v for k, v in groups.items() if not any(r.is_ucb for r in v)}
    tasks = _tasks(sel)
    if not tasks:
        return []
    colors = _variant_colors(v for _, v in sel)
    fig, axes = _grid(plt, len(tasks))
    for ax, task in zip(axes, tasks):
        for (t, v), runs in sel.items():
            if t == task:
                _plot_group(ax, runs, EVAL_COL, variant_label(v), colors[v])
        _style(ax, task, "evaluation return")
    _suptitle(fig, "Figure 1. Learning curves (mean ± sample std over seeds)", min(3, len(tasks)))
    return _save(fig, out_dir, FIGURES[0])


def figure_ucb(groups, out_dir: Path) -> list[Path]:
    """Figure 2: per task with a UCB variant, all variants' return (top) and the UCB bonus (bottom)."""
    plt = pyplot()
    tasks = [t for t in _tasks(groups) if any(any(r.is_ucb for r in v) for (tt, _), v in groups.items() if tt == t)]
    if not tasks:
        return []
    colors = _variant_colors(v for _, v in groups)
    fig, axes = plt.subplots(2, len(tasks), figsize=(5.6 * len(tasks), 7.4), squeeze=False)
    for j, task in enumerate(tasks):
        top, bottom = axes[0, j], axes[1, j]
        any_bonus = False
        for (t, v), runs in groups.items():
            if t != task:
                continue
            _plot_group(top, runs, EVAL_COL, variant_label(v), colors[v])
            if any(r.is_ucb for r in runs):
                any_bonus |= _plot_group(bottom, runs, UCB_COL, variant_label(v), colors[v])
        _style(top, f"{task}: evaluation return", "evaluation return")
        if any_bonus:
            _style(bottom, f"{task}: UCB bonus", "UCB bonus λ·σ (explore/ucb_bonus)")
        else:
            _empty(bottom, f"{task}: UCB bonus", "no explore/ucb_bonus values logged")
    _suptitle(fig, "Figure 2. Ensemble-Q UCB exploration (mean ± sample std over seeds)", len(tasks))
    return _save(fig, out_dir, FIGURES[1])


def figure_alpha_rnd(groups, out_dir: Path) -> list[Path]:
    """Figure 3: α / authors' α for auto-alpha runs (left), the RND bonus for RND runs (right)."""
    plt = pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(12.5, 4.4))
    tasks = _tasks(groups)
    cmap = plt.get_cmap("tab10")
    task_color = {t: cmap(i % 10) for i, t in enumerate(tasks)}
    styles = ["-", "--", ":", "-."]

    def panel(ax, pick, column, title, ylabel, empty_text):
        drawn, per_task = False, {}
        for (t, v), runs in groups.items():
            sel = [r for r in runs if pick(r) and column in r.series and len(r.series[column][0])]
            if sel:
                k = per_task.setdefault(t, 0)
                per_task[t] += 1
                drawn |= _plot_group(
                    ax, sel, column, f"{t} — {variant_label(v)}", task_color[t], band=False, ls=styles[k % len(styles)]
                )
        if not drawn:
            _empty(ax, title, empty_text)
            return False
        _style(ax, title, ylabel)
        return True

    if panel(
        left,
        lambda r: bool(r.resolved.get("auto_alpha")),
        ALPHA_COL,
        "Learned temperature",
        "α / authors' α (temperature/alpha_ratio)",
        "no runs with --auto-alpha",
    ):
        left.axhline(1.0, color="0.3", lw=1, ls="--", label="authors' α")
        left.legend(fontsize=8, loc="best")
        ys = np.concatenate([ln.get_ydata() for ln in left.get_lines()])
        if np.all(ys > 0) and ys.max() / ys.min() > 20:
            left.set_yscale("log")
    panel(
        right,
        lambda r: bool(r.resolved.get("rnd")),
        RND_COL,
        "RND intrinsic reward",
        "RND bonus (explore/rnd_bonus)",
        "no runs with --rnd",
    )
    fig.suptitle("Figure 3. Temperature autotuning and RND bonus (mean over seeds)", fontsize=12)
    return _save(fig, out_dir, FIGURES[2])

"""``maxentdp report``: Table 1 and Figures 1-3 of the extension study from a tree of run directories.

The package's parts: :mod:`.runs` reads the run directories, :mod:`.stats` computes the IQM, its bootstrap CI
and mean curves, :mod:`.tables` writes the tables, :mod:`.figures` draws the figures; this module writes the
report (``report.md``) and is the command's entry point.
"""

from __future__ import annotations

import collections
import datetime
from pathlib import Path
from typing import Optional

from .._version import __version__
from ..errors import ConfigError, RunDirError
from .figures import FIGURES, figure_alpha_rnd, figure_learning_curves, figure_ucb
from .runs import (
    Run,
    collect_runs,
    group_runs,
    load_evaluations_csv,
    load_run,
    merge_runs,
    variant_label,
    variant_name,
)
from .stats import iqm_ci, mean_curve
from .tables import (
    INCOMPLETE_MARK,
    SEED_RESULTS,
    SEED_STEPS,
    parse_thresholds,
    table_markdown,
    table_rows,
    threshold_markdown,
    threshold_rows,
    write_evaluations_csv,
    write_table_csv,
)

__all__ = [
    "REPORT_MARKER",
    "Run",
    "SEED_RESULTS",
    "SEED_STEPS",
    "build_report",
    "cli_report",
    "collect_runs",
    "group_runs",
    "iqm_ci",
    "load_evaluations_csv",
    "load_run",
    "mean_curve",
    "merge_runs",
    "parse_thresholds",
    "table_markdown",
    "table_rows",
    "threshold_markdown",
    "threshold_rows",
    "variant_label",
    "variant_name",
]

#: First line of every report.md we write; an --out directory holding it may be overwritten.
REPORT_MARKER = "<!-- maxentdp report -->"
TABLE_MD, TABLE_CSV, REPORT_MD = "table1.md", "table1.csv", "report.md"
EVALS_CSV, THRESHOLD_MD = "evaluations.csv", "steps_to_return.md"
OUR_FILES = (
    REPORT_MD,
    TABLE_MD,
    TABLE_CSV,
    EVALS_CSV,
    THRESHOLD_MD,
    *(f"{f}.{e}" for f in FIGURES for e in ("png", "pdf")),
)


#: The most bootstrap resamples --bootstrap takes (its arrays are resamples x seeds floats).
MAX_BOOTSTRAP = 1_000_000


def _check_out_dir(out_dir: Path) -> None:
    if out_dir.exists() and not out_dir.is_dir():
        raise RunDirError(
            f"--out {out_dir} is a file, not a directory. Pass a new or empty directory (or one "
            "holding an earlier report) as --out."
        )
    if out_dir.is_dir() and any(out_dir.iterdir()):
        md = out_dir / REPORT_MD
        first = ""
        if md.is_file():
            with open(md, errors="replace") as f:
                first = f.readline().strip()
        if first != REPORT_MARKER:
            raise RunDirError(
                f"--out {out_dir} is a non-empty directory that does not hold an earlier maxentdp "
                "report (no report.md starting with the line "
                f"'{REPORT_MARKER}'), so nothing was written to protect its files. Pass a new or "
                "empty directory, or the directory of an earlier `maxentdp report`."
            )


def _check_inputs(runs_dir: Optional[Path], final_evals: int, n_bootstrap: int, evaluations) -> None:
    if int(final_evals) < 1:
        raise ConfigError(
            f"Invalid --final-evals={final_evals}: the final return averages the last K "
            "evaluations of each run, so use K >= 1 (1 = the evaluation at the run's last step)."
        )
    if int(n_bootstrap) < 100 or int(n_bootstrap) > MAX_BOOTSTRAP:
        raise ConfigError(
            f"Invalid --bootstrap={n_bootstrap}: the IQM confidence interval needs from 100 to "
            f"{MAX_BOOTSTRAP:,} bootstrap resamples (default 2000; beyond {MAX_BOOTSTRAP:,} the interval no "
            "longer changes, while the memory and time grow with the count)."
        )
    if runs_dir is None:
        if not evaluations:
            raise ConfigError(
                "Nothing to report: pass RUNS_DIR (a directory holding run directories), --evaluations "
                "CSV (an evaluations.csv written by an earlier report), or both."
            )
        return
    if not runs_dir.exists():
        raise RunDirError(
            f"RUNS_DIR {runs_dir} does not exist. Pass the directory that holds your run "
            "directories (e.g. the --runs-dir of a sweep or the parent of `maxentdp train` "
            "--run-dir outputs)."
        )
    if not runs_dir.is_dir():
        raise RunDirError(
            f"RUNS_DIR {runs_dir} is a file, not a directory. Pass the directory that holds your run directories."
        )


def _figure_text(written: dict[str, list[Path]], groups, drawn: bool = True) -> list[str]:
    out = ["## Figures", ""]
    if not groups:
        return out + ["No figures: no run could be used (see the skipped runs below).", ""]
    if not drawn:
        return out + ["Figures were not requested (`build_report(..., figures=False)`).", ""]
    if written[FIGURES[0]]:
        out += [
            "![Figure 1: learning curves](fig1_learning_curves.png)",
            "",
            "**Figure 1.** Evaluation return (`eval/return_mean`) against environment steps, one panel per "
            "task, one line per variant except the UCB variants: mean over seeds with a band of ± one "
            "sample std. Seeds are interpolated linearly onto the union of their evaluation steps, within "
            "the range all seeds of the line cover. PDF: `fig1_learning_curves.pdf`.",
            "",
        ]
    else:
        out += ["Figure 1 was not drawn: no task has a non-UCB variant.", ""]
    if written[FIGURES[1]]:
        out += [
            "![Figure 2: UCB exploration](fig2_ucb.png)",
            "",
            "**Figure 2.** Tasks with at least one UCB variant. Top: evaluation return of every variant of "
            "the task; bottom: the UCB bonus λ·σ of the chosen exploration action (`explore/ucb_bonus`) "
            "for the UCB variants. Mean ± sample std over seeds. PDF: `fig2_ucb.pdf`.",
            "",
        ]
    else:
        out += ["Figure 2 was not drawn: no task has a UCB variant (`--ucb-coef > 0`).", ""]
    if written[FIGURES[2]]:
        out += [
            "![Figure 3: temperature and RND](fig3_alpha_rnd.png)",
            "",
            "**Figure 3.** Left: the learned temperature divided by the authors' per-environment temperature "
            "(`temperature/alpha_ratio`; dashed line at 1) for runs with `--auto-alpha`. Right: the RND "
            "bonus added to the reward (`explore/rnd_bonus`) for runs with `--rnd`. One line per task and "
            "variant, mean over seeds. PDF: `fig3_alpha_rnd.pdf`.",
            "",
        ]
    return out


def _notes(runs: list[Run], groups, superseded=()) -> list[str]:
    out = []
    inc = [r for r in runs if r.skip is None and r.incomplete]
    if superseded:
        out += ["## Superseded copies", ""]
        out += [
            f"- `{old.rel}` (last evaluation at step {old.last_step}): not counted; `{new.rel}` (step "
            f"{new.last_step}) is the same task, variant and seed"
            for old, new in superseded
        ]
        out += [""]
    out += ["## Incomplete runs", ""]
    out += [f"- `{r.rel}`: last evaluation at step {r.last_step} of {r.steps}" for r in inc] or ["None."]
    out += ["", "## Skipped runs", ""]
    out += [f"- `{r.rel}`: {r.skip}" for r in runs if r.skip is not None] or ["None."]
    return out + [""]  # (a task, variant and seed found twice is counted once: see "Superseded copies")


def _metrics_by_policy(runs: list[Run]) -> list[str]:
    """Which metric columns the runs of each policy (``--algo``) wrote values in: a policy writes only the metrics
    it has, and an option's metrics only with it (docs/metrics.md), so a column one policy's runs lack is named,
    not read as zeros."""
    by: dict[str, list[Run]] = {}
    for r in runs:
        if r.source == "dir":
            by.setdefault(str(r.resolved.get("algo", "maxentdp")), []).append(r)
    if not by:
        return []
    cols = {a: set().union(*(set(r.series) for r in rs)) for a, rs in by.items()}
    every = set.union(*cols.values())
    out = ["## Metrics by policy", ""]
    for a in sorted(by):
        lacks = ", ".join(f"`{c}`" for c in sorted(every - cols[a]))
        runs_n = f"{len(by[a])} run{'s' if len(by[a]) != 1 else ''}"
        out.append(
            f"- `--algo {a}` ({runs_n}): {len(cols[a])} metric columns"
            + (f"; without (a metric of another policy or of an option these runs leave off): {lacks}" if lacks else "")
        )
    return out + [""]


def build_report(
    runs_dir,
    out_dir,
    final_evals: int = 1,
    n_bootstrap: int = 2000,
    figures: bool = True,
    thresholds: Optional[dict] = None,
    evaluations=(),
) -> dict:
    """Write table1.md, table1.csv, evaluations.csv, the figures (PNG and PDF) and report.md to ``out_dir``;
    with ``thresholds`` ({env: return}) also steps_to_return.md.

    ``runs_dir`` may be None when ``evaluations`` (paths of evaluations.csv files written by earlier
    reports) is given; their runs join the run directories' (:func:`merge_runs` picks one copy of each
    task, variant and seed that two sources share).

    Returns ``{"runs": runs used, "found": run directories found, "from_csv": runs used from the
    evaluations files, "superseded": [{"path", "kept"}], "rows": table rows, "files": paths written,
    "skipped": [{"path", "reason"}], "incomplete": [run paths], "report": report.md path, "table_md": the
    table as markdown}``.
    """
    runs_dir = None if runs_dir is None else Path(runs_dir)
    out_dir, evaluations = Path(out_dir), [Path(p) for p in evaluations or ()]
    _check_inputs(runs_dir, final_evals, n_bootstrap, evaluations)
    dir_runs = [] if runs_dir is None else collect_runs(runs_dir)
    csv_runs = [r for p in evaluations for r in load_evaluations_csv(p)]
    runs, superseded = merge_runs(dir_runs, csv_runs)
    if runs_dir is not None and not dir_runs and not csv_runs:
        raise RunDirError(
            f"No run directories found under {runs_dir}: a run directory is one holding the "
            "config.json (and metrics.csv) written by `maxentdp train`. Point RUNS_DIR at a "
            "directory containing such run directories at any depth, e.g. the --runs-dir of a "
            "sweep (laid out as <experiment>/<EnvId>/<variant>/seed<k>/)."
        )
    if not any(r.skip is None for r in runs):
        skipped = [r for r in runs if r.skip is not None]
        raise RunDirError(
            f"Nothing to report: none of the {len(skipped)} run directories found under {runs_dir} can be "
            "used ("
            + "; ".join(f"{r.rel}: {r.skip}" for r in skipped[:3])
            + ("; ..." if len(skipped) > 3 else "")
            + "). Nothing was written. Point RUNS_DIR at run directories that `maxentdp train` has evaluated "
            "at least once."
        )
    _check_out_dir(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    report_md = out_dir / REPORT_MD
    # The marker goes first, so that an interrupted report can still be replaced by the next one.
    report_md.write_text(f"{REPORT_MARKER}\n(report being written)\n")

    groups = group_runs(runs)
    rows = table_rows(groups, final_evals, n_bootstrap)
    table_md = table_markdown(rows, final_evals, n_bootstrap)
    (out_dir / TABLE_MD).write_text(table_md)
    write_table_csv(rows, out_dir / TABLE_CSV)
    write_evaluations_csv(groups, out_dir / EVALS_CSV)
    files = [out_dir / TABLE_MD, out_dir / TABLE_CSV, out_dir / EVALS_CSV]
    thr_rows, thr_md = [], ""
    if thresholds:
        thr_rows = threshold_rows(groups, thresholds)
        thr_md = threshold_markdown(thr_rows)
        (out_dir / THRESHOLD_MD).write_text(thr_md)
        files.append(out_dir / THRESHOLD_MD)
    else:
        (out_dir / THRESHOLD_MD).unlink(missing_ok=True)

    written = {name: [] for name in FIGURES}
    if figures and groups:
        written[FIGURES[0]] = figure_learning_curves(groups, out_dir)
        written[FIGURES[1]] = figure_ucb(groups, out_dir)
        written[FIGURES[2]] = figure_alpha_rnd(groups, out_dir)
    for name, paths in written.items():
        files += paths
        if not paths:  # a figure of an earlier report that this one does not draw would mislead
            for ext in ("png", "pdf"):
                (out_dir / f"{name}.{ext}").unlink(missing_ok=True)

    used = [r for r in runs if r.skip is None]
    used_csv = sum(r.source == "csv" for r in used)
    versions = sorted({str(r.package_version) for r in used if r.package_version})
    machines = collections.Counter(r.machine or "not recorded" for r in used if r.source == "dir")
    sources = ([f"`{runs_dir.resolve()}`"] if runs_dir is not None else []) + [f"`{p.resolve()}`" for p in evaluations]
    found = (
        f"{len(dir_runs)} run directories found, {len(used) - used_csv} used, "
        f"{sum(r.skip is not None for r in runs)} skipped"
        if runs_dir is not None
        else "no run directories"
    )
    if evaluations:
        found += (
            f"; {len(csv_runs)} runs in the evaluations files, {used_csv} used (evaluations only: no training metrics)"
        )
    if superseded:
        found += f"; {len(superseded)} superseded copies (listed below)"
    now = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    last = (
        "the evaluation at the run's last step"
        if final_evals == 1
        else f"the run's last {final_evals} evaluations (all of them if it has fewer)"
    )
    lines = [
        REPORT_MARKER,
        "# MaxEntDP report: Table 1 and Figures 1-3",
        "",
        f"Generated {now} by maxentdp {__version__} (`maxentdp report`) from {' and '.join(sources)}: "
        + found
        + (f"; the runs were written by maxentdp {', '.join(versions)}" if versions else "")
        + (
            "; machines (a wall time compares only within one): "
            + ", ".join(f"{m} × {n}" for m, n in sorted(machines.items()))
            if set(machines) - {"not recorded"}
            else ""
        )
        + ".",
        "",
        '## Definition of "final"',
        "",
        f"A run's *final* return is the mean of `eval/return_mean` over {last} (`--final-evals "
        f"{final_evals}`). A run whose last evaluation is before its configured `steps` is *incomplete*: it "
        f"is still included, and its row is marked {INCOMPLETE_MARK}. Across seeds: mean and sample standard "
        f"deviation (ddof = 1; – for a single seed), and the IQM (25%-trimmed mean, "
        f"`scipy.stats.trim_mean(x, 0.25)`) with a 95% percentile-bootstrap CI over seeds ({n_bootstrap} "
        "resamples, generator seeded with 0).",
        "",
        "## Table 1",
        "",
        table_md,
        "Machine-readable: `table1.csv`; every evaluation of every run: `evaluations.csv`.",
        "",
        *(["## Steps to return", "", thr_md] if thresholds else []),
        *_figure_text(written, groups, figures),
        *_metrics_by_policy(used),
        *_notes(runs, groups, superseded),
    ]
    report_md.write_text("\n".join(lines))
    files.append(report_md)
    return {
        "runs": len(used),
        "found": len(dir_runs),
        "from_csv": used_csv,
        "superseded": [{"path": old.rel, "kept": new.rel} for old, new in superseded],
        "rows": rows,
        "files": [str(p) for p in files],
        "skipped": [{"path": str(r.path), "reason": r.skip} for r in runs if r.skip is not None],
        "incomplete": [str(r.path) for r in used if r.incomplete],
        "report": str(report_md),
        "table_md": table_md,
        "threshold_rows": thr_rows,
        "threshold_md": thr_md,
    }


def cli_report(args) -> int:
    """``maxentdp report [RUNS_DIR] --out DIR [--evaluations CSV ...] [--final-evals K] [--bootstrap N]
    [--threshold ENV=RETURN ...]``."""
    thresholds = parse_thresholds(getattr(args, "threshold", None))
    res = build_report(
        args.runs_dir,
        args.out,
        final_evals=args.final_evals,
        n_bootstrap=args.bootstrap,
        thresholds=thresholds,
        evaluations=getattr(args, "evaluations", None),
    )
    print(res["table_md"])
    if thresholds:
        print(res["threshold_md"])
    skipped = f", {len(res['skipped'])} skipped (listed in the report)" if res["skipped"] else ""
    if res["superseded"]:
        skipped += (
            f", {len(res['superseded'])} further copies of a task, variant and seed counted once (listed in the "
            "report as superseded)"
        )
    print(f"{res['runs']} runs{skipped}; report written to {res['report']}")
    return 0

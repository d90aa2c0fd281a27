"""The command line: ``maxentdp train | eval``. Nothing but argument parsing and dispatch."""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import json
import re
import sys
import textwrap
import typing
from pathlib import Path

from ._version import __version__
from .config import GROUPS, PRESETS, Config, options
from .errors import UserError

_SKIP = {"preset"}  # handled separately


def _ints(text: str, example: str = "256,256") -> tuple:
    try:
        vals = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers such as {example}, got {text!r}") from None
    return vals


def _seeds(text: str) -> tuple:
    return _ints(text, example="0,1,2")


def _field_type(tp):
    origin = typing.get_origin(tp)
    if origin is typing.Union:
        tp = next(a for a in typing.get_args(tp) if a is not type(None))
    if tp is tuple or typing.get_origin(tp) is tuple:
        return _ints
    return tp


def add_config_options(p: argparse.ArgumentParser) -> None:
    """One option per :class:`Config` field, in the ``--help`` group it declares (``config.GROUPS`` order)."""
    hints = typing.get_type_hints(Config)
    groups = {g: p.add_argument_group(g) for g in GROUPS if any(o.group == g for o in options())}
    for o in options():
        tp = _field_type(hints[o.name])
        default = ",".join(map(str, o.default)) if isinstance(o.default, tuple) else o.default
        kw = dict(dest=o.name, default=argparse.SUPPRESS, help=f"{o.help} [paper: {default}]")
        if tp is bool:
            kw["action"] = argparse.BooleanOptionalAction
        elif o.choices:
            kw.update(type=tp, choices=o.choices)
        else:
            kw.update(type=tp, metavar={int: "INT", float: "X", str: "STR"}.get(tp, "INTS"))
        groups[o.group].add_argument(o.flag, **kw)


def resume_help() -> str:
    """The ``--resume`` help: what a resumed run may change (the options declared resume-safe)."""
    flags = [o.flag for o in options() if o.resume_safe]
    return (
        "continue the run in RUN_DIR from its newest valid checkpoint (only "
        + ", ".join(flags[:-1])
        + f" and {flags[-1]} may change)"
    )


class _Parser(argparse.ArgumentParser):
    """argparse without abbreviations (``--step`` is not taken for ``--steps``), whose errors are one
    paragraph: the problem, the nearest option for an unknown one, and where the options are listed."""

    def __init__(self, *args, **kw):
        kw.setdefault("allow_abbrev", False)
        super().__init__(*args, **kw)
        self.argv: list = []  # set by main(): the command line, to tell which command an unknown option follows

    def _command_parser(self) -> argparse.ArgumentParser:
        """The parser of the command named on the command line (this one when none is)."""
        for action in self._actions:
            if isinstance(action, argparse._SubParsersAction):
                return next((action.choices[a] for a in self.argv if a in action.choices), self)
        return self

    def error(self, message: str):
        parser, hint = self._command_parser(), ""
        unknown = re.match(r"unrecognized arguments: (.*)", message)
        if unknown:
            known = [o for o in parser._option_string_actions if o.startswith("--")]
            for word in unknown.group(1).split():
                close = difflib.get_close_matches(word.split("=")[0], known, n=1) if word.startswith("-") else []
                if close:
                    hint = f" Did you mean {close[0]}?"
                    break
        self.exit(2, f"maxentdp: error: {message}.{hint} `{parser.prog} --help` lists the options.\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="maxentdp",
        description="Online maximum-entropy RL with diffusion policies (MaxEntDP) on Gymnasium tasks.",
        epilog="Run `maxentdp COMMAND --help` for the options of a command.",
    )
    p.add_argument("--version", action="version", version=f"maxentdp {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    tr = sub.add_parser(
        "train",
        help="train a new run or resume one",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=textwrap.dedent("""\
            Train MaxEntDP. Defaults are the paper's configuration (preset 'paper'); every option
            below overrides the chosen preset. Examples:
              maxentdp train --env HalfCheetah-v5
              maxentdp train --env InvertedPendulum-v5 --preset fast --steps 10000 --run-dir runs/ip
              maxentdp train --resume runs/ip [--steps 20000]"""),
    )
    tr.add_argument("--run-dir", default=None, help="output directory (default runs/<env>-<timestamp>)")
    tr.add_argument("--resume", metavar="RUN_DIR", default=None, help=resume_help())
    tr.add_argument(
        "--overwrite",
        action="store_true",
        help="if --run-dir exists, move it aside (renamed to <dir>.old-<timestamp>) and start afresh",
    )
    tr.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    tr.add_argument(
        "--seeds",
        type=_seeds,
        default=None,
        metavar="INTS",
        help="train several seeds at once (e.g. 0,1,2,3,4) with one vmapped update, one environment "
        "per seed, into RUN_DIR/seed<k> (each an ordinary run directory); resume them together "
        "with --resume RUN_DIR",
    )
    # --- train --config FILE (how a sweep hands a trial its configuration; read by api.train) ---
    tr.add_argument(
        "--config",
        metavar="FILE",
        default=None,
        help="start a new run from the options in FILE: a JSON object of option names written with "
        'underscores, e.g. {"env": "Hopper-v5", "auto_alpha": true} (a run\'s config.json '
        "works too); options given on the command line override the file",
    )
    # ---
    add_config_options(tr)

    ev = sub.add_parser("eval", help="evaluate the newest checkpoint of a run (best-of-C actions by min target Q)")
    ev.add_argument("run_dir", help="a run directory written by `maxentdp train`")
    ev.add_argument("--episodes", type=int, default=None, help="episodes (default: the run's --eval-episodes)")
    ev.add_argument(
        "--candidates",
        type=int,
        default=None,
        help="candidate actions per step (default: the run's --eval-candidates; 1 = plain sample)",
    )
    ev.add_argument("--json", action="store_true", help="print the result as one JSON object")
    ev.add_argument(
        "--video",
        metavar="OUT.mp4",
        default=None,
        help="also render the evaluated episodes off-screen into this MP4 file, the return burnt into "
        "the corner (MuJoCo: EGL, else OSMesa; MUJOCO_GL chooses)",
    )

    sw = sub.add_parser(
        "sweep",
        help="run an experiment's grid of trials (tasks x variants x seeds), locally or on Ray",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=textwrap.dedent("""\
            Run every trial of an experiment file as a `maxentdp train` process. Rerunning the same
            command skips finished trials, resumes interrupted ones from their checkpoints and retries
            failed ones (configuration errors are not retried). Examples:
              maxentdp sweep --list
              maxentdp sweep seed-table1 --runs-dir runs/ --parallel 2
              maxentdp sweep seed-table1 --runs-dir /shared/runs --backend ray --address auto --gpus-per-trial 0.5
              maxentdp sweep quick --runs-dir runs/try --only 'Pendulum-v1/*' --seeds 0 --steps 3000"""),
    )
    sw.add_argument("experiment", nargs="?", help="a shipped experiment name (see --list) or the path of a .toml file")
    sw.add_argument("--list", action="store_true", help="list the shipped experiments and exit")
    sw.add_argument("--show", action="store_true", help="print the experiment file and exit")
    sw.add_argument("--dry-run", action="store_true", help="print each trial, its state and its command; run nothing")
    sw.add_argument(
        "--runs-dir",
        default="runs",
        help="where trials go: RUNS_DIR/<experiment>/<env>/<variant>/seed<k> (default runs)",
    )
    sw.add_argument(
        "--backend",
        choices=["local", "ray"],
        default="local",
        help="local processes (default) or Ray tasks (pip install 'maxentdp[ray]')",
    )
    sw.add_argument("--parallel", type=int, default=1, help="local backend: trials at once (default 1)")
    sw.add_argument(
        "--pin",
        action="store_true",
        help="local backend (Linux): each trial at once on its own share of the cores, XLA's threads sized to it; "
        "on 2 cores two pinned trials side by side finished 1.24x sooner than two in a row (docs/reproducing.md)",
    )
    sw.add_argument(
        "--address",
        default=None,
        help="ray backend: address of an existing cluster (e.g. auto or ray://head:10001); default: "
        "start a local Ray instance",
    )
    sw.add_argument("--cpus-per-trial", type=float, default=1.0, help="ray backend: CPUs each trial reserves")
    sw.add_argument("--gpus-per-trial", type=float, default=0.0, help="ray backend: GPUs each trial reserves")
    sw.add_argument(
        "--resources-per-trial",
        default=None,
        metavar="JSON",
        help="ray backend: custom resources each trial reserves, e.g. '{\"a100\": 1}' (see docs/cluster.md)",
    )
    sw.add_argument(
        "--retries", type=int, default=2, help="retries of a failing trial before it is reported failed (default 2)"
    )
    sw.add_argument(
        "--vectorize-seeds",
        action="store_true",
        help="run the seeds of each task-variant as one `train --seeds` process (one vmapped update; "
        "the same run directories): fewer processes and compilations; meant for GPUs, not faster "
        "on a CPU",
    )
    sw.add_argument("--seeds", type=_seeds, default=None, metavar="INTS", help="override the experiment's seeds")
    sw.add_argument("--steps", type=int, default=None, help="override the experiment's step budget")
    sw.add_argument("--preset", choices=sorted(PRESETS), default=None, help="override the experiment's preset")
    sw.add_argument(
        "--heartbeat",
        type=float,
        default=600.0,
        metavar="SECONDS",
        help="print the step and newest evaluation of each running trial this often (default 600)",
    )
    sw.add_argument(
        "--skip-recorded",
        action="append",
        default=None,
        metavar="CSV",
        help="count a trial as done when this evaluations.csv of an earlier `maxentdp report` records it "
        "evaluated at its step budget, though its run directory is gone (repeatable; the record's "
        "configuration is not checked)",
    )
    sw.add_argument(
        "--order",
        choices=["grid", "seed"],
        default="grid",
        help="trial order: grid (each task-variant's seeds together, default) or seed (seed 0 of "
        "every task-variant first, then seed 1, ...)",
    )
    sw.add_argument(
        "--only",
        action="append",
        default=None,
        metavar="ENV[/VARIANT]",
        help="run only matching trials (glob patterns; repeatable), e.g. --only HalfCheetah-v5/rnd "
        "--only 'Swimmer-v5/ucb-*'",
    )

    rp = sub.add_parser(
        "report",
        help="Table 1 and Figures 1-3 of the extension study from the runs under a directory",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=textwrap.dedent("""\
            Collect every run directory under RUNS_DIR (any depth), group the runs by task and variant
            and write table1.md, table1.csv, evaluations.csv, the figures (PNG and PDF) and report.md to
            --out. An earlier report's evaluations.csv can be read back with --evaluations, so a study's
            record outlives its run directories.
            Examples:
              maxentdp report runs/ --out report/
              maxentdp report runs/mujoco-100k --evaluations old-report/evaluations.csv --out report/
              maxentdp report --evaluations benchmarks/data/mujoco-100k.csv --out report/"""),
    )
    rp.add_argument(
        "runs_dir",
        nargs="?",
        default=None,
        help="a directory holding run directories (e.g. the --runs-dir of a sweep); optional with --evaluations",
    )
    rp.add_argument(
        "--evaluations",
        action="append",
        default=None,
        metavar="CSV",
        help="also count the runs in an evaluations.csv written by an earlier report (repeatable); a task, "
        "variant and seed found twice is counted once, from the copy evaluated furthest",
    )
    rp.add_argument(
        "--out",
        required=True,
        help="output directory for the report (created; an earlier report there is replaced, anything else is refused)",
    )
    rp.add_argument(
        "--final-evals",
        type=int,
        default=1,
        help="'final' return of a run = mean of its last K evaluations (default 1: the evaluation at "
        "the run's last step)",
    )
    rp.add_argument("--bootstrap", type=int, default=2000, help="bootstrap resamples for the IQM 95%% CI")
    rp.add_argument(
        "--threshold",
        action="append",
        default=None,
        metavar="ENV=RETURN",
        help="also tabulate the environment steps until an evaluation first reaches RETURN on ENV "
        "(repeatable), e.g. --threshold Hopper-v5=1000",
    )

    ce = sub.add_parser("check-env", help="validate an environment before a long run")
    ce.add_argument("env_id", help="a Gymnasium id (use module:Id-v0 to import the module that registers it)")
    ce.add_argument("--steps", type=int, default=200, help="random steps of each test rollout")

    from .report.multigoal import add_parser as add_multigoal_parser

    add_multigoal_parser(sub)
    return p


def main(argv=None) -> int:
    parser = build_parser()
    parser.argv = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    try:
        return _dispatch(args)
    except UserError as e:
        print(f"maxentdp: error: {e}", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        print("maxentdp: interrupted", file=sys.stderr)
        return 130


def _dispatch(args) -> int:
    from .errors import ConfigError

    given = {
        f.name: getattr(args, f.name)
        for f in dataclasses.fields(Config)
        if hasattr(args, f.name) and f.name not in _SKIP
    }
    if args.command == "train":
        from .api import train
        from .signals import EXIT_INTERRUPTED, Interrupted

        try:
            # The Python API checks everything that can be refused before the trainer (and JAX) is imported.
            train(
                preset=getattr(args, "preset", None),
                config=getattr(args, "config", None),
                run_dir=args.run_dir,
                resume=args.resume,
                overwrite=args.overwrite,
                seeds=args.seeds,
                progress=not args.no_progress,
                _spelling="cli",
                **given,
            )
        except Interrupted as e:
            abandoned = (
                " (the evaluation in progress was abandoned; the resumed run repeats it)" if e.abandoned_eval else ""
            )
            print(
                f"maxentdp: stopped by signal {e.signum} at step {e.step}; a checkpoint was written{abandoned}. "
                "Continue with `maxentdp train --resume <run-dir>`.",
                file=sys.stderr,
            )
            return EXIT_INTERRUPTED
        return 0
    if args.command == "eval":
        from . import rundir

        if args.episodes is not None and args.episodes < 1:
            raise ConfigError(f"Invalid --episodes={args.episodes}: evaluate at least one episode.")
        if args.candidates is not None and args.candidates < 1:
            raise ConfigError(f"Invalid --candidates={args.candidates}: use at least 1.")
        rundir.read_run_config(args.run_dir, "eval")  # a path that is no run: refused before JAX is imported
        if args.video is not None:
            from .video import check_output

            check_output(args.video)
        from .evaluation import evaluate_run

        r = evaluate_run(args.run_dir, args.episodes, args.candidates, video=args.video)
        if args.json:
            print(json.dumps(r))
        else:
            print(
                f"{r['run_dir']} step {r['step']}: return {r['return_mean']:.2f} +- {r['return_std']:.2f} over "
                f"{r['episodes']} episodes (mean length {r['length_mean']:.0f})"
                + (f"; video {r['video']}" if "video" in r else "")
            )
        return 0
    if args.command == "sweep":
        return _sweep(args)
    if args.command == "report":
        from .report import cli_report

        return cli_report(args)
    if args.command == "multigoal-figure":
        from .report.multigoal import cli_multigoal_figure

        return cli_multigoal_figure(args)
    if args.command == "check-env":
        from .envs import check_env

        if args.steps < 1:
            raise ConfigError(
                f"Invalid --steps={args.steps}: check-env must step the environment at least once (default 200)."
            )
        results = check_env(args.env_id, args.steps)
        for name, ok, msg in results:
            print(f"[{'ok' if ok else 'warn' if ok is None else 'FAIL'}] {name}: {msg}")
        if all(ok is not False for _, ok, _ in results):
            warned = sum(ok is None for _, ok, _ in results)
            print(
                f"{args.env_id}: ready for maxentdp train"
                + (f" (read the warning{'s' * (warned > 1)} above)" if warned else "")
            )
            return 0
        return 2
    raise AssertionError(args.command)


# ---------------------------------------------------------------------------------------------------


def _sweep(args) -> int:
    from . import experiments, rundir
    from .errors import ConfigError

    if args.list:
        for name, path in experiments.shipped().items():
            exp = experiments.load(str(path))
            print(f"{name:14s} {len(exp.trials):4d} trials  {exp.description}")
        return 0
    if not args.experiment:
        raise ConfigError(
            "Name an experiment: `maxentdp sweep EXPERIMENT --runs-dir DIR` (shipped ones: "
            "`maxentdp sweep --list`; or the path of your own .toml file)."
        )
    if args.show:
        print(experiments.resolve(args.experiment).read_text())
        return 0
    exp = experiments.load(
        args.experiment, seeds=args.seeds, steps=args.steps, preset=args.preset, only=args.only, order=args.order
    )
    from . import sweep  # (after the experiment file is known to be good; it imports no JAX itself)

    if args.dry_run:
        exp_dir = rundir.experiment_dir(args.runs_dir, exp.name)
        recorded = sweep.recorded_runs(args.skip_recorded)
        for t in exp.trials:
            rd = t.run_dir(exp_dir)
            done = sweep.reached_step(rd)
            state = "done" if done >= t.config.steps else f"resume from {done}" if done else "new"
            if state != "done" and sweep.recorded_done(recorded, t):
                state = "done (recorded)"
            cmd = " ".join(sweep.trial_command(t, exp_dir))
            if "--config" in cmd:  # a dry run writes no file: say what it would hold beyond the preset
                changes = experiments.config_changes(t.config)
                cmd += "  # " + ", ".join(
                    f"{k}={json.dumps(v)}" for k, v in changes.items() if k not in ("env", "seed")
                )
            print(f"{t.key:40s} {state:18s} maxentdp {cmd}")
        return 0

    sweep.stop_on_sigterm()
    records = sweep.run_sweep(
        exp,
        Path(args.runs_dir),
        backend=args.backend,
        parallel=args.parallel,
        retries=args.retries,
        address=args.address,
        cpus=args.cpus_per_trial,
        gpus=args.gpus_per_trial,
        resources=args.resources_per_trial,
        vectorize=args.vectorize_seeds,
        heartbeat_s=args.heartbeat,
        skip_recorded=args.skip_recorded,
        pin=args.pin,
    )
    print(sweep.summary_table(records))
    bad = sweep.failed(records)
    if bad:
        print(
            f"maxentdp: {len(bad)} of {len(records)} trials did not finish ({', '.join(bad[:5])}"
            f"{', ...' if len(bad) > 5 else ''}); see their logs in {Path(args.runs_dir) / exp.name / 'logs'}. "
            "Fix the cause and rerun the same command: finished trials are skipped.",
            file=sys.stderr,
        )
        return 1
    print(f"all {len(records)} trials done. Next: maxentdp report {args.runs_dir} --out report/", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

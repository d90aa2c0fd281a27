"""The run-directory layer: the layout and file names of run directories and sweeps, finding and reading
run directories, and one writer per directory (an OS-level lock).

Layout. ``maxentdp train`` writes one run directory (default ``runs/<env>-<timestamp>``): ``config.json``,
``metrics.csv``, ``wall.csv``, ``checkpoints/``; ``--seeds`` writes ``RUN_DIR/seeds.json`` and one run
directory ``RUN_DIR/seed<k>`` per seed. A sweep writes ``RUNS_DIR/<experiment>/``: ``experiment.toml``,
``sweep.json``, ``logs/`` and ``configs/`` (one log and one configuration file per trial) and each trial's run
directory ``<env>/<variant>/seed<k>`` (with its ``trial.json``). An environment id names a directory through
:func:`env_dirname`.

A process that writes a run directory holds ``RUN_DIR/.lock`` with ``fcntl.flock`` through an open file
descriptor for as long as it writes; the file holds the writer's PID (for the message only). The kernel
drops the lock when the process dies, however it dies, so a SIGKILL never leaves a stale lock. Readers
(``eval``, ``report``) never lock: they read only complete files (renamed into place or append-only).
"""

from __future__ import annotations

import csv
import dataclasses
import fcntl
import json
import math
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from .errors import RunDirError
from .metric_names import EVAL_RETURN

CONFIG_FILE = "config.json"  # marks a run directory (written by `maxentdp train`)
METRICS_FILE = "metrics.csv"  # one row per logged step (logger.MetricsLogger)
TRIAL_FILE = "trial.json"  # written by a sweep next to config.json
SEEDS_FILE = "seeds.json"  # marks the parent of a `--seeds` run
CHECKPOINTS_DIR = "checkpoints"
TENSORBOARD_DIR = "tb"  # TensorBoard event files (logger.MetricsLogger)
VIDEOS_DIR = "videos"  # step_XXXXXXXXX.mp4 of `train --video-every`
LOCK_FILE = ".lock"
WALL_FILE = "wall.csv"  # step,wall_s of every evaluation (wall clock: not in metrics.csv)
TMP_PREFIX = ".tmp-"  # temporary files and directories of atomic writes
BACKUP_INFIX = ".old-"  # `train --overwrite` renames an old run directory to <dir>.old-<timestamp>

# A sweep's experiment directory RUNS_DIR/<experiment>/
EXPERIMENT_COPY = "experiment.toml"  # the experiment file the trials were run from
SWEEP_FILE = "sweep.json"  # the status of every trial
LOGS_DIR = "logs"  # one log per trial (or per group of seeds)
CONFIGS_DIR = "configs"  # one `train --config` file per trial (or per group of seeds)
STOP_FILE = ".stop"  # in LOGS_DIR: running Ray trials stop (checkpoint) when it appears


# --------------------------------------------------------------------------------------------
# Layout
# --------------------------------------------------------------------------------------------


def env_dirname(env_id: str) -> str:
    """The directory-name form of an environment id: ``/`` and ``:`` become ``_`` (``Hopper-v5`` stays)."""
    return str(env_id).replace("/", "_").replace(":", "_")


def default_run_dir(env_id: str) -> Path:
    """``runs/<env>-<timestamp>``: the run directory of `maxentdp train` without ``--run-dir``."""
    return Path("runs") / f"{env_dirname(env_id)}-{time.strftime('%Y%m%d-%H%M%S')}"


def seed_dir(parent: Path, seed: int) -> Path:
    """The run directory of one seed of a ``--seeds`` run (and of a sweep's trial below its variant)."""
    return Path(parent) / f"seed{seed}"


def experiment_dir(runs_dir: Path, name: str) -> Path:
    """A sweep's directory of one experiment, ``RUNS_DIR/<experiment>`` (absolute)."""
    return (Path(runs_dir) / name).resolve()


def trial_dir(exp_dir: Path, env: str, variant: str, seed: int) -> Path:
    """A sweep trial's run directory: ``<experiment dir>/<env>/<variant>/seed<k>``."""
    return seed_dir(Path(exp_dir) / env_dirname(env) / variant, seed)


def _trial_stem(env: str, variant: str, seed: int | None) -> str:
    return f"{env_dirname(env)}.{variant}.{'seeds' if seed is None else f'seed{seed}'}"


def trial_log(exp_dir: Path, env: str, variant: str, seed: int | None = None) -> Path:
    """The log of a sweep's trial (``seed=None``: of the group of seeds of ``--vectorize-seeds``)."""
    return Path(exp_dir) / LOGS_DIR / f"{_trial_stem(env, variant, seed)}.log"


def trial_config(exp_dir: Path, env: str, variant: str, seed: int | None = None) -> Path:
    """The ``train --config`` file of a sweep's trial (``seed=None``: of its group of seeds)."""
    return Path(exp_dir) / CONFIGS_DIR / f"{_trial_stem(env, variant, seed)}.json"


def is_run_dir(path: Path) -> bool:
    """Whether ``path`` is a run directory (it holds the ``config.json`` that `maxentdp train` writes)."""
    return (Path(path) / CONFIG_FILE).is_file()


def find_run_dirs(runs_dir: Path) -> list[Path]:
    """Every run directory under ``runs_dir`` (itself included, any depth), sorted, except ``*.old-*``
    backups (``train --overwrite``) and anything inside a ``checkpoints`` directory."""
    runs_dir = Path(runs_dir)
    found, seen = [], set()
    # os.walk follows symbolic links to directories (a runs tree assembled from links); each real directory
    # is entered once, so a link cycle ends.
    for root, subdirs, files in os.walk(runs_dir, followlinks=True):
        real = os.path.realpath(root)
        if real in seen:
            subdirs[:] = []
            continue
        seen.add(real)
        here = Path(root)
        rel_parts = here.relative_to(runs_dir).parts
        if any(BACKUP_INFIX in p for p in rel_parts) or CHECKPOINTS_DIR in rel_parts:
            subdirs[:] = []
            continue
        if CONFIG_FILE in files and (here / CONFIG_FILE).is_file():
            found.append(here)
    return sorted(found)


def seed_group(run_dir: Path) -> list[int] | None:
    """The seeds of a multi-seed run directory (``--seeds``), or None for a single run."""
    path = Path(run_dir) / SEEDS_FILE
    if not path.is_file() or (Path(run_dir) / CONFIG_FILE).exists():
        return None
    try:
        return [int(s) for s in json.loads(path.read_text())["seeds"]]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise RunDirError(
            f"{path} is unreadable ({type(e).__name__}); it lists the seeds of a multi-seed run. "
            f"Resume the seeds one by one with `maxentdp train --resume {run_dir}/seed<k>`."
        ) from None


# --------------------------------------------------------------------------------------------
# Reading (never locks: only complete files are read, and torn last lines are skipped)
# --------------------------------------------------------------------------------------------

#: How each reader of a run directory names it, and the fix for a path that is not one.
_USES = {
    "resume": (
        "--resume",
        "Point --resume at a directory written by `maxentdp train`, or start a new run with "
        "`maxentdp train --run-dir <dir>` (without --resume).",
    ),
    "eval": ("`maxentdp eval`", "Pass `maxentdp eval` a run directory written by `maxentdp train`."),
    "load": ("maxentdp.load()", "Pass maxentdp.load() a run directory written by `maxentdp train`."),
}


@dataclasses.dataclass
class RunManifest:
    """A run directory's ``config.json``, written once per process that trains it (:func:`write_manifest`) and
    read by :func:`read_manifest` alone. ``config``: the options as given (defaults that depend on other options,
    such as ``buffer_size`` following ``--steps``, left unresolved, so that a resume may extend the run);
    ``resolved``: what the run uses (``Config.resolved``); ``made_with``: the git commit, package versions and
    machine (``provenance.provenance``), stored at the top level of the file beside the other keys."""

    config: dict
    resolved: dict
    package_version: str
    obs_dim: int
    act_dim: int
    jax_version: str
    made_with: dict = dataclasses.field(default_factory=dict)

    _KEYS = ("config", "resolved", "package_version", "obs_dim", "act_dim", "jax_version")

    def to_json(self) -> dict:
        return {**{k: getattr(self, k) for k in self._KEYS}, **self.made_with}

    @classmethod
    def from_json(cls, d: dict) -> RunManifest:
        """The manifest of a parsed ``config.json``; KeyError or TypeError when it is not one (``config`` and
        ``resolved`` must be objects; files of older versions may lack the other keys)."""
        if not isinstance(d.get("config"), dict) or not isinstance(d.get("resolved", {}), dict):
            raise TypeError("config.json's 'config' and 'resolved' must be JSON objects")
        return cls(
            d["config"],
            d.get("resolved") or {},
            d.get("package_version", ""),
            d.get("obs_dim", 0),
            d.get("act_dim", 0),
            d.get("jax_version", ""),
            {k: v for k, v in d.items() if k not in cls._KEYS},
        )


def write_manifest(run_dir: Path, manifest: RunManifest) -> None:
    write_atomic(Path(run_dir) / CONFIG_FILE, json.dumps(manifest.to_json(), indent=1))


def read_manifest(run_dir: Path) -> RunManifest:
    """The manifest of ``run_dir/config.json``; OSError, ValueError (not JSON), KeyError or TypeError (not a
    manifest) otherwise."""
    d = json.loads((Path(run_dir) / CONFIG_FILE).read_text())
    if not isinstance(d, dict):
        raise TypeError("config.json is not a JSON object")
    return RunManifest.from_json(d)


def read_run_config(run_dir: Path, use: str = "resume"):
    """The :class:`~maxentdp.config.Config` that a run directory's config.json records (validated), or a
    RunDirError worded for ``use``: ``"resume"`` (``train --resume``), ``"eval"`` or ``"load"``."""
    from .config import Config, validate
    from .errors import ConfigError

    who, fix = _USES[use]
    run_dir = Path(run_dir)
    check_path_names(run_dir, who)
    if run_dir.exists() and not run_dir.is_dir():
        raise RunDirError(f"{who} {run_dir}: that is a file, not a run directory. {fix}")
    if not run_dir.is_dir():
        raise RunDirError(f"Run directory {run_dir} does not exist. Check the path. {fix}")
    path = run_dir / CONFIG_FILE
    try:
        cfg = Config.from_dict(read_manifest(run_dir).config)
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise RunDirError(
            f"{run_dir} is not a maxentdp run directory ({path.name} is missing or unreadable: "
            f"{type(e).__name__}). {fix}"
        ) from None
    try:
        validate(cfg)
    except (ConfigError, TypeError, ValueError) as e:
        field = getattr(e, "field", None)
        what = f"an invalid {field} = {getattr(cfg, field)!r}" if field else f"an invalid configuration ({e})"
        raise RunDirError(
            f"{path} holds {what}: the file was edited or damaged (no option given on this command "
            "line is the cause). Restore the value the run was started with (each checkpoint's "
            "meta.json records the configuration it used), or start a new run."
        ) from None
    return cfg


def saved_steps(run_dir: Path) -> int:
    return read_run_config(run_dir).steps


def merge_resume_config(saved, overrides: dict):
    """Apply the options given with --resume; refuse changes of anything but the safe ones."""
    import dataclasses

    from .config import RESUME_SAFE, structural_fields

    diffs = {k: (getattr(saved, k), v) for k, v in overrides.items() if k != "preset" and getattr(saved, k) != v}
    refused = {k: d for k, d in diffs.items() if k not in RESUME_SAFE}
    if refused:
        lines = "; ".join(f"{k}: {a!r} -> {b!r}" for k, (a, b) in refused.items())
        kind = "structural " if any(k in structural_fields() for k in refused) else ""
        raise RunDirError(
            f"--resume cannot change {kind}settings of an existing run ({lines}). A resumed run "
            f"continues the same experiment; only {', '.join(RESUME_SAFE)} may change. Start a new "
            "run directory for a different configuration."
        )
    return dataclasses.replace(saved, **{k: v for k, (_, v) in diffs.items()})


def read_metrics(run_dir: Path) -> dict:
    """A run's ``metrics.csv`` as ``{column: (steps, values)}`` with empty and non-finite cells dropped.

    Rows whose length differs from the header's (a line torn by a run still writing) are ignored;
    a step logged twice keeps its last value. Raises OSError or ValueError for a missing or foreign file.
    """
    with open(Path(run_dir) / METRICS_FILE, newline="") as f:
        rows = list(csv.reader(f))
    if not rows or not rows[0] or rows[0][0] != "step":
        raise ValueError("no header starting with 'step'")
    header = rows[0]
    cells: dict[str, dict[int, float]] = {c: {} for c in header[1:]}
    for r in rows[1:]:
        if len(r) != len(header):
            continue
        try:
            step = int(float(r[0]))
        except ValueError:
            continue
        for c, v in zip(header[1:], r[1:]):
            if v == "":
                continue
            try:
                x = float(v)
            except ValueError:
                continue
            if math.isfinite(x):
                cells[c][step] = x
    out = {}
    for c, d in cells.items():
        steps = np.array(sorted(d), dtype=np.int64)
        out[c] = (steps, np.array([d[s] for s in steps], dtype=np.float64))
    return out


def read_wall(run_dir: Path) -> dict[int, float]:
    """A run's ``wall.csv`` as {step: wall_s} (empty when absent or unreadable; a step written twice keeps
    its last)."""
    out: dict[int, float] = {}
    try:
        with open(Path(run_dir) / WALL_FILE, newline="") as f:
            for r in csv.reader(f):
                try:
                    out[int(r[0])] = float(r[1])
                except (ValueError, IndexError):
                    continue  # the header, or a torn line
    except OSError:
        pass
    return out


def truncate_wall(run_dir: Path, step: int) -> None:
    """Cut ``wall.csv`` back to the rows of steps <= ``step`` (a resume from the checkpoint of ``step``: the
    rows after it belong to the steps that are trained again), atomically; torn lines are dropped."""
    path = Path(run_dir) / WALL_FILE
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError):
        return
    keep = ["step,wall_s"]
    for line in lines:
        cells = line.split(",")
        try:
            if len(cells) == 2 and int(cells[0]) <= step:
                float(cells[1])
                keep.append(line)
        except ValueError:
            continue  # the header, or a torn line
    write_atomic(path, "\n".join(keep) + "\n")


# --------------------------------------------------------------------------------------------
# One writer per directory
# --------------------------------------------------------------------------------------------


def _busy(run_dir: Path, pid: str) -> RunDirError:
    who = f"process {pid}" if pid else "another process"
    return RunDirError(
        f"{run_dir} is being written by {who} (it holds {run_dir / LOCK_FILE}); a run directory has "
        "one writer. Wait for it to finish, stop it (SIGTERM or Ctrl-C: it checkpoints first), or "
        "choose another --run-dir. `maxentdp eval` and `maxentdp report` can read it meanwhile."
    )


def _read_pid(fd: int) -> str:
    try:
        return os.pread(fd, 32, 0).decode(errors="replace").strip()
    except OSError:
        return ""


def holder(run_dir: Path) -> str | None:
    """PID (as text, possibly empty) of the live process holding ``run_dir``'s lock, or None; creates nothing."""
    try:
        fd = os.open(Path(run_dir) / LOCK_FILE, os.O_RDONLY)
    except OSError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return _read_pid(fd)
        except OSError:
            return None
        return None
    finally:
        os.close(fd)  # closing drops the probe's shared lock


def check_free(run_dir: Path) -> None:
    """Refuse (RunDirError) a directory that a live process is writing; creates nothing."""
    pid = holder(run_dir)
    if pid is not None:
        raise _busy(Path(run_dir), pid)


class RunDirLock:
    """The exclusive lock of one run directory, held until :meth:`release` (or the process's end)."""

    def __init__(self, run_dir: Path):
        self.run_dir = Path(run_dir)
        self.fd: int | None = None

    def acquire(self) -> RunDirLock:
        """Take the lock (the directory must exist) or raise RunDirError naming the holder's PID."""
        try:
            fd = os.open(self.run_dir / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise RunDirError(
                f"Cannot lock the run directory {self.run_dir} ({e.strerror or e}). Check that it is a "
                "writable directory, or choose another --run-dir."
            ) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            pid = _read_pid(fd)
            os.close(fd)
            raise _busy(self.run_dir, pid) from None
        except OSError as e:
            os.close(fd)
            raise RunDirError(
                f"Cannot lock the run directory {self.run_dir} ({e.strerror or e}); the file system "
                "may not support locks. Choose a --run-dir on a local or NFS file system."
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self.fd = fd
        return self

    def release(self) -> None:
        """Drop the lock (the file stays: removing it would race with the next writer)."""
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()


def is_empty(run_dir: Path) -> bool:
    """True for a directory holding nothing but (possibly) its lock file."""
    return all(p.name == LOCK_FILE for p in Path(run_dir).iterdir())


def _mkdir(run_dir: Path) -> None:
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise RunDirError(
            f"Cannot create the run directory {run_dir} ({e.strerror or e}). Choose a --run-dir in a "
            "writable directory."
        ) from None


def claim_new(run_dir: Path, overwrite: bool) -> list[RunDirLock]:
    """Create and lock a new run directory; returns the locks to hold (release them when done).

    An existing non-empty directory is refused unless ``overwrite``, which first takes its lock (refusing one
    that a live process writes), renames it to ``<dir>.old-<timestamp>`` and then creates the new one.
    """
    run_dir = Path(run_dir)
    locks: list[RunDirLock] = []
    check_new(run_dir, overwrite)
    if run_dir.is_dir() and not is_empty(run_dir):
        held = [run_dir, *(p.parent for p in run_dir.glob(f"*/{LOCK_FILE}"))]  # itself, and the seeds of --seeds
        here = Path.cwd().resolve()
        if here == run_dir.resolve() or run_dir.resolve() in here.parents:
            raise RunDirError(
                f"--overwrite cannot move aside {run_dir}: it is (or contains) the current directory. "
                "Pass a --run-dir below it, or run from elsewhere."
            )
        backup = run_dir.with_name(f"{run_dir.name}{BACKUP_INFIX}{time.strftime('%Y%m%d-%H%M%S')}")
        try:
            for d in held:  # held (inside the backup) until the new directory is locked
                locks.append(RunDirLock(d).acquire())
            os.rename(run_dir, backup)
        except (RunDirError, OSError) as e:
            for lk in locks:
                lk.release()
            if isinstance(e, RunDirError):
                raise
            raise RunDirError(
                f"--overwrite could not move {run_dir} aside to {backup} ({e.strerror or e}). Move or "
                "remove it yourself, or choose another --run-dir."
            ) from None
        print(f"moved the existing {run_dir} to {backup}", file=sys.stderr)
    try:
        _mkdir(run_dir)
        new = RunDirLock(run_dir).acquire()
        if not is_empty(run_dir):  # another process created it between the check and the lock
            new.release()
            raise RunDirError(
                f"Run directory {run_dir} was created by another process while this one started. "
                "Choose another --run-dir."
            )
    finally:
        for lk in locks:
            lk.release()
    return [new]


# --------------------------------------------------------------------------------------------
# Checks before a run starts (no JAX: the command line runs them before it imports the trainer)
# --------------------------------------------------------------------------------------------

NAME_MAX = 255  # bytes of one path component on Linux, macOS and Windows file systems


def check_path_names(path: Path, option: str) -> None:
    """Refuse a path with a component longer than the file system allows (an OSError deep in the run)."""
    for part in Path(path).parts:
        n = len(os.fsencode(part))
        if n > NAME_MAX:
            raise RunDirError(
                f"{option}: the path component {part[:24]}... is {n} bytes long, more than the {NAME_MAX} a file "
                "system allows in one path component. Choose a shorter name."
            )


def check_new(run_dir: Path, overwrite: bool) -> None:
    """What :func:`claim_new` refuses before it changes anything: a file in the way, a busy directory, an
    existing non-empty one without ``overwrite``."""
    run_dir = Path(run_dir)
    check_path_names(run_dir, "--run-dir")
    if run_dir.exists() and not run_dir.is_dir():
        raise RunDirError(f"--run-dir {run_dir} is an existing file, not a directory. Choose another --run-dir.")
    if not run_dir.exists():
        above = next((p for p in run_dir.parents if p.exists()), None)
        if above is not None and not above.is_dir():
            raise RunDirError(
                f"Cannot create the run directory {run_dir}: {above} is a file. Choose another --run-dir."
            )
    if run_dir.is_dir() and not is_empty(run_dir):
        for d in [run_dir, *(p.parent for p in run_dir.glob(f"*/{LOCK_FILE}"))]:
            check_free(d)
        if not overwrite:
            raise RunDirError(
                f"Run directory {run_dir} already exists and is not empty. Continue it with "
                f"`maxentdp train --resume {run_dir}`, choose another --run-dir, or pass --overwrite "
                "to move the old one aside (it is renamed, not deleted)."
            )


def parse_seeds(seeds) -> list[int]:
    """The seeds of ``--seeds`` (or ``train(seeds=...)``) as distinct integers in range, or a ConfigError."""
    from .config import MAX_SEED
    from .errors import ConfigError

    ok = isinstance(seeds, (list, tuple, range)) and all(
        isinstance(s, (int, np.integer)) and not isinstance(s, (bool, np.bool_)) for s in seeds
    )
    if not ok:
        raise ConfigError(
            f"Invalid seeds={seeds!r}: give a list of distinct integers such as [0, 1, 2] "
            "(on the command line: --seeds 0,1,2)."
        )
    seeds = [int(s) for s in seeds]
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0 or max(seeds) > MAX_SEED:
        raise ConfigError(
            f"Invalid --seeds={','.join(map(str, seeds))}: give distinct integers from 0 to {MAX_SEED}, "
            "such as --seeds 0,1,2,3,4."
        )
    return seeds


def available_memory() -> int | None:
    """Bytes of memory available to a new allocation (Linux ``MemAvailable``; else the free pages), or None."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def check_replay_memory(cfg, obs_dim: int, act_dim: int, seeds: int = 1) -> None:
    """Refuse a replay buffer larger than the memory available (the buffer is allocated at the start, and an
    over-committed one is killed mid-run instead)."""
    from .errors import ConfigError
    from .replay import predicted_nbytes

    capacity = cfg.resolved_buffer_size
    need = seeds * predicted_nbytes(capacity, obs_dim, act_dim)
    have = available_memory()
    if have is not None and need > have:
        given = f"--buffer-size {cfg.buffer_size}" if cfg.buffer_size is not None else f"--steps {cfg.steps}"
        raise ConfigError(
            f"The replay buffer of {capacity:,} transitions ({given}"
            + ("" if cfg.buffer_size is not None else ", which sets the buffer size when --buffer-size is not given")
            + f") needs {need / 2**30:,.1f} GiB{f' for {seeds} seeds' if seeds > 1 else ''}, more than the "
            f"{have / 2**30:,.1f} GiB of memory available. Pass a smaller --buffer-size (the paper keeps 1e6 "
            "transitions) or fewer steps."
        )


def _probe_env(cfg, seeds: int) -> None:
    """Create (and close) the run's environment: an unknown id or a broken one fails here, and the replay's
    size is checked against the memory."""
    from . import envs

    env = envs.make_env(cfg.env)
    try:
        obs_dim, act_dim = envs.env_dims(env)
    finally:
        env.close()
    check_replay_memory(cfg, obs_dim, act_dim, seeds)


def precheck_new(cfg, run_dir, overwrite: bool, seeds=None) -> None:
    """Everything a new run (``maxentdp train``) can be refused for before JAX is imported: the options, the
    seeds, the run directory, the environment id and the replay's memory. Changes nothing."""
    from .config import validate

    validate(cfg)
    n = 1 if seeds is None else len(parse_seeds(seeds))
    if run_dir is not None:
        check_new(Path(run_dir), overwrite)
    _probe_env(cfg, n)


def precheck_resume(run_dir, overrides: dict) -> None:
    """The same for ``maxentdp train --resume RUN_DIR``: a readable run directory (or group of seeds) that
    this process can write, its configuration with the options given, its environment and replay."""
    from .config import validate

    run_dir = Path(run_dir)
    check_path_names(run_dir, "--resume")
    group = seed_group(run_dir)
    dirs = [seed_dir(run_dir, s) for s in group] if group else [run_dir]
    cfgs = [merge_resume_config(read_run_config(d), overrides) for d in dirs]
    for d in dirs:
        check_free(d)  # a live run's directory: refused as busy (before any probe file is written into it)
        for sub in (d, d / CHECKPOINTS_DIR):
            if sub.is_dir() and not _writable(sub):
                raise RunDirError(
                    f"--resume {run_dir}: {sub} cannot be written by this process (its permissions, an "
                    "immutable attribute or a read-only file system), and a resumed run writes its "
                    "checkpoints and metrics there. Make it writable (e.g. `chmod u+w`, `chattr -i`), or copy "
                    "the run to a writable place and resume the copy."
                )
    for c in cfgs:
        validate(c)
    _probe_env(cfgs[0], len(cfgs))


def _writable(d: Path) -> bool:
    """Whether a file can be created in ``d`` (tried: ``os.access`` does not see every reason it cannot)."""
    probe = Path(d) / f"{TMP_PREFIX}probe-{os.getpid()}"
    try:
        probe.write_bytes(b"")
    except OSError:
        return False
    try:
        probe.unlink()
    except OSError:
        pass
    return True


def write_atomic(path: Path, text: str) -> None:
    """Write a small text file so that a reader sees the old or the new content, never a part."""
    path = Path(path)
    tmp = path.with_name(f"{TMP_PREFIX}{path.name}")
    tmp.write_text(text)
    os.replace(tmp, path)


def lock_existing(run_dir: Path) -> RunDirLock:
    """Lock an existing run directory (``--resume``) and remove what crashed saves left behind."""
    lk = RunDirLock(run_dir).acquire()
    clean_temporaries(run_dir)
    return lk


def clean_temporaries(run_dir: Path) -> None:
    """Remove the temporary files of interrupted atomic writes (only ever called by the lock holder)."""
    run_dir = Path(run_dir)
    for root in (run_dir, run_dir / CHECKPOINTS_DIR):
        if not root.is_dir():
            continue
        for p in root.iterdir():
            if p.name.startswith(TMP_PREFIX) or (root == run_dir and p.name.endswith(".tmp")):
                if p.is_dir() and not p.is_symlink():
                    shutil.rmtree(p, ignore_errors=True)
                else:
                    try:
                        p.unlink()
                    except OSError:
                        pass


def lock_run_dirs(resume: bool, overwrite: bool, parent: Path | None, dirs: list[Path]) -> list:
    """The locks of every directory this run writes: the parent of ``--seeds`` and each seed directory."""
    locks = []
    try:
        if resume:
            for d in ([parent] if parent is not None else []) + list(dirs):
                locks.append(lock_existing(d))
        else:
            locks += claim_new(parent if parent is not None else dirs[0], overwrite)
            if parent is not None:
                for d in dirs:
                    locks += claim_new(d, overwrite=False)
    except BaseException:
        for lk in locks:
            lk.release()
        raise
    return locks


def append_wall(run_dir: Path, step: int, wall_s: float) -> None:
    """One ``step,wall_s`` row of ``wall.csv`` per evaluation: the training wall time so far (summed over
    resumes), kept out of ``metrics.csv`` so that a seed reproduces that file byte for byte."""
    path = Path(run_dir) / WALL_FILE
    new = not path.exists() or path.stat().st_size == 0
    with open(path, "a") as f:
        f.write(("step,wall_s\n" if new else "") + f"{int(step)},{wall_s:.3f}\n")


def has_eval_row(run_dir: Path, step: int) -> bool:
    """Whether ``metrics.csv`` holds an evaluation row of ``step``."""
    try:
        with open(Path(run_dir) / METRICS_FILE, newline="") as f:
            return any(r.get("step") == str(step) and r.get(EVAL_RETURN) for r in csv.DictReader(f))
    except OSError:
        return False

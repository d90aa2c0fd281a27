"""The only host loop, for one seed or several: :func:`train` starts a run, :func:`resume` continues one.

Both build a :class:`Trainer`, whose steps are named: :meth:`~Trainer.collect` (act, step the environment,
store), :meth:`~Trainer.learn` (updates), :meth:`~Trainer.log`, :meth:`~Trainer.evaluate` and
:meth:`~Trainer.checkpoint`. Each seed's host counters are a :class:`HostCounters`; SIGINT/SIGTERM are
handled by :class:`StopSignals` alone. Run-directory files are named and written through ``rundir``.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import signal
import sys
import time
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from . import checkpoint as ckpt
from . import envs, rundir
from ._version import __version__
from .config import RESUME_SAFE, Config, reference_temperature, structural_fields, validate
from .errors import CheckpointError, CheckpointMismatch, ConfigError, EnvError, EnvFailure, NonFiniteError, RunDirError
from .learner import AgentState, Learner
from .logger import EVAL_COLUMNS, MetricsLogger
from .provenance import provenance
from .replay import ReplayBuffer, predicted_nbytes
from .rundir import (  # noqa: F401  (the callers of trainer.read_run_config etc. and api.py use them)
    default_run_dir,
    merge_resume_config,
    parse_seeds,
    read_run_config,
    saved_steps,
    seed_dir,
    seed_group,
)

RUN_MARKER = rundir.CONFIG_FILE
WALL_FILE = rundir.WALL_FILE
EXIT_INTERRUPTED = 130  # documented: a signal stopped the run after a checkpoint was written
#: metrics.csv's columns that the host loop writes (after the update's): the last finished episode's, and the
#: UCB means over the log window (with --ucb-coef > 0).
HOST_COLUMNS = ("train/episode_return", "train/episode_length", "train/episodes")
UCB_COLUMNS = ("explore/ucb_bonus", "explore/q_std")
#: Wall-clock scalars, to TensorBoard only, so that a seed reproduces metrics.csv byte for byte.
TB_ONLY_METRICS = ("perf/steps_per_sec", "perf/update_share")
#: Under --auto-alpha, a learned temperature below this fraction of its initial value draws one notice per seed
#: and process: autotuning is removing the entropy term rather than settling (docs/algorithm.md §7).
ALPHA_COLLAPSE = 1e-3


class Interrupted(KeyboardInterrupt):
    """A signal stopped the run after a checkpoint. A KeyboardInterrupt, so that a host that trains from
    Python (pytest, Jupyter) sees the interrupt it sent as one."""

    def __init__(self, signum: int, step: int, abandoned_eval: bool = False):
        self.signum, self.step, self.abandoned_eval = signum, step, abandoned_eval
        super().__init__(f"stopped by signal {signum} at step {step}")


class _EnvRaised(Exception):
    """A user environment raised inside ``reset`` or ``step`` (wrapped so the loop can checkpoint first), or
    (``returned`` set) returned what the run cannot store, e.g. an observation of another shape."""

    def __init__(self, call: str, error: BaseException | None, returned: str | None = None):
        self.call, self.error, self.returned = call, error, returned
        super().__init__(f"{call}: {returned}" if returned else f"{call}: {type(error).__name__}: {error}")


def _obs_problem(obs, space) -> str | None:
    """Why ``obs`` cannot be stored as an observation of the flat Box ``space`` (None when it can)."""
    try:
        a = np.asarray(obs, np.float32)
    except (TypeError, ValueError):
        return (
            f"an observation of type {type(obs).__name__} that is not an array of numbers, where its "
            f"observation_space promises shape {tuple(space.shape)} and dtype {space.dtype}"
        )
    if a.shape == tuple(space.shape):
        return None
    return (
        f"an observation of shape {tuple(np.shape(obs))} and dtype {np.asarray(obs).dtype}, where its "
        f"observation_space (and every observation before) has shape {tuple(space.shape)} and dtype {space.dtype}"
    )


def _checked_obs(env, obs, call: str) -> np.ndarray:
    """``obs`` as float32, or :class:`_EnvRaised` (``returned``) when its shape is not the environment's."""
    problem = _obs_problem(obs, env.observation_space)
    if problem is not None:
        raise _EnvRaised(call, None, returned=problem)
    return np.asarray(obs, np.float32)


# --------------------------------------------------------------------------------------------
# Run directories
# --------------------------------------------------------------------------------------------


# read_run_config, saved_steps and merge_resume_config live in ``rundir`` (no JAX: the command line checks a
# --resume before it imports this module) and are imported above under the same names.


def prepare_new_run_dir(run_dir: Path, overwrite: bool) -> list:
    """Refuse to write into an existing non-empty directory unless ``overwrite`` (which moves it aside, unless
    another process writes it); create and lock the new one. Returns the locks to release when done."""
    return rundir.claim_new(Path(run_dir), overwrite)


def _lock_run_dirs(resume: bool, overwrite: bool, parent: Path | None, dirs: list[Path]) -> list:
    """The locks of every directory this run writes: the parent of ``--seeds`` and each seed directory."""
    locks = []
    try:
        if resume:
            for d in ([parent] if parent is not None else []) + list(dirs):
                locks.append(rundir.lock_existing(d))
        else:
            locks += prepare_new_run_dir(parent if parent is not None else dirs[0], overwrite)
            if parent is not None:
                for d in dirs:
                    locks += rundir.claim_new(d, overwrite=False)
    except BaseException:
        for lk in locks:
            lk.release()
        raise
    return locks


# --------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------


def _nonfinite_report(m: dict, state: AgentState) -> str:
    bad = [k for k, v in m.items() if k != "ok" and not np.all(np.isfinite(np.asarray(v)))]
    for path, leaf in jax.tree_util.tree_leaves_with_path(state):
        a = np.asarray(leaf)
        if np.issubdtype(a.dtype, np.floating) and not np.all(np.isfinite(a)):
            name = jax.tree_util.keystr(path)
            if name.startswith(".critic") and a.ndim >= 1:
                members = np.nonzero(~np.isfinite(a).reshape(a.shape[0], -1).all(axis=1))[0].tolist()
                name += f" (ensemble member(s) {members})"
            bad.append(name)
    return ", ".join(bad[:8]) or "an unknown quantity"


def evaluate(
    agent: Learner, state: AgentState, env, episodes: int, seed: int, step: int, on_frame=None, should_stop=None
) -> tuple[float, float, float] | None:
    """``episodes`` episodes with best-of-C actions (docs/algorithm.md §10); fixed seeds: never perturbs training.

    ``on_frame(env, episode, return so far, length)`` is called after each reset and step (videos).
    Returns None (the evaluation abandoned) as soon as ``should_stop()`` is true, checked before every step.
    """
    key = jax.random.fold_in(jax.random.PRNGKey(seed + 7919), step)
    returns, lengths, i = [], [], 0
    for ep in range(episodes):
        episode_seed = 1_000_003 * (seed + 1) + 1009 * (step // max(1, agent.cfg.eval_every)) + ep
        obs, _ = _env_call(env, "reset", seed=int(episode_seed))
        obs = _checked_obs(env, obs, "reset")
        done, ret, n = False, 0.0, 0
        if on_frame is not None:
            on_frame(env, ep, ret, n)
        while not done:
            if should_stop is not None and should_stop():
                return None
            a = np.asarray(agent.act_eval(state, jnp.asarray(obs, jnp.float32), jax.random.fold_in(key, i)))
            obs, r, term, trunc, _ = _env_call(env, "step", a)
            obs = _checked_obs(env, obs, "step")
            ret += float(r)
            n += 1
            i += 1
            done = term or trunc
            if on_frame is not None:
                on_frame(env, ep, ret, n)
        returns.append(ret)
        lengths.append(n)
    return float(np.mean(returns)), float(np.std(returns)), float(np.mean(lengths))


def _env_call(env, call: str, *args, **kw):
    """``env.reset`` or ``env.step``; whatever a user environment raises comes back as :class:`_EnvRaised`."""
    try:
        return getattr(env, call)(*args, **kw)
    except Exception as e:
        raise _EnvRaised(call, e) from e


SEED_GROUP_MARKER = rundir.SEEDS_FILE


# parse_seeds lives in ``rundir`` (the command line checks --seeds before it imports this module).


# --------------------------------------------------------------------------------------------
# One seed's host side
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class HostCounters:
    """One seed's host-side counters: the checkpoint's ``meta.json["host"]``, under the same keys, in the same
    order, since checkpoint format 1 (:meth:`to_meta`, :meth:`from_meta`)."""

    t: int = 0  # environment steps taken
    episodes: int = 0  # episodes finished
    ep_return: float = 0.0  # of the episode under way
    ep_length: int = 0
    last_ep_return: float = math.nan  # of the last finished episode (NaN before the first ends)
    last_ep_length: float = math.nan  # an int once an episode has ended
    last_eval: float = math.nan  # the last evaluation's mean return
    ucb_sum: float = 0.0  # UCB bonus and ensemble std of the acting steps since the last row
    qstd_sum: float = 0.0
    ucb_n: int = 0
    wall_s: float = 0.0  # training wall time, summed over the processes that trained it
    eval_pending: int | None = None  # the step of an evaluation that a signal abandoned (saved if set)

    def to_meta(self) -> dict:
        """The dict saved as ``meta.json["host"]`` (``eval_pending`` only when set)."""
        out = dataclasses.asdict(self)
        if out["eval_pending"] is None:
            del out["eval_pending"]
        return out

    @classmethod
    def from_meta(cls, host: dict) -> HostCounters:
        """Counters of a saved ``meta.json["host"]``; a key that an older checkpoint lacks keeps its default
        (format 1 before ``wall_s``: 0)."""
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in host.items() if k in names})

    def copy(self) -> HostCounters:
        return dataclasses.replace(self)


@dataclasses.dataclass
class _Seat:
    """One seed's host side: its environments, replay, host RNG, counters, logger and run directory."""

    given: Config
    cfg: Config
    run_dir: Path
    env: object
    eval_env: object
    replay: ReplayBuffer
    rng: np.random.Generator
    h: HostCounters
    obs: np.ndarray
    resume_step: int | None = None
    logger: MetricsLogger | None = None
    alpha_noticed: bool = False  # the ALPHA_COLLAPSE notice was printed


def _plan_new(cfg: Config, run_dir, seeds) -> tuple[list[Config], list[Path], Path | None]:
    """Configurations and run directories of a new run's seeds (one unless ``seeds``), and the parent of
    ``--seeds``."""
    if seeds is None:
        return [cfg], [Path(run_dir) if run_dir is not None else default_run_dir(cfg.env)], None
    seeds = parse_seeds(seeds)
    parent = Path(run_dir) if run_dir is not None else default_run_dir(cfg.env)
    return [dataclasses.replace(cfg, seed=s) for s in seeds], [seed_dir(parent, s) for s in seeds], parent


def _plan_resume(run_dir, overrides: dict | None) -> tuple[list[Config], list[Path], Path | None]:
    """The same for a resumed run: each seed's saved configuration with the allowed ``overrides``."""
    run_dir = Path(run_dir)
    group = seed_group(run_dir)
    dirs = [seed_dir(run_dir, s) for s in group] if group else [run_dir]
    cfgs = [merge_resume_config(read_run_config(d), overrides or {}) for d in dirs]
    return cfgs, dirs, (run_dir if group else None)


def _open_seat(given: Config, run_dir: Path) -> _Seat:
    cfg = given.resolved()
    env = envs.make_env(cfg.env)
    obs_dim, act_dim = envs.env_dims(env)
    wide = envs.wide_action_bounds(env)
    if wide:
        warnings.warn(f"{cfg.env}: {wide}")
    try:
        obs, _ = env.reset(seed=cfg.seed)
    except Exception as e:
        env.close()
        raise EnvError(
            f"Environment {cfg.env!r} raised {type(e).__name__} in its first reset(seed={cfg.seed}): "
            f"{e}. Nothing was written. Fix the environment; `maxentdp check-env {cfg.env}` tests its "
            "reset and step before a run."
        ) from None
    problem = _obs_problem(obs, env.observation_space)
    if problem is not None:
        env.close()
        raise EnvError(
            f"Environment {cfg.env!r} returned {problem} from its first reset(seed={cfg.seed}). Nothing was "
            f"written. Fix the environment or its observation_space; `maxentdp check-env {cfg.env}` tests "
            "its reset and step before a run."
        )
    try:
        rundir.check_replay_memory(given, obs_dim, act_dim)
    except ConfigError:
        env.close()
        raise
    eval_env = envs.make_env(cfg.env) if not cfg.video_every else _video().make_render_env(cfg.env)
    return _Seat(
        given,
        cfg,
        run_dir,
        env,
        eval_env,
        ReplayBuffer(cfg.buffer_size, obs_dim, act_dim),
        np.random.default_rng(cfg.seed),
        HostCounters(),
        obs,
    )


def config_contradictions(given: Config, cfg: Config, saved: dict | None) -> list[str]:
    """What a run's configuration (``given`` as in config.json, ``cfg`` resolved) says against the resolved
    configuration ``saved`` in a checkpoint's meta.json, one ``"critics = 3 in config.json, 2 in the
    checkpoint"`` per field that ``--resume`` may not change (a field the checkpoint does not record is not
    compared; the arrays' shapes are, by :func:`checkpoint.shape_problems`)."""
    ours, out = cfg.to_dict(), []
    for k, theirs in (saved or {}).items():
        if k in RESUME_SAFE or k == "preset" or k not in ours:
            continue
        if k == "buffer_size" and given.buffer_size is None:  # follows --steps, which a resume may extend
            continue
        if ours[k] != theirs:
            out.append(f"{k} = {ours[k]!r} in config.json, {theirs!r} in the checkpoint")
    return out


def _contradiction_error(run_dir: Path, step, found: list[str]) -> RunDirError:
    return RunDirError(
        f"--resume {run_dir}: its config.json contradicts the checkpoint of step {step} "
        f"({'; '.join(found[:4])}{'; ...' if len(found) > 4 else ''}). The file was edited, or another run wrote "
        "into this directory, and a resumed run continues the checkpoint's experiment: restore the "
        "checkpoint's values in config.json (in both 'config' and 'resolved'; the checkpoint's meta.json "
        "records them), or start a new run directory for a different configuration. Nothing was written."
    )


def _resume_seat(seat: _Seat, state_template: AgentState, quiet: bool) -> AgentState:
    cfg = seat.cfg
    try:
        meta, state, arrays = ckpt.load_latest(seat.run_dir / rundir.CHECKPOINTS_DIR, state_template)
    except CheckpointMismatch as e:
        found = config_contradictions(seat.given, cfg, e.meta.get("config"))
        raise _contradiction_error(seat.run_dir, e.meta.get("step", "?"), found or e.problems) from None
    found = config_contradictions(seat.given, cfg, meta.get("config"))
    if found:
        raise _contradiction_error(seat.run_dir, meta["step"], found)
    if cfg.steps < meta["host"]["t"]:
        raise ConfigError(
            f"--steps={cfg.steps} is below the step {meta['host']['t']} the run already reached. "
            f"Pass a larger --steps to extend it (or leave --steps out to keep "
            f"{saved_steps(seat.run_dir)})."
        )
    seat.h = HostCounters.from_meta(meta["host"])
    seat.rng.bit_generator.state = meta["rng"]
    seat.replay.load_state_arrays(arrays)
    seat.obs = arrays["obs"]
    if not envs.set_state(seat.env, meta["env"], arrays):
        warnings.warn(
            f"the checkpoint holds no state of {cfg.env} (it failed mid-step); the resumed run starts a new episode."
            if envs.supports_state(seat.env)
            else f"{cfg.env} does not support saving its state; the resumed run starts a new episode."
        )
        seat.obs, _ = seat.env.reset(seed=cfg.seed + seat.h.t)
        seat.h.ep_return, seat.h.ep_length = 0.0, 0
    seat.resume_step = seat.h.t
    if not quiet:
        print(
            f"{seat.run_dir}: resumed from step {seat.resume_step}"
            + (
                " (already complete: nothing to do; pass a larger --steps to extend it)"
                if cfg.steps == seat.resume_step
                else ""
            ),
            file=sys.stderr,
        )
    return state


def metric_columns(learner: Learner) -> list[str]:
    """``metrics.csv``'s columns after ``step``: the update's metrics (read off the update,
    ``Learner.metric_names``), the host loop's, the UCB means, the evaluation's."""
    cols = [*learner.metric_names, *HOST_COLUMNS]
    if learner.cfg.ucb_coef > 0:
        cols += UCB_COLUMNS
    return cols + EVAL_COLUMNS


def _stack(states):
    return states[0] if len(states) == 1 else jax.tree_util.tree_map(lambda *x: jnp.stack(x), *states)


def _env_transition(s: _Seat, action, t: int) -> tuple:
    """One environment step of one seed, checked, and the reset that follows an episode's end; changes
    nothing of the seed's host state, so that a failing environment leaves the state before the step."""
    next_obs, reward, term, trunc, _ = _env_call(s.env, "step", action)
    next_obs = _checked_obs(s.env, next_obs, "step")
    if not (np.all(np.isfinite(next_obs)) and math.isfinite(float(reward))):
        what = "observation" if not np.all(np.isfinite(next_obs)) else "reward"
        raise NonFiniteError(
            f"The environment returned a non-finite {what} at step {t + 1}. The run "
            "stopped before storing it; fix the environment (or wrap it to sanitise "
            "its outputs). The last good checkpoint remains."
        )
    reset_obs = _checked_obs(s.env, _env_call(s.env, "reset")[0], "reset") if term or trunc else None
    return next_obs, reward, term, trunc, reset_obs


def _store_transition(s: _Seat, action, transition: tuple, t: int) -> None:
    """Store and count one seed's checked transition (every transition goes to replay)."""
    next_obs, reward, term, trunc, reset_obs = transition
    s.replay.add(s.obs, action, reward, next_obs, term)
    h = s.h
    h.ep_return += float(reward)
    h.ep_length += 1
    s.obs = next_obs
    if term or trunc:
        h.last_ep_return, h.last_ep_length = h.ep_return, h.ep_length
        h.episodes += 1
        h.ep_return, h.ep_length = 0.0, 0
        s.obs = reset_obs
    h.t = t + 1


# --------------------------------------------------------------------------------------------
# Signals
# --------------------------------------------------------------------------------------------


class StopSignals:
    """SIGINT, SIGTERM and SIGHUP (a closed terminal) while a run trains: recorded, not raised, so that the
    trainer stops at its next step boundary (or abandons an evaluation) after a checkpoint. A second SIGINT
    before then raises KeyboardInterrupt at once, without that checkpoint (the older one on disk remains).
    Installed in the main thread only (Python delivers signals there); the previous handlers come back on
    exit."""

    SIGNALS = tuple(getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, n))

    def __init__(self):
        self.signum: int | None = None
        self._old: dict = {}

    def _on_signal(self, signum, frame):
        if signum == signal.SIGINT and self.signum is not None:
            raise KeyboardInterrupt
        self.signum = signum

    @property
    def requested(self) -> bool:
        return self.signum is not None

    def __enter__(self) -> StopSignals:
        if _main_thread():
            self._old = {s: signal.signal(s, self._on_signal) for s in self.SIGNALS}
        return self

    def __exit__(self, *exc) -> None:
        for s, old in self._old.items():
            signal.signal(s, old)
        self._old = {}


# --------------------------------------------------------------------------------------------
# The trainer
# --------------------------------------------------------------------------------------------


def train(
    cfg: Config,
    run_dir: Path | None = None,
    *,
    overwrite: bool = False,
    seeds=None,
    progress: bool = True,
    quiet: bool = False,
    sync_timing: bool = False,
) -> dict:
    """Train a new run, or with ``seeds`` several seeds at once. Returns a summary dict.

    With ``seeds`` every seed gets its own environments, replay and host RNG and its own ordinary run
    directory ``run_dir/seed<k>``; the update and the exploration action are one compiled function
    vmapped over the seeds. Everything is checked before any compilation. ``sync_timing`` waits for
    every update before timing it (benchmarks only): ``update_share`` is then exact. Every directory
    written is locked (``rundir``) from before the first write until this returns.
    """
    cfgs, dirs, parent = _plan_new(cfg, run_dir, seeds)
    return _run(cfgs, dirs, parent, False, overwrite, progress, quiet, sync_timing)


def resume(
    run_dir: Path,
    overrides: dict | None = None,
    *,
    progress: bool = True,
    quiet: bool = False,
    sync_timing: bool = False,
) -> dict:
    """Continue the run in ``run_dir`` (one run, or every seed of a ``--seeds`` directory) from its newest
    valid checkpoint, with the options in ``overrides`` (only ``config.RESUME_SAFE`` ones may change).
    Returns the summary :func:`train` returns."""
    cfgs, dirs, parent = _plan_resume(run_dir, overrides)
    return _run(cfgs, dirs, parent, True, False, progress, quiet, sync_timing)


def _run(cfgs, dirs, parent, resuming: bool, overwrite: bool, progress: bool, quiet: bool, sync_timing: bool) -> dict:
    locks: list = []
    trainer = None
    try:
        trainer = Trainer(cfgs, dirs, parent, resuming, overwrite, locks, quiet)
        return trainer.run(progress, sync_timing)
    finally:
        if trainer is not None:
            trainer.close()
        for lk in locks:
            lk.release()


class Trainer:
    """The host loop of one run (one seed or several): each environment step is :meth:`collect`, then
    :meth:`learn`, then :meth:`log`, :meth:`evaluate` and :meth:`checkpoint` when due.

    Built by :func:`train` and :func:`resume`: the constructor checks everything, locks the run
    directories and writes their ``config.json`` and loggers; :meth:`run` trains; :meth:`close` closes the
    environments and loggers.
    """

    def __init__(
        self,
        cfgs: list[Config],
        dirs: list[Path],
        parent: Path | None,
        resuming: bool,
        overwrite: bool,
        locks: list,
        quiet: bool,
    ):
        for c in cfgs:
            validate(c)
        if cfgs[0].wandb:  # the W&B client must be installed before anything is written
            _tracking().require_wandb()
        if len({dataclasses.replace(c, seed=0) for c in cfgs}) > 1:
            raise RunDirError(
                f"The seed directories under {parent} have different configurations (resumed or "
                f"edited apart); resume them one by one with `maxentdp train --resume {parent}/seed<k>`."
            )
        self.parent, self.dirs, self.resuming, self.quiet = parent, dirs, resuming, quiet
        self.seats: list[_Seat] = []
        self.bar = None
        try:
            self._open(cfgs, overwrite, locks)
        except BaseException:
            self.close()
            raise

    def _open(self, cfgs: list[Config], overwrite: bool, locks: list) -> None:
        """Environments, locks, the learner and its states (loaded when resuming), the outputs."""
        dirs, parent, resuming, quiet = self.dirs, self.parent, self.resuming, self.quiet
        for c, d in zip(cfgs, dirs):  # a bad environment fails here, before any disk change
            self.seats.append(_open_seat(c, d))
        locks += _lock_run_dirs(resuming, overwrite, parent, dirs)  # a directory another process writes: refused
        seats = self.seats
        self.cfg, self.S = cfg, S = seats[0].cfg, len(seats)
        self.obs_dim, self.act_dim = obs_dim, act_dim = envs.env_dims(seats[0].env)
        if not quiet:
            nbytes = predicted_nbytes(cfg.buffer_size, obs_dim, act_dim)
            who = f"seed {cfg.seed}" if S == 1 else f"seeds {','.join(str(s.cfg.seed) for s in seats)}"
            prec = "" if cfg.matmul_precision == "float32" else f" | {cfg.matmul_precision} products"
            print(
                f"maxentdp {__version__} | {cfg.env} | preset {cfg.preset} | {who} | {cfg.steps} steps | "
                f"replay {cfg.buffer_size} transitions = {S * nbytes / 2**20:.1f} MiB | device "
                f"{jax.devices()[0].platform}{prec} | run dir {self.shown_dir}",
                file=sys.stderr,
            )

        self.learner = Learner(cfg, obs_dim, act_dim, alpha_ref=reference_temperature(cfg))
        states = [self.learner.init(jax.random.PRNGKey(s.cfg.seed)) for s in seats]
        if resuming:
            states = [_resume_seat(s, st, quiet) for s, st in zip(seats, states)]
            if len({s.h.t for s in seats}) > 1:
                reached = ", ".join(f"seed {s.cfg.seed}: {s.h.t}" for s in seats)
                raise RunDirError(
                    f"The seeds under {parent} stopped at different steps ({reached}), e.g. after a "
                    "damaged checkpoint fell back to an older one. Resume them one by one with "
                    f"`maxentdp train --resume {parent}/seed<k>`."
                )
        self.state = _stack(states)
        self._update, self._act = (
            (self.learner.update, self.learner.act) if S == 1 else (self.learner.update_many, self.learner.act_many)
        )
        self.saved_t = seats[0].resume_step  # the step of the checkpoint on disk (a stop right after it adds none)
        self.last_m = None  # the last update's metrics (on the device until logged)
        self.signals = StopSignals()
        self._open_outputs()

    # --- setup ----------------------------------------------------------------------------------
    @property
    def shown_dir(self) -> Path:
        """The directory the user named: the parent of ``--seeds``, else the run directory."""
        return self.parent if self.parent is not None else self.dirs[0]

    @property
    def t(self) -> int:
        """The step counter, shared by all seeds."""
        return self.seats[0].h.t

    def _open_outputs(self) -> None:
        """The seed group's ``seeds.json`` and each seed's ``config.json`` and metrics logger."""
        seats, parent = self.seats, self.parent
        if parent is not None:
            parent.mkdir(parents=True, exist_ok=True)
            rundir.write_atomic(
                parent / SEED_GROUP_MARKER,
                json.dumps({"seeds": [s.cfg.seed for s in seats], "env": self.cfg.env}, indent=1),
            )
        columns = metric_columns(self.learner)
        made_with = provenance()  # git commit, package versions, machine
        for s in seats:
            s.obs = np.asarray(s.obs, np.float32)
            s.run_dir.mkdir(parents=True, exist_ok=True)
            # Written only now, once a resumed checkpoint has loaded. "config" keeps the defaults that depend
            # on other fields unresolved (buffer_size follows --steps when a run is extended); "resolved" is
            # what this run uses.
            info = {
                "config": s.given.to_dict(),
                "resolved": s.cfg.to_dict(),
                "package_version": __version__,
                "obs_dim": self.obs_dim,
                "act_dim": self.act_dim,
                "jax_version": jax.__version__,
                **made_with,
            }
            rundir.write_atomic(s.run_dir / RUN_MARKER, json.dumps(info, indent=1))
            if s.resume_step is not None and not (s.run_dir / rundir.METRICS_FILE).exists():
                warnings.warn(
                    f"{s.run_dir / rundir.METRICS_FILE} is missing (deleted or moved); a new one starts "
                    f"at step {s.resume_step}, without the rows of the steps before."
                )
            s.logger = MetricsLogger(s.run_dir, columns, s.resume_step)
            if s.resume_step is not None:
                rundir.truncate_wall(s.run_dir, s.resume_step)
            if s.cfg.wandb:
                s.logger.mirror = _tracking().WandbRun(
                    s.cfg,
                    s.run_dir,
                    self.resuming,
                    group=s.cfg.wandb_group or (parent.name if parent is not None else None),
                    info={k: info[k] for k in ("package_version", "git_commit", "obs_dim", "act_dim")},
                )

    def seat_state(self, i: int) -> AgentState:
        """Seed ``i``'s learner state (the states of several seeds are stacked on a leading axis)."""
        return self.state if self.S == 1 else jax.tree_util.tree_map(lambda x: x[i], self.state)

    # --- the loop ---------------------------------------------------------------------------------
    def run(self, progress: bool = True, sync_timing: bool = False) -> dict:
        """Train up to ``--steps`` and return the summary; a signal raises :class:`Interrupted` after a
        checkpoint, an environment failure :class:`~maxentdp.errors.EnvFailure` after one."""
        cfg, seats = self.cfg, self.seats
        self.sync_timing = sync_timing
        self.t_update, self.t_learn0, self.t_learn_steps0, self.first_update_s = 0.0, None, 0, float("nan")
        with self.signals:
            if progress:
                from tqdm import tqdm

                self.bar = tqdm(
                    total=cfg.steps,
                    initial=self.t,
                    unit="step",
                    dynamic_ncols=True,
                    mininterval=1.0,
                    desc=cfg.env if self.S == 1 else f"{cfg.env} x{self.S} seeds",
                    file=sys.stderr,
                )
            self.t_start = time.perf_counter()
            self.wall0 = [float(s.h.wall_s) for s in seats]
            try:
                if (
                    seats[0].h.eval_pending == self.t
                    and cfg.eval_episodes > 0
                    and not _has_eval_row(seats[0].run_dir, self.t)
                ):
                    self.evaluate(self.t)  # the evaluation a signal abandoned, where the uninterrupted run has it
                for s in seats:
                    s.h.eval_pending = None
                while self.t < cfg.steps:
                    if self.signals.requested:
                        self.stop()
                    t = self.t
                    self.collect(t)
                    self.learn(t)
                    t = self.t
                    if t % cfg.log_every == 0 or t == cfg.steps:
                        self.log(t)
                    if cfg.eval_episodes > 0 and (t % cfg.eval_every == 0 or t == cfg.steps):
                        self.evaluate(t)
                    if t % cfg.checkpoint_every == 0 or t == cfg.steps:
                        self.checkpoint()
                    if self.bar is not None:
                        self.bar.update(1)
                self._check_update("the last update")
            finally:
                self.close()
        return self.summary(time.perf_counter())

    def collect(self, t: int) -> None:
        """Step ``t`` of every seed: an action (uniform during warm-up, else the policy's, UCB if set), the
        environment's step, the transition stored. An environment that raises stops the run with the
        state before the step checkpointed."""
        seats = self.seats
        # the state before this step, checkpointed if the environment fails in it (JAX arrays are immutable)
        before = (self.state, [s.rng.bit_generator.state for s in seats], [s.h.copy() for s in seats])
        if t < self.cfg.start_steps:
            actions = [s.rng.uniform(-1.0, 1.0, self.act_dim).astype(np.float32) for s in seats]
        else:
            obs = seats[0].obs if self.S == 1 else np.stack([s.obs for s in seats])
            self.state, a, ainfo = self._act(self.state, jnp.asarray(obs))
            a, ainfo = jax.device_get((a, ainfo))
            actions = [a] if self.S == 1 else list(a)
            for i, s in enumerate(seats):
                if ainfo:
                    s.h.ucb_sum += float(np.reshape(ainfo["explore/ucb_bonus"], -1)[i])
                    s.h.qstd_sum += float(np.reshape(ainfo["explore/q_std"], -1)[i])
                    s.h.ucb_n += 1
        self._check_update(f"the update of step {t}")
        stepped = []
        for s, action in zip(seats, actions):
            try:
                stepped.append(_env_transition(s, action, t))
            except _EnvRaised as e:
                self.state = before[0]
                for s_, rng_state, h in zip(seats, before[1], before[2]):
                    s_.rng.bit_generator.state = rng_state
                    s_.h = h
                self._env_failed(e, s, t, "at step", with_env=False)
        for s, action, tr in zip(seats, actions, stepped):
            _store_transition(s, action, tr, t)

    def learn(self, t: int) -> None:
        """``--updates-per-step`` updates on replay minibatches, once step ``t`` ends the warm-up."""
        cfg, seats = self.cfg, self.seats
        for _ in range(cfg.updates_per_step if t + 1 >= cfg.start_steps else 0):
            batches = [s.replay.sample(s.rng, cfg.batch_size) for s in seats]
            batch = batches[0] if self.S == 1 else {k: np.stack([b[k] for b in batches]) for k in batches[0]}
            u0 = time.perf_counter()
            self.state, self.last_m = self._update(self.state, batch)
            if self.sync_timing or self.t_learn0 is None:
                jax.block_until_ready(self.last_m)
            u1 = time.perf_counter()
            if self.t_learn0 is None:  # steady state is timed from the end of the first (compiling) update
                self.t_learn0, self.t_learn_steps0, self.first_update_s = u1, t + 1, u1 - u0
                if self.bar is not None:  # the bar's rate and ETA leave the compilation out
                    self.bar.unpause()
            else:
                self.t_update += u1 - u0

    def log(self, t: int) -> None:
        """One ``metrics.csv`` row per seed: the last update's metrics, the last episode, the UCB means."""
        m = jax.device_get(self.last_m) if self.last_m is not None else None
        for i, s in enumerate(self.seats):
            h = s.h
            row = {
                "train/episode_return": h.last_ep_return,
                "train/episode_length": h.last_ep_length,
                "train/episodes": h.episodes,
            }
            if m is not None:
                row.update({k: (v if self.S == 1 else v[i]) for k, v in m.items() if k != "ok"})
            if self.cfg.ucb_coef > 0 and h.ucb_n:
                row["explore/ucb_bonus"] = h.ucb_sum / h.ucb_n
                row["explore/q_std"] = h.qstd_sum / h.ucb_n
                h.ucb_sum, h.qstd_sum, h.ucb_n = 0.0, 0.0, 0
            s.logger.log(t, row)
            self._check_alpha(s, t, row)
            wall = time.perf_counter() - self.t_start
            s.logger.scalar_tb_only(t, TB_ONLY_METRICS[1], self.t_update / max(wall, 1e-9))
            if self.bar is not None:
                s.logger.scalar_tb_only(t, TB_ONLY_METRICS[0], self.bar.format_dict.get("rate") or 0.0)

    def _check_alpha(self, s: _Seat, t: int, row: dict) -> None:
        """Under --auto-alpha, tell the user once when the temperature has collapsed (``ALPHA_COLLAPSE``)."""
        alpha = row.get("temperature/alpha")
        if not self.cfg.auto_alpha or s.alpha_noticed or alpha is None or self.quiet:
            return
        if float(alpha) >= ALPHA_COLLAPSE * self.cfg.temperature:
            return
        s.alpha_noticed = True
        entropy = row.get("train/entropy")
        msg = (
            f"note: {s.run_dir}: at step {t} the learned temperature alpha is {float(alpha):.3g}, below "
            f"{ALPHA_COLLAPSE:g} x its initial {self.cfg.temperature:g}, while the policy's entropy estimate "
            + (f"(train/entropy {float(entropy):.2f}) " if entropy is not None else "")
            + f"stays above --target-entropy {self.learner.target_entropy:g}: autotuning is removing the entropy "
            "term instead of settling, and it will go on falling. The run continues. With a diffusion policy "
            "this happens when the target is below what QNE can reach (docs/algorithm.md §7); to keep an "
            "entropy term, raise --target-entropy toward train/entropy or fix --temperature without --auto-alpha."
        )
        if self.bar is not None:
            self.bar.write(msg, file=sys.stderr)
        else:
            print(msg, file=sys.stderr)

    def evaluate(self, t: int) -> None:
        """Evaluate and log every seed at step ``t``. A signal abandons it: the training state is checkpointed
        with the evaluation marked pending, and the resumed run repeats it first (it draws no training RNG)."""
        cfg, seats = self.cfg, self.seats
        results, recs = [], []
        for i, s in enumerate(seats):
            rec = _video().Recorder([0], f"step {t}  ") if _video_due(cfg, t) else None
            recs.append(rec)
            try:
                results.append(
                    evaluate(
                        self.learner,
                        self.seat_state(i),
                        s.eval_env,
                        cfg.eval_episodes,
                        s.cfg.seed,
                        t,
                        on_frame=rec,
                        should_stop=lambda: self.signals.requested,
                    )
                )
            except _EnvRaised as e:
                for s_ in seats:
                    s_.h.eval_pending = t
                self._env_failed(e, s, t - 1, "during the evaluation after step", with_env=True)
            if results[-1] is None:
                self.stop(abandoned_eval=t)
        for s, rec, (mean, std, length) in zip(seats, recs, results):
            s.h.last_eval = mean
            s.logger.log(t, {"eval/return_mean": mean, "eval/return_std": std, "eval/length_mean": length})
            if rec is not None:
                s.logger.video(t, rec.write(_video().video_path(s.run_dir, t)))
        self._note_wall()
        for s in seats:
            append_wall(s.run_dir, t, s.h.wall_s)
        if self.bar is not None:
            self.bar.set_postfix(eval="/".join(f"{s.h.last_eval:.1f}" for s in seats), refresh=False)

    def checkpoint(self, with_env: bool = True) -> None:
        """A checkpoint of every seed at the current step (refused if any state is non-finite)."""
        self._note_wall()
        for i, s in enumerate(self.seats):
            st = self.seat_state(i)
            if not bool(self.learner.all_finite(st)):
                raise NonFiniteError(
                    f"Refusing to write a non-finite checkpoint at step {s.h.t} of "
                    f"{s.run_dir} ({_nonfinite_report({}, st)}); the last good checkpoint "
                    "remains."
                )
            env_meta, env_arrays = envs.get_state(s.env) if with_env else ({}, {})
            arrays = {**s.replay.state_arrays(), **env_arrays, "obs": s.obs}
            ckpt.save(
                s.run_dir / rundir.CHECKPOINTS_DIR,
                s.h.t,
                st,
                arrays,
                {"host": s.h.to_meta(), "rng": s.rng.bit_generator.state, "env": env_meta, "config": s.cfg.to_dict()},
                self.cfg.keep_checkpoints,
            )
        self.saved_t = self.t

    def stop(self, abandoned_eval: int | None = None) -> None:
        """Act on a signal: checkpoint the current step (unless it is on disk already) and raise
        :class:`Interrupted`. ``abandoned_eval``: the step of the evaluation it cut short, marked pending in
        the checkpoint so that the resumed run repeats it first."""
        if abandoned_eval is not None:
            for s in self.seats:
                s.h.eval_pending = abandoned_eval
        if self.saved_t != self.t:  # (a repeated evaluation's checkpoint is already on disk, marked)
            self.checkpoint()
        raise Interrupted(self.signals.signum, self.t, abandoned_eval=abandoned_eval is not None)

    def close(self) -> None:
        """Close the progress bar, the loggers and the environments (idempotent)."""
        if self.bar is not None:
            self.bar.close()
            self.bar = None
        for s in self.seats:
            if s.logger is not None:
                s.logger.close()
                s.logger = None
            if s.env is not None:
                s.env.close()
                s.eval_env.close()
                s.env = s.eval_env = None

    def summary(self, t_end: float) -> dict:
        """What :func:`train` returns (and, unless quiet, the last line printed)."""
        seats, h0 = self.seats, self.seats[0].h
        wall = t_end - self.t_start
        learn_wall = t_end - self.t_learn0 if self.t_learn0 is not None else 0.0
        summary = {
            "run_dir": str(self.shown_dir),
            "steps": h0.t,
            "last_eval_return": h0.last_eval,
            "episodes": h0.episodes,
            "wall_s": wall,
            "compiles": self.learner.trace_count,
            # steady state after warm-up: from the end of the first (compiling) update on
            "first_update_s": self.first_update_s,
            "learning_wall_s": learn_wall,
            "learning_steps": h0.t - self.t_learn_steps0,
            "update_share": self.t_update / learn_wall if learn_wall > 0 else float("nan"),
        }
        if self.S > 1:
            summary.update(
                seeds=[s.cfg.seed for s in seats],
                run_dirs=[str(s.run_dir) for s in seats],
                last_eval_returns=[s.h.last_eval for s in seats],
            )
        if not self.quiet:
            evals = "/".join(f"{s.h.last_eval:.1f}" for s in seats)
            print(
                f"done: {h0.t} steps, last evaluation return {evals}, {wall:.0f} s, run dir {summary['run_dir']}",
                file=sys.stderr,
            )
        return summary

    # --- small pieces -----------------------------------------------------------------------------
    def _note_wall(self) -> None:
        """Each seat's training wall time, summed over the processes that trained it (``wall_s``)."""
        now = time.perf_counter() - self.t_start
        for s, w0 in zip(self.seats, self.wall0):
            s.h.wall_s = w0 + now

    def _check_update(self, where: str) -> None:
        """Stop on the last update's ``ok`` flag: a non-finite metric or parameter, named."""
        m = self.last_m
        if m is None or bool(np.all(m["ok"])):
            return
        m = jax.device_get(m)
        bad = [i for i in range(self.S) if not bool(np.reshape(m["ok"], -1)[i])]
        i = bad[0]
        mi = m if self.S == 1 else {k: v[i] for k, v in m.items()}
        who = "" if self.S == 1 else f" of seed {self.seats[i].cfg.seed}"
        raise NonFiniteError(
            f"A non-finite value appeared in {where}{who}: "
            f"{_nonfinite_report(mi, self.seat_state(i))}. The run stopped; no non-finite "
            "checkpoint was written and the last good one remains. Lower the learning rates or "
            "check the environment's rewards."
        )

    def _env_failed(self, e: _EnvRaised, s: _Seat, t: int, during: str, with_env: bool):
        """Checkpoint the last good state, then stop with the environment's own exit status."""
        try:
            self.checkpoint(with_env)
            kept = f"a checkpoint of the last good state (step {self.t}) was written"
        except (NonFiniteError, CheckpointError) as ce:
            kept = f"no checkpoint could be written ({ce}); the last good one on disk remains"
        who = "" if self.S == 1 else f" (seed {s.cfg.seed})"
        what = (
            f"{during} {t + 1}: {e.call}() returned {e.returned}"
            if e.returned
            else f"raised {type(e.error).__name__} in {e.call}() {during} {t + 1}: {e.error}"
        )
        raise EnvFailure(
            f"The environment {self.cfg.env}{who} {what}. The run stopped and {kept}. Fix the environment "
            f"(`maxentdp check-env {self.cfg.env}` tests it), then continue with `maxentdp train "
            f"--resume {self.shown_dir}`."
        ) from None


def append_wall(run_dir: Path, step: int, wall_s: float) -> None:
    """One ``step,wall_s`` row of ``wall.csv`` per evaluation: the training wall time so far (summed over
    resumes), kept out of ``metrics.csv`` so that a seed reproduces that file byte for byte."""
    path = Path(run_dir) / WALL_FILE
    new = not path.exists() or path.stat().st_size == 0
    with open(path, "a") as f:
        f.write(("step,wall_s\n" if new else "") + f"{int(step)},{wall_s:.3f}\n")


def _video():
    from . import video

    return video


def _tracking():
    from . import tracking

    return tracking


def _video_due(cfg: Config, t: int) -> bool:
    return bool(cfg.video_every) and _video().due(t, cfg.steps, cfg.eval_every, cfg.video_every)


def _has_eval_row(run_dir: Path, step: int) -> bool:
    """Whether ``metrics.csv`` holds an evaluation row of ``step``."""
    try:
        with open(Path(run_dir) / rundir.METRICS_FILE, newline="") as f:
            return any(r.get("step") == str(step) and r.get(EVAL_COLUMNS[0]) for r in csv.DictReader(f))
    except OSError:
        return False


def _main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def evaluate_run(
    run_dir: Path, episodes: int | None = None, candidates: int | None = None, video: Path | None = None
) -> dict:
    """Evaluate the newest valid checkpoint of a run with the paper's protocol; ``video``: also render the
    episodes to this MP4 file (the returns are the same)."""
    cfg = read_run_config(run_dir, "eval")
    if candidates is not None:
        cfg = dataclasses.replace(cfg, eval_candidates=candidates)
    validate(cfg)
    cfg = cfg.resolved()
    if video is not None:
        video = _video().check_output(video)
    env = envs.make_env(cfg.env) if video is None else _video().make_render_env(cfg.env)
    obs_dim, act_dim = envs.env_dims(env)
    agent = Learner(cfg, obs_dim, act_dim)
    target = agent.init(jax.random.PRNGKey(cfg.seed))
    root = Path(run_dir) / rundir.CHECKPOINTS_DIR
    if not ckpt.list_checkpoints(root):
        env.close()
        raise CheckpointError(
            f"{run_dir} has no checkpoint yet: the run stopped (or is still running) before its "
            f"first save, which comes after --checkpoint-every={cfg.checkpoint_every} steps. "
            "Evaluate it once it has written one."
        )
    meta, state, _ = ckpt.load_latest(root, target, with_host=False)
    theirs, ours = meta.get("config") or {}, cfg.to_dict()
    foreign = [
        f"{k}: {ours[k]!r} in config.json, {theirs[k]!r} in the checkpoint"
        for k in ["seed", *structural_fields()]
        if k in theirs and theirs[k] != ours[k]
    ]
    if foreign:
        warnings.warn(
            f"The checkpoint of step {meta['step']} in {root} was not written by the run that config.json "
            f"describes ({'; '.join(foreign)}); another run wrote into this directory. The evaluation "
            "below is of that checkpoint.",
            stacklevel=2,
        )
    n = cfg.eval_episodes if episodes is None else episodes
    if n < 1:  # a run trained with --eval-episodes 0: evaluate the default number of episodes, and say so
        n = Config().eval_episodes
        warnings.warn(
            f"{run_dir} was trained with --eval-episodes 0 (no evaluations); evaluating {n} episodes instead. "
            "Pass --episodes N to choose.",
            stacklevel=2,
        )
    rec = None if video is None else _video().Recorder(None, f"step {meta['step']}  ", total=n)
    try:
        mean, std, length = evaluate(agent, state, env, n, cfg.seed, meta["step"], on_frame=rec)
    except _EnvRaised as e:
        what = (
            f"returned {e.returned} from {e.call}()" if e.returned else f"raised {type(e.error).__name__} in {e.call}()"
        )
        raise EnvFailure(
            f"The environment {cfg.env} {what} during the evaluation"
            + ("" if e.returned else f": {e.error}")
            + f". Fix the environment (`maxentdp check-env {cfg.env}` tests it)."
        ) from None
    finally:
        env.close()
    out = {
        "run_dir": str(run_dir),
        "step": meta["step"],
        "episodes": n,
        "return_mean": mean,
        "return_std": std,
        "length_mean": length,
    }
    if rec is not None:
        out["video"] = str(rec.write(video))
    return out

"""One seed's host side: its environments, replay buffer, host RNG and counters (:class:`Seat`), opened for a new
run (:func:`open_seat`) or restored from the run's newest checkpoint (:func:`resume_seat`, which refuses a
``config.json`` that contradicts the checkpoint), and one environment step stored (:func:`env_transition`,
:func:`store_transition`)."""

from __future__ import annotations

import dataclasses
import math
import sys
import warnings
from pathlib import Path

import numpy as np

from . import checkpoint as ckpt
from . import envs, rundir
from .config import RESUME_SAFE, Config
from .envs import checked_obs, env_call, obs_problem
from .errors import CheckpointMismatch, ConfigError, EnvError, NonFiniteError, RunDirError
from .logger import MetricsLogger
from .replay import ReplayBuffer
from .rundir import (
    default_run_dir,
    merge_resume_config,
    parse_seeds,
    read_run_config,
    saved_steps,
    seed_dir,
    seed_group,
)
from .video import make_render_env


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
class Seat:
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


def plan_new(cfg: Config, run_dir, seeds) -> tuple[list[Config], list[Path], Path | None]:
    """Configurations and run directories of a new run's seeds (one unless ``seeds``), and the parent of
    ``--seeds``."""
    if seeds is None:
        return [cfg], [Path(run_dir) if run_dir is not None else default_run_dir(cfg.env)], None
    seeds = parse_seeds(seeds)
    parent = Path(run_dir) if run_dir is not None else default_run_dir(cfg.env)
    return [dataclasses.replace(cfg, seed=s) for s in seeds], [seed_dir(parent, s) for s in seeds], parent


def plan_resume(run_dir, overrides: dict | None) -> tuple[list[Config], list[Path], Path | None]:
    """The same for a resumed run: each seed's saved configuration with the allowed ``overrides``."""
    run_dir = Path(run_dir)
    group = seed_group(run_dir)
    dirs = [seed_dir(run_dir, s) for s in group] if group else [run_dir]
    cfgs = [merge_resume_config(read_run_config(d), overrides or {}) for d in dirs]
    return cfgs, dirs, (run_dir if group else None)


def open_seat(given: Config, run_dir: Path) -> Seat:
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
    problem = obs_problem(obs, env.observation_space)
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
    eval_env = envs.make_env(cfg.env) if not cfg.video_every else make_render_env(cfg.env)
    return Seat(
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


def resume_seat(seat: Seat, state_template, quiet: bool):
    cfg = seat.cfg
    try:
        meta, state, arrays = ckpt.load_latest(seat.run_dir / rundir.CHECKPOINTS_DIR, state_template)
    except CheckpointMismatch as e:
        found = config_contradictions(seat.given, cfg, e.meta.config)
        raise _contradiction_error(seat.run_dir, e.meta.step, found or e.problems) from None
    found = config_contradictions(seat.given, cfg, meta.config)
    if found:
        raise _contradiction_error(seat.run_dir, meta.step, found)
    if cfg.steps < meta.host["t"]:
        raise ConfigError(
            f"--steps={cfg.steps} is below the step {meta.host['t']} the run already reached. "
            f"Pass a larger --steps to extend it (or leave --steps out to keep "
            f"{saved_steps(seat.run_dir)})."
        )
    seat.h = HostCounters.from_meta(meta.host)
    seat.rng.bit_generator.state = meta.rng
    seat.replay.load_state_arrays(arrays)
    seat.obs = arrays["obs"]
    if not envs.set_state(seat.env, meta.env, arrays):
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


def env_transition(s: Seat, action, t: int) -> tuple:
    """One environment step of one seed, checked, and the reset that follows an episode's end; changes
    nothing of the seed's host state, so that a failing environment leaves the state before the step."""
    next_obs, reward, term, trunc, _ = env_call(s.env, "step", action)
    next_obs = checked_obs(s.env, next_obs, "step")
    if not (np.all(np.isfinite(next_obs)) and math.isfinite(float(reward))):
        what = "observation" if not np.all(np.isfinite(next_obs)) else "reward"
        raise NonFiniteError(
            f"The environment returned a non-finite {what} at step {t + 1}. The run "
            "stopped before storing it; fix the environment (or wrap it to sanitise "
            "its outputs). The last good checkpoint remains."
        )
    reset_obs = checked_obs(s.env, env_call(s.env, "reset")[0], "reset") if term or trunc else None
    return next_obs, reward, term, trunc, reset_obs


def store_transition(s: Seat, action, transition: tuple, t: int) -> None:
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

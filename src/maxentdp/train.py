"""The only host loop: act, step, store, update, evaluate, log, checkpoint."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from . import __version__
from . import checkpoint as ckpt
from . import envs
from .agent import Agent, AgentState, make_agent
from .config import RESUME_SAFE, Config, structural_fields, validate
from .errors import ConfigError, NonFiniteError, RunDirError
from .logger import EVAL_COLUMNS, MetricsLogger
from .replay import ReplayBuffer, predicted_nbytes

RUN_MARKER = "config.json"
EXIT_INTERRUPTED = 130  # documented: a signal stopped the run after a checkpoint was written


class Interrupted(Exception):
    def __init__(self, signum: int, step: int):
        self.signum, self.step = signum, step
        super().__init__(f"stopped by signal {signum} at step {step}")


def git_commit() -> dict:
    here = Path(__file__).resolve().parent
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5)
        dirty = subprocess.run(["git", "status", "--porcelain"], cwd=here, capture_output=True, text=True, timeout=5)
        if sha.returncode == 0:
            return {"git_commit": sha.stdout.strip(), "git_dirty": bool(dirty.stdout.strip())}
    except (OSError, subprocess.SubprocessError):
        pass
    return {"git_commit": None, "git_dirty": None}


def default_run_dir(env_id: str) -> Path:
    return Path("runs") / f"{env_id.replace('/', '_')}-{time.strftime('%Y%m%d-%H%M%S')}"


# --------------------------------------------------------------------------------------------
# Run directories
# --------------------------------------------------------------------------------------------

def read_run_config(run_dir: Path) -> Config:
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunDirError(f"Run directory {run_dir} does not exist. Check the path, or start a new run with "
                          "`maxentdp train --run-dir <dir>` (without --resume).")
    path = run_dir / RUN_MARKER
    try:
        saved = json.loads(path.read_text())
        return Config.from_dict(saved["config"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise RunDirError(f"{run_dir} is not a maxentdp run directory ({path.name} is missing or unreadable: "
                          f"{type(e).__name__}). Point --resume at a directory written by `maxentdp train`.") from None


def saved_steps(run_dir: Path) -> int:
    return read_run_config(run_dir).steps


def merge_resume_config(saved: Config, overrides: dict) -> Config:
    """Apply the options given with --resume; refuse changes of anything but the safe ones."""
    diffs = {k: (getattr(saved, k), v) for k, v in overrides.items()
             if k != "preset" and getattr(saved, k) != v}
    refused = {k: d for k, d in diffs.items() if k not in RESUME_SAFE}
    if refused:
        lines = "; ".join(f"{k}: {a!r} -> {b!r}" for k, (a, b) in refused.items())
        kind = "structural " if any(k in structural_fields() for k in refused) else ""
        raise RunDirError(f"--resume cannot change {kind}settings of an existing run ({lines}). A resumed run "
                          f"continues the same experiment; only {', '.join(RESUME_SAFE)} may change. Start a new "
                          "run directory for a different configuration.")
    return dataclasses.replace(saved, **{k: v for k, (_, v) in diffs.items()})


def prepare_new_run_dir(run_dir: Path, overwrite: bool) -> None:
    """Refuse to write into an existing non-empty directory unless ``overwrite`` (which moves it aside)."""
    if run_dir.exists() and (not run_dir.is_dir() or any(run_dir.iterdir())):
        if not overwrite:
            raise RunDirError(f"Run directory {run_dir} already exists and is not empty. Continue it with "
                              f"`maxentdp train --resume {run_dir}`, choose another --run-dir, or pass --overwrite "
                              "to move the old one aside (it is renamed, not deleted).")
        backup = run_dir.with_name(f"{run_dir.name}.old-{time.strftime('%Y%m%d-%H%M%S')}")
        os.rename(run_dir, backup)
        print(f"moved the existing {run_dir} to {backup}", file=sys.stderr)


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


def evaluate(agent: Agent, state: AgentState, env, episodes: int, seed: int, step: int) -> tuple[float, float, float]:
    """SPEC §5: ``episodes`` episodes with best-of-C actions; fixed seeds so it never perturbs training."""
    key = jax.random.fold_in(jax.random.PRNGKey(seed + 7919), step)
    returns, lengths, i = [], [], 0
    for ep in range(episodes):
        obs, _ = env.reset(seed=int(1_000_003 * (seed + 1) + 1009 * (step // max(1, agent.cfg.eval_every)) + ep))
        done, ret, n = False, 0.0, 0
        while not done:
            a = np.asarray(agent.act_eval(state, jnp.asarray(obs, jnp.float32), jax.random.fold_in(key, i)))
            obs, r, term, trunc, _ = env.step(a)
            ret += float(r)
            n += 1
            i += 1
            done = term or trunc
        returns.append(ret)
        lengths.append(n)
    return float(np.mean(returns)), float(np.std(returns)), float(np.mean(lengths))


def train(cfg: Config, run_dir: Path | None = None, resume: bool = False, overrides: dict | None = None,
          overwrite: bool = False, progress: bool = True, quiet: bool = False, sync_timing: bool = False) -> dict:
    """Train (or resume) one run. Returns a summary dict. Everything is checked before any compilation.

    ``sync_timing`` waits for every update to finish before timing it (benchmarks only): the summary's
    ``update_share`` is then the exact share of wall time spent in updates after warm-up.
    """
    if resume:
        run_dir = Path(run_dir)
        cfg = merge_resume_config(read_run_config(run_dir), overrides or {})
    validate(cfg)
    given, cfg = cfg, cfg.resolved()
    env = envs.make_env(cfg.env)
    run_dir = Path(run_dir) if run_dir is not None else default_run_dir(cfg.env)
    if not resume:
        prepare_new_run_dir(run_dir, overwrite)
    obs_dim, act_dim = envs.env_dims(env)
    nbytes = predicted_nbytes(cfg.buffer_size, obs_dim, act_dim)
    if not quiet:
        print(f"maxentdp {__version__} | {cfg.env} | preset {cfg.preset} | seed {cfg.seed} | {cfg.steps} steps | "
              f"replay {cfg.buffer_size} transitions = {nbytes / 2**20:.1f} MiB | device {jax.devices()[0].platform} "
              f"| run dir {run_dir}", file=sys.stderr)

    agent = make_agent(cfg, obs_dim, act_dim)
    state = agent.init(jax.random.PRNGKey(cfg.seed))
    replay = ReplayBuffer(cfg.buffer_size, obs_dim, act_dim)
    rng = np.random.default_rng(cfg.seed)
    eval_env = envs.make_env(cfg.env)
    h = {"t": 0, "episodes": 0, "ep_return": 0.0, "ep_length": 0, "last_ep_return": float("nan"),
         "last_ep_length": float("nan"), "last_eval": float("nan"), "ucb_sum": 0.0, "qstd_sum": 0.0, "ucb_n": 0}
    obs, _ = env.reset(seed=cfg.seed)
    resume_step = None
    if resume:
        meta, state, arrays = ckpt.load_latest(run_dir / "checkpoints", state)
        if cfg.steps < meta["host"]["t"]:
            raise ConfigError(f"--steps={cfg.steps} is below the step {meta['host']['t']} the run already reached. "
                              f"Pass a larger --steps to extend it (or leave --steps out to keep "
                              f"{saved_steps(run_dir)}).")
        h.update(meta["host"])
        rng.bit_generator.state = meta["rng"]
        replay.load_state_arrays(arrays)
        obs = arrays["obs"]
        if not envs.set_state(env, meta["env"], arrays):
            warnings.warn(f"{cfg.env} does not support saving its state; the resumed run starts a new episode.")
            obs, _ = env.reset(seed=cfg.seed + h["t"])
            h["ep_return"], h["ep_length"] = 0.0, 0
        resume_step = h["t"]
        if not quiet:
            print(f"resumed from step {resume_step}" + (" (already complete: nothing to do; pass a larger --steps "
                  "to extend it)" if cfg.steps == resume_step else ""), file=sys.stderr)
    obs = np.asarray(obs, np.float32)

    run_dir.mkdir(parents=True, exist_ok=True)
    # Written only now, once a resumed checkpoint has loaded. "config" keeps the defaults that depend on
    # other fields unresolved (buffer_size follows --steps when a run is extended); "resolved" is what
    # this run uses.
    info = {"config": given.to_dict(), "resolved": cfg.to_dict(), "package_version": __version__, **git_commit(),
            "obs_dim": obs_dim, "act_dim": act_dim, "jax_version": jax.__version__}
    (run_dir / RUN_MARKER).write_text(json.dumps(info, indent=1))

    columns = agent.metric_names() + ["train/episode_return", "train/episode_length", "train/episodes"]
    if cfg.ucb_coef > 0:
        columns += ["explore/ucb_bonus", "explore/q_std"]
    logger = MetricsLogger(run_dir, columns + EVAL_COLUMNS, resume_step)

    def save_checkpoint():
        if not bool(agent.all_finite(state)):
            raise NonFiniteError(f"Refusing to write a non-finite checkpoint at step {h['t']} "
                                 f"({_nonfinite_report({}, state)}); the last good checkpoint remains.")
        env_meta, env_arrays = envs.get_state(env)
        arrays = {**replay.state_arrays(), **env_arrays, "obs": obs}
        ckpt.save(run_dir / "checkpoints", h["t"], state, arrays,
                  {"host": h, "rng": rng.bit_generator.state, "env": env_meta, "config": cfg.to_dict()},
                  cfg.keep_checkpoints)

    stop = {"signum": None}

    def on_signal(signum, frame):
        stop["signum"] = signum

    old_handlers = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)} \
        if _main_thread() else {}
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=cfg.steps, initial=h["t"], unit="step", dynamic_ncols=True, mininterval=1.0,
                   desc=cfg.env, file=sys.stderr)
    last_m = None
    t_update = 0.0
    t_learn0, t_learn_steps0, first_update_s = None, 0, float("nan")
    t_start = time.perf_counter()
    try:
        while h["t"] < cfg.steps:
            if stop["signum"] is not None:
                save_checkpoint()
                raise Interrupted(stop["signum"], h["t"])
            t = h["t"]
            if t < cfg.start_steps:
                action = rng.uniform(-1.0, 1.0, act_dim).astype(np.float32)
            else:
                state, a, ainfo = agent.act(state, jnp.asarray(obs))
                action, ainfo = jax.device_get((a, ainfo))
                if ainfo:
                    h["ucb_sum"] += float(ainfo["explore/ucb_bonus"])
                    h["qstd_sum"] += float(ainfo["explore/q_std"])
                    h["ucb_n"] += 1
            if last_m is not None and not bool(last_m["ok"]):
                raise NonFiniteError(f"A non-finite value appeared in the update of step {t}: "
                                     f"{_nonfinite_report(jax.device_get(last_m), state)}. The run stopped; no "
                                     "non-finite checkpoint was written and the last good one remains. Lower the "
                                     "learning rates or check the environment's rewards.")
            next_obs, reward, term, trunc, _ = env.step(action)
            next_obs = np.asarray(next_obs, np.float32)
            if not (np.all(np.isfinite(next_obs)) and math.isfinite(float(reward))):
                what = "observation" if not np.all(np.isfinite(next_obs)) else "reward"
                raise NonFiniteError(f"The environment returned a non-finite {what} at step {t + 1}. The run "
                                     "stopped before storing it; fix the environment (or wrap it to sanitise "
                                     "its outputs). The last good checkpoint remains.")
            replay.add(obs, action, reward, next_obs, term)
            h["ep_return"] += float(reward)
            h["ep_length"] += 1
            obs = next_obs
            if term or trunc:
                h["last_ep_return"], h["last_ep_length"] = h["ep_return"], h["ep_length"]
                h["episodes"] += 1
                h["ep_return"], h["ep_length"] = 0.0, 0
                obs = np.asarray(env.reset()[0], np.float32)
            h["t"] = t = t + 1

            for _ in range(cfg.updates_per_step if t >= cfg.start_steps else 0):
                batch = replay.sample(rng, cfg.batch_size)
                u0 = time.perf_counter()
                state, last_m = agent.update(state, batch)
                if sync_timing or t_learn0 is None:
                    jax.block_until_ready(last_m)
                u1 = time.perf_counter()
                if t_learn0 is None:  # steady state is timed from the end of the first (compiling) update
                    t_learn0, t_learn_steps0, first_update_s = u1, t, u1 - u0
                else:
                    t_update += u1 - u0

            if t % cfg.log_every == 0 or t == cfg.steps:
                row = {"train/episode_return": h["last_ep_return"], "train/episode_length": h["last_ep_length"],
                       "train/episodes": h["episodes"]}
                if last_m is not None:
                    row.update({k: v for k, v in jax.device_get(last_m).items() if k != "ok"})
                if cfg.ucb_coef > 0 and h["ucb_n"]:
                    row["explore/ucb_bonus"] = h["ucb_sum"] / h["ucb_n"]
                    row["explore/q_std"] = h["qstd_sum"] / h["ucb_n"]
                    h["ucb_sum"], h["qstd_sum"], h["ucb_n"] = 0.0, 0.0, 0
                logger.log(t, row)
                wall = time.perf_counter() - t_start
                logger.scalar_tb_only(t, "perf/update_share", t_update / max(wall, 1e-9))
                if bar is not None:
                    logger.scalar_tb_only(t, "perf/steps_per_sec", bar.format_dict.get("rate") or 0.0)

            if cfg.eval_episodes > 0 and (t % cfg.eval_every == 0 or t == cfg.steps):
                mean, std, length = evaluate(agent, state, eval_env, cfg.eval_episodes, cfg.seed, t)
                h["last_eval"] = mean
                logger.log(t, {"eval/return_mean": mean, "eval/return_std": std, "eval/length_mean": length})
                if bar is not None:
                    bar.set_postfix(eval=f"{mean:.1f}", refresh=False)

            if t % cfg.checkpoint_every == 0 or t == cfg.steps:
                save_checkpoint()
            if bar is not None:
                bar.update(1)
        if last_m is not None and not bool(last_m["ok"]):
            raise NonFiniteError(f"A non-finite value appeared in the last update: "
                                 f"{_nonfinite_report(jax.device_get(last_m), state)}.")
    finally:
        if bar is not None:
            bar.close()
        logger.close()
        for s, old in old_handlers.items():
            signal.signal(s, old)
        env.close()
        eval_env.close()
    t_end = time.perf_counter()
    wall = t_end - t_start
    learn_wall = t_end - t_learn0 if t_learn0 is not None else 0.0
    summary = {"run_dir": str(run_dir), "steps": h["t"], "last_eval_return": h["last_eval"],
               "episodes": h["episodes"], "wall_s": wall, "compiles": agent.trace_count,
               # steady state after warm-up: from the end of the first (compiling) update on
               "first_update_s": first_update_s, "learning_wall_s": learn_wall,
               "learning_steps": h["t"] - t_learn_steps0,
               "update_share": t_update / learn_wall if learn_wall > 0 else float("nan")}
    if not quiet:
        print(f"done: {h['t']} steps, last evaluation return {h['last_eval']:.1f}, {wall:.0f} s, run dir {run_dir}",
              file=sys.stderr)
    return summary


def _main_thread() -> bool:
    import threading
    return threading.current_thread() is threading.main_thread()


def evaluate_run(run_dir: Path, episodes: int | None = None, candidates: int | None = None) -> dict:
    """Evaluate the newest valid checkpoint of a run with the paper's protocol."""
    cfg = read_run_config(run_dir)
    if candidates is not None:
        cfg = dataclasses.replace(cfg, eval_candidates=candidates)
    validate(cfg)
    cfg = cfg.resolved()
    env = envs.make_env(cfg.env)
    obs_dim, act_dim = envs.env_dims(env)
    agent = make_agent(cfg, obs_dim, act_dim)
    target = agent.init(jax.random.PRNGKey(cfg.seed))
    meta, state, _ = ckpt.load_latest(Path(run_dir) / "checkpoints", target, with_host=False)
    n = cfg.eval_episodes if episodes is None else episodes
    mean, std, length = evaluate(agent, state, env, n, cfg.seed, meta["step"])
    env.close()
    return {"run_dir": str(run_dir), "step": meta["step"], "episodes": n, "return_mean": mean, "return_std": std,
            "length_mean": length}

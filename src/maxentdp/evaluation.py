"""The paper's evaluation protocol (docs/algorithm.md §10) and one way to load a trained run: :func:`load_trained`,
used by ``maxentdp eval`` (:func:`evaluate_run`) and by the Python API's ``maxentdp.load``."""

from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from . import checkpoint as ckpt
from . import envs, rundir
from .config import Config, structural_fields, validate
from .envs import EnvRaised, checked_obs, env_call
from .errors import CheckpointError, EnvFailure, RunDirError
from .learner import AgentState, Learner
from .video import Recorder, check_output, make_render_env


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
        obs, _ = env_call(env, "reset", seed=int(episode_seed))
        obs = checked_obs(env, obs, "reset")
        done, ret, n = False, 0.0, 0
        if on_frame is not None:
            on_frame(env, ep, ret, n)
        while not done:
            if should_stop is not None and should_stop():
                return None
            a = np.asarray(agent.act_eval(state, jnp.asarray(obs, jnp.float32), jax.random.fold_in(key, i)))
            obs, r, term, trunc, _ = env_call(env, "step", a)
            obs = checked_obs(env, obs, "step")
            ret += float(r)
            n += 1
            i += 1
            done = term or trunc
            if on_frame is not None:
                on_frame(env, ep, ret, n)
        returns.append(ret)
        lengths.append(n)
    return float(np.mean(returns)), float(np.std(returns)), float(np.mean(lengths))


@dataclasses.dataclass
class Trained:
    """A trained run, loaded: its resolved configuration, the learner, the state of its newest valid checkpoint
    and that checkpoint's ``meta.json``, and an environment of the task (the caller closes it)."""

    run_dir: Path
    cfg: Config
    agent: Learner
    state: AgentState
    meta: ckpt.CheckpointMeta
    env: object

    @property
    def step(self) -> int:
        return self.meta.step


def load_trained(run_dir, use: str = "load", candidates: int | None = None, render: bool = False) -> Trained:
    """The newest valid checkpoint of a run directory with what acting needs, for ``maxentdp eval`` (``use="eval"``)
    and ``maxentdp.load`` (``use="load"``; the word picks how an error names the command). ``candidates``
    overrides the run's ``--eval-candidates``; ``render`` makes the environment render frames (videos).

    Refuses the parent of a ``--seeds`` run (naming a seed directory to use instead) and a run without a
    checkpoint yet; warns when the checkpoint was written by another configuration than config.json's.
    """
    run_dir = Path(run_dir)
    group = rundir.seed_group(run_dir)
    if group:
        example = rundir.seed_dir(run_dir, group[0])
        how = f"maxentdp.load('{example}')" if use == "load" else f"maxentdp eval {example}"
        raise RunDirError(f"{run_dir} holds the seeds {group} of a --seeds run; use one of them, e.g. {how}.")
    cfg = rundir.read_run_config(run_dir, use)
    if candidates is not None:
        cfg = dataclasses.replace(cfg, eval_candidates=candidates)
    validate(cfg)
    cfg = cfg.resolved()
    root = run_dir / rundir.CHECKPOINTS_DIR
    if not ckpt.list_checkpoints(root):
        raise CheckpointError(
            f"{run_dir} has no checkpoint yet: the run stopped (or is still running) before its "
            f"first save, which comes after --checkpoint-every={cfg.checkpoint_every} steps. "
            f"{'Evaluate' if use == 'eval' else 'Load'} it once it has written one."
        )
    env = envs.make_env(cfg.env) if not render else make_render_env(cfg.env)
    try:
        obs_dim, act_dim = envs.env_dims(env)
        agent = Learner(cfg, obs_dim, act_dim)
        meta, state, _ = ckpt.load_latest(root, agent.init(jax.random.PRNGKey(cfg.seed)), with_host=False)
    except BaseException:
        env.close()
        raise
    theirs, ours = meta.config or {}, cfg.to_dict()
    foreign = [
        f"{k}: {ours[k]!r} in config.json, {theirs[k]!r} in the checkpoint"
        for k in ["seed", *structural_fields()]
        if k in theirs and theirs[k] != ours[k]
    ]
    if foreign:
        warnings.warn(
            f"The checkpoint of step {meta.step} in {root} was not written by the run that config.json "
            f"describes ({'; '.join(foreign)}); another run wrote into this directory. What follows uses "
            "that checkpoint.",
            stacklevel=3,
        )
    return Trained(run_dir, cfg, agent, state, meta, env)


def evaluate_run(
    run_dir: Path, episodes: int | None = None, candidates: int | None = None, video: Path | None = None
) -> dict:
    """Evaluate the newest valid checkpoint of a run with the paper's protocol; ``video``: also render the
    episodes to this MP4 file (the returns are the same)."""
    if video is not None:
        video = check_output(video)
    tr = load_trained(run_dir, "eval", candidates, render=video is not None)
    cfg, env = tr.cfg, tr.env
    n = cfg.eval_episodes if episodes is None else episodes
    if n < 1:  # a run trained with --eval-episodes 0: evaluate the default number of episodes, and say so
        n = Config().eval_episodes
        warnings.warn(
            f"{run_dir} was trained with --eval-episodes 0 (no evaluations); evaluating {n} episodes instead. "
            "Pass --episodes N to choose.",
            stacklevel=2,
        )
    rec = None if video is None else Recorder(None, f"step {tr.step}  ", total=n)
    try:
        mean, std, length = evaluate(tr.agent, tr.state, env, n, cfg.seed, tr.step, on_frame=rec)
    except EnvRaised as e:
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
        "step": tr.step,
        "episodes": n,
        "return_mean": mean,
        "return_std": std,
        "length_mean": length,
    }
    if rec is not None:
        out["video"] = str(rec.write(video))
    return out

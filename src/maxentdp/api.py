"""The Python API: train from a notebook and act with a trained policy outside the training loop.

``train(env=..., preset=..., steps=..., run_dir=...)`` takes the options of ``maxentdp train`` with
underscores (``auto_alpha=True``, ``eval_every=2000``) and checks them as the command line does;
``load(RUN_DIR)`` reads the newest valid checkpoint of a run and returns a :class:`Policy` whose
``act(obs)`` maps NumPy observations to NumPy actions in the environment's own action space.
"""

from __future__ import annotations

import dataclasses
import difflib
import typing
from pathlib import Path

import numpy as np

from .config import Config, check_policy_options, make_config
from .errors import ConfigError
from .options import WrongType, coerce, expected

_HINTS = typing.get_type_hints(Config)
_OPTIONS = {f.name for f in dataclasses.fields(Config)} - {"preset"}


def check_options(options: dict) -> dict:
    """Options of ``maxentdp train`` given as Python values -> Config fields, through ``options.coerce`` (the
    one path every option value takes); unknown names and values of the wrong type are refused with one
    paragraph (the values themselves by :func:`config.validate`)."""
    out = {}
    for name, v in options.items():
        if name not in _OPTIONS:
            close = difflib.get_close_matches(name, sorted(_OPTIONS), n=1)
            hint = f" Did you mean {close[0]!r}?" if close else ""
            raise ConfigError(
                f"Unknown option {name!r}.{hint} The options are those of `maxentdp train --help`, "
                "written with underscores (e.g. auto_alpha=True, eval_every=2000)."
            )
        try:
            out[name] = coerce(_HINTS[name], v)
        except WrongType as e:
            opt = f"--{name.replace('_', '-')}"
            raise ConfigError(
                f"Invalid {name}={v!r} ({opt}): expected {expected(e.kind)}{' or None' if e.nullable else ''}."
            ) from None
    return out


def _check_path(name: str, value) -> None:
    """Refuse a run-directory argument that is not a path (``run_dir=5``) with one paragraph."""
    import os

    if value is not None and not isinstance(value, (str, os.PathLike)):
        raise ConfigError(
            f"Invalid {name}={value!r}: expected the path of a run directory, as a str or pathlib.Path "
            f"(got {type(value).__name__})."
        )


def _trainer():
    """The module :mod:`maxentdp.trainer`, imported on first use (it imports JAX)."""
    from . import trainer

    return trainer


def configure(env: str | None = None, *, preset: str | None = None, config=None, seeds=None, **options) -> Config:
    """The configuration :func:`train` would start a new run with, checked as it checks it (nothing is written and
    JAX is not imported): ``preset`` (default ``paper``, or the configuration file's), the options of the file
    ``config`` under those given here, and ``seeds`` (a file's ``seed`` gives way to them)."""
    _check_path("config", config)
    if seeds is not None:
        from .rundir import parse_seeds

        parse_seeds(seeds)
    if env is not None:
        options["env"] = env
    cfg = _configure(check_options(options), preset, config, seeds)
    from .config import validate

    validate(cfg)
    return cfg


def _configure(given: dict, preset, config, seeds, cli: bool = False) -> Config:
    """A new run's configuration from the options given explicitly (``given``, already through
    :func:`check_options`), the preset and the ``--config`` file; options only another policy reads are refused."""
    if seeds is not None and "seed" in given:
        raise ConfigError(
            "Give either --seed (one run) or --seeds (several at once), not both."
            if cli
            else "Give either seed (one run) or seeds (several at once), not both."
        )
    file_options = {}
    if config is not None:
        from .experiments import read_config_file

        file_options = read_config_file(config)
        if seeds is not None:
            file_options.pop("seed", None)
    file_preset = file_options.pop("preset", "paper")
    preset = preset or file_preset
    cfg = make_config(preset, **{**file_options, **given})
    check_policy_options(given, cfg.algo, preset)
    return cfg


def train(
    env: str | None = None,
    *,
    preset: str | None = None,
    config=None,
    run_dir=None,
    resume=None,
    overwrite: bool = False,
    seeds=None,
    progress: bool = True,
    quiet: bool = False,
    _spelling: str = "python",
    **options,
) -> dict:
    """Train a run as ``maxentdp train`` does (the command line calls this function) and return its summary.

    ``env``, ``preset`` (default ``paper``, or the configuration file's), ``config`` (the path of a
    ``--config`` file: its options, under those given here), ``run_dir``, ``overwrite``, ``seeds`` and every
    other option of the command line (underscored: ``steps=10000``, ``auto_alpha=True``) mean what they mean
    there; ``resume=RUN_DIR`` continues a run (only the options ``--resume`` allows may then be given). The
    result holds ``run_dir`` (pass it to :func:`load`), ``steps`` and ``last_eval_return`` (and, with
    ``seeds``, ``run_dirs`` and ``last_eval_returns``). Bad input raises :class:`maxentdp.errors.UserError` with
    the command line's message, before JAX is imported; a SIGINT/SIGTERM/SIGHUP writes a checkpoint, restores
    the caller's signal handlers and raises ``maxentdp.signals.Interrupted``, a ``KeyboardInterrupt``.
    """
    from . import rundir

    for name, v in (("run_dir", run_dir), ("resume", resume), ("config", config)):
        _check_path(name, v)
    if not isinstance(overwrite, (bool, np.bool_)):
        raise ConfigError(f"Invalid overwrite={overwrite!r}: expected True or False.")
    if seeds is not None:
        rundir.parse_seeds(seeds)  # a string such as "0,1" is refused, not read character by character
    if env is not None:
        options["env"] = env
    given = check_options(options)
    cli = _spelling == "cli"  # the command line calls this function: its messages name its flags
    if resume is not None:
        if run_dir is not None and str(run_dir) != str(resume):
            raise ConfigError(
                "Give the run directory once: `maxentdp train --resume RUN_DIR` (without --run-dir)."
                if cli
                else "Give the run directory once: train(resume=RUN_DIR) (without run_dir)."
            )
        if seeds is not None:
            raise ConfigError(
                "--seeds cannot be combined with --resume: a multi-seed directory resumes all its seeds "
                "(`maxentdp train --resume RUN_DIR`)."
                if cli
                else "seeds cannot be combined with resume: a multi-seed directory resumes all its seeds."
            )
        if config is not None or preset is not None:
            what = ("config", "preset")[config is None]
            what, drop = (f"--{what}", "--resume, and pass --run-dir") if cli else (what, "resume, and pass run_dir")
            raise ConfigError(
                f"{what} starts a new run; a resumed run keeps the configuration saved in its run directory. "
                f"Drop {what} (or drop {drop} for the new run)."
            )
        rundir.precheck_resume(resume, given)
        return _trainer().resume(Path(resume), overrides=given, progress=progress, quiet=quiet)
    cfg = _configure(given, preset, config, seeds, cli)
    rundir.precheck_new(cfg, run_dir, overwrite, seeds)
    return _trainer().train(
        cfg,
        run_dir=None if run_dir is None else Path(run_dir),
        overwrite=overwrite,
        progress=progress,
        quiet=quiet,
        seeds=seeds,
    )


class Policy:
    """A trained policy, loaded by :func:`load`: ``act(obs)`` outside the training loop.

    Attributes: ``run_dir``, ``step`` (of the checkpoint), ``config`` (the run's resolved
    :class:`~maxentdp.config.Config`), ``env_id``, ``observation_space`` and ``action_space`` (the
    environment's own, not rescaled).
    """

    def __init__(self, run_dir: Path, cfg: Config, agent, state, step: int, env, seed: int):
        import jax

        self.run_dir, self.config, self.step, self.env_id = Path(run_dir), cfg, int(step), cfg.env
        self._agent, self._state = agent, state
        self.observation_space = env.observation_space
        import gymnasium as gym

        rescale = env if isinstance(env, gym.wrappers.RescaleAction) else None
        # make_env rescales the action space to [-1, 1]^d with RescaleAction; the policy maps back through
        # the same wrapper's function, exactly as every training and evaluation step does.
        self._to_env = rescale.func if rescale is not None else (lambda a: a)
        self.action_space = rescale.env.action_space if rescale is not None else env.action_space
        self._key = jax.random.PRNGKey(seed)
        self._fns: dict = {}

    def __repr__(self) -> str:
        return (
            f"Policy({str(self.run_dir)!r}, step={self.step}, env={self.env_id!r}, algo={self.config.algo!r}, "
            f"obs={self.observation_space.shape}, action={self.action_space.shape})"
        )

    def _fn(self, candidates: int | None):
        """Jitted (state, obs (B, S), keys (B,)) -> actions (B, d) in [-1, 1] for ``candidates``."""
        if candidates not in self._fns:
            import functools

            import jax

            one = functools.partial(self._agent.policy_action, candidates=candidates)
            self._fns[candidates] = jax.jit(jax.vmap(one, in_axes=(None, 0, 0)))
        return self._fns[candidates]

    def act(self, obs, candidates: int | None = None) -> np.ndarray:
        """Actions for one observation (S,) -> (d,) or a batch (B, S) -> (B, d), NumPy in and out, in the
        environment's action space.

        ``candidates=None`` acts as evaluation does (``maxentdp eval``): MaxEntDP takes the best of the run's
        ``eval_candidates`` policy samples by min target Q, SAC its mean action. ``candidates=1`` draws one
        sample of the policy; ``candidates=C`` takes the best of C samples by min target Q (either algorithm).
        Every call draws fresh randomness from the policy's own key (``load(..., seed=...)``).
        """
        import jax
        import jax.numpy as jnp

        raw = np.asarray(obs)
        if raw.dtype.kind not in "biuf":  # complex, strings, objects: not silently cast
            raise ValueError(
                f"act() takes real-valued observations; got an array of dtype {raw.dtype}"
                + (" (the imaginary part would be dropped)" if raw.dtype.kind == "c" else "")
                + "."
            )
        if raw.dtype.kind == "f" and not np.all(np.isfinite(raw)):
            raise ValueError("act() got a non-finite observation (NaN or inf).")
        big = float(np.max(np.abs(raw))) if raw.size and raw.dtype.kind != "b" else 0.0
        if big > float(np.finfo(np.float32).max):
            raise ValueError(
                f"act() got an observation value of magnitude {big:.3g}, beyond the float32 range "
                f"({np.finfo(np.float32).max:.3g}) that the policy computes in."
            )
        x = raw.astype(np.float32)
        S = self._agent.obs_dim
        if x.ndim not in (1, 2) or x.shape[-1] != S:
            raise ValueError(
                f"act() takes one observation of shape ({S},) or a batch of shape (B, {S}) for "
                f"{self.env_id}; got shape {x.shape}."
            )
        if candidates is not None and (
            isinstance(candidates, bool) or not isinstance(candidates, (int, np.integer)) or candidates < 1
        ):
            raise ValueError(f"candidates must be a positive integer (1 = one policy sample), not {candidates!r}.")
        if not np.all(np.isfinite(x)):
            raise ValueError("act() got a non-finite observation (NaN or inf).")
        batch = x if x.ndim == 2 else x[None]
        self._key, k = jax.random.split(self._key)
        keys = jax.random.split(k, batch.shape[0])
        a = np.asarray(self._fn(None if candidates is None else int(candidates))(self._state, jnp.asarray(batch), keys))
        a = np.asarray(self._to_env(a), dtype=self.action_space.dtype)
        return a if x.ndim == 2 else a[0]


def load(run_dir, seed: int = 0) -> Policy:
    """The policy of the newest valid checkpoint of ``run_dir`` (a directory written by ``maxentdp train``).

    A missing, foreign or newer-format directory raises the command line's
    :class:`~maxentdp.errors.RunDirError` / :class:`~maxentdp.errors.CheckpointError`. ``seed`` fixes the
    randomness of :meth:`Policy.act`.
    """
    from .config import MAX_SEED

    _check_path("run_dir", run_dir)  # bad arguments are refused before JAX is imported
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)) or not 0 <= seed <= MAX_SEED:
        raise ConfigError(f"Invalid seed={seed!r}: expected an integer from 0 to {MAX_SEED} (it seeds Policy.act).")
    seed = int(seed)

    from .evaluation import load_trained

    tr = load_trained(run_dir, "load")
    try:
        return Policy(tr.run_dir, tr.cfg, tr.agent, tr.state, tr.step, tr.env, seed)
    finally:
        tr.env.close()

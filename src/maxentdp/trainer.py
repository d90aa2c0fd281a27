"""The only host loop, for one seed or several: :func:`train` starts a run, :func:`resume` continues one.

Both build a :class:`Trainer`, whose steps are named: :meth:`~Trainer.collect` (act, step the environment,
store), :meth:`~Trainer.learn` (updates), :meth:`~Trainer.log`, :meth:`~Trainer.evaluate` and
:meth:`~Trainer.checkpoint`. Each seed's host side (environments, replay, counters) is a :class:`seat.Seat`;
signals are :mod:`signals`'s, the evaluation protocol :mod:`evaluation`'s, the metric names
:mod:`metric_names`'s, and every run-directory file is named and written through :mod:`rundir`.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from . import checkpoint as ckpt
from . import envs, rundir, video
from ._version import __version__
from .config import Config, reference_temperature, validate
from .envs import EnvRaised
from .errors import CheckpointError, EnvFailure, NonFiniteError, RunDirError
from .evaluation import evaluate
from .learner import AgentState, Learner
from .logger import MetricsLogger
from .metric_names import ALPHA, ENTROPY, EVAL_COLUMNS, HOST_COLUMNS, Q_STD, TB_ONLY_METRICS, UCB_BONUS, metric_columns
from .provenance import provenance
from .replay import predicted_nbytes
from .seat import Seat, env_transition, open_seat, plan_new, plan_resume, resume_seat, store_transition
from .signals import Interrupted, StopSignals

#: Under --auto-alpha, a learned temperature below this fraction of its initial value draws one notice per seed
#: and process: autotuning is removing the entropy term rather than settling (docs/algorithm.md §7).
ALPHA_COLLAPSE = 1e-3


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


def _stack(states):
    return states[0] if len(states) == 1 else jax.tree_util.tree_map(lambda *x: jnp.stack(x), *states)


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
    cfgs, dirs, parent = plan_new(cfg, run_dir, seeds)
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
    cfgs, dirs, parent = plan_resume(run_dir, overrides)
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
        self.seats: list[Seat] = []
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
            self.seats.append(open_seat(c, d))
        locks += rundir.lock_run_dirs(resuming, overwrite, parent, dirs)  # a directory another process writes: refused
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
            states = [resume_seat(s, st, quiet) for s, st in zip(seats, states)]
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
                parent / rundir.SEEDS_FILE,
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
            manifest = rundir.RunManifest(
                s.given.to_dict(), s.cfg.to_dict(), __version__, self.obs_dim, self.act_dim, jax.__version__, made_with
            )
            rundir.write_manifest(s.run_dir, manifest)
            info = manifest.to_json()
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
                    and not rundir.has_eval_row(seats[0].run_dir, self.t)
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
                    s.h.ucb_sum += float(np.reshape(ainfo[UCB_BONUS], -1)[i])
                    s.h.qstd_sum += float(np.reshape(ainfo[Q_STD], -1)[i])
                    s.h.ucb_n += 1
        self._check_update(f"the update of step {t}")
        stepped = []
        for s, action in zip(seats, actions):
            try:
                stepped.append(env_transition(s, action, t))
            except EnvRaised as e:
                self.state = before[0]
                for s_, rng_state, h in zip(seats, before[1], before[2]):
                    s_.rng.bit_generator.state = rng_state
                    s_.h = h
                self._env_failed(e, s, t, "at step", with_env=False)
        for s, action, tr in zip(seats, actions, stepped):
            store_transition(s, action, tr, t)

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
            row = dict(zip(HOST_COLUMNS, (h.last_ep_return, h.last_ep_length, h.episodes)))
            if m is not None:
                row.update({k: (v if self.S == 1 else v[i]) for k, v in m.items() if k != "ok"})
            if self.cfg.ucb_coef > 0 and h.ucb_n:
                row[UCB_BONUS], row[Q_STD] = h.ucb_sum / h.ucb_n, h.qstd_sum / h.ucb_n
                h.ucb_sum, h.qstd_sum, h.ucb_n = 0.0, 0.0, 0
            s.logger.log(t, row)
            self._check_alpha(s, t, row)
            wall = time.perf_counter() - self.t_start
            s.logger.scalar_tb_only(t, TB_ONLY_METRICS[1], self.t_update / max(wall, 1e-9))
            if self.bar is not None:
                s.logger.scalar_tb_only(t, TB_ONLY_METRICS[0], self.bar.format_dict.get("rate") or 0.0)

    def _check_alpha(self, s: Seat, t: int, row: dict) -> None:
        """Under --auto-alpha, tell the user once when the temperature has collapsed (``ALPHA_COLLAPSE``)."""
        alpha = row.get(ALPHA)
        if not self.cfg.auto_alpha or s.alpha_noticed or alpha is None or self.quiet:
            return
        if float(alpha) >= ALPHA_COLLAPSE * self.cfg.temperature:
            return
        s.alpha_noticed = True
        entropy = row.get(ENTROPY)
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
            rec = video.Recorder([0], f"step {t}  ") if _video_due(cfg, t) else None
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
            except EnvRaised as e:
                for s_ in seats:
                    s_.h.eval_pending = t
                self._env_failed(e, s, t - 1, "during the evaluation after step", with_env=True)
            if results[-1] is None:
                self.stop(abandoned_eval=t)
        for s, rec, (mean, std, length) in zip(seats, recs, results):
            s.h.last_eval = mean
            s.logger.log(t, dict(zip(EVAL_COLUMNS, (mean, std, length))))
            if rec is not None:
                s.logger.video(t, rec.write(video.video_path(s.run_dir, t)))
        self._note_wall()
        for s in seats:
            rundir.append_wall(s.run_dir, t, s.h.wall_s)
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
            meta = ckpt.CheckpointMeta(s.h.t, s.h.to_meta(), s.rng.bit_generator.state, env_meta, s.cfg.to_dict())
            ckpt.save(s.run_dir / rundir.CHECKPOINTS_DIR, meta, st, arrays, self.cfg.keep_checkpoints)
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

    def _env_failed(self, e: EnvRaised, s: Seat, t: int, during: str, with_env: bool):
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


def _tracking():
    from . import tracking

    return tracking


def _video_due(cfg: Config, t: int) -> bool:
    return bool(cfg.video_every) and video.due(t, cfg.steps, cfg.eval_every, cfg.video_every)

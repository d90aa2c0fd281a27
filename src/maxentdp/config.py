"""Typed, documented configuration and presets.

Every field of :class:`Config` is one command-line option (``--field-name``) whose help text is
the field's ``help`` metadata.  ``paper`` is the MaxEntDP paper's configuration exactly (the
equations and defaults of ``docs/algorithm.md``); ``lite`` and ``fast`` are measured cheaper
configurations (see ``benchmarks/RESULTS.md``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Optional

from . import paper
from .errors import ConfigError
from .policies import POLICIES


def _f(default, help: str, structural: bool = False, **kw):
    return field(default=default, metadata={"help": help, "structural": structural, **kw})


# Temperatures found by the MaxEntDP authors (Dong et al. 2025; the seed's "Vanilla" rows;
# docs/algorithm.md §7), keyed by the environment name without its version suffix; in data/paper.toml.
PAPER_TEMPERATURES = paper.temperatures()
#: Used for any other environment when ``--temperature`` is not given.
DEFAULT_TEMPERATURE = 0.05


#: Largest ``--seed`` (seeds are 32-bit unsigned integers: NumPy, JAX and Gymnasium all take them).
MAX_SEED = 2**32 - 1

#: ``--matmul-precision`` values (``networks.matmul_precision`` says what each computes).
MATMUL_PRECISIONS = ("float32", "tensorfloat32", "bfloat16")


def env_base_name(env_id: str) -> str:
    """``"HalfCheetah-v5" -> "HalfCheetah"``."""
    return env_id.split("/")[-1].rsplit("-v", 1)[0]


def paper_temperature(env_id: str) -> Optional[float]:
    return PAPER_TEMPERATURES.get(env_base_name(env_id))


def reference_temperature(cfg: "Config") -> float:
    """What the metric ``temperature/alpha_ratio`` divides alpha by: the paper's temperature of
    ``cfg.env``, else the configured one."""
    t = paper_temperature(cfg.env)
    return float(t if t is not None else cfg.resolved_temperature)


@dataclass(frozen=True)
class Config:
    # --- run --------------------------------------------------------------------------------
    env: str = _f("HalfCheetah-v5", "Gymnasium environment id (any env with a Box action space).", True)
    seed: int = _f(0, "Random seed; fixes networks, replay sampling, exploration and environment resets.")
    steps: int = _f(1_000_000, "Total environment steps of the run (the paper uses 1e6).")
    start_steps: int = _f(10_000, "Uniformly random warm-up steps before learning starts.")
    algo: str = _f("maxentdp", "Algorithm: 'maxentdp' (diffusion policy) or 'sac' (tanh-Gaussian SAC baseline with "
                               "automatic temperature, the same critics, replay, RND and UCB).", True,
                   choices=tuple(POLICIES))
    # --- optimisation ---------------------------------------------------------------------------
    batch_size: int = _f(256, "Replay minibatch size of every update.")
    updates_per_step: int = _f(1, "Gradient updates per environment step after warm-up (update-to-data ratio; the paper uses 1).")
    buffer_size: Optional[int] = _f(None, "Replay capacity in transitions (default: --steps, as in the paper).")
    gamma: float = _f(0.99, "Discount factor.")
    tau: float = _f(0.005, "Polyak averaging rate of the target critics.")
    critic_lr: float = _f(3e-4, "Adam learning rate of the critics.")
    actor_lr: float = _f(3e-4, "Initial Adam learning rate of the noise network (cosine-decayed).")
    actor_lr_decay_steps: int = _f(2_000_000, "Updates over which the actor learning rate decays to 0 (cosine).")
    # --- temperature ----------------------------------------------------------------------------
    temperature: Optional[float] = _f(
        None, "Entropy temperature alpha (default: the paper's per-environment value, "
              f"{DEFAULT_TEMPERATURE} for other environments). Initial value when --auto-alpha is on.")
    entropy_backup: bool = _f(True, "Subtract alpha*log pi(a'|s') in the critic target (docs/algorithm.md §4).",
                              True)
    auto_alpha: bool = _f(False, "Learn the temperature SAC-style to reach --target-entropy (seed Eq. 8).", True)
    target_entropy: Optional[float] = _f(None, "Target entropy of --auto-alpha (default: -dim(A)).")
    alpha_lr: float = _f(3e-4, "Adam learning rate of log alpha under --auto-alpha.")
    # --- diffusion policy -----------------------------------------------------------------------
    diffusion_steps: int = _f(20, "T: DDPM sampling steps of the policy.", True)
    qne_candidates: int = _f(500, "K: candidate actions of Q-weighted noise estimation (docs/algorithm.md §5).")
    actor_target: str = _f("qne", "Noise target of the actor loss: qne (the paper), qsm or idem.", True,
                           choices=("qne", "qsm", "idem"))
    logprob_samples: int = _f(50, "N: noise samples per grid step of the log-probability estimate "
                                  "(docs/algorithm.md §6).")
    logprob_steps: int = _f(20, "Grid steps of the log-probability estimate (the paper uses 20; "
                                "docs/algorithm.md §6).")
    logprob_rule: str = _f("paper", "Quadrature of Eq. 7: 'paper' (each interval at one end, the seed's rule) or "
                                    "'midpoint' (midpoints of an even log-SNR grid; far less biased).",
                           choices=("paper", "midpoint"))
    actor_hidden: tuple = _f((256, 256), "Hidden sizes of the noise-prediction MLP.", True)
    time_hidden: tuple = _f((128, 128), "Hidden sizes of the time-embedding MLP.", True)
    fourier_features: int = _f(64, "Outputs of the learnable Fourier time features (cos and sin halves).", True)
    # --- critics --------------------------------------------------------------------------------
    critics: int = _f(2, "Number of critics in the ensemble (2 = clipped double Q).", True)
    critic_hidden: tuple = _f((256, 256), "Hidden sizes of each critic MLP.", True)
    critic_subset: int = _f(2, "The critic target and QNE weights use the min over a random subset of this many "
                               "critics (REDQ rule; with 2 critics it is the paper's min of two).")
    # --- RND ------------------------------------------------------------------------------------
    rnd: bool = _f(False, "Add a Random Network Distillation intrinsic reward (Burda et al. 2018).", True)
    rnd_coef: float = _f(0.1, "Coefficient of the normalised RND bonus added to the reward.")
    rnd_embed: int = _f(128, "Output size of the RND target and predictor networks.", True)
    rnd_hidden: tuple = _f((256, 256), "Hidden sizes of the RND networks.", True)
    rnd_lr: float = _f(3e-4, "Adam learning rate of the RND predictor.")
    rnd_norm: str = _f("std", "Bonus normalisation: 'std' (divide by its running std, Burda et al.) or 'none'.",
                       choices=("std", "none"))
    # --- UCB ------------------------------------------------------------------------------------
    ucb_coef: float = _f(0.0, "lambda: act by argmax mean + lambda*std over the critic ensemble (0 = off).")
    ucb_candidates: int = _f(10, "Policy samples scored by the UCB rule when --ucb-coef > 0.")
    # --- arithmetic ------------------------------------------------------------------------------
    matmul_precision: str = _f(
        "float32", "Matrix products of every network: 'float32' (the paper's arithmetic, also on GPUs, where JAX "
                   "would otherwise use TF32), 'tensorfloat32' (TF32 on GPUs that have it; a CPU computes float32) or "
                   "'bfloat16' (operands rounded to bfloat16, float32 accumulation; faster on CPUs with AMX/AVX512-BF16 "
                   "and on GPUs, but QNE's softmax(Q/alpha) amplifies the rounding, see benchmarks/RESULTS.md).",
        choices=MATMUL_PRECISIONS)
    # --- evaluation, logging, checkpoints -------------------------------------------------------
    eval_every: int = _f(10_000, "Evaluate every this many environment steps (and at the end).")
    eval_episodes: int = _f(10, "Episodes per evaluation.")
    eval_candidates: int = _f(10, "Evaluation samples this many actions and takes the best by min target Q (1 = plain sample).")
    log_every: int = _f(1_000, "Write training metrics every this many steps.")
    checkpoint_every: int = _f(10_000, "Write a checkpoint every this many steps (and at the end).")
    keep_checkpoints: int = _f(2, "Number of most recent checkpoints kept.")
    preset: str = _f("paper", "Preset the other values start from: 'paper' (the paper exactly), 'lite' (the paper's "
                              "algorithm and networks with cheaper estimators, for MuJoCo on a CPU) or 'fast' (tiny, "
                              "for toy tasks and tests).", choices=("paper", "lite", "fast"))
    # --- videos and Weights & Biases (never change what is trained or measured) ---------------------
    video_every: int = _f(0, "Record the first episode of every this many evaluations (and of the last one) to "
                             "RUN_DIR/videos/step_XXXXXXXXX.mp4 (0 = off; needs off-screen OpenGL: EGL or OSMesa).")
    wandb: bool = _f(False, "Mirror the configuration, every metric and the videos to Weights & Biases "
                            "(pip install 'maxentdp[wandb]'; WANDB_MODE=offline keeps it on this machine).")
    wandb_project: str = _f("maxentdp", "W&B project of --wandb.")
    wandb_group: Optional[str] = _f(None, "W&B group of --wandb (a sweep passes its experiment's name; a --seeds "
                                          "run its run directory's name).")

    # ------------------------------------------------------------------------------------------
    @property
    def resolved_temperature(self) -> float:
        if self.temperature is not None:
            return float(self.temperature)
        t = paper_temperature(self.env)
        return DEFAULT_TEMPERATURE if t is None else t

    @property
    def resolved_buffer_size(self) -> int:
        return int(self.buffer_size if self.buffer_size is not None else self.steps)

    def resolved(self) -> "Config":
        """Fill the defaults that depend on other fields (temperature, buffer size)."""
        return dataclasses.replace(self, temperature=self.resolved_temperature,
                                   buffer_size=self.resolved_buffer_size,
                                   auto_alpha=self.auto_alpha or self.algo == "sac")

    def to_dict(self) -> dict:
        return {f.name: (list(v) if isinstance(v := getattr(self, f.name), tuple) else v)
                for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, d: dict) -> "Config":
        names = {f.name: f for f in dataclasses.fields(cls)}
        unknown = set(d) - set(names)
        if unknown:
            raise ConfigError(f"Unknown configuration keys {sorted(unknown)}. The run was written by an "
                              "incompatible maxentdp version; train it with that version.")
        kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()}
        return cls(**kw)


# Changes from the paper configuration, measured on InvertedPendulum-v5 (benchmarks/RESULTS.md).
PRESETS = {
    "paper": {},
    # The paper's algorithm, networks, batch and update ratio with the cheaper estimators that the
    # fidelity table of benchmarks/RESULTS.md ("lite") says lose least for their cost (measured on a
    # trained Hopper-v5 policy; the update is ~12x cheaper than paper's on HalfCheetah-v5); for 1e5-step
    # MuJoCo runs on a CPU. Warm-up 5k steps (of a 1e5 budget) and evaluation/checkpoints every 5k.
    "lite": dict(
        start_steps=5_000,
        qne_candidates=32,
        logprob_samples=2,
        logprob_steps=10,
        logprob_rule="midpoint",
        eval_every=5_000,
        checkpoint_every=5_000,
    ),
    "fast": dict(
        updates_per_step=2,
        start_steps=1_000,
        batch_size=128,
        qne_candidates=32,
        logprob_samples=4,
        logprob_steps=10,
        eval_every=2_000,
        eval_episodes=5,
        checkpoint_every=2_000,
        log_every=500,
    ),
}


def make_config(preset: str = "paper", **overrides) -> Config:
    if preset not in PRESETS:
        raise ConfigError(f"Unknown preset {preset!r}. Choose one of {sorted(PRESETS)}.")
    return Config(**{**PRESETS[preset], "preset": preset, **overrides})


def structural_fields() -> list[str]:
    return [f.name for f in dataclasses.fields(Config) if f.metadata.get("structural")]


#: Fields a resumed run may change.
RESUME_SAFE = ("steps", "eval_every", "eval_episodes", "log_every", "checkpoint_every", "keep_checkpoints",
               "eval_candidates", "video_every", "wandb", "wandb_project", "wandb_group")


def validate(cfg: Config) -> None:
    """Reject nonsensical values with one clear message each (before any compilation)."""

    def bad(name, why, fix):
        err = ConfigError(f"Invalid --{name.replace('_', '-')}={getattr(cfg, name)!r}: {why}. {fix}")
        err.field = name
        raise err

    if isinstance(cfg.seed, bool) or not isinstance(cfg.seed, int) or not 0 <= cfg.seed <= MAX_SEED:
        bad("seed", f"a seed must be an integer from 0 to {MAX_SEED}", "For example --seed 0.")

    positive_ints = ["steps", "batch_size", "updates_per_step", "diffusion_steps", "qne_candidates", "logprob_samples",
                     "logprob_steps", "critics", "eval_every", "log_every", "checkpoint_every",
                     "keep_checkpoints", "eval_candidates", "ucb_candidates", "rnd_embed",
                     "fourier_features", "actor_lr_decay_steps", "critic_subset"]
    for n in positive_ints:
        v = getattr(cfg, n)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            bad(n, "it must be a positive integer", "Pass a whole number of at least 1.")
    if not isinstance(cfg.eval_episodes, int) or cfg.eval_episodes < 0:
        bad("eval_episodes", "it must be a non-negative integer", "Pass 0 to disable evaluation.")
    if isinstance(cfg.video_every, bool) or not isinstance(cfg.video_every, int) or cfg.video_every < 0:
        bad("video_every", "it must be a non-negative integer", "Pass 0 to record no videos.")
    if cfg.video_every > 0 and cfg.eval_episodes == 0:
        bad("video_every", "videos record evaluation episodes, and --eval-episodes=0 turns evaluation off",
            "Evaluate at least one episode, or leave --video-every out.")
    if not (isinstance(cfg.wandb_project, str) and cfg.wandb_project.strip()):
        bad("wandb_project", "it must be a non-empty name", "For example --wandb-project maxentdp.")
    if not isinstance(cfg.start_steps, int) or cfg.start_steps < 0:
        bad("start_steps", "it must be a non-negative integer", "Pass 0 to start learning at once.")
    if cfg.start_steps >= cfg.steps:
        bad("start_steps", f"the random warm-up is not shorter than the run (--steps={cfg.steps}), so nothing "
            "would be learned", "Lower --start-steps or raise --steps.")
    if cfg.start_steps < cfg.batch_size and cfg.start_steps > 0:
        bad("start_steps", f"it is smaller than --batch-size={cfg.batch_size}", "Warm up with at least one batch.")
    if cfg.buffer_size is not None and (not isinstance(cfg.buffer_size, int) or cfg.buffer_size < cfg.batch_size):
        bad("buffer_size", "it must be an integer of at least --batch-size", "Pass a larger capacity.")
    if cfg.fourier_features % 2:
        bad("fourier_features", "it must be even (cos and sin halves)", "Pass an even number.")
    for n in ["gamma"]:
        v = getattr(cfg, n)
        if not (0.0 <= v <= 1.0):
            bad(n, "it must lie in [0, 1]", "The paper uses 0.99.")
    if not (0.0 < cfg.tau <= 1.0):
        bad("tau", "it must lie in (0, 1]", "The paper uses 0.005.")
    for n in ["critic_lr", "actor_lr", "alpha_lr", "rnd_lr"]:
        v = getattr(cfg, n)
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            bad(n, "a learning rate must be a positive finite number", "The paper uses 3e-4.")
    t = cfg.temperature
    if t is not None and not (isinstance(t, (int, float)) and math.isfinite(t) and t > 0):
        bad("temperature", "the temperature must be a positive finite number", "For example 0.05.")
    te = cfg.target_entropy
    if te is not None and not (isinstance(te, (int, float)) and math.isfinite(te)):
        bad("target_entropy", "the target entropy must be a finite number", "Leave it out for -dim(A).")
    for n in ["rnd_coef", "ucb_coef"]:
        v = getattr(cfg, n)
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            bad(n, "an exploration coefficient must be a non-negative finite number", "Pass 0 to turn it off.")
    if cfg.critic_subset > cfg.critics:
        bad("critic_subset", f"it exceeds the ensemble size --critics={cfg.critics}",
            "Pass at most the number of critics.")
    for n in ["actor_hidden", "time_hidden", "critic_hidden", "rnd_hidden"]:
        v = getattr(cfg, n)
        if not (isinstance(v, tuple) and len(v) >= 1 and all(isinstance(x, int) and x > 0 for x in v)):
            bad(n, "hidden sizes must be a non-empty list of positive integers", "For example 256,256.")
    for f in dataclasses.fields(cfg):
        ch = f.metadata.get("choices")
        if ch and getattr(cfg, f.name) not in ch:
            bad(f.name, f"it must be one of {list(ch)}", "Pick one of those.")

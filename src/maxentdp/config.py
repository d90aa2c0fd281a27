"""Typed, documented configuration and presets, declared once.

Every field of :class:`Config` is one command-line option (``--field-name``) and declares, beside its
default, its help text, its ``--help`` group, the values it accepts (:class:`Bounds` or ``choices``),
whether it is structural (shapes the networks) and whether ``--resume`` may change it. From that come
:func:`validate`, :data:`RESUME_SAFE`, the command line's argument groups (``cli.add_config_options``) and
the README's options table (``docs_tables``); the few rules between options are :data:`RELATIONS`.
``paper`` is the MaxEntDP paper's configuration exactly (the equations and defaults of
``docs/algorithm.md``); ``lite`` and ``fast`` are measured cheaper configurations (see
``benchmarks/RESULTS.md``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Optional, Union

from . import paper
from .errors import ConfigError
from .policies import POLICIES

# Temperatures found by the MaxEntDP authors (Dong et al. 2025; the extension study's "Vanilla" rows;
# docs/algorithm.md §7), keyed by the environment name without its version suffix; in data/paper.toml.
PAPER_TEMPERATURES = paper.temperatures()
#: Used for any other environment when ``--temperature`` is not given.
DEFAULT_TEMPERATURE = 0.05


#: Largest ``--seed`` (seeds are 32-bit unsigned integers: NumPy, JAX and Gymnasium all take them).
MAX_SEED = 2**32 - 1

#: ``--matmul-precision`` values (``networks.matmul_precision`` says what each computes).
MATMUL_PRECISIONS = ("float32", "tensorfloat32", "bfloat16")


def algorithms() -> tuple:
    """The ``--algo`` choices: the keys of the policy registry ``policies.POLICIES``."""
    return tuple(POLICIES)


def env_base_name(env_id: str) -> str:
    """``"HalfCheetah-v5" -> "HalfCheetah"``."""
    return env_id.split("/")[-1].rsplit("-v", 1)[0]


def paper_temperature(env_id: str) -> Optional[float]:
    return PAPER_TEMPERATURES.get(env_base_name(env_id))


def reference_temperature(cfg: Config) -> float:
    """What the metric ``temperature/alpha_ratio`` divides alpha by: the paper's temperature of
    ``cfg.env``, else the configured one."""
    t = paper_temperature(cfg.env)
    return float(t if t is not None else cfg.resolved_temperature)


# Changes from the paper configuration, measured on InvertedPendulum-v5 (benchmarks/RESULTS.md).
PRESETS = {
    "paper": {},
    # The paper's algorithm, networks, batch and update ratio with the cheaper estimators that the
    # fidelity table of benchmarks/RESULTS.md ("lite") says lose least for their cost (measured on a
    # trained Hopper-v5 policy; the same section times its update against paper's); for 1e5-step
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
    # CrossQ's critics and optimiser (Bhatt et al. 2024, as Stable-Baselines-Jax ships them: 2 x 1024
    # batch-renormalised critics, no target networks, learning rates 1e-3, Adam beta1 0.5, policy delay 3)
    # with lite's estimators, warm-up and evaluation; measured in benchmarks/RESULTS.md ("crossq").
    "crossq": dict(
        critic_style="crossq",
        critic_hidden=(1024, 1024),
        critic_lr=1e-3,
        actor_lr=1e-3,
        alpha_lr=1e-3,
        critic_beta1=0.5,
        actor_beta1=0.5,
        policy_delay=3,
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


# ----------------------------------------------------------------------------------------------
# How an option is declared
# ----------------------------------------------------------------------------------------------

#: The ``--help`` groups, in the order ``maxentdp train --help`` and the README show them.
RUN, TEMPERATURE, DIFFUSION, CRITICS, RND, UCB, EVALUATION, TRACKING = GROUPS = (
    "run and optimisation",
    "temperature",
    "diffusion policy",
    "critics",
    "RND exploration",
    "UCB exploration",
    "evaluation, logging and checkpoints",
    "videos and Weights & Biases",
)


def _num(x) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


@dataclass(frozen=True)
class Bounds:
    """The values one option accepts. ``kind``: ``"int"`` (an integer, not a bool), ``"number"`` (a finite
    int or float), ``"ints"`` (a non-empty tuple of positive integers) or ``"name"`` (a non-blank string).
    Numbers lie between ``lo`` and ``hi`` (``None``: unbounded; ``*_open``: the end excluded); ``even``
    (the reason, e.g. "cos and sin halves") asks for an even integer. A refusal reads
    ``"{what} must be ..."`` followed by ``fix``."""

    kind: str
    lo: Optional[float] = None
    hi: Optional[float] = None
    lo_open: bool = False
    hi_open: bool = False
    even: Optional[str] = None
    what: str = "it"
    fix: str = ""

    def _typed(self, v) -> bool:
        if self.kind == "int":
            return isinstance(v, int) and not isinstance(v, bool)
        if self.kind == "number":
            return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        if self.kind == "ints":
            return (
                isinstance(v, tuple)
                and len(v) >= 1
                and all(isinstance(x, int) and not isinstance(x, bool) and x > 0 for x in v)
            )
        if self.kind == "name":
            return isinstance(v, str) and bool(v.strip())
        raise AssertionError(self.kind)

    def _in_range(self, v) -> bool:
        lo_ok = self.lo is None or (v > self.lo if self.lo_open else v >= self.lo)
        hi_ok = self.hi is None or (v < self.hi if self.hi_open else v <= self.hi)
        return lo_ok and hi_ok

    def problem(self, v) -> Optional[tuple[str, str]]:
        """``(why, fix)`` when ``v`` is not accepted, else None."""
        if not (self._typed(v) and (self.kind not in ("int", "number") or self._in_range(v))):
            return self.why(), self.fix
        if self.even and v % 2:
            return f"{self.what} must be even ({self.even})", "Pass an even number."
        return None

    def why(self) -> str:
        w, lo, hi = self.what, self.lo, self.hi
        if self.kind == "ints":
            return f"{w} must be a non-empty list of positive integers"
        if self.kind == "name":
            return f"{w} must be a non-empty name"
        if self.kind == "int":
            if hi is not None:
                return f"{w} must be an integer from {lo} to {hi}"
            return {1: f"{w} must be a positive integer", 0: f"{w} must be a non-negative integer"}.get(
                lo, f"{w} must be an integer of at least {lo}"
            )
        if lo is not None and hi is not None:
            return f"{w} must lie in {'(' if self.lo_open else '['}{_num(lo)}, {_num(hi)}{')' if self.hi_open else ']'}"
        if lo == 0 and hi is None:
            return f"{w} must be a {'positive' if self.lo_open else 'non-negative'} finite number"
        if lo is None and hi is None:
            return f"{w} must be a finite number"
        op, x = (">" if self.lo_open else "≥", lo) if lo is not None else ("<" if self.hi_open else "≤", hi)
        return f"{w} must be a finite number {op} {_num(x)}"

    def describe(self) -> str:
        """The accepted values in a few words (the README's options table)."""
        if self.kind == "ints":
            return "comma-separated integers ≥ 1"
        if self.kind == "name":
            return "non-empty text"
        noun = ("even " if self.even else "") + ("integer" if self.kind == "int" else "number")
        if self.lo is not None and self.hi is not None:
            return (
                f"{noun} in {'(' if self.lo_open else '['}{_num(self.lo)}, {_num(self.hi)}"
                f"{')' if self.hi_open else ']'}"
            )
        noun = noun if self.kind == "int" else f"finite {noun}"
        if self.lo is not None:
            return f"{noun} {'>' if self.lo_open else '≥'} {_num(self.lo)}"
        if self.hi is not None:
            return f"{noun} {'<' if self.hi_open else '≤'} {_num(self.hi)}"
        return noun


def integer(
    lo: int = 1, hi: Optional[int] = None, *, what: str = "it", fix: Optional[str] = None, even: Optional[str] = None
) -> Bounds:
    return Bounds(
        "int", lo, hi, even=even, what=what, fix=f"Pass a whole number of at least {lo}." if fix is None else fix
    )


def number(
    lo: Optional[float] = None,
    hi: Optional[float] = None,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
    what: str = "it",
    fix: str,
) -> Bounds:
    return Bounds("number", lo, hi, lo_open, hi_open, what=what, fix=fix)


POSITIVE = integer(1)
LEARNING_RATE = number(0, lo_open=True, what="a learning rate", fix="The paper uses 3e-4.")
EXPLORATION_COEF = number(0, what="an exploration coefficient", fix="Pass 0 to turn it off.")
HIDDEN_SIZES = Bounds("ints", what="hidden sizes", fix="For example 256,256.")

Choices = Union[tuple, Callable[[], tuple], None]


def _opt(
    default,
    help: str,
    group: str,
    bounds: Optional[Bounds] = None,
    *,
    choices: Choices = None,
    structural: bool = False,
    resume: bool = False,
):
    """One option: its default, ``--help`` text and group, accepted values (``bounds`` or ``choices``: a
    tuple, or a function returning one), whether it is structural and whether ``--resume`` may change it."""
    if group not in GROUPS:
        raise AssertionError(f"unknown option group {group!r}")
    return field(
        default=default,
        metadata={
            "help": help,
            "group": group,
            "bounds": bounds,
            "choices": choices,
            "structural": structural,
            "resume": resume,
        },
    )


@dataclass(frozen=True)
class Config:
    # --- run --------------------------------------------------------------------------------
    env: str = _opt(
        "HalfCheetah-v5", "Gymnasium environment id (any env with a Box action space).", RUN, structural=True
    )
    seed: int = _opt(
        0,
        "Random seed; fixes networks, replay sampling, exploration and environment resets.",
        RUN,
        integer(0, MAX_SEED, what="a seed", fix="For example --seed 0."),
    )
    steps: int = _opt(1_000_000, "Total environment steps of the run (the paper uses 1e6).", RUN, POSITIVE, resume=True)
    start_steps: int = _opt(
        10_000,
        "Uniformly random warm-up steps before learning starts.",
        RUN,
        integer(0, fix="Pass 0 to start learning at once."),
    )
    algo: str = _opt(
        "maxentdp",
        "Algorithm: 'maxentdp' (diffusion policy) or 'sac' (tanh-Gaussian SAC baseline "
        "with automatic temperature, the same critics, replay, RND and UCB).",
        RUN,
        choices=algorithms,
        structural=True,
    )
    # --- optimisation ---------------------------------------------------------------------------
    batch_size: int = _opt(256, "Replay minibatch size of every update.", RUN, POSITIVE)
    updates_per_step: int = _opt(
        1,
        "Gradient updates per environment step after warm-up (update-to-data ratio; the paper uses 1).",
        RUN,
        POSITIVE,
    )
    buffer_size: Optional[int] = _opt(
        None, "Replay capacity in transitions (default: --steps, as in the paper).", RUN
    )  # at least --batch-size: RELATIONS
    gamma: float = _opt(0.99, "Discount factor.", RUN, number(0, 1, fix="The paper uses 0.99."))
    tau: float = _opt(
        0.005,
        "Polyak averaging rate of the target critics.",
        RUN,
        number(0, 1, lo_open=True, fix="The paper uses 0.005."),
    )
    critic_lr: float = _opt(3e-4, "Adam learning rate of the critics.", CRITICS, LEARNING_RATE)
    actor_lr: float = _opt(
        3e-4, "Initial Adam learning rate of the noise network (cosine-decayed).", DIFFUSION, LEARNING_RATE
    )
    actor_beta1: float = _opt(
        0.9,
        "Adam's first-moment decay beta1 of the actor (CrossQ uses 0.5).",
        DIFFUSION,
        number(0, 1, hi_open=True, fix="Adam's default is 0.9."),
    )
    policy_delay: int = _opt(
        1,
        "Critic updates per actor and temperature update (Fujimoto et al. 2018; CrossQ uses 3; 1 = every update).",
        RUN,
        POSITIVE,
    )
    actor_lr_decay_steps: int = _opt(
        2_000_000, "Updates over which the actor learning rate decays to 0 (cosine).", DIFFUSION, POSITIVE
    )
    # --- temperature ----------------------------------------------------------------------------
    temperature: Optional[float] = _opt(
        None,
        "Entropy temperature alpha (default: the paper's per-environment value, "
        f"{DEFAULT_TEMPERATURE} for other environments). Initial value when --auto-alpha is on.",
        TEMPERATURE,
        number(0, lo_open=True, what="the temperature", fix="For example 0.05."),
    )
    entropy_backup: bool = _opt(
        True, "Subtract alpha*log pi(a'|s') in the critic target (docs/algorithm.md §4).", TEMPERATURE, structural=True
    )
    auto_alpha: bool = _opt(
        False,
        "Learn the temperature SAC-style to reach --target-entropy (docs/algorithm.md §7).",
        TEMPERATURE,
        structural=True,
    )
    target_entropy: Optional[float] = _opt(
        None,
        "Target entropy of --auto-alpha (default: -dim(A)).",
        TEMPERATURE,
        number(what="the target entropy", fix="Leave it out for -dim(A)."),
    )
    alpha_lr: float = _opt(3e-4, "Adam learning rate of log alpha under --auto-alpha.", TEMPERATURE, LEARNING_RATE)
    # --- diffusion policy -----------------------------------------------------------------------
    diffusion_steps: int = _opt(20, "T: DDPM sampling steps of the policy.", DIFFUSION, POSITIVE, structural=True)
    qne_candidates: int = _opt(
        500, "K: candidate actions of Q-weighted noise estimation (docs/algorithm.md §5).", DIFFUSION, POSITIVE
    )
    actor_target: str = _opt(
        "qne",
        "Noise target of the actor loss: qne (the paper), qsm or idem.",
        DIFFUSION,
        choices=("qne", "qsm", "idem"),
        structural=True,
    )
    logprob_samples: int = _opt(
        50,
        "N: noise samples per grid step of the log-probability estimate (docs/algorithm.md §6).",
        DIFFUSION,
        POSITIVE,
    )
    logprob_steps: int = _opt(
        20, "Grid steps of the log-probability estimate (the paper uses 20; docs/algorithm.md §6).", DIFFUSION, POSITIVE
    )
    logprob_rule: str = _opt(
        "paper",
        "Quadrature of the log-probability estimate: 'paper' (each interval at one end, Dong et al.'s rule) or "
        "'midpoint' (midpoints of an even log-SNR grid; far less biased); or 'exact' (with --sampler ddim: "
        "the change of variables through the deterministic sampler, docs/algorithm.md §6b).",
        DIFFUSION,
        choices=("paper", "midpoint", "exact"),
    )
    sampler: str = _opt(
        "ddpm",
        "Action sampler: 'ddpm' (ancestral with x0 clipping, the paper's) or 'ddim' (deterministic, "
        "Song, Meng and Ermon 2021; the same noise network and grid).",
        DIFFUSION,
        choices=("ddpm", "ddim"),
    )
    actor_hidden: tuple = _opt(
        (256, 256), "Hidden sizes of the noise-prediction MLP.", DIFFUSION, HIDDEN_SIZES, structural=True
    )
    time_hidden: tuple = _opt(
        (128, 128), "Hidden sizes of the time-embedding MLP.", DIFFUSION, HIDDEN_SIZES, structural=True
    )
    fourier_features: int = _opt(
        64,
        "Outputs of the learnable Fourier time features (cos and sin halves).",
        DIFFUSION,
        integer(1, even="cos and sin halves"),
        structural=True,
    )
    # --- critics --------------------------------------------------------------------------------
    critics: int = _opt(
        2, "Number of critics in the ensemble (2 = clipped double Q).", CRITICS, POSITIVE, structural=True
    )
    critic_hidden: tuple = _opt((256, 256), "Hidden sizes of each critic MLP.", CRITICS, HIDDEN_SIZES, structural=True)
    critic_subset: int = _opt(
        2,
        "The critic target and QNE weights use the min over a random subset of this many "
        "critics (REDQ rule; with 2 critics it is the paper's min of two).",
        CRITICS,
        POSITIVE,
    )  # at most --critics: RELATIONS
    critic_style: str = _opt(
        "standard",
        "Critics: 'standard' (target networks updated by Polyak averaging, the paper's) or 'crossq' (Bhatt et "
        "al. 2024: batch renormalisation on the input and after every hidden layer, no target networks, the "
        "replay and next-state batches through the critics together; docs/algorithm.md §12).",
        CRITICS,
        choices=("standard", "crossq"),
        structural=True,
    )
    renorm_momentum: float = _opt(
        0.99,
        "Momentum of the running statistics of --critic-style crossq's batch renormalisation.",
        CRITICS,
        number(0, 1, hi_open=True, fix="CrossQ uses 0.99."),
    )
    renorm_warmup: int = _opt(
        100_000,
        "Critic updates of plain batch normalisation before --critic-style crossq renormalises (Ioffe 2017).",
        CRITICS,
        integer(0, fix="CrossQ uses 100000."),
    )
    weights_critic: str = _opt(
        "online",
        "With --critic-style crossq (no target network), the critic of QNE's weights and of best-of-C "
        "evaluation: 'online' (the trained critic, inference mode) or 'polyak' (a copy averaged at rate --tau).",
        CRITICS,
        choices=("online", "polyak"),
        structural=True,
    )
    critic_beta1: float = _opt(
        0.9,
        "Adam's first-moment decay beta1 of the critics (CrossQ uses 0.5).",
        CRITICS,
        number(0, 1, hi_open=True, fix="Adam's default is 0.9."),
    )
    actor_norm: str = _opt(
        "none",
        "Normalisation inside the Gaussian actor of --algo sac: 'none', or 'renorm' (batch renormalisation on its "
        "input and after every hidden layer, as CrossQ's actor; --renorm-momentum, --renorm-warmup in actor updates).",
        CRITICS,
        choices=("none", "renorm"),
        structural=True,
    )
    # --- RND ------------------------------------------------------------------------------------
    rnd: bool = _opt(
        False, "Add a Random Network Distillation intrinsic reward (Burda et al. 2018).", RND, structural=True
    )
    rnd_coef: float = _opt(0.1, "Coefficient of the normalised RND bonus added to the reward.", RND, EXPLORATION_COEF)
    rnd_embed: int = _opt(128, "Output size of the RND target and predictor networks.", RND, POSITIVE, structural=True)
    rnd_hidden: tuple = _opt((256, 256), "Hidden sizes of the RND networks.", RND, HIDDEN_SIZES, structural=True)
    rnd_lr: float = _opt(3e-4, "Adam learning rate of the RND predictor.", RND, LEARNING_RATE)
    rnd_norm: str = _opt(
        "std",
        "Bonus normalisation: 'std' (divide by its running std, Burda et al.) or 'none'.",
        RND,
        choices=("std", "none"),
    )
    # --- UCB ------------------------------------------------------------------------------------
    ucb_coef: float = _opt(
        0.0, "lambda: act by argmax mean + lambda*std over the critic ensemble (0 = off).", UCB, EXPLORATION_COEF
    )
    ucb_candidates: int = _opt(10, "Policy samples scored by the UCB rule when --ucb-coef > 0.", UCB, POSITIVE)
    # --- arithmetic ------------------------------------------------------------------------------
    matmul_precision: str = _opt(
        "float32",
        "Matrix products of every network: 'float32' (the paper's arithmetic, also on GPUs, where JAX "
        "would otherwise use TF32), 'tensorfloat32' (TF32 on GPUs that have it; a CPU computes float32) or "
        "'bfloat16' (operands rounded to bfloat16, float32 accumulation; faster on CPUs with "
        "AMX/AVX512-BF16 and on GPUs, but QNE's softmax(Q/alpha) amplifies the rounding, see "
        "benchmarks/RESULTS.md).",
        RUN,
        choices=MATMUL_PRECISIONS,
    )
    # --- evaluation, logging, checkpoints -------------------------------------------------------
    eval_every: int = _opt(
        10_000, "Evaluate every this many environment steps (and at the end).", EVALUATION, POSITIVE, resume=True
    )
    eval_episodes: int = _opt(
        10, "Episodes per evaluation.", EVALUATION, integer(0, fix="Pass 0 to disable evaluation."), resume=True
    )
    eval_candidates: int = _opt(
        10,
        "Evaluation samples this many actions and takes the best by min target Q (1 = plain sample).",
        EVALUATION,
        POSITIVE,
        resume=True,
    )
    log_every: int = _opt(1_000, "Write training metrics every this many steps.", EVALUATION, POSITIVE, resume=True)
    checkpoint_every: int = _opt(
        10_000, "Write a checkpoint every this many steps (and at the end).", EVALUATION, POSITIVE, resume=True
    )
    keep_checkpoints: int = _opt(2, "Number of most recent checkpoints kept.", EVALUATION, POSITIVE, resume=True)
    preset: str = _opt(
        "paper",
        "Preset the other values start from: 'paper' (the paper exactly), 'lite' (the "
        "paper's algorithm and networks with cheaper estimators, for MuJoCo on a CPU), 'crossq' (lite "
        "with CrossQ's critics and optimiser, Bhatt et al. 2024) or 'fast' (tiny, for toy tasks and tests).",
        RUN,
        choices=tuple(PRESETS),
    )
    # --- videos and Weights & Biases (never change what is trained or measured) ---------------------
    video_every: int = _opt(
        0,
        "Record the first episode of every this many evaluations (and of the last one) to "
        "RUN_DIR/videos/step_XXXXXXXXX.mp4 (0 = off; needs off-screen OpenGL: EGL or OSMesa).",
        TRACKING,
        integer(0, fix="Pass 0 to record no videos."),
        resume=True,
    )
    wandb: bool = _opt(
        False,
        "Mirror the configuration, every metric and the videos to Weights & Biases "
        "(pip install 'maxentdp[wandb]'; WANDB_MODE=offline keeps it on this machine).",
        TRACKING,
        resume=True,
    )
    wandb_project: str = _opt(
        "maxentdp",
        "W&B project of --wandb.",
        TRACKING,
        Bounds("name", fix="For example --wandb-project maxentdp."),
        resume=True,
    )
    wandb_group: Optional[str] = _opt(
        None,
        "W&B group of --wandb (a sweep passes its experiment's name; a --seeds run its run directory's name).",
        TRACKING,
        resume=True,
    )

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

    def resolved(self) -> Config:
        """Fill the defaults that depend on other fields (temperature, buffer size)."""
        return dataclasses.replace(
            self,
            temperature=self.resolved_temperature,
            buffer_size=self.resolved_buffer_size,
            auto_alpha=self.auto_alpha or self.algo == "sac",
        )

    def to_dict(self) -> dict:
        return {
            f.name: (list(v) if isinstance(v := getattr(self, f.name), tuple) else v) for f in dataclasses.fields(self)
        }

    @classmethod
    def from_dict(cls, d: dict) -> Config:
        names = {f.name: f for f in dataclasses.fields(cls)}
        unknown = set(d) - set(names)
        if unknown:
            raise ConfigError(
                f"Unknown configuration keys {sorted(unknown)}. The run was written by an "
                "incompatible maxentdp version; train it with that version."
            )
        kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()}
        return cls(**kw)


@dataclass(frozen=True)
class Relation:
    """A rule between options, checked after every option's own :class:`Bounds`: when ``broken(cfg)``,
    ``--name`` is refused with ``why`` (formatted with the configuration's values) and ``fix``; ``doc``
    says the rule in the README's options table."""

    name: str
    doc: str
    broken: Callable[[Config], bool]
    why: str
    fix: str


RELATIONS = (
    Relation(
        "video_every",
        "0 when --eval-episodes is 0",
        lambda c: c.video_every > 0 and c.eval_episodes == 0,
        "videos record evaluation episodes, and --eval-episodes=0 turns evaluation off",
        "Evaluate at least one episode, or leave --video-every out.",
    ),
    Relation(
        "start_steps",
        "< --steps",
        lambda c: c.start_steps >= c.steps,
        "the random warm-up is not shorter than the run (--steps={steps}), so nothing would be learned",
        "Lower --start-steps or raise --steps.",
    ),
    Relation(
        "start_steps",
        "0 or ≥ --batch-size",
        lambda c: 0 < c.start_steps < c.batch_size,
        "it is smaller than --batch-size={batch_size}",
        "Warm up with at least one batch.",
    ),
    Relation(
        "buffer_size",
        "integer ≥ --batch-size",
        lambda c: c.buffer_size is not None and (not isinstance(c.buffer_size, int) or c.buffer_size < c.batch_size),
        "it must be an integer of at least --batch-size",
        "Pass a larger capacity.",
    ),
    Relation(
        "logprob_rule",
        "'exact' needs --sampler ddim",
        lambda c: c.logprob_rule == "exact" and c.sampler != "ddim",
        "the exact density is the deterministic DDIM sampler's, and --sampler is {sampler}",
        "Add --sampler ddim, or pick --logprob-rule midpoint.",
    ),
    Relation(
        "actor_norm",
        "'renorm' needs --algo sac",
        lambda c: c.actor_norm != "none" and c.algo != "sac",
        "batch renormalisation is built for the Gaussian actor, and --algo is {algo}",
        "Add --algo sac, or leave --actor-norm out.",
    ),
    Relation(
        "critic_subset",
        "≤ --critics",
        lambda c: c.critic_subset > c.critics,
        "it exceeds the ensemble size --critics={critics}",
        "Pass at most the number of critics.",
    ),
)


@dataclass(frozen=True)
class Option:
    """What one field of :class:`Config` declares (read from its metadata by :func:`options`)."""

    name: str
    default: object
    help: str
    group: str
    bounds: Optional[Bounds]
    declared_choices: Choices
    structural: bool
    resume_safe: bool

    @property
    def flag(self) -> str:
        return "--" + self.name.replace("_", "-")

    @property
    def choices(self) -> tuple:
        c = self.declared_choices
        return tuple(c() if callable(c) else c) if c else ()

    @property
    def optional(self) -> bool:
        """Unset (None) is a valid value: the option's default is None."""
        return self.default is None

    def accepts(self) -> str:
        """The accepted values in a few words, rules between options included (the README's options table)."""
        parts = [", ".join(self.choices)] if self.choices else [self.bounds.describe()] if self.bounds else []
        parts += [r.doc for r in RELATIONS if r.name == self.name]
        return "; ".join(parts)


def options() -> tuple[Option, ...]:
    """Every option of :class:`Config`, in field order."""
    return tuple(
        Option(
            f.name,
            f.default,
            f.metadata["help"],
            f.metadata["group"],
            f.metadata["bounds"],
            f.metadata["choices"],
            f.metadata["structural"],
            f.metadata["resume"],
        )
        for f in dataclasses.fields(Config)
    )


def make_config(preset: str = "paper", **overrides) -> Config:
    if preset not in PRESETS:
        raise ConfigError(f"Unknown preset {preset!r}. Choose one of {sorted(PRESETS)}.")
    return Config(**{**PRESETS[preset], "preset": preset, **overrides})


def structural_fields() -> list[str]:
    return [o.name for o in options() if o.structural]


#: Fields a resumed run may change (those declared ``resume=True``).
RESUME_SAFE = tuple(o.name for o in options() if o.resume_safe)


def validate(cfg: Config) -> None:
    """Reject nonsensical values with one clear message each (before any compilation): first every option
    against its own choices or bounds (in field order), then :data:`RELATIONS`."""

    def bad(name, why, fix):
        err = ConfigError(f"Invalid --{name.replace('_', '-')}={getattr(cfg, name)!r}: {why}. {fix}")
        err.field = name
        raise err

    for o in options():
        v = getattr(cfg, o.name)
        if v is None and o.optional:
            continue
        if o.choices and v not in o.choices:
            bad(o.name, f"it must be one of {list(o.choices)}", "Pick one of those.")
        if o.bounds is not None and (p := o.bounds.problem(v)) is not None:
            bad(o.name, *p)
    for r in RELATIONS:
        if r.broken(cfg):
            bad(r.name, r.why.format_map(vars(cfg)), r.fix)

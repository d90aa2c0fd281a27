"""Typed, documented configuration and presets, declared once.

Every field of :class:`Config` is one command-line option (``--field-name``) and declares (with
``options.option``), beside its default, its help text, its ``--help`` group, the values it accepts
(:class:`Bounds` or ``choices``), whether it is structural (shapes the networks) and whether ``--resume`` may
change it. :class:`SharedOptions` holds those every policy reads; each policy declares its own beside it
(``policies.POLICY_OPTIONS``), and ``Config`` inherits both. From the declarations come :func:`validate`,
:data:`RESUME_SAFE`, :func:`check_policy_options`, the command line's argument groups
(``cli.add_config_options``) and docs/configuration.md's options table (``docs_tables``); the few rules
between options are :data:`RELATIONS`.
``paper`` is the MaxEntDP paper's configuration exactly (the equations and defaults of
``docs/algorithm.md``); ``lite`` and ``fast`` are measured cheaper configurations (see
``benchmarks/RESULTS.md``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Optional

from . import paper
from .errors import ConfigError
from .options import (
    EXPLORATION_COEF,
    HIDDEN_SIZES,
    LEARNING_RATE,
    POSITIVE,
    Bounds,
    Choices,
    integer,
    number,
)
from .options import option as _option
from .policies import POLICIES, POLICY_OPTIONS, DiffusionOptions, GaussianOptions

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


_LITE = dict(
    start_steps=5_000,
    qne_candidates=32,
    logprob_samples=2,
    logprob_steps=10,
    logprob_rule="midpoint",
    eval_every=5_000,
    checkpoint_every=5_000,
)

# Changes from the paper configuration, measured on InvertedPendulum-v5 (benchmarks/RESULTS.md).
PRESETS = {
    "paper": {},
    # The paper's algorithm, networks, batch and update ratio with the cheaper estimators that the
    # fidelity table of benchmarks/RESULTS.md ("lite") says lose least for their cost (measured on a
    # trained Hopper-v5 policy; the same section times its update against paper's); for 1e5-step
    # MuJoCo runs on a CPU. Warm-up 5k steps (of a 1e5 budget) and evaluation/checkpoints every 5k.
    "lite": _LITE,
    # lite with the exact log-density (docs/algorithm.md §6b, §6c): the deterministic DDIM sampler, the diffusion
    # on u = atanh(a), and log pi by the change of variables through the sampler instead of Eq. 7's estimate, so
    # that -E[log pi] is the entropy of the actions taken and --auto-alpha settles; T = 10 sampler steps, where
    # a next action and its density cost what lite's sample and estimate cost (benchmarks/RESULTS.md,
    # "lite-exact"). Everything else is lite's; SAC reads none of these options (a SAC run is lite's).
    "lite-exact": {**_LITE, "sampler": "ddim", "logprob_rule": "exact", "squash": "tanh", "diffusion_steps": 10},
    # CrossQ's critics and optimiser (Bhatt et al. 2024, as Stable-Baselines-Jax ships them: 2 x 1024
    # batch-renormalised critics, no target networks, learning rates 1e-3, Adam beta1 0.5, policy delay 3)
    # with lite's estimators, warm-up and evaluation; measured in benchmarks/RESULTS.md ("crossq").
    "crossq": dict(
        _LITE,
        critic_style="crossq",
        critic_hidden=(1024, 1024),
        critic_lr=1e-3,
        actor_lr=1e-3,
        alpha_lr=1e-3,
        critic_beta1=0.5,
        actor_beta1=0.5,
        policy_delay=3,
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

RUN, TEMPERATURE, ACTOR, CRITICS, RND, UCB, EVALUATION, TRACKING = SHARED_GROUPS = (
    "run and optimisation",
    "temperature",
    "actor (both policies)",
    "critics",
    "RND exploration",
    "UCB exploration",
    "evaluation, logging and checkpoints",
    "videos and Weights & Biases",
)
#: The groups of the options each policy declares (``policies.POLICY_OPTIONS``), in ``--algo`` order.
POLICY_GROUPS = tuple(
    dict.fromkeys(f.metadata["group"] for cls in POLICY_OPTIONS.values() for f in dataclasses.fields(cls))
)
#: The ``--help`` groups, in the order ``maxentdp train --help`` and docs/configuration.md show them.
GROUPS = (RUN, TEMPERATURE, ACTOR, *POLICY_GROUPS, CRITICS, RND, UCB, EVALUATION, TRACKING)


def _opt(default, help: str, group: str, bounds: Optional[Bounds] = None, **kw):
    """:func:`options.option` for a shared option (one of :data:`SHARED_GROUPS`)."""
    if group not in SHARED_GROUPS:
        raise AssertionError(f"unknown option group {group!r}")
    return _option(default, help, group, bounds, **kw)


@dataclass(frozen=True)
class SharedOptions:
    """The options every policy reads: the run, optimisation, temperature, the actor's size and optimiser,
    critics, exploration, evaluation and tracking."""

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
        3e-4,
        "Initial Adam learning rate of the actor (the noise network, or SAC's Gaussian; cosine-decayed).",
        ACTOR,
        LEARNING_RATE,
    )
    actor_beta1: float = _opt(
        0.9,
        "Adam's first-moment decay beta1 of the actor (CrossQ uses 0.5).",
        ACTOR,
        number(0, 1, hi_open=True, fix="Adam's default is 0.9."),
    )
    policy_delay: int = _opt(
        1,
        "Critic updates per actor and temperature update (Fujimoto et al. 2018; CrossQ uses 3; 1 = every update).",
        RUN,
        POSITIVE,
    )
    actor_lr_decay_steps: int = _opt(
        2_000_000, "Updates over which the actor learning rate decays to 0 (cosine).", ACTOR, POSITIVE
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
    actor_hidden: tuple = _opt(
        (256, 256),
        "Hidden sizes of the actor's MLP (the noise-prediction network, or SAC's Gaussian).",
        ACTOR,
        HIDDEN_SIZES,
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
        "paper's algorithm and networks with cheaper estimators, for MuJoCo on a CPU), 'lite-exact' (lite with the "
        "exact log-density of a deterministic sampler on tanh-squashed actions, T = 10), 'crossq' (lite "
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


# Every option: those every policy reads, then each policy's own (fields in that order: a dataclass collects its
# bases' fields from the last base to the first). The bases are written out, so that editors and type checkers
# see every field; a policy registered in ``policies.POLICY_OPTIONS`` but missing here fails at import.
@dataclass(frozen=True)
class Config(GaussianOptions, DiffusionOptions, SharedOptions):
    """One run's configuration: :class:`SharedOptions` and the options each policy declares
    (``policies.POLICY_OPTIONS``); every field is one ``maxentdp train`` option."""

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


if not set(POLICY_OPTIONS.values()) <= set(Config.__mro__):  # pragma: no cover - a registry edit
    raise AssertionError("Config must inherit every class of policies.POLICY_OPTIONS")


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
        "'exact' needs a deterministic --sampler (ddim, heun or dpm2m)",
        lambda c: c.logprob_rule == "exact" and c.sampler == "ddpm",
        "the exact density is a deterministic sampler's, and --sampler is {sampler}",
        "Add --sampler ddim (or heun, or dpm2m), or pick --logprob-rule midpoint.",
    ),
    Relation(
        "squash",
        "'tanh' needs a deterministic --sampler (ddim, heun or dpm2m)",
        lambda c: c.squash == "tanh" and c.sampler == "ddpm",
        "DDPM clips its x0 estimate to the box, which has no meaning for u = atanh(a), and --sampler is {sampler}",
        "Add --sampler ddim (or heun, or dpm2m), or leave --squash out.",
    ),
    Relation(
        "squash",
        "'tanh' not with --actor-target qne-mix",
        lambda c: c.squash == "tanh" and c.actor_target == "qne-mix",
        "qne-mix's proposal is built for the box, not for u = atanh(a)",
        "Use --actor-target qne, qsm or idem, or leave --squash out.",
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
    policy: Optional[str] = None  # the --algo whose policy alone reads it (None: every policy)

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


_OWNER = {f.name: algo for algo, cls in POLICY_OPTIONS.items() for f in dataclasses.fields(cls)}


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
            _OWNER.get(f.name),
        )
        for f in dataclasses.fields(Config)
    )


def check_policy_options(given: dict, algo: str, preset: str = "paper") -> None:
    """Refuse an option that only another policy reads (``--algo sac --qne-candidates 64``): it would change
    nothing. ``given`` holds the options a user set explicitly; one equal to the preset's value is let through
    (it changes nothing either, and a run's own config.json holds every option)."""
    base = {f.name: f.default for f in dataclasses.fields(Config)} | PRESETS.get(preset, {})
    for name, v in given.items():
        owner = _OWNER.get(name)
        if owner is None or owner == algo or v == base.get(name):
            continue
        flag = "--" + name.replace("_", "-")
        err = ConfigError(
            f"Invalid {flag}={v!r}: it is an option of --algo {owner} only, and --algo is {algo}, whose policy "
            f"does not read it. Drop {flag}, or train with --algo {owner}."
        )
        err.field = name
        raise err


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

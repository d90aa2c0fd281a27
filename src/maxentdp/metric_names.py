"""Every metric a run writes, declared once: the columns of ``metrics.csv`` that the host loop and the evaluation
write, the TensorBoard-only scalars, and what each name means (docs/metrics.md is generated from
:data:`METRIC_MEANINGS` by ``maxentdp.docs_tables``). The update's own metrics are named where they are computed
(``learner``, the policies) and read off the update by ``Learner.metric_names``; :func:`metric_columns` puts
them together in the file's order."""

from __future__ import annotations

#: The UCB means over the log window (with --ucb-coef > 0); the acting step reports both.
UCB_BONUS, Q_STD = "explore/ucb_bonus", "explore/q_std"
UCB_COLUMNS = (UCB_BONUS, Q_STD)
#: The RND bonus added to the reward (with --rnd).
RND_BONUS = "explore/rnd_bonus"
#: The temperature of the update and the entropy estimate (the trainer's collapse notice reads both).
ALPHA, ENTROPY = "temperature/alpha", "train/entropy"
#: metrics.csv's columns that the host loop writes (after the update's): the last finished episode's.
HOST_COLUMNS = ("train/episode_return", "train/episode_length", "train/episodes")
#: The evaluation's columns, written on evaluation rows only.
EVAL_RETURN = "eval/return_mean"
EVAL_COLUMNS = [EVAL_RETURN, "eval/return_std", "eval/length_mean"]
#: Wall-clock scalars, to TensorBoard only, so that a seed reproduces metrics.csv byte for byte.
TB_ONLY_METRICS = ("perf/steps_per_sec", "perf/update_share")
#: Columns older versions wrote for policies they do not apply to (``--algo sac`` logged 0 QNE weights). A resumed
#: run whose file has them rebuilds it without them instead of refusing.
RETIRED_COLUMNS = ("train/qne_weight_max",)

#: What each column means; ``{alg}`` is the path of docs/algorithm.md from the page the table is in.
#: When a column is written is not said here: the table's "written" column is derived from the code.
METRIC_MEANINGS = {
    "train/critic_loss": "mean over the ensemble of each critic's squared error to the target `y` "
    "([algorithm §4]({alg}#4-critics-and-the-soft-target))",
    "train/actor_loss": "`‖ε_φ(s, a_t, log-SNR) − ε*‖²`, mean over action dimensions and batch "
    "([algorithm §5]({alg}#5-q-weighted-noise-estimation-qne-the-actor-update)); "
    "for `--algo sac`, `E[α log π(a|s) − Q(s, a)]`",
    "train/q_mean": "mean online Q over the ensemble and batch",
    "train/target_mean": "mean critic target `y = r + γ·mask·(min Q̄(s',a') − α log π(a'|s'))` "
    "(including any RND bonus in `r`)",
    "train/logp_next": "mean estimated log π(a'|s') of the next actions (Dong et al. 2025, "
    "[algorithm §6]({alg}#6-the-log-probability-estimate-and-its-two-quadrature-rules); exact for `--algo sac`); "
    "0 when neither the entropy backup nor autotuning needs it",
    "train/entropy": "`−train/logp_next`: the policy-entropy estimate on replayed next states (for a diffusion "
    "policy it overstates the entropy of the sampled actions: by 1–4 nats on trained MuJoCo policies whose QNE "
    "weights are near one-hot, 0.4 on one whose weights are spread; docs/algorithm.md §6); with `--logprob-rule "
    "exact` the sampler's own density, exact for the unclipped output, and with `--squash tanh` for the action "
    "taken (§6b, §6c)",
    "train/clipped_next": "fraction of the next actions a' on the action box's boundary: the sampler clipped them, "
    "and the exact density is that of the unclipped output "
    "([algorithm §6b]({alg}#6b-the-exact-log-density-of-a-deterministic-sampler-sampler-ddim-logprob-rule-exact)); "
    "with `--squash tanh`, the actions that tanh rounds to ±1 "
    "([§6c]({alg}#6c-squashing-by-tanh-squash-tanh))",
    "train/qne_weight_max": "mean over the batch of the largest QNE softmax weight (1/K = uniform, 1 = one "
    "candidate takes all)",
    "temperature/alpha": "temperature α used by this update (fixed unless `--auto-alpha`)",
    "temperature/alpha_ratio": "α divided by the MaxEntDP authors' temperature for this environment (the "
    "extension study's Figure 3, left); for other environments, by the initial α",
    "temperature/alpha_loss": "`−α·(mean log π + H_target)` (Haarnoja et al. 2018b; "
    "[algorithm §7]({alg}#7-temperature-autotuning))",
    "explore/rnd_bonus": "mean RND bonus added to the reward: `--rnd-coef` × normalised prediction error (the "
    "extension study's Figure 3, right)",
    "explore/rnd_bonus_raw": "mean unnormalised prediction error `‖f̂(x) − f(x)‖²`",
    "explore/rnd_loss": "the predictor's training loss (the same error, before its update)",
    "train/episode_return": "return of the last finished exploration episode",
    "train/episode_length": "its length",
    "train/episodes": "exploration episodes finished so far",
    "explore/ucb_bonus": "mean over the log window of λ·σ of the chosen exploration action (the extension study's "
    "Figure 2)",
    "explore/q_std": "mean over the log window of the ensemble's standard deviation over the UCB candidates",
    "eval/return_mean": "mean return of `--eval-episodes` evaluation episodes (best-of-`--eval-candidates` "
    "actions by min target Q)",
    "eval/return_std": "their standard deviation (population)",
    "eval/length_mean": "their mean length",
    "perf/steps_per_sec": "environment steps per second",
    "perf/update_share": "fraction of wall time spent dispatching and running updates",
}


def metric_columns(learner) -> list[str]:
    """``metrics.csv``'s columns after ``step`` for a ``learner.Learner``: the update's metrics (read off the
    update, ``Learner.metric_names``), the host loop's, the UCB means, the evaluation's."""
    cols = [*learner.metric_names, *HOST_COLUMNS]
    if learner.cfg.ucb_coef > 0:
        cols += UCB_COLUMNS
    return cols + EVAL_COLUMNS

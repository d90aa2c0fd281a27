"""The options of the diffusion policy (``--algo maxentdp``; Dong et al. 2025), declared beside it.

:class:`maxentdp.config.Config` inherits them (every field here is one ``--option`` of ``maxentdp train``, one
keyword of ``maxentdp.train`` and one key of experiment and configuration files, generated from this
declaration); :class:`~maxentdp.policies.diffusion_policy.DiffusionPolicy` reads them as ``DiffusionOptions``.
The equations each one sets are in docs/algorithm.md §3, §5 and §6.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

from ..options import HIDDEN_SIZES, POSITIVE, integer, number, option

GROUP = "diffusion policy (--algo maxentdp)"


@dataclass(frozen=True)
class DiffusionOptions:
    """The sampler, the actor target (QNE), the log-probability estimate and the noise network's time features."""

    diffusion_steps: int = option(20, "T: DDPM sampling steps of the policy.", GROUP, POSITIVE, structural=True)
    qne_candidates: int = option(
        500, "K: candidate actions of Q-weighted noise estimation (docs/algorithm.md §5).", GROUP, POSITIVE
    )
    actor_target: str = option(
        "qne",
        "Noise target of the actor loss: qne (the paper), qne-mix (QNE with half its candidates drawn from the "
        "current policy's own posterior and importance-weighted, docs/algorithm.md §5b), qsm or idem.",
        GROUP,
        choices=("qne", "qne-mix", "qsm", "idem"),
        structural=True,
    )
    qne_mix_width: float = option(
        1.5,
        "With --actor-target qne-mix: the width of its policy half, in units of the current policy's posterior "
        "standard deviation (Tweedie's second moment; above 1 keeps the importance weights safe).",
        GROUP,
        number(0, lo_open=True, what="the proposal width", fix="For example 1.5."),
    )
    grad_share: float = option(
        1.0,
        "With --actor-target idem: the share of iDEM's gradient target in eps*, the rest QNE's target from the same "
        "K candidates and weights (docs/algorithm.md §5); 1 is iDEM alone, 0 QNE. Other targets ignore it.",
        GROUP,
        number(0, 1, what="a share", fix="For example 0.5."),
    )
    grad_share_schedule: str = option(
        "constant",
        "With --actor-target idem: how --grad-share varies with the noise level of each training sample: "
        "'constant', or 'signal' (the share at noise level t is s * alpha_bar_t: iDEM's gradient target where the "
        "noise is small and its Monte-Carlo error too, QNE's where it is large; docs/algorithm.md §5).",
        GROUP,
        choices=("constant", "signal"),
    )
    grad_bound: Optional[float] = option(
        None,
        "With --actor-target idem: the most the gradient part may move eps* away from QNE's target of the same "
        "candidates, per action dimension, in units of the unit-variance noise (c: eps* = eps*_QNE + clip(eps*_idem "
        "- eps*_QNE, -c, c), a move of the implied posterior mean by at most c of the candidates' spread; "
        "docs/algorithm.md §5). Default: unbounded.",
        GROUP,
        number(0, lo_open=True, what="the bound", fix="For example 1, or leave it out for no bound."),
    )
    clip_target: bool = option(
        False,
        "Hold the actor target's implied posterior mean E[a_0|a_t] in the action box (eps* recomputed from the "
        "clipped mean; docs/algorithm.md §5): bounds the gradient targets qsm and idem, and changes nothing for qne. "
        "With --squash tanh: E[u_0|u_t] held in the candidates' range |u| <= atanh(0.999) (docs/algorithm.md §6c).",
        GROUP,
        structural=True,
    )
    logprob_samples: int = option(
        50,
        "N: noise samples per grid step of the log-probability estimate (docs/algorithm.md §6).",
        GROUP,
        POSITIVE,
    )
    logprob_steps: int = option(
        20, "Grid steps of the log-probability estimate (the paper uses 20; docs/algorithm.md §6).", GROUP, POSITIVE
    )
    logprob_rule: str = option(
        "paper",
        "Quadrature of the log-probability estimate: 'paper' (each interval at one end, Dong et al.'s rule) or "
        "'midpoint' (midpoints of an even log-SNR grid; far less biased); or 'exact' (with --sampler ddim, heun or "
        "dpm2m: the change of variables through the deterministic sampler, docs/algorithm.md §6b).",
        GROUP,
        choices=("paper", "midpoint", "exact"),
    )
    sampler: str = option(
        "ddpm",
        "Action sampler: 'ddpm' (ancestral with x0 clipping, the paper's), 'ddim' (deterministic, Song, Meng and "
        "Ermon 2021), 'heun' (deterministic, second order: Heun's method on the probability-flow ODE, Karras et "
        "al. 2022; two network evaluations per step) or 'dpm2m' (deterministic, second order with one network "
        "evaluation per step: DPM-Solver++(2M), Lu et al. 2022b; best with --sampler-spacing logsnr); the same noise "
        "network.",
        GROUP,
        choices=("ddpm", "ddim", "heun", "dpm2m"),
    )
    sampler_spacing: str = option(
        "t",
        "Where the sampler's T steps lie between the grid's two end levels: 't' (evenly in the cosine schedule's "
        "time, the paper's grid) or 'logsnr' (evenly in the log-SNR, DPM-Solver's grid, Lu et al. 2022a: as many "
        "steps at the low noise levels that set a narrow policy's width as at the high ones; docs/algorithm.md §1, "
        "§6b).",
        GROUP,
        choices=("t", "logsnr"),
    )
    squash: str = option(
        "clip",
        "How actions are held in the box: 'clip' (the paper's: DDPM clips x0, the deterministic samplers their "
        "output) or 'tanh' (the network models u = atanh(a) and a = tanh(u): the density, QNE's weights and the "
        "gradient targets take tanh's log-Jacobian, so log pi is that of the action taken; docs/algorithm.md §6c).",
        GROUP,
        choices=("clip", "tanh"),
        structural=True,
    )
    time_hidden: tuple = option(
        (128, 128), "Hidden sizes of the time-embedding MLP.", GROUP, HIDDEN_SIZES, structural=True
    )
    fourier_features: int = option(
        64,
        "Outputs of the learnable Fourier time features (cos and sin halves).",
        GROUP,
        integer(1, even="cos and sin halves"),
        structural=True,
    )

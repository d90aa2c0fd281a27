"""The options of the tanh-Gaussian SAC policy (``--algo sac``; Haarnoja et al. 2018), declared beside it.

:class:`maxentdp.config.Config` inherits them (every field here is one ``--option`` of ``maxentdp train``, one
keyword of ``maxentdp.train`` and one key of experiment and configuration files, generated from this
declaration); :class:`~maxentdp.policies.gaussian.GaussianPolicy` reads them as ``GaussianOptions``.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..options import option

GROUP = "Gaussian policy (--algo sac)"


@dataclass(frozen=True)
class GaussianOptions:
    """The actor's normalisation (docs/algorithm.md §11, §12)."""

    actor_norm: str = option(
        "none",
        "Normalisation inside the Gaussian actor of --algo sac: 'none', or 'renorm' (batch renormalisation on its "
        "input and after every hidden layer, as CrossQ's actor; --renorm-momentum, --renorm-warmup in actor updates).",
        GROUP,
        choices=("none", "renorm"),
        structural=True,
    )

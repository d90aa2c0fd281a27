"""The policies the learner can train, and the one interface they share.

``POLICIES`` maps each ``--algo`` value to the class of its policy, named as ``"module:Class"`` in
this package: the configuration takes its choices from it without importing JAX or any policy, and
the learner imports the one it trains (``learner.policy_class``). ``POLICY_OPTIONS`` maps it to the
dataclass of the options that policy alone reads, declared beside it in a module that imports no JAX
(``diffusion_options``, ``gaussian_options``): :class:`maxentdp.config.Config` inherits their fields, and the
command line, the Python API, experiment files and docs/configuration.md are generated from them. A new
policy is its module, its options module, its line in each of the two tables and its options class
among ``Config``'s bases.

Every policy is built as ``Policy(cfg, obs_dim, act_dim, layout)`` (``cfg`` resolved, ``layout``
``"blocked"`` or ``"flat"``, see :class:`maxentdp.learner.Learner`) and is stateless: its parameters
live in the learner's state pytree (``AgentState.actor``), its optimiser is the learner's. Its
methods are pure JAX functions, traced inside the learner's jitted ones; shapes are written for a
batch of B states of size S and actions of size d in [-1, 1]:

``init(key) -> params``
    Fresh policy parameters.
``sample(params, obs, key) -> a``
    a ~ pi(.|s); obs (B, S) -> (B, d).
``sample_logp(params, obs, key, logp_key) -> (a, logp)``
    a ~ pi(.|s) with the key ``sample`` takes, and log pi(a|s) (B,): exact or estimated with
    ``logp_key``. The learner asks for it on the next states of the critic target (the soft backup
    and the temperature loss) and calls ``sample`` instead where no density is needed.
``actor_loss(critic, critic_target, obs, act, alpha, keys, actor) -> (loss_fn, metrics)``
    The actor's objective on a replay batch (obs (B, S), replay actions act (B, d)) at temperature
    ``alpha``, given the ensemble's online and target parameters and the policy's own (``actor``, which a
    target may read, never differentiated) before this update:
    ``loss_fn(params) -> scalar`` is what the learner differentiates and descends, ``metrics`` a dict of
    named scalars reported with the update's. ``keys = (k_noise, k_candidates, k_subset)``; a policy
    uses those it needs (the learner draws the same keys for every policy). A policy whose parameters
    are a :class:`maxentdp.networks.NormMLP` (running statistics beside trained parameters) has
    ``loss_fn(net) -> (scalar, new_stats)``: the learner differentiates with respect to ``net.params`` only
    and stores the statistics.
``eval_action(params, critic_target, obs, key) -> a``
    The evaluation action for one observation (S,) -> (d,).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, Protocol

from .diffusion_options import DiffusionOptions
from .gaussian_options import GaussianOptions

#: ``--algo`` value -> ``"module:Class"`` of its policy in this package.
POLICIES = {
    "maxentdp": "diffusion_policy:DiffusionPolicy",  # Dong et al. 2025: diffusion policy, QNE, Eq. 7 log pi
    "sac": "gaussian:GaussianPolicy",  # Haarnoja et al. 2018: tanh-Gaussian policy
}

#: ``--algo`` value -> the dataclass of the options its policy alone reads.
POLICY_OPTIONS = {"maxentdp": DiffusionOptions, "sac": GaussianOptions}


def own_options(options_class, cfg):
    """The policy's own options (an instance of ``options_class``) read from a configuration."""
    return options_class(**{f.name: getattr(cfg, f.name) for f in dataclasses.fields(options_class)})


class Policy(Protocol):
    """What the learner asks of a policy (see the module docstring for shapes)."""

    def __init__(self, cfg: Any, obs_dim: int, act_dim: int, layout: str): ...

    def init(self, key) -> Any: ...

    def sample(self, params, obs, key): ...

    def sample_logp(self, params, obs, key, logp_key) -> tuple: ...

    def actor_loss(self, critic, critic_target, obs, act, alpha, keys, actor=None) -> tuple[Callable, dict]: ...

    def eval_action(self, params, critic_target, obs, key): ...

"""maxentdp: online maximum-entropy RL with diffusion policies (MaxEntDP) in JAX.

From Python: ``maxentdp.train(env=..., preset=..., steps=..., run_dir=...)`` trains a run (the command
line's options, with underscores; ``maxentdp.configure(...)`` returns the checked configuration it would use)
and ``policy = maxentdp.load(RUN_DIR)`` loads its newest checkpoint;
``policy.act(obs)`` acts (see :mod:`maxentdp.api`). Both import JAX only when called, so ``import maxentdp``
and ``maxentdp --help`` do not; the host loop itself is :mod:`maxentdp.trainer`.
"""

from ._version import __version__  # noqa: F401
from .config import Config, make_config  # noqa: F401


def _register_envs() -> None:
    """Register the package's Gymnasium environments (``maxentdp/MultiGoal-v0``, docs/multigoal.md)."""
    from .multigoal import register

    register()


_register_envs()


def train(env=None, **options):
    """Train (or, with ``resume=RUN_DIR``, continue) a run; see :func:`maxentdp.api.train`."""
    from .api import train as _train

    return _train(env, **options)


def configure(env=None, **options):
    """The configuration :func:`train` would start a new run with, checked; see :func:`maxentdp.api.configure`."""
    from .api import configure as _configure

    return _configure(env, **options)


def load(run_dir, seed: int = 0):
    """The trained policy of a run directory; see :func:`maxentdp.api.load`."""
    from .api import load as _load

    return _load(run_dir, seed=seed)

"""maxentdp: online maximum-entropy RL with diffusion policies (MaxEntDP) in JAX."""

__version__ = "0.1.0"

from .config import Config, make_config  # noqa: E402,F401

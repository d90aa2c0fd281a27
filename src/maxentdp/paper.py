"""The published numbers the package uses, read from its data file ``data/paper.toml``: the MaxEntDP
authors' per-environment temperatures (Dong et al. 2025) and the extension study's Table 1."""

from __future__ import annotations

import functools
import sys
from pathlib import Path
from typing import Optional

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

DATA_FILE = Path(__file__).resolve().parent / "data" / "paper.toml"


@functools.cache
def _data() -> dict:
    with open(DATA_FILE, "rb") as f:
        return tomllib.load(f)


def temperatures() -> dict[str, float]:
    """The authors' temperature of each environment, keyed by its name without the version suffix."""
    return {env: float(t) for env, t in _data()["temperatures"].items()}


def seed_table1() -> dict[tuple[str, str], tuple[float, Optional[float]]]:
    """The extension study's final returns as {(environment name without version, variant): (mean, std)};
    std is None where the report gives none (the UCB rows)."""
    out = {}
    for env, row in _data()["seed_table1"].items():
        if isinstance(row, dict):
            for variant, v in row.items():
                out[(env, variant)] = (float(v[0]), float(v[1]) if len(v) > 1 else None)
    return out


def seed_table1_steps() -> int:
    """The environment steps after which the extension study's Table 1 gives its returns."""
    return int(_data()["seed_table1"]["steps"])

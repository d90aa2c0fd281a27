"""Experiment files: a TOML grid of tasks x variants x seeds, expanded into validated trials; and the
configuration file that hands a trial its configuration (``maxentdp train --config FILE``)."""

from __future__ import annotations

import dataclasses
import difflib
import fnmatch
import json
import re
import sys
import typing
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from . import rundir
from .config import Config, check_policy_options, make_config, validate
from .errors import ConfigError
from .options import WrongType, coerce, expected

SHIPPED = Path(__file__).resolve().parent / "experiments"
_TOP = {"description", "preset", "steps", "seeds", "options", "variants", "grid"}
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+\-]*$")
_NOT_OPTIONS = {"env", "seed", "steps", "preset"}  # set by the grid, not by a variant


@dataclasses.dataclass(frozen=True)
class Trial:
    env: str
    variant: str
    seed: int
    config: Config

    @property
    def key(self) -> str:
        return f"{self.env}/{self.variant}/seed{self.seed}"

    def run_dir(self, exp_dir: Path) -> Path:
        return rundir.trial_dir(exp_dir, self.env, self.variant, self.seed)


@dataclasses.dataclass(frozen=True)
class Experiment:
    name: str
    path: Path
    description: str
    trials: tuple

    @property
    def envs(self) -> list[str]:
        return sorted({t.env for t in self.trials})


def shipped() -> dict[str, Path]:
    """The experiments that come with the package, by name."""
    return {p.stem: p for p in sorted(SHIPPED.glob("*.toml"))}


def resolve(name_or_path: str) -> Path:
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise ConfigError(
                f"Experiment file {p} does not exist. Give the path of a TOML file, or the name of a "
                f"shipped experiment ({', '.join(shipped())}; `maxentdp sweep --list`)."
            )
        return p
    ships = shipped()
    if name_or_path not in ships:
        close = difflib.get_close_matches(name_or_path, list(ships), n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise ConfigError(
            f"Unknown experiment {name_or_path!r}.{hint} Shipped experiments: {', '.join(ships)} "
            "(`maxentdp sweep --list`); or give the path of your own .toml file."
        )
    return ships[name_or_path]


def _fail(path: Path, what: str) -> None:
    raise ConfigError(f"{path}: {what} See the commented example `maxentdp sweep --show seed-table1` for the format.")


def _check_options(path: Path, where: str, opts) -> dict:
    """A table of options: known names, each value through ``options.coerce`` (the one coercion path)."""
    if not isinstance(opts, dict):
        _fail(path, f"{where} must be a table of options.")
    fields = {f.name for f in dataclasses.fields(Config)} - _NOT_OPTIONS
    hints = typing.get_type_hints(Config)
    out = {}
    for k, v in opts.items():
        if k not in fields:
            close = difflib.get_close_matches(k, list(fields), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            what = (
                "is set by the grid (envs, seeds, steps, preset at the top level)"
                if k in _NOT_OPTIONS
                else "is not a `maxentdp train` option" + hint
            )
            _fail(path, f"{where}: {k!r} {what}; options are written with underscores, e.g. auto_alpha = true.")
        try:
            out[k] = coerce(hints[k], v)
        except WrongType as e:
            _fail(path, f"{where}: {k} = {json.dumps(v, default=str)}, but it must be {expected(e.kind, 'file')}.")
    return out


ORDERS = ("grid", "seed")


def load(
    name_or_path: str, seeds=None, steps: int | None = None, preset: str | None = None, only=None, order: str = "grid"
) -> Experiment:
    """Read, validate and expand an experiment; overrides for quick looks; ``only`` = ENV[/VARIANT] globs.

    ``order`` is the order of the trials: ``grid`` (each task-variant's seeds together, in the file's
    order) or ``seed`` (the first seed of every task-variant, then the second, ...: a long sweep gives a
    picture of every task early)."""
    if order not in ORDERS:
        raise ConfigError(f"Unknown trial order {order!r}; choose one of {list(ORDERS)}.")
    path = resolve(name_or_path)
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"Cannot read the experiment file {path} ({e}).") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path} is not valid TOML: {e}. Fix the file (https://toml.io).") from None
    unknown = set(data) - _TOP
    if unknown:
        _fail(path, f"unknown top-level key(s) {sorted(unknown)}; allowed: {sorted(_TOP)}.")
    options = _check_options(path, "[options]", data.get("options", {}))
    variants = data.get("variants", {})
    if not isinstance(variants, dict) or not variants:
        _fail(path, "it defines no [variants.NAME] table.")
    variants = {n: _check_options(path, f"[variants.{n}]", v) for n, v in variants.items()}
    for n in variants:
        if not _NAME.match(n):
            _fail(path, f"variant name {n!r} must be letters, digits and . _ + - (it names a directory).")
    grid = data.get("grid", [])
    if not isinstance(grid, list) or not grid:
        _fail(path, "it has no [[grid]] block (envs = [...], variants = [...]).")
    if seeds is None:
        seeds = data.get("seeds", [0])
        if not isinstance(seeds, list):
            _fail(path, f"seeds must be a list of distinct non-negative integers such as [0, 1, 2], not {seeds!r}.")
    seeds = list(seeds)
    if not seeds or not all(isinstance(s, int) and s >= 0 for s in seeds) or len(set(seeds)) != len(seeds):
        _fail(path, f"seeds must be distinct non-negative integers, got {seeds!r}.")
    preset = preset or data.get("preset", "paper")
    steps = steps if steps is not None else data.get("steps")
    pairs = []
    for i, block in enumerate(grid):
        if not isinstance(block, dict) or set(block) - {"envs", "variants"} or not block.get("envs"):
            _fail(path, f"[[grid]] block {i + 1} needs envs = [...] and optionally variants = [...] (nothing else).")
        for key in ("envs", "variants"):
            if key in block and not isinstance(block[key], list):
                _fail(
                    path,
                    f"[[grid]] block {i + 1}: {key} must be a list of strings, such as {key} = "
                    f"[{json.dumps(str(block[key]))}], not the {type(block[key]).__name__} {block[key]!r}.",
                )
        for e in block["envs"]:
            if not isinstance(e, str) or rundir.env_dirname(e) in ("", ".", ".."):
                _fail(
                    path,
                    f"[[grid]] block {i + 1}: env {e!r} is not an environment id (it names a directory "
                    "of the runs, which must stay inside the experiment's directory).",
                )
        names = block.get("variants", list(variants))
        for v in names:
            if v not in variants:
                _fail(path, f"[[grid]] block {i + 1} uses variant {v!r}, which has no [variants.{v}] table.")
        pairs += [(e, v) for e in block["envs"] for v in names if (e, v) not in pairs]
    if only:
        keep = [(e, v) for e, v in pairs if any(_matches(pat, e, v) for pat in only)]
        if not keep:
            raise ConfigError(
                f"--only {' '.join(only)} matches none of {path.stem}'s task/variant pairs, e.g. "
                f"{pairs[0][0]}/{pairs[0][1]}. Use ENV, ENV/VARIANT or glob patterns such as '*/rnd'."
            )
        pairs = keep
    trials = []
    for env, v in pairs:
        for seed in seeds:
            kw = {**options, **variants[v], "env": env, "seed": seed}
            if kw.get("wandb") and kw.get("wandb_group") is None:  # a study's W&B runs land together
                kw["wandb_group"] = path.stem
            if steps is not None:
                kw["steps"] = steps
            try:
                cfg = make_config(preset, **kw)
                # a variant's own table names its policy's options; the shared [options] may hold any policy's
                check_policy_options(variants[v], cfg.algo, preset)
                validate(cfg)
            except TypeError as e:
                raise ConfigError(f"{path}: variant {v!r}: {e}.") from None
            except ConfigError as e:
                raise ConfigError(f"{path}: variant {v!r} on {env}: {e}") from None
            trials.append(Trial(env, v, seed, cfg))
    if order == "seed":
        trials.sort(key=lambda t: seeds.index(t.seed))  # stable: the grid's order within a seed
    return Experiment(path.stem, path, str(data.get("description", "")), tuple(trials))


def _matches(pattern: str, env: str, variant: str) -> bool:
    env_pat, _, var_pat = pattern.partition("/")
    return fnmatch.fnmatchcase(env, env_pat) and fnmatch.fnmatchcase(variant, var_pat or "*")


def config_changes(cfg: Config) -> dict:
    """The fields of ``cfg`` that differ from its preset's (what a trial's variant and options set), for
    display."""
    base = make_config(cfg.preset)
    return {
        f.name: getattr(cfg, f.name)
        for f in dataclasses.fields(Config)
        if f.name != "preset" and getattr(cfg, f.name) != getattr(base, f.name)
    }


# --------------------------------------------------------------------------------------------
# Configuration files: `maxentdp train --config FILE`
# --------------------------------------------------------------------------------------------


def write_config_file(cfg: Config, path: Path) -> None:
    """Write every field of ``cfg`` (preset included) as one JSON object, atomically (`maxentdp train --config`
    reads it back to the same configuration)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rundir.write_atomic(path, json.dumps(cfg.to_dict(), indent=1) + "\n")


def _bad_file(path, what: str) -> ConfigError:
    return ConfigError(
        f"--config {path}: {what} A configuration file is one JSON object of `maxentdp train` "
        'options written with underscores, e.g. {"env": "Hopper-v5", "steps": 100000, '
        '"auto_alpha": true} (a sweep writes one per trial; a run\'s config.json also works); '
        "options given on the command line override it."
    )


def _file_value(path, name: str, tp, v):
    """``v`` as the type of option ``name`` (``options.coerce``: float fields accept integers), or a ConfigError."""
    try:
        return coerce(tp, v)
    except WrongType as e:
        raise _bad_file(
            path, f"{name!r} is {json.dumps(v, default=str)}, but it must be {expected(e.kind, 'file')}."
        ) from None


def read_config_file(path) -> dict:
    """The options of a ``train --config`` file as ``{field: value}`` (typed like the command line's), or a
    one-paragraph ConfigError. The file is a JSON object of :class:`Config` fields (any subset, ``preset``
    included), or a run's config.json (its ``config`` member is used)."""
    try:
        text = Path(path).read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise _bad_file(path, f"it cannot be read ({getattr(e, 'strerror', None) or e}).") from None
    try:
        data = json.loads(text)
    except ValueError as e:
        raise _bad_file(path, f"it is not valid JSON ({e}).") from None
    if isinstance(data, dict) and isinstance(data.get("config"), dict) and "resolved" in data:
        data = data["config"]  # a run directory's config.json
    if not isinstance(data, dict):
        raise _bad_file(path, f"it holds a JSON {type(data).__name__}, not an object.")
    hints = typing.get_type_hints(Config)
    out = {}
    for k, v in data.items():
        if k not in hints:
            close = difflib.get_close_matches(str(k), list(hints), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise _bad_file(path, f"{k!r} is not a `maxentdp train` option{hint}.")
        out[k] = _file_value(path, k, hints[k], v)
    return out

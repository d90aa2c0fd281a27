"""Atomic, verifiable checkpoints without pickle.

A checkpoint is a directory ``checkpoints/step_000012345/`` with

* ``agent.msgpack`` - the whole :class:`~maxentdp.learner.AgentState` (flax.serialization msgpack),
* ``host.npz``     - replay buffer and environment physics state (numpy, no pickle),
* ``meta.json``    - a :class:`CheckpointMeta`: format and package version, step, SHA-256 of both files, host
  counters and RNG, the environment's state and the configuration that wrote it.

It is written to a temporary directory, fsync-ed and renamed into place, so a crash during a save
never touches the previous checkpoint. Loading verifies the checksums and falls back to the newest
valid checkpoint with a warning.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
import shutil
import warnings
from pathlib import Path

import numpy as np

from ._version import __version__
from .errors import CheckpointError, CheckpointMismatch
from .metric_names import RETIRED_COLUMNS

FORMAT_VERSION = 1
PREFIX = "step_"


@dataclasses.dataclass
class CheckpointMeta:
    """A checkpoint's ``meta.json``: written by :func:`save` alone, read by :func:`read_meta` alone.

    ``host``: the seed's host counters (``seat.HostCounters.to_meta``); ``rng``: the host RNG's bit-generator
    state; ``env``: the environment's saved state (``envs.get_state``; empty when none was saved); ``config``: the
    resolved configuration that wrote it (None in checkpoints older than that field); ``sha256``: of
    ``agent.msgpack`` and ``host.npz``. Keys this version does not know are kept in ``extra``.
    """

    step: int
    host: dict = dataclasses.field(default_factory=dict)
    rng: dict | None = None
    env: dict = dataclasses.field(default_factory=dict)
    config: dict | None = None
    format_version: int = FORMAT_VERSION
    package_version: str = __version__
    sha256: dict = dataclasses.field(default_factory=dict)
    extra: dict = dataclasses.field(default_factory=dict)

    _ORDER = ("format_version", "package_version", "step", "sha256", "host", "rng", "env", "config")

    def to_json(self) -> dict:
        """The file's object, keys in the order every version has written them (``config`` only when known)."""
        d = {k: getattr(self, k) for k in self._ORDER}
        if d["config"] is None:
            del d["config"]
        return {**d, **self.extra}

    @classmethod
    def from_json(cls, d: dict) -> CheckpointMeta:
        known = {k: d[k] for k in cls._ORDER if k in d}
        return cls(**known, extra={k: v for k, v in d.items() if k not in cls._ORDER})


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _write(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def save(ckpt_root: Path, meta: CheckpointMeta, agent_state, host_arrays: dict, keep: int) -> Path:
    """Write checkpoint ``meta.step`` atomically (``meta`` with the checksums of the files filled in) and prune
    to the ``keep`` newest. Returns its path."""
    from flax import serialization  # (imports JAX: only where a state is written or read, not to list them)

    ckpt_root, step = Path(ckpt_root), int(meta.step)
    final = ckpt_root / f"{PREFIX}{step:09d}"
    tmp = ckpt_root / f".tmp-{PREFIX}{step:09d}-{os.getpid()}"
    try:
        ckpt_root.mkdir(parents=True, exist_ok=True)
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir()
        agent_bytes = serialization.to_bytes(agent_state)
        buf = io.BytesIO()
        np.savez(buf, **host_arrays)
        host_bytes = buf.getvalue()
        _write(tmp / "agent.msgpack", agent_bytes)
        _write(tmp / "host.npz", host_bytes)
        meta = dataclasses.replace(
            meta,
            step=step,
            format_version=FORMAT_VERSION,
            package_version=__version__,
            sha256={"agent.msgpack": _sha(agent_bytes), "host.npz": _sha(host_bytes)},
        )
        _write(tmp / "meta.json", json.dumps(meta.to_json(), indent=1).encode())
        if final.exists():  # re-saving the same step (e.g. a stop right after a periodic save)
            shutil.rmtree(final)
        os.rename(tmp, final)
        fd = os.open(ckpt_root, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError as e:
        shutil.rmtree(tmp, ignore_errors=True)
        raise CheckpointError(
            f"Could not write the checkpoint of step {step} to {ckpt_root} ({e.strerror or e}). The run stopped "
            "rather than train on without checkpoints; free disk space or fix the directory's permissions, then "
            "continue with `maxentdp train --resume <run-dir>` from the last good checkpoint."
        ) from None
    for old in list_checkpoints(ckpt_root)[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    return final


def list_checkpoints(ckpt_root: Path) -> list[Path]:
    """Checkpoint directories, oldest first (temporary ones excluded)."""
    root = Path(ckpt_root)
    if not root.is_dir():
        return []
    return sorted(p for p in root.iterdir() if p.is_dir() and p.name.startswith(PREFIX))


def latest_step(ckpt_root: Path) -> int:
    """Step of the newest checkpoint directory (0 when none), from its name; its files are not checked."""
    found = list_checkpoints(ckpt_root)
    return int(found[-1].name[len(PREFIX) :]) if found else 0


def read_meta(path: Path) -> CheckpointMeta:
    """The :class:`CheckpointMeta` of the checkpoint directory ``path``; ValueError when meta.json is not one,
    CheckpointError when a newer format wrote it."""
    meta = json.loads((Path(path) / "meta.json").read_text())
    fv = meta.get("format_version") if isinstance(meta, dict) else None
    if not isinstance(fv, int) or not isinstance(meta.get("step"), int):
        raise ValueError("meta.json has no format_version or step")
    if fv > FORMAT_VERSION:
        raise CheckpointError(
            f"Checkpoint {path} has format version {fv}, written by maxentdp {meta.get('package_version')}; this is "
            f"maxentdp {__version__}, which reads format {FORMAT_VERSION} and older. Upgrade maxentdp to load it."
        )
    return CheckpointMeta.from_json(meta)


def _flat(tree, prefix: str = "") -> dict:
    """``{"/a/b": leaf}`` of a nested state dict (flax ``to_state_dict`` form)."""
    if isinstance(tree, dict):
        out = {}
        for k, v in tree.items():
            out.update(_flat(v, f"{prefix}/{k}"))
        return out
    return {prefix: tree}


def shape_problems(target_state, saved: dict) -> list[str]:
    """The arrays of a restored state dict ``saved`` whose shape (or presence) differs from ``target_state``'s,
    e.g. ``"/critic/params/Dense_0/kernel: (2, 3, 32) in the checkpoint, (3, 3, 32) expected"``. Flax restores
    an array of another shape without a word, so a checkpoint loaded for a different configuration (more
    critics, wider layers) would otherwise be trained or evaluated as if it fitted."""
    from flax import serialization  # (imports JAX: only where a state is written or read, not to list them)

    want, have = _flat(serialization.to_state_dict(target_state)), _flat(saved)
    out = [f"{k}: missing in the checkpoint" for k in want if k not in have]
    out += [f"{k}: in the checkpoint, not expected" for k in have if k not in want]
    out += [
        f"{k}: {tuple(np.shape(have[k]))} in the checkpoint, {tuple(np.shape(v))} expected"
        for k, v in want.items()
        if k in have and np.shape(have[k]) != np.shape(v)
    ]
    return out


def _load_one(path: Path, target_state, with_host: bool):
    from flax import serialization  # (imports JAX: only where a state is written or read, not to list them)

    meta = read_meta(path)
    agent_bytes = (path / "agent.msgpack").read_bytes()
    if _sha(agent_bytes) != meta.sha256["agent.msgpack"]:
        raise ValueError("agent.msgpack checksum mismatch")
    saved = serialization.msgpack_restore(agent_bytes)
    target_dict = serialization.to_state_dict(target_state)
    # Fields added to the state after a checkpoint was written, unused (None) by its configuration.
    for name, value in target_dict.items():
        if value is None and isinstance(saved, dict):
            saved.setdefault(name, None)
    # Held actor metrics (--policy-delay > 1) that a policy no longer reports (metric_names.RETIRED_COLUMNS): only
    # logged, never trained on, so dropped.
    held, want = (saved.get("actor_metrics") if isinstance(saved, dict) else None), target_dict.get("actor_metrics")
    if isinstance(held, dict) and isinstance(want, dict):
        for k in [k for k in held if k not in want and k in RETIRED_COLUMNS]:
            del held[k]
    problems = shape_problems(target_state, saved)
    if problems:  # a sound checkpoint (its checksum holds) of another configuration: no older one is tried
        raise CheckpointMismatch(
            f"Checkpoint {path} does not fit the configuration in config.json: its arrays have other shapes "
            f"({'; '.join(problems[:3])}{'; ...' if len(problems) > 3 else ''}). config.json was edited, or "
            "another run wrote into this directory. Restore config.json to the configuration the checkpoint "
            "was written with (its meta.json records it), or start a new run.",
            path,
            meta,
            problems,
        )
    state = serialization.from_state_dict(target_state, saved)
    host = {}
    if with_host:
        host_bytes = (path / "host.npz").read_bytes()
        if _sha(host_bytes) != meta.sha256["host.npz"]:
            raise ValueError("host.npz checksum mismatch")
        with np.load(io.BytesIO(host_bytes), allow_pickle=False) as z:
            host = {k: z[k] for k in z.files}
    return meta, state, host


def load_latest(ckpt_root: Path, target_state, with_host: bool = True, _relist: bool = True):
    """(meta, agent_state, host_arrays) of the newest valid checkpoint; warns about broken ones.

    A checkpoint that disappears while it is read was pruned by the run writing the directory (``eval`` of
    a live run): the newer one that replaced it is read instead, without a warning."""
    ckpts = list_checkpoints(ckpt_root)
    if not ckpts:
        raise CheckpointError(
            f"No checkpoint found in {ckpt_root}. The run may have stopped before its first "
            "save; start it again without --resume (with --overwrite to replace it)."
        )
    for path in reversed(ckpts):
        try:
            return _load_one(path, target_state, with_host)
        except CheckpointError:
            raise
        except Exception as e:  # truncated, corrupted, missing file
            if not path.exists() and _relist:
                return load_latest(ckpt_root, target_state, with_host, _relist=False)
            warnings.warn(
                f"Checkpoint {path.name} is unreadable ({type(e).__name__}: {e}); trying an older one.", stacklevel=2
            )
    raise CheckpointError(
        f"Every checkpoint in {ckpt_root} is unreadable (truncated or corrupted). Start the run "
        "again without --resume, with --overwrite to set the broken one aside."
    )

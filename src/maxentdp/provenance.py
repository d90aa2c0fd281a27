"""What a run was made with: the git commit of the code, the versions of the packages that decide its numbers,
and the machine (saved in every run's ``config.json``).

A seed fixes a run only together with these: the same seed and configuration give bitwise-identical results
on the same machine and versions, but XLA compiles for the CPU it runs on and MuJoCo's releases need not
compute the physics to the same bits, so on another processor or with another MuJoCo (both measured; another
jaxlib likewise) a run follows another trajectory within a few thousand updates (docs/reliability.md;
docs/results/mujoco-100k.md).
"""

from __future__ import annotations

import os
import platform
import subprocess
from importlib import metadata
from pathlib import Path

import jax

# The distributions whose versions change a run's numbers (maxentdp's own version is saved beside them).
PACKAGES = ("jax", "jaxlib", "flax", "optax", "numpy", "gymnasium", "mujoco")


def git_commit() -> dict:
    """``git_commit`` and ``git_dirty`` of the checkout this package runs from (both None outside git)."""
    here = Path(__file__).resolve().parent
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5)
        dirty = subprocess.run(["git", "status", "--porcelain"], cwd=here, capture_output=True, text=True, timeout=5)
        if sha.returncode == 0:
            return {"git_commit": sha.stdout.strip(), "git_dirty": bool(dirty.stdout.strip())}
    except (OSError, subprocess.SubprocessError):
        pass
    return {"git_commit": None, "git_dirty": None}


def package_versions() -> dict[str, str | None]:
    """The installed version of each of :data:`PACKAGES` (None for one that is not installed)."""
    versions = {}
    for name in PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def _cpuinfo(field: str) -> str | None:
    """The value of the first ``field`` line of ``/proc/cpuinfo`` (None where there is none or it cannot be read)."""
    try:
        with open("/proc/cpuinfo") as f:
            return next((line.split(":", 1)[1].strip() for line in f if line.startswith(field)), None)
    except OSError:
        return None


def cpu_model() -> str:
    """The processor's name: ``model name`` of ``/proc/cpuinfo`` on Linux, else what :mod:`platform` knows."""
    name = _cpuinfo("model name")
    return name if name is not None else platform.processor() or platform.machine() or "unknown"


#: The vector instruction sets XLA's CPU code generation depends on (``flags`` of ``/proc/cpuinfo``): two
#: processors with the same name can differ in them, and then in a run's last bits (docs/results/fast-preset.md).
ISA = (
    *("sse4_2", "avx", "avx2", "fma", "f16c"),
    *("avx512f", "avx512bw", "avx512vl", "avx512_bf16", "avx512_vnni", "amx_tile", "amx_bf16"),
)


def cpu_isa() -> list[str]:
    """Which of :data:`ISA` the processor has, in that order (empty where ``/proc/cpuinfo`` cannot be read)."""
    flags = set((_cpuinfo("flags") or "").split())
    return [name for name in ISA if name in flags]


def machine() -> dict:
    """The host and the JAX devices a run computes on."""
    devices = jax.devices()
    return {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu": cpu_model(),
        "cpu_isa": cpu_isa(),
        "cpu_count": _cpu_count(),
        # XLA's thread pools set the order of its reductions, so a seed reproduces a run only with the same flags
        # (`maxentdp sweep --pin` sets them; docs/reliability.md)
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "jax_backend": jax.default_backend(),
        "devices": sorted({d.device_kind for d in devices}),
        "device_count": len(devices),
    }


def _cpu_count() -> int:
    """The cores this process may use (its affinity mask on Linux)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def provenance() -> dict:
    """Everything above, as ``config.json`` holds it: ``git_commit``, ``git_dirty``, ``packages``, ``machine``."""
    return {**git_commit(), "packages": package_versions(), "machine": machine()}

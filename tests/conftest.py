import dataclasses
import os
import shutil
import sys
import tempfile

import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "envs"))
os.environ["PYTHONPATH"] = os.pathsep.join([os.path.join(HERE, "envs"), os.environ.get("PYTHONPATH", "")])


def pytest_configure(config):
    """One persistent JAX compilation cache for the run, its subprocesses and the next runs.

    Most of the suite's time is XLA compiling the same tiny agents again, in test after test and in every
    training subprocess; with the cache, each distinct computation is compiled once and then read from disk
    (a cached executable is the one XLA would compile, so results are unchanged). It lives in pytest's cache
    directory (`.pytest_cache/d/jax-compilation`, kept between runs: the edit-test loop reuses it), or in a
    temporary directory removed at the end when pytest's cache is off (`-p no:cacheprovider`). An existing
    `JAX_COMPILATION_CACHE_DIR` is respected; set it empty to run without a cache.
    """
    if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
        if getattr(config, "cache", None) is not None:
            path = str(config.cache.mkdir("jax-compilation"))
        else:
            path = tempfile.mkdtemp(prefix="maxentdp-jax-cache-")
            config.add_cleanup(lambda: shutil.rmtree(path, ignore_errors=True))
        os.environ["JAX_COMPILATION_CACHE_DIR"] = path
    # Cache every computation, however small or quick to compile (the defaults skip those under 1 s).
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "-1")
    if "jax" in sys.modules:  # imported before this hook (a plugin): its flags were read already
        import jax

        jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"] or None)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)


MAX_WORKERS = 4


def pytest_xdist_auto_num_workers(config):
    """`-n auto`: one worker per usable core, at most MAX_WORKERS.

    Each worker is a JAX process with its own thread pool, and many tests start training subprocesses of
    their own (a training process of the study holds ~0.7 GB resident), so on a large machine more workers
    would mostly add memory.
    """
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    return max(1, min(cores, MAX_WORKERS))


# Tiny networks and estimators: the agent's functions compile and run in seconds.
TINY_NETS = dict(
    actor_hidden=(32, 32),
    time_hidden=(16, 16),
    fourier_features=8,
    critic_hidden=(32, 32),
    batch_size=16,
    qne_candidates=8,
    logprob_samples=3,
    logprob_steps=4,
    diffusion_steps=5,
)


def tiny_pendulum_learner(**options):
    """The setup of the one-update tests: a Learner of the paper preset with TINY_NETS on Pendulum-v1 (batch 8, T = 4)
    and ``options``, its initial state, 8 random observations and a key."""
    import jax

    from maxentdp.config import make_config
    from maxentdp.learner import Learner

    over = {**TINY_NETS, "env": "Pendulum-v1", "batch_size": 8, "diffusion_steps": 4}
    agent = Learner(make_config("paper", **{**over, **options}), 3, 1)
    obs = jax.random.normal(jax.random.PRNGKey(1), (8, 3))
    return agent, agent.init(jax.random.PRNGKey(0)), obs, jax.random.PRNGKey(2)


def two_mode_q(a, modes, sig: float, alpha: float):
    """Q with Q / alpha = log(N(a; c_1, sig^2 I) + N(a; c_2, sig^2 I)) up to a constant: its Boltzmann policy is the
    even two-mode mixture with means ``modes`` (2, d). ``a`` (..., d) -> (...)."""
    import jax
    import jax.numpy as jnp

    sq = jnp.sum((a[..., None, :] - modes) ** 2, -1)
    return alpha * jax.scipy.special.logsumexp(-sq / (2 * sig**2), axis=-1)


def two_mode_posterior_noise(a_t, ab, modes, sig: float):
    """The exact target noise of that policy, E[eps | a_t] = sum_i r_i(a_t) sqrt(1-ab) (a_t - sqrt(ab) c_i) /
    (ab sig^2 + 1 - ab), with the responsibilities r_i(a_t) proportional to N(a_t; sqrt(ab) c_i, (ab sig^2 + 1 - ab)
    I). ``a_t`` (B, d), ``ab`` (B, 1) -> (exact (B, d), r (B, 2), each mode's noise (B, 2, d))."""
    import jax
    import jax.numpy as jnp

    v = ab * sig**2 + 1 - ab  # (B, 1): the variance of a_t under one mode
    log_r = -jnp.sum((a_t[:, None, :] - jnp.sqrt(ab)[:, None, :] * modes) ** 2, -1) / (2 * v)
    r = jax.nn.softmax(log_r, axis=-1)
    per_mode = jnp.sqrt(1 - ab)[:, None, :] * (a_t[:, None, :] - jnp.sqrt(ab)[:, None, :] * modes) / v[:, None, :]
    return jnp.sum(r[..., None] * per_mode, axis=1), r, per_mode


def for_sac(options: dict) -> dict:
    """``options`` without those the diffusion policy alone reads: ``--algo sac`` refuses them when given."""
    from maxentdp.policies.diffusion_options import DiffusionOptions

    own = {f.name for f in dataclasses.fields(DiffusionOptions)}
    return {k: v for k, v in options.items() if k not in own}


# ... with tiny budgets: the trainer is exercised end to end in seconds (keyword form, for `make_config`).
TINY = dict(
    TINY_NETS,
    start_steps=50,
    eval_every=100,
    eval_episodes=2,
    eval_candidates=3,
    log_every=50,
    checkpoint_every=100,
)


def as_args(options: dict) -> list[str]:
    """`make_config` keywords as `maxentdp train` options: `actor_hidden=(32, 32)` -> `--actor-hidden 32,32`."""
    args = []
    for key, value in options.items():
        text = ",".join(map(str, value)) if isinstance(value, tuple) else str(value)
        args += ["--" + key.replace("_", "-"), text]
    return args


# The same on the command line, with tiny RND networks and no progress bar.
TINY_ARGS = [*as_args(TINY), *as_args(dict(rnd_hidden=(32,), rnd_embed=8)), "--no-progress"]


def last_step(rd) -> int:
    """The step of a run directory's last ``metrics.csv`` row (-1 while it has none or cannot be read)."""
    try:
        lines = (rd / "metrics.csv").read_text().splitlines()
    except OSError:
        return -1
    cells = lines[-1].split(",") if len(lines) > 1 else []
    return int(cells[0]) if cells and cells[0].isdigit() else -1


def tb_events(run_dir):
    """Every event in a run's TensorBoard files (TFRecord framing parsed with tensorboardX's protobufs)."""
    import struct
    from pathlib import Path

    from tensorboardX.proto import event_pb2

    for f in (Path(run_dir) / "tb").glob("events.out.tfevents.*"):
        data, i = f.read_bytes(), 0
        while i + 12 <= len(data):
            (n,) = struct.unpack("<Q", data[i : i + 8])
            yield event_pb2.Event.FromString(data[i + 12 : i + 12 + n])
            i += 12 + n + 4


# ----------------------------------------------------------------------------------------------
# Longest tests first, spread over the workers
# ----------------------------------------------------------------------------------------------


def import_benchmark(name: str):
    """The module ``benchmarks/<name>.py`` (the benchmarks are scripts, not a package): imported with the
    benchmarks directory on the path for the import only (a script imports its siblings, as fidelity.py does)."""
    import importlib

    sys.path.insert(0, os.path.join(os.path.dirname(HERE), "benchmarks"))
    try:
        return importlib.import_module(name)
    finally:
        sys.path.pop(0)


#: The suite's longest tests (node id without parameters) and their seconds in the clean-clone `.ci/run` of
#: 2026-12-18 on a slow 2-core VM (`--durations`; a parametrised test: about its average case). Only their order
#: matters; a test missing here runs in collection order after them.
LONGEST_S = {
    "tests/test_learning.py::test_fast_preset_learns_pendulum": 475,
    "tests/test_multigoal.py::test_maxentdp_heads_for_at_least_three_goals": 231,  # alone, 2026-12-21
    "tests/test_sweep.py::test_local_sweep_killed_midway_resumes_retries_and_skips": 174,
    "tests/test_fidelity.py::test_fidelity_runs_on_a_checkpoint": 126,
    "tests/test_learning.py::test_sac_baseline_learns_pendulum": 118,
    "tests/test_multiseed.py::test_seeds_match_separate_runs_and_resume": 104,
    "tests/test_agent.py::test_seeds_mapped_one_after_the_other_equal_the_vmapped_seeds": 98,
    "tests/test_sweep.py::test_vectorized_seeds_sweep_and_group_resume": 69,
    "tests/test_reliability.py::test_killed_or_stopped_run_resumes_to_the_uninterrupted_result": 60,
    "tests/test_train.py::test_the_extensions_log_checkpoint_and_resume": 30,
    "tests/test_cli.py::test_train_resume_extend_and_eval": 57,
    # measured in the fast tier on 2026-12-20 (2-core VM), before they moved to the slow tier
    "tests/test_train.py::test_resume_continues_exactly": 30,
    "tests/test_multigoal.py::test_rollouts_of_a_trained_policy_end_as_the_env_says": 47,
    "tests/test_agent.py::test_blocked_and_flat_layouts_make_the_same_update": 23,
    "tests/test_reliability2.py::test_sigterm_during_a_long_evaluation_stops_within_seconds": 34,
    "tests/test_agent.py::test_bfloat16_products_round_the_operands_and_stay_close_to_float32": 34,
}


def spread_longest_first(ids: list[str], cost: dict[str, float], workers: int) -> list[int]:
    """A permutation of ``range(len(ids))`` for pytest-xdist's ``worksteal`` scheduler with ``workers`` workers.

    ``worksteal`` hands worker k the k-th of ``workers`` contiguous blocks of the collection (block sizes as
    ``len // workers`` of what is left) and later moves tests from the end of the longest queue to an idle
    worker. So the tests named in ``cost`` (looked up without their ``[parameters]``) are dealt to the blocks
    longest first, each to the block with the least cost so far (the LPT rule), and start their blocks; the
    other tests fill the blocks in collection order (each module's tests stay together, so module fixtures
    are built once). The last tests to run are then short ones, which stealing balances, instead of a long
    test that one worker runs while the other waits.
    """
    base = [i.split("[", 1)[0] for i in ids]
    longest = sorted((j for j, b in enumerate(base) if b in cost), key=lambda j: -cost[base[j]])
    rest = [j for j, b in enumerate(base) if b not in cost]
    sizes, left = [], len(ids)
    for k in range(workers):
        sizes.append(left // (workers - k))
        left -= sizes[-1]
    blocks, load = [[] for _ in range(workers)], [0.0] * workers
    for j in longest:
        open_ = [k for k in range(workers) if len(blocks[k]) < sizes[k]]
        k = min(open_, key=lambda k: load[k])
        blocks[k].append(j)
        load[k] += cost[base[j]]
    order = []
    for k in range(workers):
        take = sizes[k] - len(blocks[k])
        order += blocks[k] + rest[:take]
        rest = rest[take:]
    return order


@pytest.hookimpl(trylast=True)  # after -m and -k have deselected: the blocks are of the tests that run
def pytest_collection_modifyitems(config, items):
    """Longest tests first, spread over the xdist workers (:func:`spread_longest_first`, made for the
    ``--dist=worksteal`` of pyproject.toml; a worker cannot see the ``--dist`` it was started with); a
    one-process run keeps collection order. Every worker collects and reorders alike, as xdist requires."""
    workerinput = getattr(config, "workerinput", None)
    if workerinput is None:
        return
    order = spread_longest_first([i.nodeid for i in items], LONGEST_S, int(workerinput["workercount"]))
    items[:] = [items[j] for j in order]

"""Run an experiment's trials as `maxentdp train` processes, locally or as Ray tasks; restartable.

Each trial is one ordinary run directory ``RUNS_DIR/<experiment>/<env>/<variant>/seed<k>`` (the layout
is :mod:`maxentdp.rundir`'s). A new trial gets its configuration as a file, ``configs/<trial>.json`` in the
experiment's directory, and runs ``maxentdp train --config FILE --run-dir DIR``. A trial whose newest
checkpoint reached its step budget is skipped; one with a checkpoint is resumed (from the configuration
saved in its run directory); one that fails is retried (resuming) up to ``retries`` times; a configuration
error (exit status 2) is not retried. The sweep's own state is only what is on disk, so rerunning the
same command after a crash, a Ctrl-C or a lost node continues where it stopped. With
``vectorize`` the seeds of a task-variant share one ``train --seeds`` process (same directories).

On a Ray cluster (``--backend ray --address ...``, docs/cluster.md) the runs directory must be one file system
that every node sees at the same path: the sweep checks it on start (one probe task per node) and refuses
with one paragraph when a node cannot see or write it. Each attempt of a trial is recorded (its node, the
step it started from, how it ended) in ``sweep.json`` and the trial's ``trial.json``; a trial whose node is
lost is retried (resuming from its newest checkpoint on another node) like a failed one, up to ``retries``
times, once the lost attempt's process has let go of the run directory's lock.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import enum
import json
import logging
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from . import checkpoint as ckpt
from . import rundir
from .errors import ConfigError, RunDirError
from .experiments import Experiment, Trial, write_config_file
from .metric_names import EVAL_RETURN

EXIT_CONFIG = 2  # `maxentdp train` exit status for a user/configuration error (never retried)


def reached_step(run_dir: Path) -> int:
    """Step of the newest checkpoint of a run directory (0 when none)."""
    return ckpt.latest_step(Path(run_dir) / rundir.CHECKPOINTS_DIR)


def trial_command(trial: Trial, exp_dir: Path) -> list[str]:
    """`maxentdp train` arguments of a trial: a new run from its configuration file (see
    :func:`write_trial_config`), or a resume when a checkpoint exists."""
    run_dir = trial.run_dir(exp_dir)
    if reached_step(run_dir) > 0:
        return ["train", "--resume", str(run_dir), "--steps", str(trial.config.steps), "--no-progress"]
    # a directory without any checkpoint holds nothing worth keeping but is moved aside, not deleted
    config = rundir.trial_config(exp_dir, trial.env, trial.variant, trial.seed)
    return ["train", "--config", str(config), "--run-dir", str(run_dir), "--overwrite", "--no-progress"]


def group_command(trials: list[Trial], exp_dir: Path) -> list[str] | None:
    """`maxentdp train --seeds` arguments for all seeds of one task-variant (``--vectorize-seeds``).

    A fresh group starts with ``--seeds`` from the group's configuration file; a group written by an earlier
    ``--seeds`` run with a checkpoint in every seed resumes as a whole; anything else (seeds run or resumed
    apart) returns None: the seeds then run as separate trials, each of which is an ordinary run directory.
    """
    seeds = [t.seed for t in trials]
    steps = trials[0].config.steps
    dirs = [t.run_dir(exp_dir) for t in trials]
    group_dir = dirs[0].parent
    if (group_dir / rundir.SEEDS_FILE).is_file():
        try:
            same = rundir.seed_group(group_dir) == seeds
        except RunDirError:  # an unreadable seeds.json: run the seeds apart
            same = False
        if same and all(reached_step(d) > 0 for d in dirs):
            return ["train", "--resume", str(group_dir), "--steps", str(steps), "--no-progress"]
        return None
    if group_dir.exists() and not rundir.is_empty(group_dir):
        return None
    config = rundir.trial_config(exp_dir, trials[0].env, trials[0].variant)
    return [
        "train",
        "--config",
        str(config),
        "--seeds",
        ",".join(map(str, seeds)),
        "--run-dir",
        str(group_dir),
        "--no-progress",
    ]


def write_trial_config(unit: list[Trial], exp_dir: Path) -> Path:
    """Write the configuration file that :func:`trial_command` (one trial) or :func:`group_command` (the
    seeds of one task-variant: the first seed's configuration, whose seed ``--seeds`` replaces) pass."""
    t = unit[0]
    path = rundir.trial_config(exp_dir, t.env, t.variant, t.seed if len(unit) == 1 else None)
    write_config_file(t.config, path)
    return path


STOP_FILE = rundir.STOP_FILE  # in a sweep's logs directory: its running Ray trials stop when it appears
NODE_SUFFIX = ".node.json"  # beside a trial's log: where its current Ray attempt runs (written by the task)
LOCK_WAIT_S = 300.0  # a trial waits this long for a lost attempt's process to release its run directory
STORAGE_PROBE_S = 120.0  # how long the storage check waits for each node's probe task


def _parent_death_signal():
    """A ``preexec_fn`` (Linux) that makes the trial receive SIGTERM, and so checkpoint and stop, when the thread
    that started it dies: a sweep or a Ray worker killed outright leaves no orphan trial writing its run
    directory. None where ``prctl`` is not available."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        import ctypes

        prctl = ctypes.CDLL(None, use_errno=True).prctl  # resolved here: the forked child only calls it
    except (OSError, AttributeError):
        return None
    parent = os.getpid()

    def preexec():
        prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG
        if os.getppid() != parent:  # the parent died before the call: stop now (nothing is written yet)
            os._exit(130)

    return preexec


def core_slots(parallel: int, cores) -> list[tuple[int, ...]]:
    """``--pin``: the cores of this process's affinity mask dealt into ``parallel`` equal, disjoint slots (the
    ones left over go unused), one per trial running at once. Raises ConfigError when there are fewer cores than
    slots."""
    cores = sorted(cores)
    if parallel > len(cores):
        raise ConfigError(
            f"--pin gives each of the --parallel={parallel} trials its own cores, and this process may run on "
            f"{len(cores)} ({', '.join(map(str, cores))}). Lower --parallel to at most {len(cores)}, or leave "
            "--pin out."
        )
    n = len(cores) // parallel
    return [tuple(cores[i * n : (i + 1) * n]) for i in range(parallel)]


def thread_env(n_cores: int) -> dict:
    """The environment of a trial pinned to ``n_cores`` cores: XLA's CPU thread pool sized to them (one core: no
    Eigen thread pool at all), added to any ``XLA_FLAGS`` already set."""
    flags = f"--xla_cpu_multi_thread_eigen={'false' if n_cores == 1 else 'true'} intra_op_parallelism_threads={n_cores}"
    return {"XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} {flags}".strip()}


def _pinned(preexec, cores):
    """``preexec`` (or nothing), then the child's CPU affinity set to ``cores`` (None: unchanged)."""
    if cores is None:
        return preexec

    def f():
        if preexec is not None:
            preexec()
        os.sched_setaffinity(0, cores)

    return f


def run_trial_process(
    args: list[str],
    log_path: str,
    procs: set | None = None,
    stop_file: str | None = None,
    where: str = "",
    env: dict | None = None,
    cores: tuple[int, ...] | None = None,
) -> int:
    """Run ``python -m maxentdp ARGS`` (this machine's python), output appended to ``log_path``; exit status.

    The trial is stopped cleanly (SIGTERM: it checkpoints) when this process is cancelled or, checked every
    second, when ``stop_file`` exists, and (Linux) when this process dies. ``where`` (e.g. the Ray node) goes
    into the log's header line; ``env``: variables added to this process's environment; ``cores``: the CPU
    affinity the trial runs with (Linux; ``--pin``)."""
    cmd = [sys.executable, "-m", "maxentdp", *args]
    if cores is not None:
        where = f"{where} cores {','.join(map(str, cores))}".strip()
    Path(log_path).parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "a") as log:
        log.write(f"\n=== {time.strftime('%Y-%m-%d %H:%M:%S')}{f' {where}' if where else ''} {' '.join(cmd)}\n")
        log.flush()
        proc = subprocess.Popen(
            cmd,
            stdout=log,
            stderr=subprocess.STDOUT,
            env={**os.environ, **env} if env else None,
            preexec_fn=_pinned(_parent_death_signal(), cores),
        )
        if procs is not None:
            procs.add(proc)
        try:
            while True:  # wake up every second, so that a cancellation (Ray raises it in Python) gets through
                try:
                    return proc.wait(timeout=1.0)
                except subprocess.TimeoutExpired:
                    if stop_file is not None and os.path.exists(stop_file):
                        stop_process(proc)
                        return proc.wait()
        except BaseException:  # this process is stopping (Ray cancelled the task): stop the trial cleanly
            stop_process(proc)
            raise
        finally:
            if procs is not None:
                procs.discard(proc)


def stop_process(proc: subprocess.Popen, timeout: float = 120.0) -> None:
    """SIGTERM (the trial writes a checkpoint and exits 130), then SIGKILL if it does not stop in time."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()


def stop_on_sigterm() -> None:
    """SIGTERM stops the sweep like Ctrl-C: running trials checkpoint and stop, the status is saved."""

    def handler(signum, frame):
        raise KeyboardInterrupt

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, handler)


def _node_info() -> dict:
    """The Ray node this task runs on: its id, IP address and host name (and this worker's PID)."""
    import ray

    return {
        "node": ray.get_runtime_context().get_node_id(),
        "node_ip": ray.util.get_node_ip_address(),
        "host": socket.gethostname(),
        "pid": os.getpid(),
    }


def _node_name(info: dict | None) -> str:
    if not info or not info.get("node"):
        return "an unknown node"
    return f"node {info['node'][:12]} ({info.get('node_ip', '?')}, host {info.get('host', '?')})"


def gpu_memory_env(gpus: float) -> dict:
    """Environment of a trial holding a fraction of a GPU: JAX takes 75% of a GPU's memory by default, so two
    trials sharing one would not both start; each gets its share (90% of it, for the CUDA context) instead.
    An ``XLA_PYTHON_CLIENT_MEM_FRACTION`` or ``XLA_PYTHON_CLIENT_PREALLOCATE`` already set on the node is kept."""
    if not 0 < gpus < 1 or {"XLA_PYTHON_CLIENT_MEM_FRACTION", "XLA_PYTHON_CLIENT_PREALLOCATE"} & set(os.environ):
        return {}
    return {"XLA_PYTHON_CLIENT_MEM_FRACTION": f"{0.9 * gpus:.3f}"}


def _ray_trial(args: list[str], log: str, exp_dir: str, gpus: float = 0.0) -> dict:
    """A Ray task: on the worker, with its own python; the runs dir must be on a shared file system.

    It first writes where it runs beside the log (so that the sweep can name the node if the node is lost)
    and checks that it sees the experiment's directory; besides Ray's cancellation, it watches the sweep's
    stop file (next to the log), which the sweep writes when it is stopped: a cancellation does not always
    reach a running task's Python. Returns the node and the trial's exit status (None with an ``error``)."""
    info = _node_info()
    copy = Path(exp_dir) / rundir.EXPERIMENT_COPY
    if not copy.is_file():
        return {
            **info,
            "exit": None,
            "error": f"{_node_name(info)} cannot see the runs directory: {copy}, which the sweep wrote, is "
            "not there (the runs directory must be shared by every node; docs/cluster.md)",
        }
    try:
        Path(log).parent.mkdir(parents=True, exist_ok=True)
        rundir.write_atomic(Path(log).with_name(Path(log).stem + NODE_SUFFIX), json.dumps(info))
    except OSError as e:
        return {**info, "exit": None, "error": f"{_node_name(info)} cannot write the runs directory ({e})"}
    where = f"on {_node_name(info)}"
    stop = str(Path(log).parent / STOP_FILE)
    rc = run_trial_process(args, log, stop_file=stop, where=where, env=gpu_memory_env(gpus))
    return {**info, "exit": rc}


def _probe_storage(exp_dir: str, token: str) -> dict:
    """A Ray task pinned to one node: does this node see the file the sweep wrote in the experiment's directory,
    and can it write one there itself? Returns the node and the problem (None when there is none)."""
    info = _node_info()
    driver_file = Path(exp_dir) / f"{rundir.TMP_PREFIX}probe-{token}"
    try:
        seen = driver_file.read_text()
    except OSError as e:
        return {**info, "problem": f"cannot see the file the sweep wrote there ({driver_file}: {e.strerror or e})"}
    if seen != token:
        return {**info, "problem": f"sees another file at {driver_file} than the one the sweep wrote"}
    mine = Path(exp_dir) / f"{rundir.TMP_PREFIX}probe-{token}-{info['node']}"
    try:
        mine.write_text(token)
    except OSError as e:
        return {**info, "problem": f"cannot write there ({mine}: {e.strerror or e})"}
    return {**info, "problem": None, "file": str(mine)}


# ------------------------------------------------------------------------------------------------
# Backends: submit(args, log) -> handle; wait() -> [(handle, result)] of finished ones, where a result
# is {"exit": status or None, "error": text (when exit is None), "lost": bool, "node", "node_ip", "host"}
# ------------------------------------------------------------------------------------------------


class LocalBackend:
    """Trials as processes of this machine, ``parallel`` at a time; with ``pin`` each runs on its own slot of
    :func:`core_slots` with XLA's threads sized to it (:func:`thread_env`)."""

    def __init__(self, parallel: int, pin: bool = False):
        self.pool = cf.ThreadPoolExecutor(max_workers=parallel)
        self.capacity = parallel
        self.futures = {}
        self.procs = set()
        self.host = socket.gethostname()
        self.slots = None
        if pin:
            self.slots = queue.SimpleQueue()
            for slot in core_slots(parallel, os.sched_getaffinity(0)):
                self.slots.put(slot)

    def _run(self, args: list[str], log: str) -> int:
        if self.slots is None:
            return run_trial_process(args, log, self.procs)
        slot = self.slots.get()  # one is free: at most `parallel` trials run, and each gives its slot back
        try:
            return run_trial_process(args, log, self.procs, env=thread_env(len(slot)), cores=slot)
        finally:
            self.slots.put(slot)

    def submit(self, args: list[str], log: Path):
        fut = self.pool.submit(self._run, args, str(log))
        self.futures[fut] = args
        return fut

    def where(self, handle) -> dict:
        return {"host": self.host}

    def wait(self, timeout: float | None = None):
        done, _ = cf.wait(list(self.futures), timeout=timeout, return_when=cf.FIRST_COMPLETED)
        out = []
        for fut in done:
            self.futures.pop(fut)
            try:
                out.append((fut, {"exit": fut.result(), "host": self.host}))
            except Exception as e:  # the launcher itself failed (e.g. no such python)
                out.append((fut, {"exit": None, "error": f"launch failed: {type(e).__name__}: {e}", "host": self.host}))
        return out

    def close(self):
        for fut in self.futures:
            fut.cancel()
        for proc in list(self.procs):  # only while stopping early: running trials checkpoint and exit
            stop_process(proc)
        self.pool.shutdown(wait=True, cancel_futures=True)


def _ray_error(e: BaseException) -> str:
    """The exception's type and first sentence (Ray's messages run on for lines)."""
    first = (str(e).strip().splitlines() or [""])[0].split(". ")[0].rstrip(".")
    return f"{type(e).__name__}: {first[:200]}"


def _check_reachable(address: str, timeout: float = 10.0) -> None:
    """Raise ConnectionError at once when nothing listens at a ``HOST:PORT`` address (``ray.init`` would wait for
    minutes); other forms (``auto``, ``ray://...``) are left to Ray."""
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit() or "/" in address:
        return
    with socket.create_connection((host.strip("[]") or "127.0.0.1", int(port)), timeout=timeout):
        pass


class RayBackend:
    """Each trial is a Ray task with ``cpus``/``gpus`` (and custom ``resources``); Ray places it on any node
    that has them."""

    def __init__(self, address: str | None, cpus: float, gpus: float, resources: dict | None = None):
        try:
            import ray
        except ImportError:
            raise ConfigError(
                "--backend ray needs Ray: `pip install 'maxentdp[ray]'` (or `pip install ray`) on "
                "this machine and on every node of the cluster."
            ) from None
        self.ray = ray
        self.started = not ray.is_initialized()
        self.cluster = bool(address)  # joined an existing cluster (else: a Ray instance of its own, one node)
        if self.started:
            try:
                if address:
                    _check_reachable(address)
                    ray.init(address=address, log_to_driver=False, logging_level=logging.WARNING)
                else:  # a local Ray instance on this machine
                    ray.init(include_dashboard=False, log_to_driver=False)
            except Exception as e:  # no cluster there, a refused token, a version mismatch, ...
                raise ConfigError(
                    f"Cannot {'connect to the Ray cluster at ' + address if address else 'start Ray'} "
                    f"({_ray_error(e)}). Start the cluster first (`ray start --head` on the head node, "
                    "`ray start --address=HEAD_IP:PORT` on the others; docs/cluster.md), give its address "
                    "(`--address auto` on one of its nodes, or HEAD_IP:PORT), and install the same Ray version "
                    "everywhere; a cluster with token authentication also needs its token on this machine."
                ) from None
        self.cpus, self.gpus, self.resources = cpus, gpus, dict(resources or {})
        self._task = ray.remote(num_cpus=cpus, num_gpus=gpus, resources=self.resources or None, max_retries=0)(
            _ray_trial
        )
        stop_on_sigterm()  # ray.init replaces the SIGTERM handler with one that aborts the driver
        self.capacity = None  # Ray queues the tasks; its resources decide how many run at once
        self.refs = {}
        self.stop_files = set()

    def nodes(self) -> list[dict]:
        """The cluster's live nodes: id, IP address and total resources."""
        return [
            {"node": n["NodeID"], "node_ip": n.get("NodeManagerAddress"), "resources": n.get("Resources", {})}
            for n in self.ray.nodes()
            if n.get("Alive")
        ]

    def fits(self, node: dict) -> bool:
        """Whether a node has, in total, the resources of one trial."""
        have = node["resources"]
        need = {"CPU": self.cpus, "GPU": self.gpus, **self.resources}
        return all(have.get(k, 0.0) >= v for k, v in need.items() if v > 0)

    def check_storage(self, exp_dir: Path, quiet: bool = False) -> list[dict]:
        """Refuse (ConfigError, one paragraph) a runs directory that a node which can run trials cannot see or
        write: one probe task pinned to each such node reads a file this process wrote in ``exp_dir`` and
        writes one that this process then reads. Returns the live nodes (for the sweep's record)."""
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        nodes = self.nodes()
        able = [n for n in nodes if self.fits(n)]
        if not able and not quiet:
            print(
                f"note: no node of the cluster has the resources of one trial ({self._need()}); the trials "
                "wait until one joins",
                file=sys.stderr,
            )
        token = f"{os.getpid()}-{time.time_ns()}"
        mine = exp_dir / f"{rundir.TMP_PREFIX}probe-{token}"
        mine.write_text(token)
        probe = self.ray.remote(num_cpus=0, max_retries=0)(_probe_storage)
        refs = {
            probe.options(scheduling_strategy=NodeAffinitySchedulingStrategy(n["node"], soft=False)).remote(
                str(exp_dir), token
            ): n
            for n in able
        }
        problems, silent, broken = [], [], []
        try:
            done, late = self.ray.wait(list(refs), num_returns=len(refs), timeout=STORAGE_PROBE_S)
            for ref in done:
                n = refs[ref]
                try:
                    r = self.ray.get(ref)
                except self.ray.exceptions.RayTaskError as e:  # the node cannot run the sweep's code
                    broken.append(f"node {n['node'][:12]} ({n['node_ip']}): {_ray_error(e)}")
                    continue
                except Exception as e:  # the node died meanwhile, or its worker could not start
                    silent.append(f"node {n['node'][:12]} ({n['node_ip']}): {_ray_error(e)}")
                    continue
                if r["problem"] is None:
                    try:
                        ok = Path(r["file"]).read_text() == token
                    except OSError:
                        ok = False
                    if not ok:
                        r["problem"] = (
                            f"writes its files there where the sweep cannot see them ({r['file']} is missing "
                            "on this machine)"
                        )
                if r["problem"] is not None:
                    problems.append(f"{_node_name(r)} {r['problem']}")
            for ref in late:
                self.ray.cancel(ref, force=True)
                n = refs[ref]
                silent.append(f"node {n['node'][:12]} ({n['node_ip']}): no answer in {STORAGE_PROBE_S:.0f} s")
        finally:
            for p in exp_dir.glob(f"{rundir.TMP_PREFIX}probe-{token}*"):
                p.unlink(missing_ok=True)
        if broken:
            raise ConfigError(
                f"A node of the Ray cluster cannot run the sweep's code ({'; '.join(broken)}). Install the same "
                "maxentdp and Ray (`pip install 'maxentdp[ray]'`) in the Python environment of every node, then "
                "restart its Ray (`ray stop; ray start --address=HEAD_IP:PORT`)."
            )
        if problems:
            raise ConfigError(
                f"The runs directory {exp_dir} is not shared by every node of the Ray cluster: "
                f"{'; '.join(problems)}. Each trial writes its run directory there from the node it runs on, "
                "and the sweep reads them back, so --runs-dir must be a file system that every node (and the "
                "machine of the sweep) mounts at the same path, e.g. NFS. Mount it there or give a shared "
                "--runs-dir; without shared storage, run one `--backend local` sweep per machine, each with "
                "its own --seeds or --only, and report them together (docs/cluster.md)."
            )
        if silent and not quiet:
            print(
                f"note: the storage check got no answer from {'; '.join(silent)}; a trial that lands there checks "
                "the runs directory before it starts",
                file=sys.stderr,
            )
        return nodes

    def _need(self) -> str:
        need = {"CPU": self.cpus, "GPU": self.gpus, **self.resources}
        return ", ".join(f"{k} {v:g}" for k, v in need.items() if v > 0) or "nothing"

    def submit(self, args: list[str], log: Path):
        stop = Path(log).parent / STOP_FILE
        if stop not in self.stop_files:  # a stop file left by an earlier, stopped sweep
            stop.unlink(missing_ok=True)
            self.stop_files.add(stop)
        node_file = Path(log).with_name(Path(log).stem + NODE_SUFFIX)
        node_file.unlink(missing_ok=True)  # the task writes it when it starts
        ref = self._task.remote(args, str(log), str(Path(log).parent.parent), self.gpus)
        self.refs[ref] = (args, node_file)
        return ref

    def where(self, handle) -> dict:
        """Where the task runs (written by the task when it started; {} while it waits for a node)."""
        try:
            return json.loads(self.refs[handle][1].read_text())
        except (KeyError, OSError, ValueError):
            return {}

    def wait(self, timeout: float | None = None):
        # Wait in one-second slices: a signal handler (SIGTERM, Ctrl-C) only runs when the main thread is
        # back in Python, and a single blocking ray.wait would hold it until a trial finished.
        done, t0 = [], time.monotonic()
        while not done and (timeout is None or time.monotonic() - t0 < timeout):
            done, _ = self.ray.wait(list(self.refs), num_returns=1, timeout=1.0)
        out = []
        for ref in done:
            info = self.where(ref)
            self.refs.pop(ref)
            try:
                out.append((ref, self.ray.get(ref)))
            except Exception as e:  # the task failed: its node lost, its worker killed, ...
                lost = isinstance(e, getattr(self.ray.exceptions, "NodeDiedError", ()))
                if not lost and info.get("node"):
                    lost = info["node"] not in {n["node"] for n in self.nodes()}
                out.append((ref, {**info, "exit": None, "error": _ray_error(e), "lost": lost}))
        return out

    def close(self):
        if self.refs:  # only while stopping early: the tasks stop their trials, which checkpoint
            for stop in self.stop_files:
                stop.write_text("stopped\n")
            for ref in self.refs:
                self.ray.cancel(ref)
            self.ray.wait(list(self.refs), num_returns=len(self.refs), timeout=150)
        for stop in self.stop_files:
            stop.unlink(missing_ok=True)
        if self.started:
            self.ray.shutdown()


# ------------------------------------------------------------------------------------------------


def recorded_runs(paths) -> dict[tuple, dict]:
    """``(env, variant, seed) -> {"step", "final_eval", "file"}``: the furthest-evaluated copy of each run in
    the evaluations.csv files that earlier reports wrote (``--skip-recorded``; the copy is chosen as the report
    chooses it, :func:`maxentdp.report.runs.merge_runs`)."""
    from .report.runs import EVAL_COL, load_evaluations_csv, merge_runs

    runs, _ = merge_runs([], [r for p in paths or () for r in load_evaluations_csv(p, option="--skip-recorded")])
    return {
        (r.env, r.variant, r.seed): {
            "step": r.last_step,
            "final_eval": float(r.series[EVAL_COL][1][-1]),
            "file": str(r.path),
        }
        for r in runs
    }


def recorded_done(recorded: dict, trial: Trial) -> dict | None:
    """``trial``'s entry of :func:`recorded_runs` if it is evaluated there at its step budget, else None."""
    r = recorded.get((trial.env, trial.variant, trial.seed))
    return r if r is not None and r["step"] >= trial.config.steps else None


def trial_progress(run_dir: Path) -> tuple[int, float]:
    """(step of the newest row, newest evaluation return) of a running trial's metrics.csv."""
    try:
        m = rundir.read_metrics(run_dir)
    except (OSError, ValueError):
        return 0, float("nan")
    step = max((int(v[0][-1]) for v in m.values() if len(v[0])), default=0)
    ev = m.get(EVAL_RETURN)
    return step, float(ev[1][-1]) if ev is not None and len(ev[1]) else float("nan")


def final_eval(run_dir: Path) -> float:
    """The last evaluation return in a run's metrics.csv (nan when none)."""
    return trial_progress(run_dir)[1]


def _write_json(path: Path, obj) -> None:
    rundir.write_atomic(path, json.dumps(obj, indent=1))


def _save_experiment_copy(exp: Experiment, exp_dir: Path) -> None:
    """Keep the experiment file with its runs; a changed file is stored beside, never over, the old.

    A version already kept (the first copy or a dated one) is not stored again, so a study resumed stage by stage
    from one changed file keeps one dated copy of it, not one per command.
    """
    text = exp.path.read_text()
    dst = exp_dir / rundir.EXPERIMENT_COPY
    kept = exp_dir.glob(f"{dst.stem}.*{dst.suffix}")
    if dst.exists() and all(p.read_text() != text for p in [dst, *kept]):
        stamp, n = time.strftime("%Y%m%d-%H%M%S"), 1
        while (new := dst.with_name(f"{dst.stem}.{stamp}{f'-{n}' if n > 1 else ''}{dst.suffix}")).exists():
            n += 1  # two versions saved within one second
        dst = new
        print(
            f"note: {exp.path} differs from the copy kept with these runs; this version is saved as {dst.name}",
            file=sys.stderr,
        )
    if not dst.exists():
        dst.write_text(text)


def _log_path(exp_dir: Path, t: Trial, group: bool = False) -> Path:
    return rundir.trial_log(exp_dir, t.env, t.variant, None if group else t.seed)


def check_resources(resources) -> dict:
    """``--resources-per-trial``: a JSON object (or dict) of custom Ray resource names and non-negative amounts."""
    if resources is None or resources == "":
        return {}
    data = resources
    if isinstance(resources, str):
        try:
            data = json.loads(resources)
        except ValueError as e:
            data = e
    ok = isinstance(data, dict) and all(
        isinstance(k, str) and k and isinstance(v, (int, float)) and not isinstance(v, bool) and v >= 0
        for k, v in data.items()
    )
    if not ok or {"CPU", "GPU"} & set(data):
        raise ConfigError(
            f"Invalid --resources-per-trial {resources!r}: give a JSON object of the custom Ray resources "
            "each trial reserves, e.g. '{\"a100\": 1}' (resources the nodes were started with, `ray start "
            "--resources`); CPUs and GPUs have --cpus-per-trial and --gpus-per-trial."
        )
    return {k: float(v) for k, v in data.items()}


class Status(str, enum.Enum):
    """A trial's state in ``sweep.json`` (the value is what the file and the progress lines show)."""

    PENDING = "pending"  # not started by this sweep yet
    QUEUED = "queued"  # Ray: submitted, no node has taken it yet
    RUNNING = "running"
    WAITING = "waiting"  # a retry whose run directory a lost attempt still holds
    RETRYING = "retrying"  # failed (or its node was lost); queued again, resuming from its checkpoint
    DONE = "done"
    SKIPPED = "done (skipped)"  # finished before this sweep started
    RECORDED = "done (recorded)"  # an earlier report's evaluations.csv records it at its budget (--skip-recorded)
    FAILED = "failed"  # out of retries
    CONFIG_ERROR = "config error"  # exit status 2: never retried
    INTERRUPTED = "interrupted"  # the sweep was stopped while it ran; the next sweep resumes it

    __str__ = str.__str__
    __format__ = str.__format__

    @property
    def finished(self) -> bool:
        return self in (Status.DONE, Status.SKIPPED, Status.RECORDED)


@dataclasses.dataclass
class TrialRecord:
    """One trial of a sweep, as ``sweep.json`` holds it (:meth:`to_json`): where it runs, its status, and every
    attempt (``history``: node, the step it started from and reached, how it ended) of this sweep and earlier
    ones; ``attempts`` counts this sweep's."""

    env: str
    variant: str
    seed: int
    steps: int
    run_dir: str
    log: str
    attempts: int = 0
    status: Status = Status.PENDING
    exit: int | str | None = None
    history: list = dataclasses.field(default_factory=list)
    final_eval: float | None = None
    recorded_in: str | None = None
    wall_s: float | None = None
    node: str | None = None
    retries_left: int | None = None

    def to_json(self) -> dict:
        """The ``sweep.json`` entry: every field, the optional ones (None until known) left out."""
        d = dataclasses.asdict(self)
        d["status"] = self.status.value
        for k in ("final_eval", "recorded_in", "wall_s", "node", "retries_left"):
            if d[k] is None:
                del d[k]
        return d


def _previous_history(status_path: Path) -> dict:
    """{trial key: attempts} recorded by an earlier sweep of this experiment (its sweep.json), to continue."""
    try:
        trials = json.loads(status_path.read_text())["trials"]
        return {k: list(r.get("history", [])) for k, r in trials.items() if isinstance(r, dict)}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return {}


def _write_trial_file(exp: Experiment, t: Trial, rec: TrialRecord) -> None:
    """``trial.json`` in the trial's run directory: which trial of which experiment it is, and its attempts
    (node, steps, outcome); not written into a directory that another process holds."""
    rd = Path(rec.run_dir)
    if rd.is_dir() and rundir.holder(rd) is None:
        _write_json(
            rd / rundir.TRIAL_FILE,
            {
                "experiment": exp.name,
                "env": t.env,
                "variant": t.variant,
                "seed": t.seed,
                "steps": t.config.steps,
                "nodes": [h["node"] for h in rec.history if h.get("node")],
                "attempts": rec.history,
            },
        )


def _unit_holder(unit: list[Trial], exp_dir: Path) -> tuple[str, Path] | None:
    """(PID, directory) of a live process holding a run directory of ``unit``, or None."""
    dirs = [t.run_dir(exp_dir) for t in unit]
    if len(unit) > 1:
        dirs.insert(0, dirs[0].parent)
    for d in dirs:
        pid = rundir.holder(d)
        if pid is not None:
            return pid, d
    return None


def _node_of(res: dict) -> dict:
    return {k: res[k] for k in ("node", "node_ip", "host") if res.get(k)}


def run_sweep(
    exp: Experiment,
    runs_dir: Path,
    backend: str = "local",
    parallel: int = 1,
    retries: int = 2,
    address: str | None = None,
    cpus: float = 1.0,
    gpus: float = 0.0,
    vectorize: bool = False,
    quiet: bool = False,
    heartbeat_s: float = 600.0,
    skip_recorded=(),
    resources=None,
    pin: bool = False,
) -> dict[str, TrialRecord]:
    """Run every unfinished trial; returns {trial key: record}. Records are also kept in sweep.json.

    Each trial's start and end is printed, and every ``heartbeat_s`` seconds one line per running trial
    (the step its metrics reached, its newest evaluation return, its wall time so far): a long sweep is
    never silent for hours. A record's ``history`` lists every attempt (this sweep's and earlier ones'):
    where it ran (Ray node id, IP address, host), the step it started from and reached, and its outcome
    (``done``, ``exit N``, ``node lost: ...``, ``stopped``); ``attempts`` counts this sweep's, which
    ``retries`` bounds.

    With ``vectorize`` the seeds of each task-variant run as one ``train --seeds`` process (one vmapped
    update; the same run directories), where their state allows (see :func:`group_command`).

    ``skip_recorded``: evaluations.csv files of earlier reports; a trial whose task, variant and seed they
    record evaluated at its step budget counts as done ("done (recorded)") though its run directory is
    gone, e.g. when a study moves to a new machine. The record's configuration is not checked.

    ``address`` (Ray): an existing cluster, whose nodes must all see ``runs_dir`` (checked on start);
    ``resources``: custom Ray resources each trial reserves (a dict, or its JSON text).

    ``pin`` (local backend, Linux): each of the ``parallel`` trials at once runs on its own share of the cores,
    XLA's CPU threads sized to it (:class:`LocalBackend`). A pinned trial's numbers are those of its threading:
    resume it pinned the same way to continue it bit for bit (docs/reliability.md).
    """
    if parallel < 1 or retries < 0 or cpus < 0 or gpus < 0 or not heartbeat_s > 0:
        raise ConfigError(
            f"Invalid sweep resources (--parallel={parallel}, --retries={retries}, --cpus-per-trial="
            f"{cpus}, --gpus-per-trial={gpus}, --heartbeat={heartbeat_s}): use --parallel >= 1, "
            "--heartbeat > 0 and non-negative others."
        )
    resources = check_resources(resources)
    if pin and backend != "local":
        raise ConfigError(
            "--pin deals this machine's cores to the local backend's trials; Ray places its trials itself "
            "(--cpus-per-trial). Leave --pin out, or use --backend local."
        )
    if pin and not hasattr(os, "sched_setaffinity"):
        raise ConfigError("--pin needs Linux (os.sched_setaffinity), which this machine is not. Leave --pin out.")
    if pin:
        core_slots(parallel, os.sched_getaffinity(0))  # fewer cores than trials: refused before anything is written
    recorded = recorded_runs(skip_recorded)  # a bad file is refused before anything is written
    exp_dir = rundir.experiment_dir(runs_dir, exp.name)
    exp_dir.mkdir(parents=True, exist_ok=True)
    _save_experiment_copy(exp, exp_dir)
    sched = Scheduler(exp, exp_dir, retries, quiet, heartbeat_s)
    earlier = _previous_history(sched.status_path)
    todo = []
    for t in exp.trials:
        rd = t.run_dir(exp_dir)
        rec = TrialRecord(
            t.env,
            t.variant,
            t.seed,
            t.config.steps,
            str(rd),
            str(_log_path(exp_dir, t)),
            history=earlier.get(t.key, []),
        )
        if reached_step(rd) >= t.config.steps and rundir.is_run_dir(rd):
            rec.status, rec.final_eval = Status.SKIPPED, final_eval(rd)
        elif r := recorded_done(recorded, t):
            rec.status, rec.final_eval, rec.recorded_in = Status.RECORDED, r["final_eval"], r["file"]
        else:
            todo.append(t)
        sched.records[t.key] = rec
    # units of work: one trial each, or (vectorize) the unfinished seeds of one task-variant together
    sched.queue = [[t] for t in todo]
    if vectorize:
        groups: dict = {}
        for t in todo:
            groups.setdefault((t.env, t.variant), []).append(t)
        sched.queue = list(groups.values())
    sched.save_status()
    if not quiet:
        print(
            f"sweep {exp.name}: {len(exp.trials)} trials, {len(exp.trials) - len(todo)} already done, "
            f"{len(todo)} to run ({backend}{f', {parallel} at a time' if backend == 'local' else ''}"
            f"{', each pinned to its own cores' if pin else ''}"
            f"{', seeds vectorised' if vectorize else ''}); logs in {exp_dir / rundir.LOGS_DIR}",
            file=sys.stderr,
        )
    if todo:
        sched.run(LocalBackend(parallel, pin) if backend == "local" else RayBackend(address, cpus, gpus, resources))
    return sched.records


class Scheduler:
    """Runs a sweep's units of work (one trial each, or the seeds of a task-variant together) on a backend:
    submits what its capacity allows, records each outcome (retrying up to ``retries`` times), keeps
    ``sweep.json`` and every ``trial.json`` current, prints progress, and on Ctrl-C or SIGTERM stops the
    running trials after their checkpoint and records them as interrupted."""

    def __init__(self, exp: Experiment, exp_dir: Path, retries: int, quiet: bool, heartbeat_s: float):
        self.exp, self.exp_dir, self.retries, self.quiet, self.heartbeat_s = exp, exp_dir, retries, quiet, heartbeat_s
        self.status_path = exp_dir / rundir.SWEEP_FILE
        self.records: dict[str, TrialRecord] = {}
        self.queue: list[list[Trial]] = []
        self.running: dict = {}  # backend handle -> unit
        self.started: dict[str, float] = {}  # trial key -> when its attempt was submitted
        self.held_since: dict[str, float] = {}  # first trial of a unit -> when its run directory was found held
        self.cluster: list = []
        self.be = None

    def _say(self, line: str) -> None:
        if not self.quiet:
            print(line, file=sys.stderr)

    def save_status(self) -> None:
        status = {"experiment": self.exp.name, "file": str(self.exp.path), "updated": time.strftime("%F %T")}
        if self.cluster:
            status["cluster"] = self.cluster
        _write_json(self.status_path, {**status, "trials": {k: r.to_json() for k, r in self.records.items()}})

    def run(self, be) -> None:
        self.be = be
        last_beat = time.time()
        closed = False
        try:
            if isinstance(be, RayBackend) and be.cluster:
                self.cluster[:] = be.check_storage(self.exp_dir, quiet=self.quiet)
                self.save_status()
            while self.queue or self.running:
                holding = self.submit_ready()
                self.save_status()
                if not self.running:
                    time.sleep(1.0)  # only units waiting for a lock are left
                    continue
                queued = self.note_landed()
                finished = be.wait(timeout=2.0 if holding or queued else min(60.0, self.heartbeat_s))
                if not self.quiet and time.time() - last_beat >= self.heartbeat_s:
                    self.heartbeat()
                    last_beat = time.time()
                for handle, res in finished:
                    retry = self.finish(handle, res)
                    if retry:
                        self.queue.append(retry)
                    self.save_status()
        except KeyboardInterrupt:
            closed = True
            self.interrupted()
            raise
        finally:
            if not closed:
                be.close()

    def submit(self, unit: list[Trial]) -> None:
        exp_dir, log = self.exp_dir, _log_path(self.exp_dir, unit[0])
        if len(unit) > 1:
            args = group_command(unit, exp_dir)
            if args is None:  # seeds in different states: run them apart
                self.queue.extend([t] for t in unit)
                return
            log = _log_path(exp_dir, unit[0], group=True)
        else:
            args = trial_command(unit[0], exp_dir)
        if "--config" in args:
            write_trial_config(unit, exp_dir)
        for t in unit:
            rec = self.records[t.key]
            rec.attempts += 1
            rec.status = Status.RUNNING if self.be.capacity is not None else Status.QUEUED  # Ray: until a node takes it
            rec.log = str(log)
            self.started[t.key] = time.time()
            reached = reached_step(t.run_dir(exp_dir))
            rec.history.append({"attempt": rec.attempts, "started": time.strftime("%F %T"), "from_step": reached})
            how = f"resume from step {reached}" if reached else "new"
            again = f", attempt {rec.attempts}" if rec.attempts > 1 else ""
            self._say(f"{time.strftime('%H:%M:%S')} start {t.key} ({how}{again})")
        self.running[self.be.submit(args, log)] = unit

    def submit_ready(self) -> bool:
        """Submit what the capacity allows; True when a unit is held back (its run directory still locked)."""
        deferred = []
        while self.queue and (self.be.capacity is None or len(self.running) < self.be.capacity):
            unit = self.queue.pop(0)
            held = _unit_holder(unit, self.exp_dir)
            key = unit[0].key
            # Only a retry waits (its lost attempt may still be stopping); a first attempt on a directory held
            # by someone else is refused at once by the trial, which touches nothing.
            retry = self.records[key].attempts > 0
            if held is not None and retry and time.time() - self.held_since.setdefault(key, time.time()) < LOCK_WAIT_S:
                if self.records[key].status != Status.WAITING:
                    for t in unit:
                        self.records[t.key].status = Status.WAITING
                    self._say(
                        f"{time.strftime('%H:%M:%S')} wait {key}: {held[1]} is still held by process "
                        f"{held[0] or '?'} (e.g. a lost attempt that has not stopped yet); it starts when that "
                        f"lets go, or after {LOCK_WAIT_S:.0f} s"
                    )
                deferred.append(unit)
                continue
            self.held_since.pop(key, None)
            self.submit(unit)
        self.queue[:0] = deferred
        return bool(deferred)

    def finish(self, handle, res: dict) -> list[Trial]:
        """Record a finished unit; returns its trials to retry."""
        unit = self.running.pop(handle)
        rc, node, retry = res.get("exit"), _node_of(res), []
        for t in unit:
            rec = self.records[t.key]
            rd = Path(rec.run_dir)
            entry = rec.history[-1]
            entry.update(node, ended=time.strftime("%F %T"), step=reached_step(rd))
            rec.wall_s = round((rec.wall_s or 0.0) + time.time() - self.started[t.key], 1)
            rec.exit = rc if rc is not None else res.get("error")
            if node.get("node"):
                rec.node = node["node"]
            if rc is None:
                entry["outcome"] = f"{'node lost' if res.get('lost') else 'task failed'}: {res.get('error')}"
            else:
                entry["outcome"] = "done" if rc == 0 else f"exit {rc}"
            if rc == 0 and reached_step(rd) >= t.config.steps:
                rec.status, rec.final_eval = Status.DONE, final_eval(rd)
            elif rc == EXIT_CONFIG:
                rec.status = Status.CONFIG_ERROR
            elif rec.attempts <= self.retries:
                rec.status = Status.RETRYING
                retry.append(t)
            else:
                rec.status = Status.FAILED
            rec.retries_left = max(0, self.retries + 1 - rec.attempts)
            _write_trial_file(self.exp, t, rec)
            if not self.quiet:
                what = f"exit {rc}" if rc is not None else entry["outcome"]
                if res.get("lost"):
                    try:  # how long before the sweep heard of it the trial last wrote a metrics row
                        quiet_s = time.time() - (rd / rundir.METRICS_FILE).stat().st_mtime
                        what += f"; its last metrics row was written {quiet_s:.0f} s before this"
                    except OSError:
                        pass
                on = _node_name(node) if node.get("node") else f"host {node.get('host', '?')}"
                self._say(
                    f"[{sum(r.status.finished for r in self.records.values())}/{len(self.records)}] "
                    f"{t.key}: {rec.status} ({what}; on {on}"
                    f", attempt {rec.attempts} of at most {self.retries + 1}, from step {entry['from_step']} to "
                    f"{entry['step']})"
                )
        return retry

    def note_landed(self) -> bool:
        """Ray: a queued trial whose task has started on a node is running there; True while any still waits."""
        waiting = False
        for handle, unit in self.running.items():
            if self.records[unit[0].key].status != Status.QUEUED:
                continue
            node = _node_of(self.be.where(handle))
            if not node.get("node"):
                waiting = True
                continue
            for t in unit:
                rec = self.records[t.key]
                rec.status, rec.node = Status.RUNNING, node["node"]
                rec.history[-1].update(node, running_since=time.strftime("%F %T"))
                self._say(f"{time.strftime('%H:%M:%S')} running {t.key} on {_node_name(node)}")
            self.save_status()
        return waiting

    def heartbeat(self) -> None:
        for unit in self.running.values():
            for t in unit:
                step, ev = trial_progress(t.run_dir(self.exp_dir))
                self._say(
                    f"{time.strftime('%H:%M:%S')} running {t.key}: step {step}/{t.config.steps}, last evaluation "
                    f"{ev:.1f}, {(time.time() - self.started[t.key]) / 60:.0f} min"
                )

    def interrupted(self) -> None:
        """Ctrl-C or SIGTERM: the running trials checkpoint and stop (Ray: up to 150 s); each is recorded as
        interrupted (or done, if it finished before the stop reached it)."""
        where = {h: self.be.where(h) for h in self.running}
        self.be.close()
        for handle, unit in self.running.items():
            node = _node_of(where[handle])
            for t in unit:
                rec = self.records[t.key]
                rd = Path(rec.run_dir)
                entry = rec.history[-1]
                entry.update(node, ended=time.strftime("%F %T"), step=reached_step(rd), outcome="stopped")
                rec.status = Status.INTERRUPTED
                pid = rundir.holder(rd)
                if pid is None and entry["step"] >= t.config.steps:  # it finished before the stop reached it
                    rec.status, rec.final_eval = Status.DONE, final_eval(rd)
                    entry["outcome"] = "done"
                if pid is not None:  # its process did not stop in time: say so (the next sweep waits for it)
                    entry["outcome"] = f"stopped; still written by process {pid or '?'}"
                    print(
                        f"warning: {rd} is still being written by process {pid or '?'}"
                        f"{' on ' + _node_name(node) if node.get('node') else ''}; it stops at its next step",
                        file=sys.stderr,
                    )
                _write_trial_file(self.exp, t, rec)
        self.save_status()


def summary_table(records: dict[str, TrialRecord]) -> str:
    rows = [("trial", "status", "attempts", "final eval", "wall s")]
    for key, r in records.items():
        fe = r.final_eval
        rows.append(
            (
                key,
                str(r.status),
                str(r.attempts),
                "" if fe is None else f"{fe:.1f}",
                "" if r.wall_s is None else f"{r.wall_s:.0f}",
            )
        )
    widths = [max(len(row[i]) for row in rows) for i in range(5)]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip() for row in rows)


def failed(records: dict[str, TrialRecord]) -> list[str]:
    return [k for k, r in records.items() if not r.status.finished]

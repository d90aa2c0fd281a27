"""`maxentdp sweep --backend ray --address` against a real Ray cluster of two nodes on this machine.

The head (1 CPU, custom resource ``head_node``) is started with ``ray start --head``, the second node (1 CPU,
``second_node``, its own IP address 127.0.0.2) with ``ray start --address=...``, each on free ports and with a
temporary directory of their own; the finalizer kills every process of the cluster (never `ray stop`, which
would stop other Ray instances on the machine). The experiment is 4 tiny trials; every run is compared byte
for byte with the same trials run by ``--backend local``. See docs/cluster.md.
"""

import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from maxentdp import rundir

if shutil.which("ray") is None:
    pytest.skip("needs Ray (`pip install 'maxentdp[ray]'`)", allow_module_level=True)

STEPS = 600
GUARD_S = 1200  # waits are bounded by this only to end a hang: on a machine loaded 10x past its cores, 4 tiny
# trials on 2 nodes took over 600 s
NOTICE_S = 30.0  # a lost node's trial is recorded within this long (docs/cluster.md: seconds for a raylet crash)
TINY = f"""
steps = {STEPS}
seeds = [0, 1, 2, 3]
preset = "paper"

[options]
actor_hidden = [32, 32]
time_hidden = [16, 16]
fourier_features = 8
critic_hidden = [32, 32]
batch_size = 16
qne_candidates = 8
logprob_samples = 3
logprob_steps = 4
diffusion_steps = 5
start_steps = 50
eval_every = 100
eval_episodes = 2
eval_candidates = 3
log_every = 50
checkpoint_every = 100

[variants.vanilla]

[[grid]]
envs = ["InvertedPendulum-v5"]
"""
KEYS = [f"InvertedPendulum-v5/vanilla/seed{s}" for s in range(4)]


def free_ports(n: int) -> list[int]:
    socks = []
    try:
        for _ in range(n):
            s = socket.socket()
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def processes() -> dict[int, tuple[int, str]]:
    """{pid: (parent pid, command line)} of this machine's processes."""
    out = {}
    for p in os.listdir("/proc"):
        if not p.isdigit():
            continue
        try:
            cmd = Path(f"/proc/{p}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            stat = Path(f"/proc/{p}/stat").read_text()
        except OSError:
            continue
        if stat.rsplit(")", 1)[1].split()[0] == "Z":  # a zombie: already dead
            continue
        out[int(p)] = (int(stat.rsplit(")", 1)[1].split()[1]), cmd)
    return out


def with_descendants(roots: set[int], procs: dict) -> set[int]:
    found, grew = set(roots), True
    while grew:
        grew = False
        for pid, (ppid, _) in procs.items():
            if ppid in found and pid not in found:
                found.add(pid)
                grew = True
    return found


def kill_all(pids: set[int], grace: float = 3.0, signals=(signal.SIGTERM, signal.SIGKILL)) -> None:
    for sig in signals:
        for pid in pids:
            try:
                os.kill(pid, sig)
            except OSError:
                pass
        deadline = time.time() + grace
        while time.time() < deadline and set(processes()) & pids:
            time.sleep(0.1)


class Cluster:
    """A Ray cluster of this machine's processes: ``start_node`` adds a node, ``kill_raylet``/``kill_node``
    lose one, ``teardown`` kills them all."""

    def __init__(self):
        # Ray's socket paths must fit in 107 bytes: a short directory of its own, not pytest's tmp_path
        self.temp = Path(tempfile.mkdtemp(prefix="ray", dir="/tmp"))
        self.env = {**os.environ, "RAY_AUTH_TOKEN": secrets.token_hex(32), "RAY_USAGE_STATS_ENABLED": "0"}
        self.env["RAY_agent_register_timeout_ms"] = "180000"  # a loaded machine starts the node agents slowly
        self.env.pop("RAY_ADDRESS", None)
        self.nodes = {}  # name -> {"ip", "port" (node manager), "id"}
        self.port = None

    def _common(self, ports: list[int]) -> list[str]:
        workers = ",".join(map(str, ports[6:22]))
        return [
            f"--node-manager-port={ports[0]}",
            f"--object-manager-port={ports[1]}",
            f"--dashboard-agent-listen-port={ports[2]}",
            f"--dashboard-agent-grpc-port={ports[3]}",
            f"--runtime-env-agent-port={ports[4]}",
            f"--metrics-export-port={ports[5]}",
            f"--worker-port-list={workers}",
            f"--temp-dir={self.temp}",
            "--object-store-memory=100000000",
            "--disable-usage-stats",
        ]

    def start_node(self, name: str, cpus: int = 1, ip: str = "127.0.0.2", wrap=None) -> str:
        """Start the head (first call) or a node joining it; returns its Ray node id. ``wrap`` runs `ray start`
        through another command (e.g. in a mount namespace of its own). A start that fails (a raylet gives its
        agents 15 s to start, which a loaded machine can miss: https://github.com/ray-project/ray/issues/65983)
        is cleared away and tried again, up to 3 times in all."""
        before, head = set(processes()), self.port is None
        for attempt in range(3):
            try:
                return self._start_node(name, cpus, ip, wrap)
            except AssertionError:
                if attempt == 2:
                    raise
                procs = processes()
                failed = {p for p, (_, cmd) in procs.items() if p not in before and str(self.temp) in cmd}
                kill_all(with_descendants(failed, procs), grace=1.0)
                if head:
                    self.port = None

    def _start_node(self, name: str, cpus: int, ip: str, wrap) -> str:
        ports = free_ports(6 + 16 + 3)  # the node's own, its workers', the head's
        cmd = ["ray", "start", f"--num-cpus={cpus}", f"--resources={json.dumps({name: 1})}"]
        if self.port is None:
            self.port = ports[-1]
            cmd += ["--head", f"--port={self.port}", f"--ray-client-server-port={ports[-2]}"]
            cmd += [f"--dashboard-port={ports[-3]}", "--include-dashboard=false", "--dashboard-host=127.0.0.1"]
        else:
            cmd += [f"--address={self.address}", f"--node-ip-address={ip}"]
        cmd += self._common(ports)
        r = subprocess.run((wrap or []) + cmd, env=self.env, capture_output=True, text=True, timeout=180)
        assert r.returncode == 0, f"`{' '.join(cmd)}` failed:\n{r.stdout}\n{r.stderr}"
        raylet = self.raylet(ports[0])
        assert raylet is not None, f"no raylet with --node_manager_port={ports[0]}"
        node_id = raylet[1].split("--node_id=")[1].split()[0]
        self.nodes[name] = {"port": ports[0], "id": node_id, "ip": ip}
        return node_id

    @property
    def address(self) -> str:
        return f"127.0.0.1:{self.port}"

    def raylet(self, port: int):
        for pid, (_, cmd) in processes().items():
            if "raylet/raylet" in cmd.split(" ")[0] and f"--node_manager_port={port} " in cmd + " ":
                return pid, cmd
        return None

    def id(self, name: str) -> str:
        return self.nodes[name]["id"]

    def alive(self, name: str) -> bool:
        return name in self.nodes and self.raylet(self.nodes[name]["port"]) is not None

    def kill_raylet(self, name: str) -> None:
        """SIGKILL the node's raylet (Ray then ends the node's workers and their trials)."""
        os.kill(self.raylet(self.nodes[name]["port"])[0], signal.SIGKILL)

    def kill_node(self, name: str) -> None:
        """SIGKILL every process of the node at once: its raylet, workers and trials (a machine lost)."""
        procs = processes()
        pid = self.raylet(self.nodes[name]["port"])[0]
        ip = self.nodes[name]["ip"]
        others = {p for p, (_, cmd) in procs.items() if str(self.temp) in cmd and f"--node-ip-address={ip} " in cmd}
        kill_all(with_descendants({pid} | others, procs), grace=1.0, signals=(signal.SIGKILL,))

    def teardown(self) -> None:
        procs = processes()
        mine = {pid for pid, (_, cmd) in procs.items() if str(self.temp) in cmd or f":{self.port} " in cmd + " "}
        kill_all(with_descendants(mine, procs))
        shutil.rmtree(self.temp, ignore_errors=True)


@pytest.fixture(scope="module")
def cluster():
    c = Cluster()
    try:
        c.start_node("head_node", ip="")
        c.start_node("second_node", ip="127.0.0.2")
        yield c
    finally:
        c.teardown()
        left = [cmd for _, cmd in processes().values() if str(c.temp) in cmd]
        assert not left, f"Ray processes left running: {left}"


def write_experiment(tmp_path) -> str:
    p = tmp_path / "tiny.toml"
    p.write_text(TINY)
    return str(p)


def sweep_cmd(exp, runs, *more):
    return [sys.executable, "-m", "maxentdp", "sweep", exp, "--runs-dir", str(runs), *more]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The experiment's 4 trials run by `--backend local`: {trial key: metrics.csv bytes}."""
    tmp = tmp_path_factory.mktemp("local")
    exp, runs = write_experiment(tmp), tmp / "runs"
    r = subprocess.run(sweep_cmd(exp, runs, "--parallel", "2"), capture_output=True, text=True, timeout=GUARD_S)
    assert r.returncode == 0, r.stderr
    return {k: (runs / "tiny" / k.replace("/", os.sep) / "metrics.csv").read_bytes() for k in KEYS}


def ray_sweep(cluster, exp, runs, *more):
    return sweep_cmd(exp, runs, "--backend", "ray", "--address", cluster.address, *more)


def status(runs) -> dict:
    return json.loads((runs / "tiny" / "sweep.json").read_text())


def run_dir(runs, key) -> Path:
    return runs / "tiny" / key.replace("/", os.sep)


def wait_until(cond, timeout: float, what: str, proc=None):
    """Poll ``cond`` until it holds (its value is returned); a guard against a hang, generous for a loaded machine."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        v = cond()
        if v:
            return v
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"the sweep ended (exit {proc.returncode}) before {what}")
        time.sleep(0.1)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


def where(runs, key) -> dict:
    """The node the trial's current Ray attempt runs on (the file its task writes beside its log)."""
    try:
        return json.loads((runs / "tiny" / "logs" / f"{key.replace('/', '.')}.node.json").read_text())
    except (OSError, ValueError):
        return {}


def checkpoint_steps(rd) -> list[int]:
    return sorted(int(p.name.split("_")[1]) for p in (rd / "checkpoints").glob("step_*"))


def ended_at(entry) -> float:
    return time.mktime(time.strptime(entry["ended"], "%Y-%m-%d %H:%M:%S"))


@pytest.mark.slow  # a Ray cluster of two nodes and real trial processes
@pytest.mark.cluster
def test_trials_spread_over_both_nodes_and_equal_local_runs(cluster, reference, tmp_path):
    exp, runs = write_experiment(tmp_path), tmp_path / "runs"
    r = subprocess.run(ray_sweep(cluster, exp, runs), env=cluster.env, capture_output=True, text=True, timeout=GUARD_S)
    assert r.returncode == 0, r.stderr
    st = status(runs)
    assert {n["node"] for n in st["cluster"]} == {cluster.id("head_node"), cluster.id("second_node")}
    nodes = {k: st["trials"][k]["node"] for k in KEYS}
    assert set(nodes.values()) == {cluster.id("head_node"), cluster.id("second_node")}, nodes
    for k in KEYS:
        rec = st["trials"][k]
        assert rec["status"] == "done" and rec["attempts"] == 1
        assert [h["outcome"] for h in rec["history"]] == ["done"] and rec["history"][0]["step"] == STEPS
        trial = json.loads((run_dir(runs, k) / "trial.json").read_text())
        assert trial["nodes"] == [nodes[k]]
        assert f"on node {nodes[k][:12]} " in open(rec["log"]).read()
        assert (run_dir(runs, k) / "metrics.csv").read_bytes() == reference[k], k


@pytest.mark.slow  # a Ray cluster of two nodes and real trial processes
@pytest.mark.cluster
def test_a_node_lost_mid_trial_resumes_on_the_survivor(cluster, reference, tmp_path):
    if not cluster.alive("second_node"):
        cluster.start_node("second_node")
    lost_node = cluster.id("second_node")
    exp, runs = write_experiment(tmp_path), tmp_path / "runs"
    err = tmp_path / "sweep.err"
    p = subprocess.Popen(
        ray_sweep(cluster, exp, runs, "--seeds", "0,1", "--retries", "1"),
        env=cluster.env,
        stdout=subprocess.DEVNULL,
        stderr=open(err, "w"),
    )
    try:

        def stopped_on_second_node_after_a_checkpoint():
            # A tiny trial ends seconds after its first checkpoint on an idle machine: it is stopped (SIGSTOP)
            # before its progress is read, so that the node is surely lost while the trial is midway. The node
            # is then killed as a whole (raylet, workers, the stopped trial: SIGKILL); a raylet killed alone
            # would orphan the stopped trial's process group, and the kernel would wake it with SIGHUP.
            for k in KEYS[:2]:
                pid = rundir.holder(run_dir(runs, k)) if where(runs, k).get("node") == lost_node else None
                if not pid:
                    continue
                try:
                    os.kill(int(pid), signal.SIGSTOP)
                except OSError:
                    continue
                steps = checkpoint_steps(run_dir(runs, k))
                if steps and steps[-1] < STEPS:
                    return k
                os.kill(int(pid), signal.SIGCONT)
            return None

        key = wait_until(
            stopped_on_second_node_after_a_checkpoint, GUARD_S, "a trial's checkpoint on the second node", p
        )
        cluster.kill_node("second_node")
        killed = time.time()
        assert p.wait(timeout=GUARD_S) == 0, err.read_text()
    finally:
        if p.poll() is None:
            p.kill()
    rec = status(runs)["trials"][key]
    first, second = rec["history"]
    # the loss: recorded against the lost node within NOTICE_S, as a lost node (not a failing trial)
    assert first["node"] == lost_node and first["outcome"].startswith("node lost: ")
    assert ended_at(first) - killed < NOTICE_S, (first, killed)
    # the retry: on the survivor, from the trial's newest checkpoint, to the end; one retry of --retries 1 used
    assert second["node"] == cluster.id("head_node") and second["outcome"] == "done"
    assert 100 <= second["from_step"] < STEPS and second["step"] == STEPS
    assert rec["status"] == "done" and rec["attempts"] == 2 and rec["retries_left"] == 0
    assert f"resumed from step {second['from_step']}" in open(rec["log"]).read()
    log = err.read_text()
    assert f"{key}: retrying (node lost: " in log and f"on node {lost_node[:12]} (127.0.0.2" in log
    assert json.loads((run_dir(runs, key) / "trial.json").read_text())["nodes"] == [lost_node, second["node"]]
    for k in KEYS[:2]:
        assert (run_dir(runs, k) / "metrics.csv").read_bytes() == reference[k], k


@pytest.mark.slow  # a Ray cluster of two nodes and real trial processes
@pytest.mark.cluster
def test_a_second_loss_of_the_same_trial_is_bounded_by_retries(cluster, tmp_path):
    """One trial that only the second node can run (a custom resource): lost there twice with --retries 1 (each
    time the whole node: raylet, workers and trial at once), it is reported failed."""
    if not cluster.alive("second_node"):
        cluster.start_node("second_node")
    exp, runs = write_experiment(tmp_path), tmp_path / "runs"
    key, rd = KEYS[2], run_dir(runs, KEYS[2])
    cmd = ray_sweep(cluster, exp, runs, "--seeds", "2", "--retries", "1", "--resources-per-trial", '{"second_node": 1}')
    err = tmp_path / "sweep.err"
    p = subprocess.Popen(cmd, env=cluster.env, stdout=subprocess.DEVNULL, stderr=open(err, "w"))
    lost = []
    try:
        for attempt in (1, 2):
            node = cluster.id("second_node")
            since = checkpoint_steps(rd)[-1] if rd.is_dir() and checkpoint_steps(rd) else 0

            def running_past_a_new_checkpoint(node=node, since=since):
                steps = checkpoint_steps(rd) if rd.is_dir() else []
                return where(runs, key).get("node") == node and steps and since < steps[-1] < STEPS

            wait_until(running_past_a_new_checkpoint, GUARD_S, f"attempt {attempt}'s new checkpoint", p)
            cluster.kill_node("second_node")  # the whole node: raylet, workers and the trial
            lost.append(node)
            if attempt == 1:
                cluster.start_node("second_node")  # a new node with the resource: the retry runs there
        assert p.wait(timeout=GUARD_S) == 1, err.read_text()
    finally:
        if p.poll() is None:
            p.kill()
    rec = status(runs)["trials"][key]
    assert rec["status"] == "failed" and rec["attempts"] == 2 and rec["retries_left"] == 0
    assert [h["node"] for h in rec["history"]] == lost
    assert all(h["outcome"].startswith("node lost: ") for h in rec["history"])
    assert f"{key}: failed (node lost: " in err.read_text() and "did not finish" in err.read_text()
    # what is left can be resumed (rerunning the command; shown by the other tests): the second attempt
    # started from the first's checkpoint, and the run directory is free with its newest checkpoint in place
    assert 100 <= rec["history"][1]["from_step"] < checkpoint_steps(rd)[-1] < STEPS
    assert rundir.holder(rd) is None and rec["history"][1]["from_step"] <= rec["history"][1]["step"]


@pytest.mark.slow  # a Ray cluster of two nodes and real trial processes
@pytest.mark.cluster
def test_driver_stopped_then_rerun_skips_finished_and_resumes_running(cluster, reference, tmp_path):
    if not cluster.alive("second_node"):
        cluster.start_node("second_node")
    exp, runs = write_experiment(tmp_path), tmp_path / "runs"
    cmd = ray_sweep(cluster, exp, runs)
    err = tmp_path / "sweep.err"
    p = subprocess.Popen(cmd, env=cluster.env, stdout=subprocess.DEVNULL, stderr=open(err, "w"))
    try:

        def one_finished_one_midway():
            steps = {k: checkpoint_steps(run_dir(runs, k)) if run_dir(runs, k).is_dir() else [] for k in KEYS}
            done = [k for k, s in steps.items() if s and s[-1] == STEPS]
            midway = [k for k, s in steps.items() if s and s[-1] <= STEPS // 2]  # (not about to finish)
            return (done, midway) if done and midway else None

        done, midway = wait_until(one_finished_one_midway, GUARD_S, "a finished trial and one midway", p)
        p.send_signal(signal.SIGTERM)
        assert p.wait(timeout=GUARD_S) == 130, err.read_text()
    finally:
        if p.poll() is None:
            p.kill()
    # no trial process is left writing: every run directory's lock is free and its metrics stay as they are
    sizes = {k: (run_dir(runs, k) / "metrics.csv").stat().st_size for k in done + midway}
    assert {k: rundir.holder(run_dir(runs, k)) for k in KEYS} == dict.fromkeys(KEYS)
    time.sleep(3)
    assert {k: (run_dir(runs, k) / "metrics.csv").stat().st_size for k in sizes} == sizes
    st = status(runs)["trials"]
    stopped = [k for k in KEYS if st[k]["status"] == "interrupted"]
    assert set(midway) <= set(stopped) and not set(done) & set(stopped)
    at = {k: st[k]["history"][-1]["step"] for k in stopped}  # (a trial still starting stops at step 0)
    assert all(st[k]["history"][-1]["outcome"] == "stopped" and at[k] < STEPS for k in stopped)
    assert all(at[k] >= 100 for k in midway)
    # the same command again: finished trials skipped, stopped ones resumed, the others run
    r = subprocess.run(cmd, env=cluster.env, capture_output=True, text=True, timeout=GUARD_S)
    assert r.returncode == 0, r.stderr
    st = status(runs)["trials"]
    for k in KEYS:
        if k in done:
            assert st[k]["status"] == "done (skipped)" and st[k]["attempts"] == 0
        else:
            assert st[k]["status"] == "done" and st[k]["attempts"] == 1
        if k in stopped:
            assert [h["outcome"] for h in st[k]["history"]] == ["stopped", "done"]
            assert st[k]["history"][1]["from_step"] == at[k]
            assert at[k] == 0 or f"resumed from step {at[k]}" in open(st[k]["log"]).read()
        assert (run_dir(runs, k) / "metrics.csv").read_bytes() == reference[k], k


@pytest.mark.slow  # a Ray cluster of two nodes and real trial processes
@pytest.mark.cluster
def test_a_node_that_cannot_see_the_runs_directory_is_refused(cluster, tmp_path):
    """A third node whose view of the runs directory is a private, empty file system (a mount namespace of its
    own): the sweep refuses on start, in one paragraph naming the node, and runs nothing."""
    runs = tmp_path / "runs"
    runs.mkdir()
    private = ["unshare", "--mount", "--propagation", "private"]
    if subprocess.run([*private, "true"], capture_output=True).returncode != 0:
        pytest.skip("needs `unshare --mount` (root or user namespaces) to give a node a file system of its own")
    wrap = [*private, "sh", "-c", f'mount -t tmpfs none "{runs}" && exec "$@"', "sh"]
    node = cluster.start_node("third_node", ip="127.0.0.3", wrap=wrap)
    try:
        exp = write_experiment(tmp_path)
        cmd = ray_sweep(cluster, exp, runs)
        r = subprocess.run(cmd, env=cluster.env, capture_output=True, text=True, timeout=GUARD_S)
    finally:
        cluster.kill_node("third_node")
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    (msg,) = [line for line in r.stderr.splitlines() if line.startswith("maxentdp: error: ")]  # one paragraph
    assert "is not shared by every node of the Ray cluster" in msg and f"node {node[:12]} (127.0.0.3" in msg
    assert "cannot see the file the sweep wrote there" in msg and "docs/cluster.md" in msg
    assert cluster.id("head_node")[:12] not in msg and cluster.id("second_node")[:12] not in msg
    assert not (runs / "tiny" / "InvertedPendulum-v5").exists()


def test_bad_cluster_options_are_one_paragraph(tmp_path, capsys):
    """A malformed --resources-per-trial, and an address where no cluster listens, are refused (exit 2) in one
    paragraph before any trial runs."""
    from maxentdp.cli import main

    exp, runs = write_experiment(tmp_path), tmp_path / "runs"
    for bad in ("{a100: 1}", '{"a100": -1}', '{"GPU": 1}', "[1]"):
        assert main(["sweep", exp, "--runs-dir", str(runs), "--backend", "ray", "--resources-per-trial", bad]) == 2
        err = capsys.readouterr().err
        assert f"Invalid --resources-per-trial {bad!r}" in err and "Traceback" not in err, err
    assert not runs.exists()
    closed = free_ports(1)[0]
    assert main(["sweep", exp, "--runs-dir", str(runs), "--backend", "ray", "--address", f"127.0.0.1:{closed}"]) == 2
    (msg,) = [line for line in capsys.readouterr().err.splitlines() if line.startswith("maxentdp: error: ")]
    assert f"Cannot connect to the Ray cluster at 127.0.0.1:{closed} (ConnectionRefusedError" in msg
    assert "ray start --head" in msg and not list(runs.glob("tiny/*/*/seed*"))


def test_a_fraction_of_a_gpu_gets_its_share_of_the_memory(monkeypatch):
    """JAX takes 75% of a GPU by default; a trial with --gpus-per-trial 0.25 gets 0.9 x 0.25 of it, unless the node
    sets JAX's memory variables itself; whole GPUs and CPU trials keep JAX's default."""
    from maxentdp.sweep import gpu_memory_env

    for name in ("XLA_PYTHON_CLIENT_MEM_FRACTION", "XLA_PYTHON_CLIENT_PREALLOCATE"):
        monkeypatch.delenv(name, raising=False)
    assert gpu_memory_env(0.25) == {"XLA_PYTHON_CLIENT_MEM_FRACTION": "0.225"}
    assert gpu_memory_env(0.5) == {"XLA_PYTHON_CLIENT_MEM_FRACTION": "0.450"}
    assert gpu_memory_env(0.0) == {} and gpu_memory_env(1.0) == {} and gpu_memory_env(2.0) == {}
    monkeypatch.setenv("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    assert gpu_memory_env(0.25) == {}


@pytest.mark.slow  # a real sweep and trial process
def test_a_killed_sweep_leaves_no_trial_writing(tmp_path):
    """SIGKILL of the sweep's process alone (a driver lost without a chance to stop its trials): the trial it
    started gets SIGTERM from its parent's death, writes a checkpoint and lets go of its run directory."""
    exp, runs = write_experiment(tmp_path), tmp_path / "runs"
    rd = run_dir(runs, KEYS[0])
    p = subprocess.Popen(sweep_cmd(exp, runs, "--seeds", "0"), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_until(lambda: rd.is_dir() and checkpoint_steps(rd), GUARD_S, "the trial's first checkpoint", p)
    finally:
        p.kill()
        p.wait()
    wait_until(lambda: rundir.holder(rd) is None, 120, "the trial to let go of its run directory")
    log = (runs / "tiny" / "logs" / "InvertedPendulum-v5.vanilla.seed0.log").read_text()
    assert f"stopped by signal {int(signal.SIGTERM)}" in log
    assert 100 <= checkpoint_steps(rd)[-1] < STEPS

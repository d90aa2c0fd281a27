"""Reliability, second round: one writer per run directory, clear errors, prompt signals, small fixes."""

import csv
import json
import os
import signal
import subprocess
import sys
import time

import broken_envs  # noqa: F401  (registers the broken environments)
import numpy as np
import pytest

from conftest import TINY_ARGS, last_step
from maxentdp import checkpoint as ckpt
from maxentdp import rundir
from maxentdp.cli import main
from maxentdp.config import Config


def proc_train(rd, *args):
    return subprocess.Popen(
        [sys.executable, "-m", "maxentdp.cli", "train", "--run-dir", str(rd), *TINY_ARGS, *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=os.environ.copy(),
    )


def wait_until(cond, proc, timeout=180):
    t = time.time()
    while time.time() - t < timeout:
        if cond():
            return
        if proc.poll() is not None:
            raise AssertionError(proc.stderr.read())
        time.sleep(0.05)
    raise AssertionError("timed out")


def eval_steps(rd):
    return [int(r["step"]) for r in csv.DictReader(open(rd / "metrics.csv")) if r["eval/return_mean"]]


def hold_lock(path):
    """A process that holds ``path``'s run-directory lock until killed."""
    p = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; from maxentdp.rundir import RunDirLock; "
            "RunDirLock(sys.argv[1]).acquire(); print('held', flush=True); time.sleep(600)",
            str(path),
        ],
        stdout=subprocess.PIPE,
        text=True,
        env=os.environ.copy(),
    )
    assert p.stdout.readline().strip() == "held"
    return p


# ---------------------------------------------------------------------------------------------
# One writer per run directory
# ---------------------------------------------------------------------------------------------


@pytest.mark.slow  # ~19 s on 2 cores: beyond the fast tier's budget
def test_a_live_run_is_refused_to_a_second_writer_and_readable(tmp_path, capsys):
    rd = tmp_path / "run"
    a = proc_train(rd, "--env", "InvertedPendulum-v5", "--steps", "100000", "--buffer-size", "5000")
    try:
        wait_until(lambda: ckpt.latest_step(rd / "checkpoints") >= 100 and last_step(rd) >= 150, a)
        tiny = [x for x in TINY_ARGS]
        for argv in (
            ["train", "--resume", str(rd), "--steps", "300"],
            ["train", "--env", "InvertedPendulum-v5", "--steps", "300", "--run-dir", str(rd), "--overwrite", *tiny],
            ["train", "--env", "InvertedPendulum-v5", "--steps", "300", "--run-dir", str(rd), *tiny],
        ):
            assert main(argv) == 2
            err = capsys.readouterr().err
            assert f"is being written by process {a.pid}" in err and "Traceback" not in err, err
        assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]  # nothing renamed aside
        assert (rd / ".lock").read_text().strip() == str(a.pid)
        # readers stay usable while it writes
        assert main(["eval", str(rd), "--episodes", "1", "--json"]) == 0
        assert json.loads(capsys.readouterr().out)["step"] >= 100
        from maxentdp.report import collect_runs

        assert [r.skip for r in collect_runs(tmp_path)] == [None]
    finally:
        a.kill()  # SIGKILL: the kernel drops the lock
        a.wait()
    assert rundir.holder(rd) is None
    reached = ckpt.latest_step(rd / "checkpoints")
    assert main(["train", "--resume", str(rd), "--steps", str(reached + 50), "--no-progress"]) == 0
    assert last_step(rd) == reached + 50
    assert ckpt.latest_step(rd / "checkpoints") == reached + 50


def test_locks_of_seed_directories_and_overwrite(tmp_path, capsys):
    parent = tmp_path / "multi"
    for s in (0, 1):
        (parent / f"seed{s}").mkdir(parents=True)
        (parent / f"seed{s}" / "config.json").write_text("{}")
    (parent / "seeds.json").write_text(json.dumps({"seeds": [0, 1]}))
    holder = hold_lock(parent / "seed1")  # e.g. `train --resume multi/seed1` running
    try:
        argv = [
            "train",
            "--env",
            "Pendulum-v1",
            "--steps",
            "300",
            "--seeds",
            "0,1",
            "--run-dir",
            str(parent),
            "--overwrite",
            *TINY_ARGS,
        ]
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert f"{parent / 'seed1'} is being written by process {holder.pid}" in err
        assert sorted(p.name for p in tmp_path.iterdir()) == ["multi"]
    finally:
        holder.kill()
        holder.wait()
    assert rundir.holder(parent / "seed1") is None
    # a directory holding only a lock file is empty for a new run, and the lock is then this process's
    lone = tmp_path / "lone"
    lone.mkdir()
    (lone / ".lock").write_text("12345\n")
    locks = rundir.claim_new(lone, overwrite=False)
    try:
        assert (lone / ".lock").read_text().strip() == str(os.getpid())
        with pytest.raises(rundir.RunDirError, match=f"process {os.getpid()}"):
            rundir.RunDirLock(lone).acquire()
    finally:
        for lk in locks:
            lk.release()


# ---------------------------------------------------------------------------------------------
# Bad input: one paragraph, exit 2
# ---------------------------------------------------------------------------------------------


def _train_argv(rd, *extra):
    return ["train", "--env", "InvertedPendulum-v5", "--steps", "300", "--run-dir", str(rd), *TINY_ARGS, *extra]


def test_more_bad_inputs_are_one_paragraph(tmp_path, capsys, monkeypatch):
    (tmp_path / "f").write_text("a file")
    cur = tmp_path / "cur"
    cur.mkdir()
    (cur / "notes.txt").write_text("mine")
    cases = [
        (_train_argv(tmp_path / "never", "--seed", "-1"), "Invalid --seed=-1"),
        (_train_argv(tmp_path / "f" / "run"), "is a file"),
        (_train_argv("/proc/maxentdp-x"), "Cannot create the run directory /proc/maxentdp-x"),
        (_train_argv(tmp_path / "f"), "is an existing file"),
        (
            [
                "train",
                "--env",
                "broken_envs:BrokenReset-v0",
                "--steps",
                "300",
                "--run-dir",
                str(tmp_path / "never"),
                *TINY_ARGS,
            ],
            "raised OSError in its first reset",
        ),
        (["check-env", "Pendulum-v1", "--steps", "0"], "--steps=0"),
        (["check-env", "Pendulum-v1", "--steps", "-3"], "--steps=-3"),
    ]
    for argv, msg in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert msg in err and "Traceback" not in err, (argv, err)
    assert not (tmp_path / "never").exists() and (tmp_path / "f").read_text() == "a file"
    monkeypatch.chdir(cur)
    assert main(_train_argv(".", "--overwrite")) == 2
    assert "current directory" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cur", "f"]
    with pytest.raises(SystemExit):
        main(["train", "--seeds", "0,x"])
    err = capsys.readouterr().err
    assert "such as 0,1,2" in err and "256,256" not in err


def test_check_env_warns_about_meaningless_action_bounds(capsys):
    assert main(["check-env", "broken_envs:WideAction-v0", "--steps", "20"]) == 0
    out = capsys.readouterr().out
    assert "[warn] action bounds: the action bounds reach 1e+10" in out and "read the warning above" in out


def test_corrupt_config_value_is_blamed_on_the_file(tmp_path, capsys):
    rd = tmp_path / "run"
    rd.mkdir()
    bad = {**Config().to_dict(), "critics": 0}
    (rd / "config.json").write_text(json.dumps({"config": bad}))
    assert main(["train", "--resume", str(rd)]) == 2
    err = capsys.readouterr().err
    assert "config.json holds an invalid critics = 0" in err and "edited or damaged" in err
    assert "--critics" not in err
    assert main(["eval", str(rd)]) == 2  # the same for eval
    assert "config.json holds an invalid critics" in capsys.readouterr().err
    assert sorted(p.name for p in rd.iterdir()) == ["config.json"]  # refused before locking: nothing added


def test_eval_of_a_run_without_checkpoint(tmp_path, capsys):
    rd = tmp_path / "run"
    rd.mkdir()
    (rd / "config.json").write_text(json.dumps({"config": Config(env="Pendulum-v1").to_dict()}))
    assert main(["eval", str(rd)]) == 2
    err = capsys.readouterr().err
    assert "has no checkpoint yet" in err and "--resume" not in err


def test_eval_warns_about_a_checkpoint_of_another_run(tmp_path):
    import shutil

    from maxentdp.evaluation import evaluate_run

    rd = tmp_path / "run"
    shutil.copytree(os.path.join(os.path.dirname(__file__), "fixtures", "run_v1"), rd)
    info = json.loads((rd / "config.json").read_text())
    info["config"]["seed"] = 5  # what a second writer's config.json over seed 0's run looks like
    (rd / "config.json").write_text(json.dumps(info))
    with pytest.warns(UserWarning, match="seed: 5 in config.json, 0 in the checkpoint"):
        assert evaluate_run(rd, episodes=1)["step"] == 60


def test_sweep_env_cannot_leave_the_experiment_directory(tmp_path):
    from maxentdp.errors import ConfigError
    from maxentdp.experiments import load

    for env in ("..", "."):
        p = tmp_path / "x.toml"
        p.write_text(f'steps = 1000\n[variants.v]\n[[grid]]\nenvs = ["{env}"]\n')
        with pytest.raises(ConfigError, match="not an environment id"):
            load(str(p))


# ---------------------------------------------------------------------------------------------
# A user environment failing mid-run: checkpoint of the last good state, exit 4
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("env,call,good", [("Crashing-v0", "step", 60), ("RaisingReset-v0", "reset", 49)])
def test_environment_failing_mid_run_checkpoints_the_last_good_state(tmp_path, capsys, env, call, good):
    rd = tmp_path / "run"
    argv = [
        "train",
        "--env",
        f"broken_envs:{env}",
        "--steps",
        "200",
        "--run-dir",
        str(rd),
        *TINY_ARGS,
        "--eval-episodes",
        "0",
    ]
    assert main(argv) == 4
    err = capsys.readouterr().err
    assert f"raised {'RuntimeError' if call == 'step' else 'ValueError'} in {call}() at step {good + 1}" in err, err
    assert f"checkpoint of the last good state (step {good}) was written" in err and "Traceback" not in err
    latest = ckpt.list_checkpoints(rd / "checkpoints")[-1]
    meta = ckpt.read_meta(latest)
    assert meta.step == good and meta.host["t"] == good
    with np.load(latest / "host.npz") as z:  # the failing step's transition is not stored
        assert z["replay/reward"].shape == (good,)
    if call == "step":  # resumable (the fresh environment runs 60 more steps), even without metrics.csv
        (rd / "metrics.csv").unlink()
        with pytest.warns(UserWarning, match="metrics.csv is missing"):
            assert main(["train", "--resume", str(rd), "--steps", "100", "--no-progress"]) == 0
        assert last_step(rd) == 100


# ---------------------------------------------------------------------------------------------
# Signals during a long evaluation
# ---------------------------------------------------------------------------------------------


def _cpu_seconds(pid):
    """User + system CPU time of a live process, from /proc."""
    fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _wait_with_rusage(p, timeout):
    """(exit status, total CPU seconds) of a child process, reaped with wait4."""
    t = time.time()
    while time.time() - t < timeout:
        pid, status, ru = os.wait4(p.pid, os.WNOHANG)
        if pid:
            p.returncode = os.waitstatus_to_exitcode(status)
            return p.returncode, ru.ru_utime + ru.ru_stime
        time.sleep(0.02)
    p.kill()
    raise AssertionError("did not exit")


@pytest.mark.slow  # ~34 s on 2 cores: beyond the fast tier's budget
def test_sigterm_during_a_long_evaluation_stops_within_seconds(tmp_path, capsys):
    rd = tmp_path / "run"
    p = proc_train(rd, "--env", "Pendulum-v1", "--steps", "200", "--eval-episodes", "5000")
    wait_until(lambda: last_step(rd) >= 100, p)  # the training row of step 100; its evaluation follows
    time.sleep(1.0)
    # On a loaded 2-core machine (the suite runs beside other work) wall time says little, so the bound is on
    # the CPU time the process spends after the signal, and on the wall time only as loosely as the 30 s grace
    # period of SLURM or Kubernetes. Machines differ too: stopping (checkpoint, exit) measured 5.6 CPU-s on a
    # 2.7x slower VM, so the bound is 25 CPU-s, against ~500 CPU-s for the whole evaluation (5000 episodes;
    # 500 took ~50 CPU-s on the faster VM), which is what the test tells apart.
    cpu0 = _cpu_seconds(p.pid)
    t0 = time.monotonic()
    p.send_signal(signal.SIGTERM)
    rc, cpu = _wait_with_rusage(p, timeout=60)
    took, cpu_after = time.monotonic() - t0, cpu - cpu0
    err = p.stderr.read()
    assert rc == 130, err
    assert cpu_after < 25.0 and took < 30.0, f"{cpu_after:.2f} CPU-s, {took:.1f} s from SIGTERM to exit"
    assert "the evaluation in progress was abandoned" in err
    assert eval_steps(rd) == []  # no row of the abandoned evaluation
    assert ckpt.latest_step(rd / "checkpoints") == 100
    # the resumed run repeats the abandoned evaluation first (here with fewer episodes), then goes on
    assert main(["train", "--resume", str(rd), "--eval-episodes", "1", "--no-progress"]) == 0
    assert last_step(rd) == 200 and eval_steps(rd) == [100, 200]
    steps = [int(r["step"]) for r in csv.DictReader(open(rd / "metrics.csv"))]
    assert steps == sorted(steps) and steps.count(100) == 2  # the training row and the evaluation row


def test_eval_of_a_live_run_reads_the_checkpoint_that_replaced_a_pruned_one(tmp_path, monkeypatch, recwarn):
    import shutil

    import jax

    from maxentdp.learner import Learner
    from maxentdp.rundir import read_run_config

    rd = tmp_path / "run"
    shutil.copytree(os.path.join(os.path.dirname(__file__), "fixtures", "run_v1"), rd)
    info = json.loads((rd / "config.json").read_text())
    cfg = read_run_config(rd).resolved()
    target = Learner(cfg, info["obs_dim"], info["act_dim"]).init(jax.random.PRNGKey(0))
    old = rd / "checkpoints" / "step_000000060"
    real = ckpt._load_one

    def pruned_while_read(path, *a):  # the writer saves step 70 and prunes step 60 under the reader
        if path == old and old.exists():
            shutil.copytree(old, rd / "checkpoints" / "step_000000070")
            shutil.rmtree(old)
            raise FileNotFoundError(old / "agent.msgpack")
        return real(path, *a)

    monkeypatch.setattr(ckpt, "_load_one", pruned_while_read)
    meta, _, _ = ckpt.load_latest(rd / "checkpoints", target, with_host=False)
    assert meta.step == 60 and not [w for w in recwarn if "unreadable" in str(w.message)]


def test_a_sweep_trial_on_a_held_directory_is_refused_untouched(tmp_path):
    from maxentdp.experiments import load
    from maxentdp.sweep import run_sweep

    exp = tmp_path / "tiny.toml"
    exp.write_text(
        "steps = 300\nseeds = [0]\n[options]\nbatch_size = 16\nstart_steps = 50\n[variants.vanilla]\n"
        '[[grid]]\nenvs = ["Pendulum-v1"]\n'
    )
    rd = tmp_path / "runs" / "tiny" / "Pendulum-v1" / "vanilla" / "seed0"
    rd.mkdir(parents=True)
    (rd / "notes.txt").write_text("another process's run")
    holder = hold_lock(rd)
    try:
        rec = run_sweep(load(str(exp)), tmp_path / "runs", quiet=True)["Pendulum-v1/vanilla/seed0"]
    finally:
        holder.kill()
        holder.wait()
    assert rec.status == "config error" and rec.exit == 2 and rec.attempts == 1
    assert f"is being written by process {holder.pid}" in open(rec.log).read()
    assert sorted(p.name for p in rd.iterdir()) == [".lock", "notes.txt"]
    assert sorted(p.name for p in rd.parent.iterdir()) == ["seed0"]  # nothing moved aside

"""`maxentdp sweep` end to end on a tiny grid: local processes (killed midway, rerun) and Ray."""

import csv
import dataclasses
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from maxentdp import experiments, rundir
from maxentdp.cli import main
from maxentdp.config import ConfigError
from maxentdp.sweep import Status, TrialRecord, failed, group_command, reached_step, summary_table, trial_command

TINY = """
steps = {steps}
seeds = [0]
preset = "paper"

[options]
actor_hidden = [32, 32]
time_hidden = [16, 16]
fourier_features = 8
critic_hidden = [32, 32]
rnd_hidden = [32]
rnd_embed = 8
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
[variants.rnd]
rnd = true

[[grid]]
envs = ["InvertedPendulum-v5"]
variants = ["vanilla", "rnd"]
{extra}
"""
CRASH = """
[[grid]]
envs = ["broken_envs:Crashing-v0"]
variants = ["vanilla"]
"""


def experiment(tmp_path, steps=300, extra=""):
    p = tmp_path / "tiny.toml"
    p.write_text(TINY.format(steps=steps, extra=extra))
    return str(p)


def sweep_cmd(exp, runs, *more):
    return [sys.executable, "-m", "maxentdp", "sweep", exp, "--runs-dir", str(runs), *more]


def steps_logged(run_dir):
    return [int(r["step"]) for r in csv.DictReader(open(run_dir / "metrics.csv"))]


@pytest.mark.slow  # real sweep and trial processes, SIGKILL-ed and rerun
def test_local_sweep_killed_midway_resumes_retries_and_skips(tmp_path):
    exp, runs = experiment(tmp_path, extra=CRASH), tmp_path / "runs"
    base = runs / "tiny"
    van, rnd = base / "InvertedPendulum-v5" / "vanilla" / "seed0", base / "InvertedPendulum-v5" / "rnd" / "seed0"
    # 1. start the sweep and kill it (and its trials, like a lost machine) once a trial has a checkpoint
    p = subprocess.Popen(
        sweep_cmd(exp, runs, "--parallel", "2", "--retries", "1"),
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.time() + 240
    while not (van / "checkpoints" / "step_000000100").exists() and time.time() < deadline:
        time.sleep(0.2)
    os.killpg(p.pid, signal.SIGKILL)
    p.wait()
    assert (van / "checkpoints" / "step_000000100").exists()
    assert not (van / "checkpoints" / "step_000000300").exists()
    # 2. rerun the same command: the killed trials resume, the crashing one is retried once, then reported
    r = subprocess.run(
        sweep_cmd(exp, runs, "--parallel", "2", "--retries", "1", "--heartbeat", "0.5"),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 1, r.stderr
    # progress: each start (new, resumed, retried) and a heartbeat line per running trial
    assert "start InvertedPendulum-v5/vanilla/seed0 (resume from step 100)" in r.stderr
    assert (
        "start broken_envs:Crashing-v0/vanilla/seed0 (new, attempt 2)" in r.stderr
        or "start broken_envs:Crashing-v0/vanilla/seed0 (resume" in r.stderr
    )
    assert "running InvertedPendulum-v5/" in r.stderr and "/300, last evaluation" in r.stderr
    assert "did not finish" in r.stderr and "broken_envs:Crashing-v0/vanilla/seed0" in r.stderr
    status = json.loads((base / "sweep.json").read_text())["trials"]
    crash = status["broken_envs:Crashing-v0/vanilla/seed0"]
    assert crash["status"] == "failed" and crash["attempts"] == 2 and crash["exit"] == 4
    assert status["InvertedPendulum-v5/vanilla/seed0"]["status"] == "done"
    assert "simulated crash" in open(crash["log"]).read()
    log = open(status["InvertedPendulum-v5/vanilla/seed0"]["log"]).read()
    assert "resumed from step 100" in log  # not restarted from scratch
    # each new trial was started from its configuration file, which holds the trial's configuration
    conf = base / "configs" / "InvertedPendulum-v5.rnd.seed0.json"
    assert f"train --config {conf} --run-dir {rnd}" in open(status["InvertedPendulum-v5/rnd/seed0"]["log"]).read()
    saved = json.loads((rnd / "config.json").read_text())["config"]
    assert json.loads(conf.read_text()) == saved and saved["rnd"] is True and saved["steps"] == 300
    for rd in (van, rnd):
        assert steps_logged(rd)[-1] == 300
        logged = steps_logged(rd)  # every step once, in order (eval rows repeat a step)
        assert logged == sorted(logged) and sorted(set(logged)) == list(range(50, 301, 50))
        assert json.loads((rd / "trial.json").read_text())["variant"] == rd.parent.name
    assert "failed" in r.stdout and "done" in r.stdout  # the summary table
    assert (base / "experiment.toml").read_text() == open(exp).read()
    # 3. without the broken task everything is done: nothing runs, exit 0
    r = subprocess.run(
        sweep_cmd(exp, runs, "--only", "InvertedPendulum-v5"), capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 0, r.stderr
    assert "2 already done, 0 to run" in r.stderr and "done (skipped)" in r.stdout


def test_sweep_bad_input_is_one_paragraph(tmp_path, capsys):
    assert main(["sweep", "nope"]) == 2
    assert main(["sweep", experiment(tmp_path), "--parallel", "0", "--runs-dir", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "Unknown experiment 'nope'" in err and "--parallel=0" in err and "Traceback" not in err


def test_pin_deals_the_cores_into_disjoint_slots_and_refuses_too_few():
    from maxentdp.sweep import core_slots, thread_env

    assert core_slots(2, {1, 0}) == [(0,), (1,)]
    assert core_slots(2, {0, 1, 2, 3, 5}) == [(0, 1), (2, 3)]  # the fifth core unused: equal shares
    assert core_slots(1, {4, 6}) == [(4, 6)]
    with pytest.raises(ConfigError, match=r"--parallel=3 .* may run on 2 \(0, 1\)\. Lower --parallel to at most 2"):
        core_slots(3, {0, 1})
    one, two = thread_env(1)["XLA_FLAGS"], thread_env(2)["XLA_FLAGS"]
    assert "--xla_cpu_multi_thread_eigen=false" in one and "intra_op_parallelism_threads=1" in one
    assert "--xla_cpu_multi_thread_eigen=true" in two and "intra_op_parallelism_threads=2" in two


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="CPU affinity is Linux's")
def test_pinned_trials_run_on_their_own_cores_with_their_thread_flags(tmp_path, monkeypatch):
    """The local backend's real launch path with --pin: each trial process (here a script standing in for python,
    which prints what it was given) runs with its slot's affinity and XLA flags, and two trials at once get
    different slots; the log's header names the cores."""
    from maxentdp import sweep

    cores = sorted(os.sched_getaffinity(0))
    if len(cores) < 2:
        pytest.skip("needs two cores")
    fake = tmp_path / "python"
    fake.write_text('#!/bin/sh\nsleep 1\ngrep Cpus_allowed_list /proc/self/status\necho "XLA=$XLA_FLAGS"\n')
    fake.chmod(0o755)
    monkeypatch.setattr(sys, "executable", str(fake))
    backend = sweep.LocalBackend(2, pin=True)
    logs = [tmp_path / f"t{i}.log" for i in range(2)]
    for log in logs:
        backend.submit(["train"], log)
    done = []
    while len(done) < 2:
        done += backend.wait(timeout=30)
    backend.close()
    assert [r["exit"] for _, r in done] == [0, 0]
    seen = []
    for log in logs:
        text = log.read_text()
        (allowed,) = re.findall(r"Cpus_allowed_list:\s*(\S+)", text)
        header = re.search(r"cores (\S+) ", text).group(1)
        assert allowed == header and "intra_op_parallelism_threads=1" in text
        seen.append(allowed)
    assert sorted(seen) == [str(cores[0]), str(cores[1])]


def test_pin_is_refused_for_ray_and_for_more_trials_than_cores(tmp_path, capsys):
    exp, runs = experiment(tmp_path), tmp_path / "runs"
    assert main(["sweep", exp, "--runs-dir", str(runs), "--backend", "ray", "--pin"]) == 2
    n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1
    assert main(["sweep", exp, "--runs-dir", str(runs), "--pin", "--parallel", str(n + 1)]) == 2
    err = capsys.readouterr().err
    too_many = f"Lower --parallel to at most {n}" if hasattr(os, "sched_setaffinity") else "--pin needs Linux"
    assert "Ray places its trials itself" in err and too_many in err
    assert "Traceback" not in err
    assert not runs.exists() or not any(runs.rglob("*.json"))  # refused before anything is written


@pytest.mark.slow  # a local Ray instance and real trial processes, SIGTERM-ed and rerun
@pytest.mark.cluster  # run alone: beside the slow tier its two trials share a core (251 s against 90 s alone)
def test_ray_sweep_stopped_midway_resumes(tmp_path):
    pytest.importorskip("ray")
    # Long enough trials (3000 tiny steps) that the stop lands midway: at 1000 steps one trial once finished
    # in the second between its checkpoint at step 100 and the signal reaching it.
    steps = 3000
    exp, runs = experiment(tmp_path, steps=steps), tmp_path / "runs"
    van = runs / "tiny" / "InvertedPendulum-v5" / "vanilla" / "seed0"
    # 1. a Ray sweep stopped with SIGTERM once a trial has its first checkpoint: the running Ray tasks are
    #    cancelled, their trials checkpoint at the current step and stop, the sweep exits 130
    err = open(tmp_path / "sweep1.err", "w")
    p = subprocess.Popen(
        sweep_cmd(exp, runs, "--backend", "ray", "--cpus-per-trial", "1"),
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=err,
    )
    # (a wait bound only: on a loaded 2-core machine Ray's start and two trial compilations can take minutes)
    deadline = time.time() + 600
    while not (van / "checkpoints" / "step_000000100").exists() and time.time() < deadline:
        time.sleep(0.2)
    p.send_signal(signal.SIGTERM)
    assert (van / "checkpoints" / "step_000000100").exists(), "no trial reached its first checkpoint in 600 s"
    assert p.wait(timeout=300) == 130, open(tmp_path / "sweep1.err").read()
    status = json.loads((runs / "tiny" / "sweep.json").read_text())["trials"]
    assert status["InvertedPendulum-v5/vanilla/seed0"]["status"] == "interrupted"
    stopped_at = reached_step(van)
    assert 100 <= stopped_at < steps
    # 2. rerun: the stopped trials resume from their checkpoints and finish
    r = subprocess.run(
        sweep_cmd(exp, runs, "--backend", "ray", "--cpus-per-trial", "1"), capture_output=True, text=True, timeout=600
    )
    assert r.returncode == 0, r.stdout + r.stderr
    status = json.loads((runs / "tiny" / "sweep.json").read_text())["trials"]
    assert {k: v["status"] for k, v in status.items()} == {
        "InvertedPendulum-v5/vanilla/seed0": "done",
        "InvertedPendulum-v5/rnd/seed0": "done",
    }
    log = open(status["InvertedPendulum-v5/vanilla/seed0"]["log"]).read()
    assert "stopped by signal" in log and f"resumed from step {stopped_at}" in log
    assert steps_logged(van)[-1] == steps
    # the report of this real sweep: one row per variant, the final evaluation of each run
    assert main(["report", str(runs), "--out", str(tmp_path / "report")]) == 0
    rows = list(csv.DictReader(open(tmp_path / "report" / "table1.csv")))
    assert [(r["task"], r["variant"], r["n"]) for r in rows] == [
        ("InvertedPendulum-v5", "vanilla", "1"),
        ("InvertedPendulum-v5", "rnd", "1"),
    ]
    for r in rows:
        rd = runs / "tiny" / "InvertedPendulum-v5" / r["variant"] / "seed0"
        evals = [row["eval/return_mean"] for row in csv.DictReader(open(rd / "metrics.csv")) if row["eval/return_mean"]]
        assert float(r["mean"]) == pytest.approx(float(evals[-1]))
    assert (tmp_path / "report" / "fig1_learning_curves.png").stat().st_size > 1000


@pytest.mark.slow  # two real sweeps, each starting a training process
def test_vectorized_seeds_sweep_and_group_resume(tmp_path):
    exp, runs = experiment(tmp_path, steps=200), tmp_path / "runs"
    group = runs / "tiny" / "InvertedPendulum-v5" / "vanilla"
    common = ["--only", "*/vanilla", "--seeds", "0,1", "--vectorize-seeds"]
    r = subprocess.run(sweep_cmd(exp, runs, *common, "--steps", "100"), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert json.loads((group / "seeds.json").read_text())["seeds"] == [0, 1]
    # extending the budget resumes the group as a whole: one process for both seeds
    r = subprocess.run(sweep_cmd(exp, runs, *common), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    status = json.loads((runs / "tiny" / "sweep.json").read_text())["trials"]
    assert [status[f"InvertedPendulum-v5/vanilla/seed{s}"]["status"] for s in (0, 1)] == ["done", "done"]
    log = open(status["InvertedPendulum-v5/vanilla/seed0"]["log"]).read()
    assert log.count("--seeds 0,1") == 1 and log.count(f"--resume {group}") == 1
    assert log.count("resumed from step 100") == 2
    for s in (0, 1):
        assert steps_logged(group / f"seed{s}")[-1] == 200
        assert json.loads((group / f"seed{s}" / "trial.json").read_text())["seed"] == s
    assert steps_logged(group / "seed0") == steps_logged(group / "seed1")


def test_list_show_and_dry_run(tmp_path, capsys):
    assert main(["sweep", "--list"]) == 0
    out = capsys.readouterr().out
    assert "seed-table1" in out and "150 trials" in out and "quick" in out
    assert main(["sweep", "--show", "seed-table1"]) == 0
    assert "[[grid]]" in capsys.readouterr().out
    assert main(["sweep", experiment(tmp_path), "--dry-run", "--runs-dir", str(tmp_path / "r")]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 2 and all(" new " in ln and "maxentdp train" in ln for ln in lines)
    assert "--config" in lines[1] and "rnd=true" in lines[1] and "rnd=true" not in lines[0]
    assert not (tmp_path / "r").exists()  # a dry run writes nothing (not even the configuration files)


def test_layout_and_commands(tmp_path):
    exp = experiments.load(experiment(tmp_path, extra=CRASH))
    exp_dir = rundir.experiment_dir(tmp_path / "runs", exp.name)
    assert exp_dir == (tmp_path / "runs" / "tiny").resolve()
    van, crash = exp.trials[0], exp.trials[-1]
    assert van.run_dir(exp_dir) == exp_dir / "InvertedPendulum-v5" / "vanilla" / "seed0"
    assert crash.run_dir(exp_dir) == exp_dir / "broken_envs_Crashing-v0" / "vanilla" / "seed0"
    conf = exp_dir / "configs" / "InvertedPendulum-v5.vanilla.seed0.json"
    assert trial_command(van, exp_dir) == [
        "train",
        "--config",
        str(conf),
        "--run-dir",
        str(van.run_dir(exp_dir)),
        "--overwrite",
        "--no-progress",
    ]
    group = group_command([van, dataclasses.replace(van, seed=1)], exp_dir)
    assert group[:5] == [
        "train",
        "--config",
        str(exp_dir / "configs" / "InvertedPendulum-v5.vanilla.seeds.json"),
        "--seeds",
        "0,1",
    ] and group[5:7] == ["--run-dir", str(van.run_dir(exp_dir).parent)]
    log = rundir.trial_log(exp_dir, crash.env, "vanilla", 0)
    assert log == exp_dir / "logs" / "broken_envs_Crashing-v0.vanilla.seed0.log"
    assert not exp_dir.exists()  # commands and names are computed, nothing is written
    # `maxentdp train` without --run-dir: runs/<env>-<timestamp>
    name = rundir.default_run_dir("InvertedPendulum-v5")
    assert name.parent == Path("runs") and re.fullmatch(r"InvertedPendulum-v5-\d{8}-\d{6}", name.name)


def test_skip_recorded_counts_trials_recorded_in_an_earlier_report(tmp_path, capsys):
    """A study moved to a machine without its run directories: trials that an earlier report's
    evaluations.csv records at their budget are done; one recorded short of it is still to run."""
    exp, runs = experiment(tmp_path), tmp_path / "runs"
    record = tmp_path / "evaluations.csv"
    record.write_text(
        "env,variant,seed,step,return_mean,wall_s\n"
        "InvertedPendulum-v5,vanilla,0,100,5.0,1.0\nInvertedPendulum-v5,vanilla,0,300,42.0,3.0\n"
        "InvertedPendulum-v5,rnd,0,100,7.0,1.0\n"
    )
    assert main(["sweep", exp, "--dry-run", "--runs-dir", str(runs), "--skip-recorded", str(record)]) == 0
    van, rnd = capsys.readouterr().out.splitlines()
    assert " done (recorded) " in van and " new " in rnd
    record.write_text(record.read_text() + "InvertedPendulum-v5,rnd,0,300,9.0,3.0\n")
    assert main(["sweep", exp, "--runs-dir", str(runs), "--skip-recorded", str(record)]) == 0
    status = json.loads((runs / "tiny" / "sweep.json").read_text())["trials"]
    assert {k: (r["status"], r["final_eval"]) for k, r in status.items()} == {
        "InvertedPendulum-v5/vanilla/seed0": ("done (recorded)", 42.0),
        "InvertedPendulum-v5/rnd/seed0": ("done (recorded)", 9.0),
    }
    assert not (runs / "tiny" / "InvertedPendulum-v5").exists()  # nothing ran
    capsys.readouterr()
    bad = tmp_path / "bad.csv"
    bad.write_text("env,step\nx,1\n")
    assert main(["sweep", exp, "--runs-dir", str(tmp_path / "r2"), "--skip-recorded", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "--skip-recorded" in err and "lacks the column(s) variant" in err and "Traceback" not in err
    assert not (tmp_path / "r2").exists()


def test_a_changed_experiment_file_is_kept_once_beside_the_first(tmp_path, capsys):
    """Each version of the experiment file is kept once with the runs, however many commands resume the study."""
    exp, runs = experiment(tmp_path), tmp_path / "runs"
    record = tmp_path / "evaluations.csv"  # every trial recorded at its budget: the sweeps run nothing
    record.write_text(
        "env,variant,seed,step,return_mean,wall_s\n"
        "InvertedPendulum-v5,vanilla,0,300,42.0,3.0\nInvertedPendulum-v5,rnd,0,300,9.0,3.0\n"
    )
    sweep = ["sweep", exp, "--runs-dir", str(runs), "--skip-recorded", str(record)]
    first = Path(exp).read_text()
    assert main(sweep) == 0
    changed = first.replace("[variants.vanilla]", "# a comment\n[variants.vanilla]")
    Path(exp).write_text(changed)
    capsys.readouterr()
    for _ in range(3):
        assert main(sweep) == 0
    kept = sorted((runs / "tiny").glob("experiment*.toml"))  # the dated copy sorts first
    assert kept[1].name == "experiment.toml" and re.fullmatch(r"experiment\.\d{8}-\d{6}\.toml", kept[0].name)
    assert [p.read_text() for p in kept] == [changed, first]
    assert capsys.readouterr().err.count("differs from the copy kept") == 1
    Path(exp).write_text(first)  # back to the first version: nothing new
    assert main(sweep) == 0
    assert sorted((runs / "tiny").glob("experiment*.toml")) == kept


def test_study_driver_runs_its_stages_in_order_and_stops_on_a_stop(tmp_path):
    """benchmarks/mujoco100k.sh: the study's stages, then its cause runs, each with the options given after RUNS_DIR;
    a failed stage (exit 1) does not hold up the next one, a stop (130) ends the script with its code."""
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "mujoco100k.sh"
    fake_bin, log = tmp_path / "bin", tmp_path / "calls.txt"
    fake_bin.mkdir()
    fake = fake_bin / "maxentdp"  # records its arguments, exits with the code for the n-th call in CODES
    fake.write_text(
        '#!/usr/bin/env bash\necho "$*" >> "$LOG"\nn=$(wc -l < "$LOG")\n'
        'codes=($CODES)\nexit "${codes[$((n - 1))]:-0}"\n'
    )
    fake.chmod(0o755)

    def drive(codes):
        log.unlink(missing_ok=True)
        env = {**os.environ, "PATH": f"{fake_bin}{os.pathsep}{os.environ['PATH']}", "LOG": str(log), "CODES": codes}
        cmd = ["bash", str(script), "RUNS", "--skip-recorded", "rec.csv"]
        done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=60)
        return done.returncode, log.read_text().splitlines()

    rc, calls = drive("1 0 0 0 0 0 0")
    assert rc == 0
    common, extra = "--runs-dir RUNS --order seed", "--skip-recorded rec.csv"
    assert calls == [
        f"sweep mujoco-100k {common} --seeds 0,1 --only */vanilla --only */sac {extra}",
        f"sweep mujoco-100k {common} --seeds 0 --only */auto-alpha {extra}",
        f"sweep mujoco-100k {common} --seeds 2 --only */vanilla --only */sac {extra}",
        f"sweep mujoco-100k {common} {extra}",
        f"sweep mujoco-100k-causes {common} --seeds 0 {extra}",
        f"sweep mujoco-100k-causes {common} --only HalfCheetah-v5/* {extra}",
        f"sweep mujoco-100k-causes {common} {extra}",
    ]
    rc, calls = drive("0 130")
    assert rc == 130 and len(calls) == 2


def test_trial_records_are_typed_and_keep_the_sweep_json_format():
    """A record is a dataclass with a Status; sweep.json holds its fields, the optional ones only once known, and
    the status as the string the progress lines show; only the three done states count as finished."""
    rec = TrialRecord("Pendulum-v1", "base", 0, 300, "/runs/x", "/runs/x.log")
    assert rec.to_json() == {
        "env": "Pendulum-v1",
        "variant": "base",
        "seed": 0,
        "steps": 300,
        "run_dir": "/runs/x",
        "log": "/runs/x.log",
        "attempts": 0,
        "status": "pending",
        "exit": None,
        "history": [],
    }
    rec.status, rec.final_eval, rec.wall_s, rec.attempts = Status.DONE, -150.0, 12.34, 1
    assert json.loads(json.dumps(rec.to_json()))["status"] == "done" and f"{rec.status}" == "done"
    assert rec.to_json()["final_eval"] == -150.0 and "node" not in rec.to_json()
    assert {s.value for s in Status if s.finished} == {"done", "done (skipped)", "done (recorded)"}
    other = dataclasses.replace(rec, status=Status.RETRYING, final_eval=None, wall_s=None)
    assert failed({"a": rec, "b": other}) == ["b"]
    table = summary_table({"a": rec, "b": other}).splitlines()
    assert table[1].split() == ["a", "done", "1", "-150.0", "12"] and table[2].split() == ["b", "retrying", "1"]

"""Reliability, third round: a resume refuses what the checkpoint contradicts, an environment fault mid-run
checkpoints, no traceback or silent misreading, errors before the heavy imports."""

import csv
import json
import os
import shutil
import subprocess
import sys
import time

import broken_envs  # noqa: F401  (registers the broken environments)
import pytest

from conftest import TINY_ARGS, last_step
from maxentdp import checkpoint as ckpt
from maxentdp.cli import main

#: The base run of most tests: Good-v0 (50-step episodes), 200 steps, an evaluation (1 episode), a row and a
#: checkpoint every 100 steps, both checkpoints kept.
BASE = ["--env", "broken_envs:Good-v0", "--steps", "200", *TINY_ARGS, "--eval-episodes", "1", "--keep-checkpoints", "3"]


def snapshot(rd):
    """Every file under ``rd`` (but the lock) with its bytes."""
    return {str(p.relative_to(rd)): p.read_bytes() for p in sorted(rd.rglob("*")) if p.is_file() and p.name != ".lock"}


def no_traceback(err: str) -> bool:
    return "Traceback" not in err and err.count("maxentdp: error:") == 1


@pytest.fixture(scope="module")
def base_run(tmp_path_factory):
    rd = tmp_path_factory.mktemp("base") / "run"
    assert main(["train", "--run-dir", str(rd), *BASE]) == 0
    return rd


def copy_run(base, tmp_path, name="run"):
    rd = tmp_path / name
    shutil.copytree(base, rd)
    return rd


def edit_config(rd, **fields):
    info = json.loads((rd / "config.json").read_text())
    for part in ("config", "resolved"):
        info[part].update(fields)
    (rd / "config.json").write_text(json.dumps(info, indent=1))


def rows(rd, name="metrics.csv"):
    with open(rd / name, newline="") as f:
        return list(csv.reader(f))


# ---------------------------------------------------------------------------------------------
# A resume refuses a config.json that contradicts the checkpoint
# ---------------------------------------------------------------------------------------------


@pytest.mark.slow  # ~40 s on 2 cores: beyond the fast tier's budget
@pytest.mark.parametrize(
    "field,value,shown", [("critics", 3, "critics = 3"), ("actor_hidden", [64, 64], "actor_hidden")]
)
def test_resume_refuses_a_config_json_that_contradicts_the_checkpoint(base_run, tmp_path, capsys, field, value, shown):
    rd = copy_run(base_run, tmp_path)
    edit_config(rd, **{field: value})
    before = snapshot(rd)
    capsys.readouterr()
    assert main(["train", "--resume", str(rd), "--steps", "300", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "contradicts the checkpoint of step 200" in err and shown in err and no_traceback(err), err
    assert snapshot(rd) == before  # nothing written


def test_a_checkpoint_without_its_configuration_is_checked_by_its_shapes(base_run, tmp_path, capsys):
    rd = copy_run(base_run, tmp_path)
    for path in ckpt.list_checkpoints(rd / "checkpoints"):  # what a checkpoint that records no configuration holds
        meta = json.loads((path / "meta.json").read_text())
        del meta["config"]
        (path / "meta.json").write_text(json.dumps(meta))
    edited = copy_run(rd, tmp_path, "edited")
    edit_config(edited, critics=3)
    capsys.readouterr()
    assert main(["train", "--resume", str(edited), "--steps", "300", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "contradicts the checkpoint" in err and "in the checkpoint" in err and "/critic" in err, err
    assert no_traceback(err)
    assert main(["eval", str(edited), "--episodes", "1"]) == 2  # eval refuses it too (it used to evaluate 2 critics)
    err = capsys.readouterr().err
    assert "does not fit the configuration in config.json" in err and no_traceback(err), err
    # unedited, it resumes as before
    assert main(["train", "--resume", str(rd), "--steps", "300", "--no-progress"]) == 0
    assert ckpt.latest_step(rd / "checkpoints") == 300


# ---------------------------------------------------------------------------------------------
# An observation that changes shape mid-run: exit 4, one paragraph, the last good state checkpointed
# ---------------------------------------------------------------------------------------------


def test_an_observation_changing_shape_mid_run_checkpoints_and_exits_4(tmp_path, capsys):
    rd = tmp_path / "run"
    argv = ["train", "--run-dir", str(rd), *BASE, "--env", "broken_envs:ShapeShift-v0", "--eval-episodes", "0"]
    assert main(argv) == 4
    err = capsys.readouterr().err
    assert "returned an observation of shape (4,) and dtype float64" in err, err
    assert "has shape (3,) and dtype float32" in err and "at step 121: step() returned" in err
    assert "checkpoint of the last good state (step 120) was written" in err and no_traceback(err)
    assert ckpt.read_meta(ckpt.list_checkpoints(rd / "checkpoints")[-1]).host["t"] == 120


def test_a_first_observation_of_the_wrong_shape_is_refused_before_anything_is_written(tmp_path, capsys):
    rd = tmp_path / "run"
    assert main(["train", "--run-dir", str(rd), *BASE, "--env", "broken_envs:WrongShapeReset-v0"]) == 2
    err = capsys.readouterr().err
    assert "returned an observation of shape (4,)" in err and "first reset" in err and no_traceback(err), err
    assert not rd.exists()


# ---------------------------------------------------------------------------------------------
# metrics.csv and wall.csv on resume
# ---------------------------------------------------------------------------------------------


def test_a_torn_metrics_header_is_rebuilt_on_resume(base_run, tmp_path):
    rd = copy_run(base_run, tmp_path)
    with open(rd / "metrics.csv", "r+") as f:
        f.truncate(40)  # `truncate -s 40 metrics.csv`: a header cut within its fields, no rows
    with pytest.warns(UserWarning, match="header did not match this run's columns"):
        assert main(["train", "--resume", str(rd), "--steps", "300", "--no-progress"]) == 0
    table = rows(rd)
    assert table[0] == rows(base_run)[0]  # the run's header
    assert all(len(r) == len(table[0]) for r in table) and [r[0] for r in table[1:]][-1] == "300"
    from maxentdp.report import collect_runs

    assert [r.skip for r in collect_runs(tmp_path)] == [None]  # report reads the run


def test_an_older_header_keeps_its_rows_under_the_new_one(base_run, tmp_path):
    rd = copy_run(base_run, tmp_path)
    table = rows(rd)
    drop = table[0].index("train/episodes")  # a metrics.csv of a version that did not write this column
    with open(rd / "metrics.csv", "w", newline="") as f:
        csv.writer(f).writerows([r[:drop] + r[drop + 1 :] for r in table])
    with pytest.warns(UserWarning, match="rebuilt under the run's header with its"):
        assert main(["train", "--resume", str(rd), "--steps", "300", "--no-progress"]) == 0
    new = rows(rd)
    assert new[0] == table[0] and all(len(r) == len(new[0]) for r in new)
    old_rows = [r for r in new[1:] if int(r[0]) <= 200]
    assert len(old_rows) == len(table) - 1 and all(r[drop] == "" for r in old_rows)
    assert [r[:drop] for r in old_rows] == [r[:drop] for r in table[1:]]


def test_a_header_of_foreign_columns_above_rows_is_refused(base_run, tmp_path, capsys):
    rd = copy_run(base_run, tmp_path)
    text = (rd / "metrics.csv").read_text().replace("train/critic_loss", "train/other_loss", 1)
    (rd / "metrics.csv").write_text(text)
    capsys.readouterr()
    assert main(["train", "--resume", str(rd), "--steps", "300", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "names columns this run does not write (train/other_loss)" in err and no_traceback(err), err
    assert (rd / "metrics.csv").read_text() == text and ckpt.latest_step(rd / "checkpoints") == 200


def test_a_policy_writes_only_the_metrics_it_has_and_old_sac_files_resume(tmp_path):
    """--algo sac has no QNE weights, so no train/qne_weight_max column (older versions wrote 0.0 there); a
    resumed SAC run whose metrics.csv has that column rebuilds the file without it instead of refusing."""
    from maxentdp.config import make_config
    from maxentdp.learner import Learner
    from maxentdp.logger import MetricsLogger

    names = {algo: Learner(make_config("fast", algo=algo), 3, 1).metric_names for algo in ("maxentdp", "sac")}
    assert "train/qne_weight_max" in names["maxentdp"] and "train/qne_weight_max" not in names["sac"]
    cols = list(names["sac"])
    old = ["step", *cols[:6], "train/qne_weight_max", *cols[6:]]
    with open(tmp_path / "metrics.csv", "w", newline="") as f:
        csv.writer(f).writerows([old, ["100", *["1.5"] * 6, "0.0", *["2.5"] * (len(cols) - 6)]])
    with pytest.warns(UserWarning, match="rebuilt under the run's header"):
        MetricsLogger(tmp_path, cols, resume_step=100, tensorboard=False).close()
    assert rows(tmp_path) == [["step", *cols], ["100", *["1.5"] * 6, *["2.5"] * (len(cols) - 6)]]


def test_wall_csv_is_cut_back_on_resume(base_run, tmp_path):
    rd = copy_run(base_run, tmp_path)
    shutil.rmtree(ckpt.list_checkpoints(rd / "checkpoints")[-1])  # resume from step 100 (the newest lost)
    assert [r[0] for r in rows(rd, "wall.csv")] == ["step", "100", "200"]
    assert main(["train", "--resume", str(rd), "--no-progress"]) == 0
    assert [r[0] for r in rows(rd, "wall.csv")] == ["step", "100", "200"]  # step 200 once, from the resumed run


# ---------------------------------------------------------------------------------------------
# Bad input: one paragraph, exit 2, before anything is written
# ---------------------------------------------------------------------------------------------


def _immutable(path) -> bool:
    """Make ``path`` unwritable to this process (``chattr +i``, or without root ``chmod a-w``)."""
    if subprocess.run(["chattr", "+i", str(path)], capture_output=True).returncode == 0:
        return True
    if os.geteuid() != 0:
        os.chmod(path, 0o555)
        return True
    return False


def _mutable(path) -> None:
    subprocess.run(["chattr", "-i", str(path)], capture_output=True)
    os.chmod(path, 0o755)


def test_more_bad_inputs_are_one_paragraph_and_write_nothing(base_run, tmp_path, capsys):
    (tmp_path / "afile").write_text("a file")
    new = str(tmp_path / "never")
    pend = ["train", "--env", "Pendulum-v1", "--run-dir", new, "--no-progress"]
    cases = [
        (pend + ["--steps", "100000000000000"], "needs 3,352,761.3 GiB"),  # 1e14 steps: the replay's bytes
        (
            pend + ["--steps", "1000", "--start-steps", "300", "--buffer-size", "1000000000000"],
            "(--buffer-size 1000000000000)",
        ),
        (["train", "--env", "Pendulum-v1", "--run-dir", str(tmp_path / ("x" * 300))], "is 300 bytes long"),
        (["eval", str(base_run), "--video", str(tmp_path / "afile" / "x.mp4")], "is a file, so no video"),
        (["report", str(base_run.parent), "--out", str(tmp_path / "rep"), "--bootstrap", "1000000000000"], "1,000,000"),
    ]
    for argv, msg in cases:
        t0 = time.perf_counter()
        rc = main(argv)
        err = capsys.readouterr().err
        assert rc == 2 and msg in err and no_traceback(err), (argv, err)
        assert time.perf_counter() - t0 < 30, argv  # (no replay allocated, no training: a guard, not a benchmark)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


def test_resume_of_a_directory_that_cannot_be_written(base_run, tmp_path, capsys):
    rd = copy_run(base_run, tmp_path)
    if not _immutable(rd):
        pytest.skip("neither chattr +i nor an unprivileged chmod can make a directory unwritable here")
    try:
        assert main(["train", "--resume", str(rd), "--steps", "300", "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert "cannot be written by this process" in err and no_traceback(err), err
    finally:
        _mutable(rd)
    assert ckpt.latest_step(rd / "checkpoints") == 200


@pytest.mark.parametrize(
    "text,msg",
    [
        ('steps = 1000\nseeds = 3\n[variants.v]\n[[grid]]\nenvs = ["Pendulum-v1"]\n', "seeds must be a list"),
        ('steps = 1000\n[variants.v]\n[[grid]]\nenvs = "Pendulum-v1"\n', "envs must be a list of strings"),
        (
            'steps = 1000\n[variants.a]\n[variants.b]\n[[grid]]\nenvs = ["Pendulum-v1"]\nvariants = "ab"\n',
            "variants must be a list of strings",
        ),
    ],
    ids=["seeds-int", "envs-str", "variants-str"],
)
def test_experiment_values_of_the_wrong_type_are_refused(tmp_path, capsys, text, msg):
    p = tmp_path / "x.toml"
    p.write_text(text)
    assert main(["sweep", str(p), "--dry-run", "--runs-dir", str(tmp_path / "runs")]) == 2
    err = capsys.readouterr()
    assert msg in err.err and no_traceback(err.err) and err.out == "", err
    assert not (tmp_path / "runs").exists()


def test_errors_come_before_jax_is_imported(base_run, tmp_path):
    """A bad option, path or environment id is answered before JAX (seconds to import) is loaded."""
    (tmp_path / "afile").write_text("x")
    (tmp_path / "bad.toml").write_text('steps = 1000\n[variants.v]\n[[grid]]\nenvs = "Pendulum-v1"\n')
    cases = [
        ["train", "--env", "Nope-v0", "--run-dir", str(tmp_path / "n")],
        ["sweep", str(tmp_path / "bad.toml"), "--dry-run", "--runs-dir", str(tmp_path / "n")],
        ["train", "--env", "Pendulum-v1", "--steps", "100000000000000", "--run-dir", str(tmp_path / "n")],
        ["train", "--resume", str(tmp_path / "afile")],
        ["train", "--resume", str(base_run), "--critics", "3"],
        ["eval", str(tmp_path)],
        ["eval", str(base_run), "--video", str(tmp_path / "afile" / "v.mp4")],
    ]
    code = (
        "import json, sys; from maxentdp.cli import main; rcs = [main(a) for a in json.loads(sys.argv[1])]; "
        "print(json.dumps([rcs, 'jax' in sys.modules]))"
    )
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", code, json.dumps(cases)], capture_output=True, text=True, timeout=120)
    took = time.perf_counter() - t0
    rcs, jax_loaded = json.loads(r.stdout.splitlines()[-1])
    assert rcs == [2] * len(cases) and not jax_loaded, r.stderr
    assert r.stderr.count("maxentdp: error:") == len(cases) and "Traceback" not in r.stderr
    print(f"{len(cases)} refusals in one process: {took:.2f} s")  # ~1.5 s here, against ~3.5 s for one with JAX


# ---------------------------------------------------------------------------------------------
# The command line: no abbreviations, one paragraph per parse error, messages worded per command
# ---------------------------------------------------------------------------------------------


def test_options_are_not_abbreviated_and_parse_errors_are_one_paragraph(tmp_path, capsys):
    for argv, msg in [
        (
            ["train", "--step", "100", "--run-dir", str(tmp_path / "n")],
            "unrecognized arguments: --step 100. Did you mean --steps?",
        ),
        (["train", "--preset", "turbo"], "invalid choice: 'turbo'"),
        (["eval", str(tmp_path), "--episode", "3"], "Did you mean --episodes?"),
    ]:
        with pytest.raises(SystemExit) as e:
            main(argv)
        err = capsys.readouterr().err
        assert e.value.code == 2 and msg in err and "usage:" not in err and err.count("\n") == 1, err
    assert not (tmp_path / "n").exists()


def test_each_command_words_its_own_message_for_a_path_that_is_no_run(tmp_path, capsys):
    import maxentdp
    from maxentdp.errors import RunDirError

    (tmp_path / "afile").write_text("x")
    for path, what in [(tmp_path / "afile", "is a file, not a run directory"), (tmp_path, "not a maxentdp run")]:
        assert main(["eval", str(path)]) == 2
        err = capsys.readouterr().err
        assert what in err and "Pass `maxentdp eval` a run directory" in err and "--resume" not in err, err
        assert main(["train", "--resume", str(path)]) == 2
        err = capsys.readouterr().err
        assert what in err and "Point --resume at" in err, err
        with pytest.raises(RunDirError, match=what) as e:
            maxentdp.load(path)
        assert "maxentdp.load()" in str(e.value) and "--resume" not in str(e.value)


# ---------------------------------------------------------------------------------------------
# eval of a run without evaluations; report
# ---------------------------------------------------------------------------------------------


def test_eval_of_a_run_trained_without_evaluations_gives_json(tmp_path, capsys):
    rd = tmp_path / "run"
    assert main(["train", "--run-dir", str(rd), *BASE, "--steps", "100", "--eval-episodes", "0"]) == 0
    capsys.readouterr()
    with pytest.warns(UserWarning, match="trained with --eval-episodes 0"):
        assert main(["eval", str(rd), "--json"]) == 0
    out = json.loads(capsys.readouterr().out, parse_constant=lambda c: pytest.fail(f"{c} is not JSON"))
    assert out["episodes"] == 10 and out["length_mean"] == 50.0


def test_report_follows_links_counts_a_copied_seed_once_and_refuses_junk(base_run, tmp_path, capsys):
    from maxentdp.report import build_report

    elsewhere = copy_run(base_run, tmp_path, "elsewhere")
    runs = tmp_path / "runs"
    runs.mkdir()
    (runs / "linked").symlink_to(elsewhere, target_is_directory=True)
    res = build_report(runs, tmp_path / "rep1", n_bootstrap=100, figures=False)
    assert res["runs"] == 1 and res["found"] == 1  # the linked run directory is found
    shutil.copytree(elsewhere, runs / "copy")  # the same task, variant and seed again
    res = build_report(runs, tmp_path / "rep2", n_bootstrap=100, figures=False)
    assert res["runs"] == 1 and res["rows"][0]["n"] == 1, res["rows"]  # counted once, and said so:
    assert res["superseded"] == [{"path": "linked", "kept": "copy"}] or res["superseded"] == [
        {"path": "copy", "kept": "linked"}
    ]
    assert "## Superseded copies" in (tmp_path / "rep2" / "report.md").read_text()
    junk = tmp_path / "junk"
    (junk / "a").mkdir(parents=True)
    (junk / "a" / "config.json").write_text("not json")
    (junk / "b").mkdir()
    (junk / "b" / "config.json").write_text("{}")
    assert main(["report", str(junk), "--out", str(tmp_path / "rep3")]) == 2
    err = capsys.readouterr().err
    assert "none of the 2 run directories found" in err and no_traceback(err), err
    assert not (tmp_path / "rep3").exists()


# ---------------------------------------------------------------------------------------------
# The Python API: type mistakes are one paragraph
# ---------------------------------------------------------------------------------------------


def test_the_python_api_refuses_type_mistakes(base_run, tmp_path):
    import numpy as np

    import maxentdp
    from maxentdp.errors import ConfigError

    for seed, msg in [("a", "Invalid seed='a'"), (2**40, "Invalid seed=1099511627776"), (True, "Invalid seed=True")]:
        with pytest.raises(ConfigError, match=msg):
            maxentdp.load(base_run, seed=seed)
    with pytest.raises(ConfigError, match="Invalid seeds='0,1': give a list"):
        maxentdp.train("Pendulum-v1", seeds="0,1", run_dir=tmp_path / "n")
    with pytest.raises(ConfigError, match="Invalid run_dir=5: expected the path"):
        maxentdp.train("Pendulum-v1", run_dir=5)
    assert not (tmp_path / "n").exists()
    policy = maxentdp.load(base_run)
    with pytest.raises(ValueError, match="magnitude 1e\\+300, beyond the float32 range"):
        policy.act(np.full(3, 1e300))  # finite: not called non-finite
    with pytest.raises(ValueError, match="imaginary part would be dropped"):
        policy.act(np.ones(3) * (1 + 1j))
    with pytest.raises(ValueError, match="non-finite"):
        policy.act(np.array([0.0, np.inf, 0.0]))
    assert policy.act(np.arange(3)).shape == (2,)  # integers are real values


# ---------------------------------------------------------------------------------------------
# Signals: SIGHUP as SIGTERM; an interrupt inside maxentdp.train; the progress bar's rate
# ---------------------------------------------------------------------------------------------


@pytest.mark.slow  # ~9 s on 2 cores: beyond the fast tier's budget
def test_sighup_checkpoints_like_sigterm(tmp_path):
    import signal

    rd = tmp_path / "run"
    argv = ["train", "--run-dir", str(rd), *BASE, "--steps", "100000", "--buffer-size", "5000", "--eval-episodes", "0"]
    p = subprocess.Popen(
        [sys.executable, "-m", "maxentdp.cli", *argv], stderr=subprocess.PIPE, text=True, env=os.environ.copy()
    )
    try:
        t0 = time.time()
        while not (ckpt.latest_step(rd / "checkpoints") >= 100 and last_step(rd) >= 150):
            assert p.poll() is None and time.time() - t0 < 180, p.stderr.read() if p.poll() is not None else "slow"
            time.sleep(0.05)
        p.send_signal(signal.SIGHUP)  # the terminal closed
        rc = p.wait(timeout=60)
    finally:
        p.kill()
    err = p.stderr.read()
    assert rc == 130 and f"stopped by signal {int(signal.SIGHUP)}" in err, (rc, err)
    assert ckpt.latest_step(rd / "checkpoints") >= 150  # the step it stopped at, not only the periodic one


def test_an_interrupt_inside_train_checkpoints_restores_handlers_and_raises_keyboardinterrupt(tmp_path):
    import signal
    import threading

    import maxentdp
    from conftest import TINY
    from maxentdp.signals import Interrupted

    rd = tmp_path / "run"
    sigs = [s for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)]
    before = {s: signal.getsignal(s) for s in sigs}
    sent = {}

    def interrupt():  # what Ctrl-C in Jupyter or pytest sends, once the run logs
        while last_step(rd) < 150:
            time.sleep(0.02)
        sent["t"] = time.perf_counter()
        os.kill(os.getpid(), signal.SIGINT)

    threading.Thread(target=interrupt, daemon=True).start()
    options = {**TINY, "eval_episodes": 0, "buffer_size": 5000, "steps": 100_000}
    with pytest.raises(KeyboardInterrupt) as e:
        maxentdp.train("broken_envs:Good-v0", run_dir=rd, progress=False, quiet=True, **options)
    took = time.perf_counter() - sent["t"]
    assert isinstance(e.value, Interrupted) and e.value.signum == signal.SIGINT
    assert ckpt.latest_step(rd / "checkpoints") == e.value.step >= 150
    assert {s: signal.getsignal(s) for s in sigs} == before  # the host's own handlers are back
    assert took < 10, f"{took:.1f} s from SIGINT to KeyboardInterrupt"  # (~0.1 s here; a loose guard)


def test_the_progress_bar_rate_leaves_the_compilation_out(tmp_path, monkeypatch):
    import tqdm

    from maxentdp import trainer

    seen = {}

    class Bar(tqdm.tqdm):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            self.made = time.time()

        def close(self):
            if "real" not in seen:
                seen["real"], seen["elapsed"] = time.time() - self.made, self.format_dict["elapsed"]
            super().close()

    learn = trainer.Trainer.learn

    def slow_first_update(self, t):  # a first update that takes 3 s longer, as a slow compilation does
        if self.t_learn0 is None and t + 1 >= self.cfg.start_steps:
            time.sleep(3.0)
        return learn(self, t)

    monkeypatch.setattr(tqdm, "tqdm", Bar)
    monkeypatch.setattr(trainer.Trainer, "learn", slow_first_update)
    with_bar = [a for a in BASE if a != "--no-progress"]
    assert main(["train", "--run-dir", str(tmp_path / "run"), *with_bar, "--steps", "100", "--eval-episodes", "0"]) == 0
    assert seen["real"] - seen["elapsed"] >= 3.0, seen  # the bar's clock (rate, ETA) did not count the 3 s


def test_a_classic_control_video_without_pygame_names_the_extra():
    import importlib.util

    from maxentdp.errors import RenderError
    from maxentdp.video import make_render_env

    if importlib.util.find_spec("pygame") is not None:
        pytest.skip("pygame is installed: Pendulum-v1 renders")
    with pytest.raises(RenderError, match=r"render through pygame: `pip install 'maxentdp\[classic\]'`"):
        make_render_env("Pendulum-v1")


def test_the_gl_probe_does_not_fork_the_jax_process(monkeypatch):
    import subprocess as sp

    from maxentdp import video

    def no_fork(*a, **kw):  # what a fork of this multithreaded process would go through
        raise AssertionError("the GL probe forked the process")

    monkeypatch.setattr(sp, "_fork_exec", no_fork)
    assert video._probe("nosuchbackend") is not None  # the child ran (spawned) and failed to import it

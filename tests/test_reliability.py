"""Kill, stop and corruption: nothing is lost and a resumed run continues exactly."""

import os
import signal
import subprocess
import sys
import time

import pytest

from conftest import TINY, TINY_ARGS
from maxentdp import checkpoint as ckpt

ARGS = [a for a in TINY_ARGS]


def start(rd, steps, *extra):
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "maxentdp.cli",
            "train",
            "--env",
            "InvertedPendulum-v5",
            "--steps",
            str(steps),
            "--run-dir",
            str(rd),
            *ARGS,
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=os.environ.copy(),
    )


def wait_for_step(rd, step, proc, timeout=300):  # a guard against a hang, generous for a loaded machine
    t = time.time()
    while time.time() - t < timeout:
        p = rd / "metrics.csv"
        if p.exists():
            lines = p.read_text().splitlines()
            if len(lines) > 1 and lines[-1].split(",")[0].isdigit() and int(lines[-1].split(",")[0]) >= step:
                return
        if proc.poll() is not None:
            raise AssertionError(proc.stderr.read())
        time.sleep(0.05)
    raise AssertionError("timed out")


def final_bytes(rd):
    return (ckpt.list_checkpoints(rd / "checkpoints")[-1] / "agent.msgpack").read_bytes()


@pytest.mark.parametrize(
    "sig,extra",
    [
        (signal.SIGKILL, ()),
        (signal.SIGTERM, ()),
        (signal.SIGINT, ()),
        (signal.SIGKILL, ("--rnd", "--auto-alpha", "--critics", "3", "--ucb-coef", "0.2")),
    ],
    ids=["kill", "term", "int", "kill-rnd-autoalpha-ucb"],
)
@pytest.mark.slow  # two real training processes and a resume per case (signals need a real process)
def test_killed_or_stopped_run_resumes_to_the_uninterrupted_result(tmp_path, sig, extra):
    ref = tmp_path / "ref"
    p = start(ref, 400, *extra)
    assert p.wait(timeout=300) == 0, p.stderr.read()
    rd = tmp_path / "run"
    p = start(rd, 400, *extra)
    wait_for_step(rd, 250 if sig != signal.SIGKILL else 230 + int(time.time() * 1000) % 40, p)
    p.send_signal(sig)
    rc = p.wait(timeout=60)
    if sig != signal.SIGKILL:
        assert rc == 130, p.stderr.read()
        assert "a checkpoint was written" in p.stderr.read()
        assert ckpt.list_checkpoints(rd / "checkpoints")[-1].name != "step_000000200"
    r = subprocess.run(
        [sys.executable, "-m", "maxentdp.cli", "train", "--resume", str(rd), "--no-progress"],
        capture_output=True,
        text=True,
        env=os.environ.copy(),
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    assert final_bytes(ref) == final_bytes(rd)
    lines = (rd / "metrics.csv").read_text().splitlines()
    assert (ref / "metrics.csv").read_text() == (rd / "metrics.csv").read_text()
    assert sum(1 for l in lines if l.startswith("step,")) == 1


def test_corrupted_latest_checkpoint_falls_back_with_a_warning(tmp_path, capsys):
    from maxentdp.cli import main

    rd = tmp_path / "run"
    assert main(["train", "--env", "InvertedPendulum-v5", "--steps", "200", "--run-dir", str(rd), *ARGS]) == 0
    latest = ckpt.list_checkpoints(rd / "checkpoints")[-1]
    data = (latest / "agent.msgpack").read_bytes()
    (latest / "agent.msgpack").write_bytes(data[: len(data) // 2])
    capsys.readouterr()
    with pytest.warns(UserWarning, match="unreadable"):
        assert main(["eval", str(rd), "--episodes", "1"]) == 0
    assert "step 100" in capsys.readouterr().out


# ---------------------------------------------------------------------------------------------
# Faults injected in-process
# ---------------------------------------------------------------------------------------------

import errno  # noqa: E402
import json  # noqa: E402

import broken_envs  # noqa: E402,F401  (registers the broken environments)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from maxentdp.config import make_config  # noqa: E402
from maxentdp.errors import CheckpointError, NonFiniteError  # noqa: E402
from maxentdp.trainer import resume, train  # noqa: E402

QUIET = {**TINY, "eval_episodes": 0, "checkpoint_every": 50}  # no evaluation, a checkpoint every 50 steps


def cfg(env, **kw):
    return make_config("paper", **{**QUIET, "env": env, "steps": 300, **kw})


def assert_checkpoints_finite(rd):
    from maxentdp.learner import Learner

    ag = Learner(cfg("Good-v0"), 3, 2)
    for path in ckpt.list_checkpoints(rd / "checkpoints"):
        _, st, _ = ckpt._load_one(path, ag.init(jax.random.PRNGKey(0)), with_host=False)
        assert bool(ag.all_finite(st)), path


@pytest.mark.parametrize(
    "env,what", [("NaNReward-v0", "non-finite reward at step 130"), ("NaNObs-v0", "non-finite observation at step 3")]
)
def test_non_finite_environment_output_stops_the_run(tmp_path, env, what):
    with pytest.raises(NonFiniteError, match=what):
        train(cfg(env, start_steps=20), tmp_path / "r", progress=False, quiet=True)
    names = [p.name for p in ckpt.list_checkpoints(tmp_path / "r" / "checkpoints")]
    assert all(int(n.split("_")[1]) < 130 for n in names)


@pytest.mark.slow  # ~9 s on 2 cores: beyond the fast tier's budget
def test_overflowing_loss_stops_within_one_update_and_no_bad_checkpoint(tmp_path):
    rd = tmp_path / "r"
    with pytest.raises(NonFiniteError) as e:
        train(cfg("HugeReward-v0", critic_lr=1.0), rd, progress=False, quiet=True)
    msg = str(e.value)
    assert "train/critic_loss" in msg or "critic" in msg, msg
    step = int(msg.split("update of step ")[1].split(":")[0])
    assert 130 <= step <= 132, msg  # the first update that saw the reward, plus one
    assert [p.name for p in ckpt.list_checkpoints(rd / "checkpoints")] == ["step_000000050", "step_000000100"]
    assert_checkpoints_finite(rd)


def test_nonfinite_report_names_the_ensemble_member():
    from maxentdp.learner import Learner
    from maxentdp.trainer import _nonfinite_report

    ag = Learner(cfg("Good-v0", critics=3), 3, 2)
    st = ag.init(jax.random.PRNGKey(0))
    crit = jax.tree_util.tree_map(lambda x: x, st.critic)
    crit[1]["kernel"] = crit[1]["kernel"].at[2, 0, 0].set(jnp.nan)
    rep = _nonfinite_report({"train/actor_loss": np.float32(np.inf)}, st.replace(critic=crit))
    assert "train/actor_loss" in rep and "critic" in rep and "member(s) [2]" in rep


@pytest.mark.parametrize(
    "err,text",
    [
        (errno.ENOSPC, "No space left on device"),
        (errno.EROFS, "Read-only file system"),
        (errno.EACCES, "Permission denied"),
    ],
)
def test_unwritable_checkpoint_stops_with_a_clear_error(tmp_path, monkeypatch, err, text):
    # (the suite may run as root, which ignores permission bits, so the OS error is injected)
    rd = tmp_path / "r"
    real = ckpt._write
    calls = {"n": 0}

    def failing(path, data):
        calls["n"] += 1
        if calls["n"] > 3:  # the first checkpoint (3 files) succeeds, then writing fails
            raise OSError(err, text)
        real(path, data)

    monkeypatch.setattr(ckpt, "_write", failing)
    with pytest.raises(CheckpointError, match=text):
        train(cfg("Good-v0"), rd, progress=False, quiet=True)
    assert [p.name for p in ckpt.list_checkpoints(rd / "checkpoints")] == ["step_000000050"]
    assert not [p for p in (rd / "checkpoints").iterdir() if p.name.startswith(".tmp")]


def test_a_crash_mid_save_leaves_the_previous_checkpoint_usable(tmp_path):
    rd = tmp_path / "r"
    train(cfg("InvertedPendulum-v5", steps=100), rd, progress=False, quiet=True)
    # what a crash during the next save leaves behind: a partial temporary directory
    tmp = rd / "checkpoints" / ".tmp-step_000000150-999"
    tmp.mkdir()
    (tmp / "agent.msgpack").write_bytes(b"\x00" * 10)
    assert ckpt.list_checkpoints(rd / "checkpoints")[-1].name == "step_000000100"
    resume(rd, overrides={"steps": 150}, progress=False, quiet=True)
    assert ckpt.list_checkpoints(rd / "checkpoints")[-1].name == "step_000000150"
    assert not tmp.exists()  # what a crash left is removed by the next writer (it holds the lock)


FIXTURE = os.path.join(os.path.dirname(__file__), "fixtures", "run_v1")


@pytest.mark.slow  # ~18 s on 2 cores: beyond the fast tier's budget
def test_committed_format_1_checkpoint_still_loads(tmp_path):
    from flax import serialization

    from maxentdp.evaluation import evaluate_run
    from maxentdp.learner import Learner
    from maxentdp.rundir import read_run_config

    r = evaluate_run(FIXTURE, episodes=1)
    assert r["step"] == 60 and np.isfinite(r["return_mean"])
    old = ckpt.list_checkpoints(os.path.join(FIXTURE, "checkpoints"))[-1]
    meta = ckpt.read_meta(old)
    assert meta.format_version == 1 and meta.package_version
    # the current code writes the fixture's run (tests/fixtures/make_fixture.py) in its own format and reads it back
    rd = tmp_path / "now"
    c = read_run_config(FIXTURE).resolved()
    train(c, rd, progress=False, quiet=True)
    new = ckpt.list_checkpoints(rd / "checkpoints")[-1]
    now = ckpt.read_meta(new)
    assert now.format_version == ckpt.FORMAT_VERSION and now.step == 60
    # what format 1 holds is still written
    assert set(meta.to_json()) <= set(now.to_json()) and set(meta.host) <= set(now.host) and not meta.extra
    with np.load(old / "host.npz") as zo, np.load(new / "host.npz", allow_pickle=False) as zn:
        assert set(zo.files) <= set(zn.files)
        assert all(zo[k].dtype == zn[k].dtype and zo[k].shape == zn[k].shape for k in zo.files)
    info = json.loads((rd / "config.json").read_text())
    target = Learner(read_run_config(rd).resolved(), info["obs_dim"], info["act_dim"]).init(jax.random.PRNGKey(1))
    m, state, host = ckpt.load_latest(rd / "checkpoints", target)
    assert m.step == 60 and serialization.to_bytes(state) == (new / "agent.msgpack").read_bytes()
    assert host["replay/obs"].shape == (60, info["obs_dim"])
    again = evaluate_run(rd, episodes=1)
    assert again["step"] == 60 and np.isfinite(again["return_mean"])


def test_a_newer_checkpoint_format_is_refused_clearly(tmp_path):
    import shutil

    rd = tmp_path / "run"
    shutil.copytree(FIXTURE, rd)
    latest = ckpt.list_checkpoints(rd / "checkpoints")[-1]
    meta = json.loads((latest / "meta.json").read_text())
    meta["format_version"] = 99
    (latest / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="format version 99.*Upgrade maxentdp"):
        from maxentdp.evaluation import evaluate_run

        evaluate_run(rd, episodes=1)


class _Planted:
    """Unpickling this object creates the file ``path``: the sign that a load ran pickled code."""

    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        from pathlib import Path

        return (Path.touch, (Path(self.path),))


def test_a_checkpoint_holding_a_pickle_is_never_unpickled(tmp_path):
    # a newer checkpoint whose host.npz holds a pickled object (with a valid checksum, as a tampered or foreign file
    # would) is refused as unreadable, without running the pickle, and the older valid checkpoint is used
    import hashlib
    import io
    import shutil

    from flax import serialization

    rd = tmp_path / "run"
    shutil.copytree(FIXTURE, rd)
    good = ckpt.list_checkpoints(rd / "checkpoints")[-1]
    planted = good.with_name("step_000000061")
    shutil.copytree(good, planted)
    marker = tmp_path / "unpickled"
    with np.load(good / "host.npz", allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["replay/obs"] = np.array([_Planted(marker)], dtype=object)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    (planted / "host.npz").write_bytes(buf.getvalue())
    meta = json.loads((planted / "meta.json").read_text())
    meta["step"], meta["sha256"]["host.npz"] = 61, hashlib.sha256(buf.getvalue()).hexdigest()
    (planted / "meta.json").write_text(json.dumps(meta))

    target = serialization.msgpack_restore((good / "agent.msgpack").read_bytes())
    with pytest.warns(UserWarning, match="step_000000061 is unreadable.*allow_pickle"):
        loaded, _, host = ckpt.load_latest(rd / "checkpoints", target)
    assert loaded.step == 60 and all(v.dtype != object for v in host.values())
    assert not marker.exists()
    # the planted file does carry a live pickle: a loader that allowed pickles would have run it
    with np.load(planted / "host.npz", allow_pickle=True) as z:
        z["replay/obs"]
    assert marker.exists()


# (env, exit status, this project's message, Gymnasium's checker: "ok", "FAIL" or None = not reached)
BROKEN = [
    ("Good-v0", 0, "ready for maxentdp train", "ok"),
    ("ResetNoInfo-v0", 2, "(observation, info dict)", "FAIL"),
    ("OldStepApi-v0", 2, "Split the old `done`", "FAIL"),
    ("Unseeded-v0", 2, "does not seed its randomness", "FAIL"),
    ("WrongShape-v0", 2, "declares (3,)", "ok"),  # Gymnasium only warns; the extra check fails
    ("WrongDtype-v0", 2, "dtype int64", "FAIL"),
    ("NaNObs-v0", 2, "contains NaN or inf", "ok"),  # finiteness is an extra check
    ("CartPole-v1", 2, "Discrete action space", None),
    ("ImageObs-v0", 2, "flat (1-D) Box", None),
]


@pytest.mark.parametrize("env,rc,msg,gym_verdict", BROKEN, ids=[b[0] for b in BROKEN])
def test_check_env_gives_each_broken_env_its_message(env, rc, msg, gym_verdict, capsys):
    from maxentdp.cli import main

    assert main(["check-env", f"broken_envs:{env}" if env != "CartPole-v1" else env, "--steps", "60"]) == rc
    out, err = capsys.readouterr()
    assert msg in out, out
    assert "Traceback" not in out + err
    gym_lines = [ln for ln in out.splitlines() if "] gymnasium check_env:" in ln]
    if gym_verdict is None:
        assert not gym_lines
    else:
        assert len(gym_lines) == 1 and gym_lines[0].startswith(f"[{gym_verdict}]"), out
    if env == "WrongShape-v0":
        assert "not within the observation space" in gym_lines[0]  # its warning is shown


def test_check_env_agrees_with_gymnasium_on_a_mujoco_task():
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env as gym_check_env

    gym_check_env(gym.make("InvertedPendulum-v5").unwrapped, skip_render_check=True)  # passes
    from maxentdp.envs import check_env

    results = check_env("InvertedPendulum-v5", steps=30)
    assert all(ok for _, ok, _ in results), results
    (msg,) = [m for name, _, m in results if name == "gymnasium check_env"]
    assert msg.startswith("passed") and "symmetric and normalized" not in msg  # maxentdp rescales anyway


def test_tensorboard_continues_from_the_checkpoint_step(tmp_path):
    from conftest import tb_events

    rd = tmp_path / "r"
    train(cfg("InvertedPendulum-v5", steps=200), rd, progress=False, quiet=True)
    resume(rd, overrides={"steps": 300}, progress=False, quiet=True)
    purges = [
        ev.step for ev in tb_events(rd) if ev.HasField("session_log") and ev.session_log.status == ev.session_log.START
    ]
    # TensorBoard discards events at or after this step from the earlier files: steps continue at 201
    assert purges == [201]

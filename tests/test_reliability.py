"""Kill, stop and corruption: nothing is lost and a resumed run continues exactly."""

import os
import signal
import subprocess
import sys
import time

import pytest

from maxentdp import checkpoint as ckpt

from conftest import TINY_ARGS

ARGS = [a for a in TINY_ARGS]


def start(rd, steps, *extra):
    return subprocess.Popen([sys.executable, "-m", "maxentdp.cli", "train", "--env", "InvertedPendulum-v5",
                             "--steps", str(steps), "--run-dir", str(rd), *ARGS, *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=os.environ.copy())


def wait_for_step(rd, step, proc, timeout=120):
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


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_killed_or_stopped_run_resumes_to_the_uninterrupted_result(tmp_path, sig):
    ref = tmp_path / "ref"
    p = start(ref, 400)
    assert p.wait(timeout=300) == 0, p.stderr.read()
    rd = tmp_path / "run"
    p = start(rd, 400)
    wait_for_step(rd, 250, p)
    p.send_signal(sig)
    rc = p.wait(timeout=60)
    if sig == signal.SIGTERM:
        assert rc == 130, p.stderr.read()
        assert "a checkpoint was written" in p.stderr.read()
        assert ckpt.list_checkpoints(rd / "checkpoints")[-1].name != "step_000000200"
    r = subprocess.run([sys.executable, "-m", "maxentdp.cli", "train", "--resume", str(rd), "--no-progress"],
                       capture_output=True, text=True, env=os.environ.copy(), timeout=300)
    assert r.returncode == 0, r.stderr
    assert final_bytes(ref) == final_bytes(rd)
    lines = (rd / "metrics.csv").read_text().splitlines()
    assert (ref / "metrics.csv").read_text() == (rd / "metrics.csv").read_text()
    assert sum(1 for l in lines if l.startswith("step,")) == 1


def test_corrupted_latest_checkpoint_falls_back_with_a_warning(tmp_path):
    rd = tmp_path / "run"
    p = start(rd, 200)
    assert p.wait(timeout=300) == 0, p.stderr.read()
    latest = ckpt.list_checkpoints(rd / "checkpoints")[-1]
    data = (latest / "agent.msgpack").read_bytes()
    (latest / "agent.msgpack").write_bytes(data[: len(data) // 2])
    r = subprocess.run([sys.executable, "-m", "maxentdp.cli", "eval", str(rd), "--episodes", "1"],
                       capture_output=True, text=True, env=os.environ.copy(), timeout=300)
    assert r.returncode == 0, r.stderr
    assert "unreadable" in r.stderr and "step 100" in r.stdout

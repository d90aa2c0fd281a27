"""Videos: `train --video-every` and `eval --video` render off-screen (EGL here and in CI) and change no metric."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from maxentdp import video
from maxentdp.cli import main
from maxentdp.errors import ConfigError, RenderError
from maxentdp.evaluation import evaluate_run
from maxentdp.trainer import train
from test_train import cfg

os.environ.setdefault("MUJOCO_GL", "egl")  # this machine and CI have Mesa's EGL; OSMesa is the fallback


def frames_of(path):
    import imageio.v2 as imageio

    with imageio.get_reader(path) as r:
        return [np.asarray(f) for f in r]


def cli(*args, env=None):
    return subprocess.run(
        [sys.executable, "-m", "maxentdp.cli", *args],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, **(env or {})},
    )


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("video")
    train(cfg(steps=150, video_every=1), root / "with", progress=False, quiet=True)
    train(cfg(steps=150), root / "without", progress=False, quiet=True)
    return root


@pytest.mark.slow  # ~14 s on 2 cores: beyond the fast tier's budget
def test_train_records_evaluations_without_changing_the_run(runs):
    # evaluations at steps 100 and 150 (the last); --video-every 1 records the first episode of each
    assert sorted(p.name for p in (runs / "with" / "videos").iterdir()) == ["step_000000100.mp4", "step_000000150.mp4"]
    frames = frames_of(runs / "with" / "videos" / "step_000000150.mp4")
    assert len(frames) >= 2 and frames[0].shape == (video.HEIGHT, video.WIDTH, 3)
    # the same metrics, byte for byte, as the same run without videos
    assert (runs / "with" / "metrics.csv").read_bytes() == (runs / "without" / "metrics.csv").read_bytes()
    assert not (runs / "without" / "videos").exists()


def test_eval_video_renders_the_scored_episodes(runs, tmp_path, capsys):
    out = tmp_path / "sub" / "eval.mp4"
    assert main(["eval", str(runs / "with"), "--episodes", "1", "--video", str(out), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["video"] == str(out)
    frames = frames_of(out)
    assert len(frames) == res["length_mean"] + 1  # the reset and every step of the one episode
    assert all(f.shape == (video.HEIGHT, video.WIDTH, 3) and f.dtype == np.uint8 for f in frames)
    body = [f[video.HEIGHT // 4 :] for f in frames]  # below the stamped return
    assert max(np.abs(b.astype(int) - body[0]).max() for b in body) > 20  # the pole moves
    assert frames[0].std() > 5  # not a blank frame
    # the same evaluation without a video scores the same return
    plain = evaluate_run(runs / "with", episodes=1)
    assert plain["return_mean"] == res["return_mean"] and plain["length_mean"] == res["length_mean"]


def test_recorder_stamps_the_running_return():
    f = np.zeros((64, 64, 3), np.uint8)
    s = video.stamp(f, "return 12.5")
    assert s.shape == f.shape and s[:16].max() > 200 and s[40:].max() == 0


def test_no_gl_back_end_is_one_paragraph_and_touches_nothing(tmp_path, runs, monkeypatch):
    # a real process: the GL back end is chosen once per process, from MUJOCO_GL
    out = tmp_path / "never.mp4"
    r = cli("eval", str(runs / "with"), "--video", str(out), env={"MUJOCO_GL": "nonsense"})
    assert r.returncode == 2, r.stderr
    assert "libegl1" in r.stderr and "libosmesa6" in r.stderr and "MUJOCO_GL" in r.stderr
    assert "Traceback" not in r.stderr and not out.exists()
    # neither EGL nor OSMesa: training refuses before it creates its run directory
    monkeypatch.setattr(video, "_chosen", None)
    monkeypatch.setattr(video, "_probe", lambda b: f"cannot open lib{b}")
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    with pytest.raises(
        RenderError,
        match="MUJOCO_GL=egl: cannot open libegl; MUJOCO_GL=osmesa: cannot open libosmesa.*apt-get install libegl1",
    ):
        train(cfg(steps=150, video_every=2), tmp_path / "run", progress=False, quiet=True)
    assert not (tmp_path / "run").exists()


def test_bad_video_options(tmp_path, runs, capsys):
    with pytest.raises(ConfigError, match="--video-every=1: videos record evaluation episodes"):
        train(cfg(video_every=1, eval_episodes=0), tmp_path / "r", progress=False, quiet=True)
    assert main(["eval", str(runs / "with"), "--video", str(tmp_path / "x.gif")]) == 2
    err = capsys.readouterr().err
    assert "ending in .mp4" in err and "Traceback" not in err and not (tmp_path / "x.gif").exists()


def test_due():
    # eval every 100 steps of 1000, every 3rd evaluation recorded, and the last
    assert [t for t in range(1, 1001) if video.due(t, 1000, 100, 3)] == [300, 600, 900, 1000]
    assert not any(video.due(t, 1000, 100, 0) for t in range(1, 1001))

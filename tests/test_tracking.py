"""`train --wandb` in W&B's offline mode (nothing leaves the machine): the offline run holds every metric."""

import csv
import math
import struct
import sys
from pathlib import Path

import pytest

from maxentdp.errors import ConfigError
from maxentdp.trainer import train
from test_train import cfg

wandb = pytest.importorskip("wandb")  # installed by the [test] extra; skipped only where it is absent


def wandb_records(path):
    """The protobuf records of an offline run's ``run-<id>.wandb`` file (W&B's LevelDB-style log: a 7-byte
    header, 32 KiB blocks, records framed by crc32 (4 bytes), length (2) and type (1: full, 2: first,
    3: middle, 4: last))."""
    from wandb.proto import wandb_internal_pb2 as pb

    data = Path(path).read_bytes()
    assert data[:4] == b":W&B"
    pos, block, buf = 7, 32768, b""
    while pos + 7 <= len(data):
        left = block - pos % block
        if left < 7:
            pos += left
            continue
        _, n, kind = struct.unpack("<IHB", data[pos : pos + 7])
        pos += 7
        if kind == 0:
            break
        buf = data[pos : pos + n] if kind in (1, 2) else buf + data[pos : pos + n]
        pos += n
        if kind in (1, 4):
            rec = pb.Record()
            rec.ParseFromString(buf)
            yield rec


@pytest.fixture(scope="module")
def offline_run(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    mp.setenv("WANDB_MODE", "offline")
    mp.setenv("WANDB_SILENT", "true")
    mp.setenv("MUJOCO_GL", "egl")
    rd = tmp_path_factory.mktemp("wandb") / "ip"
    try:
        train(
            cfg(steps=150, wandb=True, wandb_project="maxentdp-test", wandb_group="study", video_every=2),
            rd,
            progress=False,
            quiet=True,
        )
    finally:
        mp.undo()
    return rd


def test_offline_run_holds_the_config_and_every_metric(offline_run):
    (log,) = list((offline_run / "wandb").glob("offline-run-*/run-*.wandb"))
    history, config, runs = [], {}, []
    for rec in wandb_records(log):
        kind = rec.WhichOneof("record_type")
        if kind == "history":
            history.append({(i.key or "/".join(i.nested_key)): i.value_json for i in rec.history.item})
        elif kind == "config":
            config.update({i.key: i.value_json for i in rec.config.update})
        elif kind == "run":
            runs.append(rec.run)
            config.update({i.key: i.value_json for i in rec.run.config.update})
    assert runs[0].run_group == "study" and runs[0].project == "maxentdp-test" and runs[0].display_name == "ip"
    assert '"InvertedPendulum-v5"' in config["env"] and config["steps"] == "150"
    # every finite value of metrics.csv, under the same name and step
    want = set()
    for row in csv.DictReader(open(offline_run / "metrics.csv")):
        for k, v in row.items():
            if k != "step" and v and math.isfinite(float(v)):
                want.add((int(row["step"]), k, float(v)))
    got = set()
    for h in history:
        for k, v in h.items():
            if k != "step" and not k.startswith("_") and not k.startswith("eval/video"):
                got.add((int(float(h["step"])), k, float(v)))
    assert want and got == want
    assert "eval/loss" not in {k for _, k, _ in want}  # (sanity: names are metrics.csv's, nothing renamed)
    # --video-every 2: the evaluation at 150 (the last) is recorded and mirrored
    videos = [h for h in history if any(k.startswith("eval/video") for k in h)]
    assert [int(float(h["step"])) for h in videos] == [150]
    assert (offline_run / "videos" / "step_000000150.mp4").exists()


def test_without_the_extra_it_says_how_to_install(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "wandb", None)  # `import wandb` now raises ImportError
    with pytest.raises(ConfigError, match=r"pip install 'maxentdp\[wandb\]'"):
        train(cfg(wandb=True), tmp_path / "run", progress=False, quiet=True)
    assert not (tmp_path / "run").exists()

"""The run directory's typed files: config.json as a RunManifest, one writer and one reader."""

import json

import pytest

from maxentdp import rundir
from maxentdp.config import make_config


def test_the_manifest_round_trips_and_keeps_the_file_layout(tmp_path):
    cfg = make_config("lite", env="Hopper-v5")
    made_with = {"git_commit": "abc", "git_dirty": False, "machine": {"cpu": "x"}}
    m = rundir.RunManifest(cfg.to_dict(), cfg.resolved().to_dict(), "0.1.0", 11, 3, "0.10.2", made_with)
    rundir.write_manifest(tmp_path, m)
    d = json.loads((tmp_path / rundir.CONFIG_FILE).read_text())
    # the keys of every config.json so far, in their order, the provenance at the top level
    assert list(d) == ["config", "resolved", "package_version", "obs_dim", "act_dim", "jax_version", *made_with]
    assert rundir.read_manifest(tmp_path) == m
    assert rundir.read_run_config(tmp_path, "eval") == cfg


@pytest.mark.parametrize("text", ['{"resolved": {}}', '{"config": [1], "resolved": {}}', "[1, 2]", "{not json"])
def test_a_file_that_is_no_manifest_is_refused(tmp_path, text):
    (tmp_path / rundir.CONFIG_FILE).write_text(text)
    with pytest.raises((KeyError, TypeError, ValueError)):
        rundir.read_manifest(tmp_path)
    with pytest.raises(rundir.RunDirError, match="not a maxentdp run directory"):
        rundir.read_run_config(tmp_path, "eval")

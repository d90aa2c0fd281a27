"""One short learning test of the ``fast`` preset (threshold calibrated in benchmarks/RESULTS.md)."""

import pytest

from maxentdp.config import make_config
from maxentdp.train import train

# Pendulum-v1, fast preset, 4,000 steps: three seeds measured on 2026-12-14 reached
# CALIBRATION at step 4,000; a random policy scores about -1,200 to -1,500.
THRESHOLD = -700.0


@pytest.mark.slow
def test_fast_preset_learns_pendulum(tmp_path):
    cfg = make_config("fast", env="Pendulum-v1", steps=4000, seed=0)
    s = train(cfg, tmp_path / "run", progress=False, quiet=True)
    assert s["last_eval_return"] > THRESHOLD, s

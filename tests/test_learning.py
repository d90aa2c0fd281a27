"""Short learning tests with the ``fast`` settings (thresholds calibrated in benchmarks/RESULTS.md).

They pin ``updates_per_step=1`` (the calibration runs used it; the preset now uses 2, measured to
solve InvertedPendulum within 10k steps, which would make these tests twice as slow)."""

import pytest

from maxentdp.config import make_config
from maxentdp.trainer import train

# Pendulum-v1, fast preset, 5,000 steps: seeds 0, 1, 2 measured on 2026-12-14 reached -96, -152, -149
# at step 5,000 (and -1544, -1518, -1663 at step 2,000, before learning took hold).
THRESHOLD = -500.0


@pytest.mark.slow
def test_fast_preset_learns_pendulum(tmp_path):
    cfg = make_config("fast", env="Pendulum-v1", steps=5000, seed=0, updates_per_step=1)
    s = train(cfg, tmp_path / "run", progress=False, quiet=True)
    assert s["last_eval_return"] > THRESHOLD, s


# SAC baseline, fast preset, InvertedPendulum-v5: seeds 0, 1, 2 measured on 2026-12-14 scored 69, 59, 61
# at 4-5k steps and 1000, 1000, 1000 at 20k steps (seed 2 was still at 395 at 15k).
@pytest.mark.slow
def test_sac_baseline_learns_inverted_pendulum(tmp_path):
    cfg = make_config(
        "fast", env="InvertedPendulum-v5", algo="sac", steps=20000, eval_every=5000, seed=0, updates_per_step=1
    )
    s = train(cfg, tmp_path / "run", progress=False, quiet=True)
    assert s["last_eval_return"] >= 900, s

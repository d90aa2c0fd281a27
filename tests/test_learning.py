"""Short learning tests with the ``fast`` settings (thresholds calibrated in benchmarks/RESULTS.md).

They pin ``updates_per_step=1`` (the calibration runs used it; the preset now uses 2, measured to
solve InvertedPendulum within 10k steps, which would make these tests twice as slow)."""

import pytest

from maxentdp.config import make_config
from maxentdp.trainer import train

# Pendulum-v1, fast preset, 5,000 steps: seeds 0, 1, 2 measured on 2026-12-14 reached -96, -152, -149
# at step 5,000 (and -1544, -1518, -1663 at step 2,000, before learning took hold).
# 4,000 steps would be cheaper but is too early: seed 2 was still at -1473 there (benchmarks/RESULTS.md,
# 2026-12-18; seeds 0 and 1: -105, -161).
THRESHOLD = -500.0


@pytest.mark.slow
def test_fast_preset_learns_pendulum(tmp_path):
    cfg = make_config("fast", env="Pendulum-v1", steps=5000, seed=0, updates_per_step=1)
    s = train(cfg, tmp_path / "run", progress=False, quiet=True)
    assert s["last_eval_return"] > THRESHOLD, s


# SAC baseline, fast preset, Pendulum-v1, 5,000 steps: seeds 0, 1, 2 measured on 2026-12-18 reached -229, -100,
# -146 at step 5,000 (and -1442, -1368, -1380 at step 2,000). Until then this test ran InvertedPendulum-v5 for
# 20,000 steps (seeds 0, 1, 2: 1000 each), the suite's longest test; the SAC study runs of
# benchmarks/RESULTS.md ("mujoco-100k") are the MuJoCo evidence now.
@pytest.mark.slow
def test_sac_baseline_learns_pendulum(tmp_path):
    cfg = make_config("fast", env="Pendulum-v1", algo="sac", steps=5000, eval_every=1000, seed=0, updates_per_step=1)
    s = train(cfg, tmp_path / "run", progress=False, quiet=True)
    assert s["last_eval_return"] > THRESHOLD, s

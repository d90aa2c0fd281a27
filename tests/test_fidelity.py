"""Smoke test of benchmarks/fidelity.py (issue 12's estimator-fidelity benchmark) on the committed tiny run.

The benchmark's numbers are measurements, not asserted here; this checks that it runs end to end on a real
checkpoint and that what it reports is internally consistent (every grid setting measured, weights that are
probabilities, effective sample sizes between 1 and K).
"""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_fidelity_runs_on_a_checkpoint(tmp_path):
    run = tmp_path / "run"
    shutil.copytree(ROOT / "tests" / "fixtures" / "run_v1", run)
    cmd = [
        sys.executable,
        str(ROOT / "benchmarks" / "fidelity.py"),
        "--run-dir",
        str(run),
        "--states",
        "4",
        "--recent",
        "60",
        "--reps",
        "2",
        "--ref-N",
        "4",
        "--ref-T",
        "8",
        "--ref-K",
        "64",
        "--qne-draws",
        "2",
        "--qne-reps",
        "2",
        "--no-cost",
        "--json",
    ]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    out = json.loads(done.stdout.strip().splitlines()[-1])
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import fidelity
    finally:
        sys.path.pop(0)
    assert out["env"] == "InvertedPendulum-v5" and out["step"] == 60 and out["cost"] is None
    rows = out["logprob"]["rows"]
    assert [(r["rule"], r["N"], r["T"]) for r in rows] == [tuple(g) for g in fidelity.LOGPROB_GRID]
    for r in rows:
        # rmse^2 = bias^2 + spread^2 decomposes the same errors, so it bounds the mean bias.
        assert r["rmse"] >= abs(r["bias"]) - 1e-6 and r["std"] >= 0
    q = out["qne"]
    assert [r["K"] for r in q["rows"]] == fidelity.QNE_KS
    for r in q["rows"]:
        assert 1.0 - 1e-6 <= r["ess_mean"] <= r["K"] + 1e-6
        assert 1.0 / r["K"] - 1e-6 <= r["w_max_mean"] <= 1.0 + 1e-6
        assert r["rel_err_median"] >= 0 and r["rel_bias"] >= 0

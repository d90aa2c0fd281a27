"""The faithful configurations compute what they computed when their records were made.

``tests/fixtures/behaviour/`` holds the ``metrics.csv`` of three short Pendulum-v1 runs (``paper``, ``lite`` and
``lite`` with ``--algo sac``) and the machine and JAX version that wrote them; each subfolder holds the same three
runs recorded on another machine by the same code (the commit that added the fixtures), with the machine's vector
instruction sets. Every new option is opt-in, so on a machine that has a recording these runs must come out byte
for byte the same. XLA compiles for the CPU it runs on, so the floats of another CPU differ in their last bits —
the CPU's name is not enough to tell: two "AMD EPYC" VMs, one with AVX-512, give different bits. On a machine with
no recording every text cell must still match and every number agree to 1e-3 relative with the first recording.
"""

from __future__ import annotations

import csv
import io
import json
import math
import platform
from pathlib import Path

import jax
import jaxlib
import pytest

from maxentdp import cli, provenance

FIXTURES = Path(__file__).parent / "fixtures" / "behaviour"
COMMON = ["--env", "Pendulum-v1", "--batch-size", "32", "--eval-episodes", "1", "--seed", "3"]
SHORT = ["--steps", "400", "--start-steps", "200", "--eval-every", "200", "--log-every", "50"]
CASES = {
    "lite": ["--preset", "lite", *SHORT, "--checkpoint-every", "400", "--eval-candidates", "2"],
    "paper": [
        *("--preset", "paper", "--steps", "260", "--start-steps", "200", "--eval-every", "260"),
        *("--log-every", "20", "--checkpoint-every", "260", "--eval-candidates", "2"),
    ],
    "sac": ["--preset", "lite", "--algo", "sac", *SHORT, "--checkpoint-every", "400"],
}
#: Columns a recorded run wrote that its policy no longer writes, because they do not apply to it (SAC has no
#: QNE weights; the recorded file holds 0.0 in every row). They are removed from the recording before comparing.
DROPPED = {"sac": ["train/qne_weight_max"]}


def machine() -> dict:
    return {
        "cpu": provenance.cpu_model(),
        "machine": platform.machine(),
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "isa": provenance.cpu_isa(),
    }


def recording(here: dict) -> Path | None:
    """The fixture folder recorded on this machine: one whose machine names the same instruction sets, else the
    first recording if its machine (which names none) agrees with this one on what it does name; None if neither."""
    folders = [FIXTURES, *sorted(d for d in FIXTURES.iterdir() if d.is_dir())]
    recorded = {d: json.loads((d / "recorded.json").read_text())["machine"] for d in folders}
    for d, m in recorded.items():
        if m == here:
            return d
    first = recorded[FIXTURES]
    legacy = "isa" not in first and all(here.get(k) == v for k, v in first.items())
    return FIXTURES if legacy else None


def _rows(text: str) -> list[list[str]]:
    return list(csv.reader(io.StringIO(text)))


def _without(rows: list[list[str]], columns: list[str]) -> list[list[str]]:
    keep = [j for j, c in enumerate(rows[0]) if c not in columns]
    return [[r[j] for j in keep] for r in rows]


def _close(a: str, b: str) -> bool:
    try:
        x, y = float(a), float(b)
    except ValueError:
        return a == b
    if math.isnan(x) or math.isnan(y):
        return math.isnan(x) and math.isnan(y)
    return math.isclose(x, y, rel_tol=1e-3, abs_tol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(CASES))
def test_faithful_configurations_reproduce_their_recorded_metrics(name, tmp_path):
    run = tmp_path / name
    assert cli.main(["train", *COMMON, *CASES[name], "--run-dir", str(run)]) == 0
    here = recording(machine())
    got, want = (run / "metrics.csv").read_text(), ((here or FIXTURES) / f"{name}.metrics.csv").read_text()
    rec = _rows(want)
    for c in DROPPED.get(name, []):  # dropped only because it never said anything: empty or 0 in every row
        assert {float(r[rec[0].index(c)] or 0) for r in rec[1:]} <= {0.0}
    g, w = _rows(got), _without(rec, DROPPED.get(name, []))
    if here is not None:
        assert g == w, f"{name}: metrics.csv differs from the one recorded on this machine ({here})"
        return
    assert g[0] == w[0] and len(g) == len(w)
    bad = [
        (i, j, a, b) for i, (rg, rw) in enumerate(zip(g, w)) for j, (a, b) in enumerate(zip(rg, rw)) if not _close(a, b)
    ]
    assert not bad, f"{name}: cells differ beyond 1e-3 (row, column, got, recorded): {bad[:5]}"

"""benchmarks/train_speed.py times the configuration it is given: a train option (e.g. an experiment variant's
``--qne-candidates``) reaches the run it times, and options it sets itself or bad values are refused in one line.
"""

import json
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = str(Path(__file__).resolve().parents[1] / "benchmarks" / "train_speed.py")


def run(*args):
    return subprocess.run([sys.executable, SCRIPT, *args], capture_output=True, text=True, timeout=600)


@pytest.mark.slow  # ~27 s on 2 cores: beyond the fast tier's budget
def test_a_train_option_reaches_the_timed_run():
    p = run("--env", "Pendulum-v1", "--preset", "fast", "--warmup", "128", "--updates", "2", "--qne-candidates", "8")
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout.strip().splitlines()[-1])
    # read back from the timed run's saved config.json, not echoed from the command line
    assert r["overrides"] == {"qne_candidates": 8}
    assert r["learning_steps"] == 2 and r["ms_per_step"] > 0 and r["compiles"] == 1


@pytest.mark.slow  # ~15 s on 2 cores: beyond the fast tier's budget
def test_options_it_sets_itself_and_bad_values_are_one_line_errors():
    for args, says in [
        (["--steps", "5"], "steps are set by this benchmark"),
        (["--qne-candidates", "x"], "invalid int value"),
        (["--warmup", "50", "--preset", "fast", "--env", "Pendulum-v1"], "smaller than --batch-size"),
        (["--memory", "--qne-candidates", "8"], "without train options"),
    ]:
        p = run(*args)
        assert p.returncode == 2 and says in p.stderr and "Traceback" not in p.stderr, (args, p.stderr)

"""Where an update's time goes: XLA's own trace of a few updates, summed by executed op.

    python benchmarks/profile_update.py --preset paper --env HalfCheetah-v5 [--updates 3] [--top 30]
                                        [--set 'algo="sac"' ...]

Runs two warm-up updates, then ``--updates`` traced ones under ``jax.profiler.trace`` (a Perfetto
trace is written to a temporary directory, or ``--keep DIR``), and prints for each executed XLA op
its time per update and its count per update, largest first. On a CPU ``ynn_fusion*`` are XLA's
XNNPACK matrix-product kernels and ``*_fusion`` its fused elementwise loops; ``while*`` are the
``lax.map``/``scan`` loops themselves. Runtime bookkeeping (thunk executor, thread pool) and Python
frames are left out.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import sys
import tempfile
from pathlib import Path

import jax
import numpy as np

from maxentdp import envs
from maxentdp.config import make_config
from maxentdp.learner import LAYOUTS, Learner

sys.path.insert(0, str(Path(__file__).resolve().parent))
from update_step import random_batch  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="paper")
    p.add_argument("--env", default="HalfCheetah-v5")
    p.add_argument("--updates", type=int, default=3)
    p.add_argument("--top", type=int, default=30)
    p.add_argument("--layout", default="auto", choices=LAYOUTS)
    p.add_argument("--keep", default=None, help="write the trace here instead of a temporary directory")
    p.add_argument(
        "--set", action="append", default=[], metavar="OPTION=JSON", help="""an option over the preset: algo='"sac"'"""
    )
    a = p.parse_args()
    over = {k: json.loads(v) for k, v in (x.split("=", 1) for x in a.set)}
    cfg = make_config(a.preset, env=a.env, **{k: tuple(v) if isinstance(v, list) else v for k, v in over.items()})
    cfg = cfg.resolved()
    env = envs.make_env(a.env)
    od, ad = envs.env_dims(env)
    env.close()
    agent = Learner(cfg, od, ad, layout=a.layout)
    state = agent.init(jax.random.PRNGKey(0))
    batch = random_batch(np.random.default_rng(0), cfg.batch_size, od, ad)
    for _ in range(2):
        state, m = agent.update(state, batch)
        jax.block_until_ready(m)
    with tempfile.TemporaryDirectory() as tmp:
        out = a.keep or tmp
        with jax.profiler.trace(out, create_perfetto_trace=True):
            for _ in range(a.updates):
                state, m = agent.update(state, batch)
                jax.block_until_ready(m)
        files = glob.glob(f"{out}/**/*.trace.json.gz", recursive=True)
        events = json.load(gzip.open(sorted(files)[-1]))["traceEvents"]
    dur, cnt = collections.Counter(), collections.Counter()
    for e in events:
        name = e.get("name", "")
        if e.get("ph") != "X" or name.startswith("$") or "Thunk" in name or "ThreadPool" in name:
            continue
        dur[name] += e.get("dur", 0)
        cnt[name] += 1
    print(
        f"{a.env} {a.preset} layout={agent.layout} on {jax.devices()[0].platform}: "
        f"{sum(dur.values()) / 1e3 / a.updates:.1f} ms of ops per update"
    )
    print(f"{'ms/update':>10s} {'count':>6s}  op")
    for name, d in dur.most_common(a.top):
        print(f"{d / 1e3 / a.updates:10.1f} {cnt[name] // a.updates:6d}  {name[:100]}")


if __name__ == "__main__":
    main()

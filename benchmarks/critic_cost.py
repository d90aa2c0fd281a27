"""What CrossQ's critics, the exact log-densities and QNE's mixture proposal cost per update, against `lite`.

    python benchmarks/critic_cost.py --env Hopper-v5 [--updates 20] [--json]

Times one update (median of ``--updates`` after the compiling one, interleaved with the float32 matmul reference
of ``update_step.py``) for each configuration below and prints ``update_ms``, its ratio to the reference product
and its ratio to ``lite``'s update measured in the same run (these machines are shared and noisy: only ratios
measured side by side compare). The configurations:

* ``lite`` (MaxEntDP) and ``lite --algo sac``: the references;
* ``crossq --algo sac`` with critic widths 256, 512 and 1024 (the preset's);
* ``crossq`` (MaxEntDP: QNE's K candidates through the critics) with widths 256, 512 and 1024;
* ``lite --sampler ddim|heun --logprob-rule exact``: the exact log-density in place of Eq. 7's estimate; with
  ``--squash tanh`` (docs/algorithm.md §6c) at the run's T = 20 sampler steps and at T = 10 (T (d + 1) network
  evaluations for a next action and its density: at T = 10 on Hopper's d = 3, `lite`'s 20 for the sample and
  N T_lp = 20 for Eq. 7), and at T = 10 on the log-SNR grid by DDIM and by DPM-Solver++(2M) (``--sampler dpm2m``:
  the same network evaluations, plus d x d Jacobian products carried through the steps);
* ``lite --actor-target qne-mix|qsm|idem``: QNE with the mixture proposal (docs/algorithm.md §5b) and the
  authors' two other targets (§5).
"""

from __future__ import annotations

import argparse
import json

from update_step import bench_env

EXACT_T10 = {"logprob_rule": "exact", "squash": "tanh", "diffusion_steps": 10}
CONFIGS = [
    ("lite", "lite", {}),
    ("lite sac", "lite", {"algo": "sac"}),
    *[(f"crossq sac {w}", "crossq", {"algo": "sac", "critic_hidden": (w, w)}) for w in (256, 512, 1024)],
    *[(f"crossq maxentdp {w}", "crossq", {"critic_hidden": (w, w)}) for w in (256, 512, 1024)],
    ("lite ddim exact", "lite", {"sampler": "ddim", "logprob_rule": "exact"}),
    ("lite heun exact", "lite", {"sampler": "heun", "logprob_rule": "exact"}),
    ("lite ddim exact tanh", "lite", {"sampler": "ddim", "logprob_rule": "exact", "squash": "tanh"}),
    (
        "lite ddim exact tanh T=10",
        "lite",
        {"sampler": "ddim", "logprob_rule": "exact", "squash": "tanh", "diffusion_steps": 10},
    ),
    *[
        (
            f"lite {x} exact tanh T=10 logsnr",
            "lite",
            {**EXACT_T10, "sampler": x, "sampler_spacing": "logsnr"},
        )
        for x in ("ddim", "dpm2m")
    ],
    ("lite qne-mix", "lite", {"actor_target": "qne-mix"}),
    ("lite qsm", "lite", {"actor_target": "qsm"}),
    ("lite idem", "lite", {"actor_target": "idem"}),
    ("lite idem K=8", "lite", {"actor_target": "idem", "qne_candidates": 8}),
]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="Hopper-v5")
    p.add_argument("--updates", type=int, default=20)
    p.add_argument("--only", action="append", default=None, help="names of CONFIGS to time (default: all)")
    p.add_argument("--json", action="store_true")
    a = p.parse_args()
    rows = []
    print(f"{'configuration':26s} {'update_ms':>10s} {'matmul_ms':>9s} {'ratio':>6s} {'x lite':>7s}")
    lite = None
    for name, preset, over in CONFIGS:
        if a.only and name not in a.only and name != "lite":
            continue
        r = bench_env(a.env, preset, a.updates, over)
        r["name"] = name
        lite = r["ratio"] if name == "lite" else lite
        r["vs_lite"] = round(r["ratio"] / lite, 3)
        rows.append(r)
        print(
            f"{name:26s} {r['update_ms']:10.2f} {r['matmul_ms']:9.2f} {r['ratio']:6.3f} {r['vs_lite']:7.2f}", flush=True
        )
    if a.json:
        print(json.dumps(rows))


if __name__ == "__main__":
    main()

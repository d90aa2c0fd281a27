"""Where the critic of a multi-goal run points: its Boltzmann policy beside the policy's own actions.

    python benchmarks/multigoal_critic.py RUN_DIR [RUN_DIR ...] [--alpha A] [--grid 201] [--samples 500]

A cause measurement for the multi-goal task (docs/multigoal.md). For each run of ``maxentdp/MultiGoal-v0``
(its newest checkpoint) and each of the three states of the task's plotter, it computes on a ``--grid`` x
``--grid`` lattice of the action box the Boltzmann policy p(a|s) ∝ exp(Q(s, a)/α) of the run's critic (the min
of the target critics, the Q that QNE's weights and best-of-C acting use; α the run's temperature, or ``--alpha``),
and prints

* its entropy (the lattice's discrete entropy plus log of the cell area: the differential entropy on the box),
* its most probable action,
* at the origin, its share of mass in each goal's direction (the four 90° sectors of the action's heading
  centred on the directions to the goals (5, 0), (−5, 0), (0, 5), (0, −5)),

and the Kozachenko–Leonenko entropy and the same sector shares of ``--samples`` of the policy's own actions.
What it says: at the origin the four goals are equally good, so the Boltzmann policy of a right critic puts
about a quarter of its mass toward each. If it does not, the policy, which QNE fits to that Boltzmann policy,
follows the critic to fewer goals; if it does and the policy does not, the policy target is the cause.
"""

from __future__ import annotations

import argparse

import jax.numpy as jnp
import numpy as np

import maxentdp
from maxentdp import networks as nets
from maxentdp.multigoal import GOALS, PLOT_STATES
from maxentdp.report.multigoal import knn_entropy


def sector_shares(state, actions, weights=None) -> list[float]:
    """Share of ``weights`` (default: equal) whose action heads within 45° of the direction to each goal."""
    state = np.asarray(state, np.float64)
    heading = np.arctan2(actions[:, 1], actions[:, 0])
    w = np.ones(len(actions)) / len(actions) if weights is None else np.asarray(weights)
    out = []
    for g in GOALS:
        to_goal = np.arctan2(g[1] - state[1], g[0] - state[0])
        d = np.angle(np.exp(1j * (heading - to_goal)))
        out.append(float(w[np.abs(d) < np.pi / 4].sum()))
    return out


def boltzmann(policy, state, alpha: float, n: int):
    """(entropy, weights, lattice actions) of exp(min target Q / alpha) on an n x n lattice of [-1, 1]^2."""
    g = np.linspace(-1.0, 1.0, n, dtype=np.float32)
    acts = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    obs = np.tile(np.asarray(state, np.float32), (len(acts), 1))
    q = np.asarray(jnp.min(nets.critic_apply(policy._state.critic_target, jnp.asarray(obs), jnp.asarray(acts)), 0))
    z = q / alpha
    w = np.exp(z - z.max())
    w /= w.sum()
    cell = (2.0 / (n - 1)) ** 2
    entropy = float(-(w * np.log(np.maximum(w, 1e-300))).sum() + np.log(cell))
    return entropy, w, acts


def _fmt(xs) -> str:
    return " ".join(f"{x:.2f}" for x in xs)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dirs", nargs="+")
    ap.add_argument("--alpha", type=float, default=None, help="temperature (default: the run's)")
    ap.add_argument("--grid", type=int, default=201)
    ap.add_argument("--samples", type=int, default=500)
    args = ap.parse_args(argv)
    names = " / ".join(f"{g[0]:g}:{g[1]:g}" for g in GOALS)
    for rd in args.run_dirs:
        policy = maxentdp.load(rd)
        if policy.config.critic_style != "standard" or policy.config.algo == "sac":
            raise SystemExit(f"{rd}: a MaxEntDP run with standard critics is needed.")
        alpha = args.alpha if args.alpha is not None else float(jnp.exp(policy._state.log_alpha))
        print(f"{rd} (step {policy.step}, α = {alpha:g}); shares toward the goals {names}")
        for s in PLOT_STATES:
            h, w, acts = boltzmann(policy, s, alpha, args.grid)
            own = np.asarray(policy.act(np.tile(np.asarray(s, np.float32), (args.samples, 1)), candidates=1))
            line = f"  s = {s}: Boltzmann H {h:.2f}, mode ({acts[np.argmax(w)][0]:.2f}, {acts[np.argmax(w)][1]:.2f})"
            line += f" | policy H {knn_entropy(own):.2f}"
            if not any(s):  # the sectors are disjoint at the origin only
                line += f" | shares: Boltzmann {_fmt(sector_shares(s, acts, w))}, policy {_fmt(sector_shares(s, own))}"
            print(line)


if __name__ == "__main__":
    main()

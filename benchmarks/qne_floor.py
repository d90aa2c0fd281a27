"""How narrow QNE with K candidates can make a trained diffusion policy, against fixed critics.

    python benchmarks/qne_floor.py --run-dir RUN [--alpha A] [--K 32,128] [--targets qne,qne-mix]
                                   [--sampler-steps 10,50] [--updates 1000] [--json]

A cause measurement that costs minutes where a training run with another K costs hours. From the newest
checkpoint of ``RUN`` (a `maxentdp` run), the actor alone goes on training for ``--updates`` steps of the run's own
actor update (docs/algorithm.md §5: QNE with the checkpoint's *target* critics, held fixed; replay (s, a) pairs drawn
uniformly from the checkpoint's replay buffer, batch = the run's; Adam continued from the checkpoint's moments and
learning-rate schedule) once for each K of ``--K`` and each actor target of ``--targets`` (default: the run's own;
``qne-mix`` is QNE with a mixture proposal, docs/algorithm.md §5b; ``idem`` once for each ``--grad-shares`` value,
its blend with QNE, and each ``--grad-bounds`` value, its bound around QNE's target, §5), at the temperature
``--alpha`` (default: the checkpoint's α).
Every ``--every`` updates it measures the entropy of the policy's sampled actions at ``--states`` fixed states
(``--samples`` actions each, the run's sampler) by the marginal histogram sum of
``fidelity.sample_entropy`` — an upper bound of the entropy that does not use log π (benchmarks/fidelity.py,
measurement 4) — the mean Q of those actions (the min of the target critics, the Q of QNE's weights), and the mean
largest QNE weight of the last updates.

``--sampler-steps 10,50,200`` first samples the checkpoint's own network with those numbers of sampler steps T
(``--updates 0``: only that), by the run's sampler or by each of ``--samplers ddim,heun``: how much of the width is
the sampler's discretisation rather than the trained network.

What it says: if the sampled entropy stops falling at a level that depends on K, the number of candidates sets
how concentrated QNE can make the policy for these critics (at α -> 0, ε* is the noise of the best of K candidates
drawn around a_t, and a finite K cannot point more sharply than its best draw). What it does not say: how a run
with that K would learn, since here the critics and the replay do not move with the policy.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from maxentdp import diffusion as dfn
from maxentdp.learner import Learner
from maxentdp.rundir import read_run_config

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fidelity import load_checkpoint, recent_indices, sample_entropy, standard_error, state_q  # noqa: E402


def make_q(agent, critic):
    """Q of actions at one state by the rule QNE's weights use (the min of the target critics ``critic``;
    ``fidelity.state_q``), jitted: (obs (S,), actions (n, d)) -> (n,)."""
    return jax.jit(lambda obs, a: state_q(agent, critic, obs)(a))


def sampled_entropy(sample, actor, obs, samples: int, seed: int, q) -> tuple[float, float, float]:
    """Mean and standard error over states of the marginal-sum entropy bound of ``samples`` actions drawn by
    ``sample`` (a jitted ``policy.sample``: (actor, obs, key) -> actions), and the mean over states of the sampled
    actions' mean Q by ``q`` (``make_q``)."""
    h, qs = [], []
    for i in range(obs.shape[0]):
        a = sample(actor, jnp.broadcast_to(obs[i], (samples, obs.shape[1])), jax.random.PRNGKey(seed + i))
        h.append(sample_entropy(np.asarray(a))[0])
        qs.append(float(jnp.mean(q(obs[i], a))))
    return float(np.mean(h)), standard_error(h), float(np.mean(qs))


def make_step(pol, tx, st, O, A, alpha: float, batch: int, actions: str = "replay"):
    """One jitted actor update (the run's QNE loss and Adam) on a uniform replay batch; the critics stay fixed.
    ``actions="policy"`` noises fresh samples of the current policy at the batch's states instead of the replay's
    actions (a cause measurement: where the denoiser is trained)."""
    n = O.shape[0]

    @jax.jit
    def step(actor, opt, key):
        kb, kn, kc, ks = jax.random.split(key, 4)
        b = jax.random.randint(kb, (batch,), 0, n)
        act = A[b] if actions == "replay" else pol.sample(actor, O[b], jax.random.fold_in(kb, 1))
        loss_fn, m = pol.actor_loss(st.critic, st.critic_target, O[b], act, alpha, (kn, kc, ks), actor=actor)
        _, g = jax.value_and_grad(loss_fn)(actor)
        upd, opt = tx.update(g, opt, actor)
        return optax.apply_updates(actor, upd), opt, m["train/qne_weight_max"]

    return step


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run-dir", required=True, type=Path, help="a trained maxentdp run (its newest checkpoint)")
    p.add_argument("--alpha", type=float, default=None, help="temperature of QNE's weights (default: the checkpoint's)")
    p.add_argument("--K", default="32,128", help="comma-separated candidate counts")
    p.add_argument("--targets", default=None, help="comma-separated actor targets (default: the run's own)")
    p.add_argument("--mix-widths", default=None, help="comma-separated --qne-mix-width values of qne-mix (default 1.5)")
    p.add_argument(
        "--grad-shares", default=None, help="comma-separated --grad-share values of idem (default: the run's, 1)"
    )
    p.add_argument(
        "--share-schedules",
        default=None,
        help="comma-separated --grad-share-schedule values of idem, constant and/or signal (default: the run's)",
    )
    p.add_argument(
        "--grad-bounds",
        default=None,
        help="comma-separated --grad-bound values of idem, 'none' for unbounded (default: the run's)",
    )
    p.add_argument("--clip-target", action="store_true", help="--clip-target for every target (docs/algorithm.md §5)")
    p.add_argument(
        "--actions",
        choices=("replay", "policy"),
        default="replay",
        help="the actions the update noises: the replay's (the run's update) or fresh samples of the policy",
    )
    p.add_argument(
        "--sampler-steps",
        default=None,
        help="comma-separated sampler step counts T at which the checkpoint's own network is also sampled (the "
        "noise network is conditioned on the log-SNR, so any T samples it): what the sampler's discretisation does "
        "to the width",
    )
    p.add_argument(
        "--samplers",
        default=None,
        help="comma-separated samplers (ddim, heun, dpm2m, ddpm) for --sampler-steps; every sampler at every T "
        "(default: the run's own)",
    )
    p.add_argument(
        "--spacings",
        default=None,
        help="comma-separated --sampler-spacing grids (t, logsnr) for --sampler-steps; every grid with every sampler "
        "and T (default: the run's own)",
    )
    p.add_argument("--updates", type=int, default=1000, help="actor updates per target (0: the checkpoint only)")
    p.add_argument("--every", type=int, default=500, help="measure every this many updates")
    p.add_argument("--states", type=int, default=12)
    p.add_argument("--samples", type=int, default=3000, help="sampled actions per state")
    p.add_argument("--recent", type=int, default=5000, help="the states come from this many newest transitions")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    a = p.parse_args()
    ks = [int(k) for k in a.K.split(",")]
    steps = a.sampler_steps.split(",") if a.sampler_steps else []
    if not all(x.strip().isdigit() and int(x) >= 1 for x in steps) or a.updates < 0:
        raise SystemExit("--sampler-steps takes positive step counts and --updates a count >= 0.")
    steps = [int(x) for x in steps]
    samplers = a.samplers.split(",") if a.samplers else []
    if any(x not in ("ddim", "heun", "dpm2m", "ddpm") for x in samplers):
        raise SystemExit(f"--samplers takes ddim, heun, dpm2m or ddpm, comma-separated; got {a.samplers!r}.")
    spacings = a.spacings.split(",") if a.spacings else []
    if any(x not in dfn.SPACINGS for x in spacings):
        raise SystemExit(f"--spacings takes {' or '.join(dfn.SPACINGS)}, comma-separated; got {a.spacings!r}.")

    cfg = read_run_config(a.run_dir).resolved()
    if cfg.algo != "maxentdp":
        raise SystemExit(f"{a.run_dir} is a {cfg.algo} run: QNE trains diffusion policies; give a maxentdp run.")
    c = load_checkpoint(a.run_dir, cfg)
    obs_dim, act_dim, base, meta, st = c.obs_dim, c.act_dim, c.agent, c.meta, c.state
    alpha = float(jnp.exp(st.log_alpha)) if a.alpha is None else a.alpha
    O, A = jnp.asarray(c.host["replay/obs"]), jnp.asarray(c.host["replay/action"])
    test_obs = O[recent_indices(O.shape[0], a.states, a.recent, a.seed)]
    # the sampler does not depend on K: compiled once and used for every measurement
    sample = jax.jit(base.policy.sample)
    q = make_q(base, st.critic_target)
    h0, se0, q0 = sampled_entropy(sample, st.actor, test_obs, a.samples, 1000 * a.seed, q)
    print(
        f"run {a.run_dir} | {cfg.env} | checkpoint step {meta.step} | alpha {alpha:.4g} | batch {cfg.batch_size} | "
        f"{test_obs.shape[0]} states x {a.samples} actions | sampled entropy at the checkpoint {h0:.3f} +- {se0:.3f} "
        f"(uniform {act_dim * np.log(2):.3f}) | mean Q of the sampled actions {q0:.3f}",
        flush=True,
    )
    by_steps = []
    grid = [(x, g, T) for x in samplers or [cfg.sampler] for g in spacings or [cfg.sampler_spacing] for T in steps]
    for sampler, spacing, T in grid:
        over = dict(diffusion_steps=T, sampler=sampler, sampler_spacing=spacing)
        other = Learner(dataclasses.replace(cfg, **over), obs_dim, act_dim)
        hT, seT, qT = sampled_entropy(jax.jit(other.policy.sample), st.actor, test_obs, a.samples, 1000 * a.seed, q)
        by_steps.append(
            {"sampler": sampler, "spacing": spacing, "steps": T, "entropy": hT, "entropy_se": seT, "mean_q": qT}
        )
        print(
            f"  the checkpoint's network sampled by {sampler} on the {spacing} grid with T = {T:4d} steps: sampled "
            f"entropy {hT:7.3f} +- {seT:.3f} | mean Q {qT:.3f}",
            flush=True,
        )
    rows = []
    targets = a.targets.split(",") if a.targets else [cfg.actor_target]
    widths = [float(w) for w in a.mix_widths.split(",")] if a.mix_widths else [cfg.qne_mix_width]
    shares = [float(x) for x in a.grad_shares.split(",")] if a.grad_shares else [cfg.grad_share]
    schedules = a.share_schedules.split(",") if a.share_schedules else [cfg.grad_share_schedule]
    bounds = (
        [None if x == "none" else float(x) for x in a.grad_bounds.split(",")] if a.grad_bounds else [cfg.grad_bound]
    )
    runs = [
        (t, k, w, g, sc, gb)
        for t in targets
        for k in ks
        for w in (widths if t == "qne-mix" else [cfg.qne_mix_width])
        for g in (shares if t == "idem" else [cfg.grad_share])
        for sc in (schedules if t == "idem" else [cfg.grad_share_schedule])
        for gb in (bounds if t == "idem" else [cfg.grad_bound])
    ]
    for target, K, width, share, schedule, bound in runs if a.updates > 0 else []:
        clip = a.clip_target or cfg.clip_target
        over = dict(qne_candidates=K, actor_target=target, qne_mix_width=width, clip_target=clip, grad_share=share)
        over.update(grad_share_schedule=schedule, grad_bound=bound)
        agent = Learner(dataclasses.replace(cfg, **over), obs_dim, act_dim)
        step = make_step(agent.policy, agent.actor_tx, st, O, A, alpha, cfg.batch_size, a.actions)

        actor, opt = st.actor, st.actor_opt
        key = jax.random.PRNGKey(a.seed + 7)
        w, t0, curve = [], time.perf_counter(), []
        for u in range(1, a.updates + 1):
            key, k = jax.random.split(key)
            actor, opt, wm = step(actor, opt, k)
            w.append(wm)
            if u % a.every == 0 or u == a.updates:
                h, se, qm = sampled_entropy(sample, actor, test_obs, a.samples, 1000 * a.seed, q)
                w_max = float(np.mean(np.asarray(w[-min(len(w), 200) :])))
                curve.append({"updates": u, "entropy": h, "entropy_se": se, "w_max": w_max, "mean_q": qm})
                print(
                    f"  {target}{f' width {width:g}' if target == 'qne-mix' else ''}"
                    f"{f' share {share:g} {schedule} bound {bound}' if target == 'idem' else ''} K={K:5d} "
                    f"after {u:6d} updates: "
                    f"sampled entropy {h:7.3f} +- {se:.3f} | "
                    f"largest QNE weight {w_max:.3f} | mean Q {qm:.3f} | {time.perf_counter() - t0:.0f} s",
                    flush=True,
                )
        rows.append(
            {
                "target": target,
                "K": K,
                "mix_width": width,
                "grad_share": share,
                "grad_share_schedule": schedule,
                "grad_bound": bound,
                "curve": curve,
            }
        )
    if a.json:
        out = {
            "run_dir": str(a.run_dir),
            "env": cfg.env,
            "step": meta.step,
            "alpha": alpha,
            "states": int(test_obs.shape[0]),
            "samples": a.samples,
            "start_entropy": h0,
            "start_entropy_se": se0,
            "start_mean_q": q0,
            "sampler_steps": by_steps,
            "uniform_entropy": float(act_dim * np.log(2.0)),
            "rows": rows,
        }
        print(json.dumps(out))


if __name__ == "__main__":
    main()

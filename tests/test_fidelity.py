"""Smoke test of benchmarks/fidelity.py (the estimator-fidelity benchmark) on the committed tiny run.

The benchmark's numbers are measurements, not asserted here; this checks that it runs end to end on a real
checkpoint and that what it reports is internally consistent (every grid setting measured, weights that are
probabilities, effective sample sizes between 1 and K).
"""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import import_benchmark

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
        "--target-samples",
        "4096",
        "--sampler-samples",
        "512",
        "--sampler-states",
        "2",
        "--sampler-logp",
        "4",
        "--no-cost",
        "--json",
    ]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    out = json.loads(done.stdout.strip().splitlines()[-1])
    fidelity = _import_fidelity()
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
    t = out["target"]
    assert t["samples"] == 4096 and t["stages"] == 4 and t["alpha"] == out["alpha"]
    assert 1.0 - 1e-6 <= t["ess_min"] <= t["ess_median"] <= 4096 + 1e-6
    # no distribution on the box is broader than the uniform one; the estimate keeps that bound (see
    # fidelity.boltzmann_estimate)
    assert t["target_entropy_mean"] <= t["uniform_entropy"] + 1e-5
    assert all(np.isfinite(t[k]) for k in ("kl_mean", "kl_se", "policy_entropy_mean", "q_gap_mean"))
    smp = out["sampler"]
    assert smp["samples"] == 512 and smp["states"] == 2 and smp["logp_actions"] == 4
    steps = json.loads((run / "config.json").read_text())["config"]["diffusion_steps"]
    assert [r["sampler_steps"] for r in smp["rows"]] == [steps, 10 * steps]  # the run's sampler, and 10x
    for r in smp["rows"]:
        # the marginal histogram sum bounds a 1-d policy's entropy from above by no more than log(bins): it is
        # at most the uniform policy's (every bin equally full)
        assert r["marginal_sum_mean"] <= smp["uniform_entropy"] + 1e-9
        assert np.isclose(r["gap_mean"], r["cross_entropy_mean"] - r["marginal_sum_mean"])
        assert all(np.isfinite(r[k]) for k in ("knn_mean", "cross_entropy_mean", "gap_se"))
        # the 1-NN ladder: M/16, M/4 and M of the same actions; its last rung is the table's 1-NN estimate
        assert [x["samples"] for x in r["knn_ladder"]] == [32, 128, 512]
        assert np.isclose(r["knn_ladder"][-1]["knn_mean"], r["knn_mean"])
        assert np.isclose(r["knn_ladder"][0]["excess_mean"], r["knn_ladder"][0]["knn_mean"] - r["cross_entropy_mean"])


def test_knn_ladder_is_the_estimate_on_nested_subsets_and_finds_a_gaussians_entropy():
    fidelity = _import_fidelity()
    a = np.random.default_rng(0).normal(0.0, 0.1, size=(16000, 3))
    ladder = fidelity.knn_ladder(a)
    assert [m for m, _ in ladder] == [1000, 4000, 16000]
    for m, h in ladder:
        assert h == fidelity.sample_entropy(a[:m])[1]
    # N(0, 0.1^2 I) in 3-D: H = 1.5 log(2 pi e 0.01); the estimator is consistent
    assert abs(ladder[-1][1] - 1.5 * np.log(2 * np.pi * np.e * 0.01)) < 0.05


def test_boltzmann_estimate_matches_a_truncated_gaussian():
    # q(a) = -||a - c||^2 / (2 s^2) on [-1, 1]^2: p = exp(q) / Z is a product of truncated normals, whose
    # normaliser and entropy are closed forms (scipy, float64)
    import jax
    import jax.numpy as jnp
    from scipy import stats

    fidelity = _import_fidelity()
    c, s, d = np.array([0.3, -0.5]), 0.25, 2
    lo, hi = (-1 - c) / s, (1 - c) / s
    true_h, true_log_z = truncated_gaussian(c, s)
    u = jax.random.uniform(jax.random.PRNGKey(0), (3, 2**16, d), minval=-1.0, maxval=1.0)  # three draws at once
    q = -jnp.sum((u - jnp.asarray(c)) ** 2, axis=-1) / (2 * s**2)
    h, log_z, ess, mean_q = (np.asarray(x, np.float64) for x in fidelity.boltzmann_estimate(q, -d * np.log(2.0)))
    assert h.shape == log_z.shape == ess.shape == (3,)
    np.testing.assert_allclose(h, true_h, atol=0.02)
    np.testing.assert_allclose(log_z, true_log_z, atol=0.02)
    np.testing.assert_allclose(mean_q, true_log_z - true_h, atol=0.03)
    # the ESS of M uniform proposals (density 2^-d): M / E_u[(p/u)^2] = M / (2^d int p^2), and per coordinate
    # int p_i^2 = (Phi(sqrt2 hi) - Phi(sqrt2 lo)) / (2 sqrt(pi) s z_i^2), z_i = Phi(hi) - Phi(lo)
    z = stats.norm.cdf(hi) - stats.norm.cdf(lo)
    z2 = stats.norm.cdf(np.sqrt(2) * hi) - stats.norm.cdf(np.sqrt(2) * lo)
    int_p2 = np.prod(z2 / (2 * np.sqrt(np.pi) * s * z**2))
    np.testing.assert_allclose(ess, 2**16 / (2**d * int_p2), rtol=0.05)


def test_adaptive_boltzmann_finds_a_narrow_target_that_uniform_actions_miss():
    # a narrow truncated Gaussian in 6 dimensions (HalfCheetah's): uniform actions alone leave an ESS near 1 and
    # an entropy of about d log 2 - log M, whatever p is; the adapted proposal recovers the closed forms
    import jax
    import jax.numpy as jnp

    fidelity = _import_fidelity()
    d, s = 6, 0.05
    c = np.array([0.3, -0.5, 0.9, 0.0, -0.97, 0.6])  # two coordinates within 2 standard deviations of an edge
    true_h, true_log_z = truncated_gaussian(c, s)

    def q_fn(a):
        return -jnp.sum((a - jnp.asarray(c)) ** 2, axis=-1) / (2 * s**2)

    one = jax.jit(lambda k: fidelity.adaptive_boltzmann(q_fn, k, d, 2**15, stages=1))
    h1, _, ess1, _, _ = (float(x) for x in one(jax.random.PRNGKey(0)))
    assert ess1 < 3 and abs(h1 - (d * np.log(2) - np.log(2**15))) < 1 and abs(h1 - true_h) > 3
    f = jax.jit(lambda k: fidelity.adaptive_boltzmann(q_fn, k, d, 2**15, stages=4))
    for seed in range(3):
        h, log_z, ess, mean_q, mean_q_u = (float(x) for x in f(jax.random.PRNGKey(seed)))
        assert ess > 2000, ess
        assert abs(h - true_h) < 0.05 and abs(log_z - true_log_z) < 0.05, (h, true_h, log_z, true_log_z)
        assert abs(mean_q - (true_log_z - true_h)) < 0.05
        # E_u[q] over the box in closed form: -sum_i E_u[(a_i - c_i)^2] / (2 s^2), E_u[(a - c)^2] = 1/3 + c^2
        assert abs(mean_q_u - (-np.sum(1 / 3 + c**2) / (2 * s**2))) < 0.02 * abs(mean_q_u)


def test_adaptive_boltzmann_chunks_any_sample_count():
    # q is evaluated ``chunk`` actions at a time; a sample count that is no multiple of the chunk (here an odd
    # one) is padded up to one, and the pad dropped: the result is that of evaluating all M actions at once
    import jax
    import jax.numpy as jnp

    fidelity = _import_fidelity()
    c = jnp.asarray([0.2, -0.4, 0.7])

    def q_fn(a):
        return -jnp.sum((a - c) ** 2, axis=-1) / (2 * 0.3**2)

    key, d, m = jax.random.PRNGKey(3), 3, 1001
    whole = fidelity.adaptive_boltzmann(q_fn, key, d, m, stages=2, chunk=4096)  # one chunk of M
    chunked = fidelity.adaptive_boltzmann(q_fn, key, d, m, stages=2, chunk=64)  # 16 chunks, 23 padded actions
    np.testing.assert_allclose(np.asarray(chunked), np.asarray(whole), rtol=1e-5, atol=1e-5)
    assert np.all(np.isfinite(np.asarray(whole)))


def test_sample_entropy_matches_closed_forms():
    # Uniform on [-1, 1]^3: entropy 3 log 2, dimensions independent, so both estimates find it. A correlated
    # Gaussian well inside the box (sd 0.15, correlation 0.9): its entropy is the marginals' sum plus
    # 0.5 log(1 - rho^2) = -0.83 nats; the nearest-neighbour estimate finds the joint entropy, the marginal sum
    # the (larger) sum of the marginals', which bounds it from above.
    fidelity = _import_fidelity()
    rng = np.random.default_rng(0)
    u = rng.uniform(-1, 1, (4000, 3))
    marg, knn = fidelity.sample_entropy(u)
    assert abs(marg - 3 * np.log(2)) < 0.02 and abs(knn - 3 * np.log(2)) < 0.1, (marg, knn)
    sd, rho = 0.15, 0.9
    cov = sd**2 * np.array([[1.0, rho], [rho, 1.0]])
    g = rng.multivariate_normal([0.1, -0.2], cov, size=4000)
    h_marg = 2 * 0.5 * np.log(2 * np.pi * np.e * sd**2)
    h_joint = h_marg + 0.5 * np.log(1 - rho**2)
    marg, knn = fidelity.sample_entropy(g)
    assert abs(marg - h_marg) < 0.05, (marg, h_marg)
    assert abs(knn - h_joint) < 0.1, (knn, h_joint)
    assert marg > knn + 0.6


def truncated_gaussian(c, s):
    """Entropy and log normaliser of exp(-||a - c||^2 / (2 s^2)) on [-1, 1]^d: a product of truncated normals
    (scipy, float64)."""
    from scipy import stats

    lo, hi = (-1 - c) / s, (1 - c) / s
    h = float(np.sum(stats.truncnorm(lo, hi, loc=c, scale=s).entropy()))
    log_z = float(np.sum(np.log(np.sqrt(2 * np.pi) * s * (stats.norm.cdf(hi) - stats.norm.cdf(lo)))))
    return h, log_z


@pytest.mark.slow  # ~18 s on 2 cores
def test_sampler_entropy_uses_the_runs_own_deterministic_sampler_and_exact_density(tmp_path):
    """Measurement 4 on a run with --sampler ddim --logprob-rule exact (the committed tiny run's networks, its
    configuration switched): the sampler's own exact density, not the Eq. 7 reference."""
    run = tmp_path / "run"
    shutil.copytree(ROOT / "tests" / "fixtures" / "run_v1", run)
    meta = json.loads((run / "config.json").read_text())
    meta["config"].update(sampler="ddim", logprob_rule="exact")
    (run / "config.json").write_text(json.dumps(meta))
    cmd = [sys.executable, str(ROOT / "benchmarks" / "fidelity.py"), "--run-dir", str(run), "--states", "4",
           "--recent", "60", "--target-only", "--target-samples", "0", "--sampler-samples", "256",
           "--sampler-states", "2", "--sampler-logp", "4", "--ref-N", "4", "--ref-T", "8", "--json"]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    smp = json.loads(done.stdout.strip().splitlines()[-1])["sampler"]
    assert smp["sampler"] == "ddim" and smp["logp"].startswith("exact")
    assert [r["sampler_steps"] for r in smp["rows"]] == [
        meta["config"]["diffusion_steps"],
        10 * meta["config"]["diffusion_steps"],
    ]
    for r in smp["rows"]:
        assert np.isfinite(r["cross_entropy_mean"]) and r["gap_mean"] == pytest.approx(
            r["cross_entropy_mean"] - r["marginal_sum_mean"], abs=1e-9
        )


def _import_fidelity():
    return import_benchmark("fidelity")

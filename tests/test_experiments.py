"""Experiment files: the shipped grid of the extension study, overrides, and clear errors for bad files."""

import collections
import dataclasses
import json
from pathlib import Path

import pytest

from maxentdp import api, experiments
from maxentdp.cli import build_parser, main
from maxentdp.config import Config, make_config
from maxentdp.errors import ConfigError

SIX = ["HalfCheetah-v5", "Swimmer-v5", "Hopper-v5", "Walker2d-v5", "Ant-v5", "Humanoid-v5"]
UCB = {
    "ucb-0.01-n5": (0.01, 5),
    "ucb-0.1-n5": (0.1, 5),
    "ucb-0.2-n5": (0.2, 5),
    "ucb-0.4-n5": (0.4, 5),
    "ucb-0.1-n10": (0.1, 10),
}


def test_seed_table1_is_the_seed_grid():
    exp = experiments.load("seed-table1")
    pairs = collections.Counter((t.env, t.variant) for t in exp.trials)
    want = {(e, v) for e in SIX for v in ("vanilla", "rnd", "auto-alpha")}
    want |= {(e, v) for e in ("HalfCheetah-v5", "Swimmer-v5") for v in ["auto-alpha+rnd", *UCB]}
    assert set(pairs) == want and len(want) == 30
    assert set(pairs.values()) == {5} and len(exp.trials) == 150
    paper = make_config("paper")
    for t in exp.trials:
        c = t.config
        assert c.steps == 1_000_000 and c.preset == "paper" and c.seed in range(5)
        assert c.rnd == ("rnd" in t.variant) and c.auto_alpha == ("auto-alpha" in t.variant)
        if t.variant in UCB:
            assert (c.ucb_coef, c.critics) == UCB[t.variant]
        else:
            assert c.ucb_coef == 0 and c.critics == paper.critics == 2
        # everything else is the paper's configuration
        assert c.batch_size == paper.batch_size and c.qne_candidates == paper.qne_candidates


def test_sac_baseline_and_every_shipped_file_loads():
    assert set(experiments.shipped()) == {
        "seed-table1",
        "quick",
        "sac-baseline",
        "mujoco-100k",
        "mujoco-100k-causes",
        "mujoco-100k-exact",
        "multigoal",
    }
    exp = experiments.load("sac-baseline")
    assert len(exp.trials) == 6 * 3 * 5
    sac = [t for t in exp.trials if t.variant == "sac-vanilla"]
    assert len(sac) == 30 and all(t.config.algo == "sac" for t in sac)
    assert all(t.config.algo == "maxentdp" for t in exp.trials if t.variant != "sac-vanilla")
    for name in experiments.shipped():
        assert experiments.load(name).description


def test_mujoco_100k_causes_differ_from_the_lite_trials_in_one_option_each():
    # a cause run measures one shortcut's price: the same trial as mujoco-100k's lite trial of its task and seed
    # but for that option
    causes = experiments.load("mujoco-100k-causes").trials
    assert {(t.env, t.variant, t.seed) for t in causes} == {
        (env, "qne-128", seed) for env in ("HalfCheetah-v5", "Walker2d-v5") for seed in (0, 1, 2)
    }
    lite = {(t.env, t.seed): t.config for t in experiments.load("mujoco-100k", only=["*/vanilla"]).trials}
    for t in causes:
        assert lite[t.env, t.seed].qne_candidates == 32 and t.config.qne_candidates == 128
        assert t.config == dataclasses.replace(lite[t.env, t.seed], qne_candidates=128)


def test_overrides_and_only():
    exp = experiments.load("seed-table1", seeds=[7], steps=3000, preset="fast", only=["Swimmer-v5/ucb-*", "Ant-v5"])
    assert {(t.env, t.variant) for t in exp.trials} == (
        {("Swimmer-v5", v) for v in UCB} | {("Ant-v5", v) for v in ("vanilla", "rnd", "auto-alpha")}
    )
    assert {(t.seed, t.config.steps, t.config.preset, t.config.batch_size) for t in exp.trials} == {
        (7, 3000, "fast", 128)
    }
    with pytest.raises(ConfigError, match="matches none"):
        experiments.load("quick", only=["Nope-v0"])


def train_config(*argv) -> Config:
    """The configuration `maxentdp train ARGV` starts a new run with (the command line passes its options to
    the Python API's train, which builds it with configure's path)."""
    args = build_parser().parse_args(["train", *argv])
    given = {k: v for k, v in vars(args).items() if k in Config.__dataclass_fields__ and k != "preset"}
    return api.configure(preset=getattr(args, "preset", None), config=args.config, seeds=args.seeds, **given)


def test_config_file_reproduces_the_config(tmp_path):
    f = tmp_path / "trial.json"
    trials = experiments.load("seed-table1", only=["HalfCheetah-v5"]).trials + experiments.load("quick").trials
    for t in trials + experiments.load("mujoco-100k").trials:
        experiments.write_config_file(t.config, f)
        cfg = train_config("--config", str(f))
        assert cfg == t.config
        # the run's config.json records the same values, of the same types (a float field stays a float)
        assert json.dumps(cfg.to_dict()) == json.dumps(t.config.to_dict()) == json.dumps(json.loads(f.read_text()))
    # options given on the command line override the file's; --seeds replaces its seed; --preset names the preset
    t = experiments.load("mujoco-100k", only=["Hopper-v5/sac"]).trials[1]
    experiments.write_config_file(t.config, f)
    cfg = train_config("--config", str(f), "--steps", "7777", "--rnd")
    assert (cfg.steps, cfg.rnd, cfg.seed, cfg.algo, cfg.preset) == (7777, True, t.seed, "sac", "lite")
    assert cfg == dataclasses.replace(t.config, steps=7777, rnd=True)
    assert train_config("--config", str(f), "--seeds", "3,4").seed == make_config("lite").seed
    assert train_config("--config", str(f), "--preset", "fast").preset == "fast"
    # a subset of options, on top of the preset (given in the file or on the command line), and a run's config.json
    f.write_text(json.dumps({"preset": "fast", "env": "Pendulum-v1", "temperature": 1}))
    cfg = train_config("--config", str(f))
    assert cfg == make_config("fast", env="Pendulum-v1", temperature=1.0) and isinstance(cfg.temperature, float)
    run = tmp_path / "config.json"
    run.write_text(json.dumps({"config": t.config.to_dict(), "resolved": t.config.resolved().to_dict()}))
    assert train_config("--config", str(run)) == t.config


@pytest.mark.parametrize(
    "text, msg",
    [
        ("{not json", "not valid JSON"),
        ("[1, 2]", "JSON list, not an object"),
        ('{"stepz": 100}', "'stepz' is not a `maxentdp train` option (did you mean 'steps'?)"),
        ('{"steps": "100"}', "'steps' is \"100\", but it must be an integer"),
        ('{"rnd": 1}', "'rnd' is 1, but it must be true or false"),
        ('{"actor_hidden": [64, "x"]}', "must be a list of integers"),
        ('{"temperature": true}', "must be a number"),
        (None, "cannot be read"),
    ],
)
def test_bad_config_file_is_one_paragraph(tmp_path, capsys, monkeypatch, text, msg):
    monkeypatch.chdir(tmp_path)
    f = tmp_path / "c.json"
    if text is not None:
        f.write_text(text)
    with pytest.raises(ConfigError) as e:
        experiments.read_config_file(f)
    assert msg in str(e.value) and "\n" not in str(e.value) and str(f) in str(e.value)
    assert main(["train", "--config", str(f), "--run-dir", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("maxentdp: error: --config") and msg in err and "Traceback" not in err
    assert not (tmp_path / "run").exists() and not (tmp_path / "runs").exists()


def test_config_file_with_resume_is_refused(tmp_path, capsys):
    f = tmp_path / "c.json"
    experiments.write_config_file(make_config("fast"), f)
    assert main(["train", "--resume", str(tmp_path / "run"), "--config", str(f)]) == 2
    err = capsys.readouterr().err
    assert "--config starts a new run" in err and "Traceback" not in err


def test_trial_directories_keep_the_sweep_layout(tmp_path):
    exp = experiments.load("mujoco-100k")
    t = next(t for t in exp.trials if t.key == "Hopper-v5/vanilla/seed0")
    assert t.run_dir(tmp_path / "mujoco-100k") == tmp_path / "mujoco-100k" / "Hopper-v5" / "vanilla" / "seed0"
    t = experiments.Trial("broken_envs:Crashing-v0", "vanilla", 2, make_config("fast"))
    assert t.run_dir(Path("e")) == Path("e/broken_envs_Crashing-v0/vanilla/seed2")


def write(tmp_path, text):
    p = tmp_path / "exp.toml"
    p.write_text(text)
    return str(p)


GOOD = """
steps = 100
seeds = [0, 1]
[options]
start_steps = 50
batch_size = 16
[variants.a]
[variants.b]
rnd = true
[[grid]]
envs = ["Pendulum-v1"]
"""


@pytest.mark.parametrize(
    "text, msg",
    [
        (GOOD.replace("rnd = true", "rnd_coeff = 1.0"), "did you mean 'rnd_coef'"),
        (GOOD.replace("rnd = true", "env = 'Ant-v5'"), "set by the grid"),
        (GOOD + 'variants = ["c"]\n', "variant 'c'"),
        (GOOD.replace("seeds = [0, 1]", "seeds = [0, 0]"), "distinct"),
        (GOOD.replace("rnd = true", "critics = 0"), "critics"),
        (GOOD.replace("rnd = true", "rnd = "), "not valid TOML"),
        (GOOD.replace("steps = 100", "stepz = 100"), "unknown top-level"),
        (GOOD.replace('envs = ["Pendulum-v1"]', ""), "envs"),
        (GOOD.replace("[variants.a]", '[variants."a b"]'), "directory"),
    ],
)
def test_bad_experiment_files_fail_with_one_paragraph(tmp_path, text, msg):
    with pytest.raises(ConfigError, match=msg) as e:
        experiments.load(write(tmp_path, text))
    assert "\n" not in str(e.value) and "exp.toml" in str(e.value)


def test_user_file_and_unknown_names(tmp_path):
    exp = experiments.load(write(tmp_path, GOOD))
    assert [t.key for t in exp.trials] == [
        "Pendulum-v1/a/seed0",
        "Pendulum-v1/a/seed1",
        "Pendulum-v1/b/seed0",
        "Pendulum-v1/b/seed1",
    ]
    with pytest.raises(ConfigError, match="Did you mean 'quick'"):
        experiments.load("quik")
    with pytest.raises(ConfigError, match="does not exist"):
        experiments.load(str(tmp_path / "missing.toml"))


def test_a_wandb_sweep_groups_its_runs_by_experiment(tmp_path):
    text = """
steps = 2000
preset = "fast"
[options]
wandb = true
wandb_project = "mine"
[variants.a]
[variants.b]
wandb_group = "own"
[[grid]]
envs = ["Pendulum-v1"]
"""
    exp = experiments.load(write(tmp_path, text))
    groups = {t.variant: t.config.wandb_group for t in exp.trials}
    assert groups == {"a": "exp", "b": "own"}  # the file's name, unless a group is given
    f = tmp_path / "trial.json"
    for t in exp.trials:  # and each trial's configuration file passes it on to `maxentdp train`
        experiments.write_config_file(t.config, f)
        cfg = train_config("--config", str(f))
        assert cfg.wandb is True and cfg.wandb_project == "mine" and cfg.wandb_group == groups[t.variant]


def test_mujoco_100k_exact_grid_and_its_sac_trials_are_mujoco_100ks():
    """The lite-exact study: 4 tasks x 4 variants + Swimmer's RND pair, 3 seeds; its SAC trials differ from
    mujoco-100k's (whose record they reuse through --skip-recorded) only in the preset's name and in options SAC
    does not read; its CrossQ trials are SAC on the crossq preset's critics in CrossQ's configuration."""
    from maxentdp.policies.diffusion_options import DiffusionOptions

    trials = experiments.load("mujoco-100k-exact").trials
    envs = ("Hopper-v5", "HalfCheetah-v5", "Walker2d-v5", "Swimmer-v5")
    four = ("exact", "exact-auto-alpha", "sac", "crossq-sac")
    assert len(trials) == 54
    assert {(t.env, t.variant) for t in trials} == {(e, v) for e in envs for v in four} | {
        ("Swimmer-v5", "exact-rnd"),
        ("Swimmer-v5", "exact-auto-alpha-rnd"),
    }
    diffusion = {f.name for f in dataclasses.fields(DiffusionOptions)}
    old_sac = {(t.env, t.seed): t.config for t in experiments.load("mujoco-100k", only=["*/sac"]).trials}
    for t in trials:
        c = t.config
        if t.variant == "sac" and t.env != "Swimmer-v5":
            old = old_sac[t.env, t.seed]
            differ = {f.name for f in dataclasses.fields(c) if getattr(c, f.name) != getattr(old, f.name)}
            assert differ <= diffusion | {"preset"}, differ
        elif t.variant == "crossq-sac":
            crossq = make_config("crossq")
            got = (c.algo, c.critic_style, c.actor_norm, c.start_steps, c.temperature)
            assert got == ("sac", "crossq", "renorm", 256, 1.0)
            for name in ("critic_hidden", "critic_lr", "actor_lr", "critic_beta1", "actor_beta1", "policy_delay"):
                assert getattr(c, name) == getattr(crossq, name), name
        elif t.variant != "sac":
            got = (c.algo, c.sampler, c.logprob_rule, c.squash, c.diffusion_steps)
            assert got == ("maxentdp", "ddim", "exact", "tanh", 10)
            assert c.auto_alpha == ("auto-alpha" in t.variant) and c.rnd == t.variant.endswith("rnd")

"""Options: each policy declares its own beside it, every value takes one coercion path, and the command line
calls the Python API."""

import dataclasses
import json

import numpy as np
import pytest

import maxentdp
from maxentdp import api, cli, config, experiments, policies
from maxentdp.errors import ConfigError
from maxentdp.options import WrongType, coerce
from maxentdp.policies.diffusion_options import DiffusionOptions
from maxentdp.policies.gaussian_options import GaussianOptions


def names(cls) -> set:
    return {f.name for f in dataclasses.fields(cls)}


def test_config_is_the_shared_options_and_each_policys_own():
    assert set(policies.POLICY_OPTIONS) == set(policies.POLICIES)
    own = [names(cls) for cls in policies.POLICY_OPTIONS.values()]
    shared = names(config.SharedOptions)
    assert not set.intersection(shared, *own) and not own[0] & own[1]
    assert names(config.Config) == shared.union(*own)
    for o in config.options():
        owner = [a for a, cls in policies.POLICY_OPTIONS.items() if o.name in names(cls)]
        assert o.policy == (owner[0] if owner else None), o.name
        # a policy's options sit in its own --help group, the shared ones in the shared groups
        assert (o.group in config.POLICY_GROUPS) == (o.policy is not None), o.name
    assert {"qne_candidates", "sampler", "logprob_rule"} <= names(DiffusionOptions)
    assert names(GaussianOptions) == {"actor_norm"}


def test_each_policy_reads_its_own_options():
    from maxentdp.policies.diffusion_policy import DiffusionPolicy
    from maxentdp.policies.gaussian import GaussianPolicy

    cfg = config.make_config("lite", qne_candidates=7, sampler="ddim").resolved()
    pol = DiffusionPolicy(cfg, 3, 2, "flat")
    assert pol.opts == DiffusionOptions(**{n: getattr(cfg, n) for n in names(DiffusionOptions)})
    assert (pol.opts.qne_candidates, pol.opts.sampler) == (7, "ddim")
    assert GaussianPolicy(config.make_config(algo="sac", actor_norm="renorm"), 3, 2, "flat").opts == GaussianOptions(
        "renorm"
    )


@pytest.mark.parametrize(
    "tp, value, out",
    [
        (float, 3, 3.0),
        (float, np.float32(0.5), 0.5),
        (int, np.int64(4), 4),
        (bool, np.bool_(True), True),
        (tuple, [64, 64], (64, 64)),
        (tuple, (np.int32(8),), (8,)),
        (config.Optional[float], None, None),
        (str, "ddim", "ddim"),
    ],
)
def test_coerce_converts_only_what_means_the_same(tp, value, out):
    got = coerce(tp, value)
    assert got == out and type(got) is type(out)


@pytest.mark.parametrize(
    "tp, value, kind",
    [
        (int, True, "int"),
        (int, 2.0, "int"),
        (int, "3", "int"),
        (float, True, "float"),
        (float, "0.1", "float"),
        (bool, 1, "bool"),
        (tuple, [64, "x"], "ints"),
        (tuple, "64,64", "ints"),
        (str, 5, "str"),
        (int, None, "int"),
    ],
)
def test_coerce_refuses_the_rest(tp, value, kind):
    with pytest.raises(WrongType) as e:
        coerce(tp, value)
    assert e.value.kind == kind


def test_one_wrong_value_is_refused_alike_from_python_a_config_file_and_an_experiment(tmp_path):
    with pytest.raises(ConfigError) as e:
        maxentdp.configure(qne_candidates="64")
    assert "qne_candidates='64' (--qne-candidates): expected an integer" in str(e.value)
    f = tmp_path / "c.json"
    f.write_text(json.dumps({"qne_candidates": "64"}))
    with pytest.raises(ConfigError) as e:
        maxentdp.configure(config=f)
    assert "'qne_candidates' is \"64\", but it must be an integer" in str(e.value)
    exp = tmp_path / "e.toml"
    exp.write_text('steps = 20000\n[options]\nqne_candidates = "64"\n[variants.v]\n[[grid]]\nenvs = ["Pendulum-v1"]\n')
    with pytest.raises(ConfigError) as e:
        experiments.load(str(exp))
    assert 'qne_candidates = "64", but it must be an integer' in str(e.value)
    # ... and an integer where a float is declared is the float everywhere
    exp.write_text('steps = 20000\n[options]\ntemperature = 1\n[variants.v]\n[[grid]]\nenvs = ["Pendulum-v1"]\n')
    f.write_text(json.dumps({"temperature": 1}))
    for cfg in (
        experiments.load(str(exp)).trials[0].config,
        maxentdp.configure(config=f),
        maxentdp.configure(temperature=1),
    ):
        assert isinstance(cfg.temperature, float) and cfg.temperature == 1.0


def test_an_option_only_another_policy_reads_is_refused_unless_it_changes_nothing(tmp_path):
    with pytest.raises(ConfigError, match="--qne-candidates=64: it is an option of --algo maxentdp only"):
        maxentdp.configure(algo="sac", qne_candidates=64)
    with pytest.raises(ConfigError, match="--actor-norm='renorm': it is an option of --algo sac only"):
        maxentdp.configure(actor_norm="renorm")
    # the preset's own value (lite sets K = 32) and the default change nothing: let through
    assert maxentdp.configure(algo="sac", preset="lite", qne_candidates=32).qne_candidates == 32
    assert maxentdp.configure(algo="sac", diffusion_steps=20).algo == "sac"
    # a SAC run's config.json holds every option, the diffusion policy's included: it is read as it is
    run = tmp_path / "config.json"
    sac = config.make_config("fast", algo="sac", time_hidden=(32, 32))
    run.write_text(json.dumps({"config": sac.to_dict(), "resolved": sac.resolved().to_dict()}))
    assert maxentdp.configure(config=run) == sac


def test_an_experiment_variant_names_its_own_policys_options(tmp_path):
    exp = tmp_path / "e.toml"
    head = "steps = 20000\n[options]\ndiffusion_steps = 10\n[variants.dp]\n"
    exp.write_text(head + '[variants.sac]\nalgo = "sac"\n[[grid]]\nenvs = ["Pendulum-v1"]\n')
    trials = experiments.load(str(exp)).trials  # shared options may hold any policy's
    assert [(t.config.algo, t.config.diffusion_steps) for t in trials] == [("maxentdp", 10), ("sac", 10)]
    exp.write_text(head + '[variants.sac]\nalgo = "sac"\nqne_candidates = 8\n[[grid]]\nenvs = ["Pendulum-v1"]\n')
    with pytest.raises(ConfigError, match="variant 'sac' on Pendulum-v1: Invalid --qne-candidates=8: it is an option"):
        experiments.load(str(exp))


def test_the_command_line_calls_the_python_api(monkeypatch, tmp_path):
    seen = {}

    def fake_train(**kw):
        seen.update(kw)
        return {}

    monkeypatch.setattr(api, "train", fake_train)
    argv = ["train", "--env", "Pendulum-v1", "--preset", "fast", "--steps", "500", "--rnd", "--run-dir", str(tmp_path)]
    assert cli.main(argv) == 0
    assert seen["preset"] == "fast" and str(seen["run_dir"]) == str(tmp_path) and seen["_spelling"] == "cli"
    assert {k: seen[k] for k in ("env", "steps", "rnd")} == {"env": "Pendulum-v1", "steps": 500, "rnd": True}


def test_a_resumed_run_refuses_a_preset_or_a_configuration_file(tmp_path, capsys):
    for flag, value in (("--preset", "lite"), ("--config", str(tmp_path / "c.json"))):
        assert cli.main(["train", "--resume", str(tmp_path / "run"), flag, value]) == 2
        err = capsys.readouterr().err
        assert f"{flag} starts a new run" in err and f"Drop {flag}" in err and "Traceback" not in err
    with pytest.raises(ConfigError, match="preset starts a new run"):
        maxentdp.train(resume=tmp_path / "run", preset="lite")


def test_lite_exact_is_lite_with_the_exact_density_and_changes_nothing_sac_reads():
    """``--preset lite-exact``: lite plus the DDIM sampler, the exact log-density, the tanh squash and T = 10; the
    options it changes are all the diffusion policy's own, so a SAC run under it is a SAC run under lite."""
    lite, exact = config.make_config("lite"), config.make_config("lite-exact")
    differ = {f.name for f in dataclasses.fields(config.Config) if getattr(lite, f.name) != getattr(exact, f.name)}
    assert differ == {"preset", "sampler", "logprob_rule", "squash", "diffusion_steps"}
    assert (exact.sampler, exact.logprob_rule, exact.squash, exact.diffusion_steps) == ("ddim", "exact", "tanh", 10)
    assert differ - {"preset"} <= names(DiffusionOptions)
    config.validate(exact)
    config.validate(config.make_config("lite-exact", algo="sac"))

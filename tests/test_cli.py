"""The command line: help, train/resume/eval, and every bad input.

In-process (``cli.main(argv)``, its stderr and exit status) except what needs a real process: the module's
entry point and the status a shell sees. Every option comes from :func:`maxentdp.config.options`, so an
option added to ``Config`` is covered (listed in ``--help``, parsed, refused out of its bounds) without
editing this file.
"""

import csv
import dataclasses
import math
import os
import re
import subprocess
import sys
import typing

import pytest

from conftest import TINY_ARGS
from maxentdp import config
from maxentdp.cli import build_parser, main
from maxentdp.config import RELATIONS, RESUME_SAFE, Config, options, validate
from maxentdp.errors import ConfigError

OPTIONS = options()


def run(*args, timeout=300):
    """A real ``python -m maxentdp.cli`` process."""
    return subprocess.run(
        [sys.executable, "-m", "maxentdp.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=os.environ.copy(),
    )


def cli(capsys, *argv):
    """``maxentdp ARGV`` in this process -> (exit status, stdout, stderr)."""
    try:
        rc = main(list(argv))
    except SystemExit as e:  # argparse: --help, --version, a malformed value
        rc = e.code
    out = capsys.readouterr()
    return rc, out.out, out.err


def one_paragraph(err: str) -> bool:
    return "Traceback" not in err and "\n\n" not in err.strip() and err.startswith("maxentdp: error: ")


# --------------------------------------------------------------------------------------------
# Help and parsing: every option of Config
# --------------------------------------------------------------------------------------------


def _train_parser():
    p = build_parser()
    sub = next(a for a in p._actions if a.dest == "command")
    return sub.choices["train"]


def test_help_lists_every_public_option(capsys):
    assert len(OPTIONS) == len(dataclasses.fields(Config)) > 40
    rc, out, _ = cli(capsys, "train", "--help")
    assert rc == 0
    flags = set(re.findall(r"--[a-z][a-z0-9-]*", out))
    for o in OPTIONS:
        assert o.flag in flags, o.flag
        if isinstance(o.default, bool):
            assert "--no-" + o.flag[2:] in flags, o.flag
    assert {"--run-dir", "--resume", "--overwrite", "--no-progress", "--seeds"} <= flags
    assert cli(capsys, "--help")[0] == 0
    assert "--video" in cli(capsys, "eval", "--help")[1]


def test_options_sit_in_their_declared_groups_in_declared_order():
    tr = _train_parser()
    titles = [g.title for g in tr._action_groups]
    assert [t for t in titles if t in config.GROUPS] == list(config.GROUPS)
    where = {a.dest: g.title for g in tr._action_groups for a in g._group_actions}
    for o in OPTIONS:
        assert where[o.name] == o.group, o.name
        action = next(a for a in tr._actions if a.dest == o.name)
        assert action.help.startswith(o.help), o.name
        assert tuple(action.choices or ()) == o.choices, o.name


def test_resume_help_lists_exactly_the_resume_safe_options():
    assert RESUME_SAFE == tuple(o.name for o in OPTIONS if o.resume_safe)
    assert {"steps", "eval_every", "wandb"} <= set(RESUME_SAFE) and not {"env", "critics", "seed"} & set(RESUME_SAFE)
    action = next(a for a in _train_parser()._actions if a.dest == "resume")
    assert set(re.findall(r"--[a-z][a-z0-9-]*", action.help)) == {"--" + n.replace("_", "-") for n in RESUME_SAFE}


def test_algo_offers_exactly_the_registered_policies_and_each_one_loads():
    # what `--algo` offers on the command line is the policy registry, and every registered name resolves to a
    # policy class the learner can build (a registry line naming a missing module or class fails here)
    from maxentdp import policies
    from maxentdp.learner import policy_class

    action = next(a for a in _train_parser()._actions if a.dest == "algo")
    assert tuple(action.choices) == tuple(policies.POLICIES) == ("maxentdp", "sac")
    for name in action.choices:
        cls = policy_class(name)
        assert isinstance(cls, type) and cls.__module__.startswith("maxentdp.policies."), name
        assert all(callable(getattr(cls, m, None)) for m in ("init", "sample", "eval_action")), name
    with pytest.raises(ValueError, match="unknown algorithm 'ddpg'.*maxentdp, sac"):
        policy_class("ddpg")


def _valid_other_value(o):
    """A value of option ``o`` other than its default that its declaration accepts."""
    tp = typing.get_type_hints(Config)[o.name]
    tp = next(a for a in typing.get_args(tp) if a is not type(None)) if typing.get_origin(tp) is typing.Union else tp
    if o.choices:
        return next((c for c in o.choices if c != o.default), o.default)
    if tp is bool:
        return not o.default
    if tp is tuple:
        return (7, 5)
    if tp is int:
        return 1000 if o.default is None else o.default + 2
    if tp is float:
        return 0.25 if not o.default else o.default / 2
    return "other"


def _argv(o, v):
    if isinstance(v, bool):
        return [o.flag if v else "--no-" + o.flag[2:]]
    return [o.flag, ",".join(map(str, v)) if isinstance(v, tuple) else str(v)]


def test_every_option_parses_into_its_config_field():
    values = {o.name: _valid_other_value(o) for o in OPTIONS}
    args = _train_parser().parse_args([x for o in OPTIONS for x in _argv(o, values[o.name])])
    for o in OPTIONS:
        assert getattr(args, o.name) == values[o.name], o.name
        assert values[o.name] != o.default, o.name
    # the values above are valid: no declaration refuses more than it says (but --squash tanh, a relation tested
    # below, is refused beside the other value of --actor-target, qne-mix)
    validate(Config(**{**values, "squash": "clip"}))


# --------------------------------------------------------------------------------------------
# Bounds: derived from each option's declaration
# --------------------------------------------------------------------------------------------


def _out_of_bounds(o) -> list:
    """Values just outside what ``o`` declares it accepts."""
    if o.choices:
        return ["no-such-choice"]
    b = o.bounds
    if b is None:
        return []
    if b.kind == "ints":
        return [(), (0,), (64, -1)]
    if b.kind == "name":
        return ["", "   "]
    out = [] if b.lo is None else [b.lo if b.lo_open else b.lo - 1]
    out += [] if b.hi is None else [b.hi if b.hi_open else b.hi + 1]
    if b.kind == "int":
        out += [1.5] + ([b.lo + 1 - b.lo % 2] if b.even else [])
    else:
        out += [math.nan, math.inf]
    return out


def _edges(o) -> list:
    """Values at the edges of what ``o`` accepts (closed ends)."""
    b = o.bounds
    if b is None or b.kind not in ("int", "number"):
        return []
    out = [b.lo] if b.lo is not None and not b.lo_open else []
    out += [b.hi] if b.hi is not None and not b.hi_open else []
    return [v + 1 if b.even and v % 2 else v for v in out]


BOUNDED = [(o.name, v) for o in OPTIONS for v in _out_of_bounds(o)]


def test_every_option_declares_its_values():
    """Only flags, free text and options checked by a rule between options declare no bounds or choices."""
    hints = typing.get_type_hints(Config)
    free = {o.name for o in OPTIONS if o.bounds is None and not o.choices}
    assert {n for n in free if hints[n] not in (bool, str, typing.Optional[str])} <= {r.name for r in RELATIONS}
    assert {n for n, _ in BOUNDED} == {o.name for o in OPTIONS} - free and len(BOUNDED) > 60


@pytest.mark.parametrize("name,value", BOUNDED, ids=[f"{n}={v!r}" for n, v in BOUNDED])
def test_validate_refuses_each_value_out_of_bounds(name, value):
    o = next(o for o in OPTIONS if o.name == name)
    with pytest.raises(ConfigError) as e:
        validate(dataclasses.replace(Config(), **{name: value}))
    msg = str(e.value)
    assert e.value.field == name
    assert msg.startswith(f"Invalid {o.flag}={value!r}: ") and "\n" not in msg, msg
    why, fix = (f"it must be one of {list(o.choices)}", "Pick one of those.") if o.choices else o.bounds.problem(value)
    assert msg == f"Invalid {o.flag}={value!r}: {why}. {fix}"


@pytest.mark.parametrize("o", [o for o in OPTIONS if _edges(o)], ids=lambda o: o.name)
def test_validate_accepts_the_edges_of_each_bound(o):
    for v in _edges(o):
        assert o.bounds.problem(v) is None, (o.name, v)
        try:
            validate(dataclasses.replace(Config(), **{o.name: v}))
        except ConfigError as e:  # a rule between options may object (--steps 1 < --start-steps), not o itself
            assert e.field != o.name, (o.name, v, e)


# messages the users (and other tests) rely on, stated once more by hand
KNOWN_MESSAGES = [
    ("seed", -1, "Invalid --seed=-1: a seed must be an integer from 0 to 4294967295. For example --seed 0."),
    ("steps", 0, "Invalid --steps=0: it must be a positive integer. Pass a whole number of at least 1."),
    (
        "eval_episodes",
        -1,
        "Invalid --eval-episodes=-1: it must be a non-negative integer. Pass 0 to disable evaluation.",
    ),
    ("fourier_features", 7, "Invalid --fourier-features=7: it must be even (cos and sin halves). Pass an even number."),
    ("gamma", 1.5, "Invalid --gamma=1.5: it must lie in [0, 1]. The paper uses 0.99."),
    ("tau", 0.0, "Invalid --tau=0.0: it must lie in (0, 1]. The paper uses 0.005."),
    (
        "critic_lr",
        0.0,
        "Invalid --critic-lr=0.0: a learning rate must be a positive finite number. The paper uses 3e-4.",
    ),
    (
        "temperature",
        -1.0,
        "Invalid --temperature=-1.0: the temperature must be a positive finite number. For example 0.05.",
    ),
    (
        "target_entropy",
        math.nan,
        "Invalid --target-entropy=nan: the target entropy must be a finite number. Leave it out for -dim(A).",
    ),
    (
        "ucb_coef",
        -1.0,
        "Invalid --ucb-coef=-1.0: an exploration coefficient must be a non-negative finite number. "
        "Pass 0 to turn it off.",
    ),
    (
        "actor_hidden",
        (),
        "Invalid --actor-hidden=(): hidden sizes must be a non-empty list of positive integers. For example 256,256.",
    ),
    (
        "wandb_project",
        " ",
        "Invalid --wandb-project=' ': it must be a non-empty name. For example --wandb-project maxentdp.",
    ),
    ("algo", "ppo", "Invalid --algo='ppo': it must be one of ['maxentdp', 'sac']. Pick one of those."),
]


@pytest.mark.parametrize("name,value,msg", KNOWN_MESSAGES, ids=[n for n, _, _ in KNOWN_MESSAGES])
def test_known_messages(name, value, msg):
    with pytest.raises(ConfigError) as e:
        validate(dataclasses.replace(Config(), **{name: value}))
    assert str(e.value) == msg


@pytest.mark.parametrize(
    "name,value",
    [(n, v) for n, v in BOUNDED if not isinstance(v, str)],
    ids=[f"{n}={v!r}" for n, v in BOUNDED if not isinstance(v, str)],
)
def test_cli_refuses_each_value_out_of_bounds(tmp_path, capsys, name, value):
    o = next(o for o in OPTIONS if o.name == name)
    rd = tmp_path / "never"
    rc, _, err = cli(capsys, "train", "--run-dir", str(rd), "--no-progress", *_argv(o, value))
    assert rc == 2, (rc, err)
    if isinstance(value, float) and typing.get_type_hints(Config)[name] is int:
        assert f"argument {o.flag}: invalid int value" in err, err  # argparse refuses it itself
    else:
        assert one_paragraph(err) and f"Invalid {o.flag}=" in err, err
    assert not rd.exists()


def test_cli_refuses_a_choice_it_does_not_offer(tmp_path, capsys):
    for o in [o for o in OPTIONS if o.choices]:
        rc, _, err = cli(capsys, "train", "--run-dir", str(tmp_path / "never"), o.flag, "no-such-choice")
        assert rc == 2 and "invalid choice" in err and "Traceback" not in err, (o.flag, err)
    assert not (tmp_path / "never").exists()


# --------------------------------------------------------------------------------------------
# Rules between options, environments, run directories
# --------------------------------------------------------------------------------------------

#: (argv, field blamed, message) for every rule of config.RELATIONS.
RELATION_CASES = [
    (["--steps", "1000", "--start-steps", "5000"], "start_steps", "warm-up is not shorter than the run (--steps=1000)"),
    (["--start-steps", "100"], "start_steps", "it is smaller than --batch-size=256"),
    (["--buffer-size", "10"], "buffer_size", "--buffer-size=10: it must be an integer of at least --batch-size"),
    (["--critic-subset", "3"], "critic_subset", "--critic-subset=3: it exceeds the ensemble size --critics=2"),
    (["--video-every", "1", "--eval-episodes", "0"], "video_every", "--video-every=1: videos record evaluation"),
    (["--logprob-rule", "exact"], "logprob_rule", "--logprob-rule='exact': the exact density is a deterministic"),
    (["--actor-norm", "renorm"], "actor_norm", "--actor-norm='renorm': batch renormalisation is built for"),
    (["--squash", "tanh"], "squash", "--squash='tanh': DDPM clips its x0 estimate to the box"),
    (
        ["--squash", "tanh", "--sampler", "ddim", "--actor-target", "qne-mix"],
        "squash",
        "--squash='tanh': qne-mix's proposal is built for the box",
    ),
]
#: Rules that an option given explicitly meets first as an option of another policy (config.check_policy_options):
#: on the command line they read so; from a file or an experiment's shared options, as RELATIONS says.
OTHER_POLICY = {"actor_norm": "--actor-norm='renorm': it is an option of --algo sac only, and --algo is maxentdp"}

BAD = [
    (["--env", "NoSuchEnv-v9"], "Unknown environment id"),
    (["--env", "CartPole-v1"], "Discrete action space"),
    (["--env", "broken_envs:ImageObs-v0"], "flat (1-D) Box"),
    (["--env", "broken_envs:UnboundedAction-v0"], "finite bounds"),
    (["--steps", "0"], "--steps=0"),
    (["--steps", "-5"], "--steps=-5"),
    (["--batch-size", "0"], "--batch-size=0"),
    (["--qne-candidates", "0"], "--qne-candidates=0"),
    (["--logprob-samples", "-1"], "--logprob-samples=-1"),
    (["--diffusion-steps", "0"], "--diffusion-steps=0"),
    (["--temperature", "-1"], "--temperature=-1"),
    (["--critics", "0"], "--critics=0"),
    (["--rnd-coef", "-0.1"], "--rnd-coef=-0.1"),
    (["--ucb-coef", "-1"], "--ucb-coef=-1"),
    (["--target-entropy", "nan"], "--target-entropy=nan"),
    *[(argv, OTHER_POLICY.get(name, msg)) for argv, name, msg in RELATION_CASES],
    (["--algo", "sac", "--qne-candidates", "64"], "--qne-candidates=64: it is an option of --algo maxentdp only"),
    (["--algo", "sac", "--sampler", "ddim"], "Drop --sampler, or train with --algo maxentdp."),
]


def test_every_rule_between_options_has_a_case():
    assert {r.name for r in RELATIONS} == {n for _, n, _ in RELATION_CASES}
    fired = set()
    for argv, name, _ in RELATION_CASES:
        args = _train_parser().parse_args(argv)
        cfg = config.make_config(**{o.name: getattr(args, o.name) for o in OPTIONS if hasattr(args, o.name)})
        fired |= {i for i, r in enumerate(RELATIONS) if r.broken(cfg)}
        with pytest.raises(ConfigError) as e:
            validate(cfg)
        assert e.value.field == name
    assert fired == set(range(len(RELATIONS)))


@pytest.mark.parametrize("args,msg", BAD, ids=[" ".join(a) for a, _ in BAD])
def test_bad_input_fails_fast_with_one_paragraph(tmp_path, capsys, args, msg):
    rd = tmp_path / "never"
    rc, _, err = cli(capsys, "train", "--run-dir", str(rd), "--no-progress", *args)
    assert rc == 2, (rc, err)
    assert msg in err, err
    assert one_paragraph(err), err
    assert not rd.exists()


def test_bad_resume_targets(tmp_path, capsys):
    rc, _, err = cli(capsys, "train", "--resume", str(tmp_path / "missing"))
    assert rc == 2 and "does not exist" in err and one_paragraph(err)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    rc, _, err = cli(capsys, "train", "--resume", str(foreign))
    assert rc == 2 and "not a maxentdp run directory" in err
    assert (foreign / "notes.txt").read_text() == "mine" and len(list(foreign.iterdir())) == 1
    rc, _, err = cli(capsys, "eval", str(tmp_path / "missing"))
    assert rc == 2 and one_paragraph(err)


@pytest.mark.slow  # ~19 s on 2 cores: beyond the fast tier's budget
def test_train_resume_extend_and_eval(tmp_path, capsys):
    rd = str(tmp_path / "ip")
    rc, _, err = cli(capsys, "train", "--env", "InvertedPendulum-v5", "--steps", "200", "--run-dir", rd, *TINY_ARGS)
    assert rc == 0, err
    rc, _, err = cli(capsys, "train", "--resume", rd, "--steps", "300", "--no-progress")
    assert rc == 0, err
    assert "resumed from step 200" in err
    rows = list(csv.DictReader(open(os.path.join(rd, "metrics.csv"))))
    assert int(rows[-1]["step"]) == 300
    assert len({r["step"] for r in rows if r["eval/return_mean"]}) == 3
    rc, out, err = cli(capsys, "eval", rd, "--episodes", "2", "--json")
    assert rc == 0, err
    assert '"step": 300' in out and '"episodes": 2' in out
    # --resume refuses an option that is not resume-safe, naming it
    rc, _, err = cli(capsys, "train", "--resume", rd, "--critics", "3")
    assert rc == 2 and "critics: 2 -> 3" in err and one_paragraph(err), err
    # an existing run is never overwritten without --resume or --overwrite
    rc, _, err = cli(capsys, "train", "--env", "InvertedPendulum-v5", "--steps", "200", "--run-dir", rd, *TINY_ARGS)
    assert rc == 2 and "already exists" in err
    assert int(list(csv.DictReader(open(os.path.join(rd, "metrics.csv"))))[-1]["step"]) == 300


# --------------------------------------------------------------------------------------------
# A real process: the module entry point and the exit status a shell sees
# --------------------------------------------------------------------------------------------


def test_entry_point_in_a_real_process(tmp_path):
    r = run("train", "--help", timeout=120)
    assert r.returncode == 0 and "--env" in r.stdout and "--resume" in r.stdout
    r = run("train", "--run-dir", str(tmp_path / "never"), "--steps", "0", timeout=120)
    assert r.returncode == 2 and "Invalid --steps=0" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "never").exists()

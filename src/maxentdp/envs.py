"""Environment creation, validation and state capture (for bit-exact resume)."""

from __future__ import annotations

import math
import re
import warnings

import gymnasium as gym
import numpy as np

from .errors import EnvError


def make_env(env_id: str, **make_kwargs) -> gym.Env:
    """``gymnasium.make`` + rescaling of the action space to [-1, 1]^d, with clear errors. ``make_kwargs``
    go to ``gymnasium.make`` (e.g. ``render_mode="rgb_array"`` for videos)."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            # maxentdp checks the env itself (here and in `maxentdp check-env`), with its own messages.
            env = gym.make(env_id, disable_env_checker=True, **make_kwargs)
    except gym.error.Error as e:  # NameNotFound, VersionNotFound, NamespaceNotFound, ...
        raise EnvError(
            f"Unknown environment id {env_id!r} ({e}). Check the spelling and version (the MuJoCo tasks are "
            'e.g. HalfCheetah-v5, Hopper-v5); `python -c "import gymnasium; gymnasium.pprint_registry()"` lists '
            "the registered ids, and a custom environment must be registered before it is used."
        ) from None
    except Exception as e:  # a dependency missing, a broken constructor
        raise EnvError(
            f"Could not create environment {env_id!r}: {type(e).__name__}: {e}. Install what it needs "
            "(MuJoCo tasks need `pip install gymnasium[mujoco]`)."
        ) from None
    check_spaces(env, env_id)
    low, high = env.action_space.low, env.action_space.high
    if not (np.all(low == -1.0) and np.all(high == 1.0)):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            env = gym.wrappers.RescaleAction(env, -1.0, 1.0)
    return env


def check_spaces(env: gym.Env, env_id: str) -> None:
    a, o = env.action_space, env.observation_space
    if not isinstance(a, gym.spaces.Box):
        env.close()
        raise EnvError(
            f"Environment {env_id!r} has a {type(a).__name__} action space; maxentdp trains diffusion policies "
            "over continuous actions and needs a gymnasium.spaces.Box. Use an environment with continuous actions."
        )
    if len(a.shape) != 1 or not (np.all(np.isfinite(a.low)) and np.all(np.isfinite(a.high))):
        env.close()
        raise EnvError(
            f"Environment {env_id!r} has an action space {a} that is not a flat Box with finite bounds; actions "
            "are rescaled to [-1, 1], which needs finite low/high. Wrap the environment to bound and flatten them."
        )
    if not isinstance(o, gym.spaces.Box) or len(o.shape) != 1:
        env.close()
        raise EnvError(
            f"Environment {env_id!r} has the observation space {o}; maxentdp needs a flat (1-D) Box. Wrap it, "
            "e.g. with gymnasium.wrappers.FlattenObservation, and register the wrapped environment."
        )


#: Action bounds beyond this magnitude draw a check-env warning: rescaled to [-1, 1], such a space leaves the
#: policy a resolution (and warm-up actions a spread) that is meaningless for any physical actuator.
WIDE_ACTION_BOUND = 1e4


def wide_action_bounds(env: gym.Env) -> str | None:
    """A warning when the environment's own (not rescaled) action bounds exceed ``WIDE_ACTION_BOUND``."""
    space = env.env.action_space if isinstance(env, gym.wrappers.RescaleAction) else env.action_space
    widest = float(max(np.max(np.abs(space.low)), np.max(np.abs(space.high))))
    if widest <= WIDE_ACTION_BOUND:
        return None
    return (
        f"the action bounds reach {widest:.3g}; maxentdp rescales actions to [-1, 1], so the warm-up acts "
        "uniformly over that whole range and the policy's output resolution is that range times float32's. "
        "Bound the action space to the range the actuators really use (e.g. with a wrapper)."
    )


def env_dims(env: gym.Env) -> tuple[int, int]:
    return int(env.observation_space.shape[0]), int(env.action_space.shape[0])


def _find_wrapper(env, cls):
    while env is not None:
        if isinstance(env, cls):
            return env
        env = getattr(env, "env", None)
    return None


def _mujoco(env):
    try:
        import mujoco
        from gymnasium.envs.mujoco.mujoco_env import MujocoEnv
    except Exception:  # pragma: no cover - mujoco missing
        return None, None
    u = env.unwrapped
    return (mujoco, u) if isinstance(u, MujocoEnv) else (None, None)


def supports_state(env) -> bool:
    return _mujoco(env)[0] is not None


def get_state(env) -> tuple[dict, dict]:
    """(json-able dict, numpy arrays) capturing the environment mid-episode, for MuJoCo envs."""
    mujoco, u = _mujoco(env)
    if mujoco is None:
        return {}, {}
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    buf = np.zeros(mujoco.mj_stateSize(u.model, spec), np.float64)
    mujoco.mj_getState(u.model, u.data, buf, spec)
    tl = _find_wrapper(env, gym.wrappers.TimeLimit)
    meta = {
        "np_random": u.np_random.bit_generator.state,
        "elapsed_steps": None if tl is None else int(tl._elapsed_steps),
    }
    return meta, {"env/mj_state": buf}


def set_state(env, meta: dict, arrays: dict) -> bool:
    """Restore what :func:`get_state` captured; the env must have been reset once. False if unsupported."""
    mujoco, u = _mujoco(env)
    if mujoco is None or "env/mj_state" not in arrays:
        return False
    mujoco.mj_setState(
        u.model, u.data, np.asarray(arrays["env/mj_state"], np.float64), mujoco.mjtState.mjSTATE_INTEGRATION
    )
    u.np_random.bit_generator.state = meta["np_random"]
    tl = _find_wrapper(env, gym.wrappers.TimeLimit)
    if tl is not None and meta.get("elapsed_steps") is not None:
        tl._elapsed_steps = meta["elapsed_steps"]
    return True


# --------------------------------------------------------------------------------------------
# maxentdp check-env
# --------------------------------------------------------------------------------------------


def check_env(env_id: str, steps: int = 200) -> list[tuple[str, bool, str]]:
    """Validate an environment before a long run: [(check, passed, message)], stopping at the first
    failure that makes later checks meaningless.

    After the spaces maxentdp needs (a flat Box of observations, a bounded flat Box of actions), Gymnasium's
    own checker runs (what it finds fails the check too, so the two never disagree), then this project's
    checks with their fixes: the reset/step API on a rollout of random actions, observations of the
    declared shape and dtype, finite observations and rewards, and reproducibility from reset(seed=...).
    ``passed`` is None for a warning."""
    out: list[tuple[str, bool, str]] = []

    def fail(name, msg):
        out.append((name, False, msg))
        return out

    try:
        env = make_env(env_id)
    except EnvError as e:
        return fail("spaces", str(e))
    out.append(
        ("spaces", True, f"observation {env.observation_space}, action {env.action_space} (rescaled to [-1, 1])")
    )
    wide = wide_action_bounds(env)
    if wide:
        out.append(("action bounds", None, wide))
    out.append(gymnasium_check(env_id))
    obs_space = env.observation_space

    def rollout(seed):
        r = env.reset(seed=seed)
        if not (isinstance(r, tuple) and len(r) == 2 and isinstance(r[1], dict)):
            raise _Bad(
                "reset",
                f"reset() returned {type(r).__name__} of length {len(r) if isinstance(r, tuple) else '-'};"
                " Gymnasium >= 0.26 envs return (observation, info dict). Update the env's reset().",
            )
        obs_list = [r[0]]
        rng = np.random.default_rng(seed)
        for _ in range(steps):
            s = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
            if not (isinstance(s, tuple) and len(s) == 5):
                raise _Bad(
                    "step",
                    f"step() returned a tuple of length {len(s) if isinstance(s, tuple) else '-'}; "
                    "Gymnasium envs return (obs, reward, terminated, truncated, info). Split the old "
                    "`done` into `terminated` (a true end) and `truncated` (a time limit).",
                )
            o, rew, term, trunc, _ = s
            if not np.isscalar(rew) and np.asarray(rew).shape != ():
                raise _Bad("step", f"the reward is not a scalar (shape {np.asarray(rew).shape}).")
            if not math.isfinite(float(rew)):
                raise _Bad("finite", f"step() returned a non-finite reward {rew} at step {len(obs_list)}.")
            obs_list.append(o)
            if term or trunc:
                obs_list.append(env.reset()[0])
        return obs_list

    try:
        a = rollout(0)
        out.append(("reset/step API", True, "reset() -> (obs, info); step() -> 5-tuple; scalar finite rewards"))
        for i, o in enumerate(a):
            o = np.asarray(o)
            if o.shape != obs_space.shape:
                return fail(
                    "observations",
                    f"observation {i} has shape {o.shape}, but the observation space "
                    f"declares {obs_space.shape}. Make them agree.",
                )
            if not np.can_cast(o.dtype, np.float32, casting="same_kind"):
                return fail(
                    "observations",
                    f"observation {i} has dtype {o.dtype}; a float Box needs floating "
                    "observations. Cast them in the env.",
                )
            if o.dtype != obs_space.dtype:
                return fail(
                    "observations",
                    f"observation {i} has dtype {o.dtype}, but the space declares "
                    f"{obs_space.dtype}. Return observations of the declared dtype.",
                )
            if not np.all(np.isfinite(o)):
                return fail(
                    "finite", f"observation {i} contains NaN or inf: {o}. Fix the env's dynamics or clip its outputs."
                )
        out.append(
            (
                "observations",
                True,
                f"{len(a)} observations of shape {obs_space.shape}, dtype {obs_space.dtype}, all finite",
            )
        )
        b = rollout(0)
        same = len(a) == len(b) and all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(a, b))
        if not same:
            return fail(
                "seeding",
                "two rollouts after reset(seed=0) with the same actions differ; the env does "
                "not seed its randomness from reset(seed=...) (use self.np_random after "
                "super().reset(seed=seed)). Runs would not be reproducible.",
            )
        out.append(("seeding", True, "reset(seed=0) + the same actions reproduces the rollout exactly"))
    except _Bad as e:
        return fail(e.check, e.msg)
    except Exception as e:
        return fail("reset/step API", f"the env raised {type(e).__name__}: {e}")
    finally:
        env.close()
    if supports_state(env):
        out.append(("resume", True, "MuJoCo env: mid-episode state is checkpointed (bit-exact resume)"))
    else:
        out.append(("resume", True, "not a MuJoCo env: a resumed run starts a new episode (warning only)"))
    return out


_ANSI = re.compile(r"\x1b\[[0-9;]*m")
#: Gymnasium's advice that maxentdp follows anyway (it rescales every action space to [-1, 1]).
_MOOT = ("we recommend using a symmetric and normalized space",)


def gymnasium_check(env_id: str) -> tuple[str, bool, str]:
    """Gymnasium's own API checker (``gymnasium.utils.env_checker.check_env``) on a fresh, unwrapped
    instance: failed when it raises, passed (with its warnings, if any) otherwise."""
    from gymnasium.utils.env_checker import check_env as gym_check_env

    name = "gymnasium check_env"
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            env = gym.make(env_id, disable_env_checker=True)
    except Exception as e:  # make_env has just created it; report rather than crash
        return name, False, f"could not create a second instance ({type(e).__name__}: {e})"
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            gym_check_env(env.unwrapped, skip_render_check=True)
    except Exception as e:
        msg = _ANSI.sub("", str(e)).strip() or type(e).__name__
        return name, False, f"Gymnasium's checker failed: {type(e).__name__}: {msg}"
    finally:
        try:
            env.close()
        except Exception:
            pass
    notes = []
    for w in caught:
        text = _ANSI.sub("", str(w.message)).strip().removeprefix("WARN: ")
        if text not in notes and not any(m in text for m in _MOOT):
            notes.append(text)
    return name, True, "passed" + (f" with warnings: {' | '.join(notes)}" if notes else "")


class _Bad(Exception):
    def __init__(self, check, msg):
        self.check, self.msg = check, msg


# --------------------------------------------------------------------------------------------
# Calling a user environment from a run
# --------------------------------------------------------------------------------------------


class EnvRaised(Exception):
    """A user environment raised inside ``reset`` or ``step`` (wrapped so the loop can checkpoint first), or
    (``returned`` set) returned what the run cannot store, e.g. an observation of another shape."""

    def __init__(self, call: str, error: BaseException | None, returned: str | None = None):
        self.call, self.error, self.returned = call, error, returned
        super().__init__(f"{call}: {returned}" if returned else f"{call}: {type(error).__name__}: {error}")


def obs_problem(obs, space) -> str | None:
    """Why ``obs`` cannot be stored as an observation of the flat Box ``space`` (None when it can)."""
    try:
        a = np.asarray(obs, np.float32)
    except (TypeError, ValueError):
        return (
            f"an observation of type {type(obs).__name__} that is not an array of numbers, where its "
            f"observation_space promises shape {tuple(space.shape)} and dtype {space.dtype}"
        )
    if a.shape == tuple(space.shape):
        return None
    return (
        f"an observation of shape {tuple(np.shape(obs))} and dtype {np.asarray(obs).dtype}, where its "
        f"observation_space (and every observation before) has shape {tuple(space.shape)} and dtype {space.dtype}"
    )


def checked_obs(env, obs, call: str) -> np.ndarray:
    """``obs`` as float32, or :class:`EnvRaised` (``returned``) when its shape is not the environment's."""
    problem = obs_problem(obs, env.observation_space)
    if problem is not None:
        raise EnvRaised(call, None, returned=problem)
    return np.asarray(obs, np.float32)


def env_call(env, call: str, *args, **kw):
    """``env.reset`` or ``env.step``; whatever a user environment raises comes back as :class:`EnvRaised`."""
    try:
        return getattr(env, call)(*args, **kw)
    except Exception as e:
        raise EnvRaised(call, e) from e

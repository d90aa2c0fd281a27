"""Environment creation, validation and state capture (for bit-exact resume)."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np

from .errors import EnvError


def make_env(env_id: str) -> gym.Env:
    """``gymnasium.make`` + rescaling of the action space to [-1, 1]^d, with clear errors."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            env = gym.make(env_id)
    except gym.error.Error as e:  # NameNotFound, VersionNotFound, NamespaceNotFound, ...
        raise EnvError(
            f"Unknown environment id {env_id!r} ({e}). Check the spelling and version (the MuJoCo tasks are "
            "e.g. HalfCheetah-v5, Hopper-v5); `python -c \"import gymnasium; gymnasium.pprint_registry()\"` lists "
            "the registered ids, and a custom environment must be registered before it is used.") from None
    except Exception as e:  # a dependency missing, a broken constructor
        raise EnvError(f"Could not create environment {env_id!r}: {type(e).__name__}: {e}. Install what it needs "
                       "(MuJoCo tasks need `pip install gymnasium[mujoco]`).") from None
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
            "over continuous actions and needs a gymnasium.spaces.Box. Use an environment with continuous actions.")
    if len(a.shape) != 1 or not (np.all(np.isfinite(a.low)) and np.all(np.isfinite(a.high))):
        env.close()
        raise EnvError(
            f"Environment {env_id!r} has an action space {a} that is not a flat Box with finite bounds; actions "
            "are rescaled to [-1, 1], which needs finite low/high. Wrap the environment to bound and flatten them.")
    if not isinstance(o, gym.spaces.Box) or len(o.shape) != 1:
        env.close()
        raise EnvError(
            f"Environment {env_id!r} has the observation space {o}; maxentdp needs a flat (1-D) Box. Wrap it, "
            "e.g. with gymnasium.wrappers.FlattenObservation, and register the wrapped environment.")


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
    meta = {"np_random": u.np_random.bit_generator.state,
            "elapsed_steps": None if tl is None else int(tl._elapsed_steps)}
    return meta, {"env/mj_state": buf}


def set_state(env, meta: dict, arrays: dict) -> bool:
    """Restore what :func:`get_state` captured; the env must have been reset once. False if unsupported."""
    mujoco, u = _mujoco(env)
    if mujoco is None or "env/mj_state" not in arrays:
        return False
    mujoco.mj_setState(u.model, u.data, np.asarray(arrays["env/mj_state"], np.float64),
                       mujoco.mjtState.mjSTATE_INTEGRATION)
    u.np_random.bit_generator.state = meta["np_random"]
    tl = _find_wrapper(env, gym.wrappers.TimeLimit)
    if tl is not None and meta.get("elapsed_steps") is not None:
        tl._elapsed_steps = meta["elapsed_steps"]
    return True

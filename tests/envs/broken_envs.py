"""Deliberately unsuitable environments for the bad-input tests (used as ``broken_envs:Name-v0``)."""

import gymnasium as gym
import numpy as np


class _Base(gym.Env):
    def __init__(self, obs_space, act_space):
        self.observation_space, self.action_space = obs_space, act_space

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


class ImageObs(_Base):
    def __init__(self):
        super().__init__(gym.spaces.Box(0, 255, (8, 8, 3), np.uint8), gym.spaces.Box(-1, 1, (2,), np.float32))


class UnboundedAction(_Base):
    def __init__(self):
        super().__init__(gym.spaces.Box(-1, 1, (3,), np.float32), gym.spaces.Box(-np.inf, np.inf, (2,), np.float32))


class Truncating(_Base):
    """Terminates at step 7 of an episode when the first action is positive, else truncates at step 5."""

    def __init__(self):
        super().__init__(gym.spaces.Box(-10, 10, (3,), np.float32), gym.spaces.Box(-2, 2, (1,), np.float32))
        self.t = 0
        self.first = 0.0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(3, np.float32), {}

    def step(self, action):
        if self.t == 0:
            self.first = float(action[0])
        self.t += 1
        obs = np.full(3, self.t, np.float32)
        term = self.first > 0 and self.t == 7
        trunc = self.first <= 0 and self.t == 5
        return obs, 1.0, term, trunc, {}


gym.register("ImageObs-v0", entry_point=ImageObs)
gym.register("UnboundedAction-v0", entry_point=UnboundedAction)
gym.register("Truncating-v0", entry_point=Truncating)


class _Good(gym.Env):
    """A well-behaved reference env; the broken ones below each change one thing."""

    observation_space = gym.spaces.Box(-10, 10, (3,), np.float32)
    action_space = gym.spaces.Box(-1, 1, (2,), np.float32)

    def __init__(self):
        self.t = 0
        self.x = np.zeros(3, np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        self.x = self.np_random.uniform(-1, 1, 3).astype(np.float32)
        return self.x.copy(), {}

    def step(self, action):
        self.t += 1
        self.x = np.clip(self.x + 0.1 * np.r_[action, 0.0].astype(np.float32), -10, 10).astype(np.float32)
        return self.x.copy(), float(-np.sum(self.x ** 2)), False, self.t >= 50, {}


class Good(_Good):
    pass


class ResetNoInfo(_Good):
    def reset(self, *, seed=None, options=None):
        return super().reset(seed=seed)[0]


class OldStepApi(_Good):
    def step(self, action):
        o, r, term, trunc, info = super().step(action)
        return o, r, term or trunc, info


class Unseeded(_Good):
    def reset(self, *, seed=None, options=None):
        super().reset(seed=None)
        self.x = np.random.uniform(-1, 1, 3).astype(np.float32)
        return self.x.copy(), {}


class WrongShape(_Good):
    def step(self, action):
        o, r, term, trunc, info = super().step(action)
        return np.r_[o, 0.0].astype(np.float32), r, term, trunc, info


class WrongDtype(_Good):
    def reset(self, *, seed=None, options=None):
        o, info = super().reset(seed=seed)
        return o.astype(np.int64), info


class NaNObs(_Good):
    def step(self, action):
        o, r, term, trunc, info = super().step(action)
        if self.t == 3:
            o = o.copy()
            o[1] = np.nan
        return o, r, term, trunc, info


class _RewardFault(_Good):
    """Replaces the reward from the ``FROM``-th step of this instance on (the third episode)."""

    FROM = 130

    def __init__(self):
        super().__init__()
        self.calls = 0

    def fault(self, r):
        raise NotImplementedError

    def step(self, action):
        o, r, term, trunc, info = super().step(action)
        self.calls += 1
        return o, (self.fault(r) if self.calls >= self.FROM else r), term, trunc, info


class NaNReward(_RewardFault):
    """A NaN reward at the 130th step."""

    def fault(self, r):
        return float("nan") if self.calls == self.FROM else r


class HugeReward(_RewardFault):
    """Finite but enormous rewards from the 130th step on: the critic loss overflows to inf."""

    def fault(self, r):
        return 3e38


class Crashing(_Good):
    """Raises (a bug in the environment, not a configuration error) after 60 steps in all."""

    total = 0

    def step(self, action):
        self.total += 1
        if self.total > 60:
            raise RuntimeError("simulated crash inside the environment")
        return super().step(action)


for _cls in (Good, Crashing, ResetNoInfo, OldStepApi, Unseeded, WrongShape, WrongDtype, NaNObs, NaNReward, HugeReward):
    gym.register(f"{_cls.__name__}-v0", entry_point=_cls, max_episode_steps=None)


class RaisingReset(_Good):
    """Raises in reset() at the end of its first episode (step 50); its first reset works."""

    def __init__(self):
        super().__init__()
        self.resets = 0

    def reset(self, *, seed=None, options=None):
        self.resets += 1
        if self.resets > 1:
            raise ValueError("simulated failure in reset")
        return super().reset(seed=seed)


class BrokenReset(_Good):
    """Raises in its very first reset()."""

    def reset(self, *, seed=None, options=None):
        raise OSError("simulated: cannot connect to the simulator")


class WideAction(_Good):
    """Action bounds of +-1e10: accepted, but check-env warns."""

    action_space = gym.spaces.Box(-1e10, 1e10, (2,), np.float32)

    def step(self, action):
        return super().step(np.clip(action, -1, 1))


for _cls in (RaisingReset, BrokenReset, WideAction):
    gym.register(f"{_cls.__name__}-v0", entry_point=_cls, max_episode_steps=None)


class ShapeShift(_Good):
    """From its 121st step in all, observations have shape (4,) instead of the (3,) of its space."""

    total = 0

    def step(self, action):
        self.total += 1
        o, r, term, trunc, info = super().step(action)
        return (np.r_[o, 0.0].astype(np.float64) if self.total > 120 else o), r, term, trunc, info


gym.register("ShapeShift-v0", entry_point=ShapeShift, max_episode_steps=None)


class WrongShapeReset(_Good):
    """Its very first reset() returns shape (4,) against its (3,) space."""

    def reset(self, *, seed=None, options=None):
        o, info = super().reset(seed=seed)
        return np.r_[o, 0.0].astype(np.float32), info


gym.register("WrongShapeReset-v0", entry_point=WrongShapeReset, max_episode_steps=None)

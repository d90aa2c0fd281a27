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

"""The 2-D multi-goal task of soft Q-learning (Haarnoja et al. 2017, §6.1 and Fig. 3), as a Gymnasium env.

A point mass starts near the origin and moves by its action (a velocity); four goals lie at (±5, 0) and
(0, ±5). The reward penalises the action's squared norm and the squared distance to the *nearest* goal, so
the four goals are equally good and an optimal maximum-entropy policy heads for each of them across
episodes. It is the standard picture of a multimodal policy (docs/multigoal.md).

The definition follows the authors' code exactly: ``MultiGoalEnv`` and ``PointDynamics`` of
``softqlearning/environments/multigoal.py`` in github.com/haarnoja/softqlearning (the same file is
``softlearning/environments/gym/multi_goal.py`` in github.com/rail-berkeley/softlearning), and the horizon
(``max_path_length=30``) of its ``examples/multigoal_sql.py``. With the state ``s`` (the position), an action
``a`` and ``G`` the goals, one step is

    a  <- clip(a, -vel_bound, vel_bound)
    s' =  clip(s + a + dynamics_sigma * n, xlim x ylim),      n ~ N(0, I)
    r  = -actuation_cost_coeff * |a|^2 - distance_cost_coeff * min_g |s' - g|^2
         + goal_reward * [min_g |s' - g| < goal_threshold]

and the episode terminates when ``min_g |s' - g| < goal_threshold``; the initial state is
``clip(init_sigma * n, xlim x ylim)``. Only the randomness is Gymnasium's (``reset(seed=...)`` seeds
``self.np_random``) where the original used NumPy's global generator. The info dict of each step holds the
position (``pos``) and the index into ``goal_positions`` of the goal reached (``goal``, -1 for none).

``maxentdp`` registers it as ``maxentdp/MultiGoal-v0`` with the 30-step time limit when it is imported:
``gymnasium.make("maxentdp/MultiGoal-v0", goal_reward=..., max_episode_steps=...)`` changes any parameter.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

ENV_ID = "maxentdp/MultiGoal-v0"
#: Steps per episode: ``max_path_length`` of the authors' ``examples/multigoal_sql.py``.
HORIZON = 30
#: The goals of the original, in its order.
GOALS = ((5.0, 0.0), (-5.0, 0.0), (0.0, 5.0), (0.0, -5.0))
#: The three states at which the authors' plotter (``QFPolicyPlotter``) shows the policy's actions.
PLOT_STATES = ((0.0, 0.0), (-2.5, 0.0), (2.5, 2.5))


class MultiGoalEnv(gym.Env):
    """Move a 2-D point mass to one of the goals (Haarnoja et al. 2017); see the module's docstring.

    The first four parameters keep the names and defaults of the original constructor; the others are the
    constants of its body, made arguments.
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        goal_reward: float = 10.0,
        actuation_cost_coeff: float = 30.0,
        distance_cost_coeff: float = 1.0,
        init_sigma: float = 0.1,
        goal_positions=GOALS,
        goal_threshold: float = 1.0,
        xlim=(-7.0, 7.0),
        ylim=(-7.0, 7.0),
        vel_bound: float = 1.0,
        dynamics_sigma: float = 0.0,
    ):
        goals = np.asarray(goal_positions, dtype=np.float64)
        if goals.ndim != 2 or goals.shape[1] != 2 or len(goals) < 1:
            raise ValueError(f"goal_positions must be a list of (x, y) pairs, got {goal_positions!r}.")
        if not (xlim[0] < xlim[1] and ylim[0] < ylim[1]):
            raise ValueError(f"xlim and ylim must be (low, high) with low < high, got {xlim!r} and {ylim!r}.")
        if not vel_bound > 0:
            raise ValueError(f"vel_bound must be positive, got {vel_bound!r}.")
        if init_sigma < 0 or dynamics_sigma < 0 or goal_threshold < 0:
            raise ValueError("init_sigma, dynamics_sigma and goal_threshold must be non-negative.")
        self.goal_positions = goals
        self.goal_reward = float(goal_reward)
        self.actuation_cost_coeff = float(actuation_cost_coeff)
        self.distance_cost_coeff = float(distance_cost_coeff)
        self.init_sigma = float(init_sigma)
        self.goal_threshold = float(goal_threshold)
        self.xlim, self.ylim = (float(xlim[0]), float(xlim[1])), (float(ylim[0]), float(ylim[1]))
        self.vel_bound = float(vel_bound)
        self.dynamics_sigma = float(dynamics_sigma)
        self._low = np.array([self.xlim[0], self.ylim[0]])
        self._high = np.array([self.xlim[1], self.ylim[1]])
        self.observation_space = gym.spaces.Box(self._low.astype(np.float32), self._high.astype(np.float32))
        self.action_space = gym.spaces.Box(-self.vel_bound, self.vel_bound, shape=(2,), dtype=np.float32)
        self._pos = np.zeros(2)

    # -- the task's functions, also used by the figure ------------------------------------------------
    def goal_distances(self, pos) -> np.ndarray:
        """|pos - g| for every goal g: (..., 2) -> (..., n_goals)."""
        pos = np.asarray(pos, dtype=np.float64)
        return np.linalg.norm(pos[..., None, :] - self.goal_positions, axis=-1)

    def reached_goal(self, pos) -> np.ndarray:
        """The index of the goal within ``goal_threshold`` of ``pos`` (the nearest one), -1 for none."""
        d = self.goal_distances(pos)
        return np.where(d.min(axis=-1) < self.goal_threshold, d.argmin(axis=-1), -1)

    def compute_reward(self, pos, action) -> np.ndarray:
        """The original's ``compute_reward`` (without the goal bonus): -c_a |a|^2 - c_d min_g |pos - g|^2."""
        action = np.asarray(action, dtype=np.float64)
        dist2 = np.min(np.sum((np.asarray(pos, np.float64)[..., None, :] - self.goal_positions) ** 2, -1), -1)
        return -self.actuation_cost_coeff * np.sum(action**2, axis=-1) - self.distance_cost_coeff * dist2

    # -- the Gymnasium API -----------------------------------------------------------------------------
    def _obs(self) -> np.ndarray:
        return self._pos.astype(np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._pos = np.clip(self.init_sigma * self.np_random.normal(size=2), self._low, self._high)
        return self._obs(), {"pos": self._obs(), "goal": -1}

    def step(self, action):
        a = np.clip(np.asarray(action, dtype=np.float64).ravel(), -self.vel_bound, self.vel_bound)
        if a.shape != (2,):
            raise ValueError(f"MultiGoalEnv takes an action of 2 numbers, got shape {np.shape(action)}.")
        pos = self._pos + a
        if self.dynamics_sigma > 0:
            pos = pos + self.dynamics_sigma * self.np_random.normal(size=2)
        self._pos = np.clip(pos, self._low, self._high)
        goal = int(self.reached_goal(self._pos))
        reward = float(self.compute_reward(self._pos, a)) + (self.goal_reward if goal >= 0 else 0.0)
        return self._obs(), reward, goal >= 0, False, {"pos": self._obs(), "goal": goal}


def goal_label(goal) -> str:
    """A goal's name in records: ``(5, 0) -> "5:0"``."""
    return f"{float(goal[0]):g}:{float(goal[1]):g}"


def register() -> None:
    """Register ``maxentdp/MultiGoal-v0`` with Gymnasium (once; ``import maxentdp`` calls it)."""
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="maxentdp.multigoal:MultiGoalEnv", max_episode_steps=HORIZON)

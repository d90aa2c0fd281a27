"""Host-side ring replay buffer in numpy (the replay lives on the host, the networks on the device)."""

from __future__ import annotations

import numpy as np

FIELDS = ("obs", "action", "reward", "next_obs", "terminated")


def predicted_nbytes(capacity: int, obs_dim: int, act_dim: int) -> int:
    """Bytes the buffer allocates: float32 obs, next_obs, action, reward, terminated."""
    return 4 * capacity * (2 * obs_dim + act_dim + 2)


class ReplayBuffer:
    def __init__(self, capacity: int, obs_dim: int, act_dim: int):
        self.capacity, self.obs_dim, self.act_dim = int(capacity), int(obs_dim), int(act_dim)
        self.data = {
            "obs": np.zeros((capacity, obs_dim), np.float32),
            "action": np.zeros((capacity, act_dim), np.float32),
            "reward": np.zeros((capacity,), np.float32),
            "next_obs": np.zeros((capacity, obs_dim), np.float32),
            "terminated": np.zeros((capacity,), np.float32),
        }
        self.ptr = 0
        self.size = 0

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in self.data.values())

    def add(self, obs, action, reward, next_obs, terminated) -> None:
        i = self.ptr
        d = self.data
        d["obs"][i] = obs
        d["action"][i] = action
        d["reward"][i] = reward
        d["next_obs"][i] = next_obs
        d["terminated"][i] = float(terminated)
        self.ptr = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, rng: np.random.Generator, batch_size: int) -> dict:
        idx = rng.integers(0, self.size, size=batch_size)
        return {k: v[idx] for k, v in self.data.items()}

    # --- checkpointing ------------------------------------------------------------------------
    def state_arrays(self) -> dict:
        """The filled part, oldest first, so that a buffer of any capacity can be rebuilt."""
        order = np.arange(self.size) if self.size < self.capacity else (np.arange(self.size) + self.ptr) % self.capacity
        return {f"replay/{k}": v[order] for k, v in self.data.items()}

    def load_state_arrays(self, arrays: dict) -> None:
        n = arrays["replay/reward"].shape[0]
        if n > self.capacity:
            raise ValueError(f"checkpointed replay holds {n} transitions, more than the capacity {self.capacity}")
        for k in FIELDS:
            self.data[k][:n] = arrays[f"replay/{k}"]
        self.size = n
        self.ptr = n % self.capacity

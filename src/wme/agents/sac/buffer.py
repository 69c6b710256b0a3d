"""A host-side (numpy) replay buffer that never wraps: row n is the n-th environment step.

Keeping every row in order makes the buffer itself a D4RL-layout dataset: the prefix
up to a checkpoint is exactly D4RL's "medium-replay" data (experiments.md [E2]).
"""

from __future__ import annotations

import numpy as np

FIELDS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")


class ReplayBuffer:
    """Arrays with ``capacity`` rows; ``size`` rows filled. Shapes (N, S), (N, A), (N,)."""

    def __init__(self, obs_dim: int, action_dim: int, capacity: int):
        self.capacity = int(capacity)
        self.size = 0
        self.observations = np.zeros((capacity, obs_dim), np.float32)
        self.actions = np.zeros((capacity, action_dim), np.float32)
        self.rewards = np.zeros(capacity, np.float32)
        self.next_observations = np.zeros((capacity, obs_dim), np.float32)
        self.terminals = np.zeros(capacity, bool)
        self.timeouts = np.zeros(capacity, bool)

    def add(self, obs, action, reward, next_obs, terminal: bool, timeout: bool) -> None:
        if self.size >= self.capacity:
            raise RuntimeError(f"replay buffer is full ({self.capacity} rows); raise the capacity")
        n = self.size
        self.observations[n] = obs
        self.actions[n] = action
        self.rewards[n] = reward
        self.next_observations[n] = next_obs
        self.terminals[n] = terminal
        self.timeouts[n] = timeout
        self.size += 1

    def mark_cut(self) -> None:
        """Mark the last row as a time-out (an episode cut by a resume or the budget)."""
        if self.size and not self.terminals[self.size - 1]:
            self.timeouts[self.size - 1] = True

    def sample_batches(self, rng: np.random.Generator, num_batches: int, batch_size: int) -> dict:
        """Uniform minibatches with replacement: dict of arrays (K, B, ...); dones = terminals."""
        idx = rng.integers(0, self.size, size=(num_batches, batch_size))
        return {
            "observations": self.observations[idx],
            "actions": self.actions[idx],
            "rewards": self.rewards[idx],
            "next_observations": self.next_observations[idx],
            "dones": self.terminals[idx].astype(np.float32),
        }

    def arrays(self, end: int | None = None) -> dict:
        end = self.size if end is None else min(int(end), self.size)
        return {f: getattr(self, f)[:end] for f in FIELDS}

    def save(self, path: str) -> None:
        np.savez(path, size=self.size, capacity=self.capacity, **self.arrays())

    @classmethod
    def load(cls, path: str, capacity: int | None = None) -> "ReplayBuffer":
        with np.load(path) as z:
            size = int(z["size"])
            cap = max(int(capacity or z["capacity"]), size)
            buf = cls(z["observations"].shape[1], z["actions"].shape[1], cap)
            for f in FIELDS:
                getattr(buf, f)[:size] = z[f]
            buf.size = size
        return buf

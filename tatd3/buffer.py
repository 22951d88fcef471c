"""A preallocated FIFO replay buffer with uniform sampling from a seeded generator."""

from __future__ import annotations

import numpy as np
import torch

from tatd3.agent import Batch

FIELDS = ("obs", "action", "reward", "next_obs", "terminated")
CPU = torch.device("cpu")


class ReplayBuffer:
    """Fixed-capacity ring buffer of transitions, stored as float32 numpy arrays."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, seed: int) -> None:
        self.capacity = capacity
        self.obs = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.action = np.zeros((capacity, act_dim), dtype=np.float32)
        self.reward = np.zeros(capacity, dtype=np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.terminated = np.zeros(capacity, dtype=np.float32)
        self.rng = np.random.default_rng(seed)
        self.size = 0
        self.pos = 0
        self._batch_size = 0

    def __len__(self) -> int:
        return self.size

    def add(self, obs, action, reward: float, next_obs, terminated: bool) -> None:
        """Store one transition, overwriting the oldest once full."""
        i = self.pos
        self.obs[i] = obs
        self.action[i] = action
        self.reward[i] = reward
        self.next_obs[i] = next_obs
        self.terminated[i] = float(terminated)
        self.pos = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def _ensure_out(self, batch_size: int, device: torch.device) -> None:
        # Gather into preallocated arrays that the returned tensors share memory with.
        if self._batch_size == batch_size and self._device == device:
            return
        self._out = {
            name: np.empty((batch_size, *getattr(self, name).shape[1:]), np.float32)
            for name in FIELDS
        }
        self._tensors = {name: torch.from_numpy(arr) for name, arr in self._out.items()}
        self._batch_size, self._device = batch_size, device

    def sample(self, batch_size: int, device: torch.device = CPU) -> Batch:
        """Uniformly sample ``batch_size`` transitions (with replacement).

        On the CPU the returned tensors reuse one set of arrays: they are valid until the
        next call.
        """
        assert self.size > 0, "sampling from an empty buffer"
        idx = self.rng.integers(0, self.size, size=batch_size)
        self._ensure_out(batch_size, device)
        for name in FIELDS:
            np.take(getattr(self, name), idx, axis=0, out=self._out[name])
        tensors = self._tensors
        if device.type != "cpu":
            tensors = {k: v.to(device, non_blocking=True) for k, v in tensors.items()}
        return Batch(**tensors)

    def sample_into(self, batch_size: int, out: dict[str, np.ndarray], row: int) -> None:
        """Draw ``batch_size`` indices as :meth:`sample` does (same generator, same draws)
        and gather them into ``out[name][row, :batch_size]`` (a population's batch)."""
        assert self.size > 0, "sampling from an empty buffer"
        idx = self.rng.integers(0, self.size, size=batch_size)
        for name in FIELDS:
            np.take(getattr(self, name), idx, axis=0, out=out[name][row, :batch_size])

    def state_dict(self) -> dict:
        """Filled part of the buffer, the write position and the sampler's RNG state."""
        n = self.size
        return {
            **{name: torch.from_numpy(getattr(self, name)[:n].copy()) for name in FIELDS},
            "size": n,
            "pos": self.pos,
            "capacity": self.capacity,
            "rng": self.rng.bit_generator.state,
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore what :meth:`state_dict` saved.

        A different capacity (a resume that extended or cut the budget) keeps the newest
        transitions in the order they were added; an unchanged one restores exactly.
        """
        n, pos = int(state["size"]), int(state["pos"])
        self.rng.bit_generator.state = state["rng"]
        if int(state["capacity"]) == self.capacity:
            for name in FIELDS:
                getattr(self, name)[:n] = state[name].numpy()
            self.size, self.pos = n, pos
            return
        wrapped = n == int(state["capacity"]) and pos != 0
        order = np.r_[pos:n, 0:pos] if wrapped else np.arange(n)
        keep = order[-self.capacity :]
        for name in FIELDS:
            getattr(self, name)[: len(keep)] = state[name].numpy()[keep]
        self.size = len(keep)
        self.pos = self.size % self.capacity

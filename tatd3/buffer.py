"""A preallocated FIFO replay buffer with uniform sampling from a seeded generator, the
minibatch it samples, and a population's minibatches grouped by batch size."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

FIELDS = ("obs", "action", "reward", "next_obs", "terminated")
# What the buffer stores: the batch's fields, and whether each transition ended its episode
# (a termination or a time limit), which n-step returns stop at.
STORED = (*FIELDS, "ended")
CPU = torch.device("cpu")


@dataclass
class Batch:
    """A sampled minibatch; ``terminated`` is 1 only for a real termination, not a time limit."""

    obs: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    next_obs: torch.Tensor
    terminated: torch.Tensor
    discount: torch.Tensor | None = None
    """With n-step returns: gamma^k for each row's k steps (``reward`` is then the k steps'
    discounted sum, ``next_obs`` the state after them); None: one step, gamma."""


@dataclass
class MemberGroup:
    """Some members of a population (indices, increasing) and their minibatch, shaped
    ``(len(members), b, ...)``: member ``members[i]``'s rows are row ``i``."""

    members: list[int]
    batch: Batch


class ReplayBuffer:
    """Fixed-capacity ring buffer of transitions, stored as float32 numpy arrays."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, seed: int) -> None:
        self.capacity = capacity
        self.obs = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.action = np.zeros((capacity, act_dim), dtype=np.float32)
        self.reward = np.zeros(capacity, dtype=np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.terminated = np.zeros(capacity, dtype=np.float32)
        self.ended = np.zeros(capacity, dtype=np.float32)
        self.n_step, self.gamma = 1, 0.99  # the returns a sample gives (set_returns)
        self.rng = np.random.default_rng(seed)
        self.size = 0
        self.pos = 0
        self._batch_size = 0

    def __len__(self) -> int:
        return self.size

    def add(self, obs, action, reward: float, next_obs, terminated: bool, ended=None) -> None:
        """Store one transition, overwriting the oldest once full; ``ended``: it ended its
        episode (default: ``terminated``; a time limit ends one too)."""
        i = self.pos
        self.obs[i] = obs
        self.action[i] = action
        self.reward[i] = reward
        self.next_obs[i] = next_obs
        self.terminated[i] = float(terminated)
        self.ended[i] = float(terminated if ended is None else ended)
        self.pos = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def last(self, n: int) -> dict[str, np.ndarray]:
        """The newest ``n`` transitions (at most what it holds), oldest first, by field."""
        n = min(n, self.size)
        idx = (self.pos - n + np.arange(n)) % self.capacity
        return {name: getattr(self, name)[idx] for name in FIELDS}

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
        assert self.n_step == 1, "n-step samples come through sample_into (PopulationBatch)"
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
        if self.n_step > 1:
            self._n_step_into(idx, out, row)
            return
        for name in FIELDS:
            np.take(getattr(self, name), idx, axis=0, out=out[name][row, :batch_size])
        if "discount" in out:  # a population where another member uses n-step returns
            out["discount"][row, :batch_size] = self.gamma

    def set_returns(self, n_step: int, gamma: float) -> None:
        """Samples give ``n_step``-step returns discounted by ``gamma`` (1: one step)."""
        self.n_step, self.gamma = int(n_step), float(gamma)

    def _n_step_into(self, idx: np.ndarray, out: dict[str, np.ndarray], row: int) -> None:
        """The n-step transitions from ``idx``: k = n steps, fewer where the episode ended
        (at a termination, or a time limit) or the buffer holds no later step yet; reward
        sum_{i<k} gamma^i r_{t+i}, next_obs and terminated those of step t+k-1, discount
        gamma^k (what a 1-step sample gives, for k = 1)."""
        b, offsets = len(idx), np.arange(self.n_step)
        rows = (idx[:, None] + offsets) % self.capacity  # (b, n)
        later = (self.pos - 1 - idx) % self.capacity  # steps stored after each one
        stop = self.ended[rows] > 0
        stop |= offsets >= later[:, None]
        stop[:, -1] = True
        k = stop.argmax(axis=1) + 1
        weights = np.where(offsets < k[:, None], self.gamma**offsets, 0.0)
        last = rows[np.arange(b), k - 1]
        o = {name: arr[row, :b] for name, arr in out.items()}
        np.take(self.obs, idx, axis=0, out=o["obs"])
        np.take(self.action, idx, axis=0, out=o["action"])
        o["reward"][:] = (self.reward[rows] * weights).sum(axis=1)
        np.take(self.next_obs, last, axis=0, out=o["next_obs"])
        np.take(self.terminated, last, axis=0, out=o["terminated"])
        o["discount"][:] = self.gamma**k

    def state_dict(self) -> dict:
        """Filled part of the buffer, the write position and the sampler's RNG state."""
        n = self.size
        return {
            **{name: torch.from_numpy(getattr(self, name)[:n].copy()) for name in STORED},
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
        # A checkpoint from before episode ends were kept: its terminations (its time limits
        # are then unknown to n-step returns).
        state = {"ended": state["terminated"], **state}
        if int(state["capacity"]) == self.capacity:
            for name in STORED:
                getattr(self, name)[:n] = state[name].numpy()
            self.size, self.pos = n, pos
            return
        wrapped = n == int(state["capacity"]) and pos != 0
        order = np.r_[pos:n, 0:pos] if wrapped else np.arange(n)
        keep = order[-self.capacity :]
        for name in STORED:
            getattr(self, name)[: len(keep)] = state[name].numpy()[keep]
        self.size = len(keep)
        self.pos = self.size % self.capacity


class PopulationBatch:
    """Preallocated minibatch arrays that members sample into, one set per batch size.

    Members sharing a batch size form one group, ``(G, b, ...)``; the agent runs each
    group's forward on its members' rows of the stacked ensemble and one backward for all,
    so member p's gradient is its own batch's, and no rows are computed for padding. Only
    members that learn this step are sampled and computed (not those still collecting
    random experience, nor finished ones). Each member draws its indices from its own
    buffer's generator, exactly as a solo run of it would.
    """

    def __init__(
        self, buffers: list[ReplayBuffer], batch_sizes: list[int], device: torch.device
    ) -> None:
        self.buffers, self.device = buffers, device
        first = buffers[0]
        self.by_size: dict[int, list[int]] = {}
        for p, b in enumerate(batch_sizes):
            self.by_size.setdefault(b, []).append(p)
        # Each row's gamma^k where any member samples n-step returns (a member of one step
        # writes its gamma there).
        names = (*FIELDS, "discount") if any(b.n_step > 1 for b in buffers) else FIELDS
        self.arrays = {
            b: {
                name: np.zeros(
                    (len(ps), b, *getattr(first, name, first.reward).shape[1:]), np.float32
                )  # fmt: skip
                for name in names
            }
            for b, ps in self.by_size.items()
        }
        self.tensors = {
            b: {name: torch.from_numpy(a) for name, a in arrays.items()}
            for b, arrays in self.arrays.items()
        }

    def sample(self, sampling: list[bool]) -> Batch | list[MemberGroup]:
        """The sampling members' minibatches: one ``(P, B, ...)`` batch when that is every
        member at one batch size, else one group per batch size."""
        groups = []
        for b, ps in self.by_size.items():
            chosen = [p for p in ps if sampling[p]]
            for row, p in enumerate(chosen):
                self.buffers[p].sample_into(b, self.arrays[b], row)
            if chosen:
                n = len(chosen)
                tensors = {k: v[:n] for k, v in self.tensors[b].items()}
                if self.device.type != "cpu":
                    tensors = {k: v.to(self.device, non_blocking=True) for k, v in tensors.items()}
                groups.append(MemberGroup(chosen, Batch(**tensors)))
        groups.sort(key=lambda g: g.members[0])
        if len(groups) == 1 and len(groups[0].members) == len(self.buffers):
            return groups[0].batch
        return groups

"""tatd3.buffer: a preallocated, seeded replay buffer that survives a checkpoint."""

from __future__ import annotations

import numpy as np
import torch

from tatd3.buffer import ReplayBuffer
from tatd3.checkpoint import load_checkpoint, save_checkpoint


def filled_buffer(n=50, capacity=100, seed=0) -> ReplayBuffer:
    buf = ReplayBuffer(capacity, 3, 2, seed)
    for i in range(n):
        buf.add(np.full(3, i), np.full(2, -i), float(i), np.full(3, i + 1), i % 7 == 0)
    return buf


def test_buffer_is_preallocated_and_wraps_around():
    buf = filled_buffer(n=130, capacity=100)
    assert buf.obs.shape == (100, 3) and len(buf) == 100 and buf.pos == 30
    assert buf.reward[29] == 129 and buf.reward[30] == 30  # oldest overwritten first


def test_buffer_sampling_is_seeded_uniform_and_consistent():
    a, b = filled_buffer(seed=3), filled_buffer(seed=3)
    sa, sb = a.sample(64), b.sample(64)
    assert torch.equal(sa.obs, sb.obs)
    # Each sampled row is one stored transition, fields kept together.
    torch.testing.assert_close(sa.next_obs[:, 0], sa.obs[:, 0] + 1)
    torch.testing.assert_close(sa.reward, sa.obs[:, 0])
    counts = np.bincount(
        np.concatenate([a.sample(256).reward.numpy().astype(int) for _ in range(200)]), minlength=50
    )
    assert counts.min() > 0.6 * counts.mean() and counts.max() < 1.4 * counts.mean()
    assert not torch.equal(
        filled_buffer(seed=4).sample(64).obs, filled_buffer(seed=3).sample(64).obs
    )


def test_buffer_round_trip_through_checkpoint(tmp_path):
    buf = filled_buffer(n=130)
    buf.sample(10)
    save_checkpoint(tmp_path / "b.pt", {"config": {}, "buffer": buf.state_dict()})
    restored = ReplayBuffer(100, 3, 2, seed=99)
    restored.load_state_dict(load_checkpoint(tmp_path / "b.pt")["buffer"])
    assert (restored.size, restored.pos) == (buf.size, buf.pos)
    np.testing.assert_array_equal(restored.obs, buf.obs)
    assert torch.equal(restored.sample(32).obs, buf.sample(32).obs)  # same RNG stream

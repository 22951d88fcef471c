"""tatd3.checkpoint: atomic writes, and damaged or foreign files as one-line errors."""

from __future__ import annotations

import pytest
import torch

from tatd3.checkpoint import load_checkpoint, save_checkpoint
from tatd3.errors import UserError


def test_checkpoint_write_is_atomic(tmp_path, monkeypatch):
    path = tmp_path / "c.pt"
    save_checkpoint(path, {"config": {}, "x": torch.ones(3)})

    def crash(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", crash)
    with pytest.raises(OSError):
        save_checkpoint(path, {"config": {}, "x": torch.zeros(3)})
    monkeypatch.undo()
    assert torch.equal(load_checkpoint(path)["x"], torch.ones(3))
    assert [p.name for p in tmp_path.iterdir()] == ["c.pt"]  # no temporary file left


def test_corrupt_truncated_or_foreign_checkpoints_are_user_errors(tmp_path):
    good = tmp_path / "good.pt"
    save_checkpoint(good, {"config": {}, "x": torch.ones(1000)})
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[:500])
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint at all")
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.ones(2)}, foreign)
    for path in (truncated, garbage, foreign, tmp_path / "missing.pt"):
        with pytest.raises(UserError, match=path.name):
            load_checkpoint(path)

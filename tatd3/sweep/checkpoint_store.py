"""A sweep's checkpoint store (``checkpoint_store=``): a folder every worker's machine can
read and write, where each trial's latest checkpoint and best policy are copied after every
checkpoint, so that a trial whose machine was lost goes on from there on another machine
(:class:`tatd3.sweep.population.TrialSlots` reads its run dir first, then the store)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from tatd3.errors import UserError


def check_checkpoint_store(store: str) -> None:
    """``checkpoint_store=``: a folder every worker can write (one mount on every machine),
    which must exist: the sweep creates nothing there before it starts."""
    if not store:
        return
    path = Path(store)
    if not path.is_dir() or not os.access(path, os.W_OK | os.X_OK):
        raise UserError(
            f"checkpoint_store={store!r} is not a folder this process can write; allowed: an "
            "existing folder that every worker can write (a mount shared by their machines)"
        )


def store_path(store: Path, study: str, number: int, seed: int, name: str) -> Path:
    """Where a checkpoint store keeps trial ``number``'s seed ``seed``'s file ``name``."""
    return store / study / f"trial_{number:04d}" / f"seed_{seed}" / name


def copy_to_store(ctx, members: list) -> None:
    """Each saved member's latest checkpoint and best policy into ``ctx.checkpoint_store``,
    each by a copy and a rename there (a reader never sees half a file)."""
    for m in members:
        # A trial member's run dir is <out>/<study>/trial_<n>/seed_<s>: the store's layout.
        folder = ctx.checkpoint_store / m.run_dir.relative_to(ctx.out_dir)
        for src in (m.paths.latest, m.paths.best):
            if not src.is_file():
                continue
            dst = folder / src.name
            dst.parent.mkdir(parents=True, exist_ok=True)
            part = dst.with_name(f".{dst.name}.{os.getpid()}.part")
            shutil.copyfile(src, part)
            os.replace(part, dst)

"""Atomic file writes, and checkpoints loaded without unpickling arbitrary objects.

What a checkpoint holds is :mod:`tatd3.run`'s business; this module only writes and reads
files safely.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

from tatd3.errors import UserError
from tatd3.masking import mask_text, mask_value

FORMAT = 1


def _atomic_write(path: Path, write) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except OSError as exc:  # a full disk: name the file it was writing
        Path(tmp).unlink(missing_ok=True)
        raise OSError(exc.errno, exc.strerror, str(path)) from exc
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_checkpoint(path: Path, state: dict) -> None:
    """Write ``state`` to a temporary file, then rename it over ``path``.

    Temporary files a killed process left behind for ``path`` are removed first.
    """
    path = Path(path)
    for stale in path.parent.glob(f".{path.name}.*.tmp"):
        stale.unlink(missing_ok=True)
    import torch  # imported here: a command refused for bad input need not load torch

    if "config" in state:  # the run's settings, with any password in a URI masked
        state = {**state, "config": mask_value(state["config"])}
    _atomic_write(Path(path), lambda f: torch.save({"format": FORMAT, **state}, f))


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` (any password in it masked) to a temporary file, fsync it, then rename
    it over ``path``."""
    _atomic_write(Path(path), lambda f: f.write(mask_text(text).encode()))


def write_json(path: Path, data: dict) -> None:
    """Atomically write ``data`` (any password in its strings masked) as indented JSON."""
    text = json.dumps(mask_value(data), indent=2)
    _atomic_write(Path(path), lambda f: f.write(text.encode() + b"\n"))


def require_file(path: Path) -> Path:
    """``path`` as a :class:`Path`; a missing checkpoint is a one-line :class:`UserError`."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"checkpoint={str(path)!r} does not exist")
    return path


def load_checkpoint(path: Path) -> dict:
    """Load a checkpoint with ``weights_only=True``; a bad file is a one-line :class:`UserError`."""
    path = require_file(path)
    import torch

    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for truncated or foreign files
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise UserError(
            f"checkpoint={str(path)!r} is corrupt or not a tatd3 checkpoint ({reason[:120]})"
        ) from None
    if not isinstance(state, dict) or state.get("format") != FORMAT or "config" not in state:
        raise UserError(f"checkpoint={str(path)!r} is not a tatd3 checkpoint (format {FORMAT})")
    return state

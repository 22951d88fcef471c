"""Where a training process's wall time goes, by phase of the training loop.

Every :class:`tatd3.trainer.Trainer` adds its phases' seconds here (a few clock reads per
step). ``TATD3_PHASES_DIR=<folder>`` makes a sweep worker write them there when it ends, as
``phases-<pid>.json``: what ``experiments/population_sweep_throughput.py`` breaks a sweep's
wall time into.
"""

from __future__ import annotations

import json
import os
import time
from collections import defaultdict
from pathlib import Path

# Phases of one loop step, in order (tatd3.trainer.Trainer.iteration), and the sweep's own.
PHASES = (
    "act",  # action selection: the policy's forward for every member
    "env",  # env stepping and storing the transitions
    "update",  # sampling minibatches and the agent's update
    "log",  # losses and rates to the tracker
    "evaluate",  # deterministic evaluation episodes
    "episodes",  # episode ends (their metrics to the tracker) and resets
    "finish",  # a member's end: final checkpoint, summary, figure, artifacts
    "checkpoint",  # periodic checkpoints
    "study",  # a population sweep's ask, tell, refill and heartbeat
)
SECONDS: dict[str, float] = defaultdict(float)
STARTED = time.perf_counter()


def add(name: str, seconds: float) -> None:
    SECONDS[name] += seconds


def dump() -> Path | None:
    """Write this process's phases to ``$TATD3_PHASES_DIR/phases-<pid>.json`` (if set)."""
    folder = os.environ.get("TATD3_PHASES_DIR")
    if not folder:
        return None
    path = Path(folder) / f"phases-{os.getpid()}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    wall = time.perf_counter() - STARTED
    path.write_text(json.dumps({"wall_s": wall, "phases": dict(SECONDS)}, indent=2) + "\n")
    return path

"""Exploration-noise and learning-rate schedules, as pure functions of the env step.

Being functions of the step (not stateful objects) keeps them exact across resume.
"""

from __future__ import annotations

import math


def exploration_noise(
    schedule: str, start: float, final: float, decay_steps: int, step: int
) -> float:
    """Behaviour-noise std at ``step``: constant, or a linear/exponential decay to ``final``."""
    if schedule == "constant":
        return start
    progress = min(step / decay_steps, 1.0)
    if schedule == "linear":
        return start + (final - start) * progress
    if schedule == "exponential":
        if start <= 0.0:
            return final * progress
        # Geometric interpolation; a final of 0 decays towards a tiny floor instead.
        final = max(final, 1e-6)
        return start * (final / start) ** progress
    raise ValueError(f"unknown noise schedule {schedule!r}")


def lr_factor(schedule: str, step: int, total_steps: int) -> float:
    """Multiplier on the base learning rate: constant 1, or linear/cosine decay to 0."""
    if schedule == "constant":
        return 1.0
    progress = min(step / total_steps, 1.0)
    if schedule == "linear":
        return 1.0 - progress
    if schedule == "cosine":
        return 0.5 * (1.0 + math.cos(math.pi * progress))
    raise ValueError(f"unknown lr schedule {schedule!r}")

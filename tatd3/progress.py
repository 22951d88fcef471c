"""Where a run stands at an evaluation: what a sweep's objective measures (no torch here,
so that ``tatd3 sweep`` checks a spec's objective before torch loads)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Progress:
    """Where a run stands at an evaluation (or at its end), for a sweep's objective: its
    agent steps and env frames, every evaluation so far and every episode's return."""

    step: int
    env_steps: int
    evals: list[dict]
    episode_returns: list[float] | None
    """None: not known (a ``summary.json`` written before they were kept)."""

    @classmethod
    def of_summary(cls, summary: dict) -> Progress:
        """A finished run's, from its ``summary.json``."""
        returns = summary.get("episode_returns")
        return cls(
            int(summary["total_steps"]), int(summary["env_steps"]), list(summary["evals"]),
            None if returns is None else list(returns),
        )  # fmt: skip

"""The seam between the training loop and a run tracker."""

from __future__ import annotations

from pathlib import Path


class RunLogger:
    """What the training loop tells a tracker. This base class records nothing."""

    run_id: str | None = None

    def log_params(self, params: dict) -> None:
        """Record the run's (flattened) configuration."""

    def log_metrics(self, metrics: dict[str, float], step: int) -> None:
        """Record scalar metrics at env step ``step``."""

    def log_artifact(self, path: Path, artifact_path: str | None = None) -> None:
        """Attach a file to the run."""

    def log_run_outputs(self, run_dir: Path, summary: dict) -> None:
        """Attach a finished run's files (summary, checkpoints, plots, video)."""

    def finish(self, status: str, error: str | None = None) -> None:
        """Close the run as FINISHED, FAILED or KILLED."""


class NullLogger(RunLogger):
    """Tracking turned off."""

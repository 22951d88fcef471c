"""The seam between the training loop and a run tracker (:func:`tatd3.tracking.make_logger`
makes one)."""

from __future__ import annotations

from pathlib import Path


class RunLogger:
    """What the training loop tells a tracker. This base class records nothing."""

    run_id: str | None = None

    def log_params(self, params: dict) -> None:
        """Record the run's (flattened) configuration."""

    def log_metrics(self, metrics: dict[str, float], step: int) -> None:
        """Record scalar metrics at env step ``step``."""

    def set_tags(self, tags: dict[str, str]) -> None:
        """Set (or overwrite) tags of the run."""

    def set_result(self, metrics: dict[str, float], tags: dict[str, str]) -> None:
        """A sweep's verdict on the run, also once it has finished: the trial's objective
        (metrics at step 0, what MLflow's runs table sorts by) and its state (tags)."""

    def resumed_from(self, step: int) -> None:
        """The run continues from its checkpoint at env step ``step`` (a resume)."""

    def log_artifact(self, path: Path, artifact_path: str | None = None) -> None:
        """Attach a file to the run."""

    def log_run_outputs(self, run_dir: Path) -> None:
        """Upload the files a finished run wrote into its run directory."""

    def sync(self) -> None:
        """Send what is queued, if the store answers. Called before a checkpoint is written, so
        that a killed run's store is not behind its checkpoint (a resume logs only what comes
        after the checkpoint: a gap would stay)."""

    def finish(self, status: str, error: str | None = None) -> None:
        """Close the run as FINISHED, FAILED or KILLED."""

    def leave(self) -> None:
        """This process does not go on with the run it opened again (a population member that
        had finished or stopped before a resume): it keeps the status and end time it had."""


class NullLogger(RunLogger):
    """Tracking turned off."""

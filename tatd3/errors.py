"""The one exception type for mistakes a user can make."""


class UserError(Exception):
    """A bad value, file or setting: the CLI prints its message as one line and exits 2."""


class StopTraining(Exception):  # noqa: N818 - a control-flow signal, not an error
    """Raised by a ``report`` callback to stop a run early (e.g. a pruned trial)."""

    status = "KILLED"


class TrialFailed(RuntimeError):  # noqa: N818 - what became of the trial
    """A run ended, but a sweep's objective cannot be measured on it: the trial FAILs with
    this message as its ``fail_reason``."""


class NonFiniteError(TrialFailed):
    """A loss or return became NaN or infinite."""


class UnreachedMeasure(TrialFailed):  # noqa: N818
    """A run ended before the point its objective is measured at (an episode its budget
    did not reach): a value taken earlier would be labelled as that point's."""

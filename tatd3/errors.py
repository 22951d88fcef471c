"""The one exception type for mistakes a user can make."""


class UserError(Exception):
    """A bad value, file or setting: the CLI prints its message as one line and exits 2."""


class StopTraining(Exception):  # noqa: N818 - a control-flow signal, not an error
    """Raised by a ``report`` callback to stop a run early (e.g. a pruned trial)."""

    status = "KILLED"


class NonFiniteError(RuntimeError):
    """A loss or return became NaN or infinite."""

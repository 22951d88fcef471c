"""What the library tells its user while it works, without printing: warnings (a server that
did not answer, a run it could not close, a trial queued again) and status lines (a run's
checkpoint line), as records of the ``tatd3`` logger.

The library only emits them. Whoever runs it decides where they go: ``tatd3``'s command line
(:func:`show_on_console`, called by :func:`tatd3.cli.main` and by each sweep worker process)
writes each as one line, status lines to stdout and the rest to stderr; a program that
imports tatd3 configures the ``tatd3`` logger as it configures any other. Unconfigured,
Python's last-resort handler still shows warnings on stderr.
"""

from __future__ import annotations

import logging
import sys

LOG = logging.getLogger("tatd3")
STATUS = logging.getLogger("tatd3.status")


def warn(message: str) -> None:
    """A line the user should see, which does not stop the work (stderr on the console)."""
    LOG.warning(message)


def status(message: str) -> None:
    """Where a run stands (stdout on the console)."""
    STATUS.info(message)


class _Console(logging.Handler):
    """One line per record, on the stream ``sys.<name>`` is when it comes (a masked console,
    a test's capture), flushed at once."""

    def __init__(self, name: str, keep) -> None:
        super().__init__(logging.INFO)
        self.stream_name = name
        self.addFilter(keep)

    def emit(self, record: logging.LogRecord) -> None:
        try:
            stream = getattr(sys, self.stream_name)
            stream.write(record.getMessage() + "\n")
            stream.flush()
        except Exception:  # a closed stream on the way out: the line is lost, not the run
            self.handleError(record)


def show_on_console() -> None:
    """Status lines to stdout, the rest to stderr, each as its message alone; once per
    process (a second call changes nothing)."""
    if any(isinstance(h, _Console) for h in LOG.handlers):
        return
    LOG.setLevel(logging.INFO)
    LOG.propagate = False  # the root logger's handlers (a user's) do not print them twice
    LOG.addHandler(_Console("stdout", lambda r: r.name == STATUS.name))
    LOG.addHandler(_Console("stderr", lambda r: r.name != STATUS.name))

"""Passwords hidden where data leaves the program, and the file a ``sqlite:///`` URI names.

Masking happens at the sinks: the console (:func:`masked_console`, installed by
``tatd3.cli.main``, each sweep worker and the publishing scripts), files (``tatd3.checkpoint``'s
writers), MLflow (:class:`MaskedClient`, what ``tatd3.tracking_store.mlflow_client``
returns), Optuna (the storage of ``tatd3.sweep.study``) and log files
(:class:`MaskingFormatter`). The one other
place is the message of an error that the notebook API (``tatd3.analysis``, the studies and
the tracking checks it calls) raises into a user's own Python session, where no sink runs.
"""

from __future__ import annotations

import contextlib
import logging
import re
import sys
from pathlib import Path

# scheme://[user]:password@host -> scheme://[user]:***@host. User-info may hold any
# character but "@" ("/" and ":" too: SQLAlchemy, psycopg and MLflow accept them in a
# password), so the user runs to the first ":" and the password from there to the first "@".
_USERINFO = re.compile(r"(?P<head>[a-zA-Z][a-zA-Z0-9+.\-]*://[^:@\s]*):(?P<pw>[^@\s]*)@")
# ?password=secret (libpq and SQLAlchemy query parameters)
_QUERY = re.compile(r"(?P<head>[?&](?:password|passwd|pwd)=)(?P<pw>[^&\s#]+)", re.IGNORECASE)


def mask_uri(uri: str | None) -> str | None:
    """``postgresql://user:secret@host/db`` -> ``postgresql://user:***@host/db``; also an
    empty user (``postgresql://:secret@host``) and ``?password=secret`` query parameters."""
    if not uri:
        return uri
    return mask_text(uri)


def mask_text(text: str) -> str:
    """Mask every ``scheme://[user]:password@`` and ``password=`` query value in free text."""
    text = _USERINFO.sub(r"\g<head>:***@", text)
    return _QUERY.sub(r"\g<head>***", text)


def mask_value(value):
    """``value`` with every string in it masked (lists, tuples and dict values, nested)."""
    if isinstance(value, str):
        return mask_text(value)
    if isinstance(value, dict):
        return {k: mask_value(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return type(value)(mask_value(v) for v in value)
    return value


def has_password(uri: str | None) -> bool:
    """Whether ``uri`` carries a password that masking would hide."""
    return bool(uri) and mask_uri(uri) != uri


def sqlite_file(uri: str) -> Path | None:
    """The database file of a ``sqlite:///<path>`` URI, as SQLAlchemy (so MLflow and Optuna)
    opens it: relative to the working directory, ``sqlite:////abs`` absolute, a ``?query``
    dropped, ``~`` not expanded. None for another backend or an in-memory database."""
    if not uri.startswith("sqlite:///"):
        return None
    path = uri[len("sqlite:///") :].split("?", 1)[0]
    return Path(path) if path and path != ":memory:" else None


# --------------------------------------------------------------------------- sinks
class MaskedStream:
    """A text stream that masks what is written to it before ``stream`` gets it."""

    def __init__(self, stream) -> None:
        self._stream = stream

    def write(self, text: str) -> int:
        self._stream.write(mask_text(text))
        return len(text)

    def writelines(self, lines) -> None:
        for line in lines:
            self.write(line)

    def __getattr__(self, name: str):
        if name == "_stream":  # not set yet (a copy being made): never recurse
            raise AttributeError(name)
        return getattr(self._stream, name)


@contextlib.contextmanager
def masked_console():
    """stdout and stderr masked while the block runs (a password in a message, a traceback, a
    library's print), then as they were."""
    out, err = sys.stdout, sys.stderr
    sys.stdout, sys.stderr = MaskedStream(out), MaskedStream(err)
    try:
        yield
    finally:
        sys.stdout, sys.stderr = out, err


class MaskingFormatter(logging.Formatter):
    """A log formatter whose lines are masked (a run's ``train.log``)."""

    def format(self, record: logging.LogRecord) -> str:
        return mask_text(super().format(record))


class MaskedClient:
    """A proxy of an ``MlflowClient`` whose writes of tags, params and notes are masked."""

    def __init__(self, client) -> None:
        self._client = client

    def create_run(self, experiment_id, start_time=None, tags=None, run_name=None):
        tags = {k: mask_text(str(v)) for k, v in (tags or {}).items()}
        return self._client.create_run(experiment_id, start_time, tags, run_name)

    def set_tag(self, run_id: str, key: str, value, **kwargs):
        return self._client.set_tag(run_id, key, mask_text(str(value)), **kwargs)

    def log_param(self, run_id: str, key: str, value, **kwargs):
        return self._client.log_param(run_id, key, mask_text(str(value)), **kwargs)

    def log_batch(self, run_id: str, metrics=(), params=(), tags=(), **kwargs):
        from mlflow.entities import Param, RunTag

        params = [Param(p.key, mask_text(str(p.value))) for p in params]
        tags = [RunTag(t.key, mask_text(str(t.value))) for t in tags]
        return self._client.log_batch(run_id, metrics, params, tags, **kwargs)

    def __getattr__(self, name: str):
        if name == "_client":  # not set yet (a copy being made): never recurse
            raise AttributeError(name)
        return getattr(self._client, name)

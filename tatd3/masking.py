"""Storage and tracking URIs: passwords hidden wherever they are logged or saved, and the
file a ``sqlite:///`` URI names."""

from __future__ import annotations

import re
from pathlib import Path

# scheme://user:password@host -> scheme://user:***@host (fallback when SQLAlchemy can't parse)
_USERINFO = re.compile(r"(?P<head>[a-zA-Z][a-zA-Z0-9+.\-]*://[^:/@\s]*):(?P<pw>[^@\s/]+)@")
# ?password=secret (libpq and SQLAlchemy query parameters)
_QUERY = re.compile(r"(?P<head>[?&](?:password|passwd|pwd)=)(?P<pw>[^&\s#]+)", re.IGNORECASE)


def mask_uri(uri: str | None) -> str | None:
    """``postgresql://user:secret@host/db`` -> ``postgresql://user:***@host/db``; also an
    empty user (``postgresql://:secret@host``) and ``?password=secret`` query parameters."""
    if not uri:
        return uri
    masked = uri
    if "@" in uri:
        try:
            from sqlalchemy.engine import make_url

            masked = make_url(uri).render_as_string(hide_password=True)
        except Exception:  # not a URL SQLAlchemy understands; the regex below still applies
            masked = uri
    return mask_text(masked)


def mask_text(text: str) -> str:
    """Mask every ``scheme://[user]:password@`` and ``password=`` query value in free text."""
    text = _USERINFO.sub(r"\g<head>:***@", text)
    return _QUERY.sub(r"\g<head>***", text)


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

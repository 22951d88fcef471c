"""Hide passwords in storage and tracking URIs wherever they are logged or saved."""

from __future__ import annotations

import re

# scheme://user:password@host -> scheme://user:***@host (fallback when SQLAlchemy can't parse)
_USERINFO = re.compile(r"(?P<head>[a-zA-Z][a-zA-Z0-9+.\-]*://[^:/@\s]+):(?P<pw>[^@\s/]+)@")


def mask_uri(uri: str | None) -> str | None:
    """``postgresql://user:secret@host/db`` -> ``postgresql://user:***@host/db``."""
    if not uri or "@" not in uri:
        return uri
    try:
        from sqlalchemy.engine import make_url

        return make_url(uri).render_as_string(hide_password=True)
    except Exception:  # not a URL SQLAlchemy understands; fall back to the regex
        return _USERINFO.sub(r"\g<head>:***@", uri)


def mask_text(text: str) -> str:
    """Mask every ``scheme://user:password@`` occurrence inside free text."""
    return _USERINFO.sub(r"\g<head>:***@", text)


def has_password(uri: str | None) -> bool:
    """Whether ``uri`` carries a password that masking would hide."""
    return bool(uri) and mask_uri(uri) != uri

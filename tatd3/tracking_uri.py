"""Whether a tracking URI can store runs, asked before any work starts, and MLflow's client
settings for it: one line naming the URI (its password masked) when it cannot."""

from __future__ import annotations

import os
import re

from tatd3.errors import UserError
from tatd3.masking import has_password, mask_text, mask_uri, sqlite_file


def configure_mlflow_env(uri: str) -> None:
    # MLflow prints "View run at <uri>" with the password in it: never for such a URI.
    if has_password(uri):
        os.environ["MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT"] = "true"
    # MLflow's default retries back off for minutes; a down server should cost seconds.
    os.environ.setdefault("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "2")
    os.environ.setdefault("MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR", "1")
    os.environ.setdefault("MLFLOW_HTTP_REQUEST_TIMEOUT", "10")


# What MLflow's client stores runs in: a folder (file:), a server, or a SQLAlchemy database.
TRACKING_SCHEMES = ("file", "http", "https", "databricks", "sqlite", "postgresql", "mysql", "mssql")


def check_reachable(uri: str) -> None:
    """Refuse to start, in one line, when runs could not be stored at ``uri``: a scheme MLflow
    does not know, a database whose driver is missing or that does not answer, an sqlite file
    in a folder that does not exist, or an HTTP server that does not answer ``/health``."""
    malformed = re.match(r"([A-Za-z][A-Za-z0-9+.\-]+):(?!//)", uri)
    if malformed and malformed.group(1).lower() != "file":  # file:/abs is a file URI
        given = malformed.group(1)
        shown = f"{given}:***@{uri.rpartition('@')[2]}" if "@" in uri else uri  # a password
        raise UserError(
            f"tracking.uri={shown!r} is malformed: {given}: is not followed by '//'; "
            f"allowed: {given}://... (sqlite:///mlflow.db, http://127.0.0.1:5000), or a folder"
        )
    scheme = uri.split("://", 1)[0].split("+", 1)[0] if "://" in uri else "file"
    if scheme not in TRACKING_SCHEMES:
        raise UserError(
            f"tracking.uri={mask_uri(uri)!r} has an unknown scheme {scheme!r}; allowed: "
            + ", ".join(f"{s}://" for s in TRACKING_SCHEMES)
        )
    if scheme == "file" and os.environ.get("MLFLOW_ALLOW_FILE_STORE", "").lower() not in (
        "true",
        "1",
    ):
        raise UserError(
            f"tracking.uri={uri!r} is a folder (MLflow's file store), which MLflow 3 no longer "
            "writes to; allowed: sqlite:///mlflow.db, a database or a server (mlflow "
            "migrate-filestore converts a folder; MLFLOW_ALLOW_FILE_STORE=true uses it as is)"
        )
    if scheme in ("http", "https"):
        _check_server(uri)
    elif scheme == "sqlite":
        db = sqlite_file(uri)
        if db is None:  # sqlite:/// or :memory:: nothing would be kept
            raise UserError(
                f"tracking.uri={uri!r} names no database file; allowed: sqlite:///<file>, "
                "e.g. sqlite:///mlflow.db"
            )
        if not db.resolve().parent.is_dir():
            raise UserError(f"tracking.uri={uri!r}: folder {db.resolve().parent} does not exist")
    elif scheme in ("postgresql", "mysql", "mssql"):
        _check_database(uri)


def _check_database(uri: str) -> None:
    """The database's driver is installed and it answers within seconds."""
    import sqlalchemy

    try:
        engine = sqlalchemy.create_engine(uri, connect_args=_connect_timeout(uri))
    except Exception as exc:  # no such dialect, or its driver is not installed
        raise UserError(
            f"tracking.uri={mask_uri(uri)!r} cannot be used ({type(exc).__name__}: "
            f"{mask_text(str(exc).splitlines()[0])[:120]}); install its driver (for "
            "PostgreSQL: pip install -e '.[postgres]')"
        ) from None
    try:
        with engine.connect():
            pass
    except Exception as exc:
        reason = mask_text(str(getattr(exc, "orig", exc)).strip().splitlines()[0])[:120]
        raise UserError(
            f"tracking.uri={mask_uri(uri)!r} is unreachable ({reason}); start the database "
            "or set tracking.enabled=false"
        ) from None
    finally:
        engine.dispose()


def _connect_timeout(uri: str) -> dict:
    return {"connect_timeout": 5} if uri.startswith(("postgresql", "mysql")) else {}


def _check_server(uri: str) -> None:
    import requests

    base = uri.rstrip("/")
    try:
        requests.get(base + "/health", timeout=5).raise_for_status()
        # An authenticated server (mlflow server --app-name basic-auth): the credentials come
        # from MLflow's own variables (best: no password in argv) or user:password in the URI.
        user = os.environ.get("MLFLOW_TRACKING_USERNAME")
        password = os.environ.get("MLFLOW_TRACKING_PASSWORD")
        token = os.environ.get("MLFLOW_TRACKING_TOKEN")
        answer = requests.get(
            base + "/api/2.0/mlflow/experiments/get-by-name",
            params={"experiment_name": "tatd3"},
            auth=(user, password) if user and password else None,
            headers={"Authorization": f"Bearer {token}"} if token else None,
            timeout=5,
        )
    except requests.RequestException as exc:
        reason = type(exc).__name__
        raise UserError(
            f"tracking.uri={mask_uri(uri)!r} is unreachable ({reason}); "
            "start the MLflow server or set tracking.enabled=false"
        ) from None
    if answer.status_code in (401, 403):
        given = (
            "were refused" if (user and password) or has_password(uri) or token else "are missing"
        )
        raise UserError(
            f"tracking.uri={mask_uri(uri)!r}: the server's credentials {given} "
            f"(HTTP {answer.status_code}); set MLFLOW_TRACKING_USERNAME and "
            "MLFLOW_TRACKING_PASSWORD"
        )

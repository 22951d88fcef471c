"""tatd3.masking: passwords in URIs and free text, and the file an sqlite URI opens."""

import pytest

from tatd3.masking import mask_text, mask_uri, sqlite_file


def test_mask_uri_and_text():
    assert (
        mask_uri("postgresql://bob:s3cret@db:5432/optuna") == "postgresql://bob:***@db:5432/optuna"
    )
    assert mask_uri("http://alice:pw@host:5000") == "http://alice:***@host:5000"
    assert mask_uri("sqlite:///mlflow.db") == "sqlite:///mlflow.db"
    text = "storage=postgresql://u:hunter2@h/d and tracking.uri=http://a:b@c:1"
    assert "hunter2" not in mask_text(text) and ":b@" not in mask_text(text)


def test_masking_covers_empty_users_and_query_passwords():
    assert mask_uri("postgresql://:pw@db/x") == "postgresql://:***@db/x"
    assert mask_uri("postgresql://db/x?password=pw&sslmode=require") == (
        "postgresql://db/x?password=***&sslmode=require"
    )
    assert "pw" not in mask_text("storage=postgresql://u:pw@db/x tracking.uri=http://:pw@h")


@pytest.mark.parametrize("uri", ["sqlite:///rel.db", "sqlite:///sub/q.db?timeout=5", "abs"])
def test_sqlite_file_is_the_file_sqlalchemy_opens(tmp_path, monkeypatch, uri):
    import sqlalchemy

    monkeypatch.chdir(tmp_path)
    (tmp_path / "sub").mkdir()
    uri = f"sqlite:///{tmp_path / 'abs.db'}" if uri == "abs" else uri
    engine = sqlalchemy.create_engine(uri)
    with engine.connect() as conn:  # SQLAlchemy creates the file on first connect
        conn.execute(sqlalchemy.text("create table t (x int)"))
    engine.dispose()
    made = sorted(tmp_path.rglob("*.db"))
    assert [sqlite_file(uri).resolve()] == made
    assert sqlite_file("sqlite:///:memory:") is None and sqlite_file("sqlite://") is None
    assert sqlite_file("postgresql://u:p@h/db") is None


# User-info may hold any character but "@" (RFC 3986 gives the grammar; SQLAlchemy, psycopg
# and MLflow accept "/", ":" and the rest in a password): every such password is masked,
# raw or percent-encoded, with or without a user, in a URI alone and in free text.
PASSWORD_CHARS = [c for c in map(chr, range(33, 127)) if c != "@"]


def _passwords(n: int = 300) -> list[str]:
    import random

    rng = random.Random(0)
    made = ["/", "a/b", "p:w/x", "::", "%2F%40", "x" * 40, "".join(PASSWORD_CHARS)]
    made += [
        "".join(rng.choice(PASSWORD_CHARS) for _ in range(rng.randint(1, 24))) for _ in range(n)
    ]
    return made


@pytest.mark.parametrize("scheme", ["postgresql", "postgresql+psycopg", "http", "https", "mysql"])
@pytest.mark.parametrize("user", ["u", "", "user.name-1"])
def test_every_password_the_url_grammar_allows_is_masked(scheme, user):
    from urllib.parse import quote

    for raw in _passwords():
        for password in (raw, quote(raw, safe="")):
            uri = f"{scheme}://{user}:{password}@db.example:5432/optuna"
            masked = mask_uri(uri)
            assert masked == f"{scheme}://{user}:***@db.example:5432/optuna", (uri, masked)
            text = f"tatd3 sweep storage={uri} tracking.uri=http://h:1 'x={uri}'"
            assert mask_text(text) == text.replace(uri, masked), (uri, mask_text(text))


def test_the_file_sinks_mask_what_they_write(tmp_path):
    from tatd3.checkpoint import atomic_write_text, load_checkpoint, save_checkpoint, write_json

    uri = "postgresql://u:se/cr:et@db/x"
    atomic_write_text(tmp_path / "a.yaml", f"tracking:\n  uri: {uri}\n")
    write_json(tmp_path / "b.json", {"runs": [{"uri": uri}], "n": 1})
    save_checkpoint(tmp_path / "c.pt", {"config": {"tracking": {"uri": uri}}, "step": 3})
    for name in ("a.yaml", "b.json"):
        assert "se/cr" not in (tmp_path / name).read_text()
        assert "postgresql://u:***@db/x" in (tmp_path / name).read_text()
    state = load_checkpoint(tmp_path / "c.pt")
    assert state["config"]["tracking"]["uri"] == "postgresql://u:***@db/x" and state["step"] == 3


def test_the_console_and_log_sinks_mask_what_they_print(capsys):
    import logging

    from tatd3.masking import MaskingFormatter, masked_console

    with masked_console():
        print("storage=postgresql://u:a/b@db/x")
        print("tracking.uri=http://:p/w@h", file=__import__("sys").stderr)
    out, err = capsys.readouterr()
    assert out == "storage=postgresql://u:***@db/x\n" and err == "tracking.uri=http://:***@h\n"
    record = logging.LogRecord("mlflow", logging.INFO, "f", 1, "at http://u:s/e@h", None, None)
    assert MaskingFormatter("%(message)s").format(record) == "at http://u:***@h"


def test_the_optuna_sink_masks_every_attr_it_stores(tmp_path):
    import sqlite3

    import optuna

    from tatd3.sweep.study import make_storage

    url = f"sqlite:///{tmp_path / 'o.db'}"
    study = optuna.create_study(study_name="s", storage=make_storage(url))
    study.set_user_attr("spec", {"overrides": ["storage=postgresql://u:p/w@db/x"]})
    trial = study.ask()
    trial.set_user_attr("fail_reason", "OperationalError: http://u:p/w@h refused")
    study.tell(trial, 1.0)
    with sqlite3.connect(tmp_path / "o.db") as db:
        rows = [str(r) for t in ("trial_user_attributes", "study_user_attributes")
                for r in db.execute(f"select * from {t}")]  # fmt: skip
    assert rows and not any("p/w" in r for r in rows) and any(":***@" in r for r in rows)


def test_the_mlflow_sink_masks_tags_params_and_notes(tmp_path):
    from tatd3.tracking_store import get_or_create_experiment, mlflow_client

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = mlflow_client(uri)
    exp = get_or_create_experiment(client, uri, "e")
    secret = "postgresql://u:p/w@db/x"
    run_id = client.create_run(exp, tags={"command": f"tatd3 sweep storage={secret}"}).info.run_id
    client.set_tag(run_id, "mlflow.note.content", f"`{secret}`")
    client.log_param(run_id, "storage", secret)
    from mlflow.entities import Param, RunTag

    client.log_batch(run_id, params=[Param("tracking.uri", secret)], tags=[RunTag("e", secret)])
    data = client.get_run(run_id).data
    values = [*data.params.values(), *data.tags.values()]
    assert not any("p/w" in v for v in values)
    assert data.params["storage"] == data.params["tracking.uri"] == "postgresql://u:***@db/x"


def test_a_password_with_a_slash_is_in_no_file_a_run_or_multirun_writes(tmp_path):
    """``.hydra/`` (config, hydra and overrides), config.yaml, multirun.yaml, checkpoints and
    the log: a password with "/" and ":" in ``tracking.uri`` is masked in every one."""
    from conftest import FAST, run_cli

    secret = "s3/cr:et"
    uri = f"postgresql://u:{secret}@127.0.0.1:1/mlflow"
    args = [*FAST, "train.total_steps=200", "train.eval_every=200", f"tracking.uri={uri}"]
    one = run_cli("train", *args, f"hydra.run.dir={tmp_path / 'one'}", cwd=tmp_path)
    assert one.returncode == 0, one.stderr
    multi = run_cli("train", "-m", *args, "train.seed=1,2", f"hydra.sweep.dir={tmp_path / 'm'}",
                    cwd=tmp_path)  # fmt: skip
    assert multi.returncode == 0, multi.stderr
    written = [p for p in tmp_path.rglob("*") if p.is_file()]
    assert (tmp_path / "m" / "multirun.yaml") in written
    assert (tmp_path / "one" / ".hydra" / "overrides.yaml") in written
    for path in written:
        assert secret.encode() not in path.read_bytes(), path
    assert secret not in one.stdout + one.stderr + multi.stdout + multi.stderr
    overrides = (tmp_path / "one" / ".hydra" / "overrides.yaml").read_text()
    assert "postgresql://u:***@127.0.0.1:1/mlflow" in overrides

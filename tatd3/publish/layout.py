"""A study's runs in one MLflow experiment of their own: converting a store written before.

Sweeps put a study's trials (and PBT members) as top-level runs in an experiment named after
the study, beside its summary run (``role=sweep``): the layout of Optuna's own MLflow
integration, and what MLflow's runs table and charts compare side by side. Stores written
before nested the trials under the summary run in ``tracking.experiment``.
:func:`convert_study` moves such a study's runs, ids unchanged (an ``optuna.db``'s
``mlflow_run_id`` attributes still point at them), and gives every trial run the
``objective`` metric and ``study_run_id`` tag a sweep gives it now.

    convert_study("sqlite:///experiments/results/future_work/mlflow.db", "future_work",
                  objective_values("sqlite:///experiments/results/future_work/optuna.db",
                                   "future_work"))

MLflow has no call that moves a run to another experiment, so the move is one SQL update of
the runs' ``experiment_id`` in the store's own schema (sqlite stores only); everything else
goes through ``MlflowClient``.
"""

from __future__ import annotations

from pathlib import Path

from tatd3.errors import UserError
from tatd3.masking import sqlite_file
from tatd3.tracking_store import get_or_create_experiment, mlflow_client


def convert_study(uri: str, study: str, values: dict[int, float] | None = None) -> dict:
    """Move ``study``'s runs (tag ``study``) in the sqlite store ``uri`` into the experiment
    named ``study``, top level; ``values[trial]``: the objective of each COMPLETE trial.
    Returns what it did: runs moved, links dropped, objectives logged, and the experiments
    it left empty (kept).
    Running it again changes nothing."""
    db = sqlite_file(uri)
    if db is None or not db.is_file():
        raise UserError(f"{uri!r} is not a sqlite MLflow store here; allowed: sqlite:///<file>")
    client = mlflow_client(uri)
    exp_id = get_or_create_experiment(client, uri, study)
    every = [e.experiment_id for e in client.search_experiments()]
    quoted = study.replace("'", "\\'")
    runs = client.search_runs(every, filter_string=f"tags.study = '{quoted}'")
    if not runs:
        raise UserError(f"no MLflow run in {uri} has the tag study={study!r}")
    summary = next((r for r in runs if r.data.tags.get("role") == "sweep"), None)
    moved = [r.info.run_id for r in runs if r.info.experiment_id != exp_id]
    nested = [r.info.run_id for r in runs if "mlflow.parentRunId" in r.data.tags]
    _move(db, moved, exp_id, nested)
    logged = 0
    for r in runs:
        if r is summary:
            continue
        if summary is not None and "study_run_id" not in r.data.tags:
            client.set_tag(r.info.run_id, "study_run_id", summary.info.run_id)
        trial = r.data.tags.get("trial")
        value = (values or {}).get(int(trial)) if trial is not None else None
        if value is not None and "objective" not in r.data.metrics:
            client.log_metric(r.info.run_id, "objective", float(value), step=0)
            logged += 1
    # The experiments the runs left stay: they are the user's (``tatd3``, where every plain
    # run goes, among them), empty or not; what is empty now is said, not deleted.
    left = {r.info.experiment_id for r in runs} - {exp_id}
    emptied = [client.get_experiment(old).name for old in sorted(left)
               if not client.search_runs([old], max_results=1)]  # fmt: skip
    return {"moved": len(moved), "unnested": len(nested), "objectives": logged,
            "emptied_experiments": emptied, "experiment_id": exp_id}  # fmt: skip


def _move(db: Path, run_ids: list[str], exp_id: str, nested: list[str]) -> None:
    """The runs' experiment, and their parent links gone, in one transaction."""
    import sqlalchemy as sa

    if not run_ids and not nested:
        return
    engine = sa.create_engine(f"sqlite:///{db}")
    with engine.begin() as conn:
        if run_ids:
            conn.execute(
                sa.text("UPDATE runs SET experiment_id = :e WHERE run_uuid IN :ids").bindparams(
                    sa.bindparam("ids", expanding=True)
                ),
                {"e": int(exp_id), "ids": run_ids},
            )
        if nested:
            conn.execute(
                sa.text(
                    "DELETE FROM tags WHERE key = 'mlflow.parentRunId' AND run_uuid IN :ids"
                ).bindparams(sa.bindparam("ids", expanding=True)),
                {"ids": nested},
            )
    engine.dispose()


def objective_values(storage: str, study: str) -> dict[int, float]:
    """Each COMPLETE trial's value in an Optuna storage."""
    import optuna

    from tatd3.sweep.study import load_study

    loaded = load_study(storage, study)  # a missing file or study: one line, nothing made
    complete = loaded.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))
    return {t.number: t.value for t in complete}  # a PRUNED trial's value is its last report

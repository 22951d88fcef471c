"""The published runs' MLflow store (``experiments/results/mlflow.db``): one edit at a time
on a copy renamed over it, a run's record copied in (replacing an earlier copy of its name),
and a folder published before the store existed imported from its CSVs."""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
import shutil
import tempfile
import time
from pathlib import Path

import pandas as pd
import yaml

from tatd3.run import CONFIG, SUMMARY


def group_of(name: str) -> str:
    """A published run's group: its name less the ``_s<seed>`` suffix."""
    return re.sub(r"_s\d+$", "", name)


@contextlib.contextmanager
def editing(store: Path):
    """The URI of a copy of the published store; renamed over it when the block succeeds, so
    a crash leaves the old store. Each edit gets its own file name: MLflow keeps one engine
    per URI, which would still point at the file of an earlier edit. One edit at a time (a
    lock beside the store): two publishes side by side would each copy the store and the
    later rename would drop the other's run."""
    with open(store.with_name(f".{store.name}.lock"), "w") as lock:  # closing lets it go
        fcntl.flock(lock, fcntl.LOCK_EX)
        fd, name = tempfile.mkstemp(dir=store.parent, prefix=f"{store.name}.", suffix=".partial")
        os.close(fd)
        partial = Path(name)
        try:
            if store.is_file():
                shutil.copy2(store, partial)
            else:
                partial.unlink()
            yield f"sqlite:///{partial}"
            os.replace(partial, store)
        finally:
            partial.unlink(missing_ok=True)


def _unpublish(client, name: str) -> None:
    for exp in client.search_experiments():
        for old in client.search_runs([exp.experiment_id], f"tags.published = {name!r}"):
            client.delete_run(old.info.run_id)


def _log_tests(client, run_id: str, out: Path, step: int) -> None:
    for key, file in (("test/final_mean", "eval_final.json"), ("test/policy_mean", "eval.json")):
        if (out / file).is_file():
            client.log_metric(run_id, key, json.loads((out / file).read_text())["mean"], step=step)


def store_run(
    src_uri: str,
    run_id: str,
    name: str,
    out: Path,
    store: Path,
    step: int,
    replace: dict[str, list] | None = None,
) -> str:
    """Copy the run's MLflow record into the published store, replacing an earlier copy of
    ``name``; ``replace`` gives some keys' (step, value) histories instead of the record's
    (tagged ``tatd3.histories_from=checkpoint``)."""
    from mlflow.tracking import MlflowClient

    from tatd3.study_tracking import copy_runs

    run = MlflowClient(tracking_uri=src_uri).get_run(run_id)
    with editing(store) as uri:
        dst = MlflowClient(tracking_uri=uri)
        _unpublish(dst, name)
        tags = {"published": name, "published_group": group_of(name)}
        if replace:
            tags["tatd3.histories_from"] = "checkpoint"
        (copy_id,) = copy_runs(src_uri, uri, [run], {run_id: tags},
                               replace={run_id: replace} if replace else None).values()  # fmt: skip
        _log_tests(dst, copy_id, out, step)
    return copy_id


def _folder_metrics(folder: Path) -> list:
    """The episodes' and evaluations' metric points of a results folder, from its CSVs."""
    from mlflow.entities import Metric

    now = int(time.time() * 1000)
    metrics = []
    episodes = pd.read_csv(folder / "episodes.csv")
    for column, key in (("return", "train/episode_return"), ("length", "train/episode_length"),
                        ("mean100", "train/return_mean100")):  # fmt: skip
        metrics += [Metric(key, float(v), now, int(s)) for s, v in
                    zip(episodes["env_step"], episodes[column], strict=True)]  # fmt: skip
    evals = pd.read_csv(folder / "evals.csv")
    for column in ("mean", "std"):
        metrics += [Metric(f"eval/{column}", float(v), now, int(s)) for s, v in
                    zip(evals["env_step"], evals[column], strict=True)]  # fmt: skip
    return metrics


def import_folder(folder: Path, store: Path, params: dict[str, str], experiment: str) -> str:
    """A results folder published before the store existed, as a run of the store, from what
    the folder holds: params from ``config.yaml`` (else ``summary.json``) and ``params``, the
    episodes and evaluations from its CSVs (the MLflow histories they were exported from),
    the test evaluations. Tagged ``tatd3.imported_from=csv``: its source run is gone."""

    from mlflow.entities import Param
    from mlflow.tracking import MlflowClient

    from tatd3.config import flatten

    finished = (folder / SUMMARY).is_file()
    summary = json.loads((folder / (SUMMARY if finished else "progress.json")).read_text())
    values = {
        "env.id": summary["env_id"],
        "agent.n_actors": summary["n_actors"],
        "train.seed": summary["seed"],
    }
    if (folder / CONFIG).is_file():
        values.update(flatten(yaml.safe_load((folder / CONFIG).read_text())))
    values.update(params)
    metrics = _folder_metrics(folder)
    name = folder.name
    with editing(store) as uri:
        client = MlflowClient(tracking_uri=uri)
        _unpublish(client, name)
        found = client.get_experiment_by_name(experiment)
        exp_id = found.experiment_id if found else client.create_experiment(experiment)
        tags = {
            "published": name,
            "published_group": group_of(name),
            "tatd3.imported_from": "csv",
            "source_run_id": str(summary["mlflow_run_id"]),
        }
        run_id = client.create_run(exp_id, tags=tags, run_name=name).info.run_id
        items = [Param(k, str(v)) for k, v in values.items()]
        for i in range(0, len(items), 100):
            client.log_batch(run_id, params=items[i : i + 100])
        for i in range(0, len(metrics), 1000):
            client.log_batch(run_id, metrics=metrics[i : i + 1000])
        _log_tests(client, run_id, folder, int(summary["env_steps"]))
        client.set_terminated(run_id, status="FINISHED" if finished else "KILLED")
    return run_id

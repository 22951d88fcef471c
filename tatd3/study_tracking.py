"""MLflow runs beyond one training run: a study's parent run and its history, closing the
runs of dead processes, and copying runs between stores (publishing)."""

from __future__ import annotations

import time
from pathlib import Path

from tatd3 import notices
from tatd3.tracking_store import get_or_create_experiment, git_tags, mlflow_client, run_note
from tatd3.tracking_uri import configure_mlflow_env


def start_study_run(
    uri: str,
    experiment: str,
    study: str,
    spec_path: Path,
    storage: str,
    n_trials: int,
    command: str = "",
) -> str:
    """The study's summary run (tag ``role=sweep``) in ``experiment``, the study's own (its
    trials are top-level runs beside it): created once, reopened when the sweep is resumed.
    ``tatd3 sweep`` has checked that ``uri`` answers (``check_reachable``) before the
    storage opened."""
    configure_mlflow_env(uri)
    client = mlflow_client(uri)
    exp_id = get_or_create_experiment(client, uri, experiment)
    found = client.search_runs(
        [exp_id], filter_string=f"tags.study = '{study}' and tags.role = 'sweep'", max_results=1
    )
    if found:
        run_id = found[0].info.run_id
        client.update_run(run_id, status="RUNNING")
    else:
        tags = {
            "study": study,
            "role": "sweep",
            "command": command,
            "mlflow.note.content": run_note(command, {}),
            "mlflow.source.name": "tatd3 sweep",
            "mlflow.source.type": "LOCAL",
            **git_tags(),
        }
        run_id = client.create_run(exp_id, tags=tags, run_name=f"sweep-{study}").info.run_id
        client.log_param(run_id, "storage", storage)
        client.log_param(run_id, "spec", str(spec_path))
    client.set_tag(run_id, "n_trials", str(n_trials))
    client.log_artifact(run_id, str(spec_path))
    return run_id


class StudyHistory:
    """The study's history on its parent run, for MLflow's charts: one point per finished
    trial at step = its trial number, ``trial/value`` for a complete trial and
    ``trial/pruned_value`` (its last reported value) for a pruned one, and ``best_value``
    whenever the best changes, at step = finished trials so far. Idempotent: a resumed sweep
    (or a rerun of a finished one) logs only the trials the run does not hold yet."""

    KEYS = ("trial/value", "trial/pruned_value")

    def __init__(self, uri: str, run_id: str) -> None:
        self.uri, self.run_id = uri, run_id
        self.logged: set[int] | None = None  # read from the run on the first update
        self.best: float | None = None
        self.warned = False
        self.client = None

    def update(self, trials: list, maximize: bool) -> None:
        """Log what finished since the last call; a store that is down is retried next time
        (one warning), never fatal to the sweep."""
        try:
            self._update(trials, maximize)
        except Exception as exc:
            if not self.warned:
                self.warned = True
                notices.warn(
                    f"tatd3 sweep: could not log the study's history to MLflow "
                    f"({type(exc).__name__}); retrying at the next poll"
                )

    def _update(self, trials: list, maximize: bool) -> None:
        import optuna
        from mlflow.entities import Metric

        if self.client is None:
            self.client = mlflow_client(self.uri)
        client = self.client
        if self.logged is None:
            self.logged = {
                m.step for key in self.KEYS for m in client.get_metric_history(self.run_id, key)
            }
            best = client.get_metric_history(self.run_id, "best_value")
            self.best = best[-1].value if best else None
        states = optuna.trial.TrialState
        finished = [t for t in trials if t.state in (states.COMPLETE, states.PRUNED)]
        now = int(time.time() * 1000)
        metrics, numbers = [], []
        for t in sorted(finished, key=lambda t: t.number):
            if t.number in self.logged:
                continue
            if t.state == states.COMPLETE and t.value is not None:
                metrics.append(Metric("trial/value", float(t.value), now, t.number))
            elif t.intermediate_values:
                last = t.intermediate_values[max(t.intermediate_values)]
                metrics.append(Metric("trial/pruned_value", float(last), now, t.number))
            numbers.append(t.number)
        values = [t.value for t in finished if t.state == states.COMPLETE and t.value is not None]
        best = (max(values) if maximize else min(values)) if values else None
        if best is not None and best != self.best:
            metrics.append(Metric("best_value", float(best), now, len(finished)))
        for i in range(0, len(metrics), 1000):  # MLflow takes at most 1000 per batch
            client.log_batch(self.run_id, metrics=metrics[i : i + 1000])
        self.logged.update(numbers)  # only once sent: a failed batch is sent again next time
        if best is not None:
            self.best = best


def finish_study_run(
    uri: str, run_id: str, status: str, best: dict | None, counts: dict[str, int]
) -> None:
    """Close the parent run with the best value, the best params and the trial counts."""
    client = mlflow_client(uri)
    step = counts.get("done", 0)
    for key, value in counts.items():
        client.log_metric(run_id, f"trials_{key}", value, step=step)
    if best is not None:
        client.log_metric(run_id, "best_value", best["value"], step=step)
        client.set_tag(run_id, "best_trial", str(best["trial"]))
        for key, value in best["params"].items():
            client.set_tag(run_id, f"best.{key}", str(value))
    client.set_terminated(run_id, status=status)


def close_run(uri: str, run_id: str, status: str) -> None:
    """Close a run, if the store is reachable (a best effort on the way out)."""
    try:
        mlflow_client(uri).set_terminated(run_id, status=status)
    except Exception as exc:
        notices.warn(f"tatd3: could not close MLflow run {run_id} ({type(exc).__name__})")


def close_orphan_trial_runs(uri: str, parent_run_id: str, live_trials: set[int]) -> int:
    """Runs of trials whose worker died stay RUNNING in MLflow: close them as KILLED. They
    are the study's runs (tag ``study``) in its experiment, beside its summary run (or
    nested under it, in a store from before studies had experiments of their own)."""
    client = mlflow_client(uri)
    parent = client.get_run(parent_run_id)
    study = parent.data.tags.get("study", "").replace("'", "\\'")
    children = client.search_runs(
        [parent.info.experiment_id],
        filter_string=f"tags.study = '{study}' and attributes.status = 'RUNNING'",
    )
    closed = 0
    for run in children:
        if run.info.run_id == parent_run_id:
            continue
        if int(run.data.tags.get("trial", -1)) in live_trials:
            continue
        _close_dead(client, run.info.run_id)
        closed += 1
    return closed


def _kill(client, run_id: str, why: str) -> None:
    client.set_tag(run_id, "error", why)
    client.set_terminated(run_id, status="KILLED")


def _close_dead(client, run_id: str) -> None:
    client.set_tag(run_id, "trial_state", "FAIL")
    _kill(client, run_id, "worker died (trial failed and re-queued)")


def close_dead_trial_runs(uri: str, run_ids: set[str]) -> None:
    """The runs of a dead worker's trials, found when a worker recovers them: KILLED, with
    why, at once (a best effort: the sweep's end closes what is left)."""
    client = mlflow_client(uri)
    for run_id in sorted(run_ids):
        try:
            if client.get_run(run_id).info.status == "RUNNING":
                _close_dead(client, run_id)
        except Exception as exc:
            notices.warn(f"tatd3: could not close MLflow run {run_id} ({type(exc).__name__})")


def copy_runs(
    src_uri: str,
    dst_uri: str,
    runs: list,
    tags: dict[str, dict] | None = None,
    replace: dict[str, dict[str, list]] | None = None,
) -> dict:
    """Copy MLflow runs (``Run`` objects of ``src_uri``) with their params, tags, status and
    every metric point (no artifacts) into ``dst_uri``, under experiments of the same names.
    ``replace[run_id][key]``: (step, value) points that the copy gets for ``key`` instead of
    the source's history of it.

    A run whose parent is copied too points at the parent's copy (parents are copied first);
    one whose parent is not loses the link. ``tags[run_id]`` adds tags to that run's copy.
    Every copy gets ``tatd3.exported_from=<source run id>``. Returns {source id: copy id}.
    """
    src, dst = mlflow_client(src_uri), mlflow_client(dst_uri)
    experiments: dict[str, str] = {}
    copies: dict[str, str] = {}
    for r in sorted(runs, key=lambda r: "mlflow.parentRunId" in r.data.tags):
        exp_id = r.info.experiment_id
        if exp_id not in experiments:
            exp = src.get_experiment(exp_id)
            found = dst.get_experiment_by_name(exp.name)
            experiments[exp_id] = (
                found.experiment_id if found else dst.create_experiment(exp.name, tags=exp.tags)
            )
        run_tags = dict(r.data.tags)
        parent = run_tags.pop("mlflow.parentRunId", None)
        if parent in copies:
            run_tags["mlflow.parentRunId"] = copies[parent]
        run_tags.update((tags or {}).get(r.info.run_id, {}))
        run_tags["tatd3.exported_from"] = r.info.run_id
        new = dst.create_run(experiments[exp_id], start_time=r.info.start_time, tags=run_tags,
                             run_name=r.info.run_name)  # fmt: skip
        copies[r.info.run_id] = new.info.run_id
        _copy_data(src, dst, r, new.info.run_id, (replace or {}).get(r.info.run_id, {}))
        dst.set_terminated(new.info.run_id, status=r.info.status, end_time=r.info.end_time)
    return copies


def _copy_data(src, dst, r, new_id: str, given: dict[str, list]) -> None:
    """Run ``r``'s params and every metric point into run ``new_id`` of ``dst``, the points
    of a key in ``given`` replaced by ``given[key]``'s (step, value) pairs."""
    from mlflow.entities import Metric, Param

    params = [Param(k, v) for k, v in r.data.params.items()]
    for i in range(0, len(params), 100):
        dst.log_batch(new_id, params=params[i : i + 100])
    now = int(time.time() * 1000)
    metrics = [
        Metric(m.key, m.value, m.timestamp, m.step)
        for key in r.data.metrics
        if key not in given
        for m in src.get_metric_history(r.info.run_id, key)
    ]
    metrics += [
        Metric(key, float(value), now, int(step))
        for key, points in given.items()
        for step, value in points
    ]
    for i in range(0, len(metrics), 1000):
        dst.log_batch(new_id, metrics=metrics[i : i + 1000])


def close_runs_of_dir(uri: str, run_dir: Path, why: str) -> int:
    """Close as KILLED the RUNNING runs that logged from ``run_dir`` (tag ``run_dir``): a run
    killed before its first checkpoint, whose run id no file kept. Returns how many."""
    client = mlflow_client(uri)
    where = str(Path(run_dir).resolve()).replace("'", "\\'")
    ids = [e.experiment_id for e in client.search_experiments()]
    runs = client.search_runs(ids, f"tags.run_dir = '{where}' and attributes.status = 'RUNNING'")
    for run in runs:
        _kill(client, run.info.run_id, why)
    return len(runs)

"""The MLflow store as tatd3 uses it around its runs: the client (masked, and not cut in
half by a signal), experiments (made on first use, refused when deleted), run names, notes,
params and git tags, and the metric points a resume superseded."""

from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path

from tatd3.config import Config, flatten, to_dict
from tatd3.errors import UserError
from tatd3.masking import MaskedClient, mask_uri, sqlite_file

# A resume whose replay differs from what the killed process had sent (another CPU type or
# torch build: GEMM and bf16 results differ) logs this metric at step S (the checkpoint's env
# step) with timestamp T (when the resumed process started): the run's points with a step
# after S sent before T are superseded, and readers drop them (``live_points``). MLflow cannot
# delete single metric points, so the superseded ones stay in the store, and its own charts
# show both.
RESUMED_KEY = "tatd3/resumed_at_step"
SOURCE_ROOT = Path(__file__).resolve().parent.parent  # the checkout, for git tags


def live_points(points, markers) -> list:
    """``points`` (with ``.step`` and ``.timestamp``) less those that a resume superseded:
    a step after S sent before T, for any marker ``(S, T)`` (``RESUMED_KEY``'s points)."""
    return [p for p in points if not any(p.step > s and p.timestamp < t for s, t in markers)]


def resume_markers(client, run_id: str) -> list[tuple[int, int]]:
    """The run's ``(S, T)`` resume markers (``RESUMED_KEY``'s points), for ``live_points``."""
    return [(m.step, m.timestamp) for m in client.get_metric_history(run_id, RESUMED_KEY)]


def _same(a: float, b: float) -> bool:
    return a == b or (a != a and b != b)  # NaN sent, NaN replayed


def mlflow_client(uri: str):
    """An ``MlflowClient`` for ``uri`` whose tags, params and notes are masked (the MLflow sink,
    :class:`tatd3.masking.MaskedClient`); for a database store (sqlite, PostgreSQL), one whose
    calls a Ctrl-C or SIGTERM does not cut in half (``tatd3.process.uninterrupted``): an
    interrupted sqlite write keeps the file locked, and the runs could not be closed."""
    from mlflow.tracking import MlflowClient

    db = sqlite_file(uri)
    if db is not None and uri not in _made:
        _make_sqlite_store(uri, db)
        _made.add(uri)
    client = MlflowClient(tracking_uri=uri)
    if "://" not in uri or uri.startswith(("http://", "https://", "file:", "databricks")):
        return MaskedClient(client)
    from tatd3.process import UninterruptedCalls

    return MaskedClient(UninterruptedCalls(client))


_made: set[str] = set()  # the sqlite stores this process has made or checked


def _make_sqlite_store(uri: str, db: Path) -> None:
    """Make (or upgrade) an sqlite store's tables one process at a time: MLflow's first
    client of a new file creates them, and two processes that both do so at once fail in its
    migration (two populations of one command, two commands started together). The lock is
    on the folder, so no file is left beside the store."""
    import fcntl

    from mlflow.tracking import MlflowClient

    if not db.parent.is_dir():
        return  # MLflow says what is wrong (check_reachable refuses it before a run)
    folder = os.open(db.parent, os.O_RDONLY)
    try:
        fcntl.flock(folder, fcntl.LOCK_EX)
        MlflowClient(tracking_uri=uri).search_experiments(max_results=1)
    finally:
        os.close(folder)  # and with it the lock


def artifact_location(uri: str, experiment: str) -> str | None:
    """For a sqlite store, artifacts go in ``mlartifacts/`` beside the database file."""
    db = sqlite_file(uri)
    if db is not None:
        return (db.resolve().parent / "mlartifacts" / experiment).as_uri()
    return None  # a server decides (its --artifacts-destination)


# The MLflow UI opens an experiment in its model-training view (the runs table) only when
# this tag says so; otherwise it shows its GenAI (traces) view.
EXPERIMENT_KIND = ("mlflow.experimentKind", "custom_model_development")


def refuse_deleted_experiment(
    uri: str, name: str, other: str = "tracking.experiment=<another name>"
) -> None:
    """One line, before anything is made, where the experiment runs would log to is deleted
    in the store at ``uri`` (a store not made yet holds none)."""
    db = sqlite_file(uri)
    if db is not None and not db.is_file():
        return
    get_or_create_experiment(mlflow_client(uri), uri, name, create=False, other=other)


def get_or_create_experiment(
    client, uri: str, name: str, create: bool = True,
    other: str = "tracking.experiment=<another name>",
) -> str | None:  # fmt: skip
    """Experiment id for ``name``, created on first use (not with ``create`` false: None),
    tagged as model development. A deleted one is a :class:`UserError`."""
    exp = client.get_experiment_by_name(name)
    if exp is None and not create:
        return None
    if exp is None:
        try:
            exp_id = client.create_experiment(name, artifact_location=artifact_location(uri, name))
        except Exception:  # created concurrently by another worker
            exp = client.get_experiment_by_name(name)
            if exp is None:
                raise
            exp_id = exp.experiment_id
    else:
        exp_id = exp.experiment_id
        if exp.lifecycle_stage == "deleted":  # MLflow would refuse every run logged to it
            raise UserError(
                f"MLflow experiment {name!r} (id {exp_id}) in {mask_uri(uri)} is deleted; "
                f"allowed: restore it (MLFLOW_TRACKING_URI={mask_uri(uri)} mlflow experiments "
                f"restore --experiment-id {exp_id}), "
                f"or {other}"
            )
        if not create:
            return exp_id
    if exp is None or exp.tags.get(EXPERIMENT_KIND[0]) != EXPERIMENT_KIND[1]:
        client.set_experiment_tag(exp_id, *EXPERIMENT_KIND)
    return exp_id


def default_run_name(config: Config, started: float | None = None) -> str:
    """``tatd3-BipedalWalker-v3-s0-1222-080511`` (``td3-...`` for one actor): what the run
    is, and when it started (month, day, time), so that two runs of one command differ."""
    algo = "td3" if config.agent.n_actors == 1 else "tatd3"
    stamp = time.strftime("%m%d-%H%M%S", time.localtime(started))
    return f"{algo}-{config.env.id}-s{config.train.seed}-{stamp}"


def unused_run_name(client, exp_id: str, name: str) -> str:
    """``name``, or ``name-2``, ``-3``, ... where a run of the experiment has it already
    (two runs started in the same second)."""
    candidate, n = name, 2
    while client.search_runs(
        [exp_id], filter_string=f"attributes.run_name = '{candidate}'", max_results=1
    ):
        candidate, n = f"{name}-{n}", n + 1
    return candidate


def run_note(command: str, params: dict[str, str]) -> str:
    """``mlflow.note.content``: the command that started the run, and any sampled values."""
    lines = [f"`{command}`"] if command else []
    if params:
        lines += ["", "sampled values:", *[f"- {k} = {v}" for k, v in params.items()]]
    return "\n".join(lines)


def git_tags() -> dict[str, str]:
    """Commit and dirty flag of the source tree, when it is a git checkout."""

    def git(*args: str) -> str:
        # GIT_OPTIONAL_LOCKS=0: `git status` must not take the index lock (a run beside the
        # user's own git commands, or one killed mid-write, would leave .git/index.lock).
        env = {**os.environ, "GIT_OPTIONAL_LOCKS": "0"}
        return subprocess.run(
            ["git", *args], cwd=SOURCE_ROOT, capture_output=True, text=True, timeout=10, env=env
        ).stdout.strip()

    try:
        commit = git("rev-parse", "HEAD")
    except (OSError, subprocess.SubprocessError):
        return {}
    if not commit:
        return {}
    dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    return {
        "git_commit": commit,
        "git_dirty": str(dirty).lower(),
        "mlflow.source.git.commit": commit,
    }


def run_params(config: Config) -> dict[str, str]:
    """The flattened resolved config, dotted keys, URIs masked."""
    params = flatten(to_dict(config))
    params.pop("resume", None)
    params.pop("tags", None)
    return {k: str(v) for k, v in params.items() if not k.startswith("tags.")}

"""MLflow tracking: every run (by hand or from a sweep) becomes an MLflow run.

Metrics are queued by the training loop and sent by a background thread in batches
(``log_batch``), so the loop never waits for the store. If a tracking server goes away
mid-run, training goes on: the thread warns once, keeps the queue and retries.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path

from tatd3.config import Config, flatten, to_dict
from tatd3.errors import UserError
from tatd3.logger import RunLogger
from tatd3.masking import has_password, mask_text, mask_uri, sqlite_file
from tatd3.run import CHECKPOINTS, RunPaths

FLUSH_SECONDS = 2.0
MAX_BATCH = 1000  # MLflow's log_batch limit on metrics per call
# A resume whose replay differs from what the killed process had sent (another CPU type or
# torch build: GEMM and bf16 results differ) logs this metric at step S (the checkpoint's env
# step) with timestamp T (when the resumed process started): the run's points with a step
# after S sent before T are superseded, and readers drop them (``live_points``). MLflow cannot
# delete single metric points, so the superseded ones stay in the store, and its own charts
# show both.
RESUMED_KEY = "tatd3/resumed_at_step"
# Wall-clock metrics differ on every replay: a resume checks their steps, not their values.
UNCHECKED_KEYS = frozenset({"train/steps_per_s"})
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
    """An ``MlflowClient`` for ``uri``; for a database store (sqlite, PostgreSQL), one whose
    calls a Ctrl-C or SIGTERM does not cut in half (``tatd3.process.uninterrupted``): an
    interrupted sqlite write keeps the file locked, and the runs could not be closed."""
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=uri)
    if "://" not in uri or uri.startswith(("http://", "https://", "file:", "databricks")):
        return client
    from tatd3.process import UninterruptedCalls

    return UninterruptedCalls(client)


def _configure_mlflow_env(uri: str) -> None:
    # MLflow prints "View run at <uri>" with the password in it: never for such a URI.
    if has_password(uri):
        os.environ["MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT"] = "true"
    # MLflow's default retries back off for minutes; a down server should cost seconds.
    os.environ.setdefault("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "2")
    os.environ.setdefault("MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR", "1")
    os.environ.setdefault("MLFLOW_HTTP_REQUEST_TIMEOUT", "10")


def check_reachable(uri: str) -> None:
    """Refuse to start when an HTTP tracking server does not answer ``/health``."""
    if not uri.startswith(("http://", "https://")):
        db = sqlite_file(uri)
        if db is not None:
            parent = db.resolve().parent
            if not parent.is_dir():
                raise UserError(f"tracking.uri={uri!r}: folder {parent} does not exist")
        return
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


def artifact_location(uri: str, experiment: str) -> str | None:
    """For a sqlite store, artifacts go in ``mlartifacts/`` beside the database file."""
    db = sqlite_file(uri)
    if db is not None:
        return (db.resolve().parent / "mlartifacts" / experiment).as_uri()
    return None  # a server decides (its --artifacts-destination)


# The MLflow UI opens an experiment in its model-training view (the runs table) only when
# this tag says so; otherwise it shows its GenAI (traces) view.
EXPERIMENT_KIND = ("mlflow.experimentKind", "custom_model_development")


def get_or_create_experiment(client, uri: str, name: str) -> str:
    """Experiment id for ``name``, created on first use, tagged as model development."""
    exp = client.get_experiment_by_name(name)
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
    if exp is None or exp.tags.get(EXPERIMENT_KIND[0]) != EXPERIMENT_KIND[1]:
        client.set_experiment_tag(exp_id, *EXPERIMENT_KIND)
    return exp_id


def default_run_name(config: Config) -> str:
    """``tatd3-BipedalWalker-v3-s0`` (``td3-...`` for one actor): what the run is."""
    algo = "td3" if config.agent.n_actors == 1 else "tatd3"
    return f"{algo}-{config.env.id}-s{config.train.seed}"


def run_note(command: str, params: dict[str, str]) -> str:
    """``mlflow.note.content``: the command that started the run, and any sampled values."""
    lines = [f"`{command}`"] if command else []
    if params:
        lines += ["", "sampled values:", *[f"- {k} = {v}" for k, v in params.items()]]
    return "\n".join(lines)


def git_tags() -> dict[str, str]:
    """Commit and dirty flag of the source tree, when it is a git checkout."""

    def git(*args: str) -> str:
        return subprocess.run(
            ["git", *args], cwd=SOURCE_ROOT, capture_output=True, text=True, timeout=10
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
    params["tracking.uri"] = mask_uri(params.get("tracking.uri"))
    params.pop("resume", None)
    params.pop("tags", None)
    return {k: str(v) for k, v in params.items() if not k.startswith("tags.")}


CREATE_TOKEN = "tatd3.create_token"


def _tries(retry_s: float):
    """Yield once per try: now, then after waits of 1 s doubling to 15 s while ``retry_s``
    lasts (``retry_s`` <= 0: one try)."""
    deadline, wait = time.monotonic() + retry_s, 1.0
    yield
    while time.monotonic() + wait <= deadline:
        time.sleep(wait)
        yield
        wait = min(wait * 2, 15.0)


class TrackingUnavailable(RuntimeError):
    """The tracking store did not answer while a run was being created (message masked)."""


class MlflowLogger(RunLogger):
    """A :class:`RunLogger` that writes one MLflow run (or continues one on resume)."""

    def __init__(
        self,
        config: Config,
        run_dir: Path,
        run_id: str | None = None,
        parent_run_id: str | None = None,
        extra_tags: dict[str, str] | None = None,
        retry_s: float = 0.0,
    ) -> None:
        """``retry_s`` > 0 (sweep trials): a store that does not answer while the run is
        created (a server restart) is retried for that long, then :class:`TrackingUnavailable`;
        0: an unreachable server is refused at once (one line)."""

        uri = config.tracking.uri
        _configure_mlflow_env(uri)
        if retry_s <= 0:
            check_reachable(uri)
        self.config = config
        self._retry_s = float(retry_s)
        self.run_dir = Path(run_dir)
        self.client = mlflow_client(uri)
        self._queue: list = []
        self._lock = threading.Lock()
        self._send_lock = threading.Lock()  # one sender at a time: sync() waits for the thread
        self._warned = False
        # A resumed run: what the store holds of it (live points), the points the replay
        # after the checkpoint must reproduce (key -> [(step, value)], in order), how far each
        # key's replay got, and the replayed points held back while they match.
        self._sent: dict[str, list[tuple[int, float]]] = {}
        self._replay: dict[str, list[tuple[int, float]]] = {}
        self._replayed: dict[str, int] = {}
        self._held: list = []
        self._resume_step = -1
        self._skip_until: dict[str, int] = {}
        self._started_ms = int(time.time() * 1000)
        self._status_before: str | None = None  # a continued run's, before it was opened

        def start() -> str:
            if run_id is None:
                return self._create_run(parent_run_id, extra_tags or {})
            self.run_id = run_id
            before = self.client.get_run(run_id)
            self._status_before = before.info.status
            self.client.update_run(run_id, status="RUNNING")
            if "error" in before.data.tags:  # why the last process stopped: no longer the run's
                self.client.delete_tag(run_id, "error")
            self._sent = self._live_history()
            # Until the checkpoint's step is known (resumed_from), nothing is sent at or
            # before a key's last step in the store: never a replay check from step 0.
            self._skip_until = {k: p[-1][0] for k, p in self._sent.items() if p}
            return run_id

        self.run_id = start() if retry_s <= 0 else self._retrying(start, retry_s)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._flush_loop, name="mlflow-flush", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------ setup
    def _create_run(self, parent_run_id: str | None, extra_tags: dict[str, str]) -> str:
        from mlflow.entities import Param

        cfg = self.config
        exp_id = get_or_create_experiment(self.client, cfg.tracking.uri, cfg.tracking.experiment)
        tags = {
            "env_id": cfg.env.id,
            "n_actors": str(cfg.agent.n_actors),
            "seed": str(cfg.train.seed),
            "run_dir": str(self.run_dir.resolve()),
            **git_tags(),
            **{k: str(v) for k, v in cfg.tags.items()},
            **{k: mask_text(str(v)) for k, v in extra_tags.items()},
        }
        if parent_run_id:
            tags["mlflow.parentRunId"] = parent_run_id
        command = tags.get("command", "")
        sampled = {k.removeprefix("param."): v for k, v in tags.items() if k.startswith("param.")}
        tags["mlflow.note.content"] = run_note(command, sampled)
        tags["mlflow.source.name"] = " ".join(command.split()[:2]) or "tatd3"
        tags["mlflow.source.type"] = "LOCAL"
        given = tags.pop("run_name", None)  # the caller's name for what the run is
        name = cfg.tracking.run_name or given or default_run_name(cfg)
        token = getattr(self, "_token", None)
        found = []
        if token:  # a try whose answer was lost may have created the run already
            tags[CREATE_TOKEN] = token
            found = self.client.search_runs(
                [exp_id], filter_string=f"tags.`{CREATE_TOKEN}` = '{token}'", max_results=1
            )
        run = found[0] if found else self.client.create_run(exp_id, tags=tags, run_name=name)
        params = [Param(k, v[:6000]) for k, v in run_params(cfg).items()]
        for i in range(0, len(params), 100):
            self.client.log_batch(run.info.run_id, params=params[i : i + 100])
        return run.info.run_id

    def _retrying(self, start, retry_s: float) -> str:
        # A run half made by a failed try would be a second run for one trial: each try
        # first looks for the run an earlier try created (tagged with a token).
        import uuid

        self._token = uuid.uuid4().hex
        failure = None
        for _ in _tries(retry_s):
            try:
                return start()
            except Exception as exc:
                if failure is None:
                    print(
                        f"tatd3: MLflow at {mask_uri(self.config.tracking.uri)} did not answer "
                        f"({type(exc).__name__}); retrying for up to {retry_s:.0f} s",
                        file=sys.stderr,
                    )
                failure = exc
        raise TrackingUnavailable(
            f"MLflow at {mask_uri(self.config.tracking.uri)} did not answer for "
            f"{retry_s:.0f} s ({type(failure).__name__})"
        )

    def _live_history(self) -> dict[str, list[tuple[int, float]]]:
        """The run's points in the store, less any an earlier resume superseded."""
        run = self.client.get_run(self.run_id)
        markers = resume_markers(self.client, self.run_id)
        return {
            key: sorted(
                (m.step, m.value)
                for m in live_points(self.client.get_metric_history(self.run_id, key), markers)
            )
            for key in run.data.metrics
            if key != RESUMED_KEY
        }

    def resumed_from(self, step: int) -> None:
        """The run goes on from its checkpoint at env step ``step``: what the killed process
        sent after it is what an exact replay logs again, so those points are held back while
        they match; at the first that does not, the run is marked (``RESUMED_KEY``) and sends
        them all."""
        self._resume_step = int(step)
        self._skip_until = {}
        self._replay = {
            key: [(s, v) for s, v in points if s > step] for key, points in self._sent.items()
        }
        self._replay = {key: points for key, points in self._replay.items() if points}
        self._replayed = dict.fromkeys(self._replay, 0)
        self._held = []

    def _check_replay(self, batch: list) -> list:
        """The points of ``batch`` to send now."""
        send, held = [], []
        for m in batch:
            points, i = self._replay.get(m.key), self._replayed.get(m.key, 0)
            if points is None or i == len(points):
                send.append(m)  # after what the killed process sent of this key
                continue
            step, value = points[i]
            if m.step != step or not (m.key in UNCHECKED_KEYS or _same(m.value, value)):
                return self._diverged(batch)
            self._replayed[m.key] = i + 1
            held.append(m)
        self._held.extend(held)
        if all(self._replayed[k] == len(p) for k, p in self._replay.items()):
            self._replay, self._held = {}, []  # an exact replay: the store had all of it
        return send

    def _diverged(self, batch: list) -> list:
        from mlflow.entities import Metric

        s, t = self._resume_step, self._started_ms
        out = [Metric(RESUMED_KEY, float(s), t, s), *self._held, *batch]
        self._replay, self._held = {}, []
        when = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(t / 1000))
        self.set_tags(
            {
                "tatd3.superseded": f"points after env step {s} sent before {when} UTC (by the "
                f"killed process; this resume's replay differed); readers drop them"
            }
        )
        return out

    # ------------------------------------------------------------ metrics
    def log_metrics(self, metrics: dict[str, float], step: int) -> None:
        from mlflow.entities import Metric

        now = int(time.time() * 1000)
        batch = [Metric(key, float(value), now, step) for key, value in metrics.items()]
        if self._replay:
            batch = self._check_replay(batch)
        elif self._skip_until:
            batch = [m for m in batch if m.step > self._skip_until.get(m.key, -1)]
        with self._lock:
            self._queue.extend(batch)

    def _flush_loop(self) -> None:
        while not self._stop.wait(FLUSH_SECONDS):
            self.flush()

    def sync(self) -> None:
        # A store known to be down is not waited for: training goes on, the thread retries.
        if not self._warned:
            self.flush()

    def flush(self) -> bool:
        """Send queued metrics; on failure keep them for the next try and warn once."""
        with self._send_lock:
            return self._send()

    def _send(self) -> bool:
        pending: list = []
        sent = 0
        try:
            with self._lock:
                pending, self._queue = self._queue, []
            while sent < len(pending):
                chunk = pending[sent : sent + MAX_BATCH]
                self.client.log_batch(self.run_id, metrics=chunk)
                sent += len(chunk)
        except BaseException as exc:
            # What was not confirmed goes back to the queue, also on Ctrl-C or SIGTERM in
            # the middle of a send (``sync`` runs on the main thread, where signals land):
            # ``finish`` sends it then. A chunk the store took before the interrupt is sent
            # again, and the store keeps one copy of a metric it already has.
            with self._lock:
                self._queue = pending[sent:] + self._queue
            if not isinstance(exc, Exception):
                raise
            self._lost(exc)
            return False
        if self._warned and pending:
            print("tatd3: MLflow reachable again; queued metrics sent", file=sys.stderr)
            self._warned = False
        return True

    def _lost(self, exc: Exception) -> None:
        """Warn once per outage, whichever call (metrics, artifact, close) first finds it."""
        if not self._warned:
            self._warned = True
            warnings.warn(
                f"MLflow at {mask_uri(self.config.tracking.uri)} is unreachable "
                f"({type(exc).__name__}); training goes on and metrics are retried",
                stacklevel=2,
            )

    # ------------------------------------------------------------ artifacts
    def log_artifact(self, path: Path, artifact_path: str | None = None) -> None:
        """Upload a file; if the store is unreachable the file stays in the run dir only."""
        try:
            self.client.log_artifact(self.run_id, str(path), artifact_path)
        except Exception as exc:
            self._lost(exc)
            print(
                f"tatd3: could not upload {path} to MLflow ({type(exc).__name__}); "
                "it stays in the run directory",
                file=sys.stderr,
            )

    def log_run_outputs(self, run_dir: Path) -> None:
        """Upload what the run wrote: config, summary, best/final checkpoints, figure, video."""
        paths = RunPaths(run_dir)
        config_yaml = paths.config if paths.config.exists() else paths.hydra / "config.yaml"
        for path in (config_yaml, paths.summary, paths.curve, paths.video):
            if path.exists():
                self.log_artifact(path)
        for path in (paths.best, paths.final):
            if path.exists():
                self.log_artifact(path, CHECKPOINTS)

    def set_tags(self, tags: dict[str, str]) -> None:
        """Set tags (masked); a store that is gone costs the tags, not the run."""
        from mlflow.entities import RunTag

        for _ in _tries(self._retry_s):
            try:
                self.client.log_batch(
                    self.run_id, tags=[RunTag(k, mask_text(str(v))) for k, v in tags.items()]
                )
                return
            except Exception as exc:
                self._lost(exc)

    # ------------------------------------------------------------ end
    def leave(self) -> None:
        """Put back the status the run had before this process opened it (update_run keeps
        its end time), for a population member that takes no more steps after a resume."""
        self._stop.set()
        self._thread.join(timeout=30)
        before = self._status_before
        if before is None or before == "RUNNING":
            return
        for _ in _tries(self._retry_s):
            try:
                self.client.update_run(self.run_id, status=before)
                return
            except Exception as exc:
                self._lost(exc)
        print(
            f"tatd3: could not set MLflow run {self.run_id} back to {before}; it shows RUNNING",
            file=sys.stderr,
        )

    def finish(self, status: str, error: str | None = None) -> None:
        """Flush, record the error (masked) and close the run with ``status``."""
        self._stop.set()
        self._thread.join(timeout=30)
        # A sweep's trial waits out a server restart (retry_s) so that its run is not left
        # RUNNING; a plain run tries once and says so.
        closed = sent = False
        failure = None
        for _ in _tries(self._retry_s):
            sent = self.flush()
            try:
                if error:
                    self.client.set_tag(self.run_id, "error", mask_text(error)[:5000])
                self.client.set_terminated(self.run_id, status=status)
                closed = True
            except Exception as exc:
                self._lost(exc)
                failure = exc
            if closed and sent:
                break
        if not closed:
            print(
                f"tatd3: could not close MLflow run {self.run_id} as {status} "
                f"({type(failure).__name__})",
                file=sys.stderr,
            )
            return
        if not sent:
            print(f"tatd3: {len(self._queue)} metrics could not be sent to MLflow", file=sys.stderr)


# --------------------------------------------------------------------------- sweeps
def start_study_run(
    uri: str,
    experiment: str,
    study: str,
    spec_path: Path,
    storage: str,
    n_trials: int,
    command: str = "",
) -> str:
    """The study's parent run: created once, reopened when the sweep is resumed."""
    _configure_mlflow_env(uri)
    check_reachable(uri)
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
            "command": mask_text(command),
            "mlflow.note.content": run_note(mask_text(command), {}),
            "mlflow.source.name": "tatd3 sweep",
            "mlflow.source.type": "LOCAL",
            **git_tags(),
        }
        run_id = client.create_run(exp_id, tags=tags, run_name=f"sweep-{study}").info.run_id
        client.log_param(run_id, "storage", mask_uri(storage))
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
                print(
                    f"tatd3 sweep: could not log the study's history to MLflow "
                    f"({type(exc).__name__}); retrying at the next poll",
                    file=sys.stderr,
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
        print(f"tatd3: could not close MLflow run {run_id} ({type(exc).__name__})", file=sys.stderr)


def close_orphan_trial_runs(uri: str, parent_run_id: str, live_trials: set[int]) -> int:
    """Runs of trials whose worker died stay RUNNING in MLflow: close them as KILLED."""
    client = mlflow_client(uri)
    parent = client.get_run(parent_run_id)
    children = client.search_runs(
        [parent.info.experiment_id],
        filter_string=(
            f"tags.mlflow.parentRunId = '{parent_run_id}' and attributes.status = 'RUNNING'"
        ),
    )
    closed = 0
    for run in children:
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
            print(
                f"tatd3: could not close MLflow run {run_id} ({type(exc).__name__})",
                file=sys.stderr,
            )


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
    from mlflow.entities import Metric, Param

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
        params = [Param(k, v) for k, v in r.data.params.items()]
        for i in range(0, len(params), 100):
            dst.log_batch(new.info.run_id, params=params[i : i + 100])
        given = (replace or {}).get(r.info.run_id, {})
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
            dst.log_batch(new.info.run_id, metrics=metrics[i : i + 1000])
        dst.set_terminated(new.info.run_id, status=r.info.status, end_time=r.info.end_time)
    return copies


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

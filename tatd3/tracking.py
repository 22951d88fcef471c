"""MLflow tracking: every run (by hand or from a sweep) becomes an MLflow run.

Metrics are queued by the training loop and sent by a background thread in batches
(``log_batch``), so the loop never waits for the store. If a tracking server goes away
mid-run, training goes on: the thread warns once, keeps the queue and retries.
"""

from __future__ import annotations

import threading
import time
import warnings
from pathlib import Path

from tatd3 import notices
from tatd3.config import Config
from tatd3.logger import NullLogger, RunLogger
from tatd3.masking import mask_uri
from tatd3.run import CHECKPOINTS, RunPaths
from tatd3.tracking_store import (
    RESUMED_KEY,
    _same,
    default_run_name,
    get_or_create_experiment,
    git_tags,
    live_points,
    mlflow_client,
    resume_markers,
    run_note,
    run_params,
    unused_run_name,
)
from tatd3.tracking_uri import check_reachable, configure_mlflow_env

FLUSH_SECONDS = 2.0
MAX_BATCH = 1000  # MLflow's log_batch limit on metrics per call
# Wall-clock metrics differ on every replay: a resume checks their steps, not their values.
UNCHECKED_KEYS = frozenset({"train/steps_per_s"})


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
        experiment: str | None = None,
    ) -> None:
        """``retry_s`` > 0 (sweep trials): a store that does not answer while the run is
        created (a server restart) is retried for that long, then :class:`TrackingUnavailable`;
        0: an unreachable server is refused at once (one line)."""

        uri = config.tracking.uri
        configure_mlflow_env(uri)
        if retry_s <= 0:
            check_reachable(uri)
        self.config = config
        self.experiment = experiment or config.tracking.experiment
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
            return self._reopen_run(run_id)

        self.run_id = start() if retry_s <= 0 else self._retrying(start, retry_s)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._flush_loop, name="mlflow-flush", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------ setup
    def _reopen_run(self, run_id: str) -> str:
        """Open a run again to continue it (a resume): RUNNING, its last error cleared, and
        what the store holds of it read back for the replay check."""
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

    def _create_run(self, parent_run_id: str | None, extra_tags: dict[str, str]) -> str:
        from mlflow.entities import Param

        cfg = self.config
        exp_id = get_or_create_experiment(self.client, cfg.tracking.uri, self.experiment)
        tags = {
            "env_id": cfg.env.id,
            "n_actors": str(cfg.agent.n_actors),
            "seed": str(cfg.train.seed),
            "run_dir": str(self.run_dir.resolve()),
            **git_tags(),
            **{k: str(v) for k, v in cfg.tags.items()},
            **{k: str(v) for k, v in extra_tags.items()},
        }
        if parent_run_id:
            tags["mlflow.parentRunId"] = parent_run_id
        command = tags.get("command", "")
        sampled = {k.removeprefix("param."): v for k, v in tags.items() if k.startswith("param.")}
        tags["mlflow.note.content"] = run_note(command, sampled)
        tags["mlflow.source.name"] = " ".join(command.split()[:2]) or "tatd3"
        tags["mlflow.source.type"] = "LOCAL"
        given = tags.pop("run_name", None)  # the caller's name for what the run is
        name = cfg.tracking.run_name or given
        token = getattr(self, "_token", None)
        found = []
        if token:  # a try whose answer was lost may have created the run already
            tags[CREATE_TOKEN] = token
            found = self.client.search_runs(
                [exp_id], filter_string=f"tags.`{CREATE_TOKEN}` = '{token}'", max_results=1
            )
        if not name and not found:
            default = default_run_name(cfg, self._started_ms / 1000)
            name = unused_run_name(self.client, exp_id, default)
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
                    notices.warn(
                        f"tatd3: MLflow at {mask_uri(self.config.tracking.uri)} did not answer "
                        f"({type(exc).__name__}); retrying for up to {retry_s:.0f} s"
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
            notices.warn("tatd3: MLflow reachable again; queued metrics sent")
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
            notices.warn(
                f"tatd3: could not upload {path} to MLflow ({type(exc).__name__}); "
                "it stays in the run directory"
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
        self.set_result({}, tags)

    def set_result(self, metrics: dict[str, float], tags: dict[str, str]) -> None:
        """Metrics at step 0 and tags, in one batch (a finished run's too)."""
        from mlflow.entities import Metric, RunTag

        now = int(time.time() * 1000)
        batch = {
            "metrics": [Metric(k, float(v), now, 0) for k, v in metrics.items()],
            "tags": [RunTag(k, str(v)) for k, v in tags.items()],
        }
        for _ in _tries(self._retry_s):
            try:
                self.client.log_batch(self.run_id, **batch)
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
        notices.warn(
            f"tatd3: could not set MLflow run {self.run_id} back to {before}; it shows RUNNING"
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
                    self.client.set_tag(self.run_id, "error", error[:5000])
                self.client.set_terminated(self.run_id, status=status)
                closed = True
            except Exception as exc:
                self._lost(exc)
                failure = exc
            if closed and sent:
                break
        if not closed:
            notices.warn(
                f"tatd3: could not close MLflow run {self.run_id} as {status} "
                f"({type(failure).__name__})"
            )
            return
        if not sent:
            notices.warn(f"tatd3: {len(self._queue)} metrics could not be sent to MLflow")


def make_logger(
    config: Config,
    run_dir: Path,
    *,
    run_id: str | None = None,
    parent_run_id: str | None = None,
    tags: dict[str, str] | None = None,
    retry_s: float = 0.0,
    experiment: str | None = None,
) -> RunLogger:
    """The tracker of a run: an MLflow run when ``tracking.enabled``, else :class:`NullLogger`.

    ``run_id`` continues an existing MLflow run (resume); ``parent_run_id`` nests the run
    under another; ``experiment`` puts a new run there instead of ``tracking.experiment`` (a
    study's trials: the study's experiment); ``retry_s`` > 0 rides out a tracking server's
    restart while the run is created (sweep trials), else an unreachable server is refused
    at once.
    """
    if not config.tracking.enabled:
        return NullLogger()
    return MlflowLogger(
        config,
        run_dir,
        run_id=run_id,
        parent_run_id=parent_run_id,
        extra_tags=tags or {},
        retry_s=retry_s,
        experiment=experiment,
    )

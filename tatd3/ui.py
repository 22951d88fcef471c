"""``tatd3 ui``: MLflow's UI on the tracking store and optuna-dashboard on the study storage,
on 127.0.0.1 and free ports, with the two links to open; Ctrl-C or SIGTERM stops both.

    tatd3 ui                                   # sqlite:///mlflow.db and sqlite:///optuna.db here
    tatd3 ui tracking.uri=sqlite:///experiments/results/future_work/mlflow.db \\
        storage=sqlite:///experiments/results/future_work/optuna.db

The MLflow link opens the runs table in MLflow's model-training view (MLflow 3 opens a new
browser on its GenAI view otherwise). A tracking server (``http://``) is linked, not started.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from tatd3.command import parse_kv
from tatd3.errors import UserError
from tatd3.masking import sqlite_file

UI_KEYS = {"tracking.uri": "", "storage": "", "experiment": "tatd3", "timeout": 120}
HOST = "127.0.0.1"


def cmd_ui(args: list[str], command_line: str = "tatd3 ui") -> int:
    """tatd3 ui [tracking.uri= storage= experiment=tatd3 timeout=120]"""
    if any(a in ("-h", "--help") for a in args):
        print(__doc__)
        return 0
    opts = parse_kv(args, UI_KEYS, "ui")
    if opts["timeout"] < 1:
        raise UserError(f"timeout={opts['timeout']} is invalid; allowed: seconds, an integer >= 1")
    if not opts["experiment"].strip():
        raise UserError("experiment='' is invalid; allowed: an MLflow experiment's name")
    from tatd3.analysis import tracking_uri
    from tatd3.sweep.study import DEFAULT_STORAGE

    uri = tracking_uri(opts["tracking.uri"] or None)  # a missing store: one line
    storage = opts["storage"] or DEFAULT_STORAGE
    dashboard = _dashboard_command(storage)
    servers = Servers()
    direction = _study_direction(storage, opts["experiment"]) if dashboard else None
    try:
        servers.stop_on_signals()
        links = servers.mlflow(uri, opts["experiment"], opts["timeout"], direction)
        for name, link in links:
            print(f"{name + ':':17s} {link}")
        if dashboard is not None:
            base = servers.dashboard(dashboard, storage, opts["timeout"])
            print(f"optuna-dashboard: {_study_page(base, opts['experiment'])}")
        print("Ctrl-C stops them.", flush=True)
        servers.wait()
    except KeyboardInterrupt:
        pass
    finally:
        servers.stop()
    return 0


def _dashboard_command(storage: str) -> list[str] | None:
    """optuna-dashboard's command (the storage goes in by :meth:`Servers.dashboard`); None
    (and one line) where ``storage`` holds nothing to show; a one-line error where it is not
    installed."""
    import shutil

    exe = shutil.which("optuna-dashboard") or str(
        Path(sys.executable).with_name("optuna-dashboard")
    )
    if not Path(exe).is_file():
        raise UserError("optuna-dashboard is not installed; allowed: pip install -e '.[dashboard]'")
    db = sqlite_file(storage)
    if db is not None and not db.is_file():
        print(f"no study storage at {storage}: optuna-dashboard is not started (storage=<url>)")
        return None
    return [exe, "--host", HOST]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as s:
        s.bind((HOST, 0))
        return s.getsockname()[1]


class Servers:
    """The UI processes this command started, and how to stop every one of them."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen] = []

    def stop_on_signals(self) -> None:
        """SIGTERM, and SIGHUP (its terminal or ssh connection closed), stop the servers as
        Ctrl-C does: they run in sessions of their own, which no signal to this one reaches."""

        def stop(signum, frame) -> None:
            raise KeyboardInterrupt

        signal.signal(signal.SIGTERM, stop)
        signal.signal(signal.SIGHUP, stop)

    def mlflow(
        self, uri: str, experiment: str, timeout: float, direction: str | None = None
    ) -> list[tuple[str, str]]:
        """Start ``mlflow ui`` on ``uri`` (not for a tracking server: it is linked); the
        links to ``experiment``'s pages (:func:`mlflow_links`)."""
        if uri.startswith(("http://", "https://")):
            return mlflow_links(uri.rstrip("/"), uri, experiment, direction)
        port = free_port()
        # No job runner: MLflow 3's starts 8 huey consumers that take ~0.6 of a core idle.
        # The store's URI goes by the environment, not the argv (a password in it).
        env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false",
               "MLFLOW_BACKEND_STORE_URI": uri}  # fmt: skip
        mlflow = str(Path(sys.executable).with_name("mlflow"))
        self._start([mlflow, "ui", "--host", HOST, "--port", str(port), "--workers", "1"], env)
        base = f"http://{HOST}:{port}"
        self._wait_for(f"{base}/health", "mlflow ui", timeout)
        return mlflow_links(base, uri, experiment, direction)

    def dashboard(self, command: list[str], storage: str, timeout: float) -> str:
        """Start optuna-dashboard on ``storage``. The storage URL goes in a config file that
        only this user can read, removed once the server answers, not in the argv, which
        ``ps`` shows every user (a database password in it)."""
        import json
        import tempfile

        port = free_port()
        fd, config = tempfile.mkstemp(prefix="tatd3-dashboard-", suffix=".toml")  # mode 0600
        try:
            with os.fdopen(fd, "w") as f:  # a JSON string is a TOML basic string
                f.write(f"[optuna_dashboard]\nstorage = {json.dumps(storage)}\n")
            self._start([*command, "--port", str(port), "--from-config", config], dict(os.environ))
            base = f"http://{HOST}:{port}/"
            self._wait_for(base, "optuna-dashboard", timeout)
        finally:
            os.unlink(config)
        return base

    def _start(self, command: list[str], env: dict) -> None:
        self.procs.append(
            subprocess.Popen(
                command,
                env=env,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
                start_new_session=True,  # its own group: stopped whole, workers too
            )  # fmt: skip
        )

    def _wait_for(self, url: str, what: str, timeout: float) -> None:
        import requests

        proc = self.procs[-1]
        deadline = time.time() + timeout
        while time.time() < deadline:
            if proc.poll() is not None:
                raise UserError(f"{what} exited at start (code {proc.returncode})")
            try:
                if requests.get(url, timeout=2).ok:
                    return
            except requests.RequestException:
                pass
            time.sleep(0.5)
        raise UserError(f"{what} did not answer within {timeout:.0f} s; allowed: timeout=<s>")

    def wait(self) -> None:
        """Until a server ends (or a signal comes)."""
        while all(p.poll() is None for p in self.procs):
            time.sleep(0.5)

    def stop(self) -> None:
        """SIGTERM to each server's process group, SIGKILL after 10 s: nothing is left."""
        for proc in self.procs:
            _signal_group(proc, signal.SIGTERM)
        deadline = time.time() + 10
        for proc in self.procs:
            try:
                proc.wait(timeout=max(0.1, deadline - time.time()))
            except subprocess.TimeoutExpired:
                pass
            _signal_group(proc, signal.SIGKILL)
            proc.wait()


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)
    except ProcessLookupError:
        pass


# Keys of a shared view's state that only the chart view uses: such a view opens on charts.
CHART_VIEW_KEYS = ("chartsSearchFilter", "hideEmptyCharts", "useGroupedValuesInCharts")
SHARED_VIEW_TAG = "mlflow.sharedViewState."


def mlflow_links(
    base: str, uri: str, experiment: str, direction: str | None = None
) -> list[tuple[str, str]]:
    """(name, link) for ``experiment`` (the first experiment if none has that name) in
    MLflow's model-training view: its runs table, and its charts, each best ``objective``
    first when the experiment is a study's (``direction``: the study's); then each view
    saved in it (MLflow's "Share" view, an experiment tag), on charts where its state is
    a chart view's. MLflow keeps the table or chart mode in the link only, not in a view."""
    import json
    from urllib.parse import quote

    from tatd3.tracking_store import mlflow_client

    client = mlflow_client(uri)
    found = client.get_experiment_by_name(experiment)
    if found is None:
        names = client.search_experiments(max_results=1)
        found = names[0] if names else None
    if found is None:
        return [("MLflow", f"{base}/#/experiments?workflowType=machine_learning")]
    page = f"{base}/#/experiments/{found.experiment_id}/runs?workflowType=machine_learning"
    runs = page
    if direction is not None:
        ascending = "true" if direction == "minimize" else "false"
        runs += f"&orderByKey={quote('metrics.`objective`', safe='')}&orderByAsc={ascending}"
    links = [("MLflow", runs), ("MLflow charts", f"{runs}&compareRunsMode=CHART")]
    for key, value in sorted(found.tags.items()):
        if not key.startswith(SHARED_VIEW_TAG):
            continue
        name = key.removeprefix(SHARED_VIEW_TAG)
        try:
            state = json.loads(value)
        except ValueError:
            state = {}
        mode = "&compareRunsMode=CHART" if any(k in state for k in CHART_VIEW_KEYS) else ""
        links.append((f"MLflow view {name}", f"{page}&viewStateShareKey={quote(name)}{mode}"))
    return links


def _study_direction(storage: str, study: str) -> str | None:
    """``maximize`` or ``minimize`` where ``storage`` holds a study named ``study`` (its
    runs then have an ``objective`` to sort by), else None."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    try:
        summaries = optuna.get_all_study_summaries(storage, include_best_trial=False)
    except Exception:  # a storage optuna-dashboard will show or refuse itself
        return None
    for summary in summaries:
        if summary.study_name == study:
            return summary.directions[0].name.lower()
    return None


def _study_page(base: str, study: str) -> str:
    """optuna-dashboard's page of ``study`` where it shows one of that name, else its list."""
    import requests

    try:
        listed = requests.get(f"{base}api/studies", timeout=10).json()["study_summaries"]
    except (requests.RequestException, ValueError, KeyError):
        return base
    for summary in listed:
        if summary.get("study_name") == study:
            return f"{base}dashboard/studies/{summary['study_id']}"
    return base


def look_hint(
    tracking_uri: str | None, storage: str | None = None, experiment: str | None = None
) -> str:
    """The line that ends ``tatd3 train`` and ``tatd3 sweep``: how to look at what they made
    (a study: its own MLflow experiment)."""
    from tatd3.config import DEFAULT_TRACKING_URI

    args = []
    default_uri = os.environ.get("MLFLOW_TRACKING_URI") or DEFAULT_TRACKING_URI
    if tracking_uri and tracking_uri != default_uri:
        args.append(f"tracking.uri={tracking_uri}")
    if storage:
        from tatd3.sweep.study import DEFAULT_STORAGE

        if storage != DEFAULT_STORAGE:
            args.append(f"storage={storage}")
    if experiment:
        args.append(f"experiment={experiment}")
    return "look at it: " + " ".join(["tatd3 ui", *args])

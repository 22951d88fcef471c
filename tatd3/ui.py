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
    from tatd3.analysis import tracking_uri
    from tatd3.sweep.study import DEFAULT_STORAGE

    uri = tracking_uri(opts["tracking.uri"] or None)  # a missing store: one line
    storage = opts["storage"] or DEFAULT_STORAGE
    dashboard = _dashboard_command(storage)
    servers = Servers()
    try:
        servers.stop_on_signals()
        mlflow_link = servers.mlflow(uri, opts["experiment"], opts["timeout"])
        print(f"MLflow:           {mlflow_link}")
        if dashboard is not None:
            print(f"optuna-dashboard: {servers.dashboard(dashboard, opts['timeout'])}")
        print("Ctrl-C stops them.", flush=True)
        servers.wait()
    except KeyboardInterrupt:
        pass
    finally:
        servers.stop()
    return 0


def _dashboard_command(storage: str) -> list[str] | None:
    """optuna-dashboard's command for ``storage``; None (and one line) where it has no
    storage to show; a one-line error where it is not installed."""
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
    return [exe, storage, "--host", HOST]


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
        def stop(signum, frame) -> None:
            raise KeyboardInterrupt

        signal.signal(signal.SIGTERM, stop)

    def mlflow(self, uri: str, experiment: str, timeout: float) -> str:
        """Start ``mlflow ui`` on ``uri`` (not for a tracking server: it is linked); the link
        to the runs table of ``experiment``."""
        if uri.startswith(("http://", "https://")):
            return _runs_link(uri.rstrip("/"), uri, experiment)
        port = free_port()
        # No job runner: MLflow 3's starts 8 huey consumers that take ~0.6 of a core idle.
        # The store's URI goes by the environment, not the argv (a password in it).
        env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false",
               "MLFLOW_BACKEND_STORE_URI": uri}  # fmt: skip
        mlflow = str(Path(sys.executable).with_name("mlflow"))
        self._start([mlflow, "ui", "--host", HOST, "--port", str(port), "--workers", "1"], env)
        base = f"http://{HOST}:{port}"
        self._wait_for(f"{base}/health", "mlflow ui", timeout)
        return _runs_link(base, uri, experiment)

    def dashboard(self, command: list[str], timeout: float) -> str:
        port = free_port()
        self._start([*command, "--port", str(port)], dict(os.environ))
        base = f"http://{HOST}:{port}/"
        self._wait_for(base, "optuna-dashboard", timeout)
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


def _runs_link(base: str, uri: str, experiment: str) -> str:
    """The runs table of ``experiment`` (the first experiment if it has none of that name)
    in MLflow's model-training view."""
    from tatd3.tracking import mlflow_client

    client = mlflow_client(uri)
    found = client.get_experiment_by_name(experiment)
    if found is None:
        names = client.search_experiments(max_results=1)
        found = names[0] if names else None
    where = f"experiments/{found.experiment_id}/runs" if found else "experiments"
    return f"{base}/#/{where}?workflowType=machine_learning"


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

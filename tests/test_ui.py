"""``tatd3 ui``: MLflow's UI and optuna-dashboard on real stores, their links, and nothing left
running after SIGTERM."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import time

import pytest
import requests
from conftest import TATD3, _one_thread_env, refused


def _stores(tmp_path):
    """A real MLflow sqlite store with one run in experiment ``tatd3``, and a real Optuna
    sqlite storage with one study."""
    import optuna
    from mlflow.tracking import MlflowClient

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = MlflowClient(tracking_uri=uri)
    exp = client.create_experiment("s")  # the study's own experiment, as a sweep makes it
    client.set_terminated(client.create_run(exp, run_name="r").info.run_id)
    # Two views saved with MLflow's Share: one of the charts, one of the table.
    client.set_experiment_tag(exp, "mlflow.sharedViewState.top", '{"chartsSearchFilter": "eval"}')
    client.set_experiment_tag(exp, "mlflow.sharedViewState.flat", '{"orderByKey": "x"}')
    storage = f"sqlite:///{tmp_path / 'optuna.db'}"
    study = optuna.create_study(study_name="s", storage=storage)  # minimize
    study.optimize(lambda t: t.suggest_float("x", 0, 1), n_trials=2)
    return uri, storage, exp


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
        return True
    except ProcessLookupError:
        return False


@pytest.fixture
def servers_left():
    """After the test, whatever a ``tatd3 ui`` it started still runs is stopped (its own
    group and each server's), so that a failed assertion leaves no server behind."""
    started: list[tuple[subprocess.Popen, dict[str, str]]] = []
    yield started
    for proc, links in started:
        groups = {proc.pid}
        for port in {_port(link) for link in links.values()}:
            found = subprocess.run(["pgrep", "-f", "--", f"--port {port}"], capture_output=True,
                                   text=True).stdout.split()  # fmt: skip
            groups |= {os.getpgid(int(pid)) for pid in found if _pgid(int(pid)) is not None}
        for group in groups:
            try:
                os.killpg(group, signal.SIGKILL)
            except ProcessLookupError:
                pass


def _pgid(pid: int) -> int | None:
    try:
        return os.getpgid(pid)
    except ProcessLookupError:
        return None


def _start_ui(tmp_path, *args: str, env=None, left=None) -> tuple[subprocess.Popen, dict]:
    """``tatd3 ui`` in a session of its own (as a terminal runs it), and the links it prints
    (recorded in ``left``, the :func:`servers_left` fixture's list, as they come)."""
    proc = subprocess.Popen(
        [*TATD3, "ui", *args], cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True, env=_one_thread_env(env), start_new_session=True,
    )  # fmt: skip
    links: dict[str, str] = {}
    if left is not None:
        left.append((proc, links))
    deadline = time.time() + 180
    while "optuna-dashboard" not in links and time.time() < deadline:
        line = proc.stdout.readline()
        assert line or proc.poll() is None, proc.stderr.read()
        found = re.match(r"([^:]+):\s+(http\S+)", line)
        if found:
            links[found.group(1).strip()] = found.group(2)
    return proc, links


def _port(link: str) -> int:
    return int(link.split(":")[2].split("/")[0])


def _stopped_whole(proc: subprocess.Popen, links: list[str]) -> None:
    """The command exited 0, and nothing it started still runs or listens."""
    assert proc.wait(timeout=60) == 0, proc.stderr.read()
    ports = [_port(link) for link in links]
    deadline = time.time() + 30
    while time.time() < deadline and any(_listening(p) for p in ports):
        time.sleep(0.5)
    assert not any(_listening(p) for p in ports), "a server still answers after the signal"
    assert not _group_alive(proc.pid)
    pattern = "|".join(map(str, ports))
    leftover = subprocess.run(["pgrep", "-f", f"127.0.0.1 --port ({pattern})"],
                              capture_output=True, text=True).stdout  # fmt: skip
    assert leftover == "", leftover


@pytest.mark.slow
# SIGTERM here, SIGHUP in the next test: the handler raises KeyboardInterrupt, which is what
# Ctrl-C (SIGINT, Python's own handler) raises, so the three take one path to the stop.
def test_ui_answers_on_both_links_and_leaves_nothing_after_a_sigterm(tmp_path, servers_left):
    uri, storage, exp = _stores(tmp_path)
    proc, links = _start_ui(tmp_path, f"tracking.uri={uri}", f"storage={storage}", "experiment=s",
                            left=servers_left)  # fmt: skip
    names = ["MLflow", "MLflow charts", "MLflow view flat", "MLflow view top", "optuna-dashboard"]
    assert list(links) == names, links
    mlflow = links["MLflow"]
    page = f"/#/experiments/{exp}/runs?workflowType=machine_learning"
    # A study's experiment: best objective first (the study minimizes).
    assert mlflow.endswith(f"{page}&orderByKey=metrics.%60objective%60&orderByAsc=true"), mlflow
    assert links["MLflow charts"] == mlflow + "&compareRunsMode=CHART"
    assert links["MLflow view top"].endswith(f"{page}&viewStateShareKey=top&compareRunsMode=CHART")
    assert links["MLflow view flat"].endswith(f"{page}&viewStateShareKey=flat")
    base = mlflow.split("/#/")[0]
    assert base.startswith("http://127.0.0.1:")
    assert requests.get(base + "/health", timeout=10).ok
    found = requests.post(base + "/api/2.0/mlflow/runs/search", json={"experiment_ids": [exp]},
                          timeout=10).json()  # fmt: skip
    assert [r["info"]["run_name"] for r in found["runs"]] == ["r"]
    dashboard, _, study_id = links["optuna-dashboard"].partition("dashboard/studies/")
    assert dashboard.startswith("http://127.0.0.1:") and requests.get(dashboard, timeout=10).ok
    studies = requests.get(dashboard + "api/studies", timeout=10).json()
    assert [(s["study_name"], str(s["study_id"])) for s in studies["study_summaries"]] == [
        ("s", study_id)
    ]  # the link opens the study's own page
    os.kill(proc.pid, signal.SIGTERM)
    _stopped_whole(proc, [base, dashboard])


def _argv_of_group(pgid: int) -> list[str]:
    """What ``ps`` shows of every process in group ``pgid``: their argv."""
    seen = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            if os.getpgid(int(pid)) == pgid:
                seen.append(open(f"/proc/{pid}/cmdline", "rb").read().decode(errors="replace"))
        except (ProcessLookupError, FileNotFoundError, PermissionError):
            continue
    return seen


@pytest.mark.slow
def test_ui_on_a_database_with_a_password_keeps_it_off_argv_and_stops_on_sighup(
    tmp_path, postgres, servers_left
):
    """optuna-dashboard serves a PostgreSQL study whose URL holds a password that no
    process's argv shows; closing the terminal (SIGHUP) stops both servers."""
    import optuna
    from conftest import PG_PASSWORD
    from mlflow.tracking import MlflowClient

    optuna.create_study(study_name="s", storage=postgres).optimize(
        lambda t: t.suggest_float("x", 0, 1), n_trials=1
    )
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    MlflowClient(tracking_uri=uri).create_experiment("s")
    scratch = tmp_path / "tmp"  # its TMPDIR: where its dashboard config is written
    scratch.mkdir()
    proc, links = _start_ui(
        tmp_path, f"tracking.uri={uri}", f"storage={postgres}", "experiment=s",
        env={"TMPDIR": str(scratch)}, left=servers_left,
    )  # fmt: skip
    assert "optuna-dashboard" in links, links
    dashboard = links["optuna-dashboard"].split("dashboard/")[0]  # its root: its API
    studies = requests.get(dashboard + "api/studies", timeout=10).json()["study_summaries"]
    assert [s["study_name"] for s in studies] == ["s"]
    # Each server runs in a group of its own (its first process leads it). tatd3 ui's own
    # argv holds what its user typed (PGPASSWORD or ~/.pgpass keep a password out of it).
    argvs = []
    for port in {_port(link) for link in links.values()}:
        pids = subprocess.run(["pgrep", "-f", "--", f"--port {port}"], capture_output=True,
                              text=True)  # fmt: skip
        for pgid in {os.getpgid(int(pid)) for pid in pids.stdout.split()}:
            argvs += _argv_of_group(pgid)
    assert any("optuna-dashboard" in a for a in argvs), argvs
    assert any("mlflow" in a for a in argvs), argvs
    assert not any(PG_PASSWORD in a for a in argvs), argvs
    assert not list(scratch.glob("tatd3-dashboard-*")), "its config file is left"
    os.kill(proc.pid, signal.SIGHUP)
    _stopped_whole(proc, [links["MLflow"], dashboard])


def _listening(port: int) -> bool:
    import socket

    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


def test_ui_without_a_store_is_one_line(tmp_path):
    out = refused("ui", f"tracking.uri=sqlite:///{tmp_path / 'none.db'}", cwd=tmp_path)
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1
    assert "no MLflow store at" in out.stderr and list(tmp_path.iterdir()) == []
    out = refused("ui", "port=1", cwd=tmp_path)
    assert out.returncode == 2 and "unknown argument 'port=1'" in out.stderr

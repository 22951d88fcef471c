"""Screenshots of what a user sees: MLflow's runs table and charts, Optuna's study pages.

    python experiments/dashboard_screens.py \
        --mlflow sqlite:///runs/study/mlflow.db --storage sqlite:///runs/study/optuna.db \
        --study future_work --out experiments/results/future_work/screens \
        --filter 'metrics.`eval/mean` > 100'

Starts ``mlflow ui`` and ``optuna-dashboard`` on the stores (127.0.0.1, free ports), opens
each page in headless Chromium (Debian's ``chromium`` package) and writes:

- ``mlflow_runs.png``: the study's runs table, best objective first (it opens there: the
  experiment is tagged as model training);
- ``mlflow_charts.png``: the chart view of the top 10 runs' ``eval/mean`` against env frames;
- ``mlflow_charts_by_batch.png``: the same, the runs grouped by ``agent.batch_size`` (MLflow's
  "Group by": each group's mean and range);
- ``optuna_history.png``: the study's page (optimization history, trials);
- ``optuna_importances.png``: the study's analytics (hyperparameter importances);
- ``optuna_continued.png``: the trial list open at a FAIL trial that was stopped and
  continued, its note saying where it went on (``--continued``: its number).

The two chart views are MLflow "shared views" the script saves as experiment tags
(``mlflow.sharedViewState.tatd3-top`` and ``tatd3-by-batch``), so anyone can open them:
``#/experiments/<id>/runs?viewStateShareKey=tatd3-by-batch``.

The browser reaches the servers (which listen on 127.0.0.1 only) under the name ``HOST``,
mapped to 127.0.0.1: MLflow's UI opens its Assistant side panel on a first visit only where
the page's host name is ``localhost`` or ``127.0.0.1``, and the panel would cover a third of
every picture. The runs table is sorted by the trials' ``objective``, best first.

Without Chromium it stops with one line; the test suite does not need it.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_http(url: str, timeout: float = 90) -> None:
    import requests

    deadline = time.time() + timeout
    while time.time() < deadline:
        try:
            if requests.get(url, timeout=2).status_code < 500:
                return
        except requests.RequestException:
            pass
        time.sleep(0.5)
    raise SystemExit(f"dashboard_screens: {url} did not answer within {timeout:.0f} s")


def chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        found = shutil.which(name)
        if found:
            return found
    raise SystemExit(
        "dashboard_screens: Chromium not found; install Debian's package: apt-get install chromium"
    )


HOST = "tatd3-screens"  # the servers' name for the browser (see the module's docstring)


def shoot(browser: str, url: str, path: Path, size: str = "1600,1000", wait_ms: int = 60000):
    """One headless screenshot of ``url`` after ``wait_ms`` of page time."""
    with tempfile.TemporaryDirectory() as profile:
        subprocess.run(
            [
                browser, "--headless=new", "--no-sandbox", "--disable-gpu",
                f"--host-resolver-rules=MAP {HOST} 127.0.0.1",
                "--hide-scrollbars", f"--user-data-dir={profile}", f"--window-size={size}",
                f"--virtual-time-budget={wait_ms}", f"--screenshot={path}", url,
            ],
            check=True, capture_output=True, timeout=180,
        )  # fmt: skip
    print(f"{path}  <- {url}")


def save_views(client, experiment_id: str, order_by: str) -> dict[str, str]:
    """Two shared views of the runs page, as MLflow saves them (an experiment tag per view):
    the top 10 runs by ``order_by``, charts of ``eval/mean`` only; the same grouped by batch
    size. Returns {share key: picture file}."""
    import json

    top = {
        "orderByKey": order_by, "orderByAsc": False, "searchFilter": "",
        "runsHiddenMode": "FIRST_10_RUNS", "chartsSearchFilter": "eval/mean",
        "hideEmptyCharts": True,
    }  # fmt: skip
    by_batch = {
        **top,
        "runsHiddenMode": "SHOW_ALL",
        "groupBy": {"aggregateFunction": "average",
                    "groupByKeys": [{"mode": "param", "groupByData": "agent.batch_size"}]},
        "useGroupedValuesInCharts": True,
    }  # fmt: skip
    views = {"tatd3-top": ("mlflow_charts.png", top),
             "tatd3-by-batch": ("mlflow_charts_by_batch.png", by_batch)}  # fmt: skip
    for key, (_, state) in views.items():
        client.set_experiment_tag(experiment_id, f"mlflow.sharedViewState.{key}", json.dumps(state))
    return {key: name for key, (name, _) in views.items()}


def first_continued(study) -> int | None:
    """The first FAIL trial that a later trial continued (``retry_of``)."""
    retried = {t.user_attrs.get("retry_of") for t in study.trials}
    return next((t.number for t in study.trials
                 if t.state.name == "FAIL" and t.number in retried), None)  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mlflow", default="sqlite:///mlflow.db", help="MLflow backend store URI")
    ap.add_argument("--storage", default="sqlite:///optuna.db", help="Optuna storage URL")
    ap.add_argument("--study", required=True)
    ap.add_argument("--experiment", default="tatd3", help="a study's: its name")
    ap.add_argument("--order-by", default="metrics.`objective`", help="the runs table's sort")
    ap.add_argument(
        "--continued",
        type=int,
        default=None,
        help="the continued trial to open (default: the first with a note)",
    )
    ap.add_argument("--out", type=Path, default=Path("screens"))
    ap.add_argument(
        "--filter",
        default="",
        help="an MLflow search filter for the runs table and charts, e.g. "
        '"metrics.`eval/mean` > 100" (a study\'s leading trials, shown flat)',
    )
    args = ap.parse_args()
    browser = chromium()
    if not shutil.which("optuna-dashboard"):
        raise SystemExit(
            "dashboard_screens: optuna-dashboard not found; pip install -e '.[dashboard]'"
        )
    import optuna
    from mlflow.tracking import MlflowClient

    exp = MlflowClient(tracking_uri=args.mlflow).get_experiment_by_name(args.experiment)
    if exp is None:
        raise SystemExit(f"dashboard_screens: no experiment {args.experiment!r} in {args.mlflow}")
    summaries = optuna.get_all_study_summaries(args.storage)
    ids = {s.study_name: s._study_id for s in summaries}
    if args.study not in ids:
        raise SystemExit(f"dashboard_screens: no study {args.study!r}; studies: {sorted(ids)}")
    args.out.mkdir(parents=True, exist_ok=True)
    m_port, o_port = free_port(), free_port()
    servers = [
        subprocess.Popen(
            [sys.executable, "-m", "mlflow", "ui", "--backend-store-uri", args.mlflow,
             "--host", "127.0.0.1", "--port", str(m_port), "--workers", "1",
             "--allowed-hosts", f"{HOST}:{m_port},127.0.0.1:{m_port},localhost:{m_port}",
             "--cors-allowed-origins", f"http://{HOST}:{m_port}"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
        ),
        subprocess.Popen(
            ["optuna-dashboard", args.storage, "--host", "127.0.0.1", "--port", str(o_port)],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
        ),
    ]  # fmt: skip
    try:
        wait_http(f"http://127.0.0.1:{m_port}/health")
        wait_http(f"http://127.0.0.1:{o_port}/api/studies")
        mlflow_url, optuna_url = f"http://{HOST}:{m_port}", f"http://{HOST}:{o_port}"
        # MLflow 3.18's UI starts in its GenAI view (a browser setting, whatever the
        # experiment's kind tag says); workflowType=machine_learning is the "Model training"
        # toggle, as a link.
        from urllib.parse import quote

        experiment = (
            f"{mlflow_url}/#/experiments/{exp.experiment_id}/runs?workflowType=machine_learning"
            f"&orderByKey={quote(args.order_by, safe='')}&orderByAsc=false"
        )
        if args.filter:
            experiment += "&searchFilter=" + quote(args.filter, safe="")
        shoot(browser, experiment, args.out / "mlflow_runs.png")
        views = save_views(MlflowClient(tracking_uri=args.mlflow), exp.experiment_id, args.order_by)
        page = f"{mlflow_url}/#/experiments/{exp.experiment_id}/runs?workflowType=machine_learning"
        for key, name in views.items():
            shoot(browser, f"{page}&viewStateShareKey={key}&compareRunsMode=CHART",
                  args.out / name)  # fmt: skip
        study = f"{optuna_url}/dashboard/studies/{ids[args.study]}"
        shoot(browser, study, args.out / "optuna_history.png", size="1600,1300")
        shoot(browser, study + "/analytics", args.out / "optuna_importances.png", size="1600,1300")
        number = args.continued
        if number is None:
            number = first_continued(optuna.load_study(study_name=args.study, storage=args.storage))
        if number is not None:
            shoot(browser, f"{study}/trials?numbers={number}", args.out / "optuna_continued.png",
                  size="1600,1300")  # fmt: skip
    finally:
        for proc in servers:
            try:
                os.killpg(proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
    return 0


if __name__ == "__main__":
    sys.exit(main())

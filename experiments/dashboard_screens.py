"""Screenshots of what a user sees: MLflow's runs table and charts, Optuna's study pages.

    python experiments/dashboard_screens.py \
        --mlflow sqlite:///runs/study/mlflow.db --storage sqlite:///runs/study/optuna.db \
        --study future_work --out experiments/results/future_work/screens \
        --filter 'metrics.`eval/mean` > 100'

Starts ``mlflow ui`` and ``optuna-dashboard`` on the stores (127.0.0.1, free ports), opens
each page in headless Chromium (Debian's ``chromium`` package) and writes:

- ``mlflow_runs.png``: the experiment's runs table (it opens there: the experiment is
  tagged as model training);
- ``mlflow_charts.png``: the chart view (eval/mean and the losses against env frames);
- ``optuna_history.png``: the study's page (optimization history, trials);
- ``optuna_importances.png``: the study's analytics (hyperparameter importances).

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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mlflow", default="sqlite:///mlflow.db", help="MLflow backend store URI")
    ap.add_argument("--storage", default="sqlite:///optuna.db", help="Optuna storage URL")
    ap.add_argument("--study", required=True)
    ap.add_argument("--experiment", default="tatd3", help="a study's: its name")
    ap.add_argument("--order-by", default="metrics.`objective`", help="the runs table's sort")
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
             "--allowed-hosts", f"{HOST}:{m_port},127.0.0.1:{m_port},localhost:{m_port}"],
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
        shoot(browser, experiment + "&compareRunsMode=CHART", args.out / "mlflow_charts.png")
        study = f"{optuna_url}/dashboard/studies/{ids[args.study]}"
        shoot(browser, study, args.out / "optuna_history.png", size="1600,1300")
        shoot(browser, study + "/analytics", args.out / "optuna_importances.png", size="1600,1300")
    finally:
        for proc in servers:
            try:
                os.killpg(proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
    return 0


if __name__ == "__main__":
    sys.exit(main())

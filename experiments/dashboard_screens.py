"""The README's pictures of ``tatd3 ui``: what a user sees at the links it prints.

    python experiments/dashboard_screens.py --out experiments/results/future_work/screens -- \
        tracking.uri=sqlite:///experiments/results/future_work/mlflow.db \
        storage=sqlite:///experiments/results/future_work/optuna.db experiment=future_work

Runs ``tatd3 ui <the arguments after -->``, reads the links it prints (on 127.0.0.1) and
opens each, exactly as printed, in one headless Chromium session with a new profile (Debian's
``chromium`` and ``chromium-driver``, driven by Selenium), as a user's first visit:

- ``mlflow_runs.png``: the ``MLflow:`` link, the runs table (a study's: best objective
  first). MLflow 3.18 opens its Assistant side panel on a browser's first visit to a local
  server, and no link or server setting keeps it shut: this picture shows it. The script
  then closes it with the panel's own close button, as a user would once; it stays closed.
- ``mlflow_charts.png``: the ``MLflow charts:`` link;
- ``mlflow_view_<name>.png``: each ``MLflow view <name>:`` link (a view saved in the
  experiment, e.g. ``tatd3-by-batch``: the runs grouped by batch size);
- ``mlflow_run.png``: the page of the table's first run, reached by clicking its name;
- ``optuna_study.png``: the ``optuna-dashboard:`` link (a study's page).

``--save-views`` first saves two views in the experiment as MLflow's "Share" button does (an
experiment tag each): ``tatd3-top`` (the top 10 runs' ``eval/mean``) and ``tatd3-by-batch``.
Without Chromium or Selenium it stops with one line; the test suite does not need it.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PAGE_SECONDS = 12  # MLflow's pages fetch their runs and draw their charts after the load


def ui_links(args: list[str], timeout: float = 180) -> tuple[subprocess.Popen, dict[str, str]]:
    """Start ``tatd3 ui`` with ``args``; its process and the links it printed, by name."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "tatd3.cli", "ui", *args],
        stdout=subprocess.PIPE, text=True, start_new_session=True,
    )  # fmt: skip
    links: dict[str, str] = {}
    deadline = time.time() + timeout
    while time.time() < deadline:
        line = proc.stdout.readline()
        if not line:
            raise SystemExit(f"dashboard_screens: tatd3 ui exited (code {proc.wait()})")
        if line.startswith("Ctrl-C stops them"):
            return proc, links
        found = re.match(r"([^:]+):\s+(http\S+)", line)
        if found:
            links[found.group(1).strip()] = found.group(2)
    raise SystemExit("dashboard_screens: tatd3 ui printed no links in time")


def browser():
    """Headless Chromium with a new profile, 1600x1000."""
    if not shutil.which("chromium") or not shutil.which("chromedriver"):
        raise SystemExit(
            "dashboard_screens: apt-get install chromium chromium-driver (Debian's packages)"
        )
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        raise SystemExit("dashboard_screens: pip install selenium") from None
    options = webdriver.ChromeOptions()
    options.binary_location = shutil.which("chromium")
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                "--window-size=1600,1000", f"--user-data-dir={tempfile.mkdtemp()}"):  # fmt: skip
        options.add_argument(arg)
    return webdriver.Chrome(service=Service(shutil.which("chromedriver")), options=options)


def shoot(driver, url: str | None, path: Path) -> None:
    """Open ``url`` (None: stay on the page), wait for it to draw, and save the picture."""
    if url is not None:
        driver.get(url)
    time.sleep(PAGE_SECONDS)
    driver.save_screenshot(str(path))
    print(f"{path}  <- {url or driver.current_url}")


def save_views(uri: str, experiment: str) -> None:
    """``tatd3-top`` and ``tatd3-by-batch`` in ``experiment``, as MLflow's Share saves them."""
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        raise SystemExit(f"dashboard_screens: no experiment {experiment!r} in {uri}")
    top = {
        "orderByKey": "metrics.`objective`", "orderByAsc": False, "searchFilter": "",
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
    for key, state in (("tatd3-top", top), ("tatd3-by-batch", by_batch)):
        client.set_experiment_tag(exp.experiment_id, f"mlflow.sharedViewState.{key}",
                                  json.dumps(state))  # fmt: skip


def main() -> int:
    argv = sys.argv[1:]
    ui_args = argv[argv.index("--") + 1 :] if "--" in argv else []
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("screens"))
    ap.add_argument("--save-views", action="store_true", help="save the two shared views first")
    args = ap.parse_args(argv[: argv.index("--")] if "--" in argv else argv)
    driver = browser()
    if args.save_views:
        opts = dict(a.split("=", 1) for a in ui_args if "=" in a)
        save_views(opts.get("tracking.uri", "sqlite:///mlflow.db"), opts.get("experiment", "tatd3"))
    args.out.mkdir(parents=True, exist_ok=True)
    proc, links = ui_links(ui_args)
    from selenium.webdriver.common.by import By

    try:
        shoot(driver, links["MLflow"], args.out / "mlflow_runs.png")
        for button in driver.find_elements(By.CSS_SELECTOR, "button[aria-label='Close']"):
            if button.get_attribute("data-component-id") == "mlflow.assistant.chat_panel.close":
                button.click()  # once, as a user would: it stays closed in this browser
        shoot(driver, links["MLflow charts"], args.out / "mlflow_charts.png")
        for name, link in links.items():
            if name.startswith("MLflow view "):
                view = name.removeprefix("MLflow view ")
                shoot(driver, link, args.out / f"mlflow_view_{view}.png")
        driver.get(links["MLflow"])
        time.sleep(PAGE_SECONDS)
        driver.find_element(By.CSS_SELECTOR, "a[href*='/runs/']").click()  # the first run
        shoot(driver, None, args.out / "mlflow_run.png")
        if "optuna-dashboard" in links:
            shoot(driver, links["optuna-dashboard"], args.out / "optuna_study.png")
    finally:
        driver.quit()
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=60)
    return 0


if __name__ == "__main__":
    sys.exit(main())

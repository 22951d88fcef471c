"""experiments/publish.py: a tracked run becomes CSVs, evaluations and a policy anyone evaluates."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pandas as pd
import pytest
from conftest import FAST, REPO, run_cli, start_cli, wait_for_file

from tatd3.checkpoint import load_checkpoint

pytestmark = pytest.mark.filterwarnings("ignore")


def test_published_run_matches_mlflow_and_its_policy_evaluates(tmp_path):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    run_dir = tmp_path / "run"
    fast = [o for o in FAST if not o.startswith(("tracking.", "train.eval_every"))]
    out = run_cli(
        "train",
        *fast,
        "env.action_repeat=2",
        "train.eval_every=200",
        "train.keep_eval_policies=true",
        "tracking.video=false",
        f"tracking.uri={uri}",
        f"hydra.run.dir={run_dir}",
        cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr
    summary = json.loads((run_dir / "summary.json").read_text())
    results = tmp_path / "results"
    script = [sys.executable, str(REPO / "experiments/publish.py"), "--results", str(results)]
    env = {**os.environ, "MLFLOW_TRACKING_URI": uri, "OMP_NUM_THREADS": "1"}
    pub = subprocess.run(
        [
            *script,
            "run",
            str(run_dir),
            "pend_tatd3_s0",
            "--episodes",
            "3",
            "--select-episodes",
            "2",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert pub.returncode == 0, pub.stderr
    got = results / "pend_tatd3_s0"
    episodes = pd.read_csv(got / "episodes.csv")
    assert len(episodes) == summary["episodes"] == 6
    assert list(episodes["env_step"]) == [200, 400, 600, 800, 1000, 1200]  # frames, repeat 2
    assert (episodes["length"] == 100).all()
    evals = pd.read_csv(got / "evals.csv")
    assert evals["mean"].tolist() == pytest.approx([e["mean"] for e in summary["evals"]])
    for name in ("summary.json", "config.yaml", "learning_curve.png", "eval_final.json"):
        assert (got / name).is_file(), name
    published = json.loads((got / "eval.json").read_text())
    assert published["episodes"] == 3 and published["seed"] == 0
    selection = json.loads((got / "selection.json").read_text())
    # final, best and the kept eval policies (2 evals here) were validated, each weights once:
    # the kept ones taken where best.pt and final.pt were are those same files.
    same = {load_checkpoint(run_dir / "checkpoints" / n)["step"] for n in ("best.pt", "final.pt")}
    kept = [f"evals/{e['env_step']:09d}.pt" for e in summary["evals"] if e["step"] not in same]
    assert len(summary["evals"]) == 3 and len(kept) >= 1
    assert set(selection["validation_means"]) == {"final.pt", "best.pt", *kept}
    assert (
        published["policy.pt"]
        == selection["policy.pt"]
        == max(selection["validation_means"], key=selection["validation_means"].get)
    )
    assert not (got / "candidates").exists()
    # What a user of a fresh clone runs gives the published numbers.
    ev = run_cli("evaluate", f"checkpoint={got / 'policy.pt'}", "episodes=3", cwd=tmp_path)
    assert ev.returncode == 0, ev.stderr
    again = json.loads((got / "eval.json").read_text())
    assert again["mean"] == pytest.approx(published["mean"])
    table = subprocess.run([*script, "table"], capture_output=True, text=True, env=env, timeout=120)
    assert table.returncode == 0, table.stderr
    row = [line for line in table.stdout.splitlines() if line.startswith("| pend_tatd3 |")]
    assert len(row) == 1 and "not reached" in row[0]


def test_killed_run_publishes_what_its_checkpoint_holds(tmp_path):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    run_dir = tmp_path / "run"
    drop = ("tracking.", "train.total_steps", "train.checkpoint_every")
    fast = [o for o in FAST if not o.startswith(drop)]
    proc = start_cli(
        "train",
        *fast,
        "train.total_steps=100000",
        "train.checkpoint_every=1000",  # 5 Pendulum episodes between checkpoints
        f"tracking.uri={uri}",
        f"hydra.run.dir={run_dir}",
        cwd=tmp_path,
    )
    from mlflow.tracking import MlflowClient

    try:
        wait_for_file(run_dir / "checkpoints/latest.pt")
        # Wait until MLflow holds episodes past the checkpoint, then kill outright: the
        # published CSVs must hold what the checkpoint holds, not what MLflow had.
        client = MlflowClient(tracking_uri=uri)
        deadline = time.time() + 120
        past = []
        while time.time() < deadline and not past:
            time.sleep(0.5)
            saved = load_checkpoint(run_dir / "checkpoints/latest.pt")["env_steps"]
            runs = client.search_runs([e.experiment_id for e in client.search_experiments()])
            if runs:
                history = client.get_metric_history(runs[0].info.run_id, "train/episode_return")
                past = [m for m in history if m.step > saved]
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=60)
    assert past, "no episode past the checkpoint reached MLflow"
    checkpoint = load_checkpoint(run_dir / "checkpoints/latest.pt")
    script = [sys.executable, str(REPO / "experiments/publish.py"), "--results", str(tmp_path)]
    env = {**os.environ, "MLFLOW_TRACKING_URI": uri, "OMP_NUM_THREADS": "1"}
    pub = subprocess.run(
        [*script, "run", str(run_dir), "killed_s0"], capture_output=True, text=True, env=env
    )
    assert pub.returncode == 0, pub.stderr
    progress = json.loads((tmp_path / "killed_s0/progress.json").read_text())
    assert progress["finished"] is False and progress["env_steps"] == checkpoint["env_steps"]
    episodes = pd.read_csv(tmp_path / "killed_s0/episodes.csv")
    assert episodes["return"].tolist() == pytest.approx(checkpoint["episode_returns"])
    assert (tmp_path / "killed_s0/learning_curve.png").is_file()
    assert not (tmp_path / "killed_s0/policy.pt").exists()

"""Analysis: loaders, notebooks executed headless, and `tatd3 report`, on a store of real runs."""

from __future__ import annotations

import os
import shutil

import nbformat
import numpy as np
import pytest
from conftest import REPO, TINY, refused, run_cli
from mlflow.tracking import MlflowClient
from nbclient import NotebookClient

from tatd3 import analysis
from tatd3.errors import UserError

# One worker builds the session's store of runs once; every other test goes to whichever
# worker is free (--dist loadgroup).
pytestmark = [pytest.mark.filterwarnings("ignore"), pytest.mark.xdist_group("analysis_store")]


@pytest.fixture(scope="session")
def store(tmp_path_factory, _empty_mlflow_store):
    """Two n_actors values x two seeds, and a 3-trial sweep, all on Pendulum-v1."""
    root = tmp_path_factory.mktemp("store")
    shutil.copyfile(_empty_mlflow_store, root / "mlflow.db")  # the runs' default store
    out = run_cli(
        "train",
        "-m",
        *TINY,
        "train.progress=false",
        "agent.n_actors=1,2",
        "train.seed=0,1",
        cwd=root,
    )
    assert out.returncode == 0, out.stderr
    spec = REPO / "sweeps" / "future_work.yaml"
    # fp32: the spec's bf16 is emulated, at twice the cost, on a CPU without bf16 (Zen 3).
    out = run_cli(
        "sweep", str(spec), "workers=1", "n_trials=3", *TINY, "agent.precision=fp32", cwd=root
    )
    assert out.returncode == 0, out.stderr
    return root


@pytest.fixture
def in_store(store, monkeypatch):
    monkeypatch.chdir(store)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{store / 'mlflow.db'}")
    return store


@pytest.mark.slow
def test_loaders_match_what_was_logged(in_store):
    runs = analysis.load_runs()
    assert len(runs) == 4 and set(runs["params.agent.n_actors"]) == {"1", "2"}
    assert len(analysis.load_runs(params={"agent.n_actors": 2})) == 2
    trials = analysis.load_runs(study="future_work")
    assert sorted(trials["tags.trial"]) == ["0", "1", "2"]
    history = analysis.load_histories(runs["run_id"])
    assert list(history.columns) == ["run_id", "key", "step", "value"]
    client = MlflowClient(tracking_uri=os.environ["MLFLOW_TRACKING_URI"])
    for run_id in runs["run_id"]:
        for key in (analysis.EVAL, analysis.EPISODE):
            logged = [(m.step, m.value) for m in client.get_metric_history(run_id, key)]
            mine = history[(history.run_id == run_id) & (history.key == key)]
            assert list(zip(mine["step"], mine["value"])) == sorted(logged)
    table = analysis.summary_table(runs, history, "agent.n_actors")
    assert list(table["runs"]) == [2, 2]
    for _, row in table.iterrows():
        assert row["ci_low"] <= row["final_eval_mean"] <= row["ci_high"]
    curve = analysis.curves(runs, history, analysis.EVAL, "agent.n_actors")
    assert set(curve["group"]) == {"agent.n_actors=1", "agent.n_actors=2"}
    with pytest.raises(UserError, match="no run has metric 'nope'"):
        analysis.require_metric(history, "nope")


def test_seed_table_gives_each_runs_figures(in_store):
    runs = analysis.load_runs()
    history = analysis.load_histories(runs["run_id"])
    first = runs["run_id"].iloc[0]
    evals = history[(history.run_id == first) & (history.key == analysis.EVAL)]
    returns = list(history[(history.run_id == first) & (history.key == analysis.EPISODE)]["value"])
    bar = float(evals["value"].max())
    table = analysis.seed_table(runs, history, threshold=bar, at_episodes=(2, 50))
    assert len(table) == 4 and set(table["agent.n_actors"]) == {"1", "2"}
    row = table.iloc[0]
    assert row["episodes"] == len(returns) == 3
    assert row[f"frames_to_eval_{bar:g}"] == evals[evals["value"] >= bar]["step"].iloc[0]
    assert row["mean100_at_2"] == pytest.approx(np.mean(returns[:2]))
    assert np.isnan(row["mean100_at_50"]) and np.isnan(row[f"episodes_to_{bar:g}"])
    assert row["eval_episodes"] == "1" and np.isnan(row["test/policy_mean"])
    assert row["best_eval"] == bar and row["last_eval"] == evals["value"].iloc[-1]


def test_iqm_and_bootstrap():
    # A median of first-hit frames counts a run that never got there as never.
    assert analysis.median_reached([100, None, None, None, None]) is None
    assert analysis.median_reached([300, 100, 200, None, float("nan")]) == 300
    assert analysis.median_reached([100, 200, 300, 400]) == 250
    # The first evaluation at 300 or above, in the order given; none: None.
    assert analysis.first_reached([(100, 250.0), (200, 300.0), (300, 310.0)]) == 200
    assert analysis.first_reached([(100, 299.9)]) is None and analysis.first_reached([]) is None
    assert analysis.first_reached([(5, 1.0), (9, 2.0)], threshold=2.0) == 9
    assert analysis.median_reached([100, None]) is None and analysis.median_reached([]) is None
    assert analysis.iqm([0, 1, 2, 3, 100, -100, 4, 5]) == pytest.approx(2.5)
    mean, lo, hi = analysis.bootstrap_mean_ci([1.0, 2.0, 3.0, 4.0])
    assert mean == 2.5 and 1.0 <= lo < mean < hi <= 4.0


@pytest.mark.slow
@pytest.mark.parametrize("name", ["compare_runs", "sweep_study", "paper_reproduction"])
def test_notebook_runs_headless(in_store, name, monkeypatch):
    monkeypatch.setenv("TATD3_STUDY", "future_work")
    monkeypatch.setenv("TATD3_ENVS", "Pendulum-v1")
    monkeypatch.setenv("TATD3_PBT", "Pendulum-v1,2,1")  # its PBT section on two-actor runs
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    path = REPO / "analysis" / f"{name}.ipynb"
    nb = nbformat.read(path, as_version=4)
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code")  # committed clean
    assert nb.cells[0].cell_type == "markdown"
    NotebookClient(
        nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(in_store)}}
    ).execute()
    images = [
        o
        for c in nb.cells
        if c.cell_type == "code"
        for o in c.outputs
        if "image/png" in o.get("data", {})
    ]
    assert images, f"{name} drew no figure"
    if name == "paper_reproduction":  # the PBT section's table, from the same histories
        text = "".join(o.get("text", "") for o in nb.cells[-1].outputs)
        assert "| 1, cut at 600 frames | 2 |" in text
        assert "| 1, cut at PBT's total (" in text  # the 2 runs of group 2 over group 1's 2
        assert any("image/png" in o.get("data", {}) for o in nb.cells[-1].outputs)
        runs = analysis.load_runs(params={"env.id": "Pendulum-v1"})
        history = analysis.load_histories(runs["run_id"])
        ones = analysis.run_evals(history, runs.loc[runs["params.agent.n_actors"] == "1", "run_id"])
        line = next(ln for ln in text.splitlines() if ln.startswith("| 1 |"))
        final_median = float(np.median([r[-1][1] for r in ones]))
        assert line.split("|")[5].strip() == f"{final_median:.1f}"


def test_paper_notebook_groups_published_sweep_members_too(store, tmp_path, monkeypatch):
    """A published store holds PBT's members, which are sweep trials (a ``study`` tag): the
    paper notebook's loader keeps every published run, trials too, and only those; a store
    of unpublished runs keeps leaving the trials out."""
    shutil.copyfile(store / "mlflow.db", tmp_path / "mlflow.db")
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    monkeypatch.setenv("TATD3_ENVS", "Pendulum-v1")
    nb = nbformat.read(REPO / "analysis" / "paper_reproduction.ipynb", as_version=4)
    loader = "\n".join(c.source for c in nb.cells[1:3])  # the imports, then DATA

    def groups() -> dict:
        scope: dict = {}
        exec(compile(loader, "paper_reproduction.ipynb", "exec"), scope)  # noqa: S102
        runs, _, by = scope["DATA"]["Pendulum-v1"]
        return analysis.group_labels(runs, by).value_counts().to_dict()

    assert groups() == {"1": 2, "2": 2}  # unpublished: by n_actors, no trials
    client = MlflowClient(tracking_uri=uri)
    trials = analysis.load_runs(study="future_work", uri=uri)["run_id"]
    for run_id in trials:
        client.set_tag(run_id, "published_group", "pbt_x")
    ones = analysis.load_runs(params={"agent.n_actors": 1}, uri=uri)["run_id"]
    for run_id in ones:
        client.set_tag(run_id, "published_group", "static_y")
    assert groups() == {"pbt_x": 3, "static_y": 2}  # the n_actors=2 runs are not published


def test_report_writes_figures(in_store):
    out = run_cli("report", "out=reports/demo", "study=future_work", cwd=in_store)
    assert out.returncode == 0, out.stderr
    folder = in_store / "reports" / "demo"
    pngs = sorted(folder.glob("*.png"))
    assert {"eval_curves.png", "train_curves.png", "study_future_work_history.png"} <= {
        p.name for p in pngs
    }
    # The store's runs logged the fall diagnostics at their episodes' ends (tatd3.diagnostics):
    # their figures too (the gradient norms come every 1000 steps, past these short runs).
    assert {"q_bias_curves.png", "saturation_curves.png"} <= {p.name for p in pngs}
    assert all(p.stat().st_size > 1000 and p.read_bytes()[:4] == b"\x89PNG" for p in pngs)
    text = (folder / "report.md").read_text()
    assert "![" in text and "| agent.n_actors |" in text


def test_report_on_missing_or_bad_store(tmp_path, in_store):
    out = refused("report", cwd=tmp_path, env={"MLFLOW_TRACKING_URI": ""})
    assert out.returncode == 2 and "no MLflow store" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1 and not (tmp_path / "reports").exists()
    out = refused("report", "out=reports/nope", "study=nope", cwd=in_store)
    assert out.returncode == 2 and "study='nope' not found" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1
    leftovers = (
        list((in_store / "reports").glob("*nope*")) if (in_store / "reports").exists() else []
    )
    assert leftovers == []  # a failed report leaves no half-written folder
    out = refused("report", "experiment=nope", cwd=in_store)
    assert out.returncode == 2 and "experiment='nope'" in out.stderr


def test_figures_of_reports_and_pbt_leave_pyplot_alone(tmp_path):
    """Our figures sit on their own Agg canvas: in a notebook (its own backend) calling
    report's or PBT's figure code neither switches the backend nor leaves figures open."""
    from types import SimpleNamespace

    import matplotlib
    import matplotlib.pyplot as plt

    from tatd3.report import slots_figure
    from tatd3.sweep.pbt import lineage_figure

    before = matplotlib.get_backend()
    plt.switch_backend("pdf")  # stands for a notebook's own backend
    figures = plt.get_fignums()
    try:
        evals = [{"env_step": 300 * i, "mean": 10.0 * i} for i in range(1, 4)]
        members = [SimpleNamespace(index=i, evals=evals, env_steps=900) for i in range(2)]
        lineage = [{"env_step": 600, "member": 1, "parent": 0}]
        pngs = [lineage_figure(lineage, members, tmp_path / "lineage.png")]
        pngs.append(slots_figure([], tmp_path / "slots.png"))
        assert all(p.read_bytes()[:4] == b"\x89PNG" and p.stat().st_size > 1000 for p in pngs)
        assert matplotlib.get_backend() == "pdf"
        assert plt.get_fignums() == figures
    finally:
        plt.switch_backend(before)

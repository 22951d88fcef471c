"""tatd3.publish (tatd3 publish): a tracked run becomes CSVs, evaluations and a policy
anyone evaluates."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pandas as pd
import pytest
import yaml
from conftest import FAST, REPO, TATD3, run_cli, start_cli, wait_for_file

from tatd3.checkpoint import load_checkpoint

pytestmark = pytest.mark.filterwarnings("ignore")


def tatd3(cmd: list[str], env: dict | None = None, cwd=None, **_) -> subprocess.CompletedProcess:
    """``cmd`` as ``subprocess.run(cmd, capture_output=True, text=True)`` gives it back; a
    ``tatd3`` verb runs in this process (:func:`conftest.in_process`: 3 to 7 s of imports
    saved), a script in its own."""
    if cmd[: len(TATD3)] == TATD3:
        return run_cli(*cmd[len(TATD3) :], cwd=cwd or REPO, env=env)
    return subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=cwd, timeout=300)


@pytest.mark.slow
def test_published_run_matches_mlflow_and_its_policy_evaluates(tmp_path, mlflow_db):
    uri = mlflow_db(tmp_path / "mlflow.db")
    run_dir = tmp_path / "run"
    fast = [o for o in FAST if not o.startswith(("tracking.", "train.eval_every"))]
    out = run_cli(
        "train",
        *fast,
        "env.action_repeat=2",
        "train.eval_every=200",
        "train.keep_eval_policies=true",
        "tracking.video=false",
        f"hydra.run.dir={run_dir}",
        cwd=tmp_path,
        env={"MLFLOW_TRACKING_URI": uri},  # MLflow's variable names the store, as for MLflow
    )
    assert out.returncode == 0, out.stderr
    summary = json.loads((run_dir / "summary.json").read_text())
    assert yaml.safe_load((run_dir / "config.yaml").read_text())["tracking"]["uri"] == uri
    results = tmp_path / "results"
    script = [*TATD3, "publish", "--results", str(results)]
    # Published from no store, or from a store without the run: one line, and no folder (not
    # half of one).
    from mlflow.tracking import MlflowClient

    other = f"sqlite:///{tmp_path / 'other.db'}"
    for needle in ("no MLflow store at", summary["mlflow_run_id"]):
        wrong = {**os.environ, "MLFLOW_TRACKING_URI": other}
        miss = tatd3([*script, "run", str(run_dir), "pend_tatd3_s0"],
                              capture_output=True, text=True, env=wrong, timeout=120)  # fmt: skip
        assert miss.returncode != 0 and needle in miss.stderr, miss.stderr
        assert len(miss.stderr.strip().splitlines()) == 1, miss.stderr
        assert list(results.iterdir()) == [], miss.stderr
        MlflowClient(tracking_uri=other).search_experiments()  # now a store, without the run
    env = {**os.environ, "MLFLOW_TRACKING_URI": uri, "OMP_NUM_THREADS": "1"}
    pub = tatd3(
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
    table = tatd3([*script, "table"], capture_output=True, text=True, env=env, timeout=120)
    assert table.returncode == 0, table.stderr
    row = [line for line in table.stdout.splitlines() if line.startswith("| pend_tatd3 |")]
    assert len(row) == 1 and "not reached" in row[0]
    config = yaml.safe_load((run_dir / "config.yaml").read_text())
    assert row[0].split("|")[6].strip() == str(config["train"]["eval_episodes"])  # its protocol
    # The published store holds the run's copy, whole, with the test evaluations; publishing
    # the name again replaces the copy rather than adding one.
    from tatd3.publish import store as pubstore

    store = f"sqlite:///{results / 'mlflow.db'}"
    source, dst = MlflowClient(tracking_uri=uri), MlflowClient(tracking_uri=store)

    def copies():
        ids = [e.experiment_id for e in dst.search_experiments()]
        return dst.search_runs(ids, "tags.published = 'pend_tatd3_s0'")

    (copy,) = copies()
    assert copy.data.tags["published_group"] == "pend_tatd3"
    assert copy.data.tags["tatd3.exported_from"] == summary["mlflow_run_id"]
    assert copy.data.params == source.get_run(summary["mlflow_run_id"]).data.params
    for key in ("eval/mean", "train/episode_return"):
        ours = [(m.step, m.value) for m in dst.get_metric_history(copy.info.run_id, key)]
        theirs = source.get_metric_history(summary["mlflow_run_id"], key)
        assert sorted(ours) == sorted((m.step, m.value) for m in theirs)
    assert copy.data.metrics["test/policy_mean"] == pytest.approx(published["mean"])
    final = json.loads((got / "eval_final.json").read_text())["mean"]
    assert copy.data.metrics["test/final_mean"] == pytest.approx(final)
    new_id = pubstore.store_run(uri, summary["mlflow_run_id"], "pend_tatd3_s0", got,
                               results / "mlflow.db", summary["env_steps"])  # fmt: skip
    import sqlite3  # MLflow's client caches its engine per URI: read the renamed file anew

    active = (
        "select r.run_uuid from runs r join tags t on t.run_uuid = r.run_uuid where "
        "t.key = 'published' and t.value = 'pend_tatd3_s0' and r.lifecycle_stage = 'active'"
    )
    with sqlite3.connect(results / "mlflow.db") as db:
        assert db.execute(active).fetchall() == [(new_id,)] and new_id != copy.info.run_id
    # A folder published before the store existed goes in from its CSVs, in place of the copy.
    imported = pubstore.import_folder(got, results / "mlflow.db", {"train.utd": "1"}, "tatd3")
    with sqlite3.connect(results / "mlflow.db") as db:
        now_active = db.execute(active).fetchall()
        evals_logged = db.execute(
            "select step, value from metrics where run_uuid = ? and key = 'eval/mean' "
            "order by step",
            (imported,),
        ).fetchall()
        params = dict(db.execute("select key, value from params where run_uuid = ?", (imported,)))
        tags = dict(db.execute("select key, value from tags where run_uuid = ?", (imported,)))
    assert now_active == [(imported,)]
    assert evals_logged == list(zip(evals["env_step"], evals["mean"], strict=True))
    assert params["env.action_repeat"] == "2" and params["train.utd"] == "1"
    assert tags["tatd3.imported_from"] == "csv" and tags["published_group"] == "pend_tatd3"
    assert not (results / "mlflow.db.partial").exists()


@pytest.mark.slow
def test_killed_run_publishes_what_its_checkpoint_holds(tmp_path, mlflow_db):
    uri = mlflow_db(tmp_path / "mlflow.db")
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
    # What a resume that replayed differently left before the Box2D fix: an episode in MLflow
    # at a step where none of the checkpoint's ended (and the resumed logger skipped the rest).
    run_id = checkpoint["mlflow_run_id"]
    ghost = checkpoint["episode_end_env_steps"][-1] - 7
    client.log_metric(run_id, "train/episode_return", -5000.0, step=ghost)
    pub_dir = tmp_path / "results"
    script = [*TATD3, "publish", "--results", str(pub_dir)]
    env = {**os.environ, "MLFLOW_TRACKING_URI": uri, "OMP_NUM_THREADS": "1"}
    # Without config.yaml (a PBT member has none), the checkpoint's config is published.
    config = yaml.safe_load((run_dir / "config.yaml").read_text())
    (run_dir / "config.yaml").unlink()
    pub = tatd3(
        [*script, "run", str(run_dir), "killed_s0"], capture_output=True, text=True, env=env
    )
    assert pub.returncode == 0, pub.stderr
    assert yaml.safe_load((pub_dir / "killed_s0/config.yaml").read_text()) == config
    assert "killed_s0: MLflow's episode history differs from the run's checkpoint at 1 steps" in (
        pub.stderr
    )
    progress = json.loads((pub_dir / "killed_s0/progress.json").read_text())
    assert progress["finished"] is False and progress["env_steps"] == checkpoint["env_steps"]
    episodes = pd.read_csv(pub_dir / "killed_s0/episodes.csv")
    assert episodes["return"].tolist() == pytest.approx(checkpoint["episode_returns"])
    assert episodes["env_step"].tolist() == checkpoint["episode_end_env_steps"]
    # The published copy follows the checkpoint too, for the notebooks that read it.
    store = MlflowClient(tracking_uri=f"sqlite:///{pub_dir / 'mlflow.db'}")
    (copy,) = store.search_runs([e.experiment_id for e in store.search_experiments()])
    points = store.get_metric_history(copy.info.run_id, "train/episode_return")
    assert sorted(m.step for m in points) == checkpoint["episode_end_env_steps"]
    assert copy.data.tags["tatd3.histories_from"] == "checkpoint"
    assert (pub_dir / "killed_s0/learning_curve.png").is_file()
    assert not (pub_dir / "killed_s0/policy.pt").exists()
    assert not (pub_dir / "killed_s0/best.pt").exists()
    # --test-best (a snapshot of unfinished runs): the best policy so far, and its test over
    # --episodes, which `tatd3 evaluate` repeats on the copy.
    tested = tatd3(
        [*script, "run", str(run_dir), "killed_best_s0", "--test-best", "--episodes", "3"],
        capture_output=True,
        text=True,
        env=env,
    )
    assert tested.returncode == 0, tested.stderr
    folder = pub_dir / "killed_best_s0"
    result = json.loads((folder / "eval_best.json").read_text())
    best_step = load_checkpoint(run_dir / "checkpoints/best.pt")["step"]
    assert (result["checkpoint"], result["step"], result["episodes"]) == ("best.pt", best_step, 3)
    assert result["best_eval_mean"] == progress["best_eval_mean"]
    assert not (folder / "eval.json").exists()
    again = run_cli("evaluate", f"checkpoint={folder / 'best.pt'}", "episodes=3", cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    assert json.loads((folder / "eval.json").read_text())["returns"] == result["returns"]
    # Where the unfinished runs stand, one row each (a snapshot's table.md).
    rows = tatd3([*script, "progress"], capture_output=True, text=True, env=env)
    assert rows.returncode == 0, rows.stderr
    (row,) = [line for line in rows.stdout.splitlines() if line.startswith("| killed_best_s0 ")]
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[8] == (f"{result['mean']:.1f} ± {result['std']:.1f}, step {best_step:,} (3)")
    (row,) = [line for line in rows.stdout.splitlines() if line.startswith("| killed_s0 ")]
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[8] == "—"
    assert cells[1] == "Pendulum-v1"
    assert cells[2] == f"{checkpoint['step']:,} / 100,000"
    assert cells[3] == str(len(checkpoint["episode_returns"]))
    assert float(cells[4]) == pytest.approx(np.mean(checkpoint["episode_returns"][-100:]), abs=0.05)
    _check_merge_progress(tmp_path, pub_dir / "killed_s0", script, env)


def _check_merge_progress(tmp_path, snapped, script, env):
    """A snapshot's merge: per run, the further of this snapshot and the last."""
    steps = json.loads((snapped / "progress.json").read_text())["total_steps"]
    last, now, published = tmp_path / "last", tmp_path / "now", tmp_path / "published"

    def put(root, name, total_steps):
        shutil.copytree(snapped, root / name)
        progress = json.loads((root / name / "progress.json").read_text())
        progress["total_steps"] = total_steps
        (root / name / "progress.json").write_text(json.dumps(progress))

    # The last snapshot, from a checkout that has gone: one run further than it is now, one
    # behind, one this checkout has not started again, and one that has finished since.
    put(last, "further_s0", steps + 5000)
    put(last, "behind_s0", steps - 1)
    put(last, "not_restarted_s0", steps)
    put(last, "finished_s0", steps)
    (last / "further_s0/snapshot.json").write_text('{"at": "then", "cpu": "other CPU"}')
    for name in ("further_s0", "behind_s0"):
        put(now, name, steps)
    (published / "finished_s0").mkdir(parents=True)
    (published / "finished_s0/summary.json").write_text("{}")
    merge = [*script[:-1], str(now), "merge-progress", str(last), "--cpu", "this CPU"]
    out = tatd3([*merge, "--published", str(published)], env=env)
    assert out.returncode == 0, out.stderr
    assert sorted(p.name for p in now.iterdir()) == ["behind_s0", "further_s0", "not_restarted_s0"]

    def total(name):
        return json.loads((now / name / "progress.json").read_text())["total_steps"]

    assert (total("further_s0"), total("behind_s0")) == (steps + 5000, steps)
    assert f"further_s0: the last snapshot's {steps + 5000:,} steps kept" in out.stdout
    assert "behind_s0" not in out.stdout
    stamps = {p.parent.name: json.loads(p.read_text())["cpu"] for p in now.glob("*/snapshot.json")}
    assert stamps == {"further_s0": "other CPU", "behind_s0": "this CPU"}
    rows = tatd3([*script[:-1], str(now), "progress"], capture_output=True, text=True, env=env)
    (row,) = [line for line in rows.stdout.splitlines() if line.startswith("| further_s0 ")]
    assert row.rstrip().endswith("| then, other CPU |")


@pytest.mark.slow
def test_published_study_has_its_trials_figures_and_mlflow_runs(tmp_path, mlflow_db):
    mlflow_db(tmp_path / "mlflow.db")
    import optuna
    from mlflow.tracking import MlflowClient
    from optuna.distributions import CategoricalDistribution, FloatDistribution
    from optuna.trial import TrialState, create_trial

    storage = f"sqlite:///{tmp_path / 'optuna.db'}"
    study = optuna.create_study(study_name="s", storage=storage, direction="maximize")
    dists = {
        "agent.actor_lr": FloatDistribution(1e-5, 3e-3, log=True),
        "agent.batch_size": CategoricalDistribution([64, 256, 1024]),
        "agent.exploration_noise": FloatDistribution(0.05, 0.5),
    }
    rng = np.random.default_rng(0)
    for i in range(12):
        params = {
            "agent.actor_lr": float(10 ** rng.uniform(-5, -2.6)),
            "agent.batch_size": [64, 256, 1024][i % 3],
            "agent.exploration_noise": float(rng.uniform(0.05, 0.5)),
        }
        at_10k = -100 + 20 * np.log2(params["agent.batch_size"] / 64) + rng.normal()
        state = [TrialState.COMPLETE] * 6 + [TrialState.PRUNED] * 4 + [TrialState.FAIL] * 2
        iv = (
            {10000: at_10k}
            if state[i] != TrialState.COMPLETE
            else {10000: at_10k, 30000: 2 * at_10k}
        )
        study.add_trial(create_trial(
            state=state[i], params=params, distributions=dists, intermediate_values=iv,
            value=2 * at_10k if state[i] == TrialState.COMPLETE else None,
            user_attrs={"mlflow_run_id": f"run{i}"},
        ))  # fmt: skip
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = MlflowClient(tracking_uri=uri)
    exp = client.create_experiment("tatd3")
    parent = client.create_run(exp, run_name="sweep-s", tags={"role": "sweep"}).info.run_id
    kids = []
    for i, study_name in enumerate(["s", "s", "other"]):
        tags = {"study": study_name, "trial": str(i), "mlflow.parentRunId": parent}
        kid = client.create_run(exp, run_name=f"{study_name}/t{i}-s0", tags=tags).info.run_id
        for step in (600, 1200, 1800):
            client.log_metric(kid, "eval/mean", step / 100 + i, step=step)
        client.set_terminated(kid, "FINISHED")
        kids.append(kid)
    out = tmp_path / "published"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    script = [*TATD3, "publish-study", "s"]
    pub = tatd3([*script, "--storage", storage, "--tracking", uri, "--out", str(out)],
                         capture_output=True, text=True, env=env, timeout=300)  # fmt: skip
    assert pub.returncode == 0, pub.stderr
    table = pd.read_csv(out / "trials.csv")
    assert len(table) == 12 and (table["state"] == "FAIL").sum() == 2
    importances = pd.read_csv(out / "importances.csv")
    # Failed trials are in no figure; a pruned trial's value is not an objective.
    counts = importances.groupby("target")["n_trials"].first().to_dict()
    assert counts == {"final": 6, "eval@10000": 10, "eval@30000": 6}
    # The objective's importances by both methods: fANOVA, and optuna-dashboard's PED-ANOVA.
    methods = importances.groupby("target")["evaluator"].agg(lambda e: sorted(set(e))).to_dict()
    assert [m.split()[0] for m in methods["final"]] == ["PED-ANOVA", "fANOVA"]
    assert [m.split()[0] for m in methods["eval@10000"]] == ["fANOVA"]
    top = importances[importances["target"] == "eval@10000"].nlargest(1, "importance")
    assert top["param"].item() == "agent.batch_size"  # what the values were made of
    for name in ("importances.png", "history.png", "parallel_final.png",
                 "parallel_eval_10000.png", "slice_actor_lr.png", "slice_batch_size.png",
                 "slice_exploration_noise.png", "by_batch_size.csv"):  # fmt: skip
        assert (out / name).is_file(), name
    copied = MlflowClient(tracking_uri=f"sqlite:///{out / 'mlflow.db'}")
    runs = copied.search_runs([e.experiment_id for e in copied.search_experiments()])
    by_name = {r.info.run_name: r for r in runs}
    assert sorted(by_name) == ["s/t0-s0", "s/t1-s0", "sweep-s"]  # not the other study's
    new_parent = by_name["sweep-s"].info.run_id
    for i in (0, 1):
        run = by_name[f"s/t{i}-s0"]
        assert run.data.tags["mlflow.parentRunId"] == new_parent
        assert run.data.tags["tatd3.exported_from"] == kids[i] and run.info.status == "FINISHED"
        history = copied.get_metric_history(run.info.run_id, "eval/mean")
        assert [(m.step, m.value) for m in history] == [(s, s / 100 + i) for s in (600, 1200, 1800)]
    # The storage is published too, and a lost one comes back from trials.csv alone.
    published = optuna.load_study(study_name="s", storage=f"sqlite:///{out / 'optuna.db'}")
    restored_uri = f"sqlite:///{tmp_path / 'restored.db'}"
    spec = tmp_path / "s.yaml"
    spec.write_text(yaml.safe_dump({
        "study": "s", "base_overrides": ["+experiment=paper_normal"],
        "params": {
            "agent.actor_lr": {"type": "float", "low": 1e-5, "high": 3e-3, "log": True},
            "agent.batch_size": {"type": "categorical", "choices": [64, 256, 1024]},
            "agent.exploration_noise": {"type": "float", "low": 0.05, "high": 0.5},
        },
    }))  # fmt: skip
    restore = [*TATD3, "restore-study", str(out / "trials.csv"),
               str(spec), "--storage", restored_uri, "train.progress=false"]  # fmt: skip
    done = tatd3(restore, capture_output=True, text=True, env=env, timeout=120)
    assert done.returncode == 0 and "12 trials" in done.stdout, done.stderr
    restored = optuna.load_study(study_name="s", storage=restored_uri)
    assert restored.metric_names == ["eval/mean (last 3)"]  # the spec's measure, as in a sweep

    def rows(s):
        return [(t.number, t.state, t.value, t.params, t.intermediate_values) for t in s.trials]

    assert rows(published) == rows(study) and rows(restored) == rows(study)
    best = restored.best_trial
    assert best.user_attrs["overrides"][:2] == ["+experiment=paper_normal", "train.progress=false"]
    assert f"agent.batch_size={best.params['agent.batch_size']}" in best.user_attrs["overrides"]
    again = tatd3(restore, capture_output=True, text=True, env=env, timeout=120)
    assert again.returncode == 2 and again.stderr.strip().count("\n") == 0
    assert "already exists" in again.stderr and "Traceback" not in again.stderr
    broken = table.copy()
    broken.loc[broken["state"] == "COMPLETE", "value"] = None  # a hand-edited table
    broken.to_csv(tmp_path / "broken.csv", index=False)
    bad = tatd3([*TATD3, "restore-study", str(tmp_path / "broken.csv"), str(spec),
                          "--storage", f"sqlite:///{tmp_path / 'broken.db'}"],
                         capture_output=True, text=True, env=env, timeout=120)  # fmt: skip
    assert bad.returncode == 2 and "values should be set" in bad.stderr, bad.stderr
    assert not (tmp_path / "broken.db").exists()  # checked before anything is written
    # Publishing again (the study went on) replaces the copies; it does not add a second set.
    again = tatd3([*script, "--storage", storage, "--tracking", uri, "--out", str(out)],
                           capture_output=True, text=True, env=env, timeout=300)  # fmt: skip
    assert again.returncode == 0, again.stderr
    copied = MlflowClient(tracking_uri=f"sqlite:///{out / 'mlflow.db'}")
    runs = copied.search_runs([e.experiment_id for e in copied.search_experiments()])
    assert sorted(r.info.run_name for r in runs) == ["s/t0-s0", "s/t1-s0", "sweep-s"]
    assert not (out / "mlflow.db.partial").exists() and not (out / "optuna.db.partial").exists()


@pytest.mark.slow
def test_pbt_vs_static_reads_both_sides_and_draws_them(tmp_path, capsys):
    """sweeps/pbt_future_work.yaml (shrunk to Pendulum) against a 2-seed population of the
    same budget: the table's figures are the runs' own, and bad dirs are one line."""
    import yaml
    from conftest import TINY

    spec = yaml.safe_load((REPO / "sweeps" / "pbt_future_work.yaml").read_text())
    spec["pbt"].update({"population": 4, "interval": 400})
    spec["base_overrides"] = ["tracking.video=false"]
    (tmp_path / "pbt.yaml").write_text(yaml.safe_dump(spec))
    budget = [*TINY, "train.total_steps=1200", "tracking.enabled=false"]
    pbt = run_cli("sweep", str(tmp_path / "pbt.yaml"), "workers=1", *budget, cwd=tmp_path)
    assert pbt.returncode == 0, pbt.stderr
    # The static side runs longer, as the validation's 5 seeds against PBT's 8 members.
    static = run_cli("train", *budget, "train.total_steps=2000", "train.seeds=[0,1]",
                     f"hydra.run.dir={tmp_path / 'static'}", cwd=tmp_path)  # fmt: skip
    assert static.returncode == 0, static.stderr
    members = tmp_path / "runs/sweeps/pbt_future_work/pbt"
    script = [sys.executable, str(REPO / "experiments/pbt_vs_static.py"), "--pbt", str(members)]
    out = tatd3([*script, "--static", str(tmp_path / "static"), "--out",
                          str(tmp_path / "cmp")], capture_output=True, text=True)  # fmt: skip
    assert out.returncode == 0, out.stderr
    # 4 x 1200 frames against 2 x 2000: not the same total, and the line says so.
    assert "4,800 env frames in all and the static ones 4,000: not the same total" in out.stderr
    table = pd.read_csv(tmp_path / "cmp/table.csv")
    assert list(table["runs"]) == [4, 1, 2, 2, 2]
    sides = {
        "pbt": sorted(members.glob("m*/summary.json")),
        "static": sorted((tmp_path / "static").glob("*/summary.json")),
    }
    for group, paths in sides.items():
        finals = [json.loads(p.read_text())["final_eval_mean"] for p in paths]
        row = table[table["group"] == group].iloc[0]
        assert row["final_eval_median"] == pytest.approx(np.median(finals))
        assert row["final_eval_min"] == pytest.approx(min(finals))
        frames = 1200 if group == "pbt" else 2000
        assert row["env_frames_per_run"] == frames
        assert row["env_frames_total"] == frames * len(paths)
    # At PBT's total (4,800 frames, 2,400 per static run, past their 2,000): whole.
    assert table.iloc[4]["env_frames_total"] == 4000
    assert table.iloc[4]["final_eval_median"] == table.iloc[2]["final_eval_median"]
    # The static runs cut at PBT's 1200 frames per run: their evaluations up to then.
    cut = table.iloc[3]
    assert cut["env_frames_per_run"] == 1200 and cut["env_frames_total"] == 2400
    at_1200 = [
        [e["mean"] for e in json.loads(p.read_text())["evals"] if e["env_step"] <= 1200]
        for p in sides["static"]
    ]
    assert cut["final_eval_median"] == pytest.approx(np.median([v[-1] for v in at_1200]))
    assert cut["best_eval_median"] == pytest.approx(np.median([max(v) for v in at_1200]))
    best_final = max(json.loads(p.read_text())["final_eval_mean"] for p in sides["pbt"])
    assert table.iloc[1]["final_eval_median"] == pytest.approx(best_final)
    assert (tmp_path / "cmp/curves.png").stat().st_size > 10_000
    assert json.loads((tmp_path / "cmp/sources.json").read_text())["static"]
    bad = tatd3([*script, "--static", str(tmp_path / "nope"), "--out",
                          str(tmp_path / "bad")], capture_output=True, text=True)  # fmt: skip
    assert bad.returncode == 2 and "is not a directory" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1 and not (tmp_path / "bad").exists()
    _check_pbt_so_far_against_the_published_winner(tmp_path, members, capsys)


def _check_pbt_so_far_against_the_published_winner(tmp_path, members, capsys):
    """--unfinished on a snapshot's progress.json files (a snapshot's members, made
    by publish.py's progress_summary from each member's checkpoint), against --static in the
    published layout: <study>/validation.csv ranks the trials (the committed table's copy),
    whose runs are <study>_validate_t<trial>_s<seed> (here the 2 static runs). In this
    process: the script's command line is checked above."""
    sys.path.insert(0, str(REPO / "experiments"))
    import pbt_vs_static

    from tatd3.publish import runs as publish

    snap = tmp_path / "in_progress"
    for m in sorted(members.glob("m*")):
        folder = snap / f"pbt_future_work_s{m.name[1:]}"
        folder.mkdir(parents=True)
        state = publish.load_state(m / "checkpoints" / "final.pt")
        (folder / "progress.json").write_text(json.dumps(publish.progress_summary(state)))
    (snap / "other_run_s0").mkdir()  # another unfinished run of the snapshot: not a member
    shutil.copy2(snap / "pbt_future_work_s0/progress.json", snap / "other_run_s0")
    results = tmp_path / "results"
    (results / "future_work").mkdir(parents=True)
    table = REPO / "experiments/results/future_work/validation.csv"
    shutil.copy2(table, results / "future_work")
    ranked = pd.read_csv(table).sort_values("rank")
    first, second = (int(t) for t in ranked["trial"].iloc[:2])
    statics = sorted((tmp_path / "static").glob("*/summary.json"))
    for i, path in enumerate(statics):
        (results / f"future_work_validate_t{first}_s{1000 + i}").mkdir()
        shutil.copy2(path, results / f"future_work_validate_t{first}_s{1000 + i}")
    shutil.copytree(results / f"future_work_validate_t{first}_s1000",
                    results / f"future_work_validate_t{second}_s1000")  # fmt: skip
    args = ["--pbt", str(snap), "--unfinished", "--members", "pbt_future_work_s*",
            "--static", str(results)]  # fmt: skip
    capsys.readouterr()
    assert pbt_vs_static.main([*args, "--out", str(tmp_path / "so_far")]) == 0
    err = capsys.readouterr().err
    assert "PBT is unfinished: 1,200 env frames per run so far" in err
    assert "not the same total" not in err
    table = pd.read_csv(tmp_path / "so_far/table.csv")
    groups = list(table["group"])
    assert groups[0] == "pbt, unfinished (1,200 frames per run so far)"
    assert groups[1].startswith("pbt: best member (pbt_future_work_s")  # not other_run_s0
    assert groups[2:] == [
        f"static: trial {first}",
        f"static: trial {first}, cut at pbt's agent steps per run",
        f"static: trial {first}, cut at pbt's total frames",
    ]
    assert list(table["runs"]) == [4, 1, 2, 2, 2] and len(statics) == 2
    # PBT's 4 x 1,200 frames over the 2 static runs: 2,400 each, past their 2,000, so whole.
    assert list(table["env_frames_total"])[3:] == [2400, 4000]
    assert table.iloc[4]["final_eval_median"] == table.iloc[2]["final_eval_median"]
    # 3 members' 3,600 frames are 1,800 per static run: their evaluations up to then.
    three = ["--pbt", str(snap), "--unfinished", "--members", "pbt_future_work_s[0-2]",
             "--static", str(results), "--out", str(tmp_path / "three")]  # fmt: skip
    assert pbt_vs_static.main(three) == 0
    level = pd.read_csv(tmp_path / "three/table.csv").iloc[4]
    assert level["env_frames_per_run"] == 1800 and level["env_frames_total"] == 3600
    at_1800 = [[e["mean"] for e in json.loads(p.read_text())["evals"] if e["env_step"] <= 1800]
               for p in statics]  # fmt: skip
    assert level["final_eval_median"] == pytest.approx(np.median([v[-1] for v in at_1800]))
    finals = [json.loads(p.read_text())["final_eval_mean"] for p in statics]
    assert table.iloc[2]["final_eval_median"] == pytest.approx(np.median(finals))
    md = (tmp_path / "so_far/table.md").read_text().splitlines()
    assert len(md) == 2 + 5 and md[2].startswith("| pbt, unfinished (1,200 frames per run")
    assert (tmp_path / "so_far/curves.png").is_file()
    # --static-trial picks another ranked trial; one the table lacks is one line.
    other = ["--static-trial", str(second), "--out", str(tmp_path / "t2")]
    assert pbt_vs_static.main([*args, *other]) == 0
    assert list(pd.read_csv(tmp_path / "t2/table.csv")["runs"])[2] == 1
    with pytest.raises(
        SystemExit, match="^pbt_vs_static: --static-trial -1 is not in .*; allowed: "
    ):
        pbt_vs_static.main([*args, "--static-trial", "-1", "--out", str(tmp_path / "wrong")])
    assert not (tmp_path / "wrong").exists()


def test_episode_cut_reads_the_published_validation_at_300_episodes(tmp_path):
    """experiments/episode_cut.py on the committed validation runs: each run's first 300
    episodes, checked against its own CSVs; a bad --episodes is one line and exit 2."""
    script = [sys.executable, str(REPO / "experiments/episode_cut.py")]
    results = REPO / "experiments/results"
    out = tatd3([*script, str(results), "--out", str(tmp_path / "cut.csv")],
                         capture_output=True, text=True)  # fmt: skip
    assert out.returncode == 0, out.stderr
    table = pd.read_csv(tmp_path / "cut.csv")
    assert len(table) == len(list(results.glob("future_work_validate_t*_s*")))
    for row in table.itertuples():
        folder = results / f"future_work_validate_t{row.trial}_s{row.seed}"
        eps = pd.read_csv(folder / "episodes.csv")
        evals = pd.read_csv(folder / "evals.csv")
        assert row.frames_at_cut == eps.loc[eps["episode"] == 300, "env_step"].item()
        inside = evals[evals["env_step"] <= row.frames_at_cut]
        hits = inside.loc[inside["mean"] >= 300, "env_step"]
        assert (pd.isna(row.frames_to_eval_300) and hits.empty) or row.frames_to_eval_300 == (
            hits.iloc[0]
        )
        assert row.best_eval_by_cut == pytest.approx(inside["mean"].max())
        if not pd.isna(row.frames_to_eval_300):  # a hit within the cut is the run's first
            assert row.frames_to_eval_300 == evals.loc[evals["mean"] >= 300, "env_step"].iloc[0]
    whole = pd.read_csv(results / "future_work/validation.csv")
    assert set(table["trial"]) == set(whole["trial"])  # every validated config, 5 seeds each
    assert table.groupby("trial").size().eq(5).all()
    bad = tatd3([*script, str(results), "--episodes", "50"], capture_output=True,
                         text=True)  # fmt: skip
    assert bad.returncode == 2
    assert bad.stderr.splitlines() == ["--episodes=50 is invalid; allowed: an integer >= 100"]


@pytest.mark.slow
def test_figures_draws_the_published_groups_into_the_named_file(tmp_path):
    """``publish.py figures <groups> --name``: every seed of each group, into its own file
    (the README's main figure, learning_curves.png, is left alone)."""
    for seed in (0, 2):
        src = REPO / "experiments/results" / f"normal_tuned_s{seed}"
        (tmp_path / src.name).mkdir()
        for csv in ("episodes.csv", "evals.csv"):
            shutil.copy(src / csv, tmp_path / src.name / csv)
    script = [*TATD3, "publish", "--results", str(tmp_path)]
    out = tatd3([*script, "figures", "normal_tuned", "--name", "tuned.png"],
                         capture_output=True, text=True)  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == str(tmp_path / "tuned.png")
    assert (tmp_path / "tuned.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not (tmp_path / "learning_curves.png").exists()
    # A Hardcore group (its config.yaml names the env): drawn against Hardcore's milestones.
    src = REPO / "experiments/results/hardcore_tatd3_s1"
    shutil.copytree(src, tmp_path / src.name, ignore=shutil.ignore_patterns("*.pt", "*.png"))
    out = tatd3([*script, "figures", "hardcore_tatd3", "--name", "hard.png"],
                         capture_output=True, text=True)  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "hard.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_two_publishes_side_by_side_keep_both_edits_of_the_store(tmp_path):
    """Each edit copies the store and renames its copy over it: two at once must take turns,
    or the later rename drops the other's run."""
    import sqlite3
    import threading

    from tatd3.publish import store as published_store

    store = tmp_path / "mlflow.db"
    with sqlite3.connect(store) as db:
        db.execute("create table runs (name text)")
    db.close()
    inside = threading.Event()

    def edit(name: str, hold: float) -> None:
        with published_store.editing(store) as uri:
            inside.set()
            time.sleep(hold)  # the other edit starts meanwhile
            con = sqlite3.connect(uri.removeprefix("sqlite:///"))
            with con:
                con.execute("insert into runs values (?)", (name,))
            con.close()

    first = threading.Thread(target=edit, args=("a", 0.5))
    first.start()
    inside.wait(10)
    second = threading.Thread(target=edit, args=("b", 0.0))
    second.start()
    first.join(20)
    second.join(20)
    con = sqlite3.connect(store)
    assert sorted(r[0] for r in con.execute("select name from runs")) == ["a", "b"]
    con.close()
    assert not list(tmp_path.glob("*.partial"))


@pytest.mark.slow
def test_a_nested_study_store_converts_to_one_experiment_per_study(tmp_path):
    """A store from before studies had experiments of their own (trials nested under the
    study's run in ``tatd3``) converts in place: the same run ids, top level in an
    experiment named after the study, each COMPLETE trial with its objective."""
    from mlflow.tracking import MlflowClient

    from tatd3.publish.layout import convert_study

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = MlflowClient(tracking_uri=uri)
    exp = client.create_experiment("tatd3")
    parent = client.create_run(exp, run_name="sweep-s", tags={"role": "sweep", "study": "s"})
    kids = [
        client.create_run(
            exp, tags={"study": "s", "trial": str(i), "mlflow.parentRunId": parent.info.run_id}
        )  # fmt: skip
        for i in range(2)
    ]
    other = client.create_run(exp, tags={"group": "plain"})  # a plain run stays where it is
    done = convert_study(uri, "s", {0: 1.5})
    assert done["moved"] == 3 and done["unnested"] == 2 and done["objectives"] == 1
    study_exp = client.get_experiment_by_name("s")
    runs = client.search_runs([study_exp.experiment_id])
    assert {r.info.run_id for r in runs} == {parent.info.run_id, *(k.info.run_id for k in kids)}
    for r in runs:
        assert "mlflow.parentRunId" not in r.data.tags
        if r.info.run_id != parent.info.run_id:
            assert r.data.tags["study_run_id"] == parent.info.run_id
    assert client.get_run(kids[0].info.run_id).data.metrics["objective"] == 1.5
    assert "objective" not in client.get_run(kids[1].info.run_id).data.metrics
    assert client.get_run(other.info.run_id).info.experiment_id == exp
    assert convert_study(uri, "s", {0: 1.5})["moved"] == 0  # again: nothing to do

"""Real Optuna sweeps on Pendulum-v1 with tiny budgets: sqlite files and a real PostgreSQL."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import optuna
import pytest
import yaml
from conftest import PG_PASSWORD, REPO, TATD3, TINY, refused, run_cli, start_cli, trials
from mlflow.tracking import MlflowClient

from tatd3.checkpoint import load_checkpoint
from tatd3.progress import Progress
from tatd3.sweep.measures import Measure

pytestmark = pytest.mark.filterwarnings("ignore")


def write_spec(path: Path, **overrides) -> Path:
    spec = {
        "study": "t",
        "objective": {"metric": "eval/mean", "aggregate": "last_k_mean", "k": 2},
        "sampler": {"name": "random", "seed": 0},
        "pruner": {"name": "none"},
        "seeds_per_trial": 1,
        "base_overrides": ["tracking.video=false"],
        "heartbeat": {"interval": 1, "grace": 4},
        "params": {
            "agent.actor_lr": {"type": "float", "low": 1e-4, "high": 3e-3, "log": True},
            "agent.batch_size": {"type": "categorical", "choices": [16, 32, 64]},
            "agent.exploration_noise": {"type": "float", "low": 0.05, "high": 0.5},
        },
    }
    spec.update(overrides)
    path.write_text(yaml.safe_dump(spec))
    return path


def children(uri: str, study: str = "t"):
    client = MlflowClient(tracking_uri=uri)
    exps = [e.experiment_id for e in client.search_experiments()]
    runs = client.search_runs(exps, filter_string=f"tags.study = '{study}'")
    parent = [r for r in runs if r.data.tags.get("role") == "sweep"]
    return parent, [r for r in runs if r.data.tags.get("role") != "sweep"]


@pytest.mark.slow
def test_four_trials_two_workers_tracked_in_mlflow(tmp_path, mlflow_db):
    mlflow_db(tmp_path / "mlflow.db")
    spec = write_spec(tmp_path / "s.yaml")
    out = run_cli("sweep", str(spec), "n_trials=4", "workers=2", *TINY, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    done = trials(f"sqlite:///{tmp_path / 'optuna.db'}")
    assert [t.state.name for t in done] == ["COMPLETE"] * 4
    assert len({t.user_attrs["worker_pid"] for t in done}) == 2  # both workers ran trials
    assert len({t.params["agent.actor_lr"] for t in done}) == 4
    parent, kids = children(f"sqlite:///{tmp_path / 'mlflow.db'}")
    assert len(parent) == 1 and parent[0].info.status == "FINISHED"
    best = max(done, key=lambda t: t.value)
    assert parent[0].data.metrics["best_value"] == pytest.approx(best.value)
    assert parent[0].data.tags["best_trial"] == str(best.number)
    assert sorted(int(r.data.tags["trial"]) for r in kids) == [0, 1, 2, 3]
    client = MlflowClient(tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}")
    # One experiment per study, named after it: the trials are top-level runs beside the
    # summary run, each with the trial's value as its `objective` metric.
    study_exp = client.get_experiment_by_name("t")
    assert parent[0].info.experiment_id == study_exp.experiment_id
    by_number = {t.number: t for t in done}
    for run in kids:
        assert run.info.status == "FINISHED" and run.data.tags["trial_state"] == "COMPLETE"
        assert run.info.experiment_id == study_exp.experiment_id
        assert "mlflow.parentRunId" not in run.data.tags
        assert run.data.tags["study_run_id"] == parent[0].info.run_id
        assert "param.agent.batch_size" in run.data.tags
        trial = by_number[int(run.data.tags["trial"])]
        assert run.data.metrics["objective"] == pytest.approx(trial.value)
    assert [a.path for a in client.list_artifacts(parent[0].info.run_id)] == ["s.yaml"]
    assert "done 4" in out.stdout
    assert "checkpoint written" not in out.stdout  # trials' status lines would break the bar
    # The study's history on the parent run, for MLflow's charts: each trial's value at its
    # number; the best as it improved. A rerun of the finished study logs nothing twice.
    # (One worker: two would start only to find nothing left, ~8 s of a core.)
    again = run_cli("sweep", str(spec), "n_trials=4", "workers=1", *TINY, cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    run_id = parent[0].info.run_id
    values = client.get_metric_history(run_id, "trial/value")
    assert sorted((m.step, m.value) for m in values) == [(t.number, t.value) for t in done]
    best_history = [m.value for m in client.get_metric_history(run_id, "best_value")]
    assert best_history[-1] == pytest.approx(best.value)
    assert best_history == sorted(best_history)  # maximize: it only goes up


@pytest.mark.slow
def test_pruner_prunes_and_rerun_resumes(tmp_path):
    spec = write_spec(
        tmp_path / "s.yaml",
        pruner={
            "name": "percentile",
            "percentile": 1.0,
            "n_startup_trials": 1,
            "n_warmup_steps": 0,
        },
    )
    args = [str(spec), "workers=1", *TINY, "tracking.enabled=false"]
    first = run_cli("sweep", *args, "n_trials=3", cwd=tmp_path)
    assert first.returncode == 0, first.stderr
    # One worker may take every core, but run_cli caps OpenMP at one thread, and that wins.
    assert "1 worker(s) x 1 thread(s)" in first.stdout + first.stderr
    storage = f"sqlite:///{tmp_path / 'optuna.db'}"
    before = trials(storage)
    assert len(before) == 3
    again = run_cli("sweep", *args, "n_trials=5", cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    after = trials(storage)
    assert len(after) == 5  # the 3 finished trials counted toward n_trials=5
    assert [t.params for t in after[:3]] == [t.params for t in before]
    assert any(t.state == optuna.trial.TrialState.PRUNED for t in after)
    same = run_cli("sweep", *args, "n_trials=5", cwd=tmp_path)
    assert same.returncode == 0 and len(trials(storage)) == 5  # nothing left to do


@pytest.mark.slow
def test_workers_auto_is_a_worker_a_core_and_the_first_line_says_so(tmp_path):
    from tatd3.sweep.cli import _auto_workers

    cpus = sorted(os.sched_getaffinity(0))
    try:
        for n in range(1, min(len(cpus), 2) + 1):  # what one core gets, and two where there are
            os.sched_setaffinity(0, cpus[:n])
            assert _auto_workers({"threads": 0, "n_trials": 8}) == (
                n,
                f" (workers=auto: {n} core(s))",
            )
            assert _auto_workers({"threads": 2, "n_trials": 8})[0] == max(1, n // 2)
            assert _auto_workers({"threads": 0, "n_trials": 1})[0] == 1  # no idle workers
    finally:
        os.sched_setaffinity(0, cpus)
    spec = write_spec(tmp_path / "s.yaml")
    out = run_cli("sweep", str(spec), "n_trials=1", *TINY, "tracking.enabled=false", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    first = next(line for line in out.stdout.splitlines() if line.startswith("tatd3 sweep:"))
    assert f"; 1 worker(s) x 1 thread(s) (workers=auto: {len(cpus)} core(s)); " in first, first


def test_nan_trial_fails_with_reason_and_sweep_goes_on(tmp_path, mlflow_db):
    mlflow_db(tmp_path / "mlflow.db")
    spec = write_spec(
        tmp_path / "s.yaml",
        params={"agent.critic_lr": {"type": "categorical", "choices": [1.0e30, 1.0e-3]}},
    )
    out = run_cli(
        "sweep",
        str(spec),
        "workers=1",
        "n_trials=3",
        *TINY,
        "train.log_every=100",
        "tracking.enabled=true",
        cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr
    done = trials(f"sqlite:///{tmp_path / 'optuna.db'}")
    failed = [t for t in done if t.state == optuna.trial.TrialState.FAIL]
    assert failed and all("nan" in t.user_attrs["fail_reason"] for t in failed)
    assert all(t.params["agent.critic_lr"] == 1e30 for t in failed)
    assert len(done) == 3
    _, kids = children(f"sqlite:///{tmp_path / 'mlflow.db'}")
    bad = [r for r in kids if r.data.tags["trial_state"] == "FAIL"]
    assert bad and all(r.info.status == "FAILED" for r in bad)


@pytest.mark.parametrize(
    "params,needle",
    [
        ({"agent.lr": {"type": "float", "low": 0.1, "high": 1}}, "unknown config key 'agent.lr'"),
        ({"agent.tau": {"type": "float", "low": 0.5, "high": 0.1}}, "low=0.5 must be below"),
        ({"agent.tau": {"type": "beta", "low": 0, "high": 1}}, "type='beta'"),
        ({"agent.tau": {"type": "float", "low": 0, "high": 1, "log": True}}, "log=true"),
        ({"agent.gamma": {"type": "categorical", "choices": []}}, "non-empty"),
    ],
)
def test_bad_spec_is_one_line(tmp_path, params, needle):
    spec = write_spec(tmp_path / "s.yaml", params=params)
    out = refused("sweep", str(spec), "n_trials=2", cwd=tmp_path)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], out.stderr
    if "unknown" in needle:
        assert "agent.actor_lr" in lines[0]  # lists the valid keys
    assert not (tmp_path / "optuna.db").exists()


def test_bad_sampler_and_override(tmp_path):
    spec = write_spec(tmp_path / "s.yaml", sampler={"name": "bayes"})
    out = refused("sweep", str(spec), cwd=tmp_path)
    assert out.returncode == 2 and "sampler.name='bayes'" in out.stderr
    spec = write_spec(tmp_path / "s.yaml")
    out = refused("sweep", str(spec), "agent.batchsize=3", cwd=tmp_path)
    assert out.returncode == 2 and "agent.batchsize" in out.stderr


@pytest.mark.slow
def test_best_exports_experiment_that_train_reproduces(tmp_path):
    """One path: a trial of a one-slot sweep is the run `tatd3 train` makes of its exported
    config on its seed, evaluation for evaluation. Its space has a shape key (the actors):
    each trial of a one-slot sweep gets a trainer of its own."""
    params = {
        "agent.actor_lr": {"type": "float", "low": 1e-4, "high": 3e-3, "log": True},
        "agent.n_actors": {"type": "categorical", "choices": [1, 2]},
    }
    spec = write_spec(tmp_path / "s.yaml", study="pytest_best_export", params=params,
                      enqueue=[{"agent.actor_lr": 1e-3, "agent.n_actors": 1},
                               {"agent.actor_lr": 2e-3, "agent.n_actors": 2}])  # fmt: skip
    out = run_cli(
        "sweep", str(spec), "workers=1", "n_trials=2", *TINY, "tracking.enabled=false", cwd=tmp_path
    )
    assert out.returncode == 0, out.stderr
    # Exported under the working directory, which every verb searches; the clone's conf/ is
    # left alone (it used to be written, wherever the command ran).
    exported = tmp_path / "conf" / "experiment" / "best" / "pytest_best_export.yaml"
    clone_copy = REPO / "conf" / "experiment" / "best" / "pytest_best_export.yaml"
    try:
        best = run_cli("best", "study=pytest_best_export", "top=2", cwd=tmp_path)
        assert best.returncode == 0, best.stderr
        assert "trial" in best.stdout and "COMPLETE" in best.stdout
        text = exported.read_text()
        assert text.startswith("# @package _global_")
        tree = yaml.safe_load(text)
        done = trials(f"sqlite:///{tmp_path / 'optuna.db'}", "pytest_best_export")
        top = max(done, key=lambda t: t.value)
        assert tree["agent"]["actor_lr"] == top.params["agent.actor_lr"]
        assert tree["defaults"] == [{"override /env": "pendulum"}]
        # The same best trial through another spelling of the storage: the file stays as is.
        again = run_cli("best", "study=pytest_best_export",
                        f"storage=sqlite:///{tmp_path / 'optuna.db'}", cwd=tmp_path)  # fmt: skip
        assert again.returncode == 0 and exported.read_text() == text, again.stderr
        assert sorted(t.params["agent.n_actors"] for t in done) == [1, 2]
        assert all(t.state.name == "COMPLETE" for t in done)
        run_dir = tmp_path / "repro"
        (seed,) = top.user_attrs["seeds"]
        assert seed == top.number * 1000  # the one seed rule: base + trial * 1000 + s
        train = run_cli(
            "train",
            "+experiment=best/pytest_best_export",
            f"train.seed={seed}",
            "tracking.enabled=false",
            "train.progress=false",
            f"hydra.run.dir={run_dir}",
            cwd=tmp_path,
        )
        assert train.returncode == 0, train.stderr
        saved = yaml.safe_load((run_dir / "config.yaml").read_text())
        assert saved["agent"]["actor_lr"] == top.params["agent.actor_lr"]
        assert saved["env"]["id"] == "Pendulum-v1" and saved["train"]["total_steps"] == 600
        trial_dir = tmp_path / "runs" / "sweeps" / "pytest_best_export"
        trial_run = trial_dir / f"trial_{top.number:04d}" / f"seed_{seed}" / "summary.json"
        evals = [json.loads(p.read_text())["evals"] for p in (trial_run, run_dir / "summary.json")]
        assert [e["mean"] for e in evals[0]] == [e["mean"] for e in evals[1]]
        assert not clone_copy.exists()
    finally:
        exported.unlink(missing_ok=True)
    missing = refused("best", "study=nope", cwd=tmp_path)
    assert missing.returncode == 2 and "pytest_best_export" in missing.stderr


@pytest.mark.slow
def test_best_validate_ranks_with_interval(tmp_path, mlflow_db):
    mlflow_db(tmp_path / "mlflow.db")
    import json

    spec = write_spec(tmp_path / "s.yaml")
    run_cli(
        "sweep", str(spec), "workers=1", "n_trials=2", *TINY, "tracking.enabled=false", cwd=tmp_path
    )
    validate = ["best", "study=t", "top=2", "validate=true", "seeds=2"]
    for bad, needle in (("chunk=-1", "chunk=-1 is invalid; allowed: an integer >= 0"),
                        ("top=2", "chunk=3 needs validate=true")):  # fmt: skip
        args = [*validate, bad] if bad != "top=2" else ["best", "study=t", "chunk=3"]
        out = refused(*args, f"out={tmp_path / 'b.yaml'}", cwd=tmp_path)
        assert out.returncode == 2 and out.stderr.splitlines() == [f"tatd3: error: {needle}"]
        assert not (tmp_path / "b.yaml").exists()
    # In chunks of 3 runs, the cheapest first: 3 runs now, one population.
    out = run_cli(*validate, f"out={tmp_path / 'b.yaml'}", "train.total_steps=400",
                  "test_episodes=2", "chunk=3", cwd=tmp_path)  # fmt: skip
    assert out.returncode == 0, out.stderr
    first_where = next((tmp_path / "runs/sweeps/t").glob("validate-*"))
    hint = f"validation: 1 run left in {first_where.relative_to(tmp_path)}; go on with: tatd3 best"
    assert hint in out.stdout
    assert not (first_where / "validation.csv").exists()
    plan = json.loads((first_where / "validation_plan.json").read_text())
    cheapest = sorted(range(4), key=lambda i: plan["costs"][i])[:3]
    done = sorted(d.parent.name for d in first_where.glob("trial_*/summary.json"))
    assert done == sorted(plan["dirs"][i] for i in cheapest)
    assert len(yaml.safe_load((first_where / "population.json").read_text())["members"]) == 3
    # runs/ lost: a new checkout gets the validation back from its plan and the published runs
    # (tatd3 publish) and trains what is left.
    publish = ["publish", "--results", str(tmp_path / "results")]
    # The names the pipeline publishes them under (the future-work pipeline asked this too).
    listed = run_cli(*publish, "validation-runs", str(first_where), cwd=tmp_path)
    assert listed.returncode == 0, listed.stderr
    names = dict(line.split("\t") for line in listed.stdout.splitlines())
    first = cheapest[0]  # future_work/validate-t57-s1000 is published as ..._t57_s1000
    want = plan["names"][first].replace("/", "_").replace("-", "_")
    assert names[str(first_where / plan["dirs"][first])] == want, listed.stdout
    for d, name in names.items():
        if (Path(d) / "summary.json").is_file():
            pub = run_cli(*publish, "run", d, name, "--episodes", "2", "--select-episodes", "1",
                          "--top", "1", cwd=tmp_path)  # fmt: skip
            assert pub.returncode == 0, pub.stderr
    where = tmp_path / "checkout2" / first_where.name
    restore = run_cli(*publish, "restore-validation", str(first_where / "validation_plan.json"),
                      str(where), cwd=tmp_path)  # fmt: skip
    assert restore.returncode == 0, restore.stderr
    assert f"{where}: 3 finished runs restored" in restore.stdout
    out = run_cli(*validate, f"resume={where}", "chunk=3", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    for d in plan["dirs"]:  # a restored run keeps the test episodes it was published with
        if (first_where / d / "summary.json").is_file():
            assert (where / d / "validation_test.json").read_text() == (
                first_where / d / "validation_test.json"
            ).read_text()
            assert not (where / d / "checkpoints").exists()
    ranking = out.stdout.split("95% interval")[1].strip().split("\n\n")[0].splitlines()[1:]
    assert [ln.split()[0] for ln in ranking] == ["1", "2"]
    means = [float(ln.split()[3]) for ln in ranking]
    assert means == sorted(means, reverse=True)
    for ln in ranking:  # the interval brackets the mean
        lo, hi = (float(x) for x in ln.split("[")[1].split("]")[0].split(","))
        assert lo <= float(ln.split()[3]) <= hi
    # The table is saved beside the runs.
    import pandas as pd

    table = pd.read_csv(where / "validation.csv")
    assert list(table["rank"]) == [1, 2]
    assert [round(v, 2) for v in table["validate_mean"]] == means
    assert all(len(str(v).split()) == 2 for v in table["test_values"])  # 2 seeds each
    # ... and the final policies on the same test episodes, as `tatd3 evaluate` scores them.
    assert all(len(str(v).split()) == 2 for v in table["test_final_values"])
    first = first_where / plan["dirs"][cheapest[0]]  # restored: its checkpoints stayed behind
    again = run_cli("evaluate", f"checkpoint={first / 'checkpoints/final.pt'}", "episodes=2",
                    cwd=tmp_path)  # fmt: skip
    assert again.returncode == 0, again.stderr
    score = yaml.safe_load((first / "checkpoints/eval.json").read_text())["mean"]
    owner = table[table["trial"] == int(first.name.split("_")[1])].iloc[0]
    assert any(abs(float(v) - score) < 0.06 for v in owner["test_final_values"].split())
    assert {"test_final_median", "test_final_iqm"} <= set(table.columns)
    from tatd3.analysis import median_reached

    for _, r in table.iterrows():  # medians over every seed, a seed that never got there: never
        per = [None if v == "None" else float(v) for v in str(r["frames_to_eval_300"]).split()]
        want = median_reached(per)
        got = r["frames_to_eval_300_median"]
        assert pd.isna(got) if want is None else got == pytest.approx(want)
        assert r["reached_eval_300_seeds"] == sum(v is not None for v in per)
    # The study goes on only with the spec it started with.
    changed = yaml.safe_load(spec.read_text())
    changed["params"]["agent.actor_lr"]["high"] = 0.01
    changed["objective"]["k"] = 3
    spec.write_text(yaml.safe_dump(changed))
    again = refused("sweep", str(spec), "n_trials=3", *TINY, "tracking.enabled=false", cwd=tmp_path)
    assert again.returncode == 2
    (line,) = again.stderr.strip().splitlines()
    assert "k: 2 -> 3" in line and "space.agent.actor_lr" in line and "0.003" in line
    assert len(trials(f"sqlite:///{tmp_path / 'optuna.db'}")) == 2
    # ... and with the command line's train overrides it started with; keys that change how
    # trials run here, not what they learn, may differ.
    write_spec(spec)
    tiny = [o for o in TINY if not o.startswith("train.total_steps")]
    budget = refused("sweep", str(spec), "n_trials=2", *tiny, "train.total_steps=800",
                     "tracking.enabled=false", cwd=tmp_path)  # fmt: skip
    assert budget.returncode == 2
    (line,) = budget.stderr.strip().splitlines()
    assert "overrides: -train.total_steps=600, +train.total_steps=800" in line, line
    run_only = ["train.progress=false", "train.checkpoint_every=100", "tracking.enabled=false"]
    same = run_cli("sweep", str(spec), "workers=1", "n_trials=2", *TINY, *run_only, cwd=tmp_path)
    assert same.returncode == 0, same.stderr
    assert len(trials(f"sqlite:///{tmp_path / 'optuna.db'}")) == 2


@pytest.mark.slow
def test_ctrl_c_leaves_nothing_running_and_rerun_retries(tmp_path, mlflow_db):
    mlflow_db(tmp_path / "mlflow.db")
    spec = write_spec(tmp_path / "s.yaml")
    # 1500 steps: interrupted after the first report (200), well before the end; the rerun
    # must use the same budget (a study refuses other train overrides).
    args = [str(spec), "n_trials=2", "workers=1", *TINY, "train.total_steps=1500"]
    proc = subprocess.Popen(
        [*TATD3, "sweep", *args],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    storage = f"sqlite:///{tmp_path / 'optuna.db'}"
    deadline = time.time() + 120
    while time.time() < deadline:
        try:
            if any(t.intermediate_values for t in trials(storage)):
                break
        except Exception:
            pass
        time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=300)  # a loaded CI machine needs time to close everything
    assert proc.returncode != 0
    states = [t.state.name for t in trials(storage)]
    assert "RUNNING" not in states and states[0] == "FAIL"
    waiting = [t for t in trials(storage) if t.state.name == "WAITING"]
    assert len(waiting) == 1
    assert waiting[0].system_attrs["fixed_params"] == trials(storage)[0].params
    parent, kids = children(f"sqlite:///{tmp_path / 'mlflow.db'}")
    assert parent[0].info.status == "KILLED", err
    assert [r.info.status for r in kids] == ["KILLED"], err
    out = run_cli("sweep", *args, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    final = trials(storage)
    assert [t.state.name for t in final] == ["FAIL", "COMPLETE", "COMPLETE"]
    assert final[1].params == final[0].params  # the interrupted trial ran again


# --------------------------------------------------------------------------- PostgreSQL
@pytest.mark.slow
def test_a_trial_no_worker_claimed_is_failed_and_queued_again(tmp_path):
    """A worker SIGKILLed between Optuna's ask and its objective's first lines leaves a
    RUNNING trial with neither a heartbeat nor a worker pid. The next worker used to count
    it as a trial that another worker runs and wait on it for ever; it fails it after the
    grace period, queues it again once, and runs it."""
    spec = write_spec(tmp_path / "s.yaml", heartbeat={"interval": 1, "grace": 2})
    storage = f"sqlite:///{tmp_path / 'optuna.db'}"
    study = optuna.create_study(study_name="t", storage=storage, direction="maximize")
    orphan = study.ask()  # what the killed worker left
    orphan.suggest_categorical("agent.batch_size", [16, 32, 64])  # it got this far
    out = run_cli("sweep", str(spec), "workers=1", "n_trials=1", *TINY,
                  "tracking.enabled=false", cwd=tmp_path, timeout=120)  # fmt: skip
    assert out.returncode == 0, out.stderr
    final = trials(storage)
    assert [t.state.name for t in final] == ["FAIL", "COMPLETE"]
    assert final[1].user_attrs["retry_of"] == 0  # queued again by fail_unclaimed_trials
    assert final[1].params["agent.batch_size"] == final[0].params["agent.batch_size"]


def kill_one_of_two_population_workers(tmp_path, pools, storage: str, secret: str | None = None):
    """Two population=2 workers share ``storage``; SIGKILL one mid-trial; check the study.
    (A population=1 worker is the same worker with one slot: test_best_exports_... checks
    that its trial is `tatd3 train`'s run.)

    Run on PostgreSQL only (the storage that workers on several hosts share). On sqlite the
    same parts are tested apart: a population sweep SIGKILLed whole (no goodbye from any
    process) has its trials failed and continued from their checkpoints by the rerun
    (test_killed_population_sweep_continues_its_trials_from_their_checkpoints), and two
    workers share the file (test_four_trials_two_workers_tracked_in_mlflow,
    test_every_signal_ends_a_sweep_cleanly). Running this on sqlite too cost ~45 s of a
    suite that must stay under 15 minutes."""
    spec = write_spec(tmp_path / "s.yaml")
    args = [
        str(spec),
        "n_trials=6",
        "workers=1",
        "population=2",
        f"storage={storage}",
        *TINY,
        "train.total_steps=1500",
        "train.eval_every=300",
        "train.checkpoint_every=300",  # right after each evaluation
    ]
    mlflow_uri = f"sqlite:///{tmp_path / 'mlflow.db'}"

    victim, out, err = pools(tmp_path, args, storage).kill_one_mid_trial()
    if secret:
        assert secret not in out + err
    final = trials(storage)
    numbers = [t.number for t in final]
    assert numbers == list(range(len(final)))  # no trial number lost or duplicated
    states = [t.state.name for t in final]
    assert "RUNNING" not in states and "WAITING" not in states
    assert states.count("COMPLETE") + states.count("PRUNED") == 6
    killed = [t for t in final if t.state.name == "FAIL"]
    assert 1 <= len(killed) <= 2
    assert all(t.user_attrs["worker_pid"] == victim.pid for t in killed)
    parents, kids = children(mlflow_uri)
    by_trial = {int(r.data.tags["trial"]): r for r in kids}
    client = MlflowClient(tracking_uri=mlflow_uri)
    for dead in killed:
        retry = [t for t in final if t.user_attrs.get("retry_of") == dead.number]
        assert len(retry) == 1 and retry[0].params == dead.params
        assert retry[0].state.name in ("COMPLETE", "PRUNED")
        assert retry[0].user_attrs["seed_trial"] == dead.user_attrs["seed_trial"]
        # A kill can land between a report and the checkpoint after it: the retry continued
        # from the killed trial's last checkpoint if there was one.
        dead_dir = tmp_path / "runs/sweeps/t" / f"trial_{dead.number:04d}"
        latest = next(dead_dir.glob("seed_*/checkpoints/latest.pt"), None)
        if latest is not None:
            check_continued(dead, retry[0], latest, client, by_trial)
    assert len(parents) == 1
    assert sorted(int(r.data.tags["trial"]) for r in kids) == numbers  # one run per trial
    assert all(r.info.status != "RUNNING" for r in [*parents, *kids])
    assert all(by_trial[t.number].info.status == "KILLED" for t in killed)
    if secret:  # the study's summary run records the storage with its password masked
        port = storage.split(":")[3]
        assert parents[0].data.params["storage"].endswith(":***@127.0.0.1:" + port)


def check_continued(dead, retry, latest, client, by_trial) -> dict[int, float]:
    """The retry continued from the killed trial's last checkpoint (``latest``), with its
    seed: the reports up to there are the killed trial's, and so is the retry run's eval
    curve."""
    state = load_checkpoint(latest)
    step = state["step"]
    assert retry.user_attrs["continued_from"] == {"trial": dead.number, "step": step}
    before = {s: v for s, v in dead.intermediate_values.items() if s <= step}
    assert {s: retry.intermediate_values[s] for s in before} == before
    curve = client.get_metric_history(by_trial[retry.number].info.run_id, "eval/mean")
    assert {e["mean"] for e in state["evals"]} <= {m.value for m in curve}
    return before


def _stored(tmp_path: Path, number: int) -> Path | None:
    """Trial ``number``'s latest checkpoint in the study's MLflow run (the sqlite store's
    artifact folder here): the slot its pointer names."""
    pattern = f"checkpoint_store/t/trial_{number:04d}/seed_*/latest.pt.json"
    pointer = next((p for p in tmp_path.rglob(pattern) if "host_" not in str(p)), None)
    if pointer is None:
        return None
    return pointer.with_name(f"latest.pt.{json.loads(pointer.read_text())['slot']}")


@pytest.mark.slow
def test_killed_population_sweep_continues_its_trials_from_their_checkpoints(tmp_path, mlflow_db):
    """A sweep SIGKILLed whole, and rerun as on another machine: its own run dirs
    (``out=``), the killed trials' checkpoints read from the study's MLflow run
    (``checkpoint_store=mlflow``). A shared folder as the store is test_ray's lost node."""
    mlflow_db(tmp_path / "mlflow.db")
    spec = write_spec(tmp_path / "s.yaml")
    args = [str(spec), "n_trials=2", "workers=1", "population=2", *TINY,
            "train.total_steps=1500", "train.eval_every=300", "train.checkpoint_every=300",
            "checkpoint_store=mlflow"]  # fmt: skip
    first = [*args, "out=host_a"]
    proc = subprocess.Popen([*TATD3, "sweep", *first], cwd=tmp_path, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)  # fmt: skip
    # The members write their checkpoints one after another: wait for both trials' (a kill
    # between the two leaves trial 1 a checkpoint behind trial 0, which the retry rightly uses).
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        files = [_stored(tmp_path, n) for n in (0, 1)]
        try:
            if all(f is not None and load_checkpoint(f)["step"] >= 600 for f in files):
                break
        except Exception:  # mid-rename
            pass
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)  # as a session's end or a power cut would
    proc.wait()
    mlflow_uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = MlflowClient(tracking_uri=mlflow_uri)
    killed = [t.user_attrs["mlflow_run_id"] for t in trials(f"sqlite:///{tmp_path / 'optuna.db'}")]
    assert {client.get_run(r).info.status for r in killed} == {"RUNNING"}  # SIGKILL: no goodbye
    assert any((tmp_path / "host_a/t").glob("trial_0000/seed_*/checkpoints/latest.pt"))
    rerun = start_cli("sweep", *args, "out=host_b", cwd=tmp_path, output=True)
    # The rerun's worker fails the dead trials and closes their runs before it asks for the
    # retries: once a retry has its MLflow run, the killed ones are KILLED, while it trains.
    deadline = time.time() + 240
    while time.time() < deadline and rerun.poll() is None:
        now = trials(f"sqlite:///{tmp_path / 'optuna.db'}")
        if any(t.user_attrs.get("retry_of") is not None and "mlflow_run_id" in t.user_attrs
               for t in now):  # fmt: skip
            break
        time.sleep(0.1)
    mid = {client.get_run(r).info.status for r in killed}
    out, err = rerun.communicate(timeout=300)
    assert rerun.returncode == 0, err
    assert mid == {"KILLED"}, mid
    final = trials(f"sqlite:///{tmp_path / 'optuna.db'}")
    assert [t.state.name for t in final] == ["FAIL", "FAIL", "COMPLETE", "COMPLETE"]
    parents, kids = children(mlflow_uri)
    by_trial = {int(r.data.tags["trial"]): r for r in kids}
    assert not list((tmp_path / "host_b/t").glob("trial_000[01]"))  # not this machine's
    for dead in final[:2]:
        retry = next(t for t in final if t.user_attrs.get("retry_of") == dead.number)
        latest = _stored(tmp_path, dead.number)
        # The retry's copy, fetched here and checked against its hash.
        (fetched,) = (tmp_path / "host_b/.checkpoint_store/t").glob(
            f"trial_{dead.number:04d}/seed_*/latest.pt"
        )
        assert fetched.read_bytes() == latest.read_bytes()
        before = check_continued(dead, retry, latest, client, by_trial)
        assert max(before) >= 600  # two evaluations not trained again
        # The retry checkpoints every 300 steps from where it was continued (its last one
        # at 1200), not 300 steps plus the killed trial's progress later.
        retry_dir = tmp_path / "host_b/t" / f"trial_{retry.number:04d}"
        if retry.user_attrs["continued_from"]["step"] < 1200:
            latest = list(retry_dir.glob("seed_*/checkpoints/latest.pt"))
            assert latest and load_checkpoint(latest[0])["step"] == 1200
            stored = _stored(tmp_path, retry.number)
            assert stored and load_checkpoint(stored)["step"] == 1200  # copied there too
        summary = yaml.safe_load(next(retry_dir.glob("seed_*/summary.json")).read_text())
        assert summary["total_steps"] == 1500 and len(summary["evals"]) == 5
    # optuna-dashboard shows each FAIL trial's note: where it stopped, which trial went on.
    from optuna_dashboard._note import get_note_from_system_attrs

    study = optuna.load_study(study_name="t", storage=f"sqlite:///{tmp_path / 'optuna.db'}")
    system = study._storage.get_study_system_attrs(study._study_id)
    for dead in final[:2]:
        retry = next(t for t in final if t.user_attrs.get("retry_of") == dead.number)
        step = retry.user_attrs["continued_from"]["step"]
        note = get_note_from_system_attrs(system, dead._trial_id)["body"]
        assert note.startswith(f"Stopped at step {step}, continued as trial {retry.number} "), note


@pytest.mark.slow
def test_postgres_password_is_checked_and_may_come_from_pgpassword_or_pgpass(tmp_path, postgres):
    where = postgres.split("@")[1]  # 127.0.0.1:<port>/optuna
    port = where.split(":")[1].split("/")[0]
    spec = write_spec(tmp_path / "s.yaml")
    args = [str(spec), "workers=1", *TINY, "train.total_steps=300", "tracking.enabled=false"]
    wrong = run_cli("sweep", *args, "n_trials=1", f"storage=postgresql://postgres:wr0ng@{where}",
                    cwd=tmp_path)  # fmt: skip
    assert wrong.returncode == 2
    (line,) = wrong.stderr.strip().splitlines()
    assert "password authentication failed" in line and "wr0ng" not in line
    # No password in argv: libpq takes it from PGPASSWORD, or from ~/.pgpass.
    bare = f"storage=postgresql://postgres@{where}"
    first = run_cli(
        "sweep",
        *args[:1],
        "workers=1",
        *args[1:],
        "n_trials=1",
        bare,
        cwd=tmp_path,
        env={"PGPASSWORD": PG_PASSWORD},
    )
    assert first.returncode == 0, first.stderr
    home = tmp_path / "home"
    home.mkdir()
    (home / ".pgpass").write_text(f"127.0.0.1:{port}:optuna:postgres:{PG_PASSWORD}\n")
    (home / ".pgpass").chmod(0o600)
    second = run_cli(
        "sweep",
        *args[:1],
        "workers=1",
        *args[1:],
        "n_trials=2",
        bare,
        cwd=tmp_path,
        env={"HOME": str(home)},
    )
    assert second.returncode == 0, second.stderr
    assert [t.state.name for t in trials(postgres)] == ["COMPLETE", "COMPLETE"]


@pytest.mark.slow
def test_postgres_population_workers_one_killed_mid_trial(tmp_path, postgres, pools, mlflow_db):
    mlflow_db(tmp_path / "mlflow.db")
    kill_one_of_two_population_workers(tmp_path, pools, postgres, secret="pgsecret")


@pytest.mark.slow
def test_population_sweep_refills_slots_and_reports_every_eval(tmp_path, mlflow_db):
    mlflow_db(tmp_path / "mlflow.db")
    spec = write_spec(tmp_path / "s.yaml", pruner={"name": "halving", "min_resource": 200})
    out = run_cli(
        "sweep", str(spec), "workers=1", "n_trials=5", "population=2", *TINY, cwd=tmp_path
    )
    assert out.returncode == 0, out.stderr
    final = trials(f"sqlite:///{tmp_path / 'optuna.db'}")
    assert len(final) == 5 and all(t.state.name in ("COMPLETE", "PRUNED") for t in final)
    # Every evaluation was reported: a complete trial's three, a pruned trial's up to its rung.
    complete = [t for t in final if t.state.name == "COMPLETE"]
    assert complete, "halving completes the trials that lead their rungs"
    for t in final:
        steps = sorted(t.intermediate_values)
        if t.state.name == "COMPLETE":
            assert steps == [200, 400, 600]
        else:
            assert steps and steps == [200, 400, 600][: len(steps)]
    env = {"MLFLOW_TRACKING_URI": f"sqlite:///{tmp_path / 'mlflow.db'}"}
    report = run_cli("report", "out=rep", "study=t", cwd=tmp_path, env=env)
    assert report.returncode == 0, report.stderr
    assert (tmp_path / "rep" / "study_t_slots.png").is_file()
    assert len({t.params["agent.actor_lr"] for t in final}) == 5  # constant liar: no repeats
    # Each trial records the seeds it trained on (its run dirs), which validation skips.
    for t in final:
        dirs = (tmp_path / f"runs/sweeps/t/trial_{t.number:04d}").glob("seed_*")
        assert sorted(int(d.name.removeprefix("seed_")) for d in dirs) == t.user_attrs["seeds"]
    parents, kids = children(f"sqlite:///{tmp_path / 'mlflow.db'}")
    assert sorted(int(r.data.tags["trial"]) for r in kids) == list(range(5))


def test_population_sweep_refuses_shape_keys(tmp_path):
    params = {"agent.hidden_sizes": {"type": "categorical", "choices": [[16, 16], [32, 32]]}}
    spec = write_spec(tmp_path / "s.yaml", params=params)
    out = refused("sweep", str(spec), "population=2", *TINY, cwd=tmp_path)
    assert out.returncode == 2 and "agent.hidden_sizes" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("name", sorted(p.name for p in (REPO / "sweeps").glob("*.yaml")))
def test_every_sweep_spec_composes_at_its_bounds(name):
    from tatd3.command import load_config
    from tatd3.config import register_configs
    from tatd3.sweep import format_value, load_spec

    register_configs()
    spec = load_spec(REPO / "sweeps" / name)
    for pick in (0, -1):  # every param at its first choice or low end, then its last or high
        sampled = []
        for key, dist in spec.params.items():
            if dist.type == "categorical":
                value = dist.choices[pick]
            else:
                value = dist.low if pick == 0 else dist.high
            sampled.append(f"{key}={format_value(value)}")
        config = load_config([*spec.base_overrides, *sampled])
        assert config.train.total_steps > 0


def pbt_spec(path: Path) -> Path:
    spec = yaml.safe_load((REPO / "sweeps" / "pbt.yaml").read_text())
    spec["study"] = "p"
    spec["pbt"].update({"population": 4, "interval": 400})
    spec["base_overrides"] = ["tracking.video=false"]
    path.write_text(yaml.safe_dump(spec))
    return path


PBT_ARGS = [*TINY, "train.total_steps=1200", "train.checkpoint_every=300"]


@pytest.mark.slow
def test_pbt_copies_perturbs_logs_and_resumes_exactly(tmp_path, mlflow_db):
    full, cut = tmp_path / "full", tmp_path / "cut"
    for d in (full, cut):
        d.mkdir()
        pbt_spec(d / "s.yaml")
        mlflow_db(d / "mlflow.db")
    out = run_cli("sweep", str(full / "s.yaml"), "workers=1", *PBT_ARGS, cwd=full)
    assert out.returncode == 0, out.stderr
    # One status line per checkpoint (300 steps): what a log of a PBT of hours shows.
    status = [ln for ln in out.stdout.splitlines() if ln.endswith("checkpoint written")]
    assert [ln.split()[2].rstrip(",") for ln in status] == ["300/1200", "600/1200", "900/1200"]
    assert all("4/4 members running" in ln for ln in status), out.stdout
    # ... with PBT's rounds so far (one at 400, one at 800 env frames) and its leader.
    rounds = [ln.split("PBT round ")[1].split(",")[0] for ln in status]
    assert rounds == ["0", "1", "2"] and all("; leader m" in ln for ln in status), status
    lineage = full / "runs/sweeps/p/pbt/lineage.csv"
    rows = lineage.read_text().strip().splitlines()
    assert len(rows) == 1 + 2  # header, then one copy per round (4 x 0.25) at 400 and 800
    assert (full / "runs/sweeps/p/pbt/lineage.png").is_file()
    done = trials(f"sqlite:///{full / 'optuna.db'}", "p")
    assert [t.state.name for t in done] == ["COMPLETE"] * 4  # one trial per member
    copied = [t for t in done if len(t.user_attrs["schedule"]) > 1]
    assert copied and all(t.user_attrs["final_params"] for t in done)
    client = MlflowClient(tracking_uri=f"sqlite:///{full / 'mlflow.db'}")
    run = client.get_run(done[0].user_attrs["mlflow_run_id"])
    assert len(client.get_metric_history(run.info.run_id, "pbt/agent.actor_lr")) == 2
    env = {"MLFLOW_TRACKING_URI": f"sqlite:///{full / 'mlflow.db'}"}
    report = run_cli("report", "out=rep", "study=p", cwd=full, env=env)
    assert report.returncode == 0, report.stderr
    for name in ("pbt_schedules", "pbt_lineage"):
        assert (full / "rep" / f"study_p_{name}.png").is_file()
    # tatd3 best: the best member's lineage as start values + train.schedule, replayable.
    exported = full / "conf" / "experiment" / "best" / "p.yaml"  # under the working dir
    try:
        best = run_cli("best", "study=p", cwd=full)
        assert best.returncode == 0, best.stderr
        tree = yaml.safe_load(exported.read_text())
        top = max(done, key=lambda t: t.value)
        schedule, final = top.user_attrs["schedule"], top.user_attrs["final_params"]
        assert tree["tags"]["best_trial"] == str(top.number)
        assert tree.get("train", {}).get("schedule", []) == schedule[1:]
        assert tree["agent"]["actor_lr"] == schedule[0]["agent.actor_lr"]
        assert "agent.actor_lr=" in tree["tags"]["pbt_final"]
        replay = full / "replay"
        again = run_cli("train", "+experiment=best/p", "tracking.enabled=false",
                        "train.progress=false", f"hydra.run.dir={replay}", cwd=full)  # fmt: skip
        assert again.returncode == 0, again.stderr
        ended = load_checkpoint(replay / "checkpoints/final.pt")["config"]["agent"]
        assert {k: ended[k.split(".", 1)[1]] for k in final} == final
    finally:
        exported.unlink(missing_ok=True)
    from tatd3.command import load_config
    from tatd3.sweep.export import replay_overrides
    from tatd3.sweep.study import best_table

    study = optuna.load_study(study_name="p", storage=f"sqlite:///{full / 'optuna.db'}")
    row = next(r for r in best_table(study, 4) if r["trial"] == copied[0].number)
    cfg = load_config(replay_overrides(row))
    assert cfg.train.schedule == row["schedule"][1:]
    assert cfg.agent.actor_lr == row["schedule"][0]["agent.actor_lr"]
    # Killed after a checkpoint and run again: the same rounds, the same members' results.
    proc = subprocess.Popen(
        [*TATD3, "sweep", str(cut / "s.yaml"), "workers=1", *PBT_ARGS], cwd=cut,
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    manifest = cut / "runs/sweeps/p/pbt/population.json"
    deadline = time.time() + 180
    while time.time() < deadline and proc.poll() is None:
        if manifest.exists() and yaml.safe_load(manifest.read_text())["step"] >= 600:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    # The rerun may cut the members' budget (as `tatd3 train resume=` may), not below the
    # steps done: that is one line, and the PBT dir is as the kill left it.
    done = yaml.safe_load(manifest.read_text())["step"]
    below = run_cli(
        "sweep", str(cut / "s.yaml"), "workers=1", *PBT_ARGS, "train.total_steps=300", cwd=cut
    )
    assert below.returncode != 0 and yaml.safe_load(manifest.read_text())["step"] == done
    assert below.stderr.strip().splitlines() == [
        f"tatd3: error: train.total_steps=300 is below the {done} steps this PBT has done "
        f"({Path('runs/sweeps/p/pbt')}); allowed: {done} or more"
    ], below.stderr
    again = run_cli(
        "sweep", str(cut / "s.yaml"), "workers=1", *PBT_ARGS, "train.total_steps=1000", cwd=cut
    )
    assert again.returncode == 0, again.stderr
    # Cut at 1000 steps: what a PBT with that budget does (its rounds at 400 and 800 frames
    # and its evaluations to 1000 are the uncut run's), and the study closes.
    assert (cut / "runs/sweeps/p/pbt/lineage.csv").read_text() == lineage.read_text()
    for m in range(4):
        a = yaml.safe_load((full / f"runs/sweeps/p/pbt/m{m}/summary.json").read_text())
        b = yaml.safe_load((cut / f"runs/sweeps/p/pbt/m{m}/summary.json").read_text())
        assert b["total_steps"] == 1000, m
        assert b["evals"] == [e for e in a["evals"] if e["env_step"] <= 1000], m
    ended = trials(f"sqlite:///{cut / 'optuna.db'}", "p")
    assert [t.state.name for t in ended] == ["COMPLETE"] * 4


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


def _kill_group(pid: int) -> None:
    try:
        os.killpg(pid, signal.SIGKILL)
    except ProcessLookupError:
        pass


@pytest.mark.slow
# One worker's SIGTERM is Ctrl-C's path (both raise KeyboardInterrupt in the sweep's own
# process): test_ctrl_c_leaves_nothing_running_and_rerun_retries covers it. With 2 workers a
# SIGTERM to the parent reaches each worker as SIGTERM, which is the path a worker takes when
# its parent is SIGKILLed (its watch sends it SIGTERM): sigkill_parent covers it; SIGUSR1 is
# passed on by the parent as SIGTERM is.
@pytest.mark.parametrize("how", ["sigkill_parent", "sigusr1_2_workers"])
def test_every_signal_ends_a_sweep_cleanly(tmp_path, how, request, mlflow_db):
    mlflow_db(tmp_path / "mlflow.db")
    spec = write_spec(tmp_path / "s.yaml")
    args = [
        str(spec),
        "n_trials=4",
        "workers=2",
        *TINY,
        "train.total_steps=20000",
        "train.eval_every=500",
        *(["train.checkpoint_every=100000"] if how == "sigusr1_2_workers" else []),
    ]
    proc = subprocess.Popen([*TATD3, "sweep", *args], cwd=tmp_path, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)  # fmt: skip
    request.addfinalizer(lambda: _kill_group(proc.pid))
    storage = f"sqlite:///{tmp_path / 'optuna.db'}"
    need = 2
    deadline = time.time() + 180
    while time.time() < deadline:
        try:
            if sum(bool(t.intermediate_values) for t in trials(storage)) >= need:
                break
        except Exception:
            pass
        time.sleep(0.5)
    sig = {"sigkill_parent": signal.SIGKILL, "sigusr1_2_workers": signal.SIGUSR1}
    proc.send_signal(sig[how])
    proc.wait(timeout=300)
    assert proc.returncode != 0
    # Workers of a SIGKILLed parent notice within a second or so; wait until every process
    # of the sweep has exited (a worker fails its trial first, then queues it again).
    deadline = time.time() + 180
    while time.time() < deadline and _group_alive(proc.pid):
        time.sleep(0.5)
    assert not _group_alive(proc.pid), "sweep workers still running"
    final = trials(storage)
    assert "RUNNING" not in [t.state.name for t in final]
    failed = [t for t in final if t.state.name == "FAIL"]
    assert len(failed) == need
    for t in failed:  # each interrupted trial is queued again once, with its params
        again = [w for w in final if w.user_attrs.get("retry_of") == t.number]
        assert len(again) == 1 and again[0].system_attrs["fixed_params"] == t.params
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    deadline = time.time() + 60
    while time.time() < deadline:
        parent, kids = children(uri)
        if all(r.info.status != "RUNNING" for r in [*parent, *kids]):
            break
        time.sleep(0.5)
    assert all(r.info.status != "RUNNING" for r in [*parent, *kids])
    client = MlflowClient(tracking_uri=uri)
    by_trial = {int(r.data.tags["trial"]): r for r in kids}
    for t in failed:  # the run holds every eval the trial reported, and at most one more
        history = client.get_metric_history(by_trial[t.number].info.run_id, "eval/mean")
        logged = {m.step: m.value for m in history}  # env step = agent step (no repeat)
        assert len(logged) == len(history)  # nothing sent twice
        last_step = max(t.intermediate_values)
        # Each report is the objective so far (write_spec's: the mean of the last 2 evals).
        evals = [{"step": s, "env_step": s, "mean": v} for s, v in sorted(logged.items())]
        so_far = {
            s: Measure(k=2).value(Progress(s, s, [e for e in evals if e["step"] <= s], []), 0)
            for s in t.intermediate_values
        }
        assert so_far == pytest.approx(t.intermediate_values)
        # The signal can land between the eval's MLflow point and its Optuna report.
        assert len([s for s in logged if s > last_step]) <= 1
        if how == "sigusr1_2_workers":  # each worker wrote a checkpoint on the signal (no
            # interval one is due in 20k steps), so its retry loses nothing
            (latest,) = (tmp_path / f"runs/sweeps/t/trial_{t.number:04d}").glob(
                "seed_*/checkpoints/latest.pt"
            )
            assert load_checkpoint(latest)["step"] >= last_step > 0


def _open_storage_at_the_barrier(url, barrier, results):
    from tatd3.sweep.study import make_storage

    barrier.wait()
    try:
        make_storage(url)
        results.put("ok")
    except Exception as exc:
        results.put(f"{type(exc).__name__}: {exc}")


def test_workers_started_at_the_same_moment_on_a_new_sqlite_storage_all_open_it(tmp_path):
    """Four processes open one new sqlite storage at once, three times: each one opens it
    (two at once both created its tables, and one failed with ``UNIQUE constraint failed:
    alembic_version`` or ``table ... already exists``)."""
    import multiprocessing

    ctx = multiprocessing.get_context("fork")
    for attempt in range(3):
        url = f"sqlite:///{tmp_path / f'optuna{attempt}.db'}"
        barrier, results = ctx.Barrier(4), ctx.Queue()
        procs = [
            ctx.Process(target=_open_storage_at_the_barrier, args=(url, barrier, results))
            for _ in range(4)
        ]
        for proc in procs:
            proc.start()
        got = [results.get(timeout=120) for _ in procs]
        for proc in procs:
            proc.join(timeout=60)
        assert got == ["ok"] * 4, got


def diverging_pbt_spec(path: Path) -> Path:
    """4 PBT members whose critic lr is drawn from 1e-4 to 1e30: with this sampler seed, m1
    and m2 draw lrs that make them diverge by their first evaluation, m0 and m3 do not."""
    spec = {
        "study": "d",
        "mode": "pbt",
        "objective": {"metric": "eval/mean", "aggregate": "last_k_mean", "k": 1},
        "sampler": {"name": "random", "seed": 21},
        "pruner": {"name": "none"},
        "pbt": {"population": 4, "interval": 400, "quantile": 0.5, "resample": 0.0,
                "copy_buffer": False, "seed": 0, "perturb": {"agent.critic_lr": [0.8, 1.25]}},
        "base_overrides": ["tracking.video=false"],
        "params": {"agent.critic_lr": {"type": "float", "low": 1e-4, "high": 1e30, "log": True}},
    }  # fmt: skip
    path.write_text(yaml.safe_dump(spec))
    return path


DIVERGING = [
    *TINY,
    "train.total_steps=1200",
    "train.checkpoint_every=300",
    "tracking.enabled=false",
]


@pytest.mark.slow
def test_pbt_revives_diverged_members_and_resumes_them_exactly(tmp_path):
    """Diverged PBT members rank below every other and are replaced at the next round (PBT
    ran no round once any member was done, so every status line read "round 0, 0 copies");
    a PBT SIGKILLed while two members wait to be revived reruns to the same lineage (the
    rerun exited 2: a diverged member had no latest.pt) and leaves no trial RUNNING; a finished
    PBT with a larger budget is refused in one line."""
    import pandas as pd

    whole, killed = tmp_path / "whole", tmp_path / "killed"
    for d in (whole, killed):
        d.mkdir()
        diverging_pbt_spec(d / "d.yaml")
    out = run_cli("sweep", "d.yaml", "workers=1", *DIVERGING, cwd=whole)
    assert out.returncode == 0, out.stderr
    pbt = whole / "runs/sweeps/d/pbt"
    lineage = pd.read_csv(pbt / "lineage.csv")
    revived = lineage[lineage["member_score"] == float("-inf")]
    assert sorted(revived["member"]) == [1, 2] and set(revived["round"]) == {1}
    assert not set(revived["parent"]) & {1, 2}  # a diverged member is no one's parent
    states = [t.state.name for t in trials(f"sqlite:///{whole / 'optuna.db'}", "d")]
    assert states == ["COMPLETE"] * 4
    # Killed after the checkpoint at step 300 (m1 and m2 diverged at 200, revived at 400).
    proc = start_cli("sweep", "d.yaml", "workers=1", *DIVERGING, cwd=killed)
    manifest = killed / "runs/sweeps/d/pbt/population.json"
    deadline = time.time() + 120
    while not (manifest.is_file() and '"step": 300' in manifest.read_text()):
        assert time.time() < deadline and proc.poll() is None, "no checkpoint at step 300"
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    saved = json.loads(manifest.read_text())
    if saved["step"] == 300:  # (the kill may land after the next checkpoint, at 600)
        assert [e["state"] for e in saved["members"]] == [
            "running",
            "diverged",
            "diverged",
            "running",
        ]
    again = run_cli("sweep", "d.yaml", "workers=1", *DIVERGING, cwd=killed)
    assert again.returncode == 0, again.stderr
    assert pd.read_csv(killed / "runs/sweeps/d/pbt/lineage.csv").equals(lineage)
    states = [t.state.name for t in trials(f"sqlite:///{killed / 'optuna.db'}", "d")]
    assert states == ["COMPLETE"] * 4
    before = (pbt / "population.json").read_text()
    grown = refused("sweep", "d.yaml", *DIVERGING, "train.total_steps=2400", cwd=whole)
    assert grown.returncode == 2 and len(grown.stderr.strip().splitlines()) == 1
    assert "this PBT finished at 1200 steps per member" in grown.stderr, grown.stderr
    assert (pbt / "population.json").read_text() == before
    # The same command again: nothing to train, and its trials keep what they were told.
    same = run_cli("sweep", "d.yaml", "workers=1", *DIVERGING, cwd=whole)
    assert same.returncode == 0, same.stderr
    assert [t.state.name for t in trials(f"sqlite:///{whole / 'optuna.db'}", "d")] == states


def test_a_trial_is_queued_again_at_most_max_retry_times(tmp_path):
    """Each failure of a trial's chain of retries queues it again, with its seeds (its
    ``seed_trial``), until it has been queued ``max_retry`` times; a trial already queued
    again is not queued twice."""
    from tatd3.sweep.study import make_storage, requeue_trial

    study = optuna.create_study(study_name="r", storage=make_storage(f"sqlite:///{tmp_path}/r.db"))
    params = {"x": 1.0}
    study.enqueue_trial(params)
    for _ in range(5):  # the trial, then each retry, fails
        trial = study.ask({"x": optuna.distributions.FloatDistribution(0, 2)})
        if "seed_trial" not in trial.user_attrs:
            trial.set_user_attr("seed_trial", trial.number)
        study.tell(trial, state=optuna.trial.TrialState.FAIL)
        requeue_trial(study, trial.number, trial.params, max_retry=2)
        requeue_trial(study, trial.number, trial.params, max_retry=2)  # once only
        if not any(t.state.name == "WAITING" for t in study.get_trials(deepcopy=False)):
            break
    final = study.get_trials(deepcopy=False)
    assert [t.user_attrs.get("retry_of") for t in final] == [None, 0, 1]
    assert {t.user_attrs["seed_trial"] for t in final} == {0}
    assert all(t.state.name == "FAIL" for t in final)

"""Faults a user meets, tested the way they happen: two writers, same-second runs, budgets."""

from __future__ import annotations

import json
import subprocess
import time

import pytest
from conftest import FAST, TATD3, _one_thread_env, refused, run_cli, start_cli

from tatd3.run import load_state


@pytest.mark.slow
def test_second_writer_of_a_run_dir_gets_one_line_and_exit_2(tmp_path):
    run_dir = tmp_path / "run"
    first = run_cli("train", *FAST, f"hydra.run.dir={run_dir}", cwd=tmp_path)
    assert first.returncode == 0, first.stderr
    # A long resume holds the dir; a second resume of the same dir must not start.
    holder = start_cli("train", f"resume={run_dir}", "train.total_steps=100000", cwd=tmp_path)
    try:
        lock = run_dir / ".lock"
        deadline = time.time() + 60
        holding = f"tatd3 pid {holder.pid}"
        while time.time() < deadline and holding not in (lock.read_text() if lock.exists() else ""):
            time.sleep(0.1)
        second = run_cli("train", f"resume={run_dir}", "train.total_steps=2000", cwd=tmp_path)
        assert second.returncode == 2
        lines = second.stderr.strip().splitlines()
        assert len(lines) == 1 and "in use by tatd3 pid" in lines[0], second.stderr
    finally:
        holder.kill()
        holder.wait()


@pytest.mark.slow
def test_two_fresh_runs_started_together_get_two_dirs(tmp_path):
    args = [*TATD3, "train", *FAST]
    pipes = {"stdout": subprocess.PIPE, "stderr": subprocess.PIPE, "text": True}
    procs = [subprocess.Popen(args, cwd=tmp_path, env=_one_thread_env(), **pipes) for _ in range(2)]
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
    summaries = list((tmp_path / "runs").glob("*/*/summary.json"))
    assert len(summaries) == 2 and len({s.parent for s in summaries}) == 2


def test_fresh_run_into_a_dir_that_holds_a_run_is_refused(tmp_path):
    run_dir = tmp_path / "run"
    assert run_cli("train", *FAST, f"hydra.run.dir={run_dir}", cwd=tmp_path).returncode == 0
    before = (run_dir / "summary.json").read_text()
    again = refused("train", *FAST, "train.seed=5", f"hydra.run.dir={run_dir}", cwd=tmp_path)
    assert again.returncode == 2 and "already holds a run" in again.stderr
    assert len(again.stderr.strip().splitlines()) == 1
    assert (run_dir / "summary.json").read_text() == before


def test_resume_extends_the_budget_and_refuses_a_shrink(tmp_path):
    run_dir = tmp_path / "run"
    assert run_cli("train", *FAST, f"hydra.run.dir={run_dir}", cwd=tmp_path).returncode == 0
    shrink = refused("train", f"resume={run_dir}", "train.total_steps=100", cwd=tmp_path)
    assert (
        shrink.returncode == 2 and "train.total_steps=100 is below the 600 steps" in shrink.stderr
    )
    assert "Traceback" not in shrink.stderr
    bad = refused("train", f"resume={run_dir}", "train.threads=-1", cwd=tmp_path)
    assert bad.returncode == 2 and bad.stderr.strip() == (
        "tatd3: error: train.threads=-1 is invalid; allowed: an integer >= 0"
    )
    # More steps, and other cores (0: as many as $OMP_NUM_THREADS, 1 here, so the suite's two
    # workers do not oversubscribe): both may change on resume.
    more = run_cli(
        "train", f"resume={run_dir}", "train.total_steps=900", "train.threads=0", cwd=tmp_path
    )
    assert more.returncode == 0, more.stderr
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["total_steps"] == 900
    from tatd3.checkpoint import load_checkpoint

    assert load_checkpoint(run_dir / "checkpoints" / "final.pt")["config"]["train"]["threads"] == 0


def _spec(tmp_path, **fields):
    import yaml

    spec = {
        "study": "bad",
        "sampler": {"name": "random", "seed": 0},
        "pruner": {"name": "none"},
        "params": {"agent.actor_lr": {"type": "float", "low": 1e-6, "high": 5e-5, "log": True}},
        **fields,
    }
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(spec))
    return path


@pytest.mark.parametrize(
    "fields,needle",
    [
        ({"objective": 5}, "objective=5"),
        ({"sampler": "tpe"}, "sampler='tpe'"),
        ({"objective": {"k": "x"}}, "objective.k='x'"),
        ({"study": "it's/bad"}, 'study="it\'s/bad"'),
    ],
)
def test_bad_spec_shapes_are_one_line(tmp_path, fields, needle):
    out = refused("sweep", str(_spec(tmp_path, **fields)), *FAST, cwd=tmp_path)
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], out.stderr


@pytest.mark.parametrize(
    "override", ["agent.actor_lr=inf", "agent.critic_lr=nan", "env.reward_scale=inf",
                 "env.fall_penalty=-inf"],
)  # fmt: skip
def test_non_finite_values_are_refused(tmp_path, override):
    out = refused("train", *FAST, override, cwd=tmp_path)
    assert out.returncode == 2 and "finite" in out.stderr, out.stderr
    assert len(out.stderr.strip().splitlines()) == 1 and list(tmp_path.iterdir()) == []


def test_best_exports_a_small_learning_rate_as_a_float(tmp_path):
    import yaml

    spec = _spec(tmp_path, study="tiny_lr")
    tiny = [*FAST, "train.total_steps=300", "train.eval_every=300", "train.learning_starts=100"]
    assert (
        run_cli("sweep", str(spec), "workers=1", "n_trials=1", *tiny, cwd=tmp_path).returncode == 0
    )
    out = tmp_path / "best.yaml"
    best = run_cli("best", "study=tiny_lr", f"out={out}", cwd=tmp_path)
    assert best.returncode == 0, best.stderr
    lr = yaml.safe_load(out.read_text())["agent"]["actor_lr"]
    assert isinstance(lr, float) and lr < 1e-4
    assert "copy it into conf/experiment/best/" in best.stdout, best.stdout
    # A folder gets <study>.yaml; under conf/experiment/ the hint is the +experiment= name.
    folder = run_cli("best", "study=tiny_lr", "out=conf/experiment/mine", cwd=tmp_path)
    assert folder.returncode == 0, folder.stderr
    assert (tmp_path / "conf/experiment/mine/tiny_lr.yaml").is_file()
    assert "tatd3 train +experiment=mine/tiny_lr" in folder.stdout, folder.stdout
    (tmp_path / "notes.txt").write_text("mine")
    bad = refused("best", "study=tiny_lr", "out=notes.txt", cwd=tmp_path)
    assert bad.returncode == 2 and bad.stderr.strip() == (
        "tatd3: error: out='notes.txt' is a file; allowed: a .yaml path or a folder"
    ), bad.stderr


def test_a_checkpoint_save_removes_the_temp_file_a_killed_save_left(tmp_path):
    from tatd3.checkpoint import load_checkpoint, save_checkpoint

    stale = tmp_path / ".latest.pt.k1ll3d.tmp"  # what a SIGKILL mid-write leaves
    stale.write_bytes(b"half a checkpoint")
    save_checkpoint(tmp_path / "latest.pt", {"config": {}, "step": 1})
    assert not stale.exists() and load_checkpoint(tmp_path / "latest.pt")["step"] == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["latest.pt"]


@pytest.mark.slow
def test_killed_validation_resumes_from_its_checkpoints_and_writes_its_table(tmp_path, mlflow_db):
    """``tatd3 best validate=true`` of the top 2 x 2 seeds, SIGKILLed after a population
    checkpoint; ``resume=<validation dir>`` finishes the same 4 runs (the same MLflow runs,
    none left RUNNING) and writes the table, and bad resumes are one line each."""
    mlflow_db(tmp_path / "mlflow.db")
    import yaml
    from mlflow.tracking import MlflowClient

    spec = _spec(tmp_path, study="val")
    tiny = [*FAST, "train.total_steps=300", "train.eval_every=300", "train.learning_starts=100"]
    assert (
        run_cli("sweep", str(spec), "workers=1", "n_trials=2", *tiny, cwd=tmp_path).returncode == 0
    )
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    validate = [
        "best",
        "study=val",
        "top=2",
        "validate=true",
        "seeds=2",
        f"out={tmp_path / 'b.yaml'}",
    ]
    budget = ["train.total_steps=1500", "train.checkpoint_every=300", "train.eval_every=500",
              "tracking.enabled=true", f"tracking.uri={uri}", "tracking.video=false"]  # fmt: skip
    proc = start_cli(*validate, *budget, cwd=tmp_path)
    try:
        deadline = time.time() + 240
        manifest = None
        while time.time() < deadline:
            found = list((tmp_path / "runs/sweeps/val").glob("validate-*/population.json"))
            if found and yaml.safe_load(found[0].read_text())["step"] >= 600:
                manifest = found[0]
                break
            time.sleep(0.2)
        assert manifest is not None, "the validation wrote no population checkpoint"
    finally:
        proc.kill()
        proc.wait()
    where = manifest.parent
    assert not (where / "validation.csv").exists()
    # Bad resumes: one line each, nothing trained.
    for args, needle in [
        (["best", "study=val", f"resume={where}"], "needs validate=true"),
        ([*validate, f"resume={where}", "train.total_steps=900"], "cannot be given with resume="),
        ([*validate, f"resume={tmp_path / 'nope'}"], "is not a directory"),
        ([*validate, f"resume={tmp_path}"], "has no validation_plan.json"),
    ]:
        out = refused(*args, cwd=tmp_path)
        assert out.returncode == 2 and needle in out.stderr, out.stderr
        assert len(out.stderr.strip().splitlines()) == 1, out.stderr
    # How often it checkpoints, and on how many cores, may change on resume (nothing else).
    (tmp_path / "b.yaml").unlink()
    again = run_cli(*validate, f"resume={where}", "train.checkpoint_every=400", "train.threads=0",
                    cwd=tmp_path)  # fmt: skip
    assert again.returncode == 0, again.stderr
    from tatd3.checkpoint import load_checkpoint

    finals = sorted(where.glob("trial_*_s*/checkpoints/final.pt"))
    assert len(finals) == 4
    assert {load_checkpoint(f)["config"]["train"]["threads"] for f in finals} == {0}
    assert "top 2 trials x 2 fresh seeds" in again.stdout
    status = [line for line in again.stdout.splitlines() if "checkpoint written" in line]
    assert status and all("; last eval median by trial: " in line for line in status), status
    assert not (tmp_path / "b.yaml").exists()  # a resume does not export the config again
    import pandas as pd

    table = pd.read_csv(where / "validation.csv")
    assert list(table["rank"]) == [1, 2] and all(len(str(s).split()) == 2 for s in table["seeds"])
    # The README's form of it: a header, a rule, one row per config, every cell filled.
    md = run_cli("publish", "validation", str(where / "validation.csv"), cwd=tmp_path)
    assert md.returncode == 0, md.stderr
    rows = md.stdout.strip().splitlines()
    assert len(rows) == 4 and len({row.count("|") for row in rows}) == 1, md.stdout
    for row, trial in zip(rows[2:], table["trial"], strict=True):
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert cells[1] == str(trial) and all(cells) and "nan" not in row, row
    for run in sorted(p for p in where.iterdir() if p.is_dir()):
        summary = json.loads((run / "summary.json").read_text())
        assert summary["total_steps"] == 1500 and len(summary["evals"]) == 3, run.name
        final = load_state(run / "checkpoints" / "final.pt")["config"]
        assert final["train"]["checkpoint_every"] == 400, run.name
    client = MlflowClient(tracking_uri=uri)
    runs = [r for e in client.search_experiments() for r in client.search_runs([e.experiment_id])]
    validation = [r for r in runs if r.data.tags.get("validate_of") == "val"]
    assert len(validation) == 4  # resumed into the same runs, not 4 new ones
    assert {r.info.status for r in validation} == {"FINISHED"}
    assert all(r.info.run_name.startswith("val/validate-t") for r in validation)


@pytest.mark.slow
def test_killed_sequential_validation_closes_the_run_it_left_running(tmp_path, mlflow_db):
    """A validation that trains its runs one after another (here one config: no population),
    SIGKILLed before the run's first checkpoint: ``resume=`` closes the MLflow run the kill
    left RUNNING (KILLED, with why) and trains the run anew."""
    mlflow_db(tmp_path / "mlflow.db")
    import sqlite3

    spec = _spec(tmp_path, study="seq")
    tiny = [*FAST, "train.total_steps=300", "train.eval_every=300", "train.learning_starts=100"]
    assert (
        run_cli("sweep", str(spec), "workers=1", "n_trials=1", *tiny, cwd=tmp_path).returncode == 0
    )
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    validate = ["best", "study=seq", "top=1", "validate=true", "seeds=1", "test_episodes=2",
                f"out={tmp_path / 'b.yaml'}"]  # fmt: skip
    budget = ["train.total_steps=1500", "train.checkpoint_every=100000", "train.eval_every=500",
              "tracking.enabled=true", f"tracking.uri={uri}", "tracking.video=false"]  # fmt: skip
    query = "select count(*) from runs where status = 'RUNNING' and name like 'seq/validate-%'"
    proc = start_cli(*validate, *budget, cwd=tmp_path)
    try:
        deadline, started = time.time() + 120, False
        while time.time() < deadline and proc.poll() is None and not started:
            try:
                with sqlite3.connect(tmp_path / "mlflow.db") as db:
                    started = db.execute(query).fetchone()[0] == 1
            except sqlite3.Error:
                pass
            time.sleep(0.1)
        assert started, "the validation's run never started"
    finally:
        proc.kill()
        proc.wait()
    (where,) = (tmp_path / "runs/sweeps/seq").glob("validate-*")
    (name,) = json.loads((where / "validation_plan.json").read_text())["dirs"]
    run_dir = where / name
    assert not (run_dir / "checkpoints" / "latest.pt").exists()
    again = run_cli(*validate, f"resume={where}", "train.checkpoint_every=700", cwd=tmp_path,
                    env={"MLFLOW_TRACKING_URI": uri})  # fmt: skip
    assert again.returncode == 0, again.stderr
    assert (where / "validation.csv").is_file()
    final = load_state(run_dir / "checkpoints" / "final.pt")["config"]
    assert final["train"]["checkpoint_every"] == 700  # the anew run takes the resume's setting
    assert json.loads((run_dir / "summary.json").read_text())["total_steps"] == 1500
    with sqlite3.connect(tmp_path / "mlflow.db") as db:
        rows = db.execute(
            "select r.status, t.value from runs r left join tags t on t.run_uuid = r.run_uuid "
            "and t.key = 'error' where r.name like 'seq/validate-%' order by r.start_time"
        ).fetchall()
    assert [r[0] for r in rows] == ["KILLED", "FINISHED"], rows
    assert "killed before its first checkpoint" in rows[0][1]


def test_best_of_a_study_run_on_an_experiment_composes_to_the_trials_config(tmp_path, monkeypatch):
    """A study whose base overrides hold ``+experiment=paper_normal`` (sweeps/future_work.yaml)
    exports a file that includes that experiment: composing it gives the trial's own config
    (it used to write ``experiment: paper_normal`` as a key, which does not compose)."""
    import uuid

    import yaml

    from tatd3.command import best_dir, load_config
    from tatd3.config import register_configs, to_dict
    from tatd3.sweep.export import overrides_to_yaml_tree

    register_configs()
    trial = [
        "+experiment=paper_normal",
        "train.max_episodes=null",
        "train.total_steps=40000",
        "agent.precision=bf16",
        "tracking.uri=sqlite:///elsewhere.db",
        "agent.batch_size=1024",
        "agent.actor_lr=0.000134",
    ]
    name = f"test_{uuid.uuid4().hex[:8]}"
    monkeypatch.chdir(tmp_path)  # exports go under the working directory's conf/
    best_dir().mkdir(parents=True)
    path = best_dir() / f"{name}.yaml"
    tree = overrides_to_yaml_tree(trial)
    assert tree["defaults"] == ["/experiment/paper_normal", "_self_"] and "experiment" not in tree
    path.write_text("# @package _global_\n" + yaml.safe_dump(tree, sort_keys=False))
    try:
        exported = to_dict(load_config([f"+experiment=best/{name}"]))
    finally:
        path.unlink()
    direct = to_dict(load_config([o for o in trial if not o.startswith("tracking.")]))
    assert exported == direct
    assert exported["env"]["action_repeat"] == 3 and exported["train"]["max_episodes"] is None


@pytest.mark.slow
# One signal each for a population and a single run: both take one path to the stop (a
# single run is a population of one; tatd3.process asks the loop for the same stop on each).
@pytest.mark.parametrize(
    ("seeds", "sig"), [("[0,1]", "SIGUSR1"), (None, "SIGINT")], ids=["population-usr1", "single"]
)
def test_a_stop_signal_checkpoints_stops_and_resumes_to_the_same_run(
    tmp_path, seeds, sig, mlflow_db
):
    """SIGUSR1 (a scheduler's warning before preemption) and Ctrl-C (SIGINT) before the
    first periodic checkpoint: the run writes a checkpoint at the end of its step (a single
    run mid-episode too), stops as KILLED with one line that names the run dir and the
    resume command, and ``resume=`` ends where an unstopped run ends."""
    mlflow_db(tmp_path / "mlflow.db")
    import signal

    from conftest import wait_for_file
    from mlflow.tracking import MlflowClient

    from tatd3.run import read_population

    drop = ("train.total_steps", "train.checkpoint_every", "tracking.")
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    args = [o for o in FAST if not o.startswith(drop)]
    args += ["train.total_steps=1000", "train.checkpoint_every=100000"]
    # MLflow for the population only (the runs' state is the same code path for both).
    args += [f"train.seeds={seeds}", f"tracking.uri={uri}"] if seeds else ["tracking.enabled=false"]
    stopped, whole = tmp_path / "stopped", tmp_path / "whole"
    proc = start_cli("train", *args, f"hydra.run.dir={stopped}", cwd=tmp_path, output=True)
    best = stopped / ("m0-s0" if seeds else "") / "checkpoints/best.pt"
    wait_for_file(best)  # its first evaluation (step 300): past any interval checkpoint's
    assert not (stopped / ("m0-s0" if seeds else "") / "checkpoints/latest.pt").exists()
    proc.send_signal(getattr(signal, sig))
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    (line,) = [ln for ln in err.strip().splitlines() if ln.startswith("tatd3:")]
    assert f"stopped at a checkpoint on {sig} (step" in line and f"in {stopped};" in line
    assert line.endswith(f"it resumes from there: tatd3 train resume={stopped}")
    if seeds:
        step = read_population(stopped)["step"]
    else:
        step = load_state(stopped / "checkpoints/latest.pt")["step"]
    assert 300 <= step < 1000, step
    if seeds:
        client = MlflowClient(tracking_uri=uri)
        runs = client.search_runs([e.experiment_id for e in client.search_experiments()])
        assert len(runs) == 2 and {r.info.status for r in runs} == {"KILLED"}
    again = run_cli("train", f"resume={stopped}", cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    # The uninterrupted run untracked: what it must match is its checkpoints (4 s of a core).
    whole_args = [o for o in args if not o.startswith("tracking.")] + ["tracking.enabled=false"]
    assert run_cli("train", *whole_args, f"hydra.run.dir={whole}", cwd=tmp_path).returncode == 0
    finals = [sorted(d.glob("**/checkpoints/final.pt")) for d in (stopped, whole)]
    assert len(finals[0]) == len(finals[1]) == (2 if seeds else 1)
    for a, b in zip(*finals, strict=True):
        left, right = load_state(a), load_state(b)
        assert left["episode_returns"] == right["episode_returns"]
        assert [e["mean"] for e in left["evals"]] == [e["mean"] for e in right["evals"]]


@pytest.mark.slow
def test_a_run_stopped_with_sigstop_does_not_count_the_pause_in_its_wall_time(tmp_path):
    """`kill -STOP` / `-CONT` (lending the cores to something else): the pause is not the
    run's time, in ``wall_s``, per-episode wall times or the steps/s."""
    import signal

    from conftest import wait_for_file

    run_dir = tmp_path / "run"
    args = [*FAST, "train.total_steps=2400", "train.checkpoint_every=400", "train.eval_every=1200",
            "train.progress=false"]  # fmt: skip
    proc = start_cli("train", *args, f"hydra.run.dir={run_dir}", cwd=tmp_path, output=True)
    wait_for_file(run_dir / "checkpoints/latest.pt")  # training, past the imports
    first = load_state(run_dir / "checkpoints/latest.pt")["wall_s"]  # its clock, then
    stopped_at = time.monotonic()
    proc.send_signal(signal.SIGSTOP)
    time.sleep(8)  # the pause itself, not a wait for something to happen
    proc.send_signal(signal.SIGCONT)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    since_stop = time.monotonic() - stopped_at
    state = load_state(run_dir / "checkpoints/final.pt")
    summary = json.loads((run_dir / "summary.json").read_text())
    # The run's own clock against this test's, over the same span (from the first
    # checkpoint to the end): both slow down alike on a busy host, so only the 8 s of pause
    # (less the clock's 2 s slack) can tell them apart.
    after = summary["wall_s"] - first
    assert after < since_stop - 5, (after, since_stop)
    walls = state["episode_end_wall"]
    assert walls == sorted(walls) and walls[-1] <= summary["wall_s"]


def test_the_running_clock_leaves_out_a_span_the_process_was_stopped():
    """The clock's watcher, on a scripted time source: wake-ups on time count, one 10 s late
    (the process was stopped) does not."""
    from tatd3.process import _RunningClock

    now = [0.0]
    late = iter([0.5, 0.5, 10.5, 0.5])

    def sleep(_):
        step = next(late, None)
        if step is None:
            raise StopIteration  # the watcher's loop ends here
        now[0] += step

    clock = _RunningClock(period=0.5, slack=2.0, now=lambda: now[0], sleep=sleep)
    with pytest.raises(StopIteration):
        clock._watch()
    assert now[0] == 12.0 and clock.stopped == 10.0


def test_ctrl_c_in_the_middle_of_store_writes_never_leaves_a_store_locked(
    tmp_path, mlflow_db, signal_handlers
):
    """A KeyboardInterrupt raised inside SQLAlchemy's commit can leave a connection holding
    the sqlite file's write lock: the trial's and the study's runs could not then be closed
    (CI saw a sweep's parent run left RUNNING). Store calls finish first, then Ctrl-C."""
    import os
    import random
    import signal
    import threading

    import optuna
    from mlflow.entities import Metric

    from tatd3.process import interrupt_on_signals
    from tatd3.sweep.study import make_storage
    from tatd3.tracking_store import mlflow_client

    uri = mlflow_db(tmp_path / "mlflow.db")
    client = mlflow_client(uri)
    run_id = client.create_run(client.create_experiment("x")).info.run_id
    study = optuna.create_study(
        study_name="s", storage=make_storage(f"sqlite:///{tmp_path / 'optuna.db'}")
    )
    rng = random.Random(0)
    interrupt_on_signals()
    interrupted = 0
    for i in range(30):
        trial = study.ask()
        timer = threading.Timer(rng.uniform(0.002, 0.05), os.kill, (os.getpid(), signal.SIGINT))
        try:
            timer.start()
            for step in range(100_000):
                client.log_batch(run_id, metrics=[Metric("m", 1.0, 0, step * 50 + j)
                                                  for j in range(50)])  # fmt: skip
                trial.report(1.0, step)
                trial.set_user_attr("step", step)
        except KeyboardInterrupt:
            interrupted += 1
        timer.join()
        # Both stores take the next write at once (a locked one waits its busy timeout
        # out, 20 s for MLflow's, then fails).
        started = time.monotonic()
        client.set_tag(run_id, "after", str(i))
        study.tell(trial, 1.0)
        assert time.monotonic() - started < 5, f"a store stayed locked after interrupt {i}"
    assert interrupted == 30
    assert client.get_run(run_id).data.tags["after"] == "29"
    assert [t.state for t in study.get_trials()] == [optuna.trial.TrialState.COMPLETE] * 30


def test_a_held_signal_interrupts_when_the_store_call_returns_and_a_second_at_once(
    signal_handlers,
):
    import os
    import signal

    from tatd3.process import interrupt_on_signals, uninterrupted

    interrupt_on_signals()
    reached = []
    with pytest.raises(KeyboardInterrupt, match="signal 15"):
        with uninterrupted():
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.05)
            reached.append("the call ran whole")
    with pytest.raises(KeyboardInterrupt, match="signal 2"):
        with uninterrupted():
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)
            os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C again: a hung store is left
            time.sleep(0.05)
            reached.append("not reached")
    with uninterrupted():  # nothing is left held
        time.sleep(0.01)
    assert reached == ["the call ran whole"]


def test_in_tatd3_train_a_first_ctrl_c_asks_for_a_checkpoint_and_a_second_interrupts(
    signal_handlers, monkeypatch
):
    """``interrupt_on_signals(checkpoint=True)``: inside the loop the first SIGINT becomes a
    stop request (the loop checkpoints at its step's end), a second interrupts at once;
    outside the loop (set-up) the first interrupts."""
    import os
    import signal

    from tatd3 import process

    monkeypatch.setattr(process, "_stop_requests", [])
    process.interrupt_on_signals(checkpoint=True)
    with pytest.raises(KeyboardInterrupt, match="signal 2"):
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)
    assert not process.stop_requested()
    with process.checkpointing_loop():
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)
        assert process.stop_requested() and process.stop_signal() == "SIGINT"
        with pytest.raises(KeyboardInterrupt, match="signal 2"):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)


# --------------------------------------------------------------------------- bad input
def _bad_spec(path, **changes) -> str:
    import yaml

    spec = {
        "study": "bad",
        "sampler": {"name": "random", "seed": 0},
        "pruner": {"name": "none"},
        "params": {"agent.actor_lr": {"type": "float", "low": 1e-4, "high": 1e-3, "log": True}},
        **changes,
    }
    path.write_text(yaml.safe_dump(spec))
    return path.name


def _cuda_here() -> bool:
    import torch

    return torch.cuda.is_available()


def _damaged_population(tmp_path) -> list[str]:
    (tmp_path / "pop").mkdir()
    (tmp_path / "pop" / "population.json").write_text('{"step": 3, "members": [')
    return ["train", f"resume={tmp_path / 'pop'}"]


# Each: what the user types (a function of the test's folder), and what the one line names.
# Found by walking the config's keys, the spec's fields and the files a resume reads back:
# each of these ended in a traceback (or a started run, study or run dir) before.
BAD_INPUT = {
    "negative seed": (lambda d: ["train", *FAST, "train.seed=-1"], "train.seed=-1 is invalid"),
    "seed past torch's": (
        lambda d: ["train", *FAST, "train.seed=99999999999999999999"],
        "train.seed=99999999999999999999 is invalid",
    ),
    "negative seed in a population": (
        lambda d: ["train", *FAST, "train.seeds=[0,-2]"],
        "train.seeds=[0, -2] is invalid",
    ),
    "negative workers": (
        lambda d: ["train", *FAST, "train.seeds=[0,1]", "train.workers=-1"],
        "train.workers=-1 is invalid",
    ),
    "cuda without CUDA": (lambda d: ["train", *FAST, "device=cuda"], "device='cuda' is invalid"),
    "tracking scheme MLflow does not know": (
        lambda d: ["train", *FAST, "tracking.enabled=true", "tracking.uri=foo://bar"],
        "unknown scheme 'foo'",
    ),
    "tracking database without its driver": (
        lambda d: ["train", *FAST, "tracking.enabled=true", "tracking.uri=mssql://u@127.0.0.1:1/x"],
        "cannot be used",
    ),
    "tracking database that does not answer": (
        lambda d: [
            "train",
            *FAST,
            "tracking.enabled=true",
            f"tracking.uri=postgresql://u:pw@127.0.0.1:{__import__('conftest').free_port()}/x",
        ],
        "is unreachable",
    ),  # fmt: skip
    "spec whose int range reaches a batch size of 0": (
        lambda d: [
            "sweep",
            _bad_spec(
                d / "s.yaml", params={"agent.batch_size": {"type": "int", "low": 0, "high": 64}}
            ),
            *FAST,
        ],
        "agent.batch_size can be 0, which a run refuses",
    ),  # fmt: skip
    "spec whose choices hold a negative noise": (
        lambda d: [
            "sweep",
            _bad_spec(
                d / "s.yaml",
                params={"agent.exploration_noise": {"type": "categorical", "choices": [0.1, -0.2]}},
            ),
            *FAST,
        ],
        "agent.exploration_noise can be -0.2",
    ),  # fmt: skip
    "pruner option Optuna rejects": (
        lambda d: [
            "sweep",
            _bad_spec(d / "s.yaml", pruner={"name": "halving", "reduction_factor": 1}),
            *FAST,
        ],
        "pruner halving: The value of `reduction_factor` is 1",
    ),  # fmt: skip
    "pruner option out of Optuna's range": (
        lambda d: [
            "sweep",
            _bad_spec(d / "s.yaml", pruner={"name": "percentile", "percentile": 150}),
            *FAST,
        ],
        "pruner percentile: Percentile must be between 0 and 100",
    ),  # fmt: skip
    "sampler option Optuna rejects": (
        lambda d: [
            "sweep",
            _bad_spec(d / "s.yaml", sampler={"name": "qmc", "qmc_type": "foo"}),
            *FAST,
        ],
        "sampler qmc: The `qmc_type='foo'` is invalid",
    ),  # fmt: skip
    "damaged population.json": (_damaged_population, "is not a population manifest (damaged)"),
}


@pytest.mark.parametrize("case", sorted(BAD_INPUT))
def test_bad_input_is_one_line_exit_2_and_creates_nothing(tmp_path, case):
    if case == "cuda without CUDA" and _cuda_here():
        pytest.skip("this machine has CUDA")
    make_args, needle = BAD_INPUT[case]
    args = make_args(tmp_path)
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    out = refused(*args, cwd=tmp_path)
    assert out.returncode == 2, (out.stdout, out.stderr)
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("tatd3: error: "), out.stderr
    assert needle in lines[0], lines[0]
    assert "pw@" not in out.stderr  # a password in a refused URI is masked too
    assert (
        sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before
    )  # no study, run dir, store


@pytest.mark.slow
def test_a_full_disk_after_the_work_is_one_line_naming_the_file(tmp_path, mlflow_server):
    """A file-size limit (as a full disk) met while the first checkpoint is written: one line
    that names the file, exit 2, and the run's MLflow run FAILED (not RUNNING). The store is
    a server's, whose process has no such limit."""
    import resource

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (20_000, 20_000))

    port, _ = mlflow_server
    uri = f"http://127.0.0.1:{port}"
    args = [
        *FAST,
        "tracking.enabled=true",
        f"tracking.uri={uri}",
        f"hydra.run.dir={tmp_path / 'r'}",
    ]
    out = subprocess.run([*TATD3, "train", *args], cwd=tmp_path, capture_output=True, text=True,
                         env=_one_thread_env(), preexec_fn=limit, timeout=300)  # fmt: skip
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert lines[-1].startswith("tatd3: error: could not write ") and "File too large" in lines[-1]
    assert "Traceback" not in out.stderr
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=uri)
    exps = [e.experiment_id for e in client.search_experiments()]
    assert [r.info.status for r in client.search_runs(exps)] == ["FAILED"]

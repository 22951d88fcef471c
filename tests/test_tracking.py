"""MLflow tracking against real stores: a sqlite file in tmp_path and a real `mlflow server`."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest
from conftest import (
    ADMIN_PASSWORD,
    FAST,
    free_port,
    run_cli,
    start_cli,
    start_mlflow_server,
    wait_for_file,
)
from mlflow.tracking import MlflowClient

from tatd3.errors import StopTraining
from tatd3.tracking import MlflowLogger
from tatd3.train import train

pytestmark = pytest.mark.filterwarnings("ignore")


def store(tmp_path) -> str:
    return f"sqlite:///{tmp_path / 'mlflow.db'}"


def runs(uri: str):
    client = MlflowClient(tracking_uri=uri)
    exps = [e.experiment_id for e in client.search_experiments()]
    return client, client.search_runs(exps)


def steps_of(client, run_id, key):
    return [m.step for m in client.get_metric_history(run_id, key)]


@pytest.fixture(scope="module")
def shared_server(tmp_path_factory):
    """One ``mlflow server`` for the tests that leave it running (a start costs about 8 s of
    a core), in one test worker (their ``xdist_group``); each keeps to experiments of its own.
    Yields its port and the folder of its store and artifacts."""
    folder = tmp_path_factory.mktemp("shared_mlflow_server")
    proc = start_mlflow_server(folder)
    yield proc.port, folder
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


SHARED = pytest.mark.xdist_group("mlflow_server")


@pytest.mark.slow
def test_cli_run_is_tracked_with_params_metrics_and_artifacts(tmp_path):
    run_dir = tmp_path / "run"
    out = run_cli(
        "train",
        *FAST,
        "tracking.enabled=true",
        "tracking.video=true",
        "train.total_steps=1000",
        "train.eval_every=400",
        f"hydra.run.dir={run_dir}",
        cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "mlflow.db").exists() and (tmp_path / "mlartifacts").is_dir()
    client, found = runs(f"sqlite:///{tmp_path / 'mlflow.db'}")
    assert len(found) == 1
    run = found[0]
    assert run.info.status == "FINISHED"
    params = run.data.params
    assert params["env.id"] == "Pendulum-v1" and params["agent.actor_lr"] == "0.001"
    assert params["agent.hidden_sizes"] == "[32, 32]" and params["train.total_steps"] == "1000"
    tags = run.data.tags
    assert tags["env_id"] == "Pendulum-v1" and tags["n_actors"] == "2" and tags["seed"] == "0"
    assert tags["run_dir"] == str(run_dir.resolve()) and "tatd3 train" in tags["command"]
    assert len(tags["git_commit"]) == 40 and tags["git_dirty"] in ("true", "false")
    assert steps_of(client, run.info.run_id, "eval/mean") == [400, 800, 1000]
    returns = client.get_metric_history(run.info.run_id, "train/episode_return")
    assert [m.step for m in returns] == [200, 400, 600, 800, 1000]
    assert steps_of(client, run.info.run_id, "train/critic_loss") == [1000]
    # The fall diagnostics: at each episode's end once learning started, and the gradient
    # norms beside the losses (tatd3.diagnostics).
    for key in ("diag/q_estimate", "diag/return_seen", "diag/q_bias", "diag/action_saturation"):
        assert steps_of(client, run.info.run_id, key) == [200, 400, 600, 800, 1000], key
    for key in ("train/critic_grad_norm", "train/actor_grad_norm"):
        (norm,) = client.get_metric_history(run.info.run_id, key)
        assert norm.step == 1000 and norm.value > 0, key
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["mlflow_run_id"] == run.info.run_id
    artifacts = {a.path for a in client.list_artifacts(run.info.run_id)}
    assert {"config.yaml", "summary.json", "learning_curve.png", "video.gif"} <= artifacts
    ckpts = {a.path for a in client.list_artifacts(run.info.run_id, "checkpoints")}
    assert ckpts == {"checkpoints/best.pt", "checkpoints/final.pt"}
    png = run_dir / "learning_curve.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (run_dir / "video.gif").read_bytes()[:6] in (b"GIF89a", b"GIF87a")


@pytest.mark.slow
def test_killed_run_resumes_into_the_same_mlflow_run(tmp_path, mlflow_db):
    """SIGKILLed past a checkpoint, resumed: its replay sends nothing twice. A replay that
    differs (another CPU's) is the next test's, on the logger itself."""
    mlflow_db(tmp_path / "mlflow.db")
    from tatd3.analysis import load_histories
    from tatd3.checkpoint import load_checkpoint
    from tatd3.tracking_store import RESUMED_KEY

    # Bigger networks slow the run so the kill lands between two checkpoints (every 1000).
    args = [
        *FAST,
        "tracking.enabled=true",
        "tracking.video=false",
        "train.total_steps=2000",
        "train.log_every=100",
        "train.checkpoint_every=1000",
        "agent.hidden_sizes=[256,256]",
        "agent.batch_size=128",
    ]
    run_dir = tmp_path / "run"
    proc = start_cli("train", *args, f"hydra.run.dir={run_dir}", cwd=tmp_path)
    latest = run_dir / "checkpoints" / "latest.pt"
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    deadline = time.time() + 180
    while time.time() < deadline and proc.poll() is None:
        if latest.exists():
            _, found = runs(uri)
            sent = steps_of(MlflowClient(uri), found[0].info.run_id, "train/critic_loss")
            if sent and max(sent) >= 1100:  # metrics past the checkpoint at 1000 were sent
                break
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    client, found = runs(uri)
    assert len(found) == 1 and found[0].info.status == "RUNNING"  # SIGKILL can't be caught
    run_id = found[0].info.run_id
    sent_before = steps_of(client, run_id, "train/critic_loss")
    assert max(sent_before) > load_checkpoint(latest)["step"]  # so replay must skip them
    out = run_cli("train", f"resume={run_dir}", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    client, found = runs(uri)
    assert len(found) == 1 and found[0].info.run_id == run_id
    assert found[0].info.status == "FINISHED"
    from tatd3.process import machine_name

    # Two processes on one machine: it is named once, in the run and in its summary.
    assert found[0].data.tags["machines"] == machine_name()
    assert json.loads((run_dir / "summary.json").read_text())["machines"] == [machine_name()]
    episodes = list(range(200, 2001, 200))
    # Nothing sent twice, no marker.
    assert steps_of(client, run_id, "train/episode_return") == episodes
    assert steps_of(client, run_id, "train/critic_loss") == list(range(200, 2001, 100))
    assert steps_of(client, run_id, "eval/mean") == [*range(300, 2000, 300), 2000]
    assert RESUMED_KEY not in found[0].data.metrics
    final = load_checkpoint(run_dir / "checkpoints" / "final.pt")
    history = load_histories([run_id], uri=uri)
    mine = history[history.key == "train/episode_return"]
    assert mine["step"].tolist() == episodes == final["episode_end_env_steps"]
    assert mine["value"].tolist() == pytest.approx(final["episode_returns"])
    evals = history[history.key == "eval/mean"]
    assert evals["value"].tolist() == pytest.approx([e["mean"] for e in final["evals"]])


def test_resume_whose_replay_differs_supersedes_the_killed_process_points(
    make_config, tmp_path, mlflow_db
):
    mlflow_db(tmp_path / "mlflow.db")
    # The killed process sent episodes up to 500 (checkpoint at 200). A resume on another
    # CPU replays 300 exactly but ends its next episode at 400 with another return: from
    # there its points count, and the killed process's after 200 (300, 500) do not.
    from tatd3.analysis import EPISODE, load_histories
    from tatd3.tracking_store import RESUMED_KEY

    uri = store(tmp_path)
    cfg = make_config("tracking.enabled=true", f"tracking.uri={uri}", "tracking.video=false")
    killed = MlflowLogger(cfg, tmp_path / "run")
    for step in (100, 200, 300, 500):
        killed.log_metrics({EPISODE: -step, "train/steps_per_s": 50.0}, step)
    killed.finish("KILLED")
    run_id = killed.run_id

    def history():
        h = load_histories([run_id], keys=(EPISODE, "train/steps_per_s"), uri=uri)
        return {k: dict(zip(g["step"], g["value"], strict=True)) for k, g in h.groupby("key")}

    time.sleep(0.01)  # the resumed process starts after the killed one's last point
    resumed = MlflowLogger(cfg, tmp_path / "run", run_id=run_id)
    resumed.resumed_from(200)
    resumed.log_metrics({EPISODE: -300, "train/steps_per_s": 61.0}, 300)  # the same episode
    resumed.flush()
    client = MlflowClient(uri)
    assert steps_of(client, run_id, EPISODE) == [100, 200, 300, 500]  # nothing sent twice yet
    resumed.log_metrics({EPISODE: -390, "train/steps_per_s": 62.0}, 400)  # differs
    resumed.log_metrics({EPISODE: -450, "train/steps_per_s": 63.0}, 450)
    resumed.finish("KILLED", error="interrupted")
    assert client.get_run(run_id).data.tags["error"] == "interrupted"
    assert history() == {
        EPISODE: {100: -100, 200: -200, 300: -300, 400: -390, 450: -450},
        "train/steps_per_s": {100: 50, 200: 50, 300: 61, 400: 62, 450: 63},
    }
    assert [(m.step, m.value) for m in client.get_metric_history(run_id, RESUMED_KEY)] == [
        (200, 200)
    ]
    assert "after env step 200" in client.get_run(run_id).data.tags["tatd3.superseded"]

    # A second resume (checkpoint at 400) that replays 450 exactly sends nothing twice, and
    # what it sends after that counts.
    again = MlflowLogger(cfg, tmp_path / "run", run_id=run_id)
    again.resumed_from(400)
    again.log_metrics({EPISODE: -450, "train/steps_per_s": 70.0}, 450)
    again.log_metrics({EPISODE: -600, "train/steps_per_s": 71.0}, 600)
    again.finish("FINISHED")
    assert "error" not in client.get_run(run_id).data.tags  # the last stop's, not this end's
    assert steps_of(client, run_id, EPISODE).count(450) == 1
    assert history()[EPISODE] == {100: -100, 200: -200, 300: -300, 400: -390, 450: -450,
                                  600: -600}  # fmt: skip
    assert len(client.get_metric_history(run_id, RESUMED_KEY)) == 1

    # Reopened without a checkpoint step (no resumed_from): it never checks a replay from
    # step 0 (which would supersede the whole run); what the store has is kept, as it was.
    reopened = MlflowLogger(cfg, tmp_path / "run", run_id=run_id)
    reopened.log_metrics({EPISODE: -1.0}, 600)
    reopened.log_metrics({EPISODE: -700}, 700)
    reopened.finish("FINISHED")
    assert history()[EPISODE] == {100: -100, 200: -200, 300: -300, 400: -390, 450: -450,
                                  600: -600, 700: -700}  # fmt: skip
    assert len(client.get_metric_history(run_id, RESUMED_KEY)) == 1


def test_failed_run_is_failed_with_error_tag(make_config, tmp_path, mlflow_db):
    mlflow_db(tmp_path / "mlflow.db")
    cfg = make_config(
        "tracking.enabled=true", f"tracking.uri={store(tmp_path)}", "tracking.video=false"
    )

    def explode(progress):
        raise RuntimeError("boom at evaluation")

    logger = MlflowLogger(cfg, tmp_path / "run")
    with pytest.raises(RuntimeError):
        train(cfg, tmp_path / "run", report=explode, logger=logger)
    client, found = runs(store(tmp_path))
    assert found[0].info.status == "FAILED"
    assert "boom at evaluation" in found[0].data.tags["error"]
    assert steps_of(client, found[0].info.run_id, "eval/mean") == [300]  # flushed on failure


@pytest.mark.parametrize("when", ["before_the_store_has_it", "after_the_store_took_it"])
def test_interrupt_in_the_middle_of_a_send_loses_no_metric(make_config, tmp_path, mlflow_db, when):
    # SIGTERM lands on the main thread; when that thread is in ``sync`` (before a
    # checkpoint), KeyboardInterrupt comes out of the store call. Whatever the store had not
    # confirmed must still reach it when the run closes, once.
    mlflow_db(tmp_path / "mlflow.db")
    uri = store(tmp_path)
    cfg = make_config("tracking.enabled=true", f"tracking.uri={uri}", "tracking.video=false")
    logger = MlflowLogger(cfg, tmp_path / "run")
    real = logger.client.log_batch

    def interrupted(run_id, metrics=(), **kw):
        if when == "after_the_store_took_it":
            real(run_id, metrics=metrics, **kw)
        logger.client.log_batch = real  # one interrupt, as ``interrupt_on_signals(once)``
        raise KeyboardInterrupt("signal 15")

    logger.log_metrics({"eval/mean": -100.0}, 500)
    logger.flush()
    logger.log_metrics({"eval/mean": -50.0}, 1000)
    logger.log_metrics({"eval/mean": -10.0}, 1500)
    logger.client.log_batch = interrupted
    with pytest.raises(KeyboardInterrupt):
        logger.sync()
    logger.finish("KILLED", error="interrupted")
    client = MlflowClient(uri)
    history = client.get_metric_history(logger.run_id, "eval/mean")
    assert sorted((m.step, m.value) for m in history) == [(500, -100), (1000, -50), (1500, -10)]
    assert client.get_run(logger.run_id).info.status == "KILLED"


def test_stopped_run_is_killed(make_config, tmp_path, mlflow_db):
    mlflow_db(tmp_path / "mlflow.db")
    cfg = make_config("tracking.enabled=true", f"tracking.uri={store(tmp_path)}")

    def interrupt(progress):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(cfg, tmp_path / "a", report=interrupt, logger=MlflowLogger(cfg, tmp_path / "a"))

    def prune(progress):
        raise StopTraining("pruned")

    with pytest.raises(StopTraining):
        train(cfg, tmp_path / "b", report=prune, logger=MlflowLogger(cfg, tmp_path / "b"))
    _, found = runs(store(tmp_path))
    assert [r.info.status for r in found] == ["KILLED", "KILLED"]


@pytest.mark.slow
def test_sigterm_ends_run_killed(tmp_path, mlflow_db):
    mlflow_db(tmp_path / "mlflow.db")
    run_dir = tmp_path / "run"
    proc = start_cli(
        "train",
        *FAST,
        "tracking.enabled=true",
        "train.total_steps=100000",
        f"hydra.run.dir={run_dir}",
        cwd=tmp_path,
        output=True,
    )
    wait_for_file(run_dir / "checkpoints" / "best.pt")
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode != 0 and "Traceback" not in err
    _, found = runs(f"sqlite:///{tmp_path / 'mlflow.db'}")
    assert [r.info.status for r in found] == ["KILLED"]


@pytest.mark.slow
# --------------------------------------------------------------------------- real server
@SHARED
def test_run_through_http_server_masks_password(tmp_path, shared_server):
    port, _ = shared_server
    uri = f"http://tatd3user:hunter2secret@127.0.0.1:{port}"
    run_dir = tmp_path / "run"
    out = run_cli(
        "train",
        *FAST,
        "tracking.enabled=true",
        f"tracking.uri={uri}",
        "tracking.experiment=masked",
        f"hydra.run.dir={run_dir}",
        cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr
    assert "hunter2secret" not in out.stdout + out.stderr
    client = MlflowClient(tracking_uri=f"http://127.0.0.1:{port}")
    exp = client.get_experiment_by_name("masked")
    (run,) = client.search_runs([exp.experiment_id])
    assert run.info.status == "FINISHED"
    assert run.data.params["tracking.uri"] == f"http://tatd3user:***@127.0.0.1:{port}"
    assert steps_of(client, run.info.run_id, "eval/mean") == [300, 600]
    everything = json.dumps(run.data.params) + json.dumps(run.data.tags)
    local = tmp_path / "downloaded"
    client.download_artifacts(run.info.run_id, "", str(local))
    for path in [*local.rglob("*"), *run_dir.rglob("*")]:
        if path.is_file() and path.suffix in (".yaml", ".json", ".log", ".txt"):
            everything += path.read_text()
    assert "hunter2secret" not in everything and "tatd3user:***@" in everything


def test_server_down_at_start_refuses_in_one_line(tmp_path):
    port = free_port()
    out = run_cli(
        "train",
        *FAST,
        "tracking.enabled=true",
        f"tracking.uri=http://u:pw@127.0.0.1:{port}",
        cwd=tmp_path,
    )
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "unreachable" in lines[0] and "pw@" not in lines[0]


@pytest.mark.slow
def test_server_lost_mid_run_training_goes_on(tmp_path, mlflow_server):
    port, server = mlflow_server
    run_dir = tmp_path / "run"
    proc = start_cli(
        "train",
        *FAST,
        "tracking.enabled=true",
        "tracking.video=false",
        f"tracking.uri=http://127.0.0.1:{port}",
        "train.total_steps=1500",
        f"hydra.run.dir={run_dir}",
        cwd=tmp_path,
        output=True,
    )
    wait_for_file(run_dir / "checkpoints" / "best.pt")
    os.killpg(server.pid, signal.SIGKILL)
    server.wait()
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    # One warning for the outage, whichever call met it first; the run cannot be closed.
    assert err.count("is unreachable") == 1, err
    assert "could not close MLflow run" in err
    assert json.loads((run_dir / "summary.json").read_text())["total_steps"] == 1500


@pytest.mark.slow
@SHARED
def test_dashboards_see_names_notes_sources_and_model_training_view(tmp_path, shared_server):
    """What the MLflow UI reads, checked at the REST level of a real server (the shared
    server's one user of the default experiment, tatd3)."""
    import requests
    import yaml

    port, _ = shared_server
    uri = f"http://127.0.0.1:{port}"
    for solo in ("solo", "solo_again"):  # one command twice: two names in the runs table
        train = run_cli("train", *FAST, "tracking.enabled=true", f"tracking.uri={uri}",
                        f"hydra.run.dir={tmp_path / solo}", cwd=tmp_path)  # fmt: skip
        assert train.returncode == 0, train.stderr
    pop_dir = f"hydra.run.dir={tmp_path / 'pop'}"
    pop = run_cli("train", *FAST, "tracking.enabled=true", f"tracking.uri={uri}",
                  "train.seeds=[4,5]", pop_dir, cwd=tmp_path)  # fmt: skip
    assert pop.returncode == 0, pop.stderr
    spec = tmp_path / "s.yaml"
    spec.write_text(yaml.safe_dump({
        "study": "names", "sampler": {"name": "random", "seed": 0}, "pruner": {"name": "none"},
        "params": {"agent.actor_lr": {"type": "float", "low": 1e-4, "high": 1e-3, "log": True}},
    }))  # fmt: skip
    sweep = run_cli("sweep", str(spec), "workers=1", "n_trials=1", *FAST, "tracking.enabled=true",
                    f"tracking.uri={uri}", cwd=tmp_path)  # fmt: skip
    assert sweep.returncode == 0, sweep.stderr
    api = f"{uri}/api/2.0/mlflow"
    runs, where = {}, {}
    # Plain runs in tracking.experiment; the study in an experiment of its own, named after it.
    for name in ("tatd3", "names"):
        exp = requests.get(f"{api}/experiments/get-by-name", params={"experiment_name": name})
        exp = exp.json()["experiment"]
        assert {"key": "mlflow.experimentKind", "value": "custom_model_development"} in exp["tags"]
        found = requests.post(f"{api}/runs/search", json={"experiment_ids": [exp["experiment_id"]]})
        for run in found.json()["runs"]:
            tags = {t["key"]: t["value"] for t in run["data"]["tags"]}
            runs[run["info"]["run_name"]] = tags
            where[run["info"]["run_name"]] = name
    names = set(runs)
    solos = sorted(n for n in names if n.startswith("tatd3-Pendulum-v1-s0-"))
    assert len(solos) == 2, names  # what the run is, then when it started (-2 in one second)
    assert re.fullmatch(r"tatd3-Pendulum-v1-s0-\d{4}-\d{6}(-2)?", solos[-1]), solos
    assert "sweep-names" in names and "names/t0-s0" in names
    assert {where[n] for n in solos} == {"tatd3"}
    assert where["sweep-names"] == where["names/t0-s0"] == "names"
    pop_names = sorted(n for n in names if n.startswith("pop-"))
    assert len(pop_names) == 2 and pop_names[0].endswith("/m0") and pop_names[1].endswith("/m1")
    for name, tags in runs.items():
        assert tags["mlflow.source.name"] in ("tatd3 train", "tatd3 sweep"), name
        assert tags["mlflow.source.git.commit"], name
        assert tags["mlflow.note.content"].startswith("`tatd3 "), name
    assert "agent.actor_lr = " in runs["names/t0-s0"]["mlflow.note.content"]
    import optuna

    study = optuna.load_study(study_name="names", storage=f"sqlite:///{tmp_path / 'optuna.db'}")
    assert study.metric_names == ["eval/mean (last 3)"]
    trial = study.trials[0]
    assert runs["names/t0-s0"]["trial"] == "0"
    run_id = trial.user_attrs["mlflow_run_id"]
    got = requests.get(f"{api}/runs/get", params={"run_id": run_id}).json()
    assert got["run"]["info"]["run_name"] == "names/t0-s0"


@pytest.mark.slow
@SHARED
def test_sweep_and_best_never_store_or_print_the_password(tmp_path, shared_server):
    import sqlite3

    import yaml

    port, server_folder = shared_server
    secret = "hunter2"
    uri = f"http://u:{secret}@127.0.0.1:{port}"
    spec = tmp_path / "s.yaml"
    spec.write_text(yaml.safe_dump({
        "study": "secret", "sampler": {"name": "random", "seed": 0}, "pruner": {"name": "none"},
        "params": {"agent.actor_lr": {"type": "float", "low": 1e-4, "high": 1e-3, "log": True}},
    }))  # fmt: skip
    args = [*FAST, "tracking.enabled=true", f"tracking.uri={uri}", "train.total_steps=300",
            "train.eval_every=300", "train.learning_starts=100"]  # fmt: skip
    sweep = run_cli(
        "sweep", str(spec), "workers=1", "n_trials=2", "population=2", *args, cwd=tmp_path
    )
    assert sweep.returncode == 0, sweep.stderr
    best = run_cli("best", "study=secret", f"out={tmp_path / 'best.yaml'}", cwd=tmp_path)
    assert best.returncode == 0, best.stderr
    multi = run_cli("train", "-m", *args, "train.seed=1,2", "tracking.experiment=secret-multi",
                    f"hydra.sweep.dir={tmp_path / 'multi'}", cwd=tmp_path)  # fmt: skip
    assert multi.returncode == 0, multi.stderr
    # The report and the notebooks' loader read the store through the same URI.
    env = {"MLFLOW_TRACKING_URI": uri}
    report = run_cli("report", "out=rep", "study=secret", cwd=tmp_path, env=env)
    assert report.returncode == 0, report.stderr
    load = (
        "from tatd3 import analysis; runs = analysis.load_runs(study='secret'); "
        "print(runs.to_csv()); print(analysis.load_histories(runs['run_id']).to_csv())"
    )
    loader = subprocess.run([sys.executable, "-c", load], cwd=tmp_path, capture_output=True,
                            text=True, env={**os.environ, **env})  # fmt: skip
    assert loader.returncode == 0 and "eval/mean" in loader.stdout, loader.stderr
    gone = {"MLFLOW_TRACKING_URI": f"http://u:{secret}@127.0.0.1:{free_port()}"}
    lost = subprocess.run([sys.executable, "-c", load], cwd=tmp_path, capture_output=True,
                          text=True, env={**os.environ, **gone})  # fmt: skip
    assert lost.returncode != 0 and "u:***@" in lost.stderr
    printed = sweep.stdout + sweep.stderr + best.stdout + best.stderr + multi.stdout + multi.stderr
    printed += report.stdout + report.stderr + loader.stdout + loader.stderr + lost.stderr
    assert secret not in printed
    with sqlite3.connect(tmp_path / "optuna.db") as db:  # every user and system attr
        for table in ("trial_user_attributes", "trial_system_attributes", "study_user_attributes"):
            for row in db.execute(f"select * from {table}"):
                assert secret not in str(row), (table, row)
    for path in [*tmp_path.rglob("*"), *server_folder.rglob("*")]:  # the server's artifacts too
        if path.is_file() and path.suffix in (".yaml", ".json", ".log", ".txt", ".csv", ".md"):
            assert secret not in path.read_text(errors="ignore"), path
    assert (tmp_path / "multi" / "multirun.yaml").is_file()


@pytest.mark.slow
def test_trial_logger_waits_for_a_server_that_is_starting(tmp_path, make_config):
    """A sweep trial's run is created once the server is back (retry_s), not lost."""
    import threading

    port = free_port()
    servers = []
    thread = threading.Thread(
        target=lambda: (time.sleep(3), servers.append(start_mlflow_server(tmp_path, port)))
    )
    thread.start()
    try:
        cfg = make_config(
            "tracking.enabled=true", f"tracking.uri=http://u:hunter2@127.0.0.1:{port}"
        )
        logger = MlflowLogger(cfg, tmp_path / "run", retry_s=120)
        logger.log_metrics({"eval/mean": 1.0}, 10)
        logger.finish("FINISHED")
        thread.join()
        client = MlflowClient(tracking_uri=f"http://127.0.0.1:{port}")
        exp = client.get_experiment_by_name("tatd3")
        (run,) = client.search_runs([exp.experiment_id])  # one run, however many tries
        assert run.info.run_id == logger.run_id and run.info.status == "FINISHED"
        assert steps_of(client, run.info.run_id, "eval/mean") == [10]
    finally:
        thread.join()
        for proc in servers:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


@pytest.mark.slow
def test_sweep_rides_out_a_tracking_server_restart(tmp_path, mlflow_server, request):
    import sqlite3

    import optuna
    import yaml

    port, server = mlflow_server
    secret = "hunter2"
    spec = tmp_path / "s.yaml"
    spec.write_text(yaml.safe_dump({
        "study": "hiccup", "sampler": {"name": "random", "seed": 0}, "pruner": {"name": "none"},
        "params": {"agent.actor_lr": {"type": "float", "low": 1e-4, "high": 1e-3, "log": True}},
    }))  # fmt: skip
    args = [*FAST, "tracking.enabled=true", f"tracking.uri=http://u:{secret}@127.0.0.1:{port}",
            "tracking.video=false", "train.total_steps=1200", "train.eval_every=300",
            "train.learning_starts=100"]  # fmt: skip
    proc = start_cli("sweep", str(spec), "workers=1", "n_trials=2", "population=2", *args,
                     cwd=tmp_path, output=True, env={"TATD3_TRACKING_RETRY_S": "120"})  # fmt: skip
    db = tmp_path / "optuna.db"
    deadline = time.time() + 180
    while time.time() < deadline and proc.poll() is None:
        try:
            with sqlite3.connect(db) as con:
                if con.execute("select count(*) from trial_intermediate_values").fetchone()[0]:
                    break
        except sqlite3.Error:
            pass
        time.sleep(0.2)
    os.killpg(server.pid, signal.SIGKILL)  # the server restarts: down for a few seconds
    server.wait()
    time.sleep(6)
    server = start_mlflow_server(tmp_path, port)
    request.addfinalizer(lambda: os.killpg(server.pid, signal.SIGKILL))
    started = time.time()
    out, err = proc.communicate(timeout=400)
    print(f"sweep ended {time.time() - started:.0f} s after the restart")
    assert proc.returncode == 0, err
    assert secret not in out + err
    study = optuna.load_study(study_name="hiccup", storage=f"sqlite:///{db}")
    trials = study.get_trials()
    assert [t.state.name for t in trials].count("COMPLETE") == 2
    for t in trials:  # a trial the outage cost is queued again, not failed for good
        if t.state.name == "FAIL":
            assert any(r.user_attrs.get("retry_of") == t.number for r in trials)
    client = MlflowClient(tracking_uri=f"http://127.0.0.1:{port}")
    exp = client.get_experiment_by_name("hiccup")  # the study's own experiment
    kids = client.search_runs([exp.experiment_id], "tags.study = 'hiccup'")
    kids = [r for r in kids if "trial" in r.data.tags]
    assert sorted(int(r.data.tags["trial"]) for r in kids) == [t.number for t in trials]
    assert all(r.info.status != "RUNNING" for r in kids)
    for t in trials:
        if t.state.name == "COMPLETE":  # every evaluation reached the store
            run = client.get_run(t.user_attrs["mlflow_run_id"])
            assert steps_of(client, run.info.run_id, "eval/mean") == [300, 600, 900, 1200]


@pytest.mark.slow
def test_credentials_from_mlflow_variables_never_in_argv_or_files(tmp_path):
    server = start_mlflow_server(tmp_path, auth=True)
    port = server.port
    try:
        args = [*FAST, "tracking.enabled=true", f"tracking.uri=http://127.0.0.1:{port}",
                "tracking.video=false"]  # fmt: skip
        creds = {"MLFLOW_TRACKING_USERNAME": "admin", "MLFLOW_TRACKING_PASSWORD": ADMIN_PASSWORD}
        run_dir = tmp_path / "run"
        out = run_cli("train", *args, f"hydra.run.dir={run_dir}", cwd=tmp_path, env=creds)
        assert out.returncode == 0, out.stderr
        assert ADMIN_PASSWORD not in out.stdout + out.stderr
        for path in run_dir.rglob("*"):
            if path.is_file() and path.suffix in (".yaml", ".json", ".log"):
                assert ADMIN_PASSWORD not in path.read_text(), path
        import requests

        found = requests.post(
            f"http://127.0.0.1:{port}/api/2.0/mlflow/runs/search",
            json={"experiment_ids": ["1"]}, auth=("admin", ADMIN_PASSWORD), timeout=10,
        ).json()["runs"]  # fmt: skip
        assert [r["info"]["status"] for r in found] == ["FINISHED"]
        # No credentials, or a wrong one: one line, exit 2, no run dir.
        for env, word in (
            ({}, "are missing"),
            ({**creds, "MLFLOW_TRACKING_PASSWORD": "nope"}, "were refused"),
        ):
            bad = tmp_path / f"bad_{word.split()[1]}"
            out = run_cli("train", *args, f"hydra.run.dir={bad}", cwd=tmp_path, env=env)
            assert out.returncode == 2 and not bad.exists()
            (line,) = out.stderr.strip().splitlines()
            assert f"credentials {word}" in line and "MLFLOW_TRACKING_USERNAME" in line
            assert "nope" not in line
    finally:
        os.killpg(server.pid, signal.SIGKILL)
        server.wait()


@pytest.mark.slow
@SHARED
def test_a_study_is_one_experiment_of_top_level_runs_on_a_real_server(tmp_path, shared_server):
    """A Pendulum sweep of 4 trials x 2 seeds: MLflow's REST API lists, in an experiment named
    after the study, 8 top-level trial runs (each with its trial tag, params and, once
    COMPLETE, the trial's value as `objective`) and the study's summary run."""
    import requests
    import yaml

    port, _ = shared_server
    uri = f"http://127.0.0.1:{port}"
    spec = tmp_path / "s.yaml"
    spec.write_text(yaml.safe_dump({
        "study": "flat", "sampler": {"name": "random", "seed": 0}, "pruner": {"name": "none"},
        "seeds_per_trial": 2, "objective": {"aggregate": "last_k_mean", "k": 2},
        "params": {"agent.actor_lr": {"type": "float", "low": 1e-4, "high": 1e-3, "log": True}},
    }))  # fmt: skip
    out = run_cli("sweep", str(spec), "workers=1", "n_trials=4", "population=4", *FAST,
                  "train.total_steps=400", "train.eval_every=200", "tracking.enabled=true",
                  f"tracking.uri={uri}", cwd=tmp_path)  # fmt: skip
    assert out.returncode == 0, out.stderr
    api = f"{uri}/api/2.0/mlflow"
    exp = requests.get(f"{api}/experiments/get-by-name", params={"experiment_name": "flat"})
    exp_id = exp.json()["experiment"]["experiment_id"]
    found = requests.post(f"{api}/runs/search", json={"experiment_ids": [exp_id]}).json()["runs"]
    tags = [{t["key"]: t["value"] for t in r["data"]["tags"]} for r in found]
    summary = [t for t in tags if t.get("role") == "sweep"]
    trials_ = [(r, t) for r, t in zip(found, tags, strict=True) if t.get("role") != "sweep"]
    assert len(summary) == 1 and len(trials_) == 8
    assert all("mlflow.parentRunId" not in t for t in tags)  # top level, side by side
    import optuna

    study = optuna.load_study(study_name="flat", storage=f"sqlite:///{tmp_path / 'optuna.db'}")
    values = {t.number: t.value for t in study.trials}
    per_trial: dict[str, int] = {}
    for run, t in trials_:
        per_trial[t["trial"]] = per_trial.get(t["trial"], 0) + 1
        params = {p["key"]: p["value"] for p in run["data"]["params"]}
        assert "agent.actor_lr" in params and t["param.agent.actor_lr"]
        metrics = {m["key"]: m["value"] for m in run["data"]["metrics"]}
        assert metrics["objective"] == pytest.approx(values[int(t["trial"])])
    assert per_trial == {"0": 2, "1": 2, "2": 2, "3": 2}  # a trial's seeds share its tag

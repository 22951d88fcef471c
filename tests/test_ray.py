"""``tatd3 sweep ... launcher=ray`` on a real Ray cluster on 127.0.0.1: a head node and a
second node joined to it, 1 CPU each, each keeping its run dirs in a folder of its own
(standing in for another machine's disk), with a real PostgreSQL storage."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path

import optuna
import pytest
import yaml
from conftest import PG_PASSWORD, TINY, run_cli

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("ray")]

SPEC = {
    "study": "r",
    "objective": {"metric": "eval/mean", "aggregate": "last_k_mean", "k": 2},
    "sampler": {"name": "random", "seed": 0},
    "pruner": {"name": "none"},
    "seeds_per_trial": 1,
    "base_overrides": ["tracking.video=false"],
    "heartbeat": {"interval": 1, "grace": 4},
    "params": {"agent.actor_lr": {"type": "float", "low": 1e-4, "high": 3e-3, "log": True}},
}


@contextlib.contextmanager
def _cluster(runs: Path):
    """Ray's own multi-node test cluster (``ray.cluster_utils``): the cluster, its second
    node, and its temporary folder. Ray's local addressing binds every server to 127.0.0.1.
    Each node's environment holds the database password (``PGPASSWORD``); this process's
    never does."""
    # Ray runs its task workers at nice 15 by default: beside the suite's other worker they
    # would wait for a core far longer than the tests allow.
    env = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "RAY_USAGE_STATS_ENABLED": "0",
           "RAY_worker_niceness": "0"}  # fmt: skip
    kept = {k: os.environ.get(k) for k in [*env, "PGPASSWORD"]}
    os.environ.update(env)
    os.environ.pop("PGPASSWORD", None)
    from ray._common.utils import get_default_ray_temp_dir
    from ray.cluster_utils import Cluster

    # Where the cluster writes its address for `ray.address=auto` (not made on a new machine).
    os.makedirs(get_default_ray_temp_dir(), exist_ok=True)

    secret = {"PGPASSWORD": PG_PASSWORD}
    temp = Path(tempfile.mkdtemp(prefix="tr", dir="/tmp"))  # short: Ray's socket paths
    head_args = {"num_cpus": 1, "include_dashboard": False, "temp_dir": str(temp),
                 "env_vars": {**secret, "TATD3_RUNS_DIR": str(runs / "head_runs")}}  # fmt: skip
    made = Cluster(initialize_head=True, head_node_args=head_args)
    node_env = {**secret, "TATD3_RUNS_DIR": str(runs / "node_runs")}
    second = made.add_node(num_cpus=1, env_vars=node_env)
    made.wait_for_nodes()
    try:
        yield made, second, temp
    finally:
        made.shutdown()
        shutil.rmtree(temp, ignore_errors=True)
        for k, v in kept.items():
            os.environ.pop(k, None) if v is None else os.environ.__setitem__(k, v)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """One cluster for the module's tests (a start costs 15 s); the lost-node test, which
    removes its second node, comes last. Each node keeps its run dirs in a folder of its own,
    under ``runs`` (``cluster[3]``)."""
    runs = tmp_path_factory.mktemp("ray_runs")
    with _cluster(runs) as (made, second, temp):
        yield made, second, temp, runs


def _spec(tmp_path: Path, study: str, **more) -> Path:
    """A study of its own name per test: the module's nodes keep one run-dir folder each."""
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump({**SPEC, "study": study, **more}))
    return path


def test_trials_run_on_both_nodes_and_no_password_reaches_ray(tmp_path, postgres, cluster):
    made, second, temp, runs = cluster
    store = tmp_path / "store"
    store.mkdir()
    spec = _spec(tmp_path, "both")
    out = run_cli("sweep", str(spec), "launcher=ray", f"ray.address={made.address}", "n_trials=4",
                  f"storage={postgres}", f"checkpoint_store={store}", *TINY,
                  "tracking.enabled=false", cwd=tmp_path, process=True, timeout=600)  # fmt: skip
    assert out.returncode == 0, out.stderr
    first = next(line for line in out.stdout.splitlines() if line.startswith("tatd3 sweep:"))
    assert "2 worker(s) x 1 thread(s) (workers=auto: 2 CPU(s) on the Ray cluster at " in first
    study = optuna.load_study(study_name="both", storage=postgres)
    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    assert len(done) == 4
    nodes = {t.user_attrs["worker_node"] for t in done}
    assert second.node_id in nodes and len(nodes) == 2, nodes
    per_node = {n[:8]: sum(t.user_attrs["worker_node"] == n for t in done) for n in nodes}
    span = max(t.datetime_complete for t in done) - min(t.datetime_start for t in done)
    print(
        f"4 trials on 2 nodes: {per_node} trials a node, {span.total_seconds():.1f} s "
        "from the first trial's start to the last's end"
    )  # for `pytest -s`: the note's figure
    # Each node's run dirs on its own disk; the latest checkpoints in the shared store.
    assert list((runs / "node_runs" / "both").glob("trial_*/seed_*/summary.json"))
    assert list((runs / "head_runs" / "both").glob("trial_*/seed_*/summary.json"))
    assert len(list((store / "both").glob("trial_*/seed_*/latest.pt"))) == 4
    # The password is in no file Ray wrote (its logs, the tasks' output) nor in its job record.
    for path in temp.rglob("*"):
        if path.is_file() and not path.is_socket():
            assert PG_PASSWORD.encode() not in path.read_bytes(), path
    import ray

    ray.init(address=made.address)
    try:
        jobs = ray._private.worker.global_worker.gcs_client.get_all_job_info()
        records = [str(info) for info in jobs.values()]
    finally:
        ray.shutdown()
    assert any("launcher=ray" in r for r in records), records
    bad = [line for r in records for line in r.splitlines() if PG_PASSWORD in line]
    assert not bad, bad


@pytest.mark.parametrize(
    "case", ["sqlite storage", "unreachable address", "no checkpoint store", "no password there"]
)
def test_bad_ray_input_is_one_line_and_makes_nothing(tmp_path, postgres, case, request):
    store = tmp_path / "store"
    store.mkdir()
    args = ["launcher=ray", "ray.address=127.0.0.1:9", f"storage={postgres}",
            f"checkpoint_store={store}", *TINY, "tracking.enabled=false"]  # fmt: skip
    needle = {
        "sqlite storage": "is an sqlite file",
        "unreachable address": "ray.address=127.0.0.1:9 (127.0.0.1:9) does not answer",
        "no checkpoint store": "launcher=ray needs checkpoint_store=",
        # The password in storage= stays on this machine: nodes without one cannot open it.
        "no password there": "cannot be opened there",
    }[case]
    if case == "sqlite storage":
        args[2] = f"storage=sqlite:///{tmp_path / 'optuna.db'}"
    elif case == "no checkpoint store":
        args.pop(3)
    elif case == "no password there":
        # A role whose password the module's nodes do not hold (theirs is the postgres role's).
        import sqlalchemy

        with sqlalchemy.create_engine(postgres).connect() as db:
            db.execute(sqlalchemy.text("CREATE ROLE other LOGIN PASSWORD 'other-pw'"))
            db.execute(sqlalchemy.text("GRANT ALL ON SCHEMA public TO other"))
            db.commit()
        args[1] = f"ray.address={request.getfixturevalue('cluster')[0].address}"
        args[2] = "storage=" + postgres.replace(f"postgres:{PG_PASSWORD}@", "other:other-pw@")
    # It connects to the cluster: a process of its own, as a user's.
    out = run_cli("sweep", str(_spec(tmp_path, "bad")), *args, cwd=tmp_path, process=True)
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], out.stderr
    assert PG_PASSWORD not in out.stderr and "other-pw" not in out.stderr
    assert "bad" not in optuna.get_all_study_names(postgres)
    assert not (tmp_path / "optuna.db").exists() and not (tmp_path / "runs").exists()
    assert [p.name for p in store.iterdir()] == []


def test_a_checkpoint_store_the_tasks_cannot_write_is_one_line(tmp_path, postgres, cluster):
    """A store that passes this machine's check (root's access() says yes) but that no task
    can write in (sysfs): the node probe refuses it by name, before the study exists."""
    made = cluster[0]
    out = run_cli("sweep", str(_spec(tmp_path, "ro")), "launcher=ray",
                  f"ray.address={made.address}", f"storage={postgres}",
                  "checkpoint_store=/sys/kernel", *TINY, "tracking.enabled=false",
                  cwd=tmp_path, process=True)  # fmt: skip
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("tatd3: error: on Ray node "), out.stderr
    assert "checkpoint_store='/sys/kernel' cannot be written there" in lines[0]
    assert "ro" not in optuna.get_all_study_names(postgres)
    assert not (tmp_path / "runs").exists()


def test_a_compare_trains_a_population_a_task_on_both_nodes_and_reads_them_back(tmp_path, cluster):
    """``tatd3 compare ... launcher=ray``: its four runs as two populations, a task each,
    one on each node, in the compare's folder (which every node mounts: here, one disk); the
    table from them, and a rerun that reuses them all and trains nothing."""
    made, second, _, _ = cluster
    budget = " ".join([*TINY, "train.threads=1", "tracking.enabled=false"])
    args = ["compare", f"control={budget}", "arms.lr=agent.actor_lr=3e-3", "seeds=2",
            "launcher=ray", f"ray.address={made.address}", "out=cmp"]  # fmt: skip
    out = run_cli(*args, cwd=tmp_path, process=True, timeout=600)
    assert out.returncode == 0, out.stderr
    assert (
        "training 4 runs as 2 populations (2 + 2), a Ray task and 1 torch thread(s) each "
        f"(workers=auto: 2 CPU(s) on the Ray cluster at {made.address})" in out.stdout
    ), out.stdout
    where = tmp_path / "cmp" / "compare"
    nodes = {(where / f"pop{g}" / "ray_nodes.txt").read_text().split()[0] for g in (0, 1)}
    assert second.node_id in nodes and len(nodes) == 2, nodes
    runs = sorted(p.parent.name for p in where.glob("*/summary.json"))
    assert runs == ["control_s2000", "control_s2001", "lr_s2000", "lr_s2001"], runs
    table = (where / "compare.csv").read_text()
    assert table.startswith("arm,") and "lr" in table


def test_best_validate_on_ray_trains_its_population_as_a_task(tmp_path, cluster):
    """``tatd3 best validate=true launcher=ray``: the validation's population is a task on
    the cluster, in runs/sweeps/ here (shared by the nodes), and ranked here."""
    made = cluster[0]
    storage = f"sqlite:///{tmp_path / 'optuna.db'}"  # read here only: the tasks never open it
    sweep = run_cli("sweep", str(_spec(tmp_path, "v")), "workers=1", "n_trials=1", *TINY,
                    "train.total_steps=400", "tracking.enabled=false", f"storage={storage}",
                    cwd=tmp_path)  # fmt: skip
    assert sweep.returncode == 0, sweep.stderr
    out = run_cli("best", "study=v", f"storage={storage}", "top=1", "validate=true", "seeds=2",
                  f"out={tmp_path / 'b.yaml'}", "launcher=ray", f"ray.address={made.address}",
                  "tracking.enabled=false", cwd=tmp_path, process=True, timeout=600)  # fmt: skip
    assert out.returncode == 0, out.stderr
    (where,) = (tmp_path / "runs/sweeps/v").glob("validate-*")
    assert len(list(where.glob("trial_*/summary.json"))) == 2
    assert (where / "validation.csv").is_file()
    assert len((where / "ray_nodes.txt").read_text().splitlines()) == 1


@pytest.mark.parametrize("case", ["local tracking store", "unreachable address"])
def test_bad_ray_compare_input_is_one_line_and_makes_nothing(tmp_path, case):
    tracking = {"local tracking store": f"tracking.uri=sqlite:///{tmp_path / 'm.db'}",
                "unreachable address": "tracking.enabled=false"}[case]  # fmt: skip
    out = run_cli("compare", f"control={' '.join(TINY)} {tracking}", "arms.lr=agent.actor_lr=3e-3",
                  "seeds=2", "launcher=ray", "ray.address=127.0.0.1:9", "out=cmp",
                  cwd=tmp_path)  # fmt: skip
    needle = {
        "local tracking store": "is a local store, which the other nodes cannot reach",
        "unreachable address": "ray.address=127.0.0.1:9 (127.0.0.1:9) does not answer",
    }
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and needle[case] in lines[0], out.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_sigterm_cancels_the_tasks_and_queues_their_trials_again(tmp_path, postgres, cluster):
    """SIGTERM to a Ray sweep mid-trial: each task is cancelled (a KeyboardInterrupt in it),
    fails its trial and queues it again with its params, and the command exits 130 with no
    trial RUNNING. A task the interrupt does not reach (it does not always reach the
    training) is killed after a grace, and the command queues its trials again itself."""
    import signal
    import time

    from conftest import start_cli

    made = cluster[0]
    store = tmp_path / "store"
    store.mkdir()
    args = [str(_spec(tmp_path, "term")), "launcher=ray", f"ray.address={made.address}",
            "n_trials=2", f"storage={postgres}", f"checkpoint_store={store}", *TINY,
            "tracking.enabled=false", "train.total_steps=100000", "train.eval_every=300",
            "train.checkpoint_every=300"]  # fmt: skip
    proc = start_cli("sweep", *args, cwd=tmp_path, output=True)
    deadline = time.time() + 400
    while time.time() < deadline and proc.poll() is None:
        time.sleep(0.5)
        stored = list((store / "term").glob("trial_*/seed_*/latest.pt"))
        if len({p.parent.parent for p in stored}) == 2:  # both trials past a checkpoint
            break
    sent = time.time()
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, err
    print("killed after the grace" if "killed, and their trials" in err else "interrupted")
    trials = optuna.load_study(study_name="term", storage=postgres).trials
    assert sorted(t.state.name for t in trials) == ["FAIL", "FAIL", "WAITING", "WAITING"], (
        [(t.state.name, max(t.intermediate_values, default=None)) for t in trials],
        time.time() - sent,
    )
    for t in trials:
        if t.state.name == "FAIL":  # far from its 100,000 steps: interrupted, not finished
            assert max(t.intermediate_values) < 50000
            again = [w for w in trials if w.user_attrs.get("retry_of") == t.number]
            assert len(again) == 1 and again[0].system_attrs["fixed_params"] == t.params


def test_the_trials_of_a_cancelled_job_s_killed_tasks_are_queued_again(tmp_path):
    """What the sweep does after it killed tasks its cancel did not reach: their job's
    RUNNING trials FAIL and are queued again with their params; another job's (a sweep
    beside it on the same study) and finished ones are left alone."""
    from tatd3.sweep.ray_launcher import requeue_trials_of_job

    study = optuna.create_study(study_name="k", storage=f"sqlite:///{tmp_path / 'o.db'}")
    for job, finish in (("01", False), ("01", True), ("02", False)):
        trial = study.ask({"x": optuna.distributions.FloatDistribution(0, 1)})
        trial.set_user_attr("ray_job", job)
        if finish:
            study.tell(trial, 1.0)
    assert requeue_trials_of_job(study, "01", None) == [0]
    states = [t.state.name for t in study.get_trials()]
    assert states == ["FAIL", "COMPLETE", "RUNNING", "WAITING"], states
    again = study.get_trials()[3]
    assert again.user_attrs["retry_of"] == 0
    assert again.system_attrs["fixed_params"] == study.get_trials()[0].params


def test_a_lost_node_s_trial_goes_on_from_its_checkpoint_on_the_head(tmp_path, postgres, cluster):
    """The second node's processes SIGKILLed mid-trial (Ray's ``remove_node``, not graceful):
    its trial is failed, queued again, and continued on the head from its checkpoint in the
    store (the head cannot see the lost node's run dirs); the study ends with exact accounting
    and the continued trial's evaluations equal an uninterrupted run's."""
    import time

    made, second, _, runs = cluster
    points = [{"agent.actor_lr": 1e-3}, {"agent.actor_lr": 2e-3}]
    spec = _spec(tmp_path, "lost", enqueue=points)
    budget = [*TINY, "train.total_steps=1200", "train.eval_every=300",
              "train.checkpoint_every=300", "tracking.enabled=false"]  # fmt: skip
    whole = run_cli(
        "sweep",
        str(spec),
        "workers=1",
        "n_trials=2",
        *budget,
        f"storage=sqlite:///{tmp_path / 'whole.db'}",
        "out=whole",
        cwd=tmp_path,
    )
    assert whole.returncode == 0, whole.stderr
    reference = {
        t.params["agent.actor_lr"]: t
        for t in optuna.load_study(
            study_name="lost", storage=f"sqlite:///{tmp_path / 'whole.db'}"
        ).trials
    }
    store = tmp_path / "store"
    store.mkdir()
    from conftest import start_cli

    proc = start_cli("sweep", str(spec), "launcher=ray", f"ray.address={made.address}",
                     "n_trials=2", f"storage={postgres}", f"checkpoint_store={store}", *budget,
                     cwd=tmp_path, output=True)  # fmt: skip
    deadline, victim = time.time() + 400, None
    while victim is None and time.time() < deadline and proc.poll() is None:
        time.sleep(0.5)
        try:
            trials = optuna.load_study(study_name="lost", storage=postgres).trials
        except KeyError:  # not created yet
            continue
        for t in trials:
            seeds = t.user_attrs.get("seeds", [])
            stored = [store / "lost" / f"trial_{t.number:04d}" / f"seed_{s}" / "latest.pt"
                      for s in seeds]  # fmt: skip
            if (
                t.user_attrs.get("worker_node") == second.node_id
                and seeds
                and all(p.is_file() for p in stored)
                and t.state == optuna.trial.TrialState.RUNNING
            ):
                victim = t
    assert victim is not None, proc.communicate(timeout=5)
    made.remove_node(second, allow_graceful=False)
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err
    trials = optuna.load_study(study_name="lost", storage=postgres).trials
    states = sorted(t.state.name for t in trials)
    assert states == ["COMPLETE", "COMPLETE", "FAIL"], states
    retry = next(t for t in trials if t.user_attrs.get("retry_of") == victim.number)
    assert retry.state == optuna.trial.TrialState.COMPLETE
    assert retry.user_attrs["worker_node"] != second.node_id
    # From the store (the head never had the lost trial's run dir), at a checkpoint.
    assert not (runs / "head_runs" / "lost" / f"trial_{victim.number:04d}").exists()
    assert retry.user_attrs["continued_from"]["trial"] == victim.number
    assert retry.user_attrs["continued_from"]["step"] >= 300
    same = reference[retry.params["agent.actor_lr"]]
    assert retry.intermediate_values == same.intermediate_values
    assert retry.value == same.value

"""Faults in what reads and serves a study's stores: `tatd3 best`, `tatd3 ui`, the sweep's
storage check and the store conversion, each tested the way a user meets it."""

from __future__ import annotations

import optuna
import pytest
from conftest import refused, run_cli

optuna.logging.set_verbosity(optuna.logging.WARNING)


def _study_of(tmp_path, trials: list[tuple[str, float, int]]) -> str:
    """A real sqlite study whose trials are (state, value, last step reported), each with
    the params and overrides a sweep stores: a PRUNED trial's value is its last report, as
    Optuna stores it."""
    storage = f"sqlite:///{tmp_path / 'optuna.db'}"
    study = optuna.create_study(study_name="s", storage=storage, direction="maximize")
    dist = optuna.distributions.FloatDistribution(1e-5, 1e-2, log=True)
    for state, value, step in trials:
        trial = study.ask({"agent.actor_lr": dist})
        trial.set_user_attr("overrides", [f"agent.actor_lr={trial.params['agent.actor_lr']}"])
        trial.report(value, step)
        if state == "PRUNED":
            study.tell(trial, state=optuna.trial.TrialState.PRUNED)
        else:
            study.tell(trial, value)
    return storage


def test_best_ranks_complete_trials_only_and_shows_pruned_ones_with_their_rung(tmp_path):
    # Trial 1 was pruned at step 2000 on a report (50) above trial 0's finished value (10).
    storage = _study_of(tmp_path, [("COMPLETE", 10.0, 6000), ("PRUNED", 50.0, 2000)])
    out = tmp_path / "best.yaml"
    best = run_cli("best", "study=s", f"storage={storage}", f"out={out}", cwd=tmp_path)
    assert best.returncode == 0, best.stderr
    lines = best.stdout.splitlines()
    rows = [line.split() for line in lines[2:4]]
    assert rows[0][:3] == ["0", "10.00", "COMPLETE"], best.stdout
    assert rows[1][:5] == ["1", "-", "PRUNED", "at", "2000"], best.stdout
    assert "(50.00)" in lines[3], best.stdout
    assert "best trial 0 exported" in best.stdout, best.stdout
    assert "best_trial: '0'" in out.read_text()


def test_best_of_a_study_with_no_complete_trial_is_one_line_and_exports_nothing(tmp_path):
    storage = _study_of(tmp_path, [("PRUNED", 50.0, 2000), ("PRUNED", 20.0, 1000)])
    before = sorted(tmp_path.rglob("*"))
    for extra in ([], ["validate=true", "seeds=1"]):
        out = refused("best", "study=s", f"storage={storage}", *extra, cwd=tmp_path)
        assert out.returncode == 2 and out.stdout == "", (out.stdout, out.stderr)
        assert out.stderr.strip() == (
            "tatd3: error: study='s' has no COMPLETE trial to rank or export yet "
            "(2 pruned: a pruned trial's value is an early rung's)"
        ), out.stderr
    assert sorted(tmp_path.rglob("*")) == before  # no export, no validation dir


@pytest.mark.parametrize(
    "out, needle",
    [
        ("notes.txt/best.yaml", "out='notes.txt/best.yaml' cannot be written"),
        ("/proc/best.yaml", "out='/proc/best.yaml' cannot be written"),
        ("best.yml", "out='best.yml' is not a .yaml path"),
    ],
)
def test_best_out_that_cannot_be_written_is_one_line(tmp_path, out, needle):
    storage = _study_of(tmp_path, [("COMPLETE", 10.0, 6000)])
    (tmp_path / "notes.txt").write_text("mine")
    before = sorted(tmp_path.rglob("*"))
    bad = refused("best", "study=s", f"storage={storage}", f"out={out}", cwd=tmp_path)
    assert bad.returncode == 2, (bad.stdout, bad.stderr)
    lines = bad.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], bad.stderr
    assert sorted(tmp_path.rglob("*")) == before


def _deleted_experiment(d, name: str = "tatd3") -> str:
    """An MLflow store in ``d`` whose experiment ``name`` a user deleted."""
    from mlflow.tracking import MlflowClient

    uri = f"sqlite:///{d / 'mlflow.db'}"
    client = MlflowClient(tracking_uri=uri)
    client.delete_experiment(client.create_experiment(name))
    return uri


def _spec_with(d, dist: dict) -> str:
    import yaml

    key = "agent.batch_size" if dist["type"] == "int" else "agent.tau"
    spec = {"study": "st", "sampler": {"name": "random", "seed": 0}, "pruner": {"name": "none"},
            "params": {key: dist}}  # fmt: skip
    (d / "s.yaml").write_text(yaml.safe_dump(spec))
    return str(d / "s.yaml")


TINY_TRAIN = [
    "env=pendulum",
    "agent.hidden_sizes=[16,16]",
    "train.total_steps=300",
    "train.learning_starts=100",
    "train.eval_every=300",
    "train.eval_episodes=1",
    "train.workers=1",
]

# Each: what the user types (a function of the test's folder), and what the one line names.
# Found by walking every verb's keys (docs/faults.md); each must be one line, exit 2, with no
# store, study, run dir or MLflow run made.
REVIEW_CASES = {
    "best top=-1": (
        lambda d: ["best", "study=s", "top=-1"],
        "top=-1 is invalid; allowed: an integer >= 1",
    ),
    "best top=0": (lambda d: ["best", "study=s", "top=0"], "top=0 is invalid"),
    "tracking URI with one slash": (
        lambda d: ["train", *TINY_TRAIN, "tracking.enabled=true", "tracking.uri=sqlite:/x.db"],
        "tracking.uri='sqlite:/x.db' is malformed: sqlite: is not followed by '//'",
    ),
    "tracking URI with no slash and a password": (
        lambda d: [
            "train",
            *TINY_TRAIN,
            "tracking.enabled=true",
            "tracking.uri=postgresql:u:pw@127.0.0.1/x",
        ],
        "tracking.uri='postgresql:***@127.0.0.1/x' is malformed",
    ),  # fmt: skip
    "tracking URI of an http server with one slash": (
        lambda d: ["train", *TINY_TRAIN, "tracking.enabled=true", "tracking.uri=http:/127.0.0.1:1"],
        "http: is not followed by '//'",
    ),
    "sqlite tracking URI naming no file": (
        lambda d: ["train", *TINY_TRAIN, "tracking.enabled=true", "tracking.uri=sqlite:///"],
        "tracking.uri='sqlite:///' names no database file",
    ),
    "tracking URI that is a folder": (
        lambda d: ["train", *TINY_TRAIN, "tracking.enabled=true", "tracking.uri=mlruns"],
        "tracking.uri='mlruns' is a folder (MLflow's file store)",
    ),
    "spec int step 0": (
        lambda d: [
            "sweep",
            _spec_with(d, {"type": "int", "low": 16, "high": 64, "step": 0}),
            *TINY_TRAIN,
        ],
        "agent.batch_size: step=0 is invalid; allowed: an integer >= 1",
    ),  # fmt: skip
    "spec float step 0": (
        lambda d: [
            "sweep",
            _spec_with(d, {"type": "float", "low": 0.1, "high": 0.5, "step": 0}),
            *TINY_TRAIN,
        ],
        "agent.tau: step=0 is invalid; allowed: a number > 0",
    ),  # fmt: skip
    "sweep storage in a folder that does not exist, tracking on": (
        lambda d: [
            "sweep",
            _spec_with(d, {"type": "float", "low": 0.1, "high": 0.5}),
            *TINY_TRAIN,
            "storage=sqlite:///no_such_folder/optuna.db",
            "tracking.enabled=true",
            f"tracking.uri=sqlite:///{d / 'mlflow.db'}",
        ],
        "storage='sqlite:///no_such_folder/optuna.db' cannot be created",
    ),  # fmt: skip
    "train into a deleted experiment": (
        lambda d: [
            "train",
            *TINY_TRAIN,
            "tracking.enabled=true",
            f"tracking.uri={_deleted_experiment(d)}",
        ],
        "MLflow experiment 'tatd3' (id 1) in sqlite:///",
    ),  # fmt: skip
    "sweep into its study's deleted experiment": (
        lambda d: [
            "sweep",
            _spec_with(d, {"type": "float", "low": 0.1, "high": 0.5}),
            *TINY_TRAIN,
            "tracking.enabled=true",
            f"tracking.uri={_deleted_experiment(d, 'st')}",
        ],
        "is deleted; allowed: restore it",
    ),  # fmt: skip
    "evaluate seed=-1": (
        lambda d: ["evaluate", "run=nowhere", "seed=-1"],
        "seed=-1 is invalid; allowed: an integer >= 0",
    ),
    "ui timeout=0": (
        lambda d: ["ui", "timeout=0"],
        "timeout=0 is invalid",
    ),
    "ui experiment=''": (lambda d: ["ui", "experiment="], "experiment='' is invalid"),
    "report out= in /proc": (
        lambda d: ["report", "out=/proc/report"],
        "out='/proc/report' cannot be written",
    ),
    "report out= a file": (
        lambda d: (d / "notes.txt").write_text("mine") and ["report", "out=notes.txt"],
        "out='notes.txt' is a file",
    ),
    "resume train.progress= not a boolean": (
        lambda d: ["train", f"resume={d}", "train.progress=maybe"],
        "train.progress='maybe' is invalid",
    ),
}


@pytest.mark.parametrize("case", sorted(REVIEW_CASES))
def test_every_verb_refuses_these_in_one_line_with_exit_2_and_nothing_made(tmp_path, case):
    make_args, needle = REVIEW_CASES[case]
    args = make_args(tmp_path)
    if args[0] == "best":
        _study_of(tmp_path, [("COMPLETE", 10.0, 600), ("COMPLETE", 5.0, 600)])
    if args[0] == "train" and args[1].startswith("resume="):
        _population(tmp_path / "pop")
        args[1] = f"resume={tmp_path / 'pop'}"
    before = sorted(tmp_path.rglob("*"))
    out = refused(*args, cwd=tmp_path)
    assert out.returncode == 2, (out.stdout, out.stderr)
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("tatd3: error: "), out.stderr
    assert needle in lines[0], lines[0]
    assert ":pw@" not in out.stderr and "u:pw" not in out.stderr
    assert sorted(tmp_path.rglob("*")) == before  # no study, run dir, store, MLflow run


def _population(where) -> None:
    out = run_cli("train", *TINY_TRAIN, "train.seeds=[0,1]", "tracking=off",
                  f"hydra.run.dir={where}", cwd=where.parent)  # fmt: skip
    assert out.returncode == 0, out.stderr


@pytest.mark.slow
def test_a_population_resumes_with_its_progress_bar_off(tmp_path):
    """train.progress changes nothing a run computes: a resume may set it (it was refused)."""
    _population(tmp_path / "pop")
    out = run_cli("train", f"resume={tmp_path / 'pop'}", "train.progress=false",
                  "train.total_steps=400", cwd=tmp_path)  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert "400 steps" in out.stdout, out.stdout


@pytest.mark.slow
def test_a_deleted_experiment_is_not_deleted_by_the_store_conversion_and_a_typo_is_one_line(
    tmp_path,
):
    """The conversion moves a study's runs out of ``tatd3`` and leaves ``tatd3`` as it was
    (it deleted it once empty, and every later run on the store crashed); an Optuna storage
    with a typo is one line and no new file."""
    from mlflow.tracking import MlflowClient

    from tatd3.errors import UserError
    from tatd3.publish.layout import convert_study, objective_values

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = MlflowClient(tracking_uri=uri)
    exp = client.create_experiment("tatd3")
    parent = client.create_run(exp, run_name="sweep-s", tags={"role": "sweep", "study": "s"})
    client.create_run(exp, tags={"study": "s", "trial": "0",
                                 "mlflow.parentRunId": parent.info.run_id})  # fmt: skip
    done = convert_study(uri, "s", {0: 1.5})
    assert done["moved"] == 2 and done["emptied_experiments"] == ["tatd3"]
    assert client.get_experiment(exp).lifecycle_stage == "active"
    train = run_cli("train", *TINY_TRAIN, "tracking.enabled=true", f"tracking.uri={uri}",
                    cwd=tmp_path)  # fmt: skip
    assert train.returncode == 0, train.stderr
    assert len(client.search_runs([exp])) == 1  # the new run, in tatd3
    typo = f"sqlite:///{tmp_path / 'optuan.db'}"
    with pytest.raises(UserError, match="does not exist"):
        objective_values(typo, "s")
    assert not (tmp_path / "optuan.db").exists()


def test_processes_that_open_a_new_sqlite_store_at_once_all_get_it(tmp_path):
    """Two populations of one command (or two commands started together) on a store not made
    yet: MLflow's first call makes its tables, and two at once failed in its migration (seen
    starting two `tatd3 train` populations in the same second)."""
    import subprocess
    import sys

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    code = (
        "import sys; from tatd3.tracking_store import get_or_create_experiment, mlflow_client; "
        "get_or_create_experiment(mlflow_client(sys.argv[1]), sys.argv[1], sys.argv[2])"
    )
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", code, uri, f"e{i}"], stderr=subprocess.PIPE, text=True
        )  # fmt: skip
        for i in range(4)
    ]
    errors = [p.communicate(timeout=120)[1] for p in procs]
    assert [p.returncode for p in procs] == [0] * 4, errors
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mlflow.db"]  # nothing beside it

"""`tatd3` as a user runs it: smoke runs, multirun, kill and resume, evaluate, bad input."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import pytest
from conftest import FAST, REPO, refused, run_cli, start_cli

pytestmark = pytest.mark.filterwarnings("ignore")


def test_help_lists_verbs(tmp_path):
    out = run_cli("--help", cwd=tmp_path)
    assert out.returncode == 0
    for verb in ("train", "evaluate", "sweep", "best", "report", "bench"):
        assert verb in out.stdout
    train_help = run_cli("train", "--help", cwd=tmp_path)
    assert train_help.returncode == 0 and "agent:" in train_help.stdout


def test_pendulum_smoke_then_evaluate(tmp_path):
    run_dir = tmp_path / "run"
    out = run_cli("train", *FAST, f"hydra.run.dir={run_dir}", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert (run_dir / ".hydra" / "config.yaml").is_file()
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["total_steps"] == 600
    ev = run_cli("evaluate", f"run={run_dir}", "episodes=3", "seed=1", cwd=tmp_path)
    assert ev.returncode == 0, ev.stderr
    result = json.loads((run_dir / "checkpoints" / "eval.json").read_text())
    assert result["episodes"] == 3 and result["solved"] is False
    for key in ("mean", "std", "min", "max"):
        assert isinstance(result[key], float)
    assert "not solved" in ev.stdout


def test_bipedal_walker_few_hundred_steps(tmp_path):
    run_dir = tmp_path / "walker"
    out = run_cli(
        "train",
        *FAST,
        "env=bipedal_walker",
        "train.total_steps=400",
        "train.eval_every=400",
        "train.eval_episodes=1",
        f"hydra.run.dir={run_dir}",
        cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["env_id"] == "BipedalWalker-v3" and summary["total_steps"] == 400


def test_multirun_runs_every_combination(tmp_path):
    out = run_cli(
        "train",
        "-m",
        *FAST,
        "train.total_steps=200",
        "train.eval_every=200",
        "train.eval_episodes=1",
        "train.seed=1,2",
        "agent.n_actors=1,2",
        f"hydra.sweep.dir={tmp_path / 'multi'}",
        cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr
    summaries = [json.loads(p.read_text()) for p in (tmp_path / "multi").glob("*/summary.json")]
    assert sorted((s["seed"], s["n_actors"]) for s in summaries) == [(1, 1), (1, 2), (2, 1), (2, 2)]


@pytest.mark.slow
def test_killed_run_resumes_to_the_uninterrupted_result(tmp_path):
    args = [*FAST, "train.total_steps=1400", "train.eval_every=700"]
    full = run_cli("train", *args, f"hydra.run.dir={tmp_path / 'full'}", cwd=tmp_path)
    assert full.returncode == 0, full.stderr
    run_dir = tmp_path / "killed"
    proc = start_cli("train", *args, f"hydra.run.dir={run_dir}", cwd=tmp_path)
    latest = run_dir / "checkpoints" / "latest.pt"
    deadline = time.time() + 120
    while not latest.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert latest.exists() and not (run_dir / "summary.json").exists()
    out = run_cli("train", f"resume={run_dir}", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    a = json.loads((tmp_path / "full" / "summary.json").read_text())
    b = json.loads((run_dir / "summary.json").read_text())
    for key in ("total_steps", "episodes", "final_eval_mean", "best_eval_mean", "evals"):
        assert a[key] == b[key], key


BAD_INPUTS = [
    (["env.id=NoSuchEnv-v9"], "NoSuchEnv-v9"),
    (["env.id=CartPole-v1"], "Discrete"),
    (["agent.batch_size=0"], "agent.batch_size=0"),
    (["agent.batch_size=-5"], "agent.batch_size=-5"),
    (["agent.actor_lr=0"], "agent.actor_lr=0"),
    (["agent.critic_lr=-0.001"], "agent.critic_lr=-0.001"),
    (["agent.actor_lr=fast"], "agent.actor_lr"),
    (["agent.batchsize=64"], "agent.batchsize"),
    (["agent.actor_q=max"], "min or q1"),
    (["-m", "agent.batch_size=64,0"], "agent.batch_size=0"),
]


@pytest.mark.parametrize("overrides,needle", BAD_INPUTS)
def test_bad_train_input_is_one_line_and_leaves_nothing(tmp_path, overrides, needle):
    out = refused("train", *FAST, *overrides, cwd=tmp_path)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], out.stderr
    assert "Traceback" not in out.stderr
    assert list(tmp_path.iterdir()) == []  # no run directory, no half-written files


def test_misspelt_key_says_which_key_it_meant(tmp_path):
    # The whole console script, once: the tests below call its main() in-process.
    out = run_cli("train", "agent.batchsize=64", cwd=tmp_path, process=True)
    assert out.returncode == 2 and out.stdout == ""
    assert out.stderr.strip() == (
        "tatd3: error: unknown config key 'agent.batchsize'; did you mean agent.batch_size? "
        "(tatd3 train --help lists all)"
    )
    assert list(tmp_path.iterdir()) == []


MISSPELT = [
    (["train", "agent.batchsize=64"], "did you mean agent.batch_size?"),
    (["train", "+agent.batchsize=64"], "did you mean agent.batch_size?"),
    (["train", "train.batch_size=64"], "did you mean agent.batch_size?"),  # wrong section
    (["train", "agnt.batch_size=64"], "did you mean agent?"),
    (["train", "agent.zzz=1"], "allowed: agent.n_actors, agent.actor_lr"),  # nothing near
    (["sweep", "sweeps/future_work.yaml", "n_trial=3"], "did you mean n_trials=?"),
    (["best", "studi=x"], "did you mean study=?"),
    (["bench", "populaton=1"], "did you mean population=?"),
    (["sweep", "sweeps/future_wrk.yaml"], "did you mean sweeps/future_work.yaml?"),
    (["sweep", "sweeps/nope.yaml"], "specs in sweeps/: full.yaml, future_work.yaml, "),
]


@pytest.mark.parametrize("args,needle", MISSPELT, ids=[" ".join(a) for a, _ in MISSPELT])
def test_misspellings_get_an_answer_in_one_line_and_nothing_made(tmp_path, args, needle):
    import shutil

    shutil.copytree(REPO / "sweeps", tmp_path / "sweeps")  # a spec path is as a user types it
    out = refused(*args, cwd=tmp_path)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], out.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sweeps"]


def test_resume_without_checkpoint(tmp_path):
    (tmp_path / "empty").mkdir()
    out = refused("train", f"resume={tmp_path / 'empty'}", cwd=tmp_path)
    assert out.returncode == 2 and "no checkpoint" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1
    assert list((tmp_path / "empty").iterdir()) == []


def test_evaluate_corrupt_checkpoint(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x80\x02garbage")
    out = refused("evaluate", f"checkpoint={bad}", cwd=tmp_path)
    assert out.returncode == 2 and "corrupt" in out.stderr and "Traceback" not in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "eval.json").exists()


def test_evaluate_bad_arguments(tmp_path):
    out = refused("evaluate", "episodes=ten", "checkpoint=x.pt", cwd=tmp_path)
    assert out.returncode == 2 and "episodes='ten'" in out.stderr
    out = refused("evaluate", "episode=10", cwd=tmp_path)
    assert out.returncode == 2 and "episodes=" in out.stderr
    out = refused("evaluate", "checkpoint=missing.pt", cwd=tmp_path)
    assert out.returncode == 2
    assert out.stderr.splitlines() == ["tatd3: error: checkpoint='missing.pt' does not exist"]


SPEC = str(REPO / "sweeps" / "future_work.yaml")


@pytest.mark.parametrize("args", [["train", "bad_key=1"], ["train", "agent.batch_size=-1"],
                                  ["evaluate", "checkpoint=missing.pt"],
                                  ["sweep", SPEC, "n_trials=0"],
                                  ["sweep", SPEC, "agent.batch_size=-1"],
                                  ["sweep", SPEC, "checkpoint_store=no_such_dir"],
                                  ["sweep", SPEC, "checkpoint_store=mlflow",
                                   "tracking.enabled=false"],
                                  ["best", "study=t", "seeds=0"],
                                  ["best", "study=t", "chunk=2"],
                                  ["best", "study=nope"]])  # fmt: skip
def test_bad_input_is_answered_before_torch_loads(tmp_path, args):
    code = f"import sys; from tatd3.cli import main; print(main({args!r}), 'torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path)
    assert out.stdout.split() == ["2", "False"], out.stdout + out.stderr
    assert list(tmp_path.iterdir()) == []  # nothing written: no optuna.db, no runs/


EXPERIMENTS = sorted(p.stem for p in (REPO / "conf" / "experiment").glob("*.yaml"))


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_every_experiment_file_composes(name):
    from tatd3.command import load_config
    from tatd3.config import register_configs

    register_configs()
    config = load_config([f"+experiment={name}"])
    assert config.tags.get("group") == name
    assert config.env.id.startswith("BipedalWalker")


def test_paper_normal_keeps_td3_defaults_and_the_450k_winner_has_its_own_file():
    """+experiment=paper_normal (make train) is TD3's defaults on the paper's protocol, as
    paper_normal_untuned is: no tuned config has beaten them at 300 episodes (issue 49
    item 3). The future-work validation's rank 1 keeps a file named for the budget it won
    at, paper_normal_450k, on the same env settings and protocol."""
    import pandas as pd

    from tatd3.command import load_config
    from tatd3.config import AgentConfig, register_configs

    register_configs()
    table = pd.read_csv(REPO / "experiments/results/future_work/validation.csv")
    winner = table[table["rank"] == 1].iloc[0]
    default, untuned, won_450k = (
        load_config([f"+experiment={n}"])
        for n in ("paper_normal", "paper_normal_untuned", "paper_normal_450k")
    )
    for key in ("actor_lr", "critic_lr", "batch_size", "exploration_noise"):
        assert getattr(default.agent, key) == getattr(AgentConfig(), key)
        assert getattr(untuned.agent, key) == getattr(AgentConfig(), key)
        assert getattr(won_450k.agent, key) == pytest.approx(
            float(winner[f"agent.{key}"]), rel=1e-12
        )
    assert default.env == untuned.env == won_450k.env
    assert default.train == untuned.train == won_450k.train
    recipe = (REPO / "Makefile").read_text().split("\ntrain: $(STAMP)\n")[1].splitlines()[0]
    assert "tatd3 train +experiment=paper_normal " in recipe  # make train runs it


@pytest.mark.parametrize(
    ("omp", "share", "expected"),
    [(None, 1, 8), (None, 2, 4), (None, 16, 1), ("1", 1, 1), ("3", 2, 3), ("2", 1, 2), ("x", 1, 8)],
)
def test_default_threads_take_a_share_of_the_cores_capped_by_omp(monkeypatch, omp, share, expected):
    import os

    from tatd3.process import default_threads

    monkeypatch.setattr(os, "cpu_count", lambda: 8)
    if omp is None:
        monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    else:
        monkeypatch.setenv("OMP_NUM_THREADS", omp)
    assert default_threads(share) == expected


def test_library_notices_reach_the_console_as_one_line_each(capsys):
    """The library emits (tatd3.notices); the console shows status lines on stdout and the
    rest on stderr, each its message alone, with no logger's prefix."""
    from tatd3 import notices

    notices.status("tatd3: step 10 of 20")
    notices.warn("tatd3: MLflow reachable again; queued metrics sent")
    out, err = capsys.readouterr()
    assert out == "tatd3: step 10 of 20\n"
    assert err == "tatd3: MLflow reachable again; queued metrics sent\n"

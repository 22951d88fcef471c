"""tatd3 compare: its statistics against scipy and by hand, and on Pendulum its plan, run
reuse, added arms, a killed compare's resume and its refusals."""

from __future__ import annotations

import json
import re
import signal

import numpy as np
import pandas as pd
import psutil
import pytest
from conftest import FAST, refused, run_cli, start_cli, wait_for_file
from scipy import stats

from tatd3 import compare_stats as cs

# Each run: 600 steps of Pendulum with small networks, measured by its last evaluations.
# One population in the test's process (its output captured), as on a 1-core machine.
BUDGET = [*FAST, "agent.hidden_sizes=[16,16]", "workers=1"]


# --------------------------------------------------------------------------- statistics
def test_the_sequential_rule_by_hand():
    """Bonferroni: each of 6 planned looks at 1 - 0.05/6. Efficacy where the interval excludes
    0; futility where the difference seen lies within the interval's half-width scaled to
    max_seeds; at max_seeds, stop."""
    assert cs.look_level(6) == pytest.approx(1 - 0.05 / 6)
    level = cs.look_level(6)
    clear, control = [10.0, 11.0, 12.0, 10.5, 11.5], [0.0, 1.0, 2.0, 0.5, 1.5]
    assert cs.sequential_decision(clear, control, level, 30)[0] == "better"
    assert cs.sequential_decision(control, clear, level, 30)[0] == "worse"
    assert cs.sequential_decision(control, clear, level, 30, maximize=False)[0] == "better"
    rng = np.random.default_rng(0)
    a, c = rng.normal(0, 10, 5), rng.normal(0, 10, 5)
    why, low, high = cs.sequential_decision(a, c, level, 30)
    diff, half = a.mean() - c.mean(), (high - low) / 2
    assert low < 0 < high  # a null difference, not told apart
    assert why == ("futility" if abs(diff) <= half * np.sqrt(5 / 30) else None)
    assert cs.sequential_decision(a, c, level, 5)[0] == "max_seeds"
    shifted = a + 8  # seen +8 or so, the interval too wide now but not by 30 seeds
    why, low, high = cs.sequential_decision(shifted, c, level, 30)
    assert low < 0 and why is None  # a block more


def test_iqm_is_the_mean_of_the_middle_half():
    values = [10.0, -3.0, 7.0, 1.0, 100.0, 4.0, 2.0, -50.0]  # sorted: -50 -3 1 2 4 7 10 100
    assert cs.iqm(values) == pytest.approx((1 + 2 + 4 + 7) / 4)


def test_probability_of_improvement_counts_pairs_and_is_mann_whitney_u_over_nm():
    arm, control = [3.0, 1.0, 2.0], [2.0, 0.0]
    # Pairs (x, y): 3>2, 3>0, 1<2, 1>0, 2=2 (half), 2>0: 4.5 of 6.
    assert cs.probability_of_improvement(arm, control) == pytest.approx(4.5 / 6)
    rng = np.random.default_rng(3)
    a, c = rng.normal(1, 1, 9), rng.normal(0, 1, 7)
    u = stats.mannwhitneyu(a, c).statistic
    assert cs.probability_of_improvement(a, c) == pytest.approx(u / (9 * 7))


def test_fisher_is_scipys_and_the_hypergeometric_sum_by_hand():
    # 8 of 10 against 4 of 10: two-sided, the tables as likely as this one or less.
    p = cs.fisher(8, 10, 4, 10)
    assert p == pytest.approx(stats.fisher_exact([[8, 2], [4, 6]]).pvalue)
    law = stats.hypergeom(20, 12, 10)  # 20 seeds, 12 successes, 10 in the arm
    observed = law.pmf(8)
    by_hand = sum(law.pmf(k) for k in range(0, 11) if law.pmf(k) <= observed * (1 + 1e-7))
    assert p == pytest.approx(by_hand)


def test_bootstrap_interval_is_scipys_stratified_percentile_interval():
    rng = np.random.default_rng(0)
    arm, control = rng.normal(50, 40, 10), rng.normal(0, 40, 10)
    low, high = cs.bootstrap_diff(arm, control, reps=20_000)
    ref = stats.bootstrap(
        (arm, control), lambda a, c, axis: a.mean(axis) - c.mean(axis), n_resamples=20_000,
        method="percentile", vectorized=True, random_state=1,
    ).confidence_interval  # fmt: skip
    width = ref.high - ref.low
    assert abs(low - ref.low) < 0.03 * width and abs(high - ref.high) < 0.03 * width
    assert low < arm.mean() - control.mean() < high


def test_paired_interval_only_where_the_seeds_values_correlate():
    base = np.array([0.0, 10.0, 20.0, 30.0, 40.0])
    arm = base + np.array([5.0, 6.0, 4.0, 5.5, 4.5])
    r, low, high, p = cs.paired_t(arm, base)
    ref = stats.ttest_rel(arm, base)
    assert r > 0.99 and p == pytest.approx(ref.pvalue)
    assert (low, high) == pytest.approx(tuple(ref.confidence_interval(0.95)))
    assert cs.paired_t(arm, base[::-1]) is None  # r < 0: the pairing gains nothing


# --------------------------------------------------------------------------- the command
def _compare(tmp_path, *args: str):
    return run_cli("compare", *BUDGET, *args, cwd=tmp_path)  # args last: theirs win


def _table(tmp_path, name: str = "compare") -> pd.DataFrame:
    return pd.read_csv(tmp_path / "runs" / "compare" / name / "compare.csv")


@pytest.mark.slow
def test_an_added_arm_trains_only_itself_and_a_finished_control_serves_another_compare(tmp_path):
    first = _compare(tmp_path, "arms.fast=agent.actor_lr=0.003", "control=agent.actor_lr=0.001",
                     "seeds=2")  # fmt: skip
    assert first.returncode == 0, first.stderr
    assert "(0 reused, 0 done, 4 to train)" in first.stdout
    where = tmp_path / "runs" / "compare" / "compare"
    plan = json.loads((where / "compare_plan.json").read_text())
    assert plan["seeds"] == [2000, 2001] and [r["dir"] for r in plan["runs"]] == [
        "fast_s2000", "fast_s2001", "control_s2000", "control_s2001"]  # fmt: skip
    stamps = {d.name: (d / "summary.json").stat().st_mtime_ns for d in where.glob("*_s*")}
    # The same compare with one more arm: only that arm trains; the table holds every arm.
    again = _compare(tmp_path, "arms.slow=agent.actor_lr=0.0003",
                     "control=agent.actor_lr=0.001", "seeds=2")  # fmt: skip
    assert again.returncode == 0, again.stderr
    assert "(0 reused, 4 done, 2 to train)" in again.stdout
    assert {d.name: (d / "summary.json").stat().st_mtime_ns for d in where.glob("*_s*")
            if d.name in stamps} == stamps  # fmt: skip
    table = _table(tmp_path)
    assert table["arm"].tolist() == ["fast", "slow", "control"]
    assert (table["seeds"] == 2).all()
    for _, row in table.iterrows():  # every seed's value, and the summary statistics of them
        values = [float(v.split(":")[1]) for v in row["values"].split()]
        assert [int(v.split(":")[0]) for v in row["values"].split()] == [2000, 2001]
        assert row["mean"] == pytest.approx(np.mean(values), abs=0.06)
    control = _table(tmp_path).set_index("arm")
    assert control.loc["fast", "diff"] == pytest.approx(
        control.loc["fast", "mean"] - control.loc["control", "mean"]
    )
    assert "beat the control" in (where / "compare.md").read_text()
    # Another compare whose control is the same config on the same seeds trains no control.
    # Tracked: its runs and its own summary run go to the MLflow experiment compare-other.
    other = _compare(tmp_path, "arms.mid=agent.actor_lr=0.002", "control=agent.actor_lr=0.001",
                     "seeds=2", "name=other", "tracking.enabled=true",
                     "tracking.uri=sqlite:///mlflow.db", "threshold=-1400")  # fmt: skip
    assert other.returncode == 0, other.stderr
    assert "(2 reused, 0 done, 2 to train)" in other.stdout
    # Success against threshold=-1400 (the measure is a return: at or above it), and Fisher's
    # exact test on those counts.
    rows = _table(tmp_path, "other").set_index("arm")
    counts = {}
    for arm, row in rows.iterrows():
        values = [float(v.split(":")[1]) for v in row["values"].split()]
        counts[arm] = sum(v >= -1400 for v in values)
        assert row["success"] == f"{counts[arm]}/2"
    expected = stats.fisher_exact([[counts["mid"], 2 - counts["mid"]],
                                   [counts["control"], 2 - counts["control"]]]).pvalue  # fmt: skip
    assert rows.loc["mid", "fisher_p"] == pytest.approx(expected)
    reused = json.loads((tmp_path / "runs/compare/other/compare_plan.json").read_text())["runs"]
    assert [r["reused"] is not None for r in reused] == [False, False, True, True]
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}")
    exp = client.get_experiment_by_name("compare-other")
    runs = {r.info.run_name: r for r in client.search_runs([exp.experiment_id])}
    summary = runs.pop("compare-other")
    assert summary.info.status == "FINISHED" and "beat the control" in summary.data.tags["verdict"]
    assert {"mid/mean", "mid/diff", "control/mean"} <= summary.data.metrics.keys()
    artifacts = {a.path for a in client.list_artifacts(summary.info.run_id)}
    assert {"compare.csv", "compare.md", "compare_plan.json"} <= artifacts
    assert len(runs) == 2 and {r.info.status for r in runs.values()} == {"FINISHED"}
    # A compare goes on as it was planned: arms and seeds join, nothing planned changes.
    control = "control=agent.actor_lr=0.001"
    for args, message in (
        (["arms.fast=agent.actor_lr=0.005", control, "seeds=2"], "arms.fast was planned as"),
        (["arms.fast=agent.actor_lr=0.003", control, "seeds=2", "first_seed=7"],
         "planned seeds 2000-2001"),
        (["arms.fast=agent.actor_lr=0.003", "control=agent.actor_lr=0.002", "seeds=2"],
         "another control"),
        (["arms.fast=agent.actor_lr=0.003", control, "seeds=2", "agent.tau=0.01"],
         "another control or overrides"),
    ):  # fmt: skip
        done = refused("compare", *args, *BUDGET, cwd=tmp_path)
        assert done.returncode == 2 and message in done.stderr, done.stderr
        assert done.stderr.strip().count("\n") == 0
    # What only keeps or shows a run (its threads, its store, its logging) may differ.
    kept = _compare(tmp_path, "arms.fast=agent.actor_lr=0.003", control, "seeds=2",
                    "train.threads=2", "train.log_every=7",
                    "tracking.uri=sqlite:///other.db")  # fmt: skip
    assert kept.returncode == 0, kept.stderr
    assert "0 to train" in kept.stdout, kept.stdout


@pytest.mark.slow
def test_a_killed_compare_goes_on_from_its_checkpoints_to_the_same_table(tmp_path):
    """workers=2: the four runs train as two populations of two, a process each, and the
    first line says so. The compare SIGKILLed: its populations notice, stop at a checkpoint
    of their own and end; the rerun (workers=1 now) goes on with the same two populations
    from there, to the table and the episode returns of a compare that was never stopped
    (in this process as one population of four: a member trains as it would in any split,
    test_train_split's check)."""
    longer = ["train.total_steps=1000", "train.eval_every=500", "train.checkpoint_every=250"]
    arms = ["arms.fast=agent.actor_lr=0.003", "control=agent.actor_lr=0.001", "seeds=2"]
    split = [*BUDGET[:-1], *longer, "workers=2"]
    # Each in its own folder: one would reuse the other's finished runs.
    (tmp_path / "whole").mkdir(), (tmp_path / "cut").mkdir()
    whole = run_cli("compare", *arms, *split[:-1], "workers=1", cwd=tmp_path / "whole")
    assert whole.returncode == 0, whole.stderr
    proc = start_cli("compare", *arms, *split, cwd=tmp_path / "cut", output=True)
    where = tmp_path / "cut" / "runs" / "compare" / "compare"
    for d in ("fast_s2000", "fast_s2001", "control_s2000", "control_s2001"):
        wait_for_file(where / d / "checkpoints" / "latest.pt")
    kids = psutil.Process(proc.pid).children(recursive=True)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    _, alive = psutil.wait_procs(kids, timeout=90)  # each population ends on its own
    assert not alive, alive
    said, _ = proc.communicate(timeout=30)
    assert ("training 4 runs as 2 populations (2 + 2), a process and 1 torch thread(s) each "
            "(workers=2: ") in said, said  # fmt: skip
    groups = json.loads((where / "workers.json").read_text())
    assert [len(runs) for _, runs in groups] == [2, 2]
    assert not (where / "compare.csv").exists()
    resumed = run_cli("compare", *arms, *split[:-1], "workers=1", cwd=tmp_path / "cut",
                      process=True)  # fmt: skip
    assert resumed.returncode == 0, resumed.stderr
    assert "4 to train" in resumed.stdout  # none had finished: each goes on from its file
    assert "2 population(s) in progress go on" in resumed.stdout + resumed.stderr
    first = re.search(r"step (\d+)/1000", resumed.stdout + resumed.stderr)
    assert first and int(first.group(1)) > 250, resumed.stderr  # not a fresh start
    cut, full = _table(tmp_path / "cut"), _table(tmp_path / "whole")
    assert cut["values"].tolist() == full["values"].tolist()
    for d in ("fast_s2000", "fast_s2001", "control_s2000", "control_s2001"):
        ours = json.loads((where / d / "summary.json").read_text())
        theirs = json.loads(
            (tmp_path / "whole/runs/compare/compare" / d / "summary.json").read_text()
        )
        assert ours["episode_returns"] == theirs["episode_returns"]


@pytest.mark.parametrize(
    "args, message",
    [
        (["arms.a=agent.no_such_key=1", "control=paper_normal_untuned", "seeds=3"],
         "arms.a does not make a run"),
        (["arms.a=agent.actor_lr=0.001", "control=no_such_experiment", "seeds=3"],
         "control='no_such_experiment' is not an experiment"),
        (["arms.a=agent.actor_lr=0.001", "control=agent.actor_lr=0.002", "seeds=1"],
         "seeds=1 is invalid"),
        (["arms.a=agent.actor_lr=0.001", "seeds=3"], "compare needs control="),
        (["control=agent.actor_lr=0.002", "seeds=3"], "compare needs at least one arms."),
        (["arms.a=agent.actor_lr=0.001", "control=agent.actor_lr=0.002", "seeds=3",
          "measure=train_mean_at_episode"], "needs train.max_episodes"),
        (["arms.a=agent.actor_lr=0.001", "control=agent.actor_lr=0.002", "seeds=3",
          "threshold=high"], "threshold='high' is invalid"),
        (["arms.a=agent.actor_lr=0.001", "control=agent.actor_lr=0.002", "seeds=3",
          "measure=median"], "measure='median' is invalid"),
        (["arms.a b=agent.actor_lr=0.001", "control=agent.actor_lr=0.002", "seeds=3"],
         "arms.a b= is invalid"),
        (["arms.a=agent.actor_lr=0.001", "control=agent.actor_lr=0.002", "seedz=3"],
         "did you mean seeds="),
        (["arms.a=agent.actor_lr=0.001", "control=agent.actor_lr=0.002", "seeds=3",
          "measure=eval_auc", "threshold=-200"], "threshold=-200 needs a measure that a seed"),
        (["arms.a=agent.actor_lr=0.001", "control=agent.actor_lr=0.002", "seeds=auto"],
         "seeds=auto needs max_seeds=<an integer >= 2> (no max_seeds= given)"),
        (["arms.a=agent.actor_lr=0.001", "control=agent.actor_lr=0.002", "seeds=auto",
          "max_seeds=10", "block=11"], "block=11 is invalid; allowed: 2 to max_seeds=10"),
        (["arms.a=agent.actor_lr=0.001", "control=agent.actor_lr=0.002", "seeds=3",
          "max_seeds=10"], "max_seeds=10 needs seeds=auto"),
    ],
)  # fmt: skip
def test_bad_compare_is_one_line_and_makes_nothing(tmp_path, args, message):
    done = refused("compare", *args, *BUDGET, cwd=tmp_path)
    assert done.returncode == 2, done.stderr
    assert message in done.stderr and done.stderr.strip().count("\n") == 0, done.stderr
    assert list(tmp_path.iterdir()) == []


def test_plan_only_writes_the_plan_and_trains_nothing(tmp_path):
    args = ["arms.a=agent.actor_lr=0.003", "control=agent.actor_lr=0.001", "seeds=2"]
    done = refused("compare", *BUDGET, *args, "plan_only=true", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert "(0 reused, 0 done, 4 to train)" in done.stdout
    assert "to train: a_s2000, a_s2001, control_s2000, control_s2001" in done.stdout
    where = tmp_path / "runs" / "compare" / "compare"
    assert sorted(p.name for p in where.iterdir()) == ["compare_plan.json"]
    plan = json.loads((where / "compare_plan.json").read_text())
    # The arm is a change to the control: the control's overrides, then its own.
    assert plan["arms"]["a"] == ["agent.actor_lr=0.001", "agent.actor_lr=0.003"]
    # Its threshold is planned too: another one later is refused (a new name= reuses the runs).
    again = refused("compare", *BUDGET, *args, "plan_only=true", "threshold=-300", cwd=tmp_path)
    assert again.returncode == 2 and "was planned with no threshold" in again.stderr
    assert "a new name=" in again.stderr and len(again.stderr.strip().splitlines()) == 1
    assert json.loads((where / "compare_plan.json").read_text()) == plan


def test_runs_on_every_core_split_a_population_a_core(tmp_path, monkeypatch):
    """``workers=auto`` where the runs ask for ``train.threads=0`` (every core): one thread
    a population, so C cores split them into C populations (it divided by zero)."""
    from tatd3 import compare_train
    from tatd3.config import register_configs

    register_configs()
    monkeypatch.setattr(compare_train.os, "sched_getaffinity", lambda pid: {0, 1})
    runs = [{"overrides": ["env=pendulum", f"train.seed={s}", "train.threads=0"]}
            for s in range(4)]  # fmt: skip
    groups = compare_train._groups({"runs": runs}, tmp_path, [0, 1, 2, 3], None, None)
    assert [idx for _, idx in groups] == [[0, 2], [1, 3]]
    assert json.loads((tmp_path / compare_train.SPLIT).read_text()) == [list(g) for g in groups]


def test_runs_that_cannot_share_a_population_train_as_one_per_shared_value(tmp_path):
    """Arms that differ in train.utd (one value a population) split into a population each,
    in a folder named by the shared values; one left alone goes on in its folder when a
    population is in progress there (a compare stopped after the other had finished)."""
    from tatd3 import compare_train
    from tatd3.config import register_configs

    register_configs()
    runs = [{"overrides": ["env=pendulum", f"train.seed={s}", f"train.utd={u}"]}
            for u in (1, 2) for s in (0, 1)]  # fmt: skip
    parts = compare_train._shape_parts({"runs": runs}, tmp_path, [0, 1, 2, 3])
    assert [idx for _, idx in parts] == [[0, 1], [2, 3]]
    assert all(d.parent == tmp_path and d.name.startswith("shape-") for d, _ in parts)
    assert compare_train._shape_parts({"runs": runs}, tmp_path, [0, 1]) == [(tmp_path, [0, 1])]
    left = parts[1][0]
    left.mkdir()
    members = [{"dir": d, "state": "running"} for d in ("a", "b")]
    (left / "population.json").write_text(json.dumps({"step": 300, "members": members}))
    assert compare_train._shape_parts({"runs": runs}, tmp_path, [2, 3]) == [(left, [2, 3])]


@pytest.mark.slow
def test_sequential_compare_stops_a_clear_arm_at_its_first_look_and_a_null_arm_for_futility(
    tmp_path,
):
    """seeds=auto: every seed planned before the first look; six updates a step (a change
    that clearly helps on this budget) beat one at the first look, and the second block
    never trains; each arm's seeds train as a population of their own. The control's own
    config as an arm (a null arm) stops for futility at its first look, every run reused
    from the first compare."""
    budget = ["env=pendulum", "agent.hidden_sizes=[32,32]", "agent.batch_size=32",
              "train.total_steps=1000", "train.learning_starts=100", "train.eval_every=500",
              "train.eval_episodes=2", "tracking.enabled=false",
              "tracking.video=false"]  # fmt: skip
    rule = ["seeds=auto", "max_seeds=6", "block=3", "measure=final", "workers=1"]
    done = run_cli("compare", "arms.utd=train.utd=6", "control=train.utd=1", *rule, *budget,
                   cwd=tmp_path)  # fmt: skip
    assert done.returncode == 0, done.stderr
    where = tmp_path / "runs" / "compare" / "compare"
    plan = json.loads((where / "compare_plan.json").read_text())
    assert plan["seeds"] == list(range(2000, 2006))
    assert plan["sequential"]["bound"] == "Bonferroni across 2 planned looks"
    assert [look["arms"]["utd"]["stop"] for look in plan["looks"]] == ["better"]
    trained = sorted(p.name for p in where.iterdir() if (p / "summary.json").is_file())
    assert trained == [f"{arm}_s{s}" for arm in ("control", "utd") for s in (2000, 2001, 2002)]
    # train.utd is one value a population: each arm's three seeds were one population.
    shapes = [json.loads(p.read_text()) for p in where.glob("shape-*/population.json")]
    assert sorted(len(m["members"]) for m in shapes) == [3, 3]
    row = pd.read_csv(where / "compare.csv").set_index("arm").loc["utd"]
    assert (row["seeds"], row["looks"], row["stopped"]) == (3, 1, "better")
    assert row["diff_low"] > 0
    assert "utd beat the control" in done.stdout and "Bonferroni across 2" in done.stdout

    null = run_cli("compare", "arms.same=agent.tau=0.005", "control=train.utd=1", *rule,
                   *budget, "name=null", cwd=tmp_path)  # fmt: skip
    assert null.returncode == 0, null.stderr
    assert "(6 reused, 0 done, 0 to train for look 1 at 3 seeds)" in null.stdout, null.stdout
    plan = json.loads((tmp_path / "runs" / "compare" / "null" / "compare_plan.json").read_text())
    assert [look["arms"]["same"]["stop"] for look in plan["looks"]] == ["futility"]
    assert "No arm beat the control" in null.stdout


def test_an_mlflow_artifact_copy_of_a_run_is_not_a_run_to_reuse(tmp_path, make_config):
    """A store's artifacts beside its runs (tracking.uri=sqlite:///runs/x.db puts them in
    runs/mlartifacts/) hold each run's summary.json and config.yaml: the index keeps the run
    dir only, not a copy without its episodes and checkpoints."""
    import yaml

    from tatd3.config import to_dict
    from tatd3.run_index import finished_runs, run_key

    raw = to_dict(make_config("train.seed=2000"))
    for where in ("runs/mlartifacts/tatd3/abc/artifacts", "runs/mlruns/1/abc/artifacts",
                  "runs/pop/m0-s2000"):  # fmt: skip
        folder = tmp_path / where
        folder.mkdir(parents=True)
        (folder / "config.yaml").write_text(yaml.safe_dump(raw))
        (folder / "summary.json").write_text("{}")
    index = finished_runs([tmp_path / "runs"])
    assert index == {
        run_key(raw, 2000, raw["agent"]["precision"]): str(tmp_path / "runs/pop/m0-s2000")
    }

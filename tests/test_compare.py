"""tatd3 compare: its statistics against scipy and by hand, and on Pendulum its plan, run
reuse, added arms, a killed compare's resume and its refusals."""

from __future__ import annotations

import json
import re
import signal

import numpy as np
import pandas as pd
import pytest
from conftest import FAST, refused, run_cli, start_cli, wait_for_file
from scipy import stats

from tatd3 import compare_stats as cs

# Each run: 600 steps of Pendulum with small networks, measured by its last evaluations.
BUDGET = [*FAST, "agent.hidden_sizes=[16,16]"]


# --------------------------------------------------------------------------- statistics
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
    ):  # fmt: skip
        done = refused("compare", *args, *BUDGET, cwd=tmp_path)
        assert done.returncode == 2 and message in done.stderr, done.stderr
        assert done.stderr.strip().count("\n") == 0


@pytest.mark.slow
def test_a_killed_compare_goes_on_from_its_checkpoints_to_the_same_table(tmp_path):
    longer = ["train.total_steps=1500", "train.eval_every=500", "train.checkpoint_every=250"]
    arms = ["arms.fast=agent.actor_lr=0.003", "control=agent.actor_lr=0.001", "seeds=2"]
    # Each in its own folder: one would reuse the other's finished runs.
    (tmp_path / "whole").mkdir(), (tmp_path / "cut").mkdir()
    whole = run_cli("compare", *arms, *BUDGET, *longer, cwd=tmp_path / "whole")
    assert whole.returncode == 0, whole.stderr
    proc = start_cli("compare", *arms, *BUDGET, *longer, cwd=tmp_path / "cut")
    where = tmp_path / "cut" / "runs" / "compare" / "compare"
    wait_for_file(where / "control_s2001" / "checkpoints" / "latest.pt")
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert not (where / "compare.csv").exists()
    resumed = run_cli("compare", *arms, *BUDGET, *longer, cwd=tmp_path / "cut")
    assert resumed.returncode == 0, resumed.stderr
    assert "4 to train" in resumed.stdout  # none had finished: each goes on from its file
    first = re.search(r"step (\d+)/1500", resumed.stdout + resumed.stderr)
    assert first and int(first.group(1)) > 250, resumed.stderr  # not a fresh start
    cut, full = _table(tmp_path / "cut"), _table(tmp_path / "whole")
    assert cut["values"].tolist() == full["values"].tolist()
    for d in ("fast_s2000", "control_s2001"):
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

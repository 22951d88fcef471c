"""Sweep objectives that are a protocol's measure: each on a hand-made history, their
reports to the pruner, seeds inside a trial, and episode-budgeted population sweeps."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import FAST, TINY, refused, run_cli, trials
from mlflow.tracking import MlflowClient
from test_sweep import write_spec

from tatd3.progress import Progress
from tatd3.sweep.measures import Measure

pytestmark = pytest.mark.filterwarnings("ignore")

# Four evaluations (agent steps, env frames, mean) and ten episodes' returns.
EVALS = [
    {"step": 100, "env_step": 300, "mean": -50.0, "std": 1.0},
    {"step": 200, "env_step": 600, "mean": 120.0, "std": 1.0},
    {"step": 300, "env_step": 900, "mean": 310.0, "std": 1.0},
    {"step": 400, "env_step": 1200, "mean": 290.0, "std": 1.0},
]
RETURNS = [float(r) for r in range(1, 11)]


def progress(n_evals: int, n_episodes: int) -> Progress:
    return Progress(EVALS[n_evals - 1]["step"] if n_evals else 0, 0, EVALS[:n_evals],
                    RETURNS[:n_episodes])  # fmt: skip


def test_training_mean_at_an_episode_and_so_far():
    m = Measure(aggregate="train_mean_at_episode", episode=8, window=4)
    assert m.value(progress(4, 10), 0) == np.mean([5, 6, 7, 8])  # at episode 8, not 10
    assert m.value(progress(1, 3), 0) == np.mean([1, 2, 3])  # so far: fewer than the window
    assert m.value(progress(1, 0), 0) is None  # no episode ended yet: nothing to report


def test_frames_to_threshold_is_censored_at_the_budget():
    m = Measure(aggregate="frames_to_threshold", threshold=300.0, direction="minimize")
    assert m.value(progress(4, 0), 6000) == 900.0  # the first eval at or above 300
    assert m.value(progress(3, 0), 6000) == 900.0  # so far: the same once reached
    # Not reached: the budget plus the shortfall of the best eval (300 - 120).
    assert m.value(progress(2, 0), 6000) == 6000.0 + 180.0
    never_close = Measure(aggregate="frames_to_threshold", threshold=300.0, direction="minimize")
    worse = never_close.value(progress(1, 0), 6000)  # best -50: shortfall 350
    # Smaller is better: any run that got there beats any that did not, and of those that
    # did not, the one with the better best eval ranks first.
    assert 900.0 < 6000.0 < 6180.0 < worse == 6350.0


def test_eval_measures_so_far():
    assert Measure(aggregate="eval_auc").value(progress(4, 0), 0) == np.mean([-50, 120, 310, 290])
    assert Measure(aggregate="eval_auc").value(progress(2, 0), 0) == 35.0
    assert Measure(aggregate="last_k_mean", k=3).value(progress(2, 0), 0) == 35.0
    assert Measure(aggregate="best").value(progress(4, 0), 0) == 310.0
    assert Measure(aggregate="final").value(progress(4, 0), 0) == 290.0
    assert Measure(aggregate="eval_auc").value(progress(0, 5), 0) is None


def test_seeds_combine_by_mean_or_pessimistic_quantile():
    values = [10.0, 20.0, 30.0, 40.0, 50.0]
    assert Measure().across(values) == 30.0
    low = Measure(across_seeds="quantile", quantile=0.25)
    assert low.across(values) == 20.0  # larger is better: the lower quartile
    frames = Measure(aggregate="frames_to_threshold", threshold=1.0, direction="minimize",
                     across_seeds="quantile", quantile=0.25)  # fmt: skip
    assert frames.across(values) == 40.0  # smaller is better: the upper quartile


def _auc(evals: list[dict], budget: int) -> float:
    return float(np.mean([e["mean"] for e in evals]))


def _frames(evals: list[dict], budget: int, threshold: float = -1400.0) -> float:
    hit = [e["env_step"] for e in evals if e["mean"] >= threshold]
    return float(hit[0]) if hit else budget + threshold - max(e["mean"] for e in evals)


@pytest.mark.slow
@pytest.mark.parametrize(
    "objective, by_hand",
    [({"aggregate": "eval_auc"}, _auc),
     ({"aggregate": "frames_to_threshold", "threshold": -1400.0}, _frames)],
)  # fmt: skip
def test_a_trial_reports_its_objective_so_far(tmp_path, objective, by_hand):
    """A one-at-a-time trial (population=1) reports its objective so far at each
    evaluation (the area under its eval curve so far; frames to -1400 or the censored value
    so far), and its value is the objective at the end."""
    spec = write_spec(tmp_path / "s.yaml", objective=objective)
    out = run_cli("sweep", str(spec), "workers=1", "n_trials=2", "study=so_far", *TINY,
                  "tracking=off", "out=sw", cwd=tmp_path)  # fmt: skip
    assert out.returncode == 0, out.stderr
    budget = 600  # TINY: 600 agent steps of Pendulum, one frame each
    for t in trials(f"sqlite:///{tmp_path / 'optuna.db'}", "so_far"):
        run = next((tmp_path / "sw" / "so_far" / f"trial_{t.number:04d}").glob("seed_*"))
        evals = json.loads((run / "summary.json").read_text())["evals"]
        assert sorted(t.intermediate_values) == [200, 400, 600]
        for i, step in enumerate((200, 400, 600)):
            assert t.intermediate_values[step] == pytest.approx(by_hand(evals[: i + 1], budget))
        assert t.value == pytest.approx(by_hand(evals, budget))


@pytest.mark.slow
def test_seeds_of_a_trial_train_in_one_population_on_the_paper_measure(tmp_path, mlflow_db):
    """seeds_per_trial: 2 in a population sweep: both seeds train in one process, the trial
    reports and is worth their mean 100-episode (here 2-episode) training mean at episode 3,
    and MLflow holds one run per seed tagged with its trial."""
    mlflow_db(tmp_path / "mlflow.db")
    objective = {"aggregate": "train_mean_at_episode", "episode": 3, "window": 2}
    spec = write_spec(tmp_path / "s.yaml", objective=objective, seeds_per_trial=2)
    out = run_cli("sweep", str(spec), "workers=1", "n_trials=2", "population=4", "study=paper",
                  *TINY, "train.max_episodes=3", "train.total_steps=2000", "out=sw",
                  cwd=tmp_path)  # fmt: skip
    assert out.returncode == 0, out.stderr
    done = trials(f"sqlite:///{tmp_path / 'optuna.db'}", "paper")
    assert [t.state.name for t in done] == ["COMPLETE", "COMPLETE"]
    assert len({t.user_attrs["worker_pid"] for t in done}) == 1  # one process, both trials
    client = MlflowClient(tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}")
    for t in done:
        runs = sorted((tmp_path / "sw" / "paper" / f"trial_{t.number:04d}").glob("seed_*"))
        summaries = [json.loads((r / "summary.json").read_text()) for r in runs]
        assert len(summaries) == 2 and all(s["episodes"] == 3 for s in summaries)
        per_seed = [np.mean(s["episode_returns"][1:3]) for s in summaries]
        assert t.value == pytest.approx(np.mean(per_seed), abs=1e-9)
        # Pendulum's episodes are 200 steps, and a step evaluates before its episode ends:
        # at 200 no episode has ended (no report), at 400 one has, at 600 two.
        after = [[np.mean(s["episode_returns"][:n][-2:]) for s in summaries] for n in (1, 2)]
        expected = dict(zip((400, 600), (np.mean(v) for v in after), strict=True))
        assert t.intermediate_values == pytest.approx(expected, abs=1e-9)
        ids = [t.user_attrs[f"mlflow_run_id_seed{s['seed']}"] for s in summaries]
        tags = [client.get_run(i).data.tags for i in ids]
        assert [tg["trial"] for tg in tags] == [str(t.number)] * 2
        assert len({tg["trial_seed"] for tg in tags}) == 2


@pytest.mark.parametrize(
    "objective, args, needle",
    [
        ({"aggregate": "train_mean_at_episode", "episode": 300}, [], "train.max_episodes >= 300"),
        ({"aggregate": "train_mean_at_episode", "episode": 5}, ["train.max_episodes=4"],
         "train.max_episodes >= 5"),
        ({"aggregate": "frames_to_threshold", "threshold": 300, "direction": "maximize"}, [],
         "allowed: minimize"),
        ({"aggregate": "frames_to_threshold"}, [], "objective.threshold=None"),
        ({"aggregate": "eval_auc", "episode": 3}, [], "objective.episode needs"),
        ({"aggregate": "best", "across_seeds": "median"}, [], "objective.across_seeds"),
        ({"aggregate": "best", "quantile": 2}, [], "objective.quantile=2"),
        ({"aggregate": "best", "typo": 1}, [], "unknown field 'typo'"),
        ({"aggregate": "frames_to_threshold", "threshold": 1, "frame_budget": 100}, [],
         "objective.frame_budget=100 is below a trial's 600 frames"),
    ],
)  # fmt: skip
def test_an_objective_the_budget_cannot_reach_is_refused(tmp_path, objective, args, needle):
    spec = write_spec(tmp_path / "s.yaml", objective=objective)
    out = refused("sweep", str(spec), "n_trials=1", *TINY, *args, cwd=tmp_path)
    assert out.returncode == 2 and needle in out.stderr, out.stderr
    assert len(out.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "optuna.db").exists()


def test_a_measure_at_an_episode_the_run_never_reached_fails_the_trial():
    m = Measure(aggregate="train_mean_at_episode", episode=4, window=2)
    from tatd3.errors import UnreachedMeasure

    with pytest.raises(UnreachedMeasure, match="ended after 3 episodes .* objective.episode=4"):
        m.final(progress(4, 3), 0)
    assert m.value(progress(4, 3), 0) == 2.5  # so far, for the pruner: episode 3's mean
    assert m.final(progress(4, 4), 0) == 3.5


@pytest.mark.slow
@pytest.mark.parametrize("population", [1, 2])
def test_a_trial_whose_step_cap_ends_it_before_its_episode_fails_with_the_reason(
    tmp_path, population
):
    """Episode 4 is asked for, but 700 steps end Pendulum's 200-step episodes at 3: the trial
    FAILs and says why (not COMPLETE with episode 3's mean labelled as episode 4's)."""
    objective = {"aggregate": "train_mean_at_episode", "episode": 4, "window": 2}
    spec = write_spec(tmp_path / "s.yaml", objective=objective)
    out = run_cli("sweep", str(spec), "workers=1", "n_trials=1", f"population={population}",
                  "study=cut", *TINY, "train.max_episodes=4", "train.total_steps=700", "out=sw",
                  cwd=tmp_path)  # fmt: skip
    assert out.returncode == 0, out.stderr
    [t] = trials(f"sqlite:///{tmp_path / 'optuna.db'}", "cut")
    assert t.state.name == "FAIL", (t.state, t.value)
    assert t.user_attrs["fail_reason"] == (
        "the run ended after 3 episodes (700 steps), before objective.episode=4: its step "
        "budget bound first"
    )


def _episode_sweep(tmp_path: Path, name: str, compact: bool):
    """An episode-budgeted population sweep in this process (so that its trainer can be
    looked at): 4 trials in a population of 4, each trial's episode budget searched."""
    from tatd3 import command
    from tatd3.sweep.objective import SweepContext
    from tatd3.sweep.population import PopulationWorker
    from tatd3.sweep.spec import load_spec
    from tatd3.trainer import Trainer

    params = {
        "train.max_episodes": {"type": "int", "low": 1, "high": 4},
        "agent.batch_size": {"type": "categorical", "choices": [16, 32]},
    }
    objective = {"aggregate": "train_mean_at_episode", "episode": 1}
    spec = load_spec(write_spec(tmp_path / f"{name}.yaml", params=params, objective=objective))
    overrides = [*FAST, "train.total_steps=2000", "train.eval_every=200", "tracking=off"]
    ctx = SweepContext(
        spec=spec, storage_url=f"sqlite:///{tmp_path / name}.db", study_name=name,
        cli_overrides=overrides, make_config=command.load_config, out_dir=tmp_path / name,
        threads=1, parent_run_id=None, tracking_uri=None, population=4,
    )  # fmt: skip
    worker = PopulationWorker(ctx, 4, 4, 0)
    original = Trainer.__init__
    made = []  # the trainers the worker started: once every slot is free it lets its go

    def init(self, *a, **k):
        original(self, *a, **k)
        self.hooks.compact = compact
        made.append(self)

    Trainer.__init__ = init
    try:
        worker.run()
    finally:
        Trainer.__init__ = original
    assert len(made) == 1  # four trials in four slots: one trainer
    return made[0], trials(ctx.storage_url, name)


@pytest.mark.slow
def test_episode_budgeted_population_sweep_drops_finished_members(tmp_path):
    """Trials end at their episode budgets; with no trial left to refill their slots, their
    members leave the stacked update, and every trial's evaluations, reports and value
    equal those of the path that computes them to the end."""
    full, kept = _episode_sweep(tmp_path, "full", compact=False)
    cut, compacted = _episode_sweep(tmp_path, "cut", compact=True)
    budgets = [t.params["train.max_episodes"] for t in kept]
    assert len(set(budgets)) > 1, budgets  # the sampler's seed gives different budgets
    counts = [n for _, n in cut.stacked_history]
    assert full.stacked_history == [(0, 4)]
    assert counts[0] == 4 and counts == sorted(counts, reverse=True) and counts[-1] < 4
    assert len(counts) == len(set(budgets))  # one drop per budget that ends before the last
    for a, b in zip(kept, compacted, strict=True):
        assert a.params == b.params and a.state.name == b.state.name == "COMPLETE"
        assert a.value == b.value and a.intermediate_values == b.intermediate_values
    for a, b in zip(full.members, cut.members, strict=True):
        assert a.evals == b.evals and a.episode_returns == b.episode_returns


EXPLORATION = {
    "agent.noise_schedule": {
        "type": "categorical",
        "choices": ["constant", "linear", "exponential"],
    },
    "agent.exploration_noise": {"type": "float", "low": 0.1, "high": 0.5},
    "agent.exploration_noise_final": {"type": "float", "low": 0.01, "high": 0.1},
    "agent.noise_decay_steps": {"type": "int", "low": 200, "high": 600},
    "train.learning_starts": {"type": "int", "low": 50, "high": 150},
    "env.fall_penalty": {"type": "float", "low": -100.0, "high": -10.0},
}


@pytest.mark.slow
def test_population_sweep_searches_exploration_keys(tmp_path):
    """The seed paper's future work asks for better exploration: the noise schedule, its
    values, the random-action phase and the fall penalty are searched per member of one
    population, and each trial's run trains with its own values."""

    spec = write_spec(tmp_path / "s.yaml", params=EXPLORATION)
    out = run_cli("sweep", str(spec), "workers=1", "n_trials=3", "population=3", *TINY,
                  "tracking=off", "out=sw", cwd=tmp_path)  # fmt: skip
    assert out.returncode == 0, out.stderr
    done = trials(f"sqlite:///{tmp_path / 'optuna.db'}")
    assert [t.state.name for t in done] == ["COMPLETE"] * 3
    assert len({t.user_attrs["worker_pid"] for t in done}) == 1
    for t in done:
        run = next((tmp_path / "sw" / "t" / f"trial_{t.number:04d}").glob("seed_*"))
        config = yaml.safe_load((run / "config.yaml").read_text())
        for key, value in t.params.items():
            group, name = key.split(".")
            assert config[group][name] == value, key


@pytest.mark.parametrize("key", ["env.action_repeat", "train.utd"])
def test_keys_that_change_what_a_step_is_stay_out_of_a_population(tmp_path, key):
    spec = write_spec(tmp_path / "s.yaml", params={key: {"type": "int", "low": 1, "high": 3}})
    out = refused("sweep", str(spec), "population=2", *TINY, cwd=tmp_path)
    assert out.returncode == 2 and key in out.stderr and "population=1" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_validation_against_a_control_gives_paired_differences(tmp_path):
    """``validate=true control=...`` trains the top trials and the control on the same fresh
    seeds, in one population, and each config's row holds its paired difference from the
    control with a 95% t interval and a paired t-test's p-value, as computed by hand."""
    import pandas as pd
    from scipy import stats

    point = {"agent.actor_lr": 1e-3, "agent.batch_size": 32, "agent.exploration_noise": 0.2}
    spec = write_spec(tmp_path / "s.yaml", objective={"aggregate": "eval_auc"}, control=point)
    out = run_cli(
        "sweep", str(spec), "workers=1", "n_trials=2", *TINY, "tracking=off", cwd=tmp_path
    )
    assert out.returncode == 0, out.stderr
    first = trials(f"sqlite:///{tmp_path / 'optuna.db'}")[0]
    assert first.params == point and first.user_attrs["control"]  # the spec's control first
    bad = refused("best", "study=t", "validate=true", "control=no_such_experiment", cwd=tmp_path)
    assert bad.returncode == 2 and "paper_normal_untuned" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1
    control = "agent.actor_lr=0.001 agent.batch_size=64 agent.exploration_noise=0.1"
    out = run_cli("best", "study=t", "top=2", "validate=true", "seeds=3", f"control={control}",
                  f"out={tmp_path / 'b.yaml'}", "tracking=off", "train.total_steps=400",
                  cwd=tmp_path)  # fmt: skip
    assert out.returncode == 0, out.stderr
    where = next((tmp_path / "runs/sweeps/t").glob("validate-*"))
    assert len(json.loads((where / "population.json").read_text())["members"]) == 9  # together
    table = pd.read_csv(where / "validation.csv")
    assert set(table["trial"][:2]) == {"0", "1"} and table["trial"][2] == "control"
    ctrl = table[table["trial"] == "control"].iloc[0]
    assert ctrl["control"] == control and pd.isna(ctrl["rank"])
    theirs = [float(v) for v in ctrl["validate_values"].split()]
    row = table.iloc[0]
    mine = [float(v) for v in row["validate_values"].split()]
    assert row["seeds"] == ctrl["seeds"]  # the same fresh seeds
    d = np.array(mine) - np.array(theirs)
    se = d.std(ddof=1) / np.sqrt(3)
    half = stats.t.ppf(0.975, 2) * se
    p = 2 * stats.t.sf(abs(d.mean() / se), 2)
    assert row["diff_mean"] == pytest.approx(d.mean(), abs=1e-9)
    assert row["diff_ci_low"] == pytest.approx(d.mean() - half, abs=1e-9)
    assert row["diff_ci_high"] == pytest.approx(d.mean() + half, abs=1e-9)
    assert row["p_value"] == pytest.approx(p, rel=1e-9)
    assert bool(row["beats_control"]) == (d.mean() - half > 0)
    # The verdicts, in sentences, printed and beside the table.
    text = (where / "validation.md").read_text()
    assert f"Trial {row['trial']} " in text and "the control (" in text
    assert ("No config beat the control" in text) == (not table["beats_control"][:2].any())
    assert "be told apart" in text and "paired t-test" in text
    assert text.splitlines()[0] in out.stdout
    # The published form of the table: the control's row, each config's paired difference.
    from tatd3.publish.tables import validation_table

    header, _, *rows = validation_table(where / "validation.csv").splitlines()
    assert "against the control" in header and len(rows) == 3 and "nan" not in "".join(rows)
    assert rows[2].startswith(f"| control | control: {control} |")
    assert f"{row['diff_mean']:+.1f} (" in rows[0] and "of 3 |" in rows[0]
    # The same validation in compare's form: the trials are arms, the same values per seed.
    cmp = pd.read_csv(where / "compare.csv").set_index("arm")
    assert list(cmp.index) == [f"t{t}" for t in table["trial"][:2]] + ["control"]
    arm = cmp.loc[f"t{row['trial']}"]
    assert arm["mean"] == pytest.approx(np.mean(mine)) and arm["seeds"] == 3
    assert arm["diff"] == pytest.approx(d.mean())
    assert "As tatd3 compare reads it" in out.stdout
    # Validated again: compare's run keys find every run finished, so nothing trains.
    again = run_cli("best", "study=t", "top=2", "validate=true", "seeds=3", f"control={control}",
                    f"out={tmp_path / 'b.yaml'}", "tracking=off", "train.total_steps=400",
                    cwd=tmp_path)  # fmt: skip
    assert again.returncode == 0, again.stderr
    (second,) = [d for d in (tmp_path / "runs/sweeps/t").glob("validate-*") if d != where]
    plan = json.loads((second / "validation_plan.json").read_text())
    assert all(plan["reused"]) and not (second / "population.json").exists()
    assert pd.read_csv(second / "validation.csv")["validate_values"].tolist() == (
        table["validate_values"].tolist()
    )


@pytest.mark.slow
def test_validation_of_trials_that_cannot_share_a_population_trains_one_per_shape(tmp_path):
    """Top trials that differ in a key every member of a population shares (here the hidden
    sizes of a ``population=1`` study) are validated as one population per shape, each in
    ``validate-<id>/shape-<key>/``, not run by run; the table holds every run."""
    import pandas as pd

    sizes = ["[16,16]", "[24,24]"]
    params = {"agent.hidden_sizes": {"type": "categorical", "choices": sizes}}
    spec = write_spec(tmp_path / "s.yaml", params=params,
                      enqueue=[{"agent.hidden_sizes": v} for v in sizes])  # fmt: skip
    out = run_cli("sweep", str(spec), "workers=1", "n_trials=2", *TINY, "tracking=off",
                  "train.total_steps=400", cwd=tmp_path)  # fmt: skip
    assert out.returncode == 0, out.stderr
    out = run_cli("best", "study=t", "top=2", "validate=true", "seeds=2",
                  f"out={tmp_path / 'b.yaml'}", "tracking=off", "train.total_steps=300",
                  cwd=tmp_path)  # fmt: skip
    assert out.returncode == 0, out.stderr
    where = next((tmp_path / "runs/sweeps/t").glob("validate-*"))
    assert not (where / "population.json").exists()
    shapes = sorted(where.glob("shape-*"))
    assert len(shapes) == 2
    members = {d: json.loads((d / "population.json").read_text())["members"] for d in shapes}
    assert [len(m) for m in members.values()] == [2, 2]
    assert all(m["state"] == "finished" for ms in members.values() for m in ms)
    hidden = set()
    for shape_dir, ms in members.items():
        configs = [yaml.safe_load((shape_dir / m["dir"] / "config.yaml").read_text()) for m in ms]
        (shape,) = {str(c["agent"]["hidden_sizes"]) for c in configs}  # one shape a population
        hidden.add(shape)
    assert len(hidden) == 2
    table = pd.read_csv(where / "validation.csv")
    assert [len(str(v).split()) for v in table["validate_values"]] == [2, 2]


def test_frames_are_censored_at_one_budget_across_the_space(tmp_path):
    """Searching the action repeat gives trials different frame budgets: censoring each at its
    own would rank a short budget's miss above a long budget's hit, so it is refused until
    the spec names one budget for all."""
    params = {"env.action_repeat": {"type": "int", "low": 1, "high": 2}}
    objective = {"aggregate": "frames_to_threshold", "threshold": 1}
    spec = write_spec(tmp_path / "s.yaml", params=params, objective=objective)
    out = refused("sweep", str(spec), "n_trials=1", *TINY, cwd=tmp_path)
    assert out.returncode == 2 and "set objective.frame_budget" in out.stderr, out.stderr
    m = Measure(aggregate="frames_to_threshold", threshold=300.0, direction="minimize",
                frame_budget=10_000)  # fmt: skip
    assert m.value(progress(2, 0), 600) == 10_000 + 180.0


@pytest.mark.parametrize(
    "point,needle",
    [
        ({"agent.actor_lr": 1e-3, "agent.batch_size": 64}, "misses agent.exploration_noise"),
        ({"agent.actor_lr": 1e-3, "agent.batch_size": 48, "agent.exploration_noise": 0.1},
         "agent.batch_size=48 is outside"),
        ({"agent.actor_lr": 1e-3, "agent.batch_size": 64, "agent.exploration_noise": 0.1,
          "agent.tau": 0.01}, "has agent.tau, not in params"),
    ],
)  # fmt: skip
def test_an_enqueued_point_outside_the_space_is_refused(tmp_path, point, needle):
    """``enqueue:`` and ``control:`` (points run first) must be points of the space."""
    from tatd3.errors import UserError
    from tatd3.sweep.spec import load_spec

    with pytest.raises(UserError, match=r"enqueue\[0\]:? " + needle):
        load_spec(write_spec(tmp_path / "s.yaml", enqueue=[point]))
    with pytest.raises(UserError, match="control:? " + needle):
        load_spec(write_spec(tmp_path / "s.yaml", control=point))
    with pytest.raises(UserError, match="control=.* is invalid; allowed: a mapping"):
        load_spec(write_spec(tmp_path / "s.yaml", control=[point]))


def test_the_control_is_never_pruned_and_still_competes():
    """The spec's control runs to the end whatever it reports (every trial is compared with
    it), and its reports still count at a rung: with the control worst of 8, the best 2 of
    the other 7 go on, as they would beside any trial."""
    import optuna

    from tatd3.sweep.pruning import make_pruner

    for name in ("halving", "median", "hyperband"):
        rung = {"min_resource": 30} if name != "median" else {}
        pruner = make_pruner({"name": name, **rung})
        study = optuna.create_study(direction="maximize", pruner=pruner)
        values = [5.0, 80.0, 20.0, 95.0, 10.0, 60.0, 30.0, 40.0]
        trials = [study.ask() for _ in values]
        trials[0].set_user_attr("control", True)
        for t, v in zip(trials, values, strict=True):
            t.report(v, 30)
        pruned = [t.should_prune() for t in trials]
        assert not pruned[0]
        if name == "halving":
            assert {v for v, p in zip(values, pruned, strict=True) if not p} == {5.0, 95.0, 80.0}


@pytest.mark.parametrize("order", ["best first", "worst first", "slot order"])
def test_halving_keeps_the_top_third_of_trials_that_reach_a_rung_together(order):
    """A lockstep population's trials report at a rung in one iteration and then ask the
    pruner one after the other. Optuna's SuccessiveHalvingPruner compares each with those
    that asked before it (the first asks alone and is always promoted); the platform's
    `halving` compares every trial that has reported at the rung, in whatever order they
    ask: of 8 at a rung with reduction factor 3, the best 2 go on."""
    import optuna

    from tatd3.sweep.pruning import make_pruner

    pruner = make_pruner({"name": "halving", "min_resource": 30, "reduction_factor": 3})
    study = optuna.create_study(direction="maximize", pruner=pruner)
    values = [5.0, 80.0, 20.0, 95.0, 10.0, 60.0, 30.0, 40.0]  # slot order
    trials = [study.ask() for _ in values]
    for t, v in zip(trials, values, strict=True):
        t.report(v - 50.0, 15)  # below the rung: no decision
        t.report(v, 30)
    asking = {"best first": sorted(range(8), key=lambda i: -values[i]),
              "worst first": sorted(range(8), key=lambda i: values[i]),
              "slot order": list(range(8))}[order]  # fmt: skip
    kept = {values[i] for i in asking if not trials[i].should_prune()}
    assert kept == {95.0, 80.0}
    # Optuna's own, slot order: the first to ask is kept whatever its value.
    study = optuna.create_study(
        direction="maximize",
        pruner=optuna.pruners.SuccessiveHalvingPruner(min_resource=30, reduction_factor=3),
    )
    trials = [study.ask() for _ in values]
    for t, v in zip(trials, values, strict=True):
        t.report(v, 30)
    assert not trials[0].should_prune()  # 5.0, the worst, promoted


def test_validation_seeds_are_none_a_trial_trained_on():
    """A population sweep gives trial n the seeds n * 1000 + s, so a validation from seed 1000
    would retrain trial 1 on its own seeds, the runs that selected it. Validation seeds skip
    every block a trial used: recorded (``seeds``) or, for older trials, inferred."""
    import optuna

    from tatd3.sweep.study import fresh_seeds, trial_seeds

    study = optuna.create_study(direction="maximize")
    study.set_user_attr("spec", {"seeds_per_trial": 2})
    dist = {"x": optuna.distributions.FloatDistribution(0, 1)}
    study.add_trial(
        optuna.trial.create_trial(
            params={"x": 0.1}, distributions=dist, value=1.0, user_attrs={"seeds": [1000, 1001]}
        )
    )
    study.add_trial(optuna.trial.create_trial(params={"x": 0.2}, distributions=dist, value=2.0,
                                              user_attrs={"seed_trial": 2}))  # fmt: skip
    assert trial_seeds(study) == {1000, 1001, 0, 1, 2000, 2001}
    assert fresh_seeds(study, 5) == [3000, 3001, 3002, 3003, 3004]
    assert fresh_seeds(study, 3, first=1002) == [1002, 1003, 1004]

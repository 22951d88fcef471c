"""Publish an Optuna study and its MLflow runs into ``experiments/results/<study>/``.

    tatd3 publish-study future_work     # or tatd3 publish-study \\
        --storage sqlite:///runs/study/optuna.db --tracking sqlite:///runs/study/mlflow.db

Writes:

- ``trials.csv``: every trial (number, state, objective, params, the steps it reached, each
  report as ``<measure>@<step>``: ``eval@`` where the objective is an evaluation measure,
  ``train_mean@`` for ``train_mean_at_episode`` (the training mean so far),
  ``<aggregate>@`` for the others; what it was retried from, its MLflow run id);
- ``importances.csv`` / ``importances.png``: fANOVA importances (Optuna's
  ``FanovaImportanceEvaluator``, seed 0) of each target with 3 trials or more: the
  objective of the completed trials (``final``), and the report at each rung
  (``--rungs``) over every trial that reached it (pruned ones included: a halving study
  completes few trials, and the rungs are where most of its evidence is); beside them, for
  the completed trials, PED-ANOVA (``PedAnovaImportanceEvaluator``), what optuna-dashboard
  draws, so that where the two disagree the file shows it;
- ``parallel_<target>.png``: parallel coordinates of each target;
- ``slice_<param>.png``: one slice plot per param, every target on it;
- ``by_batch_size.csv``: per batch size, the number of trials and median of each target;
- ``history.png``: the optimisation history;
- ``optuna.db``: the study itself (a copy of its storage: trials, params, reported values,
  user attrs), so that a clone can rank, export and validate it with
  ``tatd3 best study=<study> storage=sqlite:///experiments/results/<study>/optuna.db``;
- ``mlflow.db``: the study's MLflow runs (parent and trials: params, tags, every metric
  point; no artifacts), so ``mlflow ui --backend-store-uri sqlite:///.../mlflow.db``
  browses them without the original store.

Failed trials (killed and queued again as a retry with the same params) stay in
``trials.csv`` and are left out of every figure, so no params are counted twice.
"""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

import optuna
import pandas as pd

from tatd3.publish.runs import RESULTS
from tatd3.sweep.study import load_study, note_all_continued

FAIL, COMPLETE = optuna.trial.TrialState.FAIL, optuna.trial.TrialState.COMPLETE
# What importances.csv computes, in its own columns. optuna-dashboard's figure computes
# another quantity: PED-ANOVA (what matters for reaching the best trials' values), over the
# completed trials only; so the two differ.
EVALUATOR = "fANOVA (optuna FanovaImportanceEvaluator, seed 0)"
DASHBOARD_EVALUATOR = "PED-ANOVA (optuna PedAnovaImportanceEvaluator, as optuna-dashboard)"
EVAL_AGGREGATES = ("last_k_mean", "best", "final")
TARGET_TRIALS = {
    "final": "completed trials (their objective)",
    "rung": "every trial that reported at this step, pruned ones included",
}


def report_prefix(study) -> str:
    """What a trial's reports are, as trials.csv's column prefix: ``eval@`` for an evaluation
    measure (and a study that does not say), ``train_mean@`` for the training mean."""
    spec = study.user_attrs.get("spec") or {}
    aggregate = spec.get("aggregate", "last_k_mean")
    if aggregate in EVAL_AGGREGATES:
        return "eval@"
    return "train_mean@" if aggregate == "train_mean_at_episode" else f"{aggregate}@"


def objective_label(study) -> str:
    """The objective in words, for a figure's axis."""
    spec = study.user_attrs.get("spec") or {}
    if spec.get("aggregate") == "train_mean_at_episode":
        window, episode = spec.get("window", 100), spec["episode"]
        return f"{window}-episode training mean (so far; at episode {episode})"
    return "evaluation return" if report_prefix(study) == "eval@" else str(spec["aggregate"])


def trials_frame(trials, prefix: str = "eval@") -> pd.DataFrame:
    rows = []
    for t in trials:
        iv = t.intermediate_values
        cont = t.user_attrs.get("continued_from") or {}
        row = {
            "trial": t.number,
            "state": t.state.name,
            "value": t.value,
            **{f"param.{k}": v for k, v in t.params.items()},
            "steps_reached": max(iv) if iv else 0,
            "retry_of": t.user_attrs.get("retry_of"),
            "continued_from_step": cont.get("step"),
            "mlflow_run_id": t.user_attrs.get("mlflow_run_id"),
            "duration_s": t.duration.total_seconds() if t.duration else None,
        }
        row.update({f"{prefix}{s}": v for s, v in sorted(iv.items())})
        rows.append(row)
    return pd.DataFrame(rows)


def target_study(study, trials, target: str):
    """An in-memory study with one trial per (non-failed) trial that has ``target``: the
    objective (``final``) or the value reported at a rung (``<prefix>@<step>``)."""
    derived = optuna.create_study(direction=study.direction)
    for t in trials:
        if t.state == FAIL or (target == "final" and t.state != COMPLETE):
            continue  # a pruned trial's value is its last report, not the objective
        step = None if target == "final" else int(target.split("@")[1])
        value = t.value if step is None else t.intermediate_values.get(step)
        if value is None or not math.isfinite(value):
            continue
        derived.add_trial(
            optuna.trial.create_trial(params=t.params, distributions=t.distributions, value=value)
        )
    return derived


def _save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def publish_study(name: str, storage: str, out: Path, rungs: list[int], tracking: str | None):
    """Everything the module's docstring lists, into ``out``; the trials' frame."""
    out.mkdir(parents=True, exist_ok=True)
    study = load_study(storage, name)
    trials = study.get_trials(deepcopy=False)
    prefix = report_prefix(study)
    frame = trials_frame(trials, prefix)
    frame.to_csv(out / "trials.csv", index=False)
    params = sorted({k for t in trials for k in t.params})
    targets = {"final": target_study(study, trials, "final")}
    for r in rungs:
        targets[f"{prefix}{r}"] = target_study(study, trials, f"{prefix}{r}")
    targets = {k: s for k, s in targets.items() if len(s.trials) >= 3}
    _importances(name, targets, out)
    _figures(name, study, trials, targets, params, out, objective_label(study))
    if "agent.batch_size" in params and targets:
        rows = []
        for target, derived in targets.items():
            for t in derived.trials:
                rows.append({"target": target, "batch_size": t.params["agent.batch_size"],
                             "value": t.value})  # fmt: skip
        by = pd.DataFrame(rows).groupby(["batch_size", "target"])["value"]
        summary = by.agg(["count", "median", "max"]).unstack("target")
        summary.to_csv(out / "by_batch_size.csv")
    # The storage (only this study) into a fresh file, then renamed over the old one.
    fresh = out / "optuna.db.partial"
    fresh.unlink(missing_ok=True)
    optuna.copy_study(from_study_name=name, from_storage=storage,
                      to_storage=f"sqlite:///{fresh.resolve()}")  # fmt: skip
    copy = optuna.load_study(study_name=name, storage=f"sqlite:///{fresh.resolve()}")
    note_all_continued(copy)  # optuna-dashboard says which FAIL trials went on, and where
    os.replace(fresh, out / "optuna.db")
    if tracking:
        # Into a fresh store, then renamed over the old one: a second publish of the same
        # study replaces its runs instead of adding a second copy of each.
        fresh = out / "mlflow.db.partial"
        fresh.unlink(missing_ok=True)
        copied = export_runs(tracking, f"sqlite:///{fresh.resolve()}", name)
        os.replace(fresh, out / "mlflow.db")
        print(f"exported {copied} MLflow runs of study {name!r} to {out / 'mlflow.db'}")
    return frame


def _importances(name: str, targets: dict, out: Path) -> None:
    """``importances.csv`` and ``importances.png``: fANOVA (seed 0) per target."""
    import matplotlib.pyplot as plt
    from optuna.importance import (
        FanovaImportanceEvaluator,
        PedAnovaImportanceEvaluator,
        get_param_importances,
    )

    rows = []
    for target, derived in targets.items():
        evaluators = [(EVALUATOR, FanovaImportanceEvaluator(seed=0))]
        if target == "final":
            evaluators.append((DASHBOARD_EVALUATOR, PedAnovaImportanceEvaluator()))
        for label, evaluator in evaluators:
            for param, value in get_param_importances(derived, evaluator=evaluator).items():
                trials_used = TARGET_TRIALS["final" if target == "final" else "rung"]
                rows.append({"target": target, "n_trials": len(derived.trials), "param": param,
                             "importance": value, "evaluator": label,
                             "trials": trials_used})  # fmt: skip
    importances = pd.DataFrame(rows)
    importances.to_csv(out / "importances.csv", index=False)
    if importances.empty:
        return
    importances = importances[importances["evaluator"] == EVALUATOR]
    table = importances.pivot(index="param", columns="target", values="importance")
    table = table[[t for t in targets if t in table.columns]]
    fig, ax = plt.subplots(figsize=(8, 4))
    labels = [f"{t} ({len(targets[t].trials)} trials)" for t in table.columns]
    table.set_axis(labels, axis=1).plot.barh(ax=ax)
    ax.set(xlabel="fANOVA importance (sums to 1 per target)",
           title=f"study {name}: what the return depends on")  # fmt: skip
    ax.grid(alpha=0.3, axis="x")
    _save(fig, out / "importances.png")


def _figures(
    name: str, study, trials, targets: dict, params: list[str], out: Path, ylabel: str
) -> None:
    """Parallel coordinates per target, a slice plot per param, the history."""
    import matplotlib.pyplot as plt
    from optuna.visualization import matplotlib as ovm

    for target, derived in targets.items():
        ax = ovm.plot_parallel_coordinate(derived)
        ax.figure.set_size_inches(10, 5)
        ax.set_title(f"parallel coordinates: {target} ({len(derived.trials)} trials)")
        _save(ax.figure, out / f"parallel_{target.replace('@', '_')}.png")
    for param in params:
        fig, ax = plt.subplots(figsize=(6, 4))
        for target, derived in targets.items():
            xs = [t.params[param] for t in derived.trials if param in t.params]
            ys = [t.value for t in derived.trials if param in t.params]
            ax.scatter(xs, ys, s=18, alpha=0.75, label=f"{target} ({len(xs)})")
        dist = next(t.distributions[param] for t in trials if param in t.distributions)
        if getattr(dist, "log", False) or param == "agent.batch_size":
            ax.set_xscale("log", base=2 if param == "agent.batch_size" else 10)
        ax.set(xlabel=param, ylabel=ylabel, title=f"{name}: {param}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        _save(fig, out / f"slice_{param.split('.')[-1]}.png")
    ax = ovm.plot_optimization_history(study)
    _save(ax.figure, out / "history.png")


def export_runs(src_uri: str, dst_uri: str, study: str) -> int:
    """Copy the study's MLflow runs (parents named ``sweep-<study>`` and runs tagged
    ``study=<study>``) with their params, tags and metric histories to ``dst_uri``."""
    from mlflow.tracking import MlflowClient

    from tatd3.study_tracking import copy_runs

    src = MlflowClient(tracking_uri=src_uri)
    runs = {}
    for exp in src.search_experiments():
        for filt in (f"tags.study = '{study}'", f"attributes.run_name = 'sweep-{study}'"):
            token = None
            while True:
                page = src.search_runs([exp.experiment_id], filt, max_results=500,
                                       page_token=token)  # fmt: skip
                runs.update((r.info.run_id, r) for r in page)
                token = page.token
                if not token:
                    break
    return len(copy_runs(src_uri, dst_uri, list(runs.values())))


def main(argv: list[str] | None = None) -> None:
    """``tatd3 publish-study <study> --storage ... [--tracking ... --rungs ... --out ...]``."""
    import matplotlib

    matplotlib.use("Agg")  # a command's figures, in files: no display
    parser = argparse.ArgumentParser(
        prog="tatd3 publish-study", description=__doc__.splitlines()[0]
    )
    parser.add_argument("study")
    parser.add_argument("--storage", required=True)
    parser.add_argument("--tracking", help="the MLflow store the study logged to")
    parser.add_argument("--rungs", default="10000,30000", help="steps of the pruner's rungs")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    out = args.out or RESULTS / args.study
    rungs = [int(r) for r in args.rungs.split(",") if r]
    frame = publish_study(args.study, args.storage, out, rungs, args.tracking)
    counts = frame["state"].value_counts().to_dict()
    print(f"study {args.study}: {len(frame)} trials {counts} -> {out}")


def cmd_publish_study(args: list[str], command_line: str = "tatd3 publish-study") -> int:
    """The ``tatd3 publish-study`` verb."""
    main(args)
    return 0

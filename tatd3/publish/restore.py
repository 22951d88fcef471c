"""Rebuild an Optuna study's storage from its published ``trials.csv`` (a lost storage).

    tatd3 restore-study experiments/results/future_work/trials.csv \\
        sweeps/future_work.yaml --storage sqlite:///runs/study/optuna.db train.progress=false

Every trial comes back with its number, state, objective value, params (with the spec's
distributions), every reported evaluation (``eval@<step>``: the halving pruner's rungs), its
duration, what it was retried from (and so which trial's seeds it trains with), and the
overrides the sweep gave it (the spec's ``base_overrides``, then the overrides given here:
those of the sweep's command line, then its sampled values), so that ``tatd3 best`` ranks,
exports and validates it as it did the original. What the table does not hold is not made
up: the sampler's internal state (TPE's), the trials' start times (each trial ends at the
time of the restore, its start is that minus its duration) and their workers. The study
records where it came from (user attr ``restored_from``).

It refuses a storage that already holds a study of that name, a trials table that does not
match the spec (a param not in it, a value outside its range), and a table with a gap in its
trial numbers (Optuna numbers trials as they are added).
"""

from __future__ import annotations

import argparse
import datetime as dt
import math
import sys
from pathlib import Path

import optuna
import pandas as pd

from tatd3.errors import UserError
from tatd3.masking import mask_text, sqlite_file
from tatd3.sweep.objective import metric_name
from tatd3.sweep.spec import load_spec
from tatd3.sweep.spec_checks import spec_summary

STATES = {"COMPLETE", "PRUNED", "FAIL"}


def _number(value):
    return None if value is None or (isinstance(value, float) and math.isnan(value)) else value


def restore(trials_csv: Path, spec_path: Path, storage: str, overrides: list[str]) -> optuna.Study:
    """The study of ``spec_path`` rebuilt in ``storage`` from ``trials_csv``; every trial is
    checked before anything is written."""
    spec = load_spec(spec_path)
    frame, params = _trials_table(trials_csv, spec, spec_path)
    names = optuna.get_all_study_names(storage) if _has_storage(storage) else []
    if spec.study in names:
        raise UserError(f"study={spec.study!r} already exists in {storage}")
    distributions = {k: spec.params[k].optuna() for k in params}
    # The reports' columns, whatever measure their prefix names (eval@, train_mean@, ...).
    evals = sorted((c for c in frame.columns if "@" in c and c.split("@")[1].isdigit()),
                   key=lambda c: int(c.split("@")[1]))  # fmt: skip
    now = dt.datetime.now()
    trials = [
        _frozen_trial(row, frame, spec, overrides, params, distributions, evals, now, where)
        for row, where in ((r, (trials_csv, spec_path)) for r in frame.to_dict("records"))
    ]
    for t in trials:  # every trial checked before anything is written
        try:
            t._validate()
        except ValueError as exc:
            raise UserError(f"{trials_csv}: trial {t.number}: {exc}") from None
    study = optuna.create_study(
        storage=storage, study_name=spec.study, direction=spec.direction, load_if_exists=False
    )
    study.set_user_attr("spec", spec_summary(spec, overrides))
    study.set_metric_names([metric_name(spec)])  # optuna-dashboard's label, as a sweep sets
    study.set_user_attr(
        "restored_from", f"{trials_csv} ({len(trials)} trials, {now.isoformat(timespec='seconds')})"
    )
    study.add_trials(trials)
    return study


def _frozen_trial(row, frame, spec, overrides, params, distributions, evals, now, where):
    """One row of the trials table as the finished trial Optuna stores (``where``: the
    table's and the spec's paths, for the one-line errors)."""
    trials_csv, spec_path = where
    state = row["state"]
    if state not in STATES:
        raise UserError(f"{trials_csv}: trial {row['trial']} has state {state!r}; allowed: "
                        + ", ".join(sorted(STATES)))  # fmt: skip
    values = _params_of(row, params, distributions, trials_csv, spec_path)
    sampled = [f"{k}={v}" for k, v in values.items()]
    # Trials added whole bypass the storage's masking of attrs: masked here.
    user_attrs = {"overrides": [mask_text(o) for o in
                                [*spec.base_overrides, *overrides, *sampled]]}  # fmt: skip
    user_attrs.update(_retry_attrs(row, frame))
    duration = _number(row.get("duration_s"))
    value = _number(row["value"])
    return optuna.trial.FrozenTrial(
        number=int(row["trial"]),
        state=optuna.trial.TrialState[state],
        value=None if state == "FAIL" else value,
        datetime_start=now - dt.timedelta(seconds=float(duration or 0)),
        datetime_complete=now,
        params=values,
        distributions={k: distributions[k] for k in values},
        user_attrs=user_attrs,
        system_attrs={},
        intermediate_values={
            int(c.split("@")[1]): float(row[c]) for c in evals if _number(row[c]) is not None
        },
        trial_id=0,
    )


def _trials_table(trials_csv: Path, spec, spec_path: Path) -> tuple[pd.DataFrame, list[str]]:
    """The published table and its params, checked against the spec."""
    if not trials_csv.is_file():
        raise UserError(f"trials table {str(trials_csv)!r} does not exist")
    frame = pd.read_csv(trials_csv)
    missing = {"trial", "state", "value"} - set(frame.columns)
    if missing:
        raise UserError(f"{trials_csv}: no column(s) {sorted(missing)}; is it a trials.csv?")
    params = [c.removeprefix("param.") for c in frame.columns if c.startswith("param.")]
    unknown = sorted(set(params) - set(spec.params))
    if unknown:
        raise UserError(f"{trials_csv}: param(s) {unknown} are not in {spec_path}'s params")
    if list(frame["trial"]) != list(range(len(frame))):
        raise UserError(f"{trials_csv}: trial numbers are not 0..{len(frame) - 1} in order")
    return frame, params


def _params_of(row: dict, params: list[str], distributions: dict, trials_csv, spec_path) -> dict:
    """A row's sampled values, typed as their distributions hold them, each in its range."""
    values = {}
    for key in params:
        value = _number(row[f"param.{key}"])
        if value is None:
            continue
        dist = distributions[key]
        if isinstance(dist, optuna.distributions.CategoricalDistribution):
            value = next((c for c in dist.choices if str(c) == str(value)
                          or (isinstance(c, (int, float)) and c == value)), value)  # fmt: skip
        else:
            value = int(value) if isinstance(dist, optuna.distributions.IntDistribution) else (
                float(value))  # fmt: skip
        if not dist._contains(dist.to_internal_repr(value)):
            raise UserError(f"{trials_csv}: trial {row['trial']}: {key}={value} is outside "
                            f"{spec_path}'s range for it")  # fmt: skip
        values[key] = value
    return values


def _retry_attrs(row: dict, frame: pd.DataFrame) -> dict:
    """A row's MLflow run id, and for a retry what it was retried and continued from, and
    whose seeds it trains with (its first attempt's)."""
    attrs = {}
    for key, column in (("mlflow_run_id", "mlflow_run_id"), ("retry_of", "retry_of")):
        value = _number(row.get(column))
        if value is not None:
            attrs[key] = int(value) if key == "retry_of" else value
    if "retry_of" in attrs:
        root = attrs["retry_of"]
        while _number(frame.at[root, "retry_of"]) is not None:
            root = int(frame.at[root, "retry_of"])
        attrs["seed_trial"] = root
    step = _number(row.get("continued_from_step"))
    if step is not None and "retry_of" in attrs:
        attrs["continued_from"] = {"trial": attrs["retry_of"], "step": int(step)}
    return attrs


def _has_storage(storage: str) -> bool:
    path = sqlite_file(storage)
    return path is None or path.is_file()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="tatd3 restore-study", description=__doc__.splitlines()[0]
    )
    parser.add_argument("trials_csv", type=Path)
    parser.add_argument("spec", type=Path, help="the sweep spec the study ran (sweeps/<name>.yaml)")
    parser.add_argument("--storage", required=True, help="where to write it (sqlite:///path.db)")
    parser.add_argument("overrides", nargs="*", help="the sweep command line's overrides")
    args = parser.parse_intermixed_args(argv)
    from tatd3.masking import masked_console

    with masked_console():
        return _restore_main(args)


def _restore_main(args) -> int:
    try:
        study = restore(args.trials_csv, args.spec, args.storage, args.overrides)
    except UserError as exc:
        print(f"restore_study: {exc}", file=sys.stderr)
        return 2
    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    best = f"; best trial {study.best_trial.number}: {study.best_value:.4g}" if done else ""
    print(f"restored study {study.study_name!r} into {args.storage}: "
          f"{len(study.trials)} trials{best}")  # fmt: skip
    return 0


def cmd_restore_study(args: list[str], command_line: str = "tatd3 restore-study") -> int:
    """The ``tatd3 restore-study`` verb."""
    return main(args)

"""The objective: one trial trains ``seeds_per_trial`` runs and aggregates their evaluations.

Each trial composes its config through the ``make_config(overrides)`` function the CLI
passes in (Hydra's compose API) and calls the same :func:`tatd3.train.train` as
``tatd3 train``, reporting every evaluation so the pruner can stop it early.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import optuna

from tatd3.config import Config
from tatd3.errors import NonFiniteError, StopTraining, UnreachedMeasure
from tatd3.logger import RunLogger
from tatd3.progress import Progress
from tatd3.sweep.measures import Measure, frame_budget
from tatd3.sweep.spec import SweepSpec, format_value
from tatd3.tracking import make_logger
from tatd3.train import train

MakeConfig = Callable[[list[str]], Config]


def aggregate(evals: list[dict], how: str, k: int) -> float:
    """Reduce a run's evaluation history to one value (an eval measure of :mod:`measures`)."""
    return Measure(aggregate=how, k=k).value(Progress(0, 0, evals, []), 0)


def trial_value(spec: SweepSpec, summaries: list[dict], configs: list[Config]) -> float:
    """A trial's objective from its seeds' finished runs (raises
    :class:`~tatd3.errors.UnreachedMeasure` where a run ended before its measure's point)."""
    measure = Measure.of(spec)
    values = [
        measure.final(Progress.of_summary(s), frame_budget(c))
        for s, c in zip(summaries, configs, strict=True)
    ]
    if any(v is None for v in values):
        return math.nan  # a run with nothing to measure: the trial fails (NonFiniteError)
    return measure.across(values)


class TrialPrunedStop(StopTraining):
    """Raised from ``report`` when Optuna's pruner stops the trial."""

    status = "KILLED"


@dataclass
class SweepContext:
    """What every worker needs; plain data so it pickles into spawned processes."""

    spec: SweepSpec
    storage_url: str
    study_name: str
    cli_overrides: list[str]
    make_config: MakeConfig
    out_dir: Path
    threads: int
    parent_run_id: str | None
    tracking_uri: str | None
    population: int = 1
    """Trial members a worker trains in lockstep (1: one trial at a time, as ever)."""
    command: str = ""
    """The command line that started the sweep (password masked), for run notes."""
    experiment: str | None = None
    """The study's MLflow experiment: its trials' runs go there, beside its summary run."""


# How long a trial waits for a tracking server that does not answer (a restart) before it
# is failed and queued again.
TRACKING_RETRY_S = float(os.environ.get("TATD3_TRACKING_RETRY_S", "120"))


def trial_overrides(ctx: SweepContext, params: dict[str, Any]) -> list[str]:
    """Spec budget, then the user's overrides, then the sampled values (last one wins)."""
    sampled = [f"{k}={format_value(v)}" for k, v in params.items()]
    return [*ctx.spec.base_overrides, *ctx.cli_overrides, *sampled]


def trial_tags(ctx: SweepContext, number: int, seed: int, params: dict[str, Any]) -> dict:
    """A trial run's MLflow tags: study, trial, seed, sampled values, name and command."""
    return {
        "study": ctx.study_name,
        "trial": str(number),
        "trial_seed": str(seed),
        "run_name": f"{ctx.study_name}/t{number}-s{seed}",
        "command": ctx.command,
        **({"study_run_id": ctx.parent_run_id} if ctx.parent_run_id else {}),
        **{f"param.{k}": format_value(v) for k, v in params.items()},
    }


def metric_name(spec: SweepSpec) -> str:
    """What the objective is, for Optuna's dashboard: ``eval/mean (last 3)``."""
    return Measure.of(spec).name()


def run_trial(ctx: SweepContext, trial: optuna.Trial) -> float:
    """The objective: train ``seeds_per_trial`` seeds and aggregate their evaluations."""
    spec = ctx.spec
    params = {key: dist.suggest(trial) for key, dist in spec.params.items()}
    overrides = trial_overrides(ctx, params)
    trial.set_user_attr("overrides", list(overrides))
    trial.set_user_attr("worker_pid", os.getpid())
    base = ctx.make_config(overrides)
    measure = Measure.of(spec)
    trial.set_user_attr("seeds", [base.train.seed + s for s in range(spec.seeds_per_trial)])
    summaries, configs, loggers = [], [], []
    for s in range(spec.seeds_per_trial):
        seed = base.train.seed + s
        config = ctx.make_config(
            [
                *overrides,
                f"train.seed={seed}",
                f"train.threads={ctx.threads}",
                "train.progress=false",
            ]
        )
        run_dir = ctx.out_dir / ctx.study_name / f"trial_{trial.number:04d}" / f"seed_{seed}"
        offset, budget = s * config.train.total_steps, frame_budget(config)

        def report(progress: Progress, offset: int = offset, budget: int = budget) -> None:
            # The objective's own quantity so far; seeds one after another: steps offset.
            value = measure.value(progress, budget)
            if value is None:
                return
            trial.report(value, offset + progress.step)
            if trial.should_prune():
                raise TrialPrunedStop(f"pruned at step {offset + progress.step}")

        tags = trial_tags(ctx, trial.number, seed, params)
        logger = make_logger(
            config, run_dir, tags=tags, retry_s=TRACKING_RETRY_S, experiment=ctx.experiment
        )
        if logger.run_id is not None:
            trial.set_user_attr(f"mlflow_run_id_seed{seed}", logger.run_id)
            if s == 0:
                trial.set_user_attr("mlflow_run_id", logger.run_id)
        try:
            summary = train(config, run_dir, report=report, logger=logger)
        except TrialPrunedStop:
            _tag_child(logger, "PRUNED")
            raise optuna.TrialPruned() from None
        except NonFiniteError as exc:
            trial.set_user_attr("fail_reason", str(exc))
            _tag_child(logger, "FAIL")
            raise
        except BaseException:
            _tag_child(logger, "FAIL")
            raise
        summaries.append(summary)
        configs.append(config)
        loggers.append(logger)
    try:
        value = trial_value(spec, summaries, configs)
    except UnreachedMeasure as exc:
        trial.set_user_attr("fail_reason", str(exc))
        for logger in loggers:
            _tag_child(logger, "FAIL")
        raise
    if not math.isfinite(value):
        trial.set_user_attr("fail_reason", f"objective is {value}")
        for logger in loggers:
            _tag_child(logger, "FAIL")
        raise NonFiniteError(f"objective is {value}")
    for logger in loggers:  # each seed's run holds the trial's value: the table sorts by it
        logger.set_result({"objective": value}, {"trial_state": "COMPLETE"})
    return value


def _tag_child(logger: RunLogger, state: str) -> None:
    logger.set_tags({"trial_state": state})


def describe(ctx: SweepContext) -> str:
    """One line for the start of a sweep."""
    return (
        f"study {ctx.study_name!r} in {ctx.storage_url}: "
        f"{len(ctx.spec.params)} params, sampler {ctx.spec.sampler['name']}, "
        f"pruner {ctx.spec.pruner['name']}, {ctx.spec.seeds_per_trial} seed(s)/trial, "
        f"population {ctx.population}"
    )

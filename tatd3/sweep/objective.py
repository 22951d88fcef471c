"""The objective: one trial trains ``seeds_per_trial`` runs and aggregates their evaluations.

Each trial composes its config through the ``make_config(overrides)`` function the CLI
passes in (Hydra's compose API); a worker (:mod:`tatd3.sweep.population`) trains its seeds
in lockstep in the same loop as ``tatd3 train``, reporting every evaluation so the pruner
can stop it early. This module holds what a trial is made of: its context, overrides, tags
and value.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tatd3.config import Config
from tatd3.progress import Progress
from tatd3.sweep.measures import Measure, frame_budget
from tatd3.sweep.spec import SweepSpec, format_value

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
    checkpoint_store: Path | str | None = None
    """A folder every worker's machine can read, or ``"mlflow"`` (the study run's artifacts):
    each trial's latest checkpoint (and best policy) is copied there, as
    ``<study>/trial_<n>/seed_<s>/``, so that a trial whose machine was lost goes on from it
    on another (``checkpoint_store=``)."""
    node: str = ""
    """The Ray node a worker task runs on (``launcher=ray``), recorded on its trials."""
    ray_job: str = ""
    """The Ray job (the sweep command) whose task runs the worker, recorded on its trials:
    the trials a cancelled sweep's killed tasks left RUNNING."""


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


def describe(ctx: SweepContext) -> str:
    """One line for the start of a sweep."""
    return (
        f"study {ctx.study_name!r} in {ctx.storage_url}: "
        f"{len(ctx.spec.params)} params, sampler {ctx.spec.sampler['name']}, "
        f"pruner {ctx.spec.pruner['name']}, {ctx.spec.seeds_per_trial} seed(s)/trial, "
        f"population {ctx.population}"
    )

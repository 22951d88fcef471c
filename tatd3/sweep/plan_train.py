"""Training a validation's plan (``tatd3 best validate=true``), or a part of a compare's:
a population in progress first, then the runs left, one population per shape of config."""

from __future__ import annotations

import json
from pathlib import Path

from tatd3.run import RunPaths
from tatd3.sweep.objective import MakeConfig
from tatd3.sweep.validation import test_run
from tatd3.tracking import make_logger
from tatd3.train import train


def _validation_logger(config, run_dir: Path, name: str, vid: str):
    return make_logger(config, run_dir, tags={"run_name": name, "validate_id": vid})


def _finished(run_dir: Path) -> dict | None:
    path = RunPaths(run_dir).summary
    return json.loads(path.read_text()) if path.is_file() else None


def _fresh(config, run_dir: Path, resumed: bool) -> None:
    """A run about to start: on a resume, one killed before its first checkpoint may have
    left its MLflow run RUNNING (made before its dir): close it; start the run anew."""
    import shutil

    if resumed and config.tracking.enabled:
        from tatd3.study_tracking import close_runs_of_dir

        why = "killed before its first checkpoint; the validation's resume started anew"
        close_runs_of_dir(config.tracking.uri, run_dir, why)
    shutil.rmtree(run_dir, ignore_errors=True)


def train_plan(
    where: Path,
    plan: dict,
    dirs: list[Path],
    make_config: MakeConfig,
    run_overrides: list[list[str]],
    overrides: list[str],
    chunk: int,
    resumed: bool,
    command_line: str,
) -> list[dict | None]:
    """Train what is left of the plan now: a population in progress first, else the next
    ``chunk`` unfinished runs (0: all), cheapest first (batch size x agent steps); a run with
    a checkpoint resumes from it, a finished one (or one restored from what was published) is
    read back. Then every finished run gets its test episodes. Returns every run's summary,
    None for those left. ``overrides``: what a resume may change (``train.threads=``, ...)."""
    from tatd3.launch import resume_population

    if _population_in_progress(where, plan):
        resume_population(where, overrides, command_line)
        todo, started = [], []
    else:
        for part in _shape_populations_in_progress(where):
            resume_population(part, overrides, command_line)
        todo, started = _next_runs(plan, dirs, chunk)
    for i in started:
        _resume_alone(dirs[i], overrides, command_line)
    fresh = [i for i in todo if i not in started]
    configs = {i: make_config(run_overrides[i]) for i in fresh}
    if plan["together"] and not started:
        groups = [(where, fresh)]
    else:
        # Configs that cannot share a population (they differ in a shared key: hidden sizes,
        # train.utd, ...) train as one population per shape, each in where/shape-<key>.
        groups = shape_groups(where, fresh, configs)
    vid = plan.get("id") or where.name.removeprefix("validate-")
    for pop_dir, part in groups:
        _train_part(pop_dir, part, [configs[i] for i in part], plan, dirs, resumed, vid)
    return tested_summaries(dirs, plan["test_episodes"])


def tested_summaries(dirs: list[Path], test_episodes: int) -> list[dict | None]:
    """Every run's summary (None for one not finished); each finished run gets its test
    episodes first (:func:`tatd3.sweep.validation.test_run`, once)."""
    summaries = [_finished(d) for d in dirs]
    for d, s in zip(dirs, summaries, strict=True):
        if s is not None:
            test_run(d, test_episodes)
    return summaries


def _train_part(
    pop_dir: Path,
    part: list[int],
    configs: list,
    plan: dict,
    dirs: list[Path],
    resumed: bool,
    vid: str,
) -> None:
    """Runs ``part`` of the plan from their start: as one population in ``pop_dir``, or one
    run alone."""
    from tatd3.train import train_population

    for i, c in zip(part, configs, strict=True):
        _fresh(c, dirs[i], resumed)
    loggers = [
        _validation_logger(c, dirs[i], plan["names"][i], vid)
        for i, c in zip(part, configs, strict=True)
    ]
    if len(part) > 1:
        member_dirs = [dirs[i] for i in part]
        train_population(configs, pop_dir, member_dirs, loggers=loggers, status=True)
    elif part:
        train(configs[0], dirs[part[0]], logger=loggers[0], status=True)


def shape_groups(where: Path, idx: list[int], configs: dict) -> list[tuple[Path, list[int]]]:
    """``idx`` grouped by the values their configs' members must share, in order:
    ``[(population dir, runs)]``, each group's dir ``where/shape-<key>``."""
    from tatd3.population import shape_key

    groups: dict[str, list[int]] = {}
    for i in idx:
        groups.setdefault(shape_key(configs[i]), []).append(i)
    return [(where / f"shape-{key}", part) for key, part in groups.items()]


def _shape_populations_in_progress(where: Path) -> list[Path]:
    """The validation's per-shape populations (:func:`shape_groups`) started and not done."""
    from tatd3.run import population_in_progress

    return [d for d in sorted(where.glob("shape-*")) if population_in_progress(d)]


def _population_in_progress(where: Path, plan: dict) -> bool:
    """The validation trains as one population, and it has started and not finished."""
    from tatd3.run import population_in_progress

    return plan["together"] and population_in_progress(where)


def _next_runs(plan: dict, dirs: list[Path], chunk: int) -> tuple[list[int], list[int]]:
    """The runs to train now (the next ``chunk`` unfinished, cheapest first; 0: all) and
    those of them that have a checkpoint."""
    todo = [i for i, d in enumerate(dirs) if _finished(d) is None]
    # A run stopped while it trained alone (a part of one run) goes on from its checkpoint
    # first, alone: a new part must not start it again.
    started = [i for i in todo if RunPaths(dirs[i]).latest.is_file()]
    if started and chunk:
        todo = started
    elif chunk:
        costs = plan.get("costs") or [0] * len(dirs)
        todo = sorted(todo, key=lambda i: costs[i])[:chunk]  # stable among equal costs
    return todo, started


def _resume_alone(run_dir: Path, overrides: list[str], command_line: str) -> None:
    """One run of the validation by itself, from its checkpoint."""
    from tatd3.launch import resumed_config, run_training
    from tatd3.run import load_state

    state = load_state(RunPaths(run_dir).latest)
    config = resumed_config(state, run_dir, overrides)
    run_id = state.get("mlflow_run_id")
    run_training(config, run_dir, command_line, resume=True, run_id=run_id)

"""Run or resume a training or a population with tracking as configured.

The library side of ``tatd3 train`` and of ``tatd3 best``'s validation: these functions
return summaries or raise (:class:`tatd3.errors.UserError` for a user's mistake,
:class:`tatd3.errors.NonFiniteError` when training diverges); they never print or exit.
``command_line`` is what the user typed (password masked), for the runs' ``command`` tag.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

from tatd3.command import parse_int
from tatd3.config import Config, from_dict, to_dict
from tatd3.errors import NonFiniteError, UserError
from tatd3.logger import NullLogger
from tatd3.run import RunPaths, load_state, read_population
from tatd3.tracking import make_logger

# What a resume may change: the budget, how often state is saved, cores, where tracking goes.
RESUMABLE_KEYS = (
    "train.total_steps",
    "train.max_episodes",
    "train.checkpoint_every",
    "train.threads",
    "train.progress",
    "tracking.uri",
)


def resume_command(run_dir: Path) -> str:
    """The command that continues the run (or population) in ``run_dir``."""
    import shlex

    return f"tatd3 train resume={shlex.quote(str(run_dir))}"


def run_training(
    config: Config,
    run_dir: Path,
    command_line: str,
    resume: bool = False,
    run_id: str | None = None,
) -> dict:
    """Train one run in ``run_dir`` (or continue it, ``resume``); its summary."""
    from tatd3.train import train

    logger = make_logger(config, run_dir, run_id=run_id, tags={"command": command_line})
    try:
        return train(
            config, run_dir, logger=logger, resume=resume, status=True,
            resume_command=resume_command(run_dir),
        )  # fmt: skip
    except NonFiniteError as exc:
        raise NonFiniteError(f"{exc} (run {run_dir})") from None


def run_population(
    config: Config,
    population_dir: Path,
    command_line: str,
    only: list[int] | None = None,
    member_root: Path | None = None,
    pop_id: str | None = None,
    resume_dir: Path | None = None,
) -> tuple[list[Path], list[dict]]:
    """Train the members that ``config`` stands for in one process, one run dir each; their
    dirs and summaries (None for a member stopped early).

    A population split across processes (:mod:`tatd3.train_split`) trains the members
    ``only`` here, in ``member_root/m<i>-s<seed>``, under the whole population's ``pop_id``;
    ``resume_dir`` is what ``tatd3 train resume=`` takes to continue it."""
    from tatd3.population import member_configs, member_dir_name, new_population_id
    from tatd3.train import train_population

    every = member_configs(config)
    picked = list(range(len(every))) if only is None else only
    members = [every[i] for i in picked]
    pop_id = pop_id or new_population_id()
    root = member_root or population_dir
    dirs = [root / member_dir_name(i, every[i]) for i in picked]
    loggers = [
        make_logger(
            c,
            d,
            tags={
                "command": command_line,
                "population": pop_id,
                "member": str(i),
                "run_name": f"pop-{pop_id}/m{i}",
            },
        )
        for i, c, d in zip(picked, members, dirs, strict=True)
    ]
    try:
        summaries = train_population(
            members, population_dir, dirs, loggers=loggers, status=True,
            resume_command=resume_command(resume_dir or population_dir), stacked=len(every) > 1,
        )  # fmt: skip
        return dirs, summaries
    except NonFiniteError as exc:
        raise NonFiniteError(f"{exc} (population {population_dir})") from None


def resume_population(
    population_dir: Path, overrides: list[str], command_line: str,
    resume_dir: Path | None = None, stacked: bool = False,
) -> tuple[list[Path], list[dict]]:  # fmt: skip
    """Continue a killed population from its last consistent checkpoint; its member dirs
    and their summaries (``resume_dir``, ``stacked``: a part of a split population)."""
    from tatd3.train import train_population

    manifest = read_population(population_dir)
    configs, dirs, run_ids = [], [], []
    for entry in manifest["members"]:
        member_dir = population_dir / entry["dir"]
        paths = RunPaths(member_dir)
        if entry["state"] in ("stopped", "failed"):
            # It trains no more, and may have no checkpoint (it failed before its first):
            # its config.yaml, with the same changes as the others (they share its rhythm).
            state = {"config": _config_file(paths.config), "step": 0, "episode_returns": []}
        else:
            finished = entry["state"] == "finished"
            state = load_state(paths.final if finished else paths.checkpoint_at(manifest["step"]))
        configs.append(resumed_config(state, member_dir, overrides))
        dirs.append(member_dir)
        run_ids.append(state.get("mlflow_run_id"))
    loggers = []
    try:
        for entry, c, d, r in zip(manifest["members"], configs, dirs, run_ids, strict=True):
            if entry["state"] in ("stopped", "failed"):
                loggers.append(NullLogger())  # its MLflow run keeps the status it closed with
                continue
            loggers.append(make_logger(c, d, run_id=r, tags={"command": command_line}))
    except BaseException:
        for logger in loggers:  # opened again, but no step taken: each keeps the status it had
            logger.leave()
        raise
    summaries = train_population(
        configs, population_dir, dirs, loggers=loggers, resume=True, status=True,
        resume_command=resume_command(resume_dir or population_dir), stacked=stacked,
    )  # fmt: skip
    return dirs, summaries


def _config_file(path: Path) -> dict:
    """A run dir's ``config.yaml``, or a one-line error."""
    import yaml

    if not path.is_file():
        raise UserError(f"{str(path)!r} does not exist; the population cannot be resumed")
    try:
        return yaml.safe_load(path.read_text())
    except yaml.YAMLError:
        raise UserError(f"{str(path)!r} is not a run's config.yaml (damaged)") from None


def resumed_config(state: dict, path: Path, overrides: list[str]) -> Config:
    """A checkpoint's config with the changes a resume may make (:data:`RESUMABLE_KEYS`)."""
    raw = to_dict(from_dict(state["config"]))
    # Anything but these keys would break the exact replay.
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep or key not in RESUMABLE_KEYS:
            raise UserError(
                f"{item!r} cannot change on resume; allowed: "
                + ", ".join(f"{k}=" for k in RESUMABLE_KEYS)
            )
        if key == "tracking.uri":
            raw["tracking"]["uri"] = value
        elif key == "train.checkpoint_every":
            # How often state is saved: it does not change what is trained.
            raw["train"]["checkpoint_every"] = parse_int(key, value)
        elif key == "train.threads":
            raw["train"]["threads"] = _resumed_threads(value)
        elif key == "train.progress":  # the terminal's bar: nothing a run computes
            if value not in ("true", "false"):
                raise UserError(f"train.progress={value!r} is invalid; allowed: true or false")
            raw["train"]["progress"] = value == "true"
        else:
            raw["train"][key.split(".")[1]] = _resumed_budget(key, value, state)
    if ":***@" in raw["tracking"]["uri"]:
        if not os.environ.get("MLFLOW_TRACKING_URI"):
            raise UserError(
                "this run's tracking.uri carries a password that was not saved; pass "
                "tracking.uri=<uri> again (or set MLFLOW_TRACKING_URI)"
            )
        raw["tracking"]["uri"] = os.environ["MLFLOW_TRACKING_URI"]
    return dataclasses.replace(from_dict(raw), resume=str(path))


def _resumed_threads(value: str) -> int:
    """How many cores: the same numbers where the GEMM library splits its work the same way
    (it did here, 1 and 2 threads, bit for bit); where not, the last bits differ and the
    resumed logger marks the killed process's points as superseded."""
    threads = parse_int("train.threads", value)
    if threads < 0:
        raise UserError(f"train.threads={threads} is invalid; allowed: an integer >= 0")
    return threads


def _resumed_budget(key: str, value: str, state: dict) -> int | None:
    """A new ``train.total_steps`` or ``train.max_episodes``: not below what was done."""
    number = None if value == "null" else parse_int(key, value)
    steps = key == "train.total_steps"
    done = int(state["step"]) if steps else len(state["episode_returns"])
    if steps and number is None:
        raise UserError("train.total_steps=null is invalid; allowed: an integer")
    if number is not None and number < done:
        unit = "steps" if steps else "episodes"
        raise UserError(
            f"{key}={number} is below the {done} {unit} this run has done; allowed: {done} or more"
        )
    return number

"""``tatd3 train`` of a population on several cores: its members split into populations,
one process each.

A population's update splits each matrix product over the threads it is given, and at these
sizes one product a core runs faster (``docs/benchmarks.md``, "Population layouts"). So a
population (``train.seeds=[...]`` or ``population=[...]``) on a machine of C cores trains as
``train.workers`` populations (0, auto: C over the members' torch threads, one thread each
unless ``train.threads`` asks for more), each in a process of its own, the costliest members
spread first. The members keep their run dirs (``<run dir>/m<i>-s<seed>``, as unsplit) and
their MLflow tags; each part's manifest is ``<run dir>/pop<g>/population.json``, and
``workers.json`` lists the parts, so ``tatd3 train resume=<run dir>`` continues each from
its own checkpoints. A member trains the same numbers in any part: the members of a
population share no arithmetic, and a part of one member computes as a population does.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

from tatd3.config import Config, from_dict, to_dict
from tatd3.errors import UserError

SPLIT = "workers.json"


def layout(config: Config, members: list[Config]) -> tuple[int, int, str]:
    """``(parts, torch threads a part, the line that says so)`` for this machine."""
    from tatd3.process import default_threads

    cores = len(os.sched_getaffinity(0))
    asked = config.train.workers
    threads = config.train.threads
    if asked == 0:
        parts = min(max(1, cores // (threads or 1)), len(members))
    else:
        parts = min(asked, len(members))
    chosen = "train.workers=auto" if asked == 0 else f"train.workers={asked}"
    if parts == 1:  # unsplit, on the threads asked for (0: every core)
        line = (f"training {len(members)} member(s) as one population in this process "
                f"({chosen}: {cores} core(s), {threads or default_threads()} torch "
                f"thread(s))")  # fmt: skip
        return 1, threads, line
    threads = threads or (1 if asked == 0 else default_threads(parts))
    sizes = " + ".join(str(len(p)) for p in split(members, parts))
    line = (f"training {len(members)} members as {parts} populations ({sizes}), a process "
            f"and {threads} torch thread(s) each ({chosen}: {cores} cores)")  # fmt: skip
    return parts, threads, line


def split(members: list[Config], parts: int) -> list[list[int]]:
    """Member indices in ``parts`` groups of near-equal cost (batch size x agent steps),
    the costliest first, each group in member order."""
    costs = [m.agent.batch_size * m.train.total_steps for m in members]
    groups: list[list[int]] = [[] for _ in range(parts)]
    for i in sorted(range(len(members)), key=lambda i: -costs[i]):
        min(groups, key=lambda g: sum(costs[j] for j in g)).append(i)
    return [sorted(g) for g in groups]


def is_split(run_dir: Path) -> bool:
    return (Path(run_dir) / SPLIT).is_file()


def run_split(config: Config, run_dir: Path, command_line: str, parts: int, threads: int):
    """Train the population of ``config`` as ``parts`` processes; ``(member dirs, summaries,
    manifest entries)`` in member order."""
    from tatd3.checkpoint import write_json
    from tatd3.population import member_configs, new_population_id

    members = member_configs(config)
    raw = to_dict(config)
    raw["train"]["threads"] = threads
    pop_id = new_population_id()
    groups = [{"dir": f"pop{g}", "members": idx} for g, idx in enumerate(split(members, parts))]
    write_json(run_dir / SPLIT, {"population": pop_id, "threads": threads, "groups": groups})
    jobs = [(raw, run_dir, g["dir"], g["members"], pop_id, command_line, None, threads)
            for g in groups]  # fmt: skip
    _spawn(run_dir, jobs, [g["dir"] for g in groups])
    return gather(run_dir)


def resume_split(run_dir: Path, overrides: list[str], command_line: str):
    """Continue each unfinished part of a split population from its checkpoints (a part
    that had none starts anew); as :func:`run_split`."""
    from tatd3.launch import resumed_config

    plan = json.loads((run_dir / SPLIT).read_text())
    top = {"config": _top_config(run_dir), "step": 0, "episode_returns": []}
    raw = to_dict(resumed_config(top, run_dir, overrides))  # checks the overrides
    asked = any(o.startswith("train.threads=") for o in overrides)
    threads = raw["train"]["threads"] if asked and raw["train"]["threads"] else plan["threads"]
    raw["train"]["threads"] = threads
    jobs, names = [], []
    for g in plan["groups"]:
        state = _state(run_dir / g["dir"])
        if state == "finished" and not overrides:  # a larger budget extends finished parts
            continue
        how = overrides if state != "fresh" else None
        jobs.append((raw, run_dir, g["dir"], g["members"], plan["population"], command_line,
                     how, threads))  # fmt: skip
        names.append(g["dir"])
    if jobs:
        _spawn(run_dir, jobs, names)
    return gather(run_dir)


def gather(run_dir: Path) -> tuple[list[Path], list[dict | None], list[dict]]:
    """The members of every part, in member order: dirs, summaries, manifest entries."""
    from tatd3.run import read_population

    found = []
    for g in json.loads((run_dir / SPLIT).read_text())["groups"]:
        pop_dir = run_dir / g["dir"]
        entries = (
            read_population(pop_dir)["members"]
            if (pop_dir / "population.json").is_file()
            else [{"dir": "", "state": "failed", "reason": "never started"}] * len(g["members"])
        )
        found += [(i, pop_dir, e) for i, e in zip(g["members"], entries, strict=True)]
    found.sort(key=lambda f: f[0])
    dirs = [Path(os.path.normpath(pop_dir / e["dir"])) for _, pop_dir, e in found]
    summaries = [_summary(d) for d in dirs]
    return dirs, summaries, [e for _, _, e in found]


def _summary(run_dir: Path) -> dict | None:
    path = Path(run_dir) / "summary.json"
    return json.loads(path.read_text()) if path.is_file() else None


def _state(pop_dir: Path) -> str:
    """``finished``, ``checkpointed`` (it resumes) or ``fresh`` (no consistent checkpoint
    yet: it starts anew)."""
    from tatd3.run import POPULATION, read_population

    if not (pop_dir / POPULATION).is_file():
        return "fresh"
    manifest = read_population(pop_dir)
    if all(m["state"] != "running" for m in manifest["members"]) and manifest["step"] > 0:
        return "finished"
    return "checkpointed" if manifest["step"] > 0 else "fresh"


def _top_config(run_dir: Path) -> dict:
    """The population's config as the command composed it (``.hydra/config.yaml``)."""
    import yaml

    from tatd3.run import RunPaths

    path = RunPaths(run_dir).hydra / "config.yaml"
    if not path.is_file():
        raise UserError(f"{str(path)!r} does not exist; the population cannot be resumed")
    return yaml.safe_load(path.read_text())


def _spawn(run_dir: Path, jobs: list[tuple], names: list[str]) -> None:
    """Each part in a process of its own; a signal to this one stops each at a checkpoint."""
    from tatd3.launch import resume_command
    from tatd3.process import StopAtCheckpoint
    from tatd3.spawned import STOP_AT_CHECKPOINT, run_spawned

    titles = [f"tatd3-train-{n}" for n in names]
    codes, got = run_spawned(_part_main, jobs, titles, STOP_AT_CHECKPOINT)
    if got or 130 in codes:
        raise StopAtCheckpoint(f"stopped at a checkpoint (each population) in {run_dir}",
                               resume=resume_command(run_dir))  # fmt: skip
    if any(code != 0 for code in codes):
        raise RuntimeError(f"train: population processes exited with codes {codes}")


def _part_main(raw, run_dir, name, idx, pop_id, command_line, overrides, threads, parent):
    """A part's main (:func:`tatd3.spawned.population_child`), logging to its own
    ``train.log``. ``overrides`` None: it starts (anew); else it resumes with them."""
    from tatd3.spawned import population_child
    from tatd3.train_cli import job_log

    pop_dir = Path(run_dir) / name

    def body() -> None:
        with job_log(pop_dir):
            _train_part(from_dict(raw), Path(run_dir), pop_dir, idx, pop_id, command_line,
                        overrides)  # fmt: skip

    population_child(threads, parent, body)


def _train_part(config, run_dir, pop_dir, idx, pop_id, command_line, overrides) -> None:
    from tatd3.launch import resume_population, run_population
    from tatd3.population import member_configs, member_dir_name

    if overrides is not None:
        resume_population(pop_dir, overrides, command_line, resume_dir=run_dir, stacked=True)
        return
    every = member_configs(config)
    for i in idx:  # killed before its first checkpoint: its MLflow run closes, it starts anew
        member = run_dir / member_dir_name(i, every[i])
        if member.exists() and config.tracking.enabled:
            from tatd3.study_tracking import close_runs_of_dir

            close_runs_of_dir(config.tracking.uri, member, "killed before its first "
                              "checkpoint; the resume started it anew")  # fmt: skip
        shutil.rmtree(member, ignore_errors=True)
    run_population(config, pop_dir, command_line, only=idx, member_root=run_dir,
                   pop_id=pop_id, resume_dir=run_dir)  # fmt: skip

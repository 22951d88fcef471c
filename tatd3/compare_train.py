"""How ``tatd3 compare`` trains what its plan still needs: populations, one per core.

A population whose members each use one torch thread runs on one core. On a machine with C
cores the runs left are split into ``workers`` populations (``auto``: C over the runs' torch
threads), each in a process of its own, the costliest runs spread first so that the
populations end together; ``workers=1`` is one population in the compare's own process.
The split is written (``workers.json``) before anything trains, so a compare that is
stopped or killed goes on with the same populations from their checkpoints, whatever
``workers=`` the rerun gives, until they are done.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from tatd3 import command, notices
from tatd3.errors import UserError

SPLIT = "workers.json"


def unfinished(dirs: list[Path], runs) -> list[int]:
    """The runs (indices into ``dirs``) without their ``summary.json`` yet."""
    return [i for i in runs if not (dirs[i] / "summary.json").is_file()]


def train_runs(
    plan: dict, where: Path, dirs: list[Path], todo: list[int], command_line: str,
    workers: int | None, cluster: tuple[str, int] | None = None,
) -> None:  # fmt: skip
    """Train the plan's runs ``todo``: populations in progress (a compare stopped or killed
    before) go on first; what is left after them (arms added since) trains next. With
    ``cluster`` (a Ray head's address and its CPUs) each population is a task there
    (:mod:`tatd3.compare_ray`)."""
    # Torch comes in here, after the last refusal.
    from tatd3.process import interrupt_on_signals

    interrupt_on_signals(checkpoint=True)
    try:
        while todo:
            groups = _groups(plan, where, todo, workers, cluster)
            if cluster is not None:
                from tatd3.compare_ray import train_on_ray

                train_on_ray(plan, groups, dirs, command_line)
            elif len(groups) == 1:
                train_group(plan, Path(groups[0][0]), dirs, groups[0][1], command_line)
            else:
                _spawn(plan, groups, dirs, command_line)
            left = unfinished(dirs, todo)
            if left == todo:
                raise RuntimeError(f"compare: runs {left} did not finish")
            todo = left
    except KeyboardInterrupt:
        notices.status(f"tatd3 compare: stopped; it goes on with the same command ({where})")
        raise


def train_group(plan: dict, pop_dir: Path, dirs: list[Path], idx: list[int], command_line: str):
    """The runs ``idx`` as one population in ``pop_dir``, or the population in progress
    there, resumed. Runs that cannot share a population (arms that differ in a key every
    member shares, ``train.utd`` say) train as one population per such value, one after
    another, each in ``pop_dir/shape-<key>``."""
    from tatd3.sweep.plan_train import train_plan

    parts = [(pop_dir, idx)] if _in_progress(pop_dir) else _shape_parts(plan, pop_dir, idx)
    for where, part in parts:
        # Started before (a population here, or a run dir from a start killed before its
        # first checkpoint): what it left RUNNING in MLflow is closed as it starts anew.
        started = (where / "population.json").is_file() or any(dirs[i].exists() for i in part)
        train_plan(where, _training_plan(plan, part), [dirs[i] for i in part], _config,
                   [plan["runs"][i]["overrides"] for i in part], [], 0, started,
                   command_line)  # fmt: skip


def _config(overrides: list[str]):
    """A run's config, composed once a compare (:func:`tatd3.command.load_config_once`)."""
    return command.load_config_once(overrides)


def _shape_parts(plan: dict, pop_dir: Path, idx: list[int]) -> list[tuple[Path, list[int]]]:
    """``idx`` split by the values of the keys a population's members share, in plan order:
    ``[(pop_dir, idx)]`` where they all agree (unless that value's own folder holds a
    population in progress, from a start when they did not)."""
    from tatd3.sweep.plan_train import shape_groups

    configs = {i: _config(plan["runs"][i]["overrides"]) for i in idx}
    parts = shape_groups(pop_dir, idx, configs)
    if len(parts) == 1 and not _in_progress(parts[0][0]):
        return [(pop_dir, idx)]
    return parts


def _groups(
    plan: dict, where: Path, todo: list[int], workers: int | None, cluster: tuple | None
) -> list:
    """``[(population dir, run indices)]`` to train now: the populations in progress, else a
    new split of ``todo`` (recorded in ``workers.json``), else one population in ``where``.
    ``workers=auto`` is a population a core here, or a CPU's worth on ``cluster``."""
    from tatd3.checkpoint import write_json

    if _in_progress(where):  # one population in the compare's folder (workers=1)
        return [(str(where), todo)]
    split = json.loads((where / SPLIT).read_text()) if (where / SPLIT).is_file() else []
    going = [(d, [i for i in idx if i in todo]) for d, idx in split if _in_progress(Path(d))]
    if going:
        notices.status(f"compare: {len(going)} population(s) in progress go on ({where / SPLIT})")
        return going
    configs = [_config(plan["runs"][i]["overrides"]) for i in todo]
    threads = max(c.train.threads for c in configs) or 1  # 0 (every core): one a population
    cores = cluster[1] if cluster else len(os.sched_getaffinity(0))
    k = min(workers or max(1, cores // threads), len(todo))
    chosen = "workers=auto" if workers is None else f"workers={workers}"
    on = f" on the Ray cluster at {cluster[0]}" if cluster else ""
    unit = "CPU(s)" if cluster else "core(s)"
    if k == 1:
        here = "a Ray task" if cluster else "this process"
        print(f"training {len(todo)} run(s) as one population in {here} ({chosen}: "
              f"{cores} {unit}{on}, {threads} torch thread(s) a run)", flush=True)  # fmt: skip
        return [(str(where), todo)]
    costs = {i: c.agent.batch_size * c.train.total_steps for i, c in zip(todo, configs)}
    parts: list[list[int]] = [[] for _ in range(k)]
    for i in sorted(todo, key=lambda i: -costs[i]):  # costliest first, to the lightest part
        min(parts, key=lambda p: sum(costs[j] for j in p)).append(i)
    first = len(split)
    groups = [(str(where / f"pop{first + g}"), sorted(p)) for g, p in enumerate(parts)]
    write_json(where / SPLIT, [*split, *groups])
    sizes = " + ".join(str(len(p)) for _, p in groups)
    each = "a Ray task" if cluster else "a process"
    print(f"training {len(todo)} runs as {k} populations ({sizes}), {each} and "
          f"{threads} torch thread(s) each ({chosen}: {cores} {unit}{on})", flush=True)  # fmt: skip
    return groups


def _in_progress(pop_dir: Path) -> bool:
    """:func:`tatd3.run.population_in_progress`, imported when first needed (it brings numpy
    and the checkpoint code, which a refused compare never loads)."""
    from tatd3.run import population_in_progress

    return population_in_progress(pop_dir)


def _spawn(plan: dict, groups: list, dirs: list[Path], command_line: str) -> None:
    """Each group in a process of its own; a signal to the compare stops each at a
    checkpoint, and the compare stops when they have."""
    from tatd3.process import StopAtCheckpoint
    from tatd3.spawned import STOP_AT_CHECKPOINT, run_spawned

    jobs = [(plan, Path(d), dirs, idx, command_line, group_threads(plan, idx))
            for d, idx in groups]  # fmt: skip
    names = [f"tatd3-compare-{Path(d).name}" for d, _ in groups]
    codes, got = run_spawned(_group_main, jobs, names, STOP_AT_CHECKPOINT)
    if got or 130 in codes:
        raise StopAtCheckpoint("stopped at a checkpoint (each population)")
    if any(code != 0 for code in codes):
        raise RuntimeError(f"compare: population processes exited with codes {codes}")


def group_threads(plan: dict, idx: list[int]) -> int:
    """The torch threads of the population of runs ``idx``: their largest ``train.threads``
    (0, every core: one)."""
    return max(_config(plan["runs"][i]["overrides"]).train.threads
               for i in idx) or 1  # fmt: skip


def _group_main(plan, pop_dir, dirs, idx, command_line, threads, parent) -> None:
    """A spawned population's main (:func:`tatd3.spawned.population_child`)."""
    from tatd3.spawned import population_child

    population_child(threads, parent, lambda: train_group(plan, pop_dir, dirs, idx, command_line))


def _training_plan(plan: dict, todo: list[int]) -> dict:
    """What :func:`tatd3.sweep.plan_train.train_plan` reads of a plan, for the runs to train."""
    from tatd3.population import check_shared, new_population_id

    configs = [_config(plan["runs"][i]["overrides"]) for i in todo]
    try:
        check_shared(configs)
        together = len(configs) > 1
    except UserError:
        together = False  # arms that differ in a shape: one after another
    return {
        "id": new_population_id(),
        "together": together,
        "names": [f"{plan['name']}/{plan['runs'][i]['dir']}" for i in todo],
        "costs": [c.agent.batch_size * c.train.total_steps for c in configs],
        "test_episodes": 0,
    }

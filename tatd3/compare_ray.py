"""``tatd3 compare ... launcher=ray``: the compare's populations as Ray tasks, one task a
population, on a cluster's nodes.

The compare's folder (``out=``) is one that every node mounts at the same path: each task
trains its population there, so the head reads every run for the table, a later compare
reuses them as it reuses local ones, and a task that Ray starts again elsewhere after its
node is lost goes on from its population's checkpoints there. The tracking store is one every
node reaches (an MLflow server or a database), or none. As for a sweep on Ray
(:mod:`tatd3.sweep.ray_launcher`), no password travels in a task's arguments: each node's
environment supplies it.
"""

from __future__ import annotations

import contextlib
import os
import time
from pathlib import Path

# Each start of a population's task adds a line here: the node and when (a lost node's
# population shows two).
NODES = "ray_nodes.txt"


@contextlib.contextmanager
def cluster(opts: dict, probe):
    """``launcher=ray``: the head's address and the cluster's CPUs while the command runs
    (None for ``launcher=local``), after checking that every node can write ``out=`` (made
    absolute in ``opts``: the same path on every node) and that ``probe()``'s tracking store
    is one they reach; disconnected at the end. Nothing is created."""
    from tatd3.sweep.ray_launcher import (
        check_launcher_name,
        check_remote_tracking,
        connect,
        probe_nodes,
        ray_head,
    )

    if not check_launcher_name(opts["launcher"]):
        yield None
        return
    check_remote_tracking(probe())
    address = ray_head(opts["ray.address"])
    out = Path(opts["out"]).resolve()
    opts["out"] = str(out)
    there = next(p for p in [out, *out.parents] if p.exists())  # what a node must have now
    import ray

    connect(address)
    try:
        probe_nodes(there, None, key="out")
        yield address, int(ray.cluster_resources().get("CPU", 1))
    finally:
        ray.shutdown()


def train_on_ray(plan: dict, groups: list, dirs: list[Path], command_line: str) -> None:
    """Each ``(population dir, run indices)`` of ``groups`` as a Ray task of its runs' torch
    threads in CPUs (retried on another node where its node is lost); Ctrl-C or SIGTERM
    cancels them, and a rerun goes on from their checkpoints."""
    from tatd3.compare_train import group_threads
    from tatd3.masking import mask_text

    sent = _without_passwords(plan)
    run_tasks([(f"tatd3-compare-{plan['name']}-{Path(d).name}", group_threads(plan, idx),
                _population, (sent, d, dirs, idx, mask_text(command_line)))
               for d, idx in groups])  # fmt: skip


def run_tasks(calls: list[tuple]) -> list:
    """Each ``(name, threads, fn, args)`` as a Ray task of ``threads`` CPUs that runs
    ``fn(*args)`` with that many torch threads and its output masked (retried on another
    node where its node is lost); their results, in order. Ctrl-C or SIGTERM cancels them."""
    import ray

    from tatd3.sweep.ray_launcher import wait_for

    task = ray.remote(max_retries=3)(_task)
    refs = [task.options(name=name, num_cpus=threads).remote(fn, args, threads)
            for name, threads, fn, args in calls]  # fmt: skip
    lost = wait_for(refs, "Ray")  # a cancel stops (or kills) each: a rerun goes on from checkpoints
    if lost:
        raise RuntimeError(f"{len(lost)} Ray task(s) lost ({', '.join(lost)}); the same "
                           "command goes on from their checkpoints")  # fmt: skip
    return ray.get(refs)


def _without_passwords(plan: dict) -> dict:
    """The plan as the tasks get it: no password in a URI among its overrides."""
    from tatd3.sweep.ray_launcher import overrides_without_passwords as clean

    return {**plan, "common": clean(plan["common"]),
            "runs": [{**r, "overrides": clean(r["overrides"])} for r in plan["runs"]]}  # fmt: skip


def _task(fn, args: tuple, threads: int):
    """A Ray task's main: ``fn(*args)`` on ``threads`` torch threads, its output masked."""
    from tatd3 import notices
    from tatd3.config import register_configs
    from tatd3.masking import masked_console
    from tatd3.process import limit_threads

    limit_threads(threads)
    register_configs()
    notices.show_on_console()
    with masked_console():
        return fn(*args)


def _population(plan: dict, pop_dir: str, dirs: list[Path], idx: list[int],
                command_line: str) -> None:  # fmt: skip
    """The population ``idx`` trained (or resumed) in ``pop_dir``, its node written down."""
    from tatd3.compare_train import train_group

    _note_node(Path(pop_dir))
    train_group(plan, Path(pop_dir), dirs, idx, command_line)


def _note_node(folder: Path) -> None:
    """A line in ``folder``'s :data:`NODES`: this task's node, when, and its pid."""
    import ray

    node = ray.get_runtime_context().get_node_id()
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / NODES, "a") as f:
        f.write(f"{node} {time.strftime('%Y-%m-%dT%H:%M:%S')} pid {os.getpid()}\n")


def _validation(where: Path, *args):
    """A validation's :func:`tatd3.sweep.plan_train.train_plan` in ``where``, its node noted."""
    from tatd3.sweep.plan_train import train_plan

    _note_node(where)
    return train_plan(where, *args)


def train_plan_on_ray(
    where: Path, plan: dict, dirs: list[Path], make_config, run_overrides: list[list[str]],
    overrides: list[str], chunk: int, resumed: bool, command_line: str,
) -> list[dict | None]:  # fmt: skip
    """:func:`tatd3.sweep.plan_train.train_plan` (a validation's population) as one Ray task, in
    ``where`` (under ``out=``, which every node mounts at the same path, as it does the
    folders of the runs it reuses); every run's summary, read back here."""
    from tatd3.masking import mask_text
    from tatd3.sweep.plan_train import tested_summaries
    from tatd3.sweep.ray_launcher import overrides_without_passwords as clean

    threads = max(make_config(ov).train.threads for ov in run_overrides) or 1
    absolute = [d.resolve() for d in dirs]
    args = (where.resolve(), plan, absolute, make_config, [clean(ov) for ov in run_overrides],
            clean(overrides), chunk, resumed, mask_text(command_line))  # fmt: skip
    run_tasks([(f"tatd3-validate-{where.name}", threads, _validation, args)])
    return tested_summaries(dirs, plan["test_episodes"])

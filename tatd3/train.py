"""Training entry points: ``train(config, run_dir, report=...) -> summary``, and
``train_population``.

``tatd3 train`` and every sweep trial call :func:`train`. It collects experience, updates
the agent, evaluates every ``train.eval_every`` steps (calling ``report(progress)`` so a
sweep can prune), checkpoints and writes ``summary.json``. :func:`train_population` runs
the same loop (:class:`tatd3.trainer.Trainer`) for P members in lockstep.
"""

from __future__ import annotations

from pathlib import Path

from tatd3.config import Config
from tatd3.errors import NonFiniteError, StopTraining
from tatd3.logger import NullLogger, RunLogger
from tatd3.member import Member, MemberState, Report, write_resolved_config
from tatd3.run import CLOSED_STATES, POPULATION, RunPaths, read_population, write_population
from tatd3.trainer import Hooks, Trainer


def train(
    config: Config,
    run_dir: Path,
    report: Report | None = None,
    logger: RunLogger | None = None,
    resume: bool = False,
    status: bool = False,
    resume_command: str | None = None,
) -> dict:
    """Run one training run in ``run_dir`` and return its ``summary.json`` contents.

    ``report(progress)`` (a :class:`tatd3.member.Progress`) is called after every
    evaluation; it may raise
    :class:`StopTraining` to end the run early. With ``resume=True`` the run continues
    from ``run_dir/checkpoints/latest.pt`` and ends exactly where an uninterrupted run
    would have. ``resume_command``: what a stop at a checkpoint tells the user to run.
    """
    logger = logger or NullLogger()
    try:
        member = Member(0, config, run_dir, report, logger)
        trainer = Trainer([member], status=status, hooks=Hooks(resume_command=resume_command))
        if resume:
            trainer.load()
        else:
            write_resolved_config(member.config, RunPaths(run_dir).config)  # auto resolved
        summary = trainer.run()[0]
    except KeyboardInterrupt:
        logger.finish("KILLED", error="interrupted")
        raise
    except BaseException as exc:
        logger.finish("FAILED", error=f"{type(exc).__name__}: {exc}")
        raise
    # The trainer has closed the run as its member ended: one that did not finish is raised.
    if member.state is MemberState.FAILED:
        raise NonFiniteError(member.reason)
    if member.state is MemberState.STOPPED:
        raise StopTraining(member.reason)
    return summary


def train_population(
    configs: list[Config],
    population_dir: Path,
    run_dirs: list[Path],
    reports: list[Report | None] | None = None,
    loggers: list[RunLogger] | None = None,
    resume: bool = False,
    status: bool = False,
    resume_command: str | None = None,
    stacked: bool = False,
) -> list[dict]:
    """Train P members in lockstep in one process; return their summaries (``stacked``: a
    part of a larger population, computing as one even with one member).

    Member p writes a normal run directory ``run_dirs[p]`` (checkpoints in the solo format,
    so each resumes, evaluates and publishes on its own) and has its own tracker. The
    population's ``population.json`` in ``population_dir`` says which checkpoint step is
    consistent across members; ``resume=True`` continues all of them from it exactly.
    A member whose ``report`` raises :class:`StopTraining` stops (its run closes KILLED)
    while the others go on.
    """
    from tatd3.population import check_shared

    check_shared(configs)
    members = _members(configs, run_dirs, reports, loggers)
    # Members that had finished, stopped or failed before this resume: whatever goes wrong
    # now, their runs keep the status they had (a failed resume is not theirs to report).
    closed = _closed_members(Path(population_dir)) if resume else set()

    try:
        hooks = Hooks(resume_command=resume_command)
        trainer = Trainer(members, Path(population_dir), status=status, hooks=hooks,
                          stacked=stacked)  # fmt: skip
        if resume:
            trainer.load()
            closed &= {m.index for m in members if m.done}  # an extended one trains again
        else:
            for m in members:
                write_resolved_config(m.config, m.paths.config)
            write_population(Path(population_dir), members, 0)
        summaries = trainer.run()
        write_population(Path(population_dir), members, trainer.step)
    except KeyboardInterrupt:
        _close(members, closed, "KILLED", "interrupted")
        raise
    except BaseException as exc:
        _close(members, closed, "FAILED", f"{type(exc).__name__}: {exc}")
        raise
    return summaries


def _members(
    configs: list[Config],
    run_dirs: list[Path],
    reports: list[Report | None] | None,
    loggers: list[RunLogger] | None,
) -> list[Member]:
    p = len(configs)
    reports = reports or [None] * p
    loggers = loggers or [NullLogger() for _ in range(p)]
    return [
        Member(i, c, d, r, lg)
        for i, (c, d, r, lg) in enumerate(zip(configs, run_dirs, reports, loggers, strict=True))
    ]


def _close(members: list[Member], closed: set[int], status: str, error: str) -> None:
    """After a fault: the runs still open close with ``status``; those closed before the
    resume (``closed``) are left as they were."""
    for m in members:
        if m.index in closed:
            if not m.done:  # not loaded yet: load() would have left it
                m.logger.leave()
        elif not m.done:
            m.logger.finish(status, error=error)


def _closed_members(population_dir: Path) -> set[int]:
    """The members a population's manifest records as finished, stopped or failed."""
    if not (population_dir / POPULATION).is_file():
        return set()
    entries = read_population(population_dir)["members"]
    return {i for i, e in enumerate(entries) if e["state"] in CLOSED_STATES}

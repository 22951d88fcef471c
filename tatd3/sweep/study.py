"""Optuna studies and their storage: RDB (sqlite file or PostgreSQL), counts, best trials."""

from __future__ import annotations

import contextlib
import fcntl
import inspect
import os
import time
import warnings
from datetime import datetime
from typing import TYPE_CHECKING

import optuna

from tatd3.errors import UserError
from tatd3.masking import mask_text, mask_uri, mask_value, sqlite_file
from tatd3.process import uninterrupted
from tatd3.sweep.pruning import make_pruner
from tatd3.sweep.spec_checks import make_sampler

if TYPE_CHECKING:
    from tatd3.sweep.objective import SweepContext

DEFAULT_STORAGE = "sqlite:///optuna.db"  # beside mlflow.db, in the working directory
FINISHED = (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED)

# Optuna marks some of what we use as experimental (set_metric_names, enqueue_trial's user
# attrs); we rely on them on purpose.
warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)


class UninterruptedRDBStorage(optuna.storages.RDBStorage):
    """Optuna's RDB storage whose calls a Ctrl-C or SIGTERM does not cut in half
    (``tatd3.process.uninterrupted``): an interrupted sqlite write keeps the file locked, and
    the interrupted trial could not be failed and queued again. It is also the Optuna sink
    of masking: every user and system attr it writes has its passwords masked."""


_RDB = optuna.storages.RDBStorage
for _name in {
    name
    for klass in _RDB.__mro__
    for name, value in vars(klass).items()
    if not name.startswith("_") and inspect.isfunction(value)
}:
    setattr(UninterruptedRDBStorage, _name, uninterrupted()(getattr(_RDB, _name)))


def _masking(method):
    def set_attr(self, owner_id: int, key: str, value) -> None:
        method(self, owner_id, key, mask_value(value))

    return set_attr


for _name in (
    "set_study_user_attr",
    "set_study_system_attr",
    "set_trial_user_attr",
    "set_trial_system_attr",
):
    setattr(UninterruptedRDBStorage, _name, _masking(getattr(UninterruptedRDBStorage, _name)))


def make_storage(url: str) -> optuna.storages.RDBStorage:
    """The study's RDB storage. Workers watch their trials themselves (a ``last_seen``
    mark, :func:`tatd3.sweep.population.recover_dead_trials`), so it runs no heartbeats."""
    engine_kwargs = {"connect_args": {"timeout": 60}} if url.startswith("sqlite") else {}
    if url.startswith("postgresql"):
        engine_kwargs = {"pool_pre_ping": True}
    for attempt in range(3):
        try:
            with _creating(url):
                return UninterruptedRDBStorage(url, engine_kwargs=engine_kwargs)
        except Exception as exc:
            if attempt < 2 and _lost_creation_race(exc):
                time.sleep(0.5)  # another worker made the tables meanwhile: open them
                continue
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise UserError(
                f"storage={mask_uri(url)!r} cannot be opened ({mask_text(first)[:160]})"
            ) from None


@contextlib.contextmanager
def _creating(url: str):
    """Workers started together on a new sqlite file make its tables one at a time (an
    exclusive lock on its folder while the storage opens): two at once both create them,
    and the second fails (``UNIQUE constraint failed: alembic_version``)."""
    path = sqlite_file(url)
    folder = path.resolve().parent if path is not None else None
    if folder is None or not folder.is_dir():
        yield
        return
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # a folder this user cannot open: sqlite will say what is wrong
        yield
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # closing lets the lock go


def _lost_creation_race(exc: Exception) -> bool:
    """The error of a storage whose tables another process created at the same moment (a
    new PostgreSQL database)."""
    text = str(exc).lower()
    return "alembic_version" in text or "already exists" in text or "duplicate key" in text


def create_study(ctx: SweepContext, worker: int = 0) -> optuna.Study:
    """Create the study (or load it: a rerun resumes) with this worker's sampler."""
    storage = make_storage(ctx.storage_url)
    return optuna.create_study(
        study_name=ctx.study_name,
        storage=storage,
        sampler=make_sampler(ctx.spec.sampler, worker),
        pruner=make_pruner(ctx.spec.pruner),
        direction=ctx.spec.direction,
        load_if_exists=True,
    )


def load_study(storage_url: str, name: str) -> optuna.Study:
    """Load an existing study, or a one-line error listing the studies that exist."""
    path = sqlite_file(storage_url)
    if path is not None and not path.is_file():  # opening it would create an empty one
        raise UserError(
            f"study={name!r} not found: storage={mask_uri(storage_url)!r} does not exist; "
            f"allowed: the storage= a sweep wrote (default {DEFAULT_STORAGE}, relative to the "
            "directory the command runs in)"
        )
    storage = make_storage(storage_url)
    names = [s.study_name for s in optuna.get_all_study_summaries(storage)]
    if name not in names:
        raise UserError(
            f"study={name!r} not found in {mask_uri(storage_url)}; "
            f"studies there: {', '.join(names) or 'none'}"
        )
    return optuna.load_study(study_name=name, storage=storage)


def retried_numbers(trials: list[optuna.trial.FrozenTrial]) -> set[int]:
    """Numbers of failed trials that were re-queued (by a heartbeat or a Ctrl-C)."""
    numbers: set[int] = set()
    for t in trials:
        numbers.update(t.system_attrs.get("retry_history", []))
        if "retry_of" in t.user_attrs:
            numbers.add(int(t.user_attrs["retry_of"]))
    return numbers


def count_trials(trials: list[optuna.trial.FrozenTrial]) -> dict[str, int]:
    """done (complete + pruned + failed for good), running, waiting, pruned, failed, retried."""
    retried = retried_numbers(trials)
    states = optuna.trial.TrialState
    failed_for_good = [t for t in trials if t.state == states.FAIL and t.number not in retried]
    return {
        "complete": sum(t.state == states.COMPLETE for t in trials),
        "pruned": sum(t.state == states.PRUNED for t in trials),
        "failed": len(failed_for_good),
        "retried": len(retried),
        "running": sum(t.state == states.RUNNING for t in trials),
        "waiting": sum(t.state == states.WAITING for t in trials),
        "done": sum(t.state in FINISHED for t in trials) + len(failed_for_good),
    }


def best_table(study: optuna.Study, top: int) -> list[dict]:
    """Finished trials, best first: the COMPLETE ones ranked by value, then the PRUNED ones
    (the latest rung first). Only a COMPLETE trial has a
    ``value``: Optuna stores a pruned trial's last report as its value, an early rung's
    measure that must not rank beside a finished one, so a pruned row has ``value`` None,
    that report as ``pruned_value`` and the step it stopped at as ``rung``."""
    states = optuna.trial.TrialState
    trials = [t for t in study.get_trials(deepcopy=False) if t.state in FINISHED]
    complete = [t for t in trials if t.state == states.COMPLETE and t.value is not None]
    reverse = study.direction == optuna.study.StudyDirection.MAXIMIZE
    ranked = sorted(complete, key=lambda t: t.value, reverse=reverse)
    pruned = sorted(
        (t for t in trials if t.state == states.PRUNED),
        key=lambda t: -(t.last_step if t.last_step is not None else -1),
    )
    rows = []
    for t in (ranked + pruned)[:top]:
        duration = (t.datetime_complete - t.datetime_start).total_seconds() if t.duration else None
        is_pruned = t.state == states.PRUNED
        rows.append(
            {
                "trial": t.number,
                "value": t.value if t.state == states.COMPLETE else None,
                "state": t.state.name,
                "pruned_value": t.value if is_pruned else None,
                "rung": t.last_step if is_pruned else None,
                "duration_s": duration,
                "params": dict(t.params),
                "overrides": list(t.user_attrs.get("overrides", [])),
                # PBT members: the values their lineage trained with, and where they ended.
                "schedule": t.user_attrs.get("schedule"),
                "final_params": t.user_attrs.get("final_params"),
            }
        )
    return rows


def requeue_trial(
    study: optuna.Study, number: int, params: dict, max_retry: int | None = None
) -> None:
    """Queue a failed trial's params again, once (with its seeds: see TrialSlots), unless
    the trial it stands for (its ``seed_trial``) has been queued ``max_retry`` times (the
    spec's ``max_retry``; None: the study's spec says)."""
    trials = study.get_trials(deepcopy=False)
    if number in retried_numbers(trials):
        return
    failed = next((t for t in trials if t.number == number), None)
    root = failed.user_attrs.get("seed_trial", number) if failed is not None else number
    if max_retry is None:
        max_retry = int(study.user_attrs.get("spec", {}).get("max_retry", 3))
    retries = sum(
        1
        for t in trials
        if t.user_attrs.get("retry_of") is not None and t.user_attrs.get("seed_trial") == root
    )
    if retries >= max_retry:
        return
    study.enqueue_trial(
        params, user_attrs={"retry_of": number, "seed_trial": root}, skip_if_exists=False
    )


def fail_unclaimed_trials(study: optuna.Study, grace: float) -> list[int]:
    """Fail the RUNNING trials that no worker has claimed (no ``worker_pid``) within ``grace``
    seconds of their start, and queue each again once; return their numbers.

    A worker killed between Optuna's ``ask`` and the objective's first lines leaves such a
    trial: it may have no heartbeat yet (Optuna's stale check passes it by) and no pid (nor
    does :func:`tatd3.sweep.population.recover_dead_trials`), so it would stay RUNNING and
    the other workers, counting it as one of the last trials, would wait on it for ever.
    """
    now, failed = datetime.now(), []
    for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,)):
        if {"worker_pid", "pbt_member"} & t.user_attrs.keys() or t.datetime_start is None:
            continue  # claimed (a PBT member's trial runs in its PBT process, without a pid)
        if (now - t.datetime_start).total_seconds() <= grace:
            continue
        if fail_and_requeue(study, t):  # not if claimed, or failed by another, meanwhile
            failed.append(t.number)
    return failed


def fail_and_requeue(
    study: optuna.Study, t: optuna.trial.FrozenTrial, max_retry: int | None = None
) -> bool:
    """Fail RUNNING trial ``t`` and queue its params again (:func:`requeue_trial`); False,
    and nothing queued, where it was told meanwhile (by another worker, say)."""
    try:
        study.tell(t.number, state=optuna.trial.TrialState.FAIL)
    except (RuntimeError, ValueError):
        return False
    requeue_trial(study, t.number, t.params, max_retry)
    return True


def note_continued(study: optuna.Study, dead: int, step: int | None, new: int) -> bool:
    """optuna-dashboard's note on trial ``dead`` (FAIL: its worker stopped), which trial
    ``new`` continued from its checkpoint at ``step`` (None: ran again from the start, the
    stop came before its first checkpoint): a reader of the dashboard sees what became of it.
    Without optuna-dashboard installed, nothing (``new``'s ``retry_of`` and ``continued_from``
    user attrs say the same). True when a note was written (not one already there)."""
    try:
        from optuna_dashboard import save_note
        from optuna_dashboard._note import get_note_from_system_attrs
    except ImportError:
        return False
    frozen = next((t for t in study.get_trials(deepcopy=False) if t.number == dead), None)
    if frozen is None:
        return False
    if step is None:
        body = (
            f"Stopped before its first checkpoint; trial {new} ran its params again from the "
            "start. FAIL here means only that its worker stopped."
        )
    else:
        body = (
            f"Stopped at step {step}, continued as trial {new} from its checkpoint: no work "
            "was lost. FAIL here means only that its worker stopped."
        )
    system = study._storage.get_study_system_attrs(study._study_id)
    if get_note_from_system_attrs(system, frozen._trial_id)["body"] == body:
        return False
    save_note(optuna.trial.Trial(study, frozen._trial_id), body)
    return True


def note_all_continued(study: optuna.Study) -> int:
    """:func:`note_continued` for every trial that retried another (a study run before the
    notes existed, the published one); how many notes it wrote."""
    written = 0
    for t in study.get_trials(deepcopy=False):
        cont = t.user_attrs.get("continued_from")
        if cont:
            written += note_continued(study, int(cont["trial"]), int(cont["step"]), t.number)
        elif (
            t.user_attrs.get("retry_of") is not None and t.state != optuna.trial.TrialState.RUNNING
        ):
            written += note_continued(study, int(t.user_attrs["retry_of"]), None, t.number)
    return written


def trial_seeds(study: optuna.Study) -> set[int]:
    """Every seed a trial of ``study`` trained on: its ``seeds`` user attr, or, for a trial
    from before trials recorded it, the seeds either layout gives it (a population's slot
    ``seed_trial * 1000 + s``, one after another ``s``, from its ``train.seed=`` override)."""
    per_trial = int(study.user_attrs.get("spec", {}).get("seeds_per_trial", 1))
    used: set[int] = set()
    for t in study.get_trials(deepcopy=False):
        if "seeds" in t.user_attrs:
            used.update(int(s) for s in t.user_attrs["seeds"])
            continue
        base = 0
        for o in t.user_attrs.get("overrides", []):
            key, _, value = o.lstrip("+").partition("=")
            if key == "train.seed" and value.lstrip("-").isdigit():
                base = int(value)
        root = int(t.user_attrs.get("seed_trial", t.number))
        used.update(base + s for s in range(per_trial))
        used.update(slot_seeds(base, root, per_trial))
    return used


def slot_seeds(base: int, root: int, per_trial: int) -> list[int]:
    """The seeds a population sweep gives trial ``root`` (a retried trial keeps its root)."""
    return [base + root * 1000 + s for s in range(per_trial)]


def fresh_seeds(study: optuna.Study, n: int, first: int = 1000) -> list[int]:
    """``n`` consecutive seeds from ``first`` on, in steps of 1000, of which no trial of
    ``study`` trained on any: a validation on a trial's own seeds would replay the runs that
    selected it."""
    used = trial_seeds(study)
    while used.intersection(range(first, first + n)):
        first += 1000
    return list(range(first, first + n))

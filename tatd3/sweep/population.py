"""Sweep workers: a worker trains P trial members in lockstep as one stacked agent (P = 1:
one trial at a time, its ``seeds_per_trial`` seeds in lockstep).

Each free slot gets a trial from ``study.ask()`` (Optuna's ask-and-tell); every evaluation
is reported; a pruned trial is told PRUNED and a finished one COMPLETE, and its slots are
refilled at once with newly asked trials (fresh agent rows, fresh buffers, new seeds) until
the study has ``n_trials``. With ``seeds_per_trial: S`` a trial holds S slots and reports
the mean of its seeds' evaluations.

Ask-and-tell runs no heartbeats, so each worker records its host, pid and a ``last_seen``
time on its running trials; a starting worker fails the RUNNING trials of dead workers and
queues each again once with the same params (:func:`recover_dead_trials`).
"""

from __future__ import annotations

import math
import os
import socket
import time
from pathlib import Path

import optuna

from tatd3 import notices, phases
from tatd3.errors import UnreachedMeasure
from tatd3.member import Member, MemberState, write_resolved_config
from tatd3.progress import Progress
from tatd3.sweep.checkpoint_store import MLFLOW, copy_to_store, fetch_from_mlflow, store_path
from tatd3.sweep.measures import Measure, frame_budget
from tatd3.sweep.objective import (
    TRACKING_RETRY_S,
    SweepContext,
    trial_overrides,
    trial_tags,
    trial_value,
)
from tatd3.sweep.study import (
    count_trials,
    create_study,
    fail_and_requeue,
    fail_unclaimed_trials,
    note_continued,
    requeue_trial,
    slot_seeds,
)
from tatd3.tracking import TrackingUnavailable, make_logger
from tatd3.trainer import Hooks, Trainer

STALE_SECONDS = 300  # a trial of another host whose worker was not seen for this long is dead
SEEN_EVERY = 30.0


class TrialSlots:
    """One trial's S seeds in the population: reports their mean, tells Optuna at the end."""

    def __init__(self, ctx: SweepContext, study: optuna.Study, trial: optuna.Trial) -> None:
        self.ctx, self.study, self.trial = ctx, study, trial
        spec = ctx.spec
        self.params = {key: dist.suggest(trial) for key, dist in spec.params.items()}
        self.overrides = trial_overrides(ctx, self.params)
        for key, value in (
            ("overrides", list(self.overrides)),
            ("worker_pid", os.getpid()),
            ("worker_host", socket.gethostname()),
            ("last_seen", time.time()),
            *([("worker_node", ctx.node)] if ctx.node else []),
            *([("ray_job", ctx.ray_job)] if ctx.ray_job else []),
        ):
            trial.set_user_attr(key, value)
        base = ctx.make_config(self.overrides)
        self.members: list[Member] = []
        self.measure = Measure.of(spec)
        # Per step, each seed's value so far; a seed's latest value stands for it once it
        # has finished (an episode budget ends seeds at different steps).
        self.pending: dict[int, dict[int, float]] = {}
        self.latest: dict[int, float] = {}
        self.state: str | None = None  # COMPLETE, PRUNED or FAIL once told
        self.pruned = False
        self.ask_pruner: int | None = None  # the step of a report the pruner has not seen
        self.pruned_at: int | None = None
        # A re-queued trial keeps the seeds of the trial it retries, and continues from its
        # last checkpoint when there is one (see warm_start).
        root = int(trial.user_attrs.get("seed_trial", trial.number))
        trial.set_user_attr("seed_trial", root)
        self.seeds = slot_seeds(base.train.seed, root, spec.seeds_per_trial)
        trial.set_user_attr("seeds", self.seeds)  # so that a validation's seeds are fresh
        self.warm: tuple[int, list[dict]] | None = self._checkpoints_to_continue()
        retried = trial.user_attrs.get("retry_of")
        if self.warm is None and retried is not None:  # stopped before its first checkpoint
            note_continued(study, int(retried), None, trial.number)

    def _run_dir(self, number: int, seed: int):
        ctx = self.ctx
        return ctx.out_dir / ctx.study_name / f"trial_{number:04d}" / f"seed_{seed}"

    def _stored(self, number: int, seed: int, name: str) -> Path:
        """A trial's checkpoint file ``name`` here, else in the sweep's checkpoint store (a
        retry on another machine than the trial's)."""
        local = self._run_dir(number, seed) / "checkpoints" / name
        store = self.ctx.checkpoint_store
        if local.is_file() or store is None:
            return local
        if store == MLFLOW:
            return fetch_from_mlflow(self.ctx, number, seed, name) or local
        return store_path(store, self.ctx.study_name, number, seed, name)

    def _checkpoints_to_continue(self) -> tuple[int, list[dict]] | None:
        """The newest checkpoints of the trials this one retries (a chain of retries), as
        (trial number, one state per seed at one step); None when there are none."""
        from tatd3.run import load_state

        number = self.trial.user_attrs.get("retry_of")
        by_number = None
        while number is not None:
            paths = [self._stored(int(number), seed, "latest.pt") for seed in self.seeds]
            if all(p.is_file() for p in paths):
                states = [load_state(p) for p in paths]
                if len({int(st["step"]) for st in states}) == 1:
                    return int(number), states
            if by_number is None:
                by_number = {t.number: t for t in self.study.get_trials(deepcopy=False)}
            before = by_number.get(int(number))
            number = before.user_attrs.get("retry_of") if before is not None else None
        return None

    def warm_start(self, trainer) -> None:
        """Continue a retried trial's members from their checkpoints: their state, their
        evaluations logged again to the new runs and reported again to the pruner."""
        if self.warm is None:
            return
        import shutil

        number, states = self.warm
        self.warm = None
        for m, state in zip(self.members, states, strict=True):
            m.load(state, trainer.agent)
            trainer.put_on_grid(m)  # the loaded next_checkpoint counts the member's steps
            best = self._stored(number, m.config.train.seed, "best.pt")
            if best.is_file():
                m.paths.checkpoints.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(best, m.paths.best)
            for e in m.evals:
                m.logger.log_metrics({"eval/mean": e["mean"], "eval/std": e["std"]}, e["env_step"])
            m.logger.set_tags({"continued_from": f"trial {number} at step {m.step}"})
        step = int(states[0]["step"])
        self.trial.set_user_attr("continued_from", {"trial": number, "step": step})
        note_continued(self.study, number, step, self.trial.number)
        by_step: dict[int, list[float]] = {}
        for m in self.members:
            for s, value in _values_so_far(self.measure, m):
                by_step.setdefault(s, []).append(value)
        for s, values in sorted(by_step.items()):
            self.trial.report(self.measure.across(values), s)
        if by_step and self.trial.should_prune():
            self.pruned = True
            self.pruned_at = max(by_step)
            self.stop_rest()

    def make_members(self, slots: list[int]) -> list[Member]:
        ctx = self.ctx
        self.trial.set_user_attr("population_slot", slots[0])
        for slot, seed in zip(slots, self.seeds, strict=True):
            config = ctx.make_config(
                [
                    *self.overrides,
                    f"train.seed={seed}",
                    f"train.threads={ctx.threads}",
                    "train.progress=false",
                ]
            )
            run_dir = self._run_dir(self.trial.number, seed)
            tags = {
                **trial_tags(ctx, self.trial.number, seed, self.params),
                "population_slot": str(slot),
            }
            logger = make_logger(
                config, run_dir, tags=tags, retry_s=TRACKING_RETRY_S, experiment=ctx.experiment
            )
            if logger.run_id is not None:
                self.trial.set_user_attr(f"mlflow_run_id_seed{seed}", logger.run_id)
                if seed == self.seeds[0]:
                    self.trial.set_user_attr("mlflow_run_id", logger.run_id)
            report = _seed_report(self, len(self.members), frame_budget(config))
            self.members.append(Member(slot, config, run_dir, report, logger))
        return self.members

    def report(self, seed: int, progress: Progress, budget: int) -> None:
        """Seed ``seed`` evaluated: once every seed still training has at this step, report
        the objective so far across the seeds (their mean, or the spec's quantile)."""
        value = self.measure.value(progress, budget)
        if value is None:
            return
        step = progress.step
        values = self.pending.setdefault(step, {})
        values[seed] = self.latest[seed] = value
        ready = all(i in values or (m.done and i in self.latest)
                    for i, m in enumerate(self.members))  # fmt: skip
        if not ready:
            return
        del self.pending[step]
        across = [values.get(i, self.latest.get(i)) for i in range(len(self.members))]
        self.trial.report(self.measure.across(across), step)
        self.ask_pruner = step  # once every trial has reported this iteration: check_pruner

    def check_pruner(self) -> None:
        """Ask the pruner about the last report, after every trial of the population has
        reported the iteration's evaluations: trials that reach a rung together compete
        together (tatd3.sweep.pruning)."""
        step, self.ask_pruner = self.ask_pruner, None
        if step is not None and not self.pruned and self.trial.should_prune():
            self.pruned = True
            self.pruned_at = step

    def stop_rest(self) -> None:
        """A pruned trial's seeds stop."""
        reason = f"pruned at step {self.pruned_at}" if self.pruned_at is not None else "pruned"
        for m in self.members:
            if not m.done:
                m.end(MemberState.STOPPED, reason)
                m.logger.finish("KILLED", error=reason)

    def finished(self) -> bool:
        return all(m.done for m in self.members)

    def tell(self) -> None:
        """COMPLETE with the aggregated objective, PRUNED, or FAIL; tags the child runs."""
        spec = self.ctx.spec
        failed = [m.reason for m in self.members if m.state is MemberState.FAILED]
        if failed:
            self.fail(failed[0])
            return
        if any(m.state is MemberState.STOPPED for m in self.members):
            self.state = "PRUNED"
            self.study.tell(self.trial, state=optuna.trial.TrialState.PRUNED)
        else:
            try:
                value = trial_value(
                    spec, [m.summary for m in self.members], [m.config for m in self.members]
                )
            except UnreachedMeasure as exc:
                self.fail(str(exc))
                return
            if not math.isfinite(value):
                self.fail(f"objective is {value}")
                return
            self.state = "COMPLETE"
            self.study.tell(self.trial, value)
        # Each seed's run holds the trial's value (what the runs table sorts by) and state.
        result = {"objective": value} if self.state == "COMPLETE" else {}
        for m in self.members:
            m.logger.set_result(result, {"trial_state": self.state})

    def fail(self, reason: str, requeue: bool = False) -> None:
        """FAIL (the reason in ``fail_reason``), or FAIL and queue the same params again."""
        if not requeue:
            self.trial.set_user_attr("fail_reason", reason)
        self.state = "FAIL"
        self.study.tell(self.trial, state=optuna.trial.TrialState.FAIL)
        for m in self.members:
            if not m.done:
                m.end(MemberState.STOPPED if requeue else MemberState.FAILED, reason)
                m.logger.finish("KILLED" if requeue else "FAILED", error=reason)
            m.logger.set_tags({"trial_state": "FAIL"})
        if requeue:
            requeue_trial(self.study, self.trial.number, self.trial.params, self.ctx.spec.max_retry)


def _seed_report(slots: TrialSlots, seed: int, budget: int):
    def report(progress: Progress) -> None:
        slots.report(seed, progress, budget)

    return report


def _values_so_far(measure: Measure, m: Member) -> list[tuple[int, float]]:
    """A member's objective at each of its evaluations, as it was reported then."""
    out = []
    for i, e in enumerate(m.evals):
        step = int(e["step"])
        episodes = sum(1 for s in m.episode_end_steps if s <= step)
        progress = Progress(
            step, int(e["env_step"]), m.evals[: i + 1], m.episode_returns[:episodes]
        )
        value = measure.value(progress, frame_budget(m.config))
        if value is not None:
            out.append((step, value))
    return out


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def recover_dead_trials(
    study: optuna.Study, tracking_uri: str | None = None, grace: float | None = None
) -> list[int]:
    """Fail the RUNNING trials whose worker is gone and queue each again once; with
    ``tracking_uri``, close their MLflow runs as KILLED (a SIGKILLed worker could not).

    A trial of this host is dead when its worker's pid is; one of another host when its
    worker has not marked it ``last_seen`` for ``STALE_SECONDS``. With ``grace``, a trial
    that no worker claimed within ``grace`` seconds is too (:func:`fail_unclaimed_trials`).
    """
    host, now = socket.gethostname(), time.time()
    recovered = []
    for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,)):
        pid, seen = t.user_attrs.get("worker_pid"), t.user_attrs.get("last_seen")
        if pid is None:
            continue  # not claimed yet (fail_unclaimed_trials looks after it)
        if t.user_attrs.get("worker_host", host) == host:
            dead = pid != os.getpid() and not _alive(int(pid))
        else:
            dead = seen is None or now - float(seen) > STALE_SECONDS
        if dead and fail_dead_trial(study, t, tracking_uri):
            recovered.append(t.number)
    if grace is not None:
        recovered += fail_unclaimed_trials(study, grace)
    return recovered


def fail_dead_trial(study: optuna.Study, t, tracking_uri: str | None) -> bool:
    """Fail dead trial ``t`` and queue it again, closing its MLflow runs as KILLED; False
    where another worker got there first."""
    if not fail_and_requeue(study, t):
        return False
    if tracking_uri:
        from tatd3.study_tracking import close_dead_trial_runs

        runs = {v for k, v in t.user_attrs.items() if k.startswith("mlflow_run_id") and v}
        close_dead_trial_runs(tracking_uri, runs)
    return True


def population_worker_loop(
    ctx: SweepContext, n_trials: int, population: int, worker: int = 0
) -> None:
    """Fill ``population`` slots with asked trials and train them in lockstep, refilling
    each trial's slots as it ends, until the study has ``n_trials`` finished trials."""
    PopulationWorker(ctx, n_trials, population, worker).run()


class PopulationWorker:
    """One sweep worker's population: groups of ``seeds_per_trial`` slots, a trial each."""

    def __init__(self, ctx: SweepContext, n_trials: int, population: int, worker: int) -> None:
        self.ctx, self.n_trials = ctx, n_trials
        self.study = create_study(ctx, worker)
        recover_dead_trials(self.study, ctx.tracking_uri, ctx.spec.grace_period)
        self.per_trial = ctx.spec.seeds_per_trial
        self.groups: list[TrialSlots | None] = [None] * max(1, population // self.per_trial)
        self.trainer: Trainer | None = None
        self.seen = time.time()

    def run(self) -> None:
        """Train until the study has its trials; a worker's fault queues its trials again."""
        clock = time.perf_counter
        try:
            while True:
                start = clock()
                self._fill()
                phases.add("study", clock() - start)
                if not any(s is not None and not s.finished() for s in self.groups):
                    if self._study_done():
                        return
                    continue
                self.trainer.iteration()
                start = clock()
                for slots in self.groups:
                    if slots is not None:
                        slots.check_pruner()
                for slots in self.groups:
                    if slots is not None and slots.pruned:
                        slots.stop_rest()
                self._heartbeat()
                phases.add("study", clock() - start)
        except KeyboardInterrupt:
            self._requeue_running("interrupted")
            raise
        except Exception as exc:
            # Not the trials' fault: they wait in the queue for a worker that works.
            reason = f"worker error: {type(exc).__name__}: {exc}"
            notices.warn(f"tatd3 sweep: {reason}; its running trials are queued again")
            self._requeue_running(reason)
            raise

    def _ask(self) -> TrialSlots | None:
        counts = count_trials(self.study.get_trials(deepcopy=False))
        if counts["done"] + counts["running"] >= self.n_trials and counts["waiting"] == 0:
            return None
        return TrialSlots(self.ctx, self.study, self.study.ask())

    def _fill(self) -> None:
        """Tell the trials that ended, and give their slots to new ones (the first time, in
        order from slot 0, and then start the trainer)."""
        for slots in self.groups:
            if slots is not None and slots.finished() and slots.state is None:
                slots.tell()
        if self.trainer is not None and all(s is None or s.finished() for s in self.groups):
            # Every slot is free: the next trials start a trainer of their own, whose stack
            # may take other shapes (a one-slot sweep over hidden sizes or actors).
            for m in self.trainer.members:
                m.env.close()
            self.trainer = None
        first: list[Member] = []
        trainer = self.trainer
        for g, slots in enumerate(self.groups):
            if slots is not None and not slots.finished():
                continue
            if trainer is not None and g * self.per_trial >= len(trainer.members):
                continue  # this worker's population is smaller than asked
            if trainer is None and g > 0 and self.groups[g - 1] is None:
                continue  # the first members must fill slots 0, 1, ... in order
            self.groups[g] = fresh = self._ask()
            if fresh is None:
                continue
            members = self._members(fresh, g)
            if members is None:
                if trainer is None:  # the first members must fill slots 0, 1, ... in order
                    self.groups[g] = None
                    break
                continue
            if trainer is None:
                first += members
            else:
                for member in members:
                    trainer.replace_member(member.index, member)
                    write_resolved_config(member.config, member.paths.config)
                fresh.warm_start(trainer)
        if trainer is None and first:
            hooks = Hooks()
            if self.ctx.checkpoint_store is not None:
                hooks.on_checkpoint = lambda saved: copy_to_store(self.ctx, saved)
            # Each member checkpoints to its own latest.pt.
            self.trainer = Trainer(first, hooks=hooks)
            for member in first:  # its config.yaml: what it trains with, precision resolved
                write_resolved_config(member.config, member.paths.config)
            for slots in self.groups:
                if slots is not None:
                    slots.warm_start(self.trainer)
            self.trainer.start()

    def _members(self, fresh: TrialSlots, g: int) -> list[Member] | None:
        """The members of group ``g``'s new trial; None when its store is down for longer
        than a restart: the trial waits in the queue, the others go on."""
        try:
            return fresh.make_members(list(range(g * self.per_trial, (g + 1) * self.per_trial)))
        except TrackingUnavailable as exc:
            notices.warn(f"tatd3 sweep: trial {fresh.trial.number}: {exc}; queued again")
            fresh.fail(str(exc), requeue=True)
            return None

    def _study_done(self) -> bool:
        """No slot trains: True when the study is done, else wait for the other workers'
        last trials (or find them dead)."""
        counts = count_trials(self.study.get_trials(deepcopy=False))
        if counts["done"] >= self.n_trials:
            return True
        time.sleep(2.0)
        recover_dead_trials(self.study, self.ctx.tracking_uri, self.ctx.spec.grace_period)
        return False

    def _heartbeat(self) -> None:
        """Now and then: the running trials are seen alive, and dead workers' trials found."""
        spec = self.ctx.spec
        if time.time() - self.seen > min(SEEN_EVERY, spec.heartbeat_interval):
            self.seen = time.time()
            for slots in self.groups:
                if slots is not None and slots.state is None:
                    slots.trial.set_user_attr("last_seen", self.seen)
            recover_dead_trials(self.study, self.ctx.tracking_uri, spec.grace_period)

    def _requeue_running(self, reason: str) -> None:
        """Fail this worker's running trials and queue each again: its slots' (their runs
        closed KILLED), then any RUNNING trial of the storage that this process claimed but
        no slot holds (one asked the moment the stop came), so that none stays RUNNING."""
        failures = []
        for slots in self.groups:
            if slots is not None and slots.state is None:
                try:
                    slots.fail(reason, requeue=True)
                except Exception as exc:  # the next slot's trial is still to be failed
                    failures.append(exc)
        pid = os.getpid()
        for t in self.study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,)):
            if t.user_attrs.get("worker_pid") == pid:
                fail_and_requeue(self.study, t, self.ctx.spec.max_retry)
        if failures:
            raise failures[0]

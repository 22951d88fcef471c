"""The training loop: ``train(config, run_dir, report=...) -> summary``, and populations.

``tatd3 train`` and every sweep trial call :func:`train`. It collects experience, updates
the agent, evaluates every ``train.eval_every`` steps (calling ``report(progress)`` so a
sweep can prune), checkpoints and writes ``summary.json``.

:func:`train_population` runs the same loop for P members in lockstep: each member
(:class:`tatd3.member.Member`) has its own env, replay buffer, RNG streams, counters, run
directory and tracker, and all of them learn through one stacked agent
(:class:`tatd3.agent.TATD3Agent` with P members). A solo run is the population of one;
where it keeps a rule of its own (checkpoints at episode ends, its fused Adam, its
batches without a member axis), the method says so.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from tatd3 import notices, phases
from tatd3.agent import TATD3Agent, resolve_device
from tatd3.buffer import Batch, MemberGroup, PopulationBatch
from tatd3.checkpoint import save_checkpoint
from tatd3.config import Config
from tatd3.errors import NonFiniteError, StopTraining, UserError
from tatd3.logger import NullLogger, RunLogger
from tatd3.member import Member, Report, latest_checkpoint, write_resolved_config
from tatd3.process import (
    StopAtCheckpoint,
    checkpointing_loop,
    default_threads,
    native_bf16,
    resolve_precision,
    running_clock,
    stop_requested,
    stop_signal,
)
from tatd3.run import (
    CLOSED_STATES,
    POPULATION,
    RunPaths,
    load_state,
    read_population,
    write_population,
)
from tatd3.schedules import lr_factor
from tatd3.status import STATUS_WINDOW, status_line, steps_left, window_rate


class Trainer:
    """P members in lockstep, one stacked agent; :meth:`run` is the loop."""

    def __init__(
        self,
        members: list[Member],
        population_dir: Path | None = None,
        member_checkpoints: bool = False,
        status: bool = False,
    ) -> None:
        """``population_dir``: where a population's manifest goes. Without one, a population
        checkpoints only with ``member_checkpoints``: each member's own ``latest.pt``
        (a sweep's members are independent trials; a re-queued one continues from it).
        ``status``: where no progress bar runs (``train.progress=false``), print one plain
        line at each checkpoint (a log file's view of a long run)."""
        self.members = members
        self.population_dir = population_dir
        self.member_checkpoints = member_checkpoints
        self.status = status and not members[0].config.train.progress
        first = members[0].config
        torch.set_num_threads(first.train.threads or default_threads())
        self.device = resolve_device(first.device)
        # agent.precision=auto: one precision for the whole population, recorded in each
        # member's config (config.yaml, checkpoints, summary.json) as what ran.
        self.precision = resolve_precision(first.agent.precision, self.device.type, native_bf16())
        for m in members:
            self._set_precision(m)
        cfgs = [m.config.agent for m in members]
        seeds = [m.config.train.seed for m in members]
        self.agent = TATD3Agent(
            members[0].obs_dim, members[0].act_dim, cfgs, self.device, seeds,
            stacked=len(members) > 1,
        )  # fmt: skip
        # The members in the stacked agent, in its order (``m.row``): a member that will not
        # train again leaves it (see _compact), so that it costs no compute.
        self.live = list(members)
        self.compact = True
        self.stacked_history = [(0, len(members))]  # (step, members in the stack) at changes
        self.step = 0  # lockstep agent steps of this process (members may have more)
        self._batch = None
        # More state to commit with each population checkpoint (PBT's rounds).
        self.manifest_extra: Callable[[], dict] | None = None
        # More to say in the status line (PBT's rounds and leader).
        self.status_extra: Callable[[], str] | None = None
        # A member whose losses become NaN waits to be revived (PBT) instead of failing.
        self.revivable = False
        # The command that continues this run after a stop at a checkpoint, for its message.
        self.resume_command: str | None = None

    @property
    def solo(self) -> bool:
        return len(self.members) == 1

    def _set_precision(self, member: Member) -> None:
        if member.config.agent.precision == "auto":
            agent = dataclasses.replace(member.config.agent, precision=self.precision)
            member.config = dataclasses.replace(member.config, agent=agent)

    def replace_member(self, p: int, member: Member) -> None:
        """Put a fresh member in slot ``p`` (a sweep refilling a finished or pruned slot)."""
        assert not self.solo and member.index == p
        self._set_precision(member)
        cfg, seed, old = member.config.agent, member.config.train.seed, self.members[p]
        if old.row is not None:  # its slot's row is still in the stack: a fresh start there
            member.row = old.row
            self.agent.reset_member(member.row, cfg, seed)
            self.live[member.row] = member
        else:
            member.row = self.agent.add_member(cfg, seed)
            self.live.append(member)
            self._stacked_changed()
        old.row = None
        self.members[p] = member
        self._batch = None  # batch sizes may have changed
        self.put_on_grid(member)
        member.start_clocks()
        member.reset_env()

    def _compact(self) -> None:
        """Members that will not train again leave the stacked agent (their weights, Adam
        moments, masks), while at least one member trains on; a refilled slot joins it
        again (:meth:`replace_member`). Not where a member may be revived (PBT)."""
        if self.solo or not self.compact or self.revivable:
            return
        keep = [m for m in self.live if not m.done]
        if not keep or len(keep) == len(self.live):
            return
        self.agent.keep_members([m.row for m in keep])
        for m in self.live:
            m.row = None
        for row, m in enumerate(keep):
            m.row = row
        self.live = keep
        self._batch = None
        self._stacked_changed()

    def _stacked_changed(self) -> None:
        self.stacked_history.append((self.step, len(self.live)))

    def put_on_grid(self, member: Member) -> None:
        """``member`` checkpoints next when the population does: ``next_checkpoint`` counts
        this process's lockstep steps, which a member that joined (or was continued from a
        checkpoint) does not share."""
        every = member.config.train.checkpoint_every
        member.next_checkpoint = (self.step // every + 1) * every

    # ------------------------------------------------------------ checkpoints
    def checkpoint(self) -> None:
        """Every member's ``latest.pt``; for a population, then its manifest; then the status
        line where one is printed."""
        self._save_checkpoint()
        if self.status:
            notices.status(self.status_line())

    def _save_checkpoint(self) -> None:
        for m in self.members:
            if not m.done:
                m.logger.sync()  # the store holds at least what the checkpoint holds
        if self.solo:
            member = self.members[0]
            save_checkpoint(member.paths.latest, member.full_state(self.agent))
            return
        if self.population_dir is None:
            if self.member_checkpoints:
                for m in self.members:
                    if not m.done:
                        save_checkpoint(m.paths.latest, m.full_state(self.agent))
            return
        # Stage every member's file, commit the step in the manifest, then rename: a kill
        # at any point leaves one consistent set (see tatd3.run.read_population).
        running = [m for m in self.members if not m.done or m.diverged]
        for m in running:
            save_checkpoint(m.paths.pending_latest, m.full_state(self.agent))
        extra = self.manifest_extra() if self.manifest_extra else None
        write_population(self.population_dir, self.members, self.step, extra)
        for m in running:
            os.replace(m.paths.pending_latest, m.paths.latest)

    def _load_member(self, m: Member, path: Path) -> None:
        """``m`` from the checkpoint at ``path``; one whose content does not fit (a key
        missing, a tensor of the wrong shape: damaged, or not this run's) is a one-line
        :class:`UserError` that names it."""
        state = load_state(path)
        try:
            m.load(state, self.agent)
        except (KeyError, ValueError, TypeError, IndexError, RuntimeError) as exc:
            reason = " ".join([type(exc).__name__, *str(exc).strip().splitlines()[:1]])
            raise UserError(
                f"checkpoint={str(path)!r} cannot be resumed: {reason[:160]} "
                "(damaged, or written for another run)"
            ) from None

    def load(self) -> None:
        """Continue every member from its checkpoint (the population's consistent set)."""
        if self.solo:
            member = self.members[0]
            self._load_member(member, latest_checkpoint(member.run_dir))
            self.step = member.step
            return
        manifest = read_population(self.population_dir)
        self.step = int(manifest["step"])
        for m, entry in zip(self.members, manifest["members"], strict=True):
            if entry["state"] == "finished":
                self._load_member(m, m.paths.final)
                if m.budget_reached():
                    m.done, m.summary = True, entry["summary"]
                    m.logger.leave()  # closed before the resume: it stays as it was
                else:  # a resume that extends the budget: it trains on from its final state
                    self.put_on_grid(m)
            elif entry["state"] == "stopped":
                m.done, m.stopped = True, StopTraining("stopped before the resume")
                m.logger.leave()
            elif entry["state"] == "failed":
                m.done, m.failed = True, entry.get("reason") or "failed before the resume"
                m.logger.leave()
            elif entry["state"] == "diverged":  # waits for a PBT round to revive it
                m.diverged = entry["reason"]
                self._load_member(m, m.paths.checkpoint_at(self.step))
                m.done = True
            else:
                self._load_member(m, m.paths.checkpoint_at(self.step))

    # ------------------------------------------------------------ pieces
    def _actions(self) -> list[np.ndarray]:
        """Each member's behaviour action (None for a member that is done): random before
        ``learning_starts``, else the policy plus its exploration noise. A solo agent acts on
        one observation without a member axis (``explore``), op for op as TD3 does."""
        members = self.members
        if self.solo:
            m = members[0]
            if m.random_phase():
                return [m.rng.uniform(-1.0, 1.0, m.act_dim).astype(np.float32)]
            return [self.agent.explore(m.obs, m.noise_std(), m.rng)]
        greedy = None
        if any(not m.done and not m.random_phase() for m in members):
            # A member that is done takes no action (its row is dropped): zeros stand in for
            # its observation, which a member resumed as finished or stopped does not have.
            obs = [np.zeros(m.obs_dim, np.float32) if m.done else m.obs for m in self.live]
            greedy = self.agent.policy(np.stack(obs)[:, None])[:, 0]
        actions = []
        for m in members:
            if m.done:
                actions.append(None)
            elif m.random_phase():
                actions.append(m.rng.uniform(-1.0, 1.0, m.act_dim).astype(np.float32))
            else:
                sigma = m.noise_std()
                action = greedy[m.row]
                if sigma > 0:
                    action = action + m.rng.normal(0.0, sigma, size=action.shape)
                actions.append(np.clip(action, -1.0, 1.0).astype(np.float32))
        return actions

    def _sample(self) -> Batch | list[MemberGroup]:
        """Each learning member's minibatch from its own buffer (grouped by batch size); a solo
        run's ``(B, ...)`` batch has no member axis."""
        if self.solo:
            m = self.members[0]
            return m.buffer.sample(m.config.agent.batch_size, self.device)
        live = self.live  # the stacked agent's members, in its order
        if self._batch is None:
            sizes = [m.config.agent.batch_size for m in live]
            self._batch = PopulationBatch([m.buffer for m in live], sizes, self.device)
        return self._batch.sample([not m.done and not m.random_phase() for m in live])

    def _learn(self) -> None:
        members = self.members if self.solo else self.live
        active = np.array(
            [not m.done and m.step >= m.config.train.learning_starts for m in members]
        )
        if not active.any():
            return
        if any(m.config.agent.lr_schedule != "constant" for m in members):
            factors = [
                lr_factor(m.config.agent.lr_schedule, m.step, m.config.train.total_steps)
                for m in members
            ]
            self.agent.set_lr_factor(factors)
        for _ in range(members[0].config.train.utd):
            self.agent.update(self._sample(), active)

    def _evaluate(self, due: list[Member]) -> None:
        """Evaluate ``due``; in a population, a member stopped or failed by its evaluation
        ends alone while the others go on."""
        for m in due:
            try:
                m.evaluate(self.agent)
            except StopTraining as stop:
                if self.solo:
                    raise
                self._stop_member(m, stop)
            except NonFiniteError as exc:
                if self.solo:
                    raise
                self._fail_member(m, str(exc))

    def _fail_member(self, m: Member, reason: str) -> None:
        # One member's NaN does not end a population: it fails, the others go on. Where
        # members can be revived (PBT copies a good member over a diverged one) it waits,
        # its run open and its checkpoint kept, for the next round.
        m.done = True
        if self.revivable:
            m.diverged = reason
            return
        m.failed = reason
        m.logger.finish("FAILED", error=reason)

    def _stop_member(self, m: Member, stop: StopTraining) -> None:
        # A pruned member of a population: its run closes, the others go on.
        m.done = True
        m.stopped = stop
        m.logger.finish(stop.status, error=str(stop) or None)

    def _log_training(self, sps: float) -> None:
        agent = self.agent
        critic, actor, q = (
            np.atleast_1d(t.cpu().numpy())
            for t in (agent.last_critic_loss, agent.last_actor_loss, agent.last_q_mean)
        )
        for m in self.members:
            if m.done:
                continue
            losses = {
                "train/critic_loss": float(critic[m.row]),
                "train/actor_loss": float(actor[m.row]),
                "train/q_mean": float(q[m.row]),
            }
            bad = [name for name, value in losses.items() if not math.isfinite(value)]
            if bad:
                reason = f"{bad[0]} became {losses[bad[0]]} at step {m.step}"
                if self.solo:
                    raise NonFiniteError(reason)
                self._fail_member(m, reason)
                continue
            if m.step <= m.config.train.learning_starts:
                losses = {}
            m.logger.log_metrics({**losses, "train/steps_per_s": sps}, m.env_steps)

    # ------------------------------------------------------------ loop
    def start(self) -> None:
        """Start the clocks and every member's first episode (or its replayed one)."""
        now = running_clock()
        for m in self.members:
            m.start_clocks()
            if m.obs is None and not m.done:
                m.reset_env()
        self._window = deque([(now, self.step)], maxlen=1)  # since the last log line
        # Where the last few status lines stood: their rate is the recent one, not one since
        # the process started (inflated by the fast random-action steps before learning).
        self._status_points = deque([(now, self.step)], maxlen=STATUS_WINDOW)
        self._sps = 0.0

    def run(self) -> list[dict]:
        """Train every member to its budget; return their summaries."""
        members = self.members
        first = members[0].config.train
        from tatd3.process import bf16_warning

        warning = bf16_warning((m.config.agent.precision for m in members), native_bf16())
        if warning:
            notices.warn(warning)
        self.start()
        bar = tqdm(
            total=self.step + steps_left([m for m in members if not m.done]),
            initial=self.step,
            disable=not first.progress,
            desc="train" if self.solo else f"population of {len(members)}",
            unit="step",
            mininterval=1.0,
            dynamic_ncols=True,
        )
        try:
            with checkpointing_loop():  # a stop request is honoured at each step's end
                while any(not m.done for m in members):
                    self.iteration(bar)
                    if self.step % 100 == 0:
                        self._bar_total(bar)
                        bar.update(self.step - bar.n)
            bar.total = self.step
            bar.update(self.step - bar.n)
        finally:
            bar.close()
            for m in members:
                m.env.close()
        return [m.summary for m in members]

    def _bar_total(self, bar) -> None:
        """The bar's total follows whichever budget binds (an episode budget counted at the
        recent episode length), so its ETA does; tqdm's own rate is the recent one."""
        running = [m for m in self.members if not m.done]
        if running:
            bar.total = self.step + steps_left(running)

    def iteration(self, bar=None) -> None:
        """One agent step of every running member: the loop's steps, in order (each one's
        seconds go to :mod:`tatd3.phases`)."""
        clock, add = time.perf_counter, phases.add
        t0 = clock()
        self._compact()
        self._apply_schedules()
        actions = self._actions()
        t1 = clock()
        self._store(actions)
        self.step += 1
        t2 = clock()
        self._learn()
        t3 = clock()
        self._log()
        t4 = clock()
        self._evaluate(
            [m for m in self.members if not m.done and m.step % m.config.train.eval_every == 0]
        )
        t5 = clock()
        stop = stop_requested()  # SIGUSR1 (SIGINT, SIGTERM in tatd3 train): checkpoint now
        self._end_episodes(bar)
        t6 = clock()
        for m in self.members:
            if not m.done and m.budget_reached():
                self._finish(m)
        t7 = clock()
        stopped = self._periodic_checkpoint(stop)
        t8 = clock()
        for name, start, end in (("act", t0, t1), ("env", t1, t2), ("update", t2, t3),
                                 ("log", t3, t4), ("evaluate", t4, t5), ("episodes", t5, t6),
                                 ("finish", t6, t7), ("checkpoint", t7, t8)):  # fmt: skip
            add(name, end - start)
        if stopped:
            where = self.population_dir if not self.solo else self.members[0].run_dir
            raise StopAtCheckpoint(
                f"stopped at a checkpoint on {stop_signal()} (step {self.step}) in {where}",
                resume=self.resume_command,
            )

    def _apply_schedules(self) -> None:
        """``train.schedule`` entries that start at this step."""
        for m in self.members:
            if m.step in m.schedule_steps and not m.done and m.apply_schedule(self.agent):
                self._batch = None  # its batch size may have changed

    def _store(self, actions: list[np.ndarray | None]) -> None:
        """Each running member takes its action in its env and stores the transition."""
        for m, action in zip(self.members, actions, strict=True):
            if action is None:
                continue
            next_obs, reward, terminated, truncated, info = m.env.step(action)
            m.buffer.add(m.obs, action, reward, next_obs, terminated)
            m.episode_actions.append(action)
            m.ep_return += info["raw_reward"]
            m.ep_len += 1
            m.step += 1
            m.env_steps += info["frames"]
            m.obs = next_obs
            m.terminal = terminated or truncated

    def _log(self) -> None:
        """Every ``train.log_every`` steps: losses and the rate, per member."""
        if self.step % self.members[0].config.train.log_every == 0:
            self._sps = window_rate(self._window, running_clock(), self.step)
            self._log_training(self._sps)

    def _end_episodes(self, bar) -> None:
        """Record the episodes that ended and start the next ones; a solo run checkpoints
        here on its interval."""
        for m in self.members:
            if m.done or not m.terminal:
                continue
            m.end_episode()
            if self.solo and self.step >= m.next_checkpoint:
                self._solo_checkpoint(m)
            if bar is not None:
                bar.set_postfix(
                    ep=len(m.episode_returns), ret=f"{m.ep_return:.1f}",
                    mean100=f"{np.mean(m.recent):.1f}", refresh=False,
                )  # fmt: skip
            if not m.budget_reached():
                m.reset_env()

    def _solo_checkpoint(self, m: Member) -> None:
        """The solo rule: a solo run checkpoints at the first episode end after every
        ``train.checkpoint_every`` steps, where its file needs no episode in progress to
        replay (a Box2D world cannot be saved)."""
        every = m.config.train.checkpoint_every
        m.next_checkpoint = (self.step // every + 1) * every
        m.episode_rng = m.env.unwrapped.np_random.bit_generator.state
        m.episode_actions = []
        self.checkpoint()

    def _periodic_checkpoint(self, stop: bool) -> bool:
        """A population checkpoints every ``train.checkpoint_every`` steps (its members' episodes
        do not end together); any run checkpoints now on a stop request (``stop``), its
        episodes in progress replayed on resume as a population's are. True when it did
        on a stop request: the caller stops."""
        if not any(not m.done for m in self.members):
            return False
        if stop:
            self.checkpoint()
            return True
        if self.solo or self.step < self._next_checkpoint():
            return False
        every = self.members[0].config.train.checkpoint_every
        for m in self.members:
            m.next_checkpoint = (self.step // every + 1) * every
        self.checkpoint()
        return False

    def status_line(self) -> str:
        """Where the run stands (:func:`tatd3.status.status_line`)."""
        return status_line(self.members, self.step, self._status_points, self.status_extra)

    def _next_checkpoint(self) -> int:
        return min(m.next_checkpoint for m in self.members)

    def _finish(self, m: Member) -> None:
        if not m.evals or m.evals[-1]["step"] != m.step:
            self._evaluate([m])
        if m.done:  # stopped by its own last report
            return
        m.done = True
        m.finish(self.agent)
        m.logger.log_run_outputs(m.run_dir)
        if not self.solo:
            m.logger.finish("FINISHED")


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
        trainer = Trainer([member], status=status)
        trainer.resume_command = resume_command
        if resume:
            trainer.load()
        else:
            write_resolved_config(member.config, RunPaths(run_dir).config)  # auto resolved
        summary = trainer.run()[0]
    except StopTraining as stop:
        logger.finish(stop.status, error=str(stop) or None)
        raise
    except KeyboardInterrupt:
        logger.finish("KILLED", error="interrupted")
        raise
    except BaseException as exc:
        logger.finish("FAILED", error=f"{type(exc).__name__}: {exc}")
        raise
    logger.finish("FINISHED")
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
) -> list[dict]:
    """Train P members in lockstep in one process; return their summaries.

    Member p writes a normal run directory ``run_dirs[p]`` (checkpoints in the solo format,
    so each resumes, evaluates and publishes on its own) and has its own tracker. The
    population's ``population.json`` in ``population_dir`` says which checkpoint step is
    consistent across members; ``resume=True`` continues all of them from it exactly.
    A member whose ``report`` raises :class:`StopTraining` stops (its run closes KILLED)
    while the others go on.
    """
    from tatd3.population import check_shared

    check_shared(configs)
    p = len(configs)
    reports = reports or [None] * p
    loggers = loggers or [NullLogger() for _ in range(p)]
    members = [
        Member(i, c, d, r, lg)
        for i, (c, d, r, lg) in enumerate(zip(configs, run_dirs, reports, loggers, strict=True))
    ]
    # Members that had finished, stopped or failed before this resume: whatever goes wrong
    # now, their runs keep the status they had (a failed resume is not theirs to report).
    closed = _closed_members(Path(population_dir)) if resume else set()

    def close(status: str, error: str) -> None:
        for m in members:
            if m.index in closed:
                if not m.done:  # not loaded yet: load() would have left it
                    m.logger.leave()
            elif not m.done:
                m.logger.finish(status, error=error)

    try:
        trainer = Trainer(members, Path(population_dir), status=status)
        trainer.resume_command = resume_command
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
        close("KILLED", "interrupted")
        raise
    except BaseException as exc:
        close("FAILED", f"{type(exc).__name__}: {exc}")
        raise
    return summaries


def _closed_members(population_dir: Path) -> set[int]:
    """The members a population's manifest records as finished, stopped or failed."""
    if not (population_dir / POPULATION).is_file():
        return set()
    entries = read_population(population_dir)["members"]
    return {i for i, e in enumerate(entries) if e["state"] in CLOSED_STATES}

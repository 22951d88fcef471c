"""The training loop: :class:`Trainer` runs P members in lockstep through one stacked agent.

Each member (:class:`tatd3.member.Member`) has its own env, replay buffer, RNG streams,
counters, run directory and tracker; all of them learn through one
:class:`tatd3.agent.TATD3Agent` with P members. A solo run is the population of one: the same
loop, the same checkpoint rule (:mod:`tatd3.trainer_checkpoints`), and a member whose
evaluation stops it or whose losses become NaN ends alone (its caller reads its state).
What drives the loop from outside (a sweep, PBT) goes through each member's ``report``,
:class:`Hooks` and the public methods.
"""

from __future__ import annotations

import dataclasses
import math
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
from tatd3.config import AgentConfig
from tatd3.diagnostics import episode_signals
from tatd3.errors import NonFiniteError, StopTraining
from tatd3.member import Member, MemberState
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
from tatd3.schedules import lr_factor
from tatd3.status import STATUS_WINDOW, status_line, steps_left, window_rate
from tatd3.trainer_checkpoints import Checkpoints


@dataclasses.dataclass
class Hooks:
    """What a driver of the loop (PBT, a test) adds to it; each member's ``report`` is the
    other hook (after every evaluation: return to go on, raise StopTraining to stop it)."""

    manifest_extra: Callable[[], dict] | None = None
    """More state to commit with each population checkpoint (PBT's rounds)."""
    status_extra: Callable[[], str] | None = None
    """More to say in the status line (PBT's rounds and leader)."""
    revivable: bool = False
    """A member whose losses become NaN waits to be revived (PBT) instead of failing."""
    compact: bool = True
    """Members that will not train again leave the stacked agent (see Trainer._compact)."""
    resume_command: str | None = None
    """The command that continues this run after a stop at a checkpoint, for its message."""
    on_checkpoint: Callable[[list[Member]], None] | None = None
    """After each checkpoint, with the members it saved (a sweep copies them to its
    ``checkpoint_store``)."""


class Trainer(Checkpoints):
    """P members in lockstep, one stacked agent; :meth:`run` is the loop."""

    def __init__(
        self,
        members: list[Member],
        population_dir: Path | None = None,
        status: bool = False,
        hooks: Hooks | None = None,
        stacked: bool = False,
    ) -> None:
        """``population_dir``: where a population's manifest goes. Without one, each member
        checkpoints to its own ``latest.pt`` alone (a solo run; a sweep's members, which are
        independent trials: a re-queued one continues from it).
        ``stacked``: one member computes as a population's do (:class:`TATD3Agent`).
        ``status``: where no progress bar runs (``train.progress=false``), print one plain
        line at each checkpoint (a log file's view of a long run)."""
        self.hooks = hooks or Hooks()
        self.members = members
        self.population_dir = population_dir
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
        self.agent = TATD3Agent(members[0].obs_dim, members[0].act_dim, cfgs, self.device, seeds,
                                stacked=stacked)  # fmt: skip
        # The members in the stacked agent, in its order (``m.row``): a member that will not
        # train again leaves it (see _compact), so that it costs no compute.
        self.live = list(members)
        self.stacked_history = [(0, len(members))]  # (step, members in the stack) at changes
        self.step = 0  # lockstep agent steps of this process (members may have more)
        self._batch = None

    def _set_precision(self, member: Member) -> None:
        if member.config.agent.precision == "auto":
            agent = dataclasses.replace(member.config.agent, precision=self.precision)
            member.config = dataclasses.replace(member.config, agent=agent)

    def replace_member(self, p: int, member: Member) -> None:
        """Put a fresh member in slot ``p`` (a sweep refilling a finished or pruned slot)."""
        assert member.index == p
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

    def exploit(self, src: int, dst: int, copy_buffer: bool) -> None:
        """PBT's exploit: member ``dst`` takes member ``src``'s learner state (weights,
        targets, Adam moments, counters), and its replay buffer with ``copy_buffer``. A
        diverged ``dst`` trains again, from a new episode (its env may hold NaN states) and
        with the buffer copied (its own holds what its diverged policy did)."""
        source, target = self.members[src], self.members[dst]
        self.agent.copy_member(source.row, target.row)  # PBT keeps every member in the stack
        revived = target.state is MemberState.DIVERGED
        if revived:
            target.revive()
            target.reset_env()
        if copy_buffer or revived:
            target.buffer.load_state_dict(source.buffer.state_dict())

    def set_member_agent(self, p: int, agent: AgentConfig) -> None:
        """PBT's explore: member ``p`` trains on with the agent values ``agent``."""
        m = self.members[p]
        m.config = dataclasses.replace(m.config, agent=agent)
        self.agent.set_member_config(m.row, agent)
        self._batch = None  # its batch size may have changed

    def _compact(self) -> None:
        """Members that will not train again leave the stacked agent (their weights, Adam
        moments, masks), while at least one member trains on; a refilled slot joins it
        again (:meth:`replace_member`). Not where a member may be revived (PBT)."""
        if not self.hooks.compact or self.hooks.revivable:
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

    # ------------------------------------------------------------ pieces
    def _actions(self) -> list[np.ndarray]:
        """Each member's behaviour action (None for a member that is done): random before
        ``learning_starts``, else the policy plus its exploration noise."""
        members = self.members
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
                    action = action + m.behaviour_noise(sigma)
                actions.append(np.clip(action, -1.0, 1.0).astype(np.float32))
        return actions

    def _sample(self) -> Batch | list[MemberGroup]:
        """Each learning member's minibatch from its own buffer (grouped by batch size)."""
        live = self.live  # the stacked agent's members, in its order
        if self._batch is None:
            for m in live:
                m.buffer.set_returns(m.config.agent.n_step, m.config.agent.gamma)
            sizes = [m.config.agent.batch_size for m in live]
            self._batch = PopulationBatch([m.buffer for m in live], sizes, self.device)
        return self._batch.sample([not m.done and not m.random_phase() for m in live])

    def _learn(self) -> None:
        members = self.live
        active = np.array([not m.done and not m.random_phase() for m in members])
        if not active.any():
            return
        if any(m.config.agent.lr_schedule != "constant" for m in members):
            factors = [
                lr_factor(m.config.agent.lr_schedule, m.step, m.config.train.total_steps)
                for m in members
            ]
            self.agent.set_lr_factor(factors)
        # Gradient norms are measured on the updates just before a log (enough for every
        # member to have taken an actor step since the last one).
        delay = max(m.config.agent.policy_delay for m in members)
        self.agent.diagnose = -self.step % members[0].config.train.log_every < delay
        for _ in range(members[0].config.train.utd):
            self.agent.update(self._sample(), active)

    def _evaluate(self, due: list[Member]) -> None:
        """Evaluate ``due``; a member stopped or failed by its evaluation ends alone while
        the others go on."""
        for m in due:
            try:
                m.evaluate(self.agent)
            except StopTraining as stop:
                self._stop_member(m, stop)
            except NonFiniteError as exc:
                self._fail_member(m, str(exc))

    def _fail_member(self, m: Member, reason: str) -> None:
        # One member's NaN does not end the others: it fails, they go on. Where
        # members can be revived (PBT copies a good member over a diverged one) it waits,
        # its run open and its checkpoint kept, for the next round.
        if self.hooks.revivable:
            m.end(MemberState.DIVERGED, reason)
            return
        m.end(MemberState.FAILED, reason)
        m.logger.finish("FAILED", error=reason)

    def _stop_member(self, m: Member, stop: StopTraining) -> None:
        # A pruned member: its run closes, the others go on.
        m.end(MemberState.STOPPED, str(stop) or type(stop).__name__)
        m.logger.finish(stop.status, error=str(stop) or None)

    def _log_training(self, sps: float) -> None:
        agent = self.agent
        critic, actor, q, critic_grad, actor_grad = (
            np.atleast_1d(t.cpu().numpy())
            for t in (agent.last_critic_loss, agent.last_actor_loss, agent.last_q_mean,
                      agent.last_critic_grad, agent.last_actor_grad)
        )  # fmt: skip
        for m in self.members:
            if m.done:
                continue
            losses = {
                "train/critic_loss": float(critic[m.row]),
                "train/actor_loss": float(actor[m.row]),
                "train/q_mean": float(q[m.row]),
                "train/critic_grad_norm": float(critic_grad[m.row]),
                "train/actor_grad_norm": float(actor_grad[m.row]),
            }
            bad = [name for name, value in losses.items() if not math.isfinite(value)]
            if bad:
                reason = f"{bad[0]} became {losses[bad[0]]} at step {m.step}"
                self._fail_member(m, reason)
                continue
            if m.random_phase() or m.step == m.config.train.learning_starts:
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
            desc="train" if len(members) == 1 else f"population of {len(members)}",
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
            where = self.population_dir or self.members[0].run_dir
            raise StopAtCheckpoint(
                f"stopped at a checkpoint on {stop_signal()} (step {self.step}) in {where}",
                resume=self.hooks.resume_command,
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
            m.buffer.add(m.obs, action, reward, next_obs, terminated, terminated or truncated)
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
        """Record the episodes that ended and start the next ones."""
        for m in self.members:
            if m.done or not m.terminal:
                continue
            if not m.random_phase():
                self._diagnose(m)
            m.end_episode()
            if bar is not None:
                bar.set_postfix(
                    ep=len(m.episode_returns), ret=f"{m.ep_return:.1f}",
                    mean100=f"{np.mean(m.recent):.1f}", refresh=False,
                )  # fmt: skip
            if not m.budget_reached():
                m.reset_env()

    def _diagnose(self, m: Member) -> None:
        """The episode's ``diag/`` metrics (:mod:`tatd3.diagnostics`), from its transitions."""
        episode = m.buffer.last(m.ep_len)
        signals = episode_signals(self.agent, m.row, episode["obs"], episode["action"],
                                  episode["reward"], m.config.agent.gamma)  # fmt: skip
        m.logger.log_metrics(signals, m.env_steps)

    def status_line(self) -> str:
        """Where the run stands (:func:`tatd3.status.status_line`)."""
        return status_line(self.members, self.step, self._status_points, self.hooks.status_extra)

    def _finish(self, m: Member) -> None:
        if not m.evals or m.evals[-1]["step"] != m.step:
            self._evaluate([m])
        if m.done:  # stopped by its own last report
            return
        m.end(MemberState.FINISHED)
        m.finish(self.agent)
        m.logger.log_run_outputs(m.run_dir)
        m.logger.finish("FINISHED")

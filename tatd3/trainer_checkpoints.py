"""How a :class:`tatd3.trainer.Trainer` saves and continues its members: the checkpoint
rules, the population's manifest, the loads.

Every run, solo or a population, checkpoints every ``train.checkpoint_every`` lockstep steps
and at once on a stop request; its members' episodes in progress are replayed on resume (a
Box2D world cannot be saved, but its reset seed and the actions since can). Without a
population directory each member's ``latest.pt`` stands alone (a solo run, a sweep's
trials); with one, the manifest commits one consistent set.
"""

from __future__ import annotations

import os
from pathlib import Path

from tatd3 import notices
from tatd3.checkpoint import save_checkpoint
from tatd3.errors import UserError
from tatd3.member import Member, MemberState, latest_checkpoint
from tatd3.run import load_state, read_population, write_population


class Checkpoints:
    """The checkpoint half of :class:`tatd3.trainer.Trainer` (whose ``__init__`` sets the
    members, the agent, ``step`` and the hooks these methods read)."""

    def put_on_grid(self, member: Member) -> None:
        """``member`` checkpoints next when the population does: ``next_checkpoint`` counts
        this process's lockstep steps, which a member that joined (or was continued from a
        checkpoint) does not share."""
        every = member.config.train.checkpoint_every
        member.next_checkpoint = (self.step // every + 1) * every

    def checkpoint(self) -> None:
        """Every member's ``latest.pt``; for a population, then its manifest; then
        ``hooks.on_checkpoint`` with the members saved; then the status line where one is
        printed."""
        saved = [m for m in self.members if not m.done]
        self._save_checkpoint()
        if self.hooks.on_checkpoint is not None:
            self.hooks.on_checkpoint(saved)
        if self.status:
            notices.status(self.status_line())

    def _save_checkpoint(self) -> None:
        for m in self.members:
            if not m.done:
                m.logger.sync()  # the store holds at least what the checkpoint holds
        if self.population_dir is None:
            for m in self.members:
                if not m.done:
                    save_checkpoint(m.paths.latest, m.full_state(self.agent))
            return
        # Stage every member's file, commit the step in the manifest, then rename: a kill
        # at any point leaves one consistent set (see tatd3.run.read_population).
        waiting = (MemberState.RUNNING, MemberState.DIVERGED)
        running = [m for m in self.members if m.state in waiting]
        for m in running:
            save_checkpoint(m.paths.pending_latest, m.full_state(self.agent))
        extra = self.hooks.manifest_extra() if self.hooks.manifest_extra else None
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
        """Continue every member from its checkpoint: its own ``latest.pt`` without a
        population directory (where a population continues at its first member's step), the
        manifest's consistent set with one."""
        if self.population_dir is None:
            for m in self.members:
                self._load_member(m, latest_checkpoint(m.run_dir))
            self.step = self.members[0].step
            return
        manifest = read_population(self.population_dir)
        self.step = int(manifest["step"])
        for m, entry in zip(self.members, manifest["members"], strict=True):
            state = MemberState(entry["state"])
            if state is MemberState.FINISHED:
                self._load_member(m, m.paths.final)
                if m.budget_reached():
                    m.end(state)
                    m.summary = entry["summary"]
                    m.logger.leave()  # closed before the resume: it stays as it was
                else:  # a resume that extends the budget: it trains on from its final state
                    self.put_on_grid(m)
            elif state in (MemberState.STOPPED, MemberState.FAILED):
                m.end(state, entry.get("reason") or f"{state.value} before the resume")
                m.logger.leave()
            elif state is MemberState.DIVERGED:  # waits for a PBT round to revive it
                m.end(state, entry["reason"])  # before the load, which replays it as such
                self._load_member(m, m.paths.checkpoint_at(self.step))
            else:
                self._load_member(m, m.paths.checkpoint_at(self.step))

    def _periodic_checkpoint(self, stop: bool) -> bool:
        """Checkpoint every ``train.checkpoint_every`` lockstep steps, or now on a stop
        request (``stop``). True when it did on a stop request: the caller stops."""
        if not any(not m.done for m in self.members):
            return False
        if stop:
            self.checkpoint()
            return True
        if self.step < self._next_checkpoint():
            return False
        every = self.members[0].config.train.checkpoint_every
        for m in self.members:
            m.next_checkpoint = (self.step // every + 1) * every
        self.checkpoint()
        return False

    def _next_checkpoint(self) -> int:
        return min(m.next_checkpoint for m in self.members)

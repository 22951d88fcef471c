"""A stacked agent's members: save and load each in the solo format, and change the stack.

:class:`tatd3.agent.TATD3Agent` holds P members as rows of stacked tensors; the methods here
are its member bookkeeping, apart from the update: a member's state as a solo agent's file
(so that each resumes on its own), a slot refilled, members leaving or joining the stack,
PBT's copy, a member's hyperparameters changed.
"""

from __future__ import annotations

import torch

from tatd3.config import SHARED_AGENT_KEYS, AgentConfig
from tatd3.groups import N_CRITICS
from tatd3.networks import append_member, copy_member, load_member, member_state, select_members

NETWORKS = ("actor", "critic", "actor_target", "critic_target")
# The per-member values an update leaves (read when logged).
LAST = ("last_critic_loss", "last_actor_loss", "last_q_mean", "last_critic_grad",
        "last_actor_grad")  # fmt: skip


class MemberStack:
    """Member bookkeeping for :class:`tatd3.agent.TATD3Agent` (whose ``__init__`` sets the
    networks, optimisers, generators and per-member lists these methods read)."""

    def state_dict(self) -> dict:
        """A one-member agent's state: everything needed to continue learning exactly."""
        assert self.n_members == 1, "a population saves member_state_dict(p) per member"
        return self.member_state_dict(0)

    def load_state_dict(self, state: dict) -> None:
        """Restore what :meth:`state_dict` saved."""
        assert self.n_members == 1, "a population loads load_member_state_dict(p, state)"
        self.load_member_state_dict(0, state)

    def member_state_dict(self, p: int) -> dict:
        """Member ``p``'s state in the one-member format (weights, targets, Adam moments,
        generator, update count): its file resumes as a solo run."""
        nets = {name: member_state(getattr(self, name), p, rows) for name, rows in self._nets()}
        return {
            **nets,
            "actor_optimizer": self.actor_optimizer.member_state(p),
            "critic_optimizer": self.critic_optimizer.member_state(p),
            "noise_generator": self.noise_generators[p].get_state(),
            "updates": self.member_updates[p],
        }

    def load_member_state_dict(self, p: int, state: dict) -> None:
        """Restore member ``p`` from a one-member state (:meth:`member_state_dict`)."""
        for name, rows in self._nets():
            load_member(getattr(self, name), p, rows, state[name])
        self.actor_optimizer.load_member_state(p, state["actor_optimizer"])
        self.critic_optimizer.load_member_state(p, state["critic_optimizer"])
        self.noise_generators[p].set_state(state["noise_generator"])
        self.member_updates[p] = int(state["updates"])

    def _fresh_member(self, cfg: AgentConfig, seed: int) -> dict:
        """A new member's actor and critic state (a solo agent's with ``seed``), after
        checking that ``cfg`` shares what the stack's shapes need."""
        assert not self.fixed, "a one-member agent's stack does not change"
        for key in SHARED_AGENT_KEYS:
            assert str(getattr(cfg, key)) == str(getattr(self.cfg, key)), f"agent.{key} differs"
        actor, critic = self._fresh_networks(seed)
        return {"actor": actor.state_dict(), "critic": critic.state_dict()}

    def reset_member(self, p: int, cfg: AgentConfig, seed: int) -> None:
        """Give population slot ``p`` a fresh member: new weights (initialised as a solo
        agent with ``seed``), zero Adam moments, its own hyperparameters and generator."""
        fresh = self._fresh_member(cfg, seed)
        for name, rows in self._nets():
            load_member(getattr(self, name), p, rows, fresh[name.removesuffix("_target")])
        self.actor_optimizer.reset(p, cfg.actor_lr)
        self.critic_optimizer.reset(p, cfg.critic_lr)
        self.noise_generators[p] = torch.Generator(device=self.device).manual_seed(seed)
        self.member_updates[p] = 0
        self.cfgs[p] = cfg
        self._set_hyper()

    @torch.no_grad()
    def keep_members(self, keep: list[int]) -> None:
        """Only the members ``keep`` (in that order) stay in the stack: the others' rows of
        every network, Adam moment and per-member value leave it, so the update, the Adam
        step and the Polyak average no longer compute them. Member ``keep[i]`` is member
        ``i`` afterwards, its state unchanged (a population's finished members leave)."""
        assert not self.fixed and keep, "a population keeps at least one member"
        index = torch.as_tensor(keep, dtype=torch.long, device=self.device)
        for name, rows in self._nets():
            select_members(getattr(self, name), index, rows)
        self.actor_optimizer.keep(index)
        self.critic_optimizer.keep(index)
        self.noise_generators = [self.noise_generators[p] for p in keep]
        self.member_updates = [self.member_updates[p] for p in keep]
        self.cfgs = [self.cfgs[p] for p in keep]
        self.n_members = len(keep)
        for name in LAST:
            setattr(self, name, getattr(self, name)[index].clone())
        self._set_hyper()

    @torch.no_grad()
    def add_member(self, cfg: AgentConfig, seed: int) -> int:
        """A fresh member joins the stack as its last member (initialised as a solo agent
        with ``seed``, as :meth:`reset_member` gives a slot); returns its index."""
        fresh = self._fresh_member(cfg, seed)
        for name, _ in self._nets():
            append_member(getattr(self, name), fresh[name.removesuffix("_target")])
        self.actor_optimizer.add(cfg.actor_lr)
        self.critic_optimizer.add(cfg.critic_lr)
        self.noise_generators.append(torch.Generator(device=self.device).manual_seed(seed))
        self.member_updates.append(0)
        self.cfgs.append(cfg)
        self.n_members += 1
        for name in LAST:
            last = getattr(self, name)
            setattr(self, name, torch.cat([last, last.new_zeros(1)]))
        self._set_hyper()
        return self.n_members - 1

    def copy_member(self, src: int, dst: int) -> None:
        """PBT's exploit: slot ``dst`` takes ``src``'s weights, targets, Adam moments, step
        counts, update counter and last losses (it keeps its own hyperparameters and generator)."""
        for name, rows in self._nets():
            copy_member(getattr(self, name), src, dst, rows)
        self.actor_optimizer.copy(src, dst)
        self.critic_optimizer.copy(src, dst)
        for name in LAST:
            last = getattr(self, name)
            last[dst] = last[src]  # until dst's own next update: none is NaN once copied
        self.member_updates[dst] = self.member_updates[src]

    def _nets(self) -> list[tuple[str, int]]:
        """Each stacked network's name and how many rows a member owns in it."""
        k = self.cfg.n_actors
        return [
            ("actor", k),
            ("critic", N_CRITICS),
            ("actor_target", k),
            ("critic_target", N_CRITICS),
        ]

    def set_member_config(self, p: int, cfg: AgentConfig) -> None:
        """Member ``p``'s hyperparameters change from now on (PBT's explore, a
        ``train.schedule`` entry); an lr schedule's factor applies on top at the next step."""
        for key in SHARED_AGENT_KEYS:
            assert str(getattr(cfg, key)) == str(getattr(self.cfg, key)), f"agent.{key} differs"
        self.cfgs[p] = cfg
        self.cfg = self.cfgs[0]
        self.actor_optimizer.set_lr(p, cfg.actor_lr)
        self.critic_optimizer.set_lr(p, cfg.critic_lr)
        self._set_hyper()

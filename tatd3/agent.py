"""The TATD3 agent: K actors and two critics, each an ensemble with stacked weights.

With ``n_actors=1`` and ``actor_q="q1"`` the update below is exactly TD3
(Fujimoto et al. 2018). Read it against docs/design.md, "TATD3, as this project implements it".

The agent always holds *members*: P of them with their own hyperparameters, stacked into one
ensemble of P x K actors and P x 2 critics (one batched matmul per layer for all of them),
and a solo run is a population of one. Batches are ``(P, B, ...)``: member p's rows come
from member p's buffer. Members whose batch sizes differ come as :class:`MemberGroup` s, one
per batch size: each group's forward uses its members' rows of the stacked weights (a
gather), and one backward over the sum of the groups' losses gives every member the gradient
of its own batch, with no padding rows computed. Member p starts from exactly the weights a
one-member agent with its seed has.
"""

from __future__ import annotations

import contextlib
import copy

import numpy as np
import torch

from tatd3.agent_members import MemberStack
from tatd3.buffer import Batch, MemberGroup
from tatd3.config import BF16, SHARED_AGENT_KEYS, AgentConfig
from tatd3.diagnostics import member_grad_norms
from tatd3.groups import N_CRITICS, MemberValues, Rows, group_rows, put_rows
from tatd3.networks import EnsembleMLP, member_ensemble, stack_ensembles
from tatd3.optim import MemberAdam, SoloAdam


def resolve_device(name: str) -> torch.device:
    """``auto`` picks CUDA when present, the CPU otherwise."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


class TATD3Agent(MemberStack):
    """Actors, critics, their target copies and optimisers, and the update rule.

    ``cfg`` and ``seed`` are one member's or lists of P members'. Member p is initialised
    exactly as a one-member agent with ``seed[p]``. ``optimizers=False`` builds one to act
    with only (it cannot update); ``networks`` (actor, critic) gives it those weights
    instead of fresh ones (``seed`` is then unused).

    An agent built for one member is *fixed*: its stack never grows or shrinks, so it steps
    with fused Adam (:class:`SoloAdam`, one kernel per parameter) and its networks take its
    one input as ``(B, in)``, shared by its K actors (or 2 critics) as one wide product: the
    TD3 author's form, and faster than K copies. A population keeps the batched form at
    every size (a stack its finished members left, down to one, included), so that a
    member's numbers do not depend on which others share the stack; ``stacked`` gives one
    member that form too (a population's member trained in a process of its own).
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        cfg: AgentConfig | list[AgentConfig],
        device: torch.device,
        seed: int | list[int],
        optimizers: bool = True,
        networks: tuple[EnsembleMLP, EnsembleMLP] | None = None,
        stacked: bool = False,
    ) -> None:
        cfgs = list(cfg) if isinstance(cfg, list | tuple) else [cfg]
        seeds = list(seed) if isinstance(seed, list | tuple) else [seed]
        assert len(cfgs) == len(seeds) >= 1, "one seed per member"
        for key in SHARED_AGENT_KEYS:
            assert len({str(getattr(c, key)) for c in cfgs}) == 1, f"agent.{key} differs"
        self.fixed = len(cfgs) == 1 and not stacked
        self.cfgs, self.cfg = cfgs, cfgs[0]
        self.n_members = len(cfgs)
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.device = device
        self._row_cache: dict[tuple[int, ...], Rows] = {}
        if networks is not None:
            assert not optimizers, "given networks are for acting only"
            self.actor, self.critic = networks
        else:
            actors, critics = zip(*(self._fresh_networks(s) for s in seeds), strict=True)
            self.actor = stack_ensembles(list(actors)).to(device)
            self.critic = stack_ensembles(list(critics)).to(device)
        if optimizers:
            self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
            self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
            self.actor_optimizer, self.critic_optimizer = self._optimizers()
        else:  # a policy to act with (evaluation): no targets, no Adam moments
            self.actor_optimizer = self.critic_optimizer = None
        self.noise_generators = [torch.Generator(device=device).manual_seed(s) for s in seeds]
        self.member_updates = [0] * self.n_members
        self._set_hyper()
        # Each member's last losses, as tensors: read (and synchronised) only when logged.
        self.last_critic_loss = torch.zeros(self.n_members, device=device)
        self.last_actor_loss = torch.zeros_like(self.last_critic_loss)
        self.last_q_mean = torch.zeros_like(self.last_critic_loss)
        # Each member's gradient norms of its last critic and actor step, measured only
        # while ``diagnose`` is set (the trainer sets it for the updates before a log).
        self.diagnose = False
        self.last_critic_grad = torch.zeros_like(self.last_critic_loss)
        self.last_actor_grad = torch.zeros_like(self.last_critic_loss)

    def _fresh_networks(self, seed: int) -> tuple[EnsembleMLP, EnsembleMLP]:
        """An actor and a critic ensemble initialised from ``seed``, as a solo agent's."""
        torch.manual_seed(seed)
        hidden = list(self.cfg.hidden_sizes)
        head32 = self.cfg.precision == "bf16_fp32_heads"
        actor = EnsembleMLP(
            self.cfg.n_actors, self.obs_dim, hidden, self.act_dim, "tanh", fp32_head=head32
        )
        critic = EnsembleMLP(
            N_CRITICS, self.obs_dim + self.act_dim, hidden, 1,
            layer_norm=self.cfg.critic_layer_norm,
            penultimate_norm=self.cfg.critic_penultimate_norm, fp32_head=head32,
        )  # fmt: skip
        return actor, critic

    def _optimizers(self) -> tuple:
        """The actors' and the critics' Adam: fused for a fixed agent (+4% updates/s on 1
        thread here; SoloAdam is torch's fused Adam without the import of torch._dynamo
        that torch.optim's first one costs), one learning rate per member for a population."""
        if self.fixed and self.device.type in ("cpu", "cuda"):
            return (
                SoloAdam(self.actor.parameters(), lr=self.cfg.actor_lr),
                SoloAdam(self.critic.parameters(), lr=self.cfg.critic_lr),
            )
        return (
            MemberAdam(self.actor.parameters(), [c.actor_lr for c in self.cfgs], self.cfg.n_actors),
            MemberAdam(self.critic.parameters(), [c.critic_lr for c in self.cfgs], N_CRITICS),
        )

    # A one-member agent's target-noise generator and update count.
    @property
    def noise_generator(self) -> torch.Generator:
        return self.noise_generators[0]

    @property
    def updates(self) -> int:
        return self.member_updates[0]

    def _split(self, x: torch.Tensor, n: int) -> torch.Tensor:
        """A network's ``(G * n, ...)`` output -> ``(G, n, ...)``: G members' n rows each."""
        return x.view(-1, n, *x.shape[1:])

    def _net_input(self, x: torch.Tensor) -> torch.Tensor:
        """``(G, B, in)``, one input per member, as the networks take it: a fixed agent's one
        ``(B, in)`` (see the class docstring)."""
        return x[0] if self.fixed else x

    # ----------------------------------------------------------------- acting
    def _autocast(self):
        if self.cfg.precision in BF16:
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def _low(self, name: str) -> list | None:
        """bf16 copies of a network's weights for forwards without weight gradients (made
        once per change of the weights: :meth:`EnsembleMLP.cast_weights`); None in fp32."""
        if self.cfg.precision not in BF16:
            return None
        return getattr(self, name).cast_weights(torch.bfloat16)

    @torch.inference_mode()
    def policy(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic actions in [-1, 1]: ``(P, N, obs_dim)`` (member p acts on row p) ->
        ``(P, N, act_dim)``."""
        obs_t = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        k = self.cfg.n_actors
        with self._autocast():
            out = self.actor(self._net_input(obs_t), weights=self._low("actor"))
            actions = self._split(out.float(), k)  # (P, K, N, A)
            if self.cfg.action_selection == "best_q" and k > 1:
                p, n = actions.shape[0], actions.shape[-2]
                obs_k = obs_t.unsqueeze(-3).expand(p, k, n, -1)
                x = torch.cat([obs_k, actions], dim=-1).reshape(p, k * n, -1)
                q = self.critic(self._net_input(x), weights=self._low("critic")).float()
                q = q.view(p, N_CRITICS, k, n).amin(-3)
                best = q.argmax(-2, keepdim=True)  # (P, 1, N)
                index = best.unsqueeze(-1).expand(*best.shape, actions.shape[-1])
                chosen = actions.gather(-3, index).squeeze(-3)
            else:
                chosen = actions.mean(-3)
        return chosen.cpu().numpy()

    def member_policy(self, p: int):
        """Member ``p``'s deterministic policy on ``(N, obs_dim)``, computed as a one-member
        agent with its weights computes it (so its evaluations equal a solo evaluation)."""
        agent = self if self.fixed else self.member_agent(p)
        return lambda obs: agent.policy(obs[None])[0]

    def member_agent(self, p: int) -> TATD3Agent:
        """A one-member agent holding a copy of member ``p``'s actor and critic (to act)."""
        networks = (
            member_ensemble(self.actor, p, self.cfg.n_actors),
            member_ensemble(self.critic, p, N_CRITICS),
        )
        return TATD3Agent(self.obs_dim, self.act_dim, self.cfgs[p], self.device, 0, False, networks)

    def explore(self, obs: np.ndarray, noise_std: float, rng: np.random.Generator) -> np.ndarray:
        """A one-member agent's behaviour action for one observation: policy + N(0,
        noise_std), clipped to [-1, 1]."""
        action = self.policy(obs[None, None])[0, 0]
        if noise_std > 0:
            action = action + rng.normal(0.0, noise_std, size=action.shape)
        return np.clip(action, -1.0, 1.0).astype(np.float32)

    # ----------------------------------------------------------------- learning
    def set_lr_factor(self, factor: float | list[float]) -> None:
        """Scale both optimisers' learning rates (for lr schedules); a list: per member."""
        factors = factor if isinstance(factor, list | tuple) else [factor] * self.n_members
        for optimizer, key in (
            (self.actor_optimizer, "actor_lr"),
            (self.critic_optimizer, "critic_lr"),
        ):
            lrs = [getattr(c, key) * f for c, f in zip(self.cfgs, factors, strict=True)]
            optimizer.set_lrs(lrs)

    def _set_hyper(self) -> None:
        """Members' hyperparameters changed (or were set): the update's values follow."""
        self._hyper = MemberValues(self.cfgs, self.device)
        self._row_cache.clear()

    def _rows(self, members: list[int] | None = None) -> Rows:
        """The rows and hyperparameters of ``members`` (default: every member)."""
        everyone = list(range(self.n_members))
        if members is None or list(members) == everyone:
            return group_rows(None, self.n_members, self.cfg.n_actors, self._hyper, self.device)
        key = tuple(members)
        if key not in self._row_cache:
            self._row_cache[key] = group_rows(
                list(members), self.n_members, self.cfg.n_actors, self._hyper, self.device
            )
        return self._row_cache[key]

    def _target_noise(self, shape: torch.Size, rows: Rows) -> torch.Tensor:
        """Each member's target-smoothing noise from its own generator, clipped."""
        gens = [self.noise_generators[p] for p in rows.members]
        noise = torch.stack([torch.randn(shape[1:], generator=g, device=self.device) for g in gens])
        noise = noise * rows.policy_noise
        if isinstance(rows.noise_clip, float):
            return noise.clamp(-rows.noise_clip, rows.noise_clip)
        return torch.maximum(torch.minimum(noise, rows.noise_clip), -rows.noise_clip)

    def _dropout(self, rows: Rows):
        """DroQ's dropout for one critic forward of an update (None when
        ``agent.critic_dropout`` is 0): each member's masks come from its own generator, as
        its target noise does, so that a member draws what it would alone."""
        rate = self.cfg.critic_dropout
        if rate == 0.0:
            return None
        gens = [self.noise_generators[p] for p in rows.members]

        def drop(x: torch.Tensor) -> torch.Tensor:  # (G * rows, B, h)
            shape = (x.shape[0] // len(gens), *x.shape[1:])
            keep = torch.cat([torch.rand(shape, generator=g, device=x.device) for g in gens])
            return x * (keep >= rate) / (1.0 - rate)

        return drop

    def critic_target_value(self, batch: Batch, rows: Rows | None = None) -> torch.Tensor:
        """y = r + gamma (1 - terminated) min_j Q'_j(s', a'), a' from the smoothed target policy
        (with n-step returns, r the k steps' discounted sum, s' the state after them and
        gamma^k for gamma).

        ``rows``: the group of members ``batch`` belongs to (default: all of them).
        """
        rows = rows or self._rows()
        with torch.no_grad(), self._autocast():
            noise = self._target_noise(batch.action.shape, rows)
            actions = self.actor_target(
                self._net_input(batch.next_obs), members=rows.actor,
                weights=self._low("actor_target"),
            )  # fmt: skip
            mean_action = self._split(actions.float(), self.cfg.n_actors).mean(-3)
            next_action = (mean_action + noise).clamp(-1, 1)
            next_x = torch.cat([batch.next_obs, next_action], dim=-1)
            next_q = self.critic_target(
                self._net_input(next_x), members=rows.critic,
                weights=self._low("critic_target"), dropout=self._dropout(rows),
            ).float()  # fmt: skip
            min_next_q = self._split(next_q.squeeze(-1), N_CRITICS).amin(-2)  # (G, B)
            # n-step returns: each row's gamma^k (agent.n_step; the batch's reward is the sum)
            gamma = rows.gamma if batch.discount is None else batch.discount
            return batch.reward + gamma * (1.0 - batch.terminated) * min_next_q

    def critic_loss(
        self, batch: Batch, target: torch.Tensor, rows: Rows | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Sum over both critics and the members of the mean squared TD error; also each
        member's loss (detached, ``(G,)``) and Q(s, a) (``(G, 2, B)``)."""
        rows = rows or self._rows()
        with self._autocast():
            x = torch.cat([batch.obs, batch.action], dim=-1)
            q = self.critic(self._net_input(x), members=rows.critic, dropout=self._dropout(rows))
            q = q.float().squeeze(-1)
        q = self._split(q, N_CRITICS)  # (G, 2, B)
        per_critic = ((q - target.unsqueeze(-2)) ** 2).mean(-1)  # (G, 2)
        return per_critic.sum(), per_critic.detach().sum(-1), q

    def actor_loss(
        self, obs: torch.Tensor, rows: Rows | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Sum over actors k (and members) of -mean Q(s, mu_k(s)), Q = min_j Q_j (``min``) or
        Q_1 (``q1``); also each member's loss (detached, ``(G,)``)."""
        rows = rows or self._rows()
        with self._autocast():
            k = self.cfg.n_actors
            actions = self.actor(self._net_input(obs), members=rows.actor).float()
            actions = self._split(actions, k)  # (G, K, B, A)
            g, b = actions.shape[0], actions.shape[-2]
            obs_k = obs.unsqueeze(-3).expand(g, k, b, -1)
            x = self._net_input(torch.cat([obs_k, actions], dim=-1).reshape(g, k * b, -1))
            frozen = self._low("critic")  # the critics take no weight gradient here
            drop = self._dropout(rows)
            if self.cfg.actor_q == "q1":
                q = self.critic(x, members=rows.q1, weights=frozen, dropout=drop)
                q = q.float().view(g, k, b)
            else:
                q = self.critic(x, members=rows.critic, weights=frozen, dropout=drop).float()
                q = q.view(g, N_CRITICS, k, b).amin(-3)
        per_actor = q.mean(-1)  # (G, K)
        return -per_actor.sum(), -per_actor.detach().sum(-1)

    def update(self, batch: Batch | list[MemberGroup], active: np.ndarray | None = None) -> bool:
        """One critic step and, every ``policy_delay`` of a member's steps, one actor step and
        Polyak update: TD3's update, for every member at once. One piece, as sfujim's TD3
        update is, so that it reads in the paper's order.

        ``batch`` is one ``(P, B, ...)`` batch, or :class:`MemberGroup` s (members with
        different batch sizes). ``active`` (``(P,)`` bools, default all) says which members
        learn this step; the others keep their weights, moments and counters exactly (with
        groups, every active member must be in one). Returns whether any actor (and its
        targets) was updated.
        """
        groups = self._groups(batch, active)
        if not groups:
            return False
        active, rows = groups.active, groups.rows
        # The critics: y = r + gamma min_j Q'_j(s', a'), then one step on sum_j (Q_j - y)^2.
        losses = []
        for group, r in zip(groups, rows, strict=True):
            target = self.critic_target_value(group.batch, r)
            loss, per_member, q = self.critic_loss(group.batch, target, r)
            losses.append(loss)
            self.last_critic_loss = _put(self.last_critic_loss, r, per_member)
            self.last_q_mean = _put(self.last_q_mean, r, q.detach().mean(dim=(-2, -1)))
        self.critic_optimizer.zero_grad()
        _total(losses).backward()
        self._record_grads("critic", None)
        self.critic_optimizer.step(_mask(active, self.device))
        # The actors, every policy_delay of each member's own critic steps.
        ticks = np.zeros(self.n_members, bool)
        for p in np.flatnonzero(active):
            self.member_updates[p] += 1
            ticks[p] = self.member_updates[p] % self.cfgs[p].policy_delay == 0
        if not ticks.any():
            return False
        self.critic.requires_grad_(False)  # the actor step computes no critic weight gradient
        losses, last = [], self.last_actor_loss
        for group, r in zip(groups, rows, strict=True):
            if ticks[group.members].any():
                loss, per_member = self.actor_loss(group.batch.obs, r)
                losses.append(loss)
                last = _put(last, r, per_member)
        self.actor_optimizer.zero_grad()
        _total(losses).backward()
        tick_mask = _mask(ticks, self.device)
        self._record_grads("actor", tick_mask)
        self.actor_optimizer.step(tick_mask)
        self.critic.requires_grad_(True)
        # A member between its actor steps keeps its last actor loss.
        self.last_actor_loss = last if tick_mask is None else torch.where(
            tick_mask > 0, last, self.last_actor_loss
        )  # fmt: skip
        self.polyak_update(tick_mask)
        return True

    def _record_grads(self, net: str, stepped: torch.Tensor | None) -> None:
        """While ``diagnose``: each member's gradient norm of this step of ``net`` (a member
        whose step is masked off by ``stepped`` keeps its last)."""
        if not self.diagnose:
            return
        norms = member_grad_norms(getattr(self, net), self.n_members)
        name = f"last_{net}_grad"
        if stepped is not None:
            norms = torch.where(stepped > 0, norms, getattr(self, name))
        setattr(self, name, norms)

    @torch.no_grad()
    def member_values(self, p: int, obs: torch.Tensor, action: torch.Tensor) -> tuple:
        """Member ``p``'s min_j Q_j(s, a) ``(T,)`` and its K actors' mu_k(s) ``(K, T, A)``
        on ``obs`` ``(T, obs_dim)`` and ``action`` ``(T, act_dim)``, as its update sees them."""
        rows = self._rows([p])
        obs, action = obs.to(self.device), action.to(self.device)
        with self._autocast():
            x = torch.cat([obs, action], dim=-1)[None]
            q = self.critic(self._net_input(x), members=rows.critic).float()
            mu = self.actor(self._net_input(obs[None]), members=rows.actor).float()
        return q.squeeze(-1).amin(0), mu

    def _groups(self, batch: Batch | list[MemberGroup], active) -> _Groups:
        """The update's member groups with their rows and the members that learn (none:
        an empty list)."""
        active = np.ones(self.n_members, bool) if active is None else np.asarray(active, bool)
        if not active.any():
            return _Groups([], active, [])
        if isinstance(batch, Batch):
            groups = [MemberGroup(list(range(self.n_members)), batch)]
        else:
            groups = batch
            grouped = np.zeros(self.n_members, bool)
            for group in groups:
                grouped[group.members] = True
            assert grouped[active].all(), "an active member has no batch"
        return _Groups(groups, active, [self._rows(group.members) for group in groups])

    @torch.no_grad()
    def polyak_update(self, mask: torch.Tensor | None = None) -> None:
        """target <- (1 - tau) target + tau online, for actors and critics (per member)."""
        tau = self._hyper.tau
        if isinstance(tau, float) and mask is None:
            for online, target in (
                (self.actor, self.actor_target),
                (self.critic, self.critic_target),
            ):
                torch._foreach_lerp_(list(target.parameters()), list(online.parameters()), tau)
            return
        tau_vec = self._hyper.tau_vector if mask is None else self._hyper.tau_vector * mask
        for online, target, rows in (
            (self.actor, self.actor_target, self.cfg.n_actors),
            (self.critic, self.critic_target, N_CRITICS),
        ):
            # lerp with a weight per row gives a row exactly what lerp with its scalar tau
            # gives, and a masked row (weight 0) exactly its old value: a member's targets
            # do not depend on which others share the stack.
            weights = tau_vec.repeat_interleave(rows)
            targets, onlines = list(target.parameters()), list(online.parameters())
            torch._foreach_lerp_(
                targets, onlines, [weights.view(-1, *([1] * (t.dim() - 1))) for t in targets]
            )


class _Groups(list):
    """An update's member groups (a list of :class:`MemberGroup`), with ``rows`` (each
    group's :class:`Rows`) and ``active`` (which members learn)."""

    def __init__(self, groups: list[MemberGroup], active: np.ndarray, rows: list[Rows]) -> None:
        super().__init__(groups)
        self.active, self.rows = active, rows


def _mask(flags: np.ndarray, device: torch.device) -> torch.Tensor | None:
    """``(P,)`` 0/1 of the members that step, or None when every member does."""
    if flags.all():
        return None
    return torch.as_tensor(flags, dtype=torch.float32).to(device)


def _put(values: torch.Tensor, rows: Rows, new: torch.Tensor) -> torch.Tensor:
    """``values`` with the rows of ``rows``' members set to ``new`` (all rows: ``new``)."""
    if rows.index is None:
        return new
    values = values.clone()
    put_rows(values, rows.index, new)
    return values


def _total(losses: list[torch.Tensor]) -> torch.Tensor:
    total = losses[0]
    for loss in losses[1:]:
        total = total + loss
    return total

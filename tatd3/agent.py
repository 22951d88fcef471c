"""The TATD3 agent: K actors and two critics, each an ensemble with stacked weights.

With ``n_actors=1`` and ``actor_q="q1"`` the update below is exactly TD3
(Fujimoto et al. 2018). Read it against docs/design.md, "TATD3, as this project implements it".

One agent object also trains a *population*: P members with their own hyperparameters,
stacked into one ensemble of P x K actors and P x 2 critics (one batched matmul per layer
for all of them). Batches are then ``(P, B, ...)``: member p's rows come from member p's
buffer. Members whose batch sizes differ come as :class:`MemberGroup` s, one per batch size:
each group's forward uses its members' rows of the stacked weights (a gather), and one
backward over the sum of the groups' losses gives every member the gradient of its own
batch, with no padding rows computed. A solo agent (P = 1) takes ``(B, ...)`` batches with
no member axis, so its update is op for op the TD3 author's (and a population's member p
starts from exactly the weights a solo agent with its seed would have).
"""

from __future__ import annotations

import contextlib
import copy

import numpy as np
import torch

from tatd3.agent_members import SHARED_AGENT_KEYS, MemberStack
from tatd3.buffer import Batch, MemberGroup
from tatd3.config import AgentConfig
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

    ``cfg`` and ``seed`` are one member's (a solo agent) or lists of P members' (a
    population). Member p is initialised exactly as a solo agent with ``seed[p]``.
    ``optimizers=False`` builds one to act with only (it cannot update); ``networks``
    (actor, critic) gives it those weights instead of fresh ones (``seed`` is then unused).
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
        stacked: bool | None = None,
    ) -> None:
        cfgs = list(cfg) if isinstance(cfg, list | tuple) else [cfg]
        seeds = list(seed) if isinstance(seed, list | tuple) else [seed]
        assert len(cfgs) == len(seeds) >= 1, "one seed per member"
        # A population's agent keeps its member axis when members leave it (down to one):
        # ``solo`` is the TD3 author's form, chosen once, not a population of one.
        self.solo = len(cfgs) == 1 if stacked is None else not stacked
        for key in SHARED_AGENT_KEYS:
            assert len({str(getattr(c, key)) for c in cfgs}) == 1, f"agent.{key} differs"
        self.cfgs, self.cfg = cfgs, cfgs[0]
        self.n_members = len(cfgs)
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.device = device
        solo = self.solo
        # bf16 copies of weights (see _low) and the rows of member groups (see _rows).
        self._casts: dict[str, list] = {}
        self._row_cache: dict[tuple[int, ...], Rows] = {}
        self._templates: tuple[dict, dict] | None = None
        if networks is not None:
            assert not optimizers, "given networks are for acting only"
            self.actor, self.critic = networks
        else:
            actors, critics = zip(*(self._fresh_networks(s) for s in seeds), strict=True)
            self.actor = (actors[0] if solo else stack_ensembles(list(actors))).to(device)
            self.critic = (critics[0] if solo else stack_ensembles(list(critics))).to(device)
        if optimizers:
            self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
            self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
            self.actor_optimizer, self.critic_optimizer = self._optimizers()
        else:  # a policy to act with (evaluation): no targets, no Adam moments
            self.actor_optimizer = self.critic_optimizer = None
        self.noise_generators = [torch.Generator(device=device).manual_seed(s) for s in seeds]
        self.member_updates = [0] * self.n_members
        self._set_hyper()
        # Last losses as tensors: read (and synchronised) only when logged; per member.
        self.last_critic_loss = torch.zeros(() if solo else (self.n_members,), device=device)
        self.last_actor_loss = torch.zeros_like(self.last_critic_loss)
        self.last_q_mean = torch.zeros_like(self.last_critic_loss)

    def _fresh_networks(self, seed: int) -> tuple[EnsembleMLP, EnsembleMLP]:
        """An actor and a critic ensemble initialised from ``seed``, as a solo agent's."""
        torch.manual_seed(seed)
        hidden = list(self.cfg.hidden_sizes)
        actor = EnsembleMLP(self.cfg.n_actors, self.obs_dim, hidden, self.act_dim, "tanh")
        critic = EnsembleMLP(N_CRITICS, self.obs_dim + self.act_dim, hidden, 1)
        return actor, critic

    def _optimizers(self) -> tuple:
        """The actors' and the critics' Adam."""
        if self.solo:
            # The one solo-only piece of the agent: fused Adam, one kernel per parameter for
            # the whole step (+4% updates/s on 1 thread here); SoloAdam is torch's fused
            # Adam without the import of torch._dynamo that torch.optim's first one costs.
            adam = SoloAdam if self.device.type in ("cpu", "cuda") else torch.optim.Adam
            return (
                adam(self.actor.parameters(), lr=self.cfg.actor_lr),
                adam(self.critic.parameters(), lr=self.cfg.critic_lr),
            )
        return (
            MemberAdam(self.actor.parameters(), [c.actor_lr for c in self.cfgs], self.cfg.n_actors),
            MemberAdam(self.critic.parameters(), [c.critic_lr for c in self.cfgs], N_CRITICS),
        )

    # A solo agent's target-noise generator and update count.
    @property
    def noise_generator(self) -> torch.Generator:
        return self.noise_generators[0]

    @property
    def updates(self) -> int:
        return self.member_updates[0]

    def _split(self, x: torch.Tensor, n: int) -> torch.Tensor:
        """``(G * n, ...)`` -> ``(G, n, ...)`` for (G members of) a population; a solo agent's
        is unchanged."""
        return x if self.solo else x.view(-1, n, *x.shape[1:])

    # ----------------------------------------------------------------- acting
    def _autocast(self):
        if self.cfg.precision == "bf16":
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def _low(self, name: str) -> list | None:
        """bf16 copies of a network's weights for forwards without weight gradients, made
        once per optimizer (or Polyak) step rather than at every forward; None in fp32.

        The values are what autocast's per-forward cast gives, so results do not change.
        """
        if self.cfg.precision != "bf16":
            return None
        if name not in self._casts:
            # Normal tensors even when first made while acting: the actor step reuses them.
            with torch.inference_mode(False):
                self._casts[name] = getattr(self, name).cast_weights(torch.bfloat16)
        return self._casts[name]

    def _stale(self, *names: str) -> None:
        """Weights of ``names`` changed: their low-precision copies must be made again."""
        for name in names:
            self._casts.pop(name, None)

    @torch.inference_mode()
    def policy(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic actions in [-1, 1] for observations ``(N, obs_dim)``.

        A population takes ``(P, N, obs_dim)`` (member p acts on row p) and returns
        ``(P, N, act_dim)``.
        """
        obs_t = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        k = self.cfg.n_actors
        with self._autocast():
            actions = self._split(self.actor(obs_t, weights=self._low("actor")).float(), k)
            if self.cfg.action_selection == "best_q" and k > 1:
                prefix, n = actions.shape[:-3], actions.shape[-2]
                obs_k = obs_t.unsqueeze(-3).expand(*prefix, k, n, -1)
                x = torch.cat([obs_k, actions], dim=-1).reshape(*prefix, k * n, -1)
                q = self.critic(x, weights=self._low("critic")).float()
                q = q.view(*prefix, N_CRITICS, k, n).amin(-3)
                best = q.argmax(-2, keepdim=True)  # ([P,] 1, N)
                index = best.unsqueeze(-1).expand(*best.shape, actions.shape[-1])
                chosen = actions.gather(-3, index).squeeze(-3)
            else:
                chosen = actions.mean(-3)
        return chosen.cpu().numpy()

    def member_policy(self, p: int):
        """Member ``p``'s deterministic policy on ``(N, obs_dim)``, computed as a solo agent
        with its weights computes it (so its evaluations equal a solo evaluation)."""
        if self.solo:
            return self.policy
        solo = self.member_agent(p)
        return solo.policy

    def member_agent(self, p: int) -> TATD3Agent:
        """A solo agent holding a copy of member ``p``'s actor and critic (for acting only)."""
        networks = (
            member_ensemble(self.actor, p, self.cfg.n_actors),
            member_ensemble(self.critic, p, N_CRITICS),
        )
        return TATD3Agent(self.obs_dim, self.act_dim, self.cfgs[p], self.device, 0, False, networks)

    def explore(self, obs: np.ndarray, noise_std: float, rng: np.random.Generator) -> np.ndarray:
        """Behaviour action for one observation: policy + N(0, noise_std), clipped to [-1, 1]."""
        action = self.policy(obs[None])[0]
        if noise_std > 0:
            action = action + rng.normal(0.0, noise_std, size=action.shape)
        return np.clip(action, -1.0, 1.0).astype(np.float32)

    # ----------------------------------------------------------------- learning
    def set_lr_factor(self, factor: float | list[float]) -> None:
        """Scale both optimisers' learning rates (for lr schedules); a list: per member."""
        if self.solo:
            factor = factor[0] if isinstance(factor, list | tuple) else factor
            for group in self.actor_optimizer.param_groups:
                group["lr"] = self.cfg.actor_lr * factor
            for group in self.critic_optimizer.param_groups:
                group["lr"] = self.cfg.critic_lr * factor
            return
        factors = factor if isinstance(factor, list | tuple) else [factor] * self.n_members
        for optimizer, key in (
            (self.actor_optimizer, "actor_lr"),
            (self.critic_optimizer, "critic_lr"),
        ):
            optimizer.lr.copy_(
                torch.tensor([getattr(c, key) * f for c, f in zip(self.cfgs, factors, strict=True)])
            )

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
        if self.solo:
            noise = torch.randn(shape, generator=self.noise_generator, device=self.device)
        else:
            gens = [self.noise_generators[p] for p in rows.members]
            noise = torch.stack(
                [torch.randn(shape[1:], generator=g, device=self.device) for g in gens]
            )
        noise = noise * rows.policy_noise
        if isinstance(rows.noise_clip, float):
            return noise.clamp(-rows.noise_clip, rows.noise_clip)
        return torch.maximum(torch.minimum(noise, rows.noise_clip), -rows.noise_clip)

    def critic_target_value(self, batch: Batch, rows: Rows | None = None) -> torch.Tensor:
        """y = r + gamma (1 - terminated) min_j Q'_j(s', a'), a' from the smoothed target policy.

        ``rows``: the group of members ``batch`` belongs to (default: all of them).
        """
        rows = rows or self._rows()
        with torch.no_grad(), self._autocast():
            noise = self._target_noise(batch.action.shape, rows)
            actions = self.actor_target(
                batch.next_obs, members=rows.actor, weights=self._low("actor_target")
            )
            mean_action = self._split(actions.float(), self.cfg.n_actors).mean(-3)
            next_action = (mean_action + noise).clamp(-1, 1)
            next_x = torch.cat([batch.next_obs, next_action], dim=-1)
            next_q = self.critic_target(
                next_x, members=rows.critic, weights=self._low("critic_target")
            ).float()
            min_next_q = self._split(next_q.squeeze(-1), N_CRITICS).amin(-2)  # ([P,] B)
            return batch.reward + rows.gamma * (1.0 - batch.terminated) * min_next_q

    def critic_loss(
        self, batch: Batch, target: torch.Tensor, rows: Rows | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Sum over both critics (and members) of the mean squared TD error; also each
        member's loss (detached; ``rows``' members, ``()`` for a solo agent) and Q(s, a)."""
        rows = rows or self._rows()
        with self._autocast():
            x = torch.cat([batch.obs, batch.action], dim=-1)
            q = self.critic(x, members=rows.critic).float().squeeze(-1)
        q = self._split(q, N_CRITICS)  # ([G,] 2, B)
        if self.solo:
            loss = ((q - target) ** 2).mean(dim=1).sum()
            return loss, loss.detach(), q
        per_critic = ((q - target.unsqueeze(-2)) ** 2).mean(-1)  # (G, 2)
        return per_critic.sum(), per_critic.detach().sum(-1), q

    def actor_loss(
        self, obs: torch.Tensor, rows: Rows | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Sum over actors k of -mean Q(s, mu_k(s)), Q = min_j Q_j (``min``) or Q_1 (``q1``);
        also each member's loss (detached; ``()`` for a solo agent)."""
        rows = rows or self._rows()
        with self._autocast():
            k = self.cfg.n_actors
            actions = self._split(self.actor(obs, members=rows.actor).float(), k)  # ([G,] K, B, A)
            prefix, b = actions.shape[:-3], actions.shape[-2]
            obs_k = (
                obs.expand(k, b, -1) if not prefix else obs.unsqueeze(-3).expand(*prefix, k, b, -1)
            )
            x = torch.cat([obs_k, actions], dim=-1).reshape(*prefix, k * b, -1)
            frozen = self._low("critic")  # the critics take no weight gradient here
            if self.cfg.actor_q == "q1":
                q = self.critic(x, members=rows.q1, weights=frozen).float().view(*prefix, k, b)
            else:
                q = self.critic(x, members=rows.critic, weights=frozen).float()
                q = q.view(*prefix, N_CRITICS, k, b).amin(-3)
        if not prefix:
            loss = -q.mean(dim=1).sum()
            return loss, loss.detach()
        per_actor = q.mean(-1)  # (G, K)
        return -per_actor.sum(), -per_actor.detach().sum(-1)

    def update(self, batch: Batch | list[MemberGroup], active: np.ndarray | None = None) -> bool:
        """One critic step and, every ``policy_delay`` calls, one actor step and Polyak update.

        A population takes one ``(P, B, ...)`` batch, or :class:`MemberGroup` s (members with
        different batch sizes). Its ``active`` (``(P,)`` bools, default all) says which
        members learn this step; the others keep their weights, moments and counters
        exactly (with groups, every active member must be in one). Returns whether any
        actor (and its targets) was updated.
        """
        if not self.solo:
            groups = (
                [MemberGroup(list(range(self.n_members)), batch)]
                if isinstance(batch, Batch)
                else batch
            )
            return self._update_population(groups, active)
        target = self.critic_target_value(batch)
        critic_loss, self.last_critic_loss, q = self.critic_loss(batch, target)
        self.critic_optimizer.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_optimizer.step()
        self._stale("critic")
        self.last_q_mean = q.detach().mean()
        self.member_updates[0] += 1
        if self.member_updates[0] % self.cfg.policy_delay != 0:
            return False
        # Freeze the critics so the actor step computes no critic weight gradients.
        self.critic.requires_grad_(False)
        actor_loss, self.last_actor_loss = self.actor_loss(batch.obs)
        self.actor_optimizer.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_optimizer.step()
        self._stale("actor")
        self.critic.requires_grad_(True)
        self.polyak_update()
        return True

    def _update_population(self, groups: list[MemberGroup], active: np.ndarray | None) -> bool:
        active = np.ones(self.n_members, bool) if active is None else np.asarray(active, bool)
        if not active.any():
            return False
        grouped = np.zeros(self.n_members, bool)
        for group in groups:
            grouped[group.members] = True
        assert grouped[active].all(), "an active member has no batch"
        mask = None if active.all() else self._on_device(active)
        rows = [self._rows(group.members) for group in groups]
        critic_loss = 0.0
        member_loss, q_mean = self.last_critic_loss.clone(), self.last_q_mean.clone()
        for group, r in zip(groups, rows, strict=True):
            target = self.critic_target_value(group.batch, r)
            loss, per_member, q = self.critic_loss(group.batch, target, r)
            critic_loss = critic_loss + loss
            put_rows(member_loss, r.index, per_member)
            put_rows(q_mean, r.index, q.detach().mean(dim=(-2, -1)))
        self.critic_optimizer.zero_grad()
        critic_loss.backward()
        self.critic_optimizer.step(mask)
        self._stale("critic")
        self.last_critic_loss, self.last_q_mean = member_loss, q_mean
        ticks = np.zeros(self.n_members, bool)
        for p in np.flatnonzero(active):
            self.member_updates[p] += 1
            ticks[p] = self.member_updates[p] % self.cfgs[p].policy_delay == 0
        if not ticks.any():
            return False
        tick_mask = None if ticks.all() else self._on_device(ticks)
        self.critic.requires_grad_(False)
        actor_loss = 0.0
        member_loss = self.last_actor_loss.clone()
        for group, r in zip(groups, rows, strict=True):
            if ticks[group.members].any():
                loss, per_member = self.actor_loss(group.batch.obs, r)
                actor_loss = actor_loss + loss
                put_rows(member_loss, r.index, per_member)
        self.actor_optimizer.zero_grad()
        actor_loss.backward()
        self.actor_optimizer.step(tick_mask)
        self._stale("actor")
        self.critic.requires_grad_(True)
        self.last_actor_loss = torch.where(
            self._on_device(ticks) > 0, member_loss, self.last_actor_loss
        )
        self.polyak_update(tick_mask)
        return True

    def _on_device(self, flags: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(flags, dtype=torch.float32).to(self.device)

    @torch.no_grad()
    def polyak_update(self, mask: torch.Tensor | None = None) -> None:
        """target <- (1 - tau) target + tau online, for actors and critics (per member)."""
        self._stale("actor_target", "critic_target")
        tau = self._hyper.tau
        if self.solo or (isinstance(tau, float) and mask is None):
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

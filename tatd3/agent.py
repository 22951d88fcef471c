"""The TATD3 agent: K actors and two critics, each an ensemble with stacked weights.

With ``n_actors=1`` and ``actor_q="q1"`` the update below is exactly TD3
(Fujimoto et al. 2018). Read it against docs/design.md, "TATD3, as this project implements it".
"""

from __future__ import annotations

import contextlib
import copy
from dataclasses import dataclass

import numpy as np
import torch

from tatd3.config import AgentConfig
from tatd3.networks import EnsembleMLP

N_CRITICS = 2


@dataclass
class Batch:
    """A sampled minibatch; ``terminated`` is 1 only for a real termination, not a time limit."""

    obs: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    next_obs: torch.Tensor
    terminated: torch.Tensor


def resolve_device(name: str) -> torch.device:
    """``auto`` picks CUDA when present, the CPU otherwise."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


class TATD3Agent:
    """Actors, critics, their target copies and optimisers, and the update rule."""

    def __init__(
        self, obs_dim: int, act_dim: int, cfg: AgentConfig, device: torch.device, seed: int
    ) -> None:
        self.cfg = cfg
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.device = device
        torch.manual_seed(seed)
        hidden = list(cfg.hidden_sizes)
        self.actor = EnsembleMLP(cfg.n_actors, obs_dim, hidden, act_dim, "tanh").to(device)
        self.critic = EnsembleMLP(N_CRITICS, obs_dim + act_dim, hidden, 1).to(device)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        # Fused Adam: one kernel per parameter for the whole step (+4% updates/s on 1 thread
        # here, nothing measurable on 2).
        fused = device.type in ("cpu", "cuda")
        self.actor_optimizer = torch.optim.Adam(
            self.actor.parameters(), lr=cfg.actor_lr, fused=fused
        )
        self.critic_optimizer = torch.optim.Adam(
            self.critic.parameters(), lr=cfg.critic_lr, fused=fused
        )
        self.noise_generator = torch.Generator(device=device).manual_seed(seed)
        self.updates = 0
        # Last losses as tensors: read (and synchronised) only when logged.
        self.last_critic_loss = torch.zeros(())
        self.last_actor_loss = torch.zeros(())
        self.last_q_mean = torch.zeros(())

    # ----------------------------------------------------------------- acting
    def _autocast(self):
        if self.cfg.precision == "bf16":
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    @torch.inference_mode()
    def policy(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic actions in [-1, 1] for a batch ``(N, obs_dim)`` of observations."""
        obs_t = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        with self._autocast():
            actions = self.actor(obs_t).float()  # (K, N, A)
            if self.cfg.action_selection == "best_q" and self.cfg.n_actors > 1:
                k, n, _ = actions.shape
                x = torch.cat([obs_t.expand(k, n, -1), actions], dim=-1).reshape(k * n, -1)
                q = self.critic(x).float().view(N_CRITICS, k, n).amin(0)  # (K, N)
                best = q.argmax(0)  # (N,)
                chosen = actions[best, torch.arange(n, device=self.device)]
            else:
                chosen = actions.mean(0)
        return chosen.cpu().numpy()

    def explore(self, obs: np.ndarray, noise_std: float, rng: np.random.Generator) -> np.ndarray:
        """Behaviour action for one observation: policy + N(0, noise_std), clipped to [-1, 1]."""
        action = self.policy(obs[None])[0]
        if noise_std > 0:
            action = action + rng.normal(0.0, noise_std, size=action.shape)
        return np.clip(action, -1.0, 1.0).astype(np.float32)

    # ----------------------------------------------------------------- learning
    def set_lr_factor(self, factor: float) -> None:
        """Scale both optimisers' learning rates (for lr schedules)."""
        for group in self.actor_optimizer.param_groups:
            group["lr"] = self.cfg.actor_lr * factor
        for group in self.critic_optimizer.param_groups:
            group["lr"] = self.cfg.critic_lr * factor

    def critic_target_value(self, batch: Batch) -> torch.Tensor:
        """y = r + gamma (1 - terminated) min_j Q'_j(s', a'), a' from the smoothed target policy."""
        cfg = self.cfg
        with torch.no_grad(), self._autocast():
            noise = torch.randn(
                batch.action.shape, generator=self.noise_generator, device=self.device
            )
            noise = (noise * cfg.policy_noise).clamp(-cfg.noise_clip, cfg.noise_clip)
            next_action = (self.actor_target(batch.next_obs).float().mean(0) + noise).clamp(-1, 1)
            next_q = self.critic_target(torch.cat([batch.next_obs, next_action], dim=-1)).float()
            min_next_q = next_q.squeeze(-1).amin(0)  # (B,)
            return batch.reward + cfg.gamma * (1.0 - batch.terminated) * min_next_q

    def critic_loss(self, batch: Batch, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Sum over both critics of the mean squared TD error; also returns Q(s, a)."""
        with self._autocast():
            q = self.critic(torch.cat([batch.obs, batch.action], dim=-1)).float().squeeze(-1)
        return ((q - target) ** 2).mean(dim=1).sum(), q

    def actor_loss(self, obs: torch.Tensor) -> torch.Tensor:
        """Sum over actors k of -mean Q(s, mu_k(s)), Q = min_j Q_j (``min``) or Q_1 (``q1``)."""
        with self._autocast():
            actions = self.actor(obs).float()  # (K, B, A)
            k, b, _ = actions.shape
            x = torch.cat([obs.expand(k, b, -1), actions], dim=-1).reshape(k * b, -1)
            if self.cfg.actor_q == "q1":
                q = self.critic(x, members=slice(0, 1)).float().view(k, b)
            else:
                q = self.critic(x).float().view(N_CRITICS, k, b).amin(0)
        return -q.mean(dim=1).sum()

    def update(self, batch: Batch) -> bool:
        """One critic step and, every ``policy_delay`` calls, one actor step and Polyak update.

        Returns whether the actors (and targets) were updated.
        """
        target = self.critic_target_value(batch)
        critic_loss, q = self.critic_loss(batch, target)
        self.critic_optimizer.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_optimizer.step()
        self.last_critic_loss = critic_loss.detach()
        self.last_q_mean = q.detach().mean()
        self.updates += 1
        if self.updates % self.cfg.policy_delay != 0:
            return False
        # Freeze the critics so the actor step computes no critic weight gradients.
        self.critic.requires_grad_(False)
        actor_loss = self.actor_loss(batch.obs)
        self.actor_optimizer.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_optimizer.step()
        self.critic.requires_grad_(True)
        self.last_actor_loss = actor_loss.detach()
        self.polyak_update()
        return True

    @torch.no_grad()
    def polyak_update(self) -> None:
        """target <- (1 - tau) target + tau online, for actors and critics."""
        tau = self.cfg.tau
        for online, target in ((self.actor, self.actor_target), (self.critic, self.critic_target)):
            torch._foreach_lerp_(list(target.parameters()), list(online.parameters()), tau)

    # ----------------------------------------------------------------- state
    def state_dict(self) -> dict:
        """Everything needed to continue learning exactly: weights, optimisers, RNG, counters."""
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "actor_target": self.actor_target.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
            "noise_generator": self.noise_generator.get_state(),
            "updates": self.updates,
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore what :meth:`state_dict` saved."""
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.actor_target.load_state_dict(state["actor_target"])
        self.critic_target.load_state_dict(state["critic_target"])
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])
        self.noise_generator.set_state(state["noise_generator"])
        self.updates = int(state["updates"])

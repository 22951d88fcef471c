"""Signals that tell a falling seed early, logged per member against frames (``diag/...``).

At each episode's end, once a member learns, from the transitions of that episode (the last
``ep_len`` rows of its buffer) and its networks as they are then:

- ``diag/q_estimate``: the critics' estimate, min_j Q_j(s_t, a_t), averaged over the
  episode's steps (the actions it took, exploration noise included);
- ``diag/return_seen``: the discounted return that followed each of those steps in the
  learning reward (``env.fall_penalty`` and the other shaping included), averaged the same
  way; 0 after a termination, and cut at a time limit (no bootstrap: an episode the limit
  ends shows its last steps' returns short);
- ``diag/q_bias``: the two's difference (overestimation shows as a growing positive bias);
- ``diag/action_saturation``: the share of the actors' action components at
  ``|mu_k(s_t)| >= 0.99`` over the episode's states (tanh saturated: its gradient is gone).

At every logged step, beside ``train/critic_loss``: ``train/critic_grad_norm`` and
``train/actor_grad_norm``, each member's gradient norm (all its critics' or actors'
parameters) of its last critic and actor step (:meth:`TATD3Agent.update`, measured only on
the updates just before a log). Episode lengths are ``train/episode_length``.

None of this draws a random number or changes a weight: a run's numbers are the same with it.
"""

from __future__ import annotations

import numpy as np
import torch

SATURATED = 0.99


def returns_to_go(reward: np.ndarray, gamma: float) -> np.ndarray:
    """``G_t = r_t + gamma G_{t+1}`` over one episode, ``G`` after its last step 0."""
    out = np.empty(len(reward), np.float64)
    following = 0.0
    for t in range(len(reward) - 1, -1, -1):
        following = float(reward[t]) + gamma * following
        out[t] = following
    return out


def episode_signals(agent, row: int, obs, action, reward, gamma: float) -> dict[str, float]:
    """The ``diag/`` metrics of one episode of the member in ``row`` of ``agent``'s stack."""
    q, mu = agent.member_values(row, torch.as_tensor(obs), torch.as_tensor(action))
    q_estimate = float(q.mean())
    seen = float(returns_to_go(reward, gamma).mean())
    return {
        "diag/q_estimate": q_estimate,
        "diag/return_seen": seen,
        "diag/q_bias": q_estimate - seen,
        "diag/action_saturation": float((mu.abs() >= SATURATED).float().mean()),
    }


def member_grad_norms(module: torch.nn.Module, n_members: int) -> torch.Tensor:
    """``(P,)``: each member's gradient norm over ``module``'s parameters (a member owns
    consecutive rows of each stacked tensor); zeros where no gradient was computed."""
    total = None
    for param in module.parameters():
        if param.grad is None:
            continue
        sq = param.grad.detach().float().reshape(n_members, -1).square().sum(-1)
        total = sq if total is None else total + sq
    if total is None:
        return torch.zeros(n_members, device=next(module.parameters()).device)
    return total.sqrt()

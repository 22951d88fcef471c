"""A population's member groups: which rows of the stacked networks a group of members
owns, and the members' update hyperparameters, shaped to broadcast against its batch."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from tatd3.config import AgentConfig

N_CRITICS = 2


@dataclass
class Rows:
    """Which rows of the stacked networks a group of members owns (``None``: all of them,
    in order, so no gather is needed), and its members' update hyperparameters."""

    index: torch.Tensor | None
    actor: torch.Tensor | None
    critic: torch.Tensor | None
    q1: torch.Tensor | slice
    gamma: float | torch.Tensor
    policy_noise: float | torch.Tensor
    noise_clip: float | torch.Tensor
    members: list[int]


def group_rows(
    members: list[int] | None, n_members: int, k: int, hyper: MemberValues, device: torch.device
) -> Rows:
    """The rows of ``members`` (None: every member, in order, so no gather is needed) in
    stacked networks of ``k`` actors and ``N_CRITICS`` critics per member."""
    h = hyper
    if members is None:
        q1 = slice(0, 1) if n_members == 1 else slice(0, None, N_CRITICS)
        everyone = list(range(n_members))
        return Rows(None, None, None, q1, h.gamma, h.policy_noise, h.noise_clip, everyone)
    index = torch.as_tensor(members, dtype=torch.long, device=device)

    def rows(n: int) -> torch.Tensor:
        return (index[:, None] * n + torch.arange(n, device=device)).flatten()

    def pick(value):
        return value if isinstance(value, float) else value[index]

    return Rows(
        index, rows(k), rows(N_CRITICS), index * N_CRITICS,
        pick(h.gamma), pick(h.policy_noise), pick(h.noise_clip), list(members),
    )  # fmt: skip


class MemberValues:
    """Per-member hyperparameters of the update: Python floats when all members share one
    (a solo agent always), else tensors shaped to broadcast against ``(P, B, ...)``."""

    def __init__(self, cfgs: list[AgentConfig], device: torch.device) -> None:
        def value(key: str, shape: tuple[int, ...]):
            values = [float(getattr(c, key)) for c in cfgs]
            if len(set(values)) == 1:
                return values[0]
            return torch.tensor(values, dtype=torch.float32, device=device).view(shape)

        p = len(cfgs)
        self.gamma = value("gamma", (p, 1))
        self.policy_noise = value("policy_noise", (p, 1, 1))
        self.noise_clip = value("noise_clip", (p, 1, 1))
        self.tau = value("tau", (p,))
        self.tau_vector = torch.tensor([float(c.tau) for c in cfgs], device=device)


def put_rows(values: torch.Tensor, index: torch.Tensor | None, new: torch.Tensor) -> None:
    """``values[index] = new`` (``index`` None: all of ``values``)."""
    if index is None:
        values.copy_(new)
    else:
        values[index] = new.to(values.dtype)

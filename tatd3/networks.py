"""Ensembles of MLPs with stacked weights.

``n`` members share one module: each layer holds a ``(n, in, out)`` weight and the
members are evaluated together by one batched matrix product per layer, never by a
Python loop over modules. Member ``i`` is initialised exactly like a ``nn.Linear`` stack.
"""

from __future__ import annotations

import math

import torch
from torch import nn


class EnsembleLinear(nn.Module):
    """``n`` independent affine maps, applied as one ``baddbmm``."""

    def __init__(self, n: int, in_features: int, out_features: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(n, in_features, out_features))
        self.bias = nn.Parameter(torch.empty(n, 1, out_features))
        # nn.Linear's default init: U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for both.
        bound = 1.0 / math.sqrt(in_features)
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(
        self, x: torch.Tensor, members: slice | None = None, weight: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``x``: ``(m, B, in)``, ``(B, in)`` shared by every member, or ``(G, B, in)`` shared
        by each of G groups of consecutive members -> ``(m, B, out)``.

        ``weight`` replaces ``self.weight`` (a low-precision copy made once per optimizer
        step); the bias stays the fp32 parameter, as autocast would see it.
        """
        weight = self.weight if weight is None else weight
        bias = self.bias
        if members is not None:
            weight, bias = weight[members], bias[members]
        if x.dim() == 2:
            # One wide matmul for an input every member shares: (B, in) @ (in, m*out).
            m, fan_in, fan_out = weight.shape
            wide = weight.transpose(0, 1).reshape(fan_in, m * fan_out)
            out = (x @ wide).view(x.shape[0], m, fan_out).transpose(0, 1)
            return out + bias
        if x.shape[0] != weight.shape[0]:
            # (G, B, in) with G groups of consecutive members sharing one input (a
            # population: each member's K actors or 2 critics see that member's batch).
            x = x.repeat_interleave(weight.shape[0] // x.shape[0], dim=0)
        return torch.baddbmm(bias, x, weight)


class EnsembleLayerNorm(nn.Module):
    """``n`` LayerNorms over the last dimension, each with its own scale and shift (1 and 0
    at the start, so that they draw no random number)."""

    def __init__(self, n: int, features: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(n, 1, features))
        self.bias = nn.Parameter(torch.zeros(n, 1, features))
        self.eps = eps

    def forward(self, x: torch.Tensor, members: slice | None = None) -> torch.Tensor:
        """``x``: ``(m, B, features)`` -> the same, normalised per row and member."""
        weight, bias = self.weight, self.bias
        if members is not None:
            weight, bias = weight[members], bias[members]
        x = torch.nn.functional.layer_norm(x, x.shape[-1:], eps=self.eps)
        return x * weight + bias


class EnsembleMLP(nn.Module):
    """``n`` MLPs ``in -> hidden... -> out`` with ReLU between layers.

    ``layer_norm``: a LayerNorm after each hidden layer's affine map, before its ReLU (as
    DroQ's and RLPD's critics). ``penultimate_norm``: the last hidden features scaled to unit
    L2 norm before the output layer (Bjorck, Gomes and Weinberger, ICLR 2022). ``fp32_head``:
    the output layer in fp32 under a bf16 autocast (its input cast up, its fp32 weight).
    A forward's ``dropout`` (a function of the hidden features) applies after each hidden
    affine map, before its LayerNorm (DroQ's order); the caller draws its masks.
    """

    def __init__(
        self,
        n: int,
        in_features: int,
        hidden_sizes: list[int],
        out_features: int,
        output_activation: str | None = None,
        layer_norm: bool = False,
        penultimate_norm: bool = False,
        fp32_head: bool = False,
    ) -> None:
        super().__init__()
        sizes = [in_features, *hidden_sizes, out_features]
        self.n = n
        self.layers = nn.ModuleList(
            EnsembleLinear(n, a, b) for a, b in zip(sizes[:-1], sizes[1:], strict=True)
        )
        self.norms = (
            nn.ModuleList(EnsembleLayerNorm(n, h) for h in hidden_sizes) if layer_norm else None
        )
        self.output_activation = output_activation
        self.penultimate_norm = penultimate_norm
        self.fp32_head = fp32_head

    def options(self) -> dict:
        """What, beside the sizes, builds another ensemble of this form."""
        return {"output_activation": self.output_activation, "layer_norm": self.norms is not None,
                "penultimate_norm": self.penultimate_norm, "fp32_head": self.fp32_head}  # fmt: skip

    def forward(
        self,
        x: torch.Tensor,
        members: slice | None = None,
        weights: list | None = None,
        dropout=None,
    ) -> torch.Tensor:
        """``x``: ``(B, in)`` shared, ``(m, B, in)`` per member, or ``(G, B, in)`` per group of
        consecutive members -> ``(m, B, out)``. ``weights``: one weight per layer to use
        instead of the parameters (see :meth:`cast_weights`). ``dropout``: ``(m, B, h) ->
        (m, B, h)``, applied to each hidden layer's affine output."""
        weights = weights or [None] * len(self.layers)
        for i, (layer, weight) in enumerate(zip(self.layers[:-1], weights[:-1], strict=True)):
            x = layer(x, members, weight)
            if dropout is not None:
                x = dropout(x)
            if self.norms is not None:
                x = self.norms[i](x, members)
            x = torch.relu(x)
        if self.penultimate_norm:
            x = x / torch.linalg.vector_norm(x, dim=-1, keepdim=True).clamp_min(1e-6)
        if self.fp32_head:
            with torch.autocast(x.device.type, enabled=False):
                x = self.layers[-1](x.float(), members)
        else:
            x = self.layers[-1](x, members, weights[-1])
        if self.output_activation == "tanh":
            x = torch.tanh(x)
        return x

    def cast_weights(self, dtype: torch.dtype) -> list[torch.Tensor]:
        """Detached copies of every layer's weight in ``dtype``, for forwards that need no
        weight gradient (targets, acting, the frozen critic of the actor step).

        Made once per change of the weights, not at every forward: the copies are kept with
        each weight's storage, version counter and shape, and made again when any of them
        moves (an optimizer or Polyak step, a load, members joining or leaving). The values
        are what autocast's cast at each forward gives, so results do not change.
        """
        stamp = tuple((w.data_ptr(), w._version, w.shape) for w in self.weights())
        cached = self.__dict__.get("_cast")
        if cached is None or cached[0] != (stamp, dtype):
            # Normal tensors even when first made in inference mode (acting): the actor step
            # reuses them.
            with torch.inference_mode(False):
                casts = [w.detach().to(dtype) for w in self.weights()]
            cached = self.__dict__["_cast"] = ((stamp, dtype), casts)
        return cached[1]

    def weights(self) -> list[torch.Tensor]:
        return [layer.weight for layer in self.layers]


# ----------------------------------------------------------------------------- members
# A population stacks P members' ensembles of ``rows`` each (K actors or 2 critics) into one
# ensemble of P x rows; member p owns the rows ``member_rows(p, rows)`` of every tensor.
def member_rows(p: int, rows: int) -> slice:
    """The rows of member ``p`` in a stack of members with ``rows`` rows each."""
    return slice(p * rows, (p + 1) * rows)


def stack_ensembles(members: list[EnsembleMLP]) -> EnsembleMLP:
    """One ensemble whose rows are the members' rows, member by member (one member: itself)."""
    first = members[0]
    if len(members) == 1:
        return first
    sizes = layer_sizes(first)
    stacked = EnsembleMLP(
        first.n * len(members), sizes[0], sizes[1:-1], sizes[-1], **first.options()
    )
    with torch.no_grad():
        for name, param in stacked.named_parameters():
            param.copy_(torch.cat([m.get_parameter(name) for m in members]))
    return stacked


def layer_sizes(net: EnsembleMLP) -> list[int]:
    """``[in, hidden..., out]`` of an ensemble."""
    return [net.layers[0].weight.shape[1]] + [layer.weight.shape[2] for layer in net.layers]


def member_state(net: EnsembleMLP, p: int, rows: int) -> dict:
    """Member ``p``'s rows of a stacked ensemble, as a solo ensemble's state_dict."""
    return {k: v[member_rows(p, rows)].detach().clone() for k, v in net.state_dict().items()}


def member_ensemble(net: EnsembleMLP, p: int, rows: int) -> EnsembleMLP:
    """A solo ensemble holding a copy of member ``p``'s current weights."""
    sizes = layer_sizes(net)
    solo = EnsembleMLP(rows, sizes[0], sizes[1:-1], sizes[-1], **net.options())
    solo.load_state_dict(member_state(net, p, rows))
    return solo.to(net.layers[0].weight.device)


@torch.no_grad()
def load_member(net: EnsembleMLP, p: int, rows: int, state: dict) -> None:
    """Member ``p``'s rows of ``net`` take a solo ensemble's ``state`` (a state_dict)."""
    for key, value in net.state_dict().items():
        value[member_rows(p, rows)] = state[key]


@torch.no_grad()
def copy_member(net: EnsembleMLP, src: int, dst: int, rows: int) -> None:
    """Member ``dst``'s rows of ``net`` take member ``src``'s."""
    for value in net.state_dict().values():
        value[member_rows(dst, rows)] = value[member_rows(src, rows)]


@torch.no_grad()
def select_members(net: EnsembleMLP, index: torch.Tensor, rows: int) -> None:
    """Only members ``index`` (in that order) stay in ``net``: each parameter's data is
    replaced, the parameters themselves stay (an optimizer holding them goes on)."""
    row_index = (index[:, None] * rows + torch.arange(rows, device=index.device)).flatten()
    for param in net.parameters():
        param.grad = None
        param.data = param.data.index_select(0, row_index)
    net.n = len(row_index)


@torch.no_grad()
def append_member(net: EnsembleMLP, state: dict) -> None:
    """A member with a solo ensemble's ``state`` joins ``net`` as its last member."""
    for key, param in net.named_parameters():
        param.grad = None
        param.data = torch.cat([param.data, state[key].to(param.device, param.dtype)])
    net.n = net.layers[0].weight.shape[0]

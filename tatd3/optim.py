"""Adam for a solo agent (:class:`SoloAdam`) and for stacked population parameters, with one
learning rate (and step count) per member (:class:`MemberAdam`).

A population stacks P members' ensembles into one parameter per layer, ``(P * n, ...)``
with ``n`` rows (actors or critics) per member. ``torch.optim.Adam`` takes one scalar lr per
parameter, so this optimizer keeps a per-member vector instead, and a per-member mask so
that members that do not learn this step (still collecting random experience, or between
delayed actor steps) keep their weights and moments exactly. It uses ``torch._foreach_*``
ops: one kernel per op over all of a network's tensors.

The math is Adam's (Kingma and Ba 2015), as ``torch.optim.Adam`` computes it:
``m <- b1 m + (1 - b1) g``, ``v <- b2 v + (1 - b2) g^2``,
``p <- p - lr / (1 - b1^t) * m / (sqrt(v) / sqrt(1 - b2^t) + eps)``.
"""

from __future__ import annotations

import torch

from tatd3.networks import member_rows

# What torch.optim.Adam(fused=True) saves in each param group besides "params" and "lr".
_SOLO_GROUP = {
    "betas": (0.9, 0.999), "eps": 1e-8, "weight_decay": 0, "amsgrad": False,
    "maximize": False, "foreach": None, "capturable": False, "differentiable": False,
    "fused": True, "decoupled_weight_decay": False,
}  # fmt: skip


class SoloAdam:
    """``torch.optim.Adam(params, lr, fused=True)`` for one agent, without its base class.

    The same kernel (``torch._fused_adam_``, one call per device and dtype, the step counts
    raised first), the same lazily made state and the same ``state_dict()``: a checkpoint
    saved by either loads into the other, and the weights match bit for bit (a test checks
    both). What it leaves out is ``torch.optim.Optimizer``'s ``torch._disable_dynamo``
    wrappers: the first of them imports ``torch._dynamo``, 1 to 2 s of a core in every
    training process, which here never compiles anything. Only what the agent uses: one
    param group, no weight decay, amsgrad, maximize, hooks or grad scaling.
    """

    def __init__(self, params, lr: float) -> None:
        self.params = list(params)
        for p in self.params:
            if not (p.is_floating_point() and p.device.type in ("cpu", "cuda")):
                raise ValueError(
                    f"SoloAdam needs float cpu or cuda params, not {p.dtype} {p.device}"
                )
        self.param_groups = [{"params": self.params, "lr": lr, **_SOLO_GROUP}]
        self.state: dict[int, dict[str, torch.Tensor]] = {}

    def zero_grad(self, set_to_none: bool = True) -> None:
        for p in self.params:
            if p.grad is None:
                continue
            if set_to_none:
                p.grad = None
            else:
                p.grad.detach_().zero_()

    @torch.no_grad()
    def step(self, mask: None = None) -> None:
        """One fused Adam step (``mask``: the member interface's; one member always steps)."""
        assert mask is None, "a solo optimizer's one member always steps"
        group = self.param_groups[0]
        beta1, beta2 = group["betas"]
        lists: dict[tuple, tuple[list, ...]] = {}  # (device, dtype) -> params, grads, m, v, t
        for i, p in enumerate(self.params):
            if p.grad is None:
                continue
            state = self.state.get(i)
            if state is None:
                state = self.state[i] = {
                    "step": torch.zeros((), dtype=torch.float32, device=p.device),
                    "exp_avg": torch.zeros_like(p, memory_format=torch.preserve_format),
                    "exp_avg_sq": torch.zeros_like(p, memory_format=torch.preserve_format),
                }
            row = lists.setdefault((p.device, p.dtype), ([], [], [], [], []))
            for into, x in zip(row, (p, p.grad, state["exp_avg"], state["exp_avg_sq"],
                                     state["step"]), strict=True):  # fmt: skip
                into.append(x)
        for params, grads, exp_avgs, exp_avg_sqs, steps in lists.values():
            torch._foreach_add_(steps, 1)
            torch._fused_adam_(
                params, grads, exp_avgs, exp_avg_sqs, [], steps,
                lr=group["lr"], beta1=beta1, beta2=beta2, weight_decay=group["weight_decay"],
                eps=group["eps"], amsgrad=False, maximize=False, grad_scale=None, found_inf=None,
            )  # fmt: skip
            # The fused kernel writes the params without raising their version counters;
            # raise them as any in-place op does, so that what checks them (autograd, the
            # networks' low-precision copies) sees the change.
            torch.autograd.graph.increment_version(params)

    # The member interface the agent uses (one member: member 0 is the whole agent).
    def member_state(self, p: int) -> dict:
        assert p == 0, "a solo optimizer holds one member"
        return self.state_dict()

    def load_member_state(self, p: int, state: dict) -> None:
        assert p == 0, "a solo optimizer holds one member"
        self.load_state_dict(state)

    def set_lrs(self, lrs: list[float]) -> None:
        (self.param_groups[0]["lr"],) = lrs

    def set_lr(self, p: int, lr: float) -> None:
        self.set_lrs([lr])

    def state_dict(self) -> dict:
        """As ``torch.optim.Adam.state_dict()``: the state by param index, the live tensors."""
        group = {k: v for k, v in self.param_groups[0].items() if k != "params"}
        group["params"] = list(range(len(self.params)))
        return {"state": {i: dict(s) for i, s in self.state.items()}, "param_groups": [group]}

    def load_state_dict(self, state_dict: dict) -> None:
        """A ``state_dict()`` of this class or of ``torch.optim.Adam`` over the same params."""
        groups = state_dict["param_groups"]
        if len(groups) != 1 or len(groups[0]["params"]) != len(self.params):
            raise ValueError("loaded state dict does not match this optimizer's one param group")
        index = {saved: i for i, saved in enumerate(groups[0]["params"])}
        state = {}
        for saved, values in state_dict["state"].items():
            p = self.params[index[saved]]
            state[index[saved]] = {
                key: value.to(
                    dtype=torch.float32 if key == "step" else p.dtype, device=p.device, copy=True
                )  # fmt: skip
                for key, value in values.items()
            }
        self.state = state
        self.param_groups[0].update(
            {k: v for k, v in groups[0].items() if k != "params" and k in self.param_groups[0]}
        )


class MemberAdam:
    """Adam over stacked parameters with per-member learning rates, step counts and masks."""

    def __init__(
        self,
        params,
        lrs: list[float],
        rows_per_member: int,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
    ) -> None:
        self.params = list(params)
        self.n_members = len(lrs)
        self.rows = rows_per_member
        for p in self.params:
            assert p.shape[0] == self.n_members * rows_per_member, "rows are not P x n"
        device = self.params[0].device
        self.lr = torch.tensor(lrs, dtype=torch.float32, device=device)
        self.steps = torch.zeros(self.n_members, dtype=torch.float32, device=device)
        self.beta1, self.beta2 = betas
        self.eps = eps
        self.exp_avg = [torch.zeros_like(p) for p in self.params]
        self.exp_avg_sq = [torch.zeros_like(p) for p in self.params]

    def _rows(self, per_member: torch.Tensor) -> list[torch.Tensor]:
        """A per-member vector broadcast to each parameter's leading (row) dimension."""
        rows = per_member.repeat_interleave(self.rows)
        return [rows.view(-1, *([1] * (p.dim() - 1))) for p in self.params]

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self, mask: torch.Tensor | None = None) -> None:
        """One Adam step for the members where ``mask`` (``(P,)`` of 0/1) is 1, or all."""
        grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in self.params]
        mask = torch.ones_like(self.steps) if mask is None else mask.to(self.steps)
        self.steps += mask
        t = self.steps.clamp(min=1.0)  # members that never stepped: any finite correction
        bias1 = 1.0 - self.beta1**t
        bias2_sqrt = (1.0 - self.beta2**t).sqrt()
        w1 = self._rows(mask * (1.0 - self.beta1))
        w2 = self._rows(mask * (1.0 - self.beta2))
        # m += (1 - b1) (g - m) and v += (1 - b2) (g^2 - v), only where mask is 1.
        delta = torch._foreach_sub(grads, self.exp_avg)
        torch._foreach_mul_(delta, w1)
        torch._foreach_add_(self.exp_avg, delta)
        delta = torch._foreach_mul(grads, grads)
        torch._foreach_sub_(delta, self.exp_avg_sq)
        torch._foreach_mul_(delta, w2)
        torch._foreach_add_(self.exp_avg_sq, delta)
        denom = torch._foreach_sqrt(self.exp_avg_sq)
        torch._foreach_div_(denom, self._rows(bias2_sqrt))
        torch._foreach_add_(denom, self.eps)
        update = torch._foreach_div(self.exp_avg, denom)
        torch._foreach_mul_(update, self._rows(-(self.lr * mask) / bias1))
        torch._foreach_add_(self.params, update)

    # ---------------------------------------------------------------- per-member state
    def member_state(self, p: int) -> dict:
        """Member ``p``'s state as ``torch.optim.Adam.state_dict()`` (and :class:`SoloAdam`'s)
        of a solo agent: it loads there, so a member's checkpoint resumes on its own."""
        rows = member_rows(p, self.rows)
        state = {
            i: {
                "step": self.steps[p].detach().clone().cpu(),
                "exp_avg": m[rows].detach().clone(),
                "exp_avg_sq": v[rows].detach().clone(),
            }
            for i, (m, v) in enumerate(zip(self.exp_avg, self.exp_avg_sq, strict=True))
        }
        group = {"lr": float(self.lr[p]), **_SOLO_GROUP, "params": list(range(len(self.params)))}
        return {"state": state, "param_groups": [group]}

    def load_member_state(self, p: int, state: dict) -> None:
        """Restore member ``p`` from a solo Adam ``state_dict()`` (see :meth:`member_state`)."""
        rows = member_rows(p, self.rows)
        saved = state["state"]
        with torch.no_grad():
            for i, (m, v) in enumerate(zip(self.exp_avg, self.exp_avg_sq, strict=True)):
                if i in saved:
                    m[rows] = saved[i]["exp_avg"]
                    v[rows] = saved[i]["exp_avg_sq"]
                    self.steps[p] = float(saved[i]["step"])
            self.lr[p] = float(state["param_groups"][0]["lr"])

    def set_lrs(self, lrs: list[float]) -> None:
        """Every member's learning rate, in member order."""
        self.lr.copy_(torch.tensor(lrs, dtype=torch.float32))

    def set_lr(self, p: int, lr: float) -> None:
        self.lr[p] = lr

    @torch.no_grad()
    def reset(self, p: int, lr: float) -> None:
        """Member ``p`` starts afresh: zero moments, no steps, learning rate ``lr``."""
        rows = member_rows(p, self.rows)
        for m, v in zip(self.exp_avg, self.exp_avg_sq, strict=True):
            m[rows] = 0
            v[rows] = 0
        self.steps[p] = 0
        self.lr[p] = lr

    @torch.no_grad()
    def copy(self, src: int, dst: int) -> None:
        """Member ``dst`` takes ``src``'s moments and step count (it keeps its own lr)."""
        to, frm = member_rows(dst, self.rows), member_rows(src, self.rows)
        for m, v in zip(self.exp_avg, self.exp_avg_sq, strict=True):
            m[to] = m[frm]
            v[to] = v[frm]
        self.steps[dst] = self.steps[src]

    @torch.no_grad()
    def keep(self, index: torch.Tensor) -> None:
        """Only members ``index`` (in that order) stay: their moments, steps and lrs (the
        parameters were cut the same way: :func:`tatd3.networks.select_members`)."""
        rows = (index[:, None] * self.rows + torch.arange(self.rows, device=index.device)).flatten()
        self.exp_avg = [m.index_select(0, rows) for m in self.exp_avg]
        self.exp_avg_sq = [v.index_select(0, rows) for v in self.exp_avg_sq]
        self.steps, self.lr = self.steps[index].clone(), self.lr[index].clone()
        self.n_members = len(index)

    @torch.no_grad()
    def add(self, lr: float) -> None:
        """A fresh member joins last: zero moments, no steps, learning rate ``lr``."""
        self.exp_avg = [torch.cat([m, m.new_zeros(self.rows, *m.shape[1:])]) for m in self.exp_avg]
        self.exp_avg_sq = [
            torch.cat([v, v.new_zeros(self.rows, *v.shape[1:])]) for v in self.exp_avg_sq
        ]
        self.steps = torch.cat([self.steps, self.steps.new_zeros(1)])
        self.lr = torch.cat([self.lr, self.lr.new_tensor([lr])])
        self.n_members += 1

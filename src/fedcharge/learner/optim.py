"""Adam for the SAC learner: torch's own fused Adam kernel, without torch.optim's Python layer.

The SAC update takes three Adam steps per gradient step (critics, actor, temperature) on small
networks. :class:`Adam` runs each step as one call of ``torch._fused_adam_``, the kernel that
``torch.optim.Adam(fused=True).step()`` runs, on the same state tensors it would hold, so the
arithmetic is torch.optim's bit for bit (a test compares them over steps and a reload). What it
leaves out is torch.optim's Python layer: per ``step()`` it groups the parameters, checks their
state and runs the profiler hooks, which cost as much as the kernel at these sizes; and every
``torch.optim.Optimizer`` method (``__init__``, ``step``, ``zero_grad``, ``state_dict``) imports
the compiler stack (``torch._dynamo``, ~1 s) on first use, in each process that builds an agent:
every training client, every ``fedcharge`` command.

:meth:`Adam.state_dict` and :meth:`Adam.load_state_dict` use ``torch.optim.Adam``'s layout, so a
state saved by either loads into the other. Where torch has no fused kernel for the parameters'
device, :func:`adam` returns a ``torch.optim.Adam`` instead (the same interface).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol

import torch
from torch import Tensor

_FUSED = hasattr(torch, "_fused_adam_")
BETAS = (0.9, 0.999)  # torch.optim.Adam's defaults, as SAC uses them
EPS = 1e-8


class Optimizer(Protocol):
    """What the learner uses of an optimiser (:class:`Adam` and ``torch.optim.Adam`` both have it)."""

    def zero_grad(self, set_to_none: bool = True) -> None: ...

    def step(self) -> Any: ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state_dict: dict[str, Any]) -> None: ...


def adam(params: Sequence[Tensor], lr: float) -> Optimizer:
    """Adam with learning rate ``lr`` over ``params``: :class:`Adam` (one fused-kernel call a step)
    where torch has the fused kernel for their device, else ``torch.optim.Adam`` (foreach)."""
    params = list(params)
    if _FUSED and all(p.device.type in ("cpu", "cuda") for p in params):
        return Adam(params, lr)
    return torch.optim.Adam(params, lr=lr, foreach=True)  # pragma: no cover - old torch / other devices


class Adam:
    """Adam (Kingma & Ba, 2015) with ``betas`` = (0.9, 0.999), ``eps`` = 1e-8, no weight decay.

    ``params``: the tensors it updates (requiring grad); ``lr``: the learning rate. A parameter
    whose ``.grad`` is ``None`` at a step is left as it is, its moments and step count too
    (torch.optim's rule). State per parameter, created at its first step: ``step`` (a float32
    0-d tensor), ``exp_avg`` and ``exp_avg_sq`` (shaped like it).
    """

    def __init__(self, params: Sequence[Tensor], lr: float) -> None:
        self.params = list(params)
        if not self.params:
            raise ValueError("Adam needs at least one parameter")
        if not lr >= 0.0:
            raise ValueError(f"Adam's learning rate must be >= 0, got {lr}")
        self.lr = float(lr)
        self._steps: list[Tensor | None] = [None] * len(self.params)
        self._exp_avgs: list[Tensor | None] = [None] * len(self.params)
        self._exp_avg_sqs: list[Tensor | None] = [None] * len(self.params)

    def zero_grad(self, set_to_none: bool = True) -> None:
        """Forget the gradients (``p.grad = None``; ``set_to_none=False``: zero them in place)."""
        for p in self.params:
            if set_to_none:
                p.grad = None
            elif p.grad is not None:
                p.grad.zero_()

    @torch.no_grad()
    def step(self) -> None:
        """One Adam step of every parameter that has a gradient."""
        idx = [i for i, p in enumerate(self.params) if p.grad is not None]
        for i in idx:
            if self._steps[i] is None:  # its first step: torch.optim's initial state
                p = self.params[i]
                self._steps[i] = torch.zeros((), dtype=torch.float32, device=p.device)
                self._exp_avgs[i] = torch.zeros_like(p, memory_format=torch.preserve_format)
                self._exp_avg_sqs[i] = torch.zeros_like(p, memory_format=torch.preserve_format)
        if not idx:
            return
        params = [self.params[i] for i in idx]
        grads: list[Tensor] = [p.grad for p in params]  # type: ignore[misc]  # not None: filtered above
        steps: list[Tensor] = [self._steps[i] for i in idx]  # type: ignore[misc]
        exp_avgs: list[Tensor] = [self._exp_avgs[i] for i in idx]  # type: ignore[misc]
        exp_avg_sqs: list[Tensor] = [self._exp_avg_sqs[i] for i in idx]  # type: ignore[misc]
        torch._foreach_add_(steps, 1)
        torch._fused_adam_(params, grads, exp_avgs, exp_avg_sqs, [], steps, amsgrad=False, lr=self.lr,
                           beta1=BETAS[0], beta2=BETAS[1], weight_decay=0.0, eps=EPS, maximize=False,
                           grad_scale=None, found_inf=None)

    def state_dict(self) -> dict[str, Any]:
        """The state in ``torch.optim.Adam``'s layout (references, as torch.optim gives them:
        deep-copy it to keep a snapshot)."""
        state = {i: {"step": s, "exp_avg": m, "exp_avg_sq": v}
                 for i, (s, m, v) in enumerate(zip(self._steps, self._exp_avgs, self._exp_avg_sqs)) if s is not None}
        group = {"lr": self.lr, "betas": BETAS, "eps": EPS, "weight_decay": 0.0, "amsgrad": False,
                 "maximize": False, "foreach": None, "capturable": False, "differentiable": False,
                 "fused": True, "decoupled_weight_decay": False, "params": list(range(len(self.params)))}
        return {"state": state, "param_groups": [group]}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Restore a state of :meth:`state_dict` or of a ``torch.optim.Adam`` over the same parameters."""
        groups = state_dict.get("param_groups")
        if not isinstance(groups, list) or len(groups) != 1 or len(groups[0].get("params", ())) != len(self.params):
            raise ValueError(f"optimiser state is not one group of {len(self.params)} parameters")
        group = groups[0]
        if (tuple(group.get("betas", BETAS)) != BETAS or float(group.get("eps", EPS)) != EPS
                or float(group.get("weight_decay", 0.0)) != 0.0 or group.get("amsgrad") or group.get("maximize")):
            raise ValueError("optimiser state is for Adam options other than betas (0.9, 0.999), eps 1e-8, "
                             "no weight decay")
        self.lr = float(group["lr"])
        state = state_dict.get("state", {})
        for pos, key in enumerate(group["params"]):
            s = state.get(key)
            p = self.params[pos]
            if s is None:
                self._steps[pos] = self._exp_avgs[pos] = self._exp_avg_sqs[pos] = None
                continue
            self._steps[pos] = torch.as_tensor(s["step"], dtype=torch.float32).to(p.device).clone()
            self._exp_avgs[pos] = torch.as_tensor(s["exp_avg"]).to(device=p.device, dtype=p.dtype).clone()
            self._exp_avg_sqs[pos] = torch.as_tensor(s["exp_avg_sq"]).to(device=p.device, dtype=p.dtype).clone()

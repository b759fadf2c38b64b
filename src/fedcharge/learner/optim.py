"""Adam steps without torch.optim's per-call bookkeeping (the same arithmetic, bit for bit).

The SAC update takes three Adam steps per gradient step (critics, actor, temperature) on small
networks, where torch.optim's Python work per ``step()`` (grouping the parameters, checking their
state, the profiler hooks) costs as much as the fused kernel itself. :class:`AdamStep` calls that
kernel (``torch._fused_adam_``, what ``torch.optim.Adam(fused=True).step()`` calls) directly, on the
optimiser's own state tensors, so the optimiser's ``state_dict`` / ``load_state_dict`` work
unchanged. Where the fast path does not apply (no fused kernel in this torch, a parameter without
its gradient, options other than plain Adam), it is ``opt.step()``.
"""

from __future__ import annotations

from typing import Any, cast

import torch
from torch import Tensor

_FUSED = hasattr(torch, "_fused_adam_")


def adam(params: list[Tensor], lr: float) -> torch.optim.Adam:
    """Adam with the fused (single-kernel) implementation where available, else foreach."""
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, TypeError, ValueError):  # pragma: no cover - old torch / unsupported device
        return torch.optim.Adam(params, lr=lr, foreach=True)


class AdamStep:
    """``step()`` of a one-group, fused :class:`torch.optim.Adam` (``opt``), as one kernel call.

    The first call is ``opt.step()`` (it creates the moment and step tensors); later calls add 1
    to the step counts and run the fused kernel on the same tensors with the group's ``lr``,
    ``betas`` and ``eps``: the result equals ``opt.step()`` bit for bit (a test checks it). Call
    :meth:`rebind` after ``opt.load_state_dict`` (it replaces the state tensors).
    """

    def __init__(self, opt: torch.optim.Adam) -> None:
        self.opt = opt
        self._bound: tuple[list[Tensor], list[Tensor], list[Tensor], list[Tensor], dict[str, Any]] | None = None
        # (params, exp_avgs, exp_avg_sqs, steps, the param group: lr, betas, eps read at each call)
        self._plain = self._is_plain()

    def _is_plain(self) -> bool:
        """Whether ``opt`` is one group of plain fused Adam (the fast path's options; checked when
        the options can change: at construction and :meth:`rebind`, not at every step)."""
        groups = self.opt.param_groups
        g = groups[0]
        return bool(_FUSED and len(groups) == 1 and g.get("fused") and not g.get("amsgrad")
                    and not g.get("maximize") and g.get("weight_decay") == 0 and not g.get("capturable")
                    and not g.get("differentiable") and not isinstance(g["lr"], Tensor)
                    and not g.get("decoupled_weight_decay", False))

    def rebind(self) -> None:
        """Forget the cached state tensors (the next call re-reads them from ``opt``)."""
        self._bound = None
        self._plain = self._is_plain()

    def _bind(self) -> None:
        opt = self.opt
        if not self._plain:
            return
        params: list[Tensor] = list(opt.param_groups[0]["params"])
        if any(p not in opt.state or "exp_avg" not in opt.state[p] for p in params):
            return
        states = [opt.state[p] for p in params]
        self._bound = (params, [s["exp_avg"] for s in states], [s["exp_avg_sq"] for s in states],
                       [s["step"] for s in states], opt.param_groups[0])

    def __call__(self) -> None:
        bound = self._bound
        if bound is None:
            self.opt.step()
            self._bind()
            return
        params, exp_avgs, exp_avg_sqs, steps, group = bound
        grads = [p.grad for p in params]
        if any(g is None for g in grads):
            self.opt.step()  # torch.optim skips such a parameter: its own step does
            return
        beta1, beta2 = group["betas"]
        torch._foreach_add_(steps, 1)
        torch._fused_adam_(params, cast(list[Tensor], grads), exp_avgs, exp_avg_sqs, [], steps, amsgrad=False,
                           lr=float(group["lr"]), beta1=float(beta1), beta2=float(beta2), weight_decay=0.0,
                           eps=float(group["eps"]), maximize=False, grad_scale=None, found_inf=None)

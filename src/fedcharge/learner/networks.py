"""Networks of the SAC learner (docs/model.md §5).

* :class:`Actor`: obs (B, D) -> 4 x 128 ReLU -> two heads, mu (B, 1) and log sigma (B, 1);
  a reparameterised Gaussian sample u = mu + sigma * eps is squashed, y = tanh(u) in (-1, 1),
  and mapped affinely onto the action a = scale * y + bias in [action_low, action_high].
  The log-probability SAC uses is that of the *normalised* action y (Gaussian log-density minus
  the tanh correction log(1 - tanh(u)^2)), as in Stable-Baselines3 and Haarnoja et al.: the
  target entropy -dim(A) is calibrated for actions in [-1, 1]. The density of the action a the
  environment receives is ``log_prob - dim(A) * log(scale)`` (:meth:`Actor.action_log_prob`);
  the constant only shifts SAC's entropy scale. With the paper's a in [-0.2, 0.2] the a-space
  maximum entropy is log(0.4) = -0.92, just above -dim(A) = -1: measured in a-space, the default
  target would demand a nearly uniform policy and alpha ran away (1 -> ~10 in 60 short rounds).
* :class:`QNetwork`: (s || a) (B, D + 1) -> 128 -> 128 -> 128 -> 1, ReLU. The reference form of
  one critic, and the layout in which critic weights are exchanged ("critic1.net.0.weight", ...).
* :class:`TwinQNetwork`: the two critics of SAC held as stacked weights, layer l a
  ``(2, in, out)`` tensor and a ``(2, 1, out)`` bias, evaluated in one pass with
  ``torch.baddbmm``. Mathematically two independent :class:`QNetwork` s (gradients never mix:
  the batched matmul is block-diagonal); measured ~20-25 % faster per critic step than two
  modules, because per-op overhead, not FLOPs, dominates at these sizes. It imports and exports
  each member in :class:`QNetwork` layout.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn
from torch.nn import functional as F

_LOG2 = math.log(2.0)
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


def mlp(in_dim: int, hidden: Sequence[int], out_dim: int) -> nn.Sequential:
    """Linear/ReLU stack ``in_dim -> hidden... -> out_dim`` (no activation on the output)."""
    layers: list[nn.Module] = []
    d = in_dim
    for h in hidden:
        layers += [nn.Linear(d, h), nn.ReLU()]
        d = h
    layers.append(nn.Linear(d, out_dim))
    return nn.Sequential(*layers)


def squashed_gaussian_log_prob(
    u: Tensor, mu: Tensor, log_std: Tensor, action_scale: float
) -> Tensor:
    """log pi(a) of a = scale * tanh(u) + bias with u ~ N(mu, exp(log_std)^2), summed over the action dim.

    ``action_scale=1`` gives the density of the normalised action tanh(u) in (-1, 1).

    ``u``, ``mu``, ``log_std``: (B, A). Returns (B, 1). Uses the exact, stable identity
    ``log(1 - tanh(u)^2) = 2 * (log 2 - u - softplus(-2u))`` (no epsilon).
    """
    eps = (u - mu) * torch.exp(-log_std)
    log_normal = -0.5 * eps.square() - log_std - _HALF_LOG_2PI
    log_det = 2.0 * (_LOG2 - u - F.softplus(-2.0 * u)) + math.log(action_scale)
    return (log_normal - log_det).sum(dim=-1, keepdim=True)


class Actor(nn.Module):
    """Squashed-Gaussian policy pi(a | s) on [action_low, action_high] (docs/model.md §5).

    Parameters: ``trunk`` (the hidden ReLU stack), heads ``mu`` and ``log_std``.
    """

    def __init__(
        self,
        obs_dim: int,
        action_low: float,
        action_high: float,
        hidden: Sequence[int] = (128, 128, 128, 128),
        log_std_bounds: tuple[float, float] = (-20.0, 2.0),
        action_dim: int = 1,
    ) -> None:
        super().__init__()
        if not action_high > action_low:
            raise ValueError(f"action_high ({action_high}) must exceed action_low ({action_low})")
        layers: list[nn.Module] = []
        d = obs_dim
        for h in hidden:
            layers += [nn.Linear(d, h), nn.ReLU()]
            d = h
        self.trunk = nn.Sequential(*layers)  # holds the layers (the weights' names); dist_params runs them
        self._linears: list[nn.Linear] = [m for m in layers if isinstance(m, nn.Linear)]
        self.mu = nn.Linear(d, action_dim)
        self.log_std = nn.Linear(d, action_dim)
        self.obs_dim = obs_dim
        self.action_dim = action_dim
        # plain floats, not buffers: the exchanged state dict holds parameters only
        self.action_scale = (float(action_high) - float(action_low)) / 2.0
        self.action_bias = (float(action_high) + float(action_low)) / 2.0
        self.log_std_min, self.log_std_max = float(log_std_bounds[0]), float(log_std_bounds[1])

    def dist_params(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        """obs (B, D) -> (mu (B, A), log_std (B, A) clamped to ``log_std_bounds``)."""
        h = obs
        for layer in self._linears:  # the trunk's Linear + ReLU (in place), without nn.Module's per-call dispatch
            h = F.linear(h, layer.weight, layer.bias).relu_()
        return (F.linear(h, self.mu.weight, self.mu.bias),
                F.linear(h, self.log_std.weight, self.log_std.bias).clamp(self.log_std_min, self.log_std_max))

    def sample(self, obs: Tensor, noise: Tensor) -> Tensor:
        """The action of :meth:`forward` alone (no log-probability): obs (B, D), noise (B, A) -> (B, A)."""
        mu, log_std = self.dist_params(obs)
        return torch.tanh(mu + log_std.exp() * noise) * self.action_scale + self.action_bias

    def forward(self, obs: Tensor, noise: Tensor) -> tuple[Tensor, Tensor]:
        """Reparameterised sample. obs (B, D), noise eps ~ N(0, 1) (B, A).

        Returns ``action`` (B, A) in [low, high] and ``log_prob`` (B, 1), the log-density of the
        normalised action tanh(u) in (-1, 1)^A (what SAC's losses use), differentiable with
        respect to the actor's parameters.
        """
        mu, log_std = self.dist_params(obs)
        u = mu + log_std.exp() * noise
        action = torch.tanh(u) * self.action_scale + self.action_bias
        return action, squashed_gaussian_log_prob(u, mu, log_std, 1.0)

    def action_log_prob(self, obs: Tensor, noise: Tensor) -> tuple[Tensor, Tensor]:
        """As :meth:`forward`, but ``log_prob`` (B, 1) is the log-density of the action a itself on [low, high]."""
        action, log_prob = self(obs, noise)
        return action, log_prob - self.action_dim * math.log(self.action_scale)

    def mean_action(self, obs: Tensor) -> Tensor:
        """Deterministic action: the squashed mean, ``scale * tanh(mu) + bias``. (B, D) -> (B, A)."""
        mu, _ = self.dist_params(obs)
        return torch.tanh(mu) * self.action_scale + self.action_bias


class QNetwork(nn.Module):
    """One critic Q(s, a): (s || a) (B, D + A) -> hidden ReLU -> (B, 1). Parameters under ``net``."""

    def __init__(self, obs_dim: int, hidden: Sequence[int] = (128, 128, 128), action_dim: int = 1) -> None:
        super().__init__()
        self.net = mlp(obs_dim + action_dim, hidden, 1)

    def forward(self, obs: Tensor, action: Tensor) -> Tensor:
        """obs (B, D), action (B, A) -> Q (B, 1)."""
        return self.net(torch.cat([obs, action], dim=-1))


class TwinQNetwork(nn.Module):
    """K (= 2) critics with stacked weights, evaluated in one batched pass.

    Layer l has ``w{l}`` of shape (K, in_l, out_l) and ``b{l}`` of shape (K, 1, out_l); member k
    is exactly the :class:`QNetwork` with ``net.{2l}.weight = w{l}[k].T`` and
    ``net.{2l}.bias = b{l}[k, 0]``. Initialised from K freshly initialised :class:`QNetwork` s,
    so its initial distribution is PyTorch's default ``nn.Linear`` one.
    """

    def __init__(
        self, obs_dim: int, hidden: Sequence[int] = (128, 128, 128), action_dim: int = 1, num_critics: int = 2
    ) -> None:
        super().__init__()
        self.obs_dim, self.action_dim, self.num_critics = obs_dim, action_dim, num_critics
        self.hidden = list(hidden)
        self.num_layers = len(self.hidden) + 1
        dims = [obs_dim + action_dim, *self.hidden, 1]
        for li, (i, o) in enumerate(zip(dims[:-1], dims[1:])):
            self.register_parameter(f"w{li}", nn.Parameter(torch.empty(num_critics, i, o)))
            self.register_parameter(f"b{li}", nn.Parameter(torch.empty(num_critics, 1, o)))
        self._layers: list[tuple[Tensor, Tensor]] = [
            (getattr(self, f"w{li}"), getattr(self, f"b{li}")) for li in range(self.num_layers)
        ]
        with torch.no_grad():
            for k in range(num_critics):
                self.load_member(k, QNetwork(obs_dim, hidden, action_dim).state_dict())

    def forward(self, obs: Tensor, action: Tensor) -> Tensor:
        """obs (B, D), action (B, A) -> Q of every member, (K, B, 1)."""
        x = torch.cat([obs, action], dim=-1)
        h = x.unsqueeze(0).expand(self.num_critics, -1, -1)
        last = self.num_layers - 1
        for li, (w, b) in enumerate(self._layers):
            h = torch.baddbmm(b, h, w)
            if li < last:
                h = torch.relu_(h)  # in place: baddbmm's backward does not need its output
        return h

    # ---------------------------------------------------------------- member <-> QNetwork layout
    def member_shapes(self) -> dict[str, tuple[int, ...]]:
        """Shapes of one member's parameters in :class:`QNetwork` layout."""
        out: dict[str, tuple[int, ...]] = {}
        for li, (w, _) in enumerate(self._layers):
            out[f"net.{2 * li}.weight"] = (w.shape[2], w.shape[1])
            out[f"net.{2 * li}.bias"] = (w.shape[2],)
        return out

    def member_state(self, k: int) -> dict[str, Tensor]:
        """Member k in :class:`QNetwork` layout (views of this module's tensors, detached)."""
        out: dict[str, Tensor] = {}
        for li, (w, b) in enumerate(self._layers):
            out[f"net.{2 * li}.weight"] = w.detach()[k].t()
            out[f"net.{2 * li}.bias"] = b.detach()[k, 0]
        return out

    @torch.no_grad()
    def load_member(self, k: int, state: dict[str, Tensor]) -> None:
        """Copy a :class:`QNetwork` state dict into member k (in place: optimiser references stay valid)."""
        for li, (w, b) in enumerate(self._layers):
            w[k].copy_(torch.as_tensor(state[f"net.{2 * li}.weight"]).t())
            b[k, 0].copy_(torch.as_tensor(state[f"net.{2 * li}.bias"]))

    def member(self, k: int) -> QNetwork:
        """A standalone :class:`QNetwork` copy of member k (a snapshot, not a live view)."""
        q = QNetwork(self.obs_dim, self.hidden, self.action_dim)
        q.load_state_dict({n: t.clone() for n, t in self.member_state(k).items()})
        return q

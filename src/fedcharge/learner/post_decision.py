"""The known part of an EV session's MDP, for a post-decision-state critic (``sac.critic: post_decision``).

Within a step, everything but the prices is known to the EV's own controller (docs/model.md §2, §4): the
battery (projection onto what it can take, SoC' = SoC + eta a) and the reward formula. Given the
observation s_t (which holds psi_t, SoC_t, SoC_x(t), SoC_d and the hours until departure) and an
action a_t, both the reward r(s_t, a_t) and the *post-decision state* (s_t with SoC_t replaced by
SoC_{t+1}) are exact functions. Only what comes after — the next price — is random. So

    Q_k(s, a) = r(s, a) + (1 - last(s)) W_k(post(s, a))

with W_k a network of the post-decision state alone (it learns gamma E[V(s') | post]), and
``last`` the step that ends at departure, after which nothing follows (W is masked to 0 there).
The critic no longer has to learn the price term -sigma_p psi_t a_t (a product of an input and the
action, hard for a ReLU MLP) nor the departure penalty; its action gradient is exact in the
immediate reward. This is the post-decision value function of approximate dynamic programming for
energy storage (Powell, *Approximate Dynamic Programming*, ch. 4), inside SAC: the targets, the
losses and the update order of :mod:`fedcharge.learner.sac` are unchanged.

Measured effect: docs/results.md.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, NamedTuple

import torch
from torch import Tensor

from fedcharge.mdp import ChargingMDP, ObservationLayout


@dataclass(frozen=True)
class PostDecisionModel:
    """Reward and post-decision state of one step, from the observation (see the module docstring).

    The arithmetic is the MDP's (:class:`~fedcharge.mdp.ChargingMDP`, torch form); the columns are
    read at the env's :class:`~fedcharge.mdp.ObservationLayout`, in the *raw* observation (before the
    learner's ``obs_transform``), where prices are normalised as (p - mean) / std in $/MWh.
    """

    mdp: ChargingMDP
    layout: ObservationLayout
    price_mean_usd_per_mwh: float
    price_std_usd_per_mwh: float

    @classmethod
    def for_env(cls, env: Any) -> "PostDecisionModel":
        """The model of an :class:`~fedcharge.env.EVChargingEnv` (its MDP, observation layout and
        price scaling)."""
        env = getattr(env, "unwrapped", env)
        needed = ("mdp", "layout", "price_mean_usd_per_mwh", "price_std_usd_per_mwh")
        missing = [a for a in needed if not hasattr(env, a)]
        if missing:
            raise TypeError(
                f"sac.critic 'post_decision' needs an EVChargingEnv (its reward and battery); "
                f"{type(env).__name__} lacks {', '.join(missing)}"
            )
        return cls(mdp=env.mdp, layout=env.layout, price_mean_usd_per_mwh=float(env.price_mean_usd_per_mwh),
                   price_std_usd_per_mwh=float(env.price_std_usd_per_mwh))

    @property
    def price_index(self) -> int:
        """Column of psi_t."""
        return self.layout.price_now

    @property
    def soc_index(self) -> int:
        """Column of SoC_t."""
        return self.layout.soc

    def as_dict(self) -> dict[str, Any]:
        """Plain data (saved with the agent's state)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "PostDecisionModel":
        """Inverse of :meth:`as_dict`."""
        return cls(mdp=ChargingMDP(**d["mdp"]), layout=ObservationLayout(**d["layout"]),
                   price_mean_usd_per_mwh=float(d["price_mean_usd_per_mwh"]),
                   price_std_usd_per_mwh=float(d["price_std_usd_per_mwh"]))

    def prepare(self, obs: Tensor) -> "Prepared":
        """The action-independent part of a batch's step, obs (..., B, D) raw -> :class:`Prepared`
        (every field (..., B, 1)); computed once per batch (or once for a stack of batches), reused
        for every action (:meth:`step`)."""
        lay, mdp = self.layout, self.mdp
        col = lambda i: obs[..., i : i + 1]  # noqa: E731 - a column, its axis kept
        soc = col(lay.soc)
        price_usd_per_mwh = col(lay.price_now) * self.price_std_usd_per_mwh + self.price_mean_usd_per_mwh
        last = ((col(lay.hours_left) * lay.time_scale_h - 1.0).abs() < 1e-3).to(obs.dtype)
        low, high = mdp.battery_bounds(soc)
        return Prepared(soc=soc, low=low, high=high, price_usd_per_mwh=price_usd_per_mwh,
                        soc_anxiety=col(lay.soc_anxiety),  # 0 before t_x in the state: no gate needed
                        soc_departure=col(lay.soc_departure), last=last)

    def step(self, prep: "Prepared", action: Tensor) -> tuple[Tensor, Tensor]:
        """action (B, 1) as sent -> reward (B, 1) and SoC_{t+1} (B, 1), projected as the env does."""
        _, soc_next, parts = self.mdp.step(action, prep.soc, prep.price_usd_per_mwh, prep.soc_anxiety,
                                           prep.soc_departure, last=prep.last, bounds=(prep.low, prep.high))
        return parts.total, soc_next

    def __call__(self, obs: Tensor, action: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """obs (B, D) raw, action (B, 1) as sent -> reward (B, 1), post-decision obs (B, D), last (B, 1).

        ``last`` is 1.0 on the step that ends at departure (the departure penalty is in its reward).
        """
        prep = self.prepare(obs)
        reward, soc_next = self.step(prep, action)
        i = self.soc_index
        post = torch.cat([obs[:, :i], soc_next, obs[:, i + 1 :]], dim=1)
        return reward, post, prep.last


class Prepared(NamedTuple):
    """Action-independent quantities of a batch (each (B, 1)), see :meth:`PostDecisionModel.prepare`."""

    soc: Tensor
    low: Tensor  # least action the battery can take: -SoC / eta
    high: Tensor  # largest action the battery can take: (1 - SoC) / eta
    price_usd_per_mwh: Tensor  # psi_t, de-normalised
    soc_anxiety: Tensor  # SoC_x(t), 0 before t_x
    soc_departure: Tensor
    last: Tensor  # 1.0 on the step that ends at departure


class PostDecisionBatch(NamedTuple):
    """What the post-decision critic knows of a batch's steps before any network runs: the
    action-independent parts of the steps from s (``now``) and s' (``next``), and the step of the
    stored actions (``stored``: reward, SoC'). Fields (..., B, 1): built for a whole chunk of
    batches at once (:meth:`for_batches`), one batch taken out by :meth:`batch`."""

    now: Prepared
    next: Prepared
    stored: tuple[Tensor, Tensor]

    @classmethod
    def for_batches(cls, model: PostDecisionModel, obs: Tensor, action: Tensor, next_obs: Tensor
                    ) -> "PostDecisionBatch":
        """From raw ``obs`` / ``next_obs`` (..., B, D) and the stored ``action`` (..., B, 1)."""
        now = model.prepare(obs)
        return cls(now, model.prepare(next_obs), model.step(now, action))

    def batch(self, i: int) -> "PostDecisionBatch":
        """Batch ``i`` of a stack built by :meth:`for_batches` (fields (B, 1))."""
        return PostDecisionBatch(Prepared._make(t[i] for t in self.now), Prepared._make(t[i] for t in self.next),
                                 (self.stored[0][i], self.stored[1][i]))

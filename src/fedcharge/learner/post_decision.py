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

Screen (overtime agent alone, CAISO file, 200 evaluation sessions; share of optimal savings):
paper budget (250 episodes) 0.318 / 0.227 -> 0.389 / 0.462 (seeds 0 / 1); quality set-up at
150 x 40 0.734 / 0.721 -> 0.747 / 0.745.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, NamedTuple

import torch
from torch import Tensor


@dataclass(frozen=True)
class PostDecisionModel:
    """Reward and post-decision state of one step, from the observation (see the module docstring).

    Indices are positions in the *raw* observation (before the learner's ``obs_transform``);
    prices there are normalised as (p - mean) / std in $/MWh; hours as h / time_scale_h.
    """

    price_index: int  # psi_t
    hours_left_index: int  # hours until departure
    soc_index: int  # SoC_t
    soc_anxiety_index: int  # SoC_x(t) (0 before t_x)
    soc_departure_index: int  # SoC_d
    price_mean_usd_per_mwh: float
    price_std_usd_per_mwh: float
    price_scale: float  # $/MWh -> ¢/kWh
    time_scale_h: float
    sigma_p: float
    sigma_x: float
    sigma_d: float
    a_min: float
    a_max: float
    efficiency: float

    @classmethod
    def for_env(cls, env: Any) -> "PostDecisionModel":
        """The model of an :class:`~fedcharge.env.EVChargingEnv` (its observation layout, scaling,
        reward weights and battery)."""
        env = getattr(env, "unwrapped", env)
        needed = ("history_h", "price_mean_usd_per_mwh", "price_std_usd_per_mwh", "price_scale",
                  "sigma_p", "sigma_x", "sigma_d", "a_min", "a_max", "eta")
        missing = [a for a in needed if not hasattr(env, a)]
        if missing:
            raise TypeError(
                f"sac.critic 'post_decision' needs an EVChargingEnv (its reward and battery); "
                f"{type(env).__name__} lacks {', '.join(missing)}"
            )
        from fedcharge.env import ev_env as layout

        n = int(env.history_h)
        return cls(
            price_index=n, hours_left_index=n + layout.OBS_HOURS_LEFT, soc_index=n + layout.OBS_SOC,
            soc_anxiety_index=n + layout.OBS_SOC_ANXIETY, soc_departure_index=n + layout.OBS_SOC_DEPARTURE,
            price_mean_usd_per_mwh=float(env.price_mean_usd_per_mwh),
            price_std_usd_per_mwh=float(env.price_std_usd_per_mwh), price_scale=float(env.price_scale),
            time_scale_h=float(layout.OBS_TIME_SCALE_H), sigma_p=float(env.sigma_p), sigma_x=float(env.sigma_x),
            sigma_d=float(env.sigma_d), a_min=float(env.a_min), a_max=float(env.a_max), efficiency=float(env.eta),
        )

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "PostDecisionModel":
        return cls(**d)

    def prepare(self, obs: Tensor) -> "Prepared":
        """The action-independent part of a batch's step, obs (B, D) raw -> :class:`Prepared`
        (every field (B, 1)); computed once per batch, reused for every action (:meth:`step`)."""
        col = lambda i: obs[:, i : i + 1]  # noqa: E731 - a column, kept 2-D
        soc = col(self.soc_index)
        psi_ckwh = (col(self.price_index) * self.price_std_usd_per_mwh + self.price_mean_usd_per_mwh) * self.price_scale
        last = ((col(self.hours_left_index) * self.time_scale_h - 1.0).abs() < 1e-3).to(obs.dtype)
        return Prepared(
            soc=soc,
            # projection: the action box, then what the battery can take (SoC stays in [0, 1])
            low=torch.clamp(-soc / self.efficiency, min=self.a_min),
            high=torch.clamp((1.0 - soc) / self.efficiency, max=self.a_max),
            price_coef=-self.sigma_p * psi_ckwh,
            anxiety=-self.sigma_x * torch.relu(col(self.soc_anxiety_index) - soc),  # SoC_x = 0 before t_x
            soc_departure=col(self.soc_departure_index),
            last=last,
        )

    def step(self, prep: "Prepared", action: Tensor) -> tuple[Tensor, Tensor]:
        """action (B, 1) as sent -> reward (B, 1) and SoC_{t+1} (B, 1), projected as the env does."""
        a = torch.clamp(action, prep.low, prep.high)
        soc_next = torch.clamp(prep.soc + self.efficiency * a, 0.0, 1.0)
        reward = prep.price_coef * a + prep.anxiety - self.sigma_d * torch.relu(prep.soc_departure - soc_next) * prep.last
        return reward, soc_next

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
    low: Tensor  # least action: max(a_min, -SoC / eta)
    high: Tensor  # largest action: min(a_max, (1 - SoC) / eta)
    price_coef: Tensor  # -sigma_p psi_t (¢/kWh): the price part is price_coef * a
    anxiety: Tensor  # the anxiety part (action-independent)
    soc_departure: Tensor
    last: Tensor  # 1.0 on the step that ends at departure

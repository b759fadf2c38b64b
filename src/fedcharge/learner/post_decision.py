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

from dataclasses import asdict, dataclass, fields
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from fedcharge.mdp import ChargingMDP, ObservationLayout


@dataclass(frozen=True)
class PostDecisionModel:
    """Reward and post-decision state of one step, from the observation (see the module docstring).

    The arithmetic is the MDP's (:class:`~fedcharge.mdp.ChargingMDP`, on jax arrays); the columns are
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

    def prepare(self, obs: jax.Array) -> "Prepared":
        """The action-independent part of a batch's step, obs (..., B, D) raw -> :class:`Prepared`
        (every field (..., B, 1)); computed once per batch (or once for a stack of batches), reused
        for every action (:meth:`step`)."""
        lay, mdp = self.layout, self.mdp
        col = lambda i: obs[..., i : i + 1]  # noqa: E731 - a column, its axis kept
        soc = col(lay.soc)
        price_usd_per_mwh = col(lay.price_now) * self.price_std_usd_per_mwh + self.price_mean_usd_per_mwh
        last = (jnp.abs(col(lay.hours_left) * lay.time_scale_h - 1.0) < 1e-3).astype(obs.dtype)
        low, high = mdp.battery_bounds(soc)
        return Prepared(soc=soc, low=low, high=high, price_usd_per_mwh=price_usd_per_mwh,
                        soc_anxiety=col(lay.soc_anxiety),  # 0 before t_x in the state: no gate needed
                        soc_departure=col(lay.soc_departure), last=last)

    def step(self, prep: "Prepared", action: jax.Array) -> tuple[jax.Array, jax.Array]:
        """action (B, 1) as sent -> reward (B, 1) and SoC_{t+1} (B, 1), projected as the env does."""
        _, soc_next, parts = self.mdp.step(action, prep.soc, prep.price_usd_per_mwh, prep.soc_anxiety,
                                           prep.soc_departure, last=prep.last, bounds=(prep.low, prep.high))
        return parts.total, soc_next

    def __call__(self, obs: jax.Array, action: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """obs (B, D) raw, action (B, 1) as sent -> reward (B, 1), post-decision obs (B, D), last (B, 1).

        ``last`` is 1.0 on the step that ends at departure (the departure penalty is in its reward).
        """
        prep = self.prepare(obs)
        reward, soc_next = self.step(prep, action)
        return reward, replace_columns(obs, self.post_columns(prep, soc_next)), prep.last

    def post_columns(self, prep: "Prepared", soc_next: jax.Array) -> dict[int, jax.Array]:
        """The raw columns (index -> (B, 1)) the post-decision state changes: every feature that is a
        function of SoC (:meth:`~fedcharge.mdp.ObservationLayout.soc_columns`), at SoC_{t+1}."""
        return self.layout.soc_columns(self.mdp, soc_next, prep.soc_departure)


def replace_columns(x: jax.Array, columns: dict[int, jax.Array]) -> jax.Array:
    """``x`` (B, D) with column i replaced by ``columns[i]`` (B, 1), for each i."""
    parts, start = [], 0
    for i in sorted(columns):
        parts += [x[:, start:i], columns[i]]
        start = i + 1
    return jnp.concatenate([*parts, x[:, start:]], axis=1)


# The model is a pytree of its numbers (the layout, ints, is its static part): an argument of the
# compiled update, so agents with other batteries or prices share one compiled program.
jax.tree_util.register_dataclass(ChargingMDP, data_fields=[f.name for f in fields(ChargingMDP)], meta_fields=[])
jax.tree_util.register_dataclass(PostDecisionModel, data_fields=["mdp", "price_mean_usd_per_mwh",
                                                                 "price_std_usd_per_mwh"], meta_fields=["layout"])


class Prepared(NamedTuple):
    """Action-independent quantities of a batch (each (B, 1)), see :meth:`PostDecisionModel.prepare`."""

    soc: jax.Array
    low: jax.Array  # least action the battery can take: -SoC / eta
    high: jax.Array  # largest action the battery can take: (1 - SoC) / eta
    price_usd_per_mwh: jax.Array  # psi_t, de-normalised
    soc_anxiety: jax.Array  # SoC_x(t), 0 before t_x
    soc_departure: jax.Array
    last: jax.Array  # 1.0 on the step that ends at departure


class PostDecisionBatch(NamedTuple):
    """What the post-decision critic knows of a batch's steps before any network runs: the
    action-independent parts of the steps from s (``now``) and s' (``next``), and the step of the
    stored actions (``stored``: reward, SoC'). Fields (..., B, 1): built for a whole chunk of
    batches at once (:meth:`for_batches`), one batch taken out by :meth:`batch`."""

    now: Prepared
    next: Prepared
    stored: tuple[jax.Array, jax.Array]

    @classmethod
    def for_batches(cls, model: PostDecisionModel, obs: jax.Array, action: jax.Array, next_obs: jax.Array
                    ) -> "PostDecisionBatch":
        """From raw ``obs`` / ``next_obs`` (..., B, D) and the stored ``action`` (..., B, 1)."""
        now = model.prepare(obs)
        return cls(now, model.prepare(next_obs), model.step(now, action))

    def batch(self, i: int | jax.Array) -> "PostDecisionBatch":
        """Batch ``i`` of a stack built by :meth:`for_batches` (fields (B, 1))."""
        return PostDecisionBatch(Prepared._make(t[i] for t in self.now), Prepared._make(t[i] for t in self.next),
                                 (self.stored[0][i], self.stored[1][i]))

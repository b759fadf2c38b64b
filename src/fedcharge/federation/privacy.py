"""The privacy ledger of a DP run (``federation.dp``): Flower's RDP accountant (Google's ``dp-accounting``
underneath), set for the sampling the run really does (docs/model.md §6).

* ``federation.sampling: poisson`` (each EV joins a round with probability q, :mod:`~fedcharge.federation.sampling`):
  each round is a Poisson-sampled Gaussian release, q = ``fraction_train``: the accountant credits the sampling.
* ``fixed`` (Flower's FedAvg: a fixed number of EVs without replacement): no credit for the sampling
  (a round costs what it would with every EV in it).

Client-level, add-or-remove-one neighbours: the guarantee is about one EV's whole data, every round it took part in.
"""

from __future__ import annotations

import logging
from typing import Any

from flwr.serverapp import GaussianPrivacyEvent, NeighboringRelation, PrivacyConfig, SamplingMethod
from flwr.serverapp.exception import PrivacyBudgetExhausted

from fedcharge.agent_setup import num_agents
from fedcharge.config import Config

# dp-accounting logs (through absl) each RDP order it leaves out of a Poisson account as a WARNING, several per
# epsilon; the orders it keeps give the bound. Its errors still show.
logging.getLogger("absl").setLevel(logging.ERROR)


def sampling_method(cfg: Config) -> SamplingMethod:
    """The sampling the accountant credits: Poisson where the run samples so, else none."""
    return SamplingMethod.POISSON if cfg.federation.sampling == "poisson" else SamplingMethod.NO_AMPLIFICATION


def new_accountant(cfg: Config) -> Any:
    """A fresh Flower RDP accountant for ``cfg``'s DP settings and sampling (nothing composed yet)."""
    from flwr.serverapp import RdpAccountant  # Flower loads it (and dp-accounting) lazily: only DP runs need it

    dp = cfg.federation.dp
    return RdpAccountant(PrivacyConfig(
        target_delta=dp.delta, population_size=num_agents(cfg), max_epsilon=dp.max_epsilon,
        neighboring_relation=NeighboringRelation.ADD_OR_REMOVE_ONE, sampling_method=sampling_method(cfg)))


def accountant(cfg: Config, releases: int = 0) -> Any:
    """The accountant of a DP run (None without DP), with the ``releases`` of an earlier part of the run
    (``--resume``) composed in first."""
    if not cfg.federation.dp.enabled:
        return None
    acc = new_accountant(cfg)
    if releases:
        acc.compose(privacy_event(cfg), count=releases)
    return acc


def privacy_event(cfg: Config) -> GaussianPrivacyEvent:
    """One round's DP release: noise ``federation.dp.noise_multiplier`` on the mean of the
    :attr:`~fedcharge.config.Config.clients_per_round` EVs of the fleet (under Poisson sampling the expected
    cohort qN: q = clients_per_round / fleet)."""
    return GaussianPrivacyEvent(noise_multiplier=cfg.federation.dp.noise_multiplier,
                                sample_size=cfg.clients_per_round, population_size=num_agents(cfg))


def epsilon_after(cfg: Config, rounds: int) -> float:
    """Epsilon at ``federation.dp.delta`` after ``rounds`` of ``cfg``'s releases (the config's promise)."""
    acc = new_accountant(cfg)
    acc.compose(privacy_event(cfg), count=rounds)
    return float(acc.get_epsilon(cfg.federation.dp.delta))


def check_budget(acc: Any, cfg: Config) -> None:
    """Raise Flower's PrivacyBudgetExhausted where the next round would spend more than
    ``federation.dp.max_epsilon``."""
    if acc is not None and cfg.federation.dp.max_epsilon is not None and acc.would_exceed(privacy_event(cfg)):
        spent = acc.get_privacy_spent()
        raise PrivacyBudgetExhausted(f"the next private release would exceed max_epsilon (current epsilon: "
                                     f"{spent.epsilon}, delta: {spent.delta})")


def spent_record(spent: Any) -> dict[str, float] | None:
    """Flower's privacy spent (epsilon, delta, releases) as the recorder keeps it (None: no DP)."""
    return None if spent is None else {"epsilon": float(spent.epsilon), "delta": float(spent.delta),
                                       "releases": int(spent.num_releases)}


#: the largest DP noise measured to keep a fleet's savings: the std per weight that the noise of all of a run's
#: rounds adds up to, sigma C sqrt(rounds) / (EVs a round): configs/fleet-private.yaml's 1 x 0.01 x sqrt(20) / 10,
#: from a pretrained policy (docs/results.md §6)
KEPT_NOISE_STD_PER_WEIGHT = 0.0045


def run_noise_std_per_weight(cfg: Config) -> float:
    """The std per weight that the DP noise of all of ``cfg``'s rounds adds up to: sigma C sqrt(rounds) / m, m the
    EVs a round (expected, under Poisson sampling)."""
    dp, fed = cfg.federation.dp, cfg.federation
    return float(dp.noise_multiplier * dp.clipping_norm * fed.num_rounds ** 0.5 / cfg.clients_per_round)


def noise_warnings(cfg: Config) -> list[str]:
    """What ``fedcharge train`` warns of before a DP run whose settings lie outside what was measured to keep the
    savings (docs/results.md §6): noise above :data:`KEPT_NOISE_STD_PER_WEIGHT`, or DP training fresh networks."""
    fed = cfg.federation
    if not fed.dp.enabled:
        return []
    out = []
    std = run_noise_std_per_weight(cfg)
    if std > KEPT_NOISE_STD_PER_WEIGHT:
        out.append(f"the DP noise of this run adds up to a std of {std:.3g} a weight (noise_multiplier x clipping_norm "
                   f"x sqrt(num_rounds) / {cfg.clients_per_round} EVs a round), above {KEPT_NOISE_STD_PER_WEIGHT:g}, "
                   "the most measured to keep a fleet's savings (docs/results.md §6): the policy may do worse than "
                   "uncontrolled charging; more EVs a round, fewer rounds or a lower noise_multiplier lower it")
    if cfg.pretrain.rounds == 0 and fed.initial_model is None:
        out.append("DP training from fresh networks lost every saving in every setting measured (docs/results.md "
                   "§6): start from a pretrained policy (pretrain.rounds, or federation.initial_model)")
    return out

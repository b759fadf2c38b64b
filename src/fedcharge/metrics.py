"""The one schema of the training metrics: what a client reports, where it is written, how it is plotted.

Each :class:`Metric` names one scalar three ways: ``key`` as the ClientApp sends it in its
MetricRecord (and as the learner and the environment's ``info`` spell it), ``column`` in
``metrics.csv`` / ``eval_metrics.csv``, and ``tag``, its TensorBoard tag under
``train/agent_<i>_<user type>/`` (``None``: not logged there). Client, server, the run
recorder, the evaluation and the training plots all read the names from here.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import TypeVar, get_args

from fedcharge import mdp
from fedcharge.config import OPT_IN_REWARD_PARTS, SharedMetric

_V = TypeVar("_V")


@dataclass(frozen=True)
class Metric:
    """One scalar of a training round: client key, CSV column, TensorBoard tag, plot label."""

    key: str
    column: str
    tag: str | None
    label: str


REWARD = Metric("reward", "reward", "reward", "reward")
#: the parts of the reward, as the environment's ``info`` reports them (reward = their sum): one per
#: field of :class:`fedcharge.mdp.RewardParts`, so a new reward term gets its column and tag here too
REWARD_PARTS = tuple(Metric(k, k, k, f"{k.removeprefix('reward_')} part") for k in mdp.REWARD_PARTS)
REWARD_PRICE, REWARD_ANXIETY = (m for m in REWARD_PARTS if m.key in ("reward_price", "reward_anxiety"))
STEPS = Metric("steps", "steps", None, "steps per episode")
CRITIC_LOSS = Metric("critic_loss", "critic_loss", "critic_loss", "critic loss")
ACTOR_LOSS = Metric("actor_loss", "actor_loss", "actor_loss", "actor loss")
ALPHA = Metric("alpha", "alpha", "alpha", "temperature")
TRAIN_TIME = Metric("train-time", "train_time", None, "local training time, s")
STATE_TIME = Metric("state-time", "state_time", None, "agent state restore + save time, s")

#: the episode reward and its parts
REWARDS = (REWARD, *REWARD_PARTS)
#: what the learner reports of one round (``fedcharge.learner.train_round``), in metrics.csv order
LEARNER_METRICS = (*REWARDS, STEPS, CRITIC_LOSS, ACTOR_LOSS, ALPHA)
#: what a client reports of one round, in metrics.csv order
CLIENT_METRICS = (*LEARNER_METRICS, TRAIN_TIME, STATE_TIME)
#: the scalars of one server-side evaluation of a policy on evaluation days
EVAL_METRICS = (*REWARDS, STEPS)

# bookkeeping keys of the client's MetricRecord (not written as metrics)
NUM_EXAMPLES = "num-examples"  # transitions collected in the round (FedAvg weight with ``weighting: samples``)
WEIGHT = "weight"  # constant 1.0 (FedAvg weight with ``weighting: equal``, the paper)
AGENT_INDEX = "agent-index"
ROUND = "round"

#: every key a client may send (docs/model.md §6: the reward and its parts plus bookkeeping)
ALLOWED_METRICS = (*(m.key for m in CLIENT_METRICS), NUM_EXAMPLES, WEIGHT, AGENT_INDEX, ROUND)
#: what a client sends only where ``federation.share_metrics`` names it (docs/model.md §6): each tells
#: a trip attribute (steps, num-examples: the plugged-in hours; the anxiety and departure parts: the
#: SoC short of the target near and at departure; the timings grow with the session length)
OPT_IN_METRICS = tuple(k for k in ALLOWED_METRICS if k in get_args(SharedMetric))
#: what a client always sends: the reward, its price part, the losses and the bookkeeping the server
#: needs (the reward minus its price part is the anxiety and departure parts together, never one alone)
DEFAULT_SHARED = tuple(k for k in ALLOWED_METRICS if k not in OPT_IN_METRICS)
assert set(OPT_IN_METRICS) == set(get_args(SharedMetric)), "config.SharedMetric names a metric not in the schema"
assert set(mdp.REWARD_PARTS) - set(DEFAULT_SHARED) == set(OPT_IN_REWARD_PARTS), (
    "config.OPT_IN_REWARD_PARTS: the opt-in parts")


def shared_keys(share: Iterable[str] = ()) -> tuple[str, ...]:
    """The keys of a client's MetricRecord: :data:`DEFAULT_SHARED` plus the opted-in ``share``
    (``federation.share_metrics``), in :data:`ALLOWED_METRICS` order."""
    opted = set(share)
    return tuple(k for k in ALLOWED_METRICS if k in DEFAULT_SHARED or k in opted)


def select_shared(metrics: dict[str, _V], share: Iterable[str] = ()) -> dict[str, _V]:
    """The part of a client's round ``metrics`` that may leave its node (:func:`shared_keys`)."""
    keep = shared_keys(share)
    return {k: v for k, v in metrics.items() if k in keep}


#: metrics.csv: one row per agent per round (a metric a client did not share: an empty cell)
METRIC_COLUMNS = ("round", "agent", "user_type", "status", *(m.column for m in CLIENT_METRICS))
#: eval_metrics.csv: one row per evaluated policy and user type per evaluation round
EVAL_COLUMNS = ("round", "policy", "agent", "user_type", *(m.column for m in EVAL_METRICS), "sessions")
#: rounds.csv: one row per round (seconds, client counts, mean training reward; the timings: empty
#: unless the clients share train-time / state-time; aggregated: 0 where Flower released no new global
#: model that round (DP with fixed-size sampling skips a round with a failed client); epsilon: spent so far under
#: ``federation.dp``, else empty; agents: the agents whose replies the round averaged, space-separated)
ROUND_COLUMNS = ("round", "wall_s", "train_time_max", "train_time_mean", "state_time_mean", "ok", "failed",
                 "mean_reward", "aggregated", "epsilon", "agents")


def agent_tag(agent: int, user_type: str, metric: Metric) -> str:
    """TensorBoard tag of one agent's metric, e.g. ``train/agent_0_standard/reward``."""
    return f"train/agent_{agent}_{user_type}/{metric.tag}"


def global_mean_tag(metric: Metric) -> str:
    """TensorBoard tag of the mean over agents, e.g. ``train/global_mean/reward``."""
    return f"train/global_mean/{metric.tag}"


def eval_tag(policy: str, user_type: str) -> str:
    """TensorBoard tag of a policy's evaluation reward, e.g. ``eval/global_standard/reward``."""
    return f"eval/{policy}_{user_type}/{REWARD.tag}"

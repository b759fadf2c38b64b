"""The local learner: Soft Actor-Critic in JAX (docs/model.md §5) and the local part of paper Algorithm 1."""

from fedcharge.learner.buffer import ReplayBuffer
from fedcharge.learner.rollout import EpisodeStats, run_episodes, train_round
from fedcharge.learner.sac import ConfigMismatchError, LegacyStateError, SACAgent

__all__ = [
    "ConfigMismatchError",
    "EpisodeStats",
    "LegacyStateError",
    "ReplayBuffer",
    "SACAgent",
    "run_episodes",
    "train_round",
]

"""The local learner: Soft Actor-Critic (docs/model.md §5) and the local part of paper Algorithm 1."""

from fedcharge.learner.buffer import ReplayBuffer
from fedcharge.learner.networks import Actor, QNetwork, TwinQNetwork
from fedcharge.learner.rollout import EpisodeStats, run_episodes, train_round
from fedcharge.learner.sac import ConfigMismatchError, SACAgent, set_num_threads

__all__ = [
    "Actor",
    "ConfigMismatchError",
    "EpisodeStats",
    "QNetwork",
    "ReplayBuffer",
    "SACAgent",
    "TwinQNetwork",
    "run_episodes",
    "set_num_threads",
    "train_round",
]

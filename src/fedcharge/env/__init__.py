"""The EV charging MDP as Gymnasium environments (single and vectorised)."""

import gymnasium as gym

from fedcharge.env.ev_env import EVChargingEnv
from fedcharge.env.factory import make_env, make_sampler
from fedcharge.env.session import Session, anxiety_soc
from fedcharge.env.vector_env import SessionBank, VecEVChargingEnv

ENV_ID = "fedcharge/EVCharging-v0"

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="fedcharge.env.ev_env:EVChargingEnv")

__all__ = [
    "ENV_ID",
    "EVChargingEnv",
    "Session",
    "SessionBank",
    "VecEVChargingEnv",
    "anxiety_soc",
    "make_env",
    "make_sampler",
]

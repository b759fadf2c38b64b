"""The EV charging MDP as Gymnasium environments (single and vectorised).

``import fedcharge`` registers :data:`ENV_ID`; ``gymnasium.make(ENV_ID)`` builds the config's
:class:`EVChargingEnv` through :func:`make_env` (keyword arguments ``config``, ``user_type``,
``split``).
"""

from fedcharge import ENV_ID
from fedcharge.env.ev_env import EVChargingEnv
from fedcharge.env.factory import make_env, make_sampler
from fedcharge.env.vector_env import SessionBank, VecEVChargingEnv
from fedcharge.session import Session

__all__ = [
    "ENV_ID",
    "EVChargingEnv",
    "Session",
    "SessionBank",
    "VecEVChargingEnv",
    "make_env",
    "make_sampler",
]

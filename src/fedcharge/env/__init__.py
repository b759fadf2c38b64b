"""The EV charging MDP as a Gymnasium environment.

``import fedcharge`` registers :data:`ENV_ID`; ``gymnasium.make(ENV_ID)`` builds the config's
:class:`EVChargingEnv` through :func:`make_env` (keyword arguments ``config``, ``user_type``,
``split``).
"""

from fedcharge import ENV_ID
from fedcharge.env.ev_env import EVChargingEnv
from fedcharge.env.factory import make_env, make_sampler
from fedcharge.session import Session

__all__ = [
    "ENV_ID",
    "EVChargingEnv",
    "Session",
    "make_env",
    "make_sampler",
]

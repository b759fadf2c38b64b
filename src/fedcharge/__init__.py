"""fedcharge: federated Soft Actor-Critic for real-time EV charging and V2G control.

Importing the package registers the Gymnasium environment :data:`ENV_ID`::

    import gymnasium as gym, fedcharge
    env = gym.make("fedcharge/EVCharging-v0")   # the default set-up (what `fedcharge train` trains on);
                                              # config= (a Config, a YAML path or a dict), user_type=, split=
    obs, info = env.reset(seed=0)
"""

from gymnasium.envs.registration import register, registry

from fedcharge.config import Config, ConfigError, load_config

__version__ = "0.2.0"

#: the Gymnasium id of :class:`fedcharge.env.EVChargingEnv` (built by :func:`fedcharge.env.make_env`)
ENV_ID = "fedcharge/EVCharging-v0"

if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="fedcharge.env.factory:make_env")

__all__ = ["Config", "ConfigError", "ENV_ID", "load_config", "__version__"]

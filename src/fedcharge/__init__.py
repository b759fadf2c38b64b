"""fedcharge: federated Soft Actor-Critic for real-time EV charging and V2G control."""

__version__ = "0.1.0"

from fedcharge.config import Config, ConfigError, load_config  # noqa: E402

__all__ = ["Config", "ConfigError", "load_config", "__version__"]

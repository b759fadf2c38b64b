"""Who the agents of a run are, and what a process builds for them (the config, its envs, agents).

Agent ``i`` is EV i of the fleet (:mod:`fedcharge.fleet`; by default one per entry of
``cfg.federation.agents``, a user type); in ``centralized`` mode there is one agent on the pooled
sessions of all types. Seeds and episode RNGs are functions of the config, the agent and the round
only, so ``--resume`` replays them exactly.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import yaml
from gymnasium import spaces

from fedcharge.config import Config, ConfigError, config_from_dict
from fedcharge.env import EVChargingEnv, make_env
from fedcharge.fleet import ev_config, ev_user_type
from fedcharge.prices import PriceData, load_prices
from fedcharge.prices.errors import PriceDataError
from fedcharge.users import Split

if TYPE_CHECKING:  # jax-backed; imported where used
    from fedcharge.learner.sac import SACAgent

POOLED = "pooled"
#: fleet EVs' envs a process keeps (~0.1 s to build one; a simulation's process serves any node)
EV_ENVS_KEPT = 16


def num_agents(cfg: Config) -> int:
    """Federation nodes: one per EV of the fleet, or one for ``centralized``."""
    return cfg.num_nodes


def agent_user_type(cfg: Config, index: int) -> str | None:
    """User type of agent ``index`` (``None``: pooled sessions of all types, centralised mode)."""
    if cfg.federation.mode == "centralized":
        return None
    return ev_user_type(cfg, index)


def user_type_label(cfg: Config, index: int) -> str:
    """Agent ``index``'s user type as written in the run's tables (``pooled`` for centralised)."""
    t = agent_user_type(cfg, index)
    return POOLED if t is None else t


def episodes_per_round(cfg: Config) -> int:
    """Episodes an agent plays per round; the centralised agent plays all agents' share."""
    e = cfg.federation.episodes_per_round
    return e * len(cfg.federation.agents) if cfg.federation.mode == "centralized" else e


def agent_seed(cfg: Config, index: int) -> int:
    """Initialisation seed of agent ``index``'s networks."""
    return int(cfg.federation.seed) * 1009 + 1 + int(index)


def round_rng(cfg: Config, index: int, server_round: int) -> np.random.Generator:
    """Episode RNG of one agent in one round: stateless, so ``--resume`` replays it exactly."""
    return np.random.default_rng([int(cfg.federation.seed), int(index), int(server_round)])


class RunResources:
    """One run's parsed config, its price series (loaded once) and the environments built for it
    (samplers are stateless, so an env serves every round). One per process: the ServerApp's, or a
    ClientApp process's."""

    def __init__(self, cfg: Config, prices: PriceData | None = None) -> None:
        self.cfg = cfg
        self._prices: PriceData | None = prices  # None: loaded on first use
        self._envs: dict[tuple[str | None, Split], EVChargingEnv] = {}
        self._ev_envs: dict[tuple[int, Split], EVChargingEnv] = {}  # a fleet's own EVs, the last few used

    @property
    def prices(self) -> PriceData:
        """The run's price series (``cfg.prices``), loaded on first use."""
        if self._prices is None:
            self._prices = load_prices(self.cfg.prices)
        return self._prices

    def env(self, user_type: str | None, split: Split = "train") -> EVChargingEnv:
        """The :func:`fedcharge.env.make_env` env of ``user_type`` (None: pooled) on ``split`` days."""
        key = (user_type, split)
        if key not in self._envs:
            self._envs[key] = make_env(self.cfg, user_type=user_type, split=split, prices=self.prices)
        return self._envs[key]

    def check_sessions(self) -> None:
        """Refuse (:class:`ConfigError`, with the numbers that make it so) a config under which some user type of
        the run has no valid training or evaluation session: found here, before any process starts, not in a
        worker's traceback. Loads the prices (a bad price file is refused here too)."""
        cfg, rng = self.cfg, np.random.default_rng(0)
        for user_type in dict.fromkeys(agent_user_type(cfg, i) for i in range(min(num_agents(cfg), 64))):
            for split in ("train", "eval"):
                try:
                    self.env(user_type, split).sampler.sample(rng)
                except PriceDataError:
                    raise
                except ValueError as exc:
                    p = cfg.prices
                    days = f"{p.model_days} days of the price model" if p.source == "model" else f"prices.path {p.path}"
                    raise ConfigError(
                        f"no valid {split} session of user type {user_type or 'pooled'!r} can be drawn ({exc}); "
                        f"it needs a plug-in window of at least users.min_session_h = {cfg.users.min_session_h} h "
                        f"with prices.history_h = {p.history_h} h of prices before it, on {split} days ({days}, "
                        f"days 1..{p.train_last_day_of_month} of each month train, the rest evaluate)") from None

    def agent_env(self, index: int, split: Split = "train") -> EVChargingEnv:
        """The env of agent ``index``: its EV's own (:func:`fedcharge.fleet.ev_config`) in a fleet with
        personal variation (the last :data:`EV_ENVS_KEPT` kept), else its user type's (pooled: centralised)."""
        cfg = self.cfg
        if cfg.federation.mode == "centralized" or not cfg.fleet.varies:
            return self.env(agent_user_type(cfg, index), split)
        key = (int(index), split)
        env = self._ev_envs.pop(key, None)
        if env is None:
            env = make_env(ev_config(cfg, index), user_type=ev_user_type(cfg, index), split=split, prices=self.prices)
        self._ev_envs[key] = env  # most recently used last
        while len(self._ev_envs) > EV_ENVS_KEPT:
            del self._ev_envs[next(iter(self._ev_envs))]
        return env

    def new_agent(self, seed: int, index: int | None = None, env: EVChargingEnv | None = None,
                  initial_alpha: float | None = None) -> "SACAgent":
        """A fresh :class:`SACAgent` sized for agent ``index``'s environment (its action box and, with
        the post-decision critic, its battery); ``None``: agent 0's (every agent has the same observation
        layout, so the global model fits every agent). ``env``: an environment of that agent already
        built (e.g. its evaluation env), used instead of building its training env. ``initial_alpha``: its
        temperature at the start (None: ``sac.initial_alpha``)."""
        from fedcharge.learner import SACAgent  # jax: keeps the CLI's start-up fast

        env = env if env is not None else self.agent_env(0 if index is None else index, "train")
        post_decision = None
        if self.cfg.sac.critic == "post_decision":
            from fedcharge.learner.post_decision import PostDecisionModel  # jax, as above

            post_decision = PostDecisionModel.for_env(env)
        soc_value = None
        if self.cfg.hybrid.enabled:
            from fedcharge.learner.soc_value import SoCValue  # jax, as above

            soc_value = SoCValue(self.cfg.hybrid, seed=seed)
        obs, act = env.observation_space, env.action_space
        assert isinstance(obs, spaces.Box) and isinstance(act, spaces.Box)
        agent = SACAgent(
            int(obs.shape[0]),
            float(np.asarray(act.low).reshape(-1)[0]),
            float(np.asarray(act.high).reshape(-1)[0]),
            self.cfg.sac,
            seed=seed,
            post_decision=post_decision,
            soc_value=soc_value,
        )
        if initial_alpha is not None:
            agent.set_alpha(initial_alpha)
        return agent


class ConfigTextCache:
    """The :class:`RunResources` of the config text last received, parsed once per process.

    A client gets the run's YAML with every message; the same text gives back the same
    resources (parsed config and envs), a different text replaces them.
    """

    def __init__(self) -> None:
        self._text: str | None = None
        self._resources: RunResources | None = None

    def get(self, text: str) -> RunResources:
        """The resources of config ``text`` (YAML of :meth:`Config.to_yaml`)."""
        if self._resources is None or text != self._text:
            cfg = config_from_dict(yaml.safe_load(text), source="<server config>")
            self._text, self._resources = text, RunResources(cfg)
        return self._resources

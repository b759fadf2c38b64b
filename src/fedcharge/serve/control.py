"""What a served EV is controlled with: its config (a fleet EV's own, or the run's with the charge point's
battery), its environment and its controller, built as the evaluation builds them.

``policy`` is the run's trained policy (the global model; a local-only run's own model of the EV's agent) in an
agent with the EV's action box; ``hybrid`` the MPC planned with the EV's battery and the run's learned value of
the SoC after the step (a run trained with ``hybrid.enabled``); ``mpc``, ``threshold`` and ``uncontrolled`` are
the reference controllers of :mod:`fedcharge.evaluation.controllers`, planned with the EV's battery.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fedcharge.agent_setup import RunResources
from fedcharge.config import Config, ConfigError
from fedcharge.env.ev_env import EVChargingEnv
from fedcharge.evaluation.controllers import HybridController, PolicyController, make_reference_controller
from fedcharge.evaluation.play import evaluation_env
from fedcharge.evaluation.runs import fleet_policy_weights, load_run_hybrid
from fedcharge.fleet import ev_config, ev_user_type
from fedcharge.prices import load_prices
from fedcharge.serve.charge_points import ChargePointEntry
from fedcharge.serve.ev_session import EVProfile
from fedcharge.serve.price_feed import PriceFeed

#: the controllers ``fedcharge serve --controller`` offers
SERVE_CONTROLLERS = ("policy", "hybrid", "mpc", "threshold", "uncontrolled")


@dataclass
class ServeSetup:
    """The run a CSMS serves: its config and prices, the controller chosen, the run directory (its policy)."""

    cfg: Config
    prices: Any
    controller: str
    run_dir: Path
    _weights: Any = field(default=None, repr=False)
    _resources: RunResources | None = field(default=None, repr=False)
    _agents: dict[tuple[int, float, float], Any] = field(default_factory=dict, repr=False)
    _hybrid: HybridController | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.controller not in SERVE_CONTROLLERS:
            raise ConfigError(f"--controller {self.controller!r}: one of {', '.join(SERVE_CONTROLLERS)}")
        if self.controller == "policy":  # refused now (no trained run), not at the first plug-in
            self._weights = fleet_policy_weights(self.run_dir, self.cfg)
            self._resources = RunResources(self.cfg, self.prices)
        if self.controller == "hybrid":  # likewise: the run's correction network, loaded once
            if self.cfg.fleet.varies:
                raise ConfigError("--controller hybrid: not for a fleet whose EVs differ (fleet.* variation)")
            self._hybrid = load_run_hybrid(self.run_dir, self.cfg, self.prices)

    @property
    def one_policy(self) -> bool:
        """Whether every EV's policy holds the same weights (a global model; not a local-only run's own models),
        so that an hour's actions are one call (:meth:`SACAgent.act_rows`)."""
        return self.controller == "policy" and self.cfg.federation.mode != "local"

    def price_feed(self, path: Path | None) -> PriceFeed:
        """The prices the CSMS controls with: the run's, or the operator's file at ``path`` (any price file the
        run's ``prices.source: caiso`` reads: a series CSV ``time,price_usd_per_mwh``, an OASIS LMP CSV, a CAISO
        workbook), read as the run reads its own and re-read when it changes."""
        if path is None:
            return PriceFeed(self.prices)
        if self.cfg.prices.day_ahead is not None:
            raise ConfigError(f"--prices {path}: the run's state takes day-ahead inputs (prices.day_ahead), which "
                              "have no live file: serve it on its own prices")
        live = self.cfg.prices.model_copy(update={"source": "caiso", "day_ahead": None})

        def load(p: Path) -> Any:
            return load_prices(live.model_copy(update={"path": p}))

        return PriceFeed(load(path), path, load)

    def profile(self, entry: ChargePointEntry, position: int) -> EVProfile:
        """The EV at ``entry``'s charge point (:func:`ev_profile`)."""
        return ev_profile(self.cfg, entry, position)

    def uncontrolled(self, ev: EVProfile) -> tuple[EVChargingEnv, Any]:
        """An environment of the EV's config and the uncontrolled controller: the session's counterfactual (its
        state has no price forecast, which the controller does not read and which costs most of a reset)."""
        cfg = ev.cfg.model_copy(update={"observation": ev.cfg.observation.model_copy(update={"price_forecast_h": 0})})
        return evaluation_env(cfg, self.prices), make_reference_controller("uncontrolled", ev.cfg, self.prices)

    def env_and_controller(self, ev: EVProfile) -> tuple[EVChargingEnv, Any]:
        """A fresh environment of the EV's config and the controller chosen, for one session."""
        env = evaluation_env(ev.cfg, self.prices)
        if self._hybrid is not None:  # the EV's own battery in the LP, the run's correction and forecast
            run = self._hybrid
            return env, HybridController(ev.cfg, run.planner.forecaster, run.values, run.planner.price_mean_usd_per_mwh,
                                         run.planner.price_std_usd_per_mwh)
        if self.controller != "policy":
            return env, make_reference_controller(self.controller, ev.cfg, self.prices)
        return env, PolicyController(self._agent(ev, env))

    def warm_up(self, ev: EVProfile, sessions: int) -> None:
        """Compile the hour's policy call (:meth:`SACAgent.act_rows`) for up to ``sessions`` at once now, at the
        CSMS's start, rather than at the first hours that need each size."""
        if not self.one_policy:
            return
        env, ctrl = self.env_and_controller(ev)
        agent = ctrl.policy_for(ev.user_type)
        size = 1
        while True:
            agent.act_rows(np.zeros((size, agent.obs_dim), np.float32), [agent] * size)
            if size >= sessions:
                break
            size *= 2

    def _agent(self, ev: EVProfile, env: EVChargingEnv) -> Any:
        """The policy's agent for the EV (its action box), built once per EV: acting leaves it unchanged."""
        key = (ev.index, float(ev.cfg.battery.a_min), float(ev.cfg.battery.a_max))
        if key not in self._agents:
            assert self._resources is not None
            agent = self._resources.new_agent(seed=0, index=ev.index, env=env)  # the EV's action box
            agent.set_weights(self._weights(ev.index))
            self._agents[key] = agent
        return self._agents[key]


def ev_profile(cfg: Config, entry: ChargePointEntry, position: int) -> EVProfile:
    """The EV at ``entry``'s charge point: the fleet EV its line names (``ev=I``; default: the line's position),
    else an EV of the line's user type (default: the run's agents in turn) with the line's battery."""
    d = entry.defaults
    try:
        if cfg.fleet.size is not None or cfg.fleet.varies:
            index = int(d.get("ev", position))
            if not 0 <= index < cfg.fleet_size:
                raise ConfigError(f"ev={index}: the run's fleet has EVs 0 .. {cfg.fleet_size - 1}")
            return EVProfile(ev_config(cfg, index), ev_user_type(cfg, index), index, dict(d))
        agents = cfg.federation.agents
        user_type = d.get("user_type", agents[position % len(agents)])
        cfg.users.type_named(user_type)  # known
        index = agents.index(user_type) if user_type in agents else 0
        if "capacity_kwh" not in d and "charger_kw" not in d:
            return EVProfile(cfg, user_type, index, dict(d))
        data = cfg.model_dump()
        cap = float(d.get("capacity_kwh", cfg.battery.capacity_kwh))
        kw = float(d.get("charger_kw", cfg.battery.a_max * cfg.battery.capacity_kwh))
        data["battery"].update(capacity_kwh=cap, a_max=kw / cap, a_min=-kw / cap)
        return EVProfile(Config.model_validate(data), user_type, index, dict(d))
    except (ValueError, KeyError) as exc:
        raise ConfigError(f"charge point {entry.id}: {exc}") from None

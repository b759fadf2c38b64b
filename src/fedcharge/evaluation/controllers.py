"""Controllers that play an evaluation session, one interface for all of them (docs/model.md §8).

A controller plays one session at a time::

    ctrl.begin(session)                   # once, at arrival
    a = ctrl.act(obs, ctx)                # each hour k = 0 .. T-1, ctx = StepContext(session, k, soc)

``obs`` is the environment's observation (what a trained policy sees); ``ctx`` holds the
session, the step index and the SoC at the start of the step. A *causal* controller may
use only what is known at hour t = t_a + k: the session's fixed data (arrival and
departure times, t_x, SoC_d, d_2, arrival SoC — the state carries them), the SoC, and
prices up to and including psi_t (``ctx.known_prices``). Only :class:`OptimalController`
(``causal = False``) looks at the session's future prices.

Controllers:

* :class:`UncontrolledController` — ``uncontrolled``: charge at a_max from arrival until
  SoC_d is reached; the last charging step is partial, ``(SoC_d - SoC)/eta``, so SoC stops
  exactly at SoC_d (no overshoot); nothing is done once SoC >= SoC_d (no discharge).
* :class:`ThresholdController` — ``threshold``: price psi_t at or below the
  ``threshold_low_quantile`` of *training* prices: charge at a_max; at or above the
  ``threshold_high_quantile``: discharge at a_min; else idle. Then a floor keeps the
  target reachable: after the step the SoC must be at least
  ``SoC_d - eta * a_max * (hours left after this step)`` (what full-rate charging can
  still lift to SoC_d by t_d) and, likewise, high enough that full-rate charging can still
  follow the anxiety curve SoC_x(j) at every later anxious hour j; charging is forced (up
  to a_max) to meet the floor. Hence a target that is reachable at arrival
  (SoC_a + eta * a_max * T >= SoC_d) is always met.
* :class:`MPCController` — ``mpc``: each hour, solve the session LP
  (:mod:`fedcharge.planning.lp`) over the remaining hours from the current SoC, with
  psi_t known and the prices of hours t+1 .. t_d-1 forecast, and apply the first action.
  The forecast is the conditional mean of the price model
  (:meth:`fedcharge.prices.model.PriceModel.conditional_mean`) given the prices up to
  psi_t only; the model is fitted on the *training hours* of the run's price series
  (:func:`fit_forecast_model`), so no evaluation price enters its parameters either.
  With ``evaluation.mpc_persistence_weight`` = w > 0 the forecast is blended with persistence:
  (1 - w) * conditional mean + w * the price of the same hour one day earlier (two days
  earlier for hours more than a day ahead), known prices only.
* :class:`StochasticMPCController` — ``smpc`` (on request, not in the default set): scenario
  MPC. Each hour, ``evaluation.smpc_scenarios`` price paths of hours t+1 .. t_d-1 drawn from
  the same training-hours price model given the prices up to psi_t
  (:meth:`~fedcharge.prices.model.PriceModel.sample_paths`), one LP over all of them with a
  shared first action (:meth:`~fedcharge.planning.lp.SessionLP.solve_scenarios`); that
  action is applied. It plans for the spread of the prices, not only their mean.
* :class:`OptimalController` — ``optimal``: the perfect-foresight LP plan of the session
  (an upper bound: no controller can score more on any session).
* :class:`PolicyController` — ``policy``: a trained SAC actor's deterministic (mean)
  action; one policy for all sessions, or one per user type (local-only runs).
* :class:`HybridController` — ``hybrid`` (a run trained with ``hybrid.enabled``): the MPC whose LP also values
  the SoC left after the step by the run's learned correction (:mod:`fedcharge.planning.hybrid`); the same
  forecast as the MPC.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Protocol

import numpy as np

from fedcharge.config import Config
from fedcharge.mdp import ChargingMDP
from fedcharge.planning.forecast import ModelForecaster
from fedcharge.planning.hybrid import HybridPlanner, SoCValueFn
from fedcharge.planning.lp import LPSolution, SessionLP
from fedcharge.session import Session

REFERENCE_CONTROLLERS = ("uncontrolled", "threshold", "mpc", "optimal")
OPTIONAL_CONTROLLERS = ("smpc", "mpc_prices_only")  # on request only (``--controllers``): slower / for comparison
#: ``mpc_prices_only``: the MPC reference with the forecast of the prices alone, where the run's prices
#: carry day-ahead inputs (``prices.day_ahead``): what those inputs are worth to the planner


@dataclass(frozen=True)
class StepContext:
    """What a controller knows at step k of a session (k = 0 at arrival)."""

    session: Session
    k: int
    soc: float

    @property
    def steps_left(self) -> int:
        """Actions still to take, this one included (T - k)."""
        return self.session.duration_h - self.k

    @property
    def price_now(self) -> float:
        """psi_t, $/MWh (known at t: it is in the state)."""
        return float(self.session.session_prices_usd_per_mwh[self.k])

    @property
    def known_prices(self) -> np.ndarray:
        """Every price the session carries up to and including psi_t (history first)."""
        return self.session.prices_usd_per_mwh[: self.session.history_h + self.k + 1]


class Controller(Protocol):
    name: str
    causal: bool

    def begin(self, session: Session) -> None: ...

    def act(self, obs: np.ndarray, ctx: StepContext) -> float: ...


class _Base:
    name = "base"
    causal = True

    def __init__(self, config: Config) -> None:
        self.mdp = mdp = ChargingMDP.from_config(config)
        self.a_min, self.a_max, self.eta = mdp.a_min, mdp.a_max, mdp.efficiency  # the battery's limits

    def begin(self, session: Session) -> None:  # noqa: D401 - default: nothing to prepare
        return None


class UncontrolledController(_Base):
    """Charge at a_max from arrival until SoC_d, stopping exactly at SoC_d."""

    name = "uncontrolled"

    def act(self, obs: np.ndarray, ctx: StepContext) -> float:
        need = ctx.session.soc_departure - ctx.soc
        if need <= 0:
            return 0.0
        return min(self.a_max, need / self.eta)


class ThresholdController(_Base):
    """Price-threshold heuristic with a reachability (and anxiety) floor; see the module docstring."""

    name = "threshold"

    def __init__(self, config: Config, low_usd_per_mwh: float, high_usd_per_mwh: float,
                 respect_anxiety: bool = True) -> None:
        super().__init__(config)
        if low_usd_per_mwh > high_usd_per_mwh:
            raise ValueError(f"threshold low {low_usd_per_mwh} > high {high_usd_per_mwh}")
        self.low, self.high = float(low_usd_per_mwh), float(high_usd_per_mwh)
        self.respect_anxiety = respect_anxiety

    @classmethod
    def from_prices(cls, config: Config, train_prices_usd_per_mwh: np.ndarray, **kw) -> "ThresholdController":
        """Thresholds at the config's quantiles of the training prices."""
        ev = config.evaluation
        p = np.asarray(train_prices_usd_per_mwh, dtype=np.float64)
        lo, hi = np.quantile(p, [ev.threshold_low_quantile, ev.threshold_high_quantile])
        return cls(config, float(lo), float(hi), **kw)

    def floor_after_step(self, ctx: StepContext) -> float:
        """Least SoC allowed at t + 1: every later target must stay reachable at full rate.

        Targets: SoC_d at t_d and (``respect_anxiety``) SoC_x(j) at each anxious hour
        j > t; from SoC at t + 1, full-rate charging adds at most eta * a_max per hour.
        """
        s = ctx.session
        T, k1 = s.duration_h, ctx.k + 1
        floor = s.soc_departure - self.eta * self.a_max * (T - k1)
        if self.respect_anxiety and k1 < T:
            j = np.arange(k1, T)
            inside, socx = s.anxiety_targets(j)
            if inside.any():
                need = socx[inside] - self.eta * self.a_max * (j[inside] - k1)
                floor = max(floor, float(need.max()))
        return floor

    def act(self, obs: np.ndarray, ctx: StepContext) -> float:
        price = ctx.price_now
        if price <= self.low:
            a = self.a_max
        elif price >= self.high:
            a = self.a_min
        else:
            a = 0.0
        a = max(a, (self.floor_after_step(ctx) - ctx.soc) / self.eta)
        return float(min(max(a, self.a_min), self.a_max))


class MPCController(_Base):
    """Receding-horizon LP with a causal price forecast; see the module docstring."""

    name = "mpc"

    def __init__(self, config: Config, forecaster: Callable[[Session, int], np.ndarray]) -> None:
        super().__init__(config)
        self.forecaster = forecaster
        self.lp = SessionLP(config)
        self.solve_time_s = 0.0
        self.solves = 0

    def act(self, obs: np.ndarray, ctx: StepContext) -> float:
        future = self.forecaster(ctx.session, ctx.k)
        prices = np.concatenate([[ctx.price_now], future])
        sol = self.lp.solve(ctx.session, k0=ctx.k, soc=ctx.soc, prices_usd_per_mwh=prices)
        self.solve_time_s += sol.solve_time_s
        self.solves += 1
        return float(sol.actions[0])


class StochasticMPCController(_Base):
    """Scenario (two-stage stochastic) MPC: each hour, S price paths of the rest of the session from
    the price model given the prices so far (:meth:`PriceModel.sample_paths`), one LP over all of
    them with a shared first action (:meth:`SessionLP.solve_scenarios`); that action is played.

    Unlike :class:`MPCController` (one forecast, the mean) it weighs the spread of the prices.
    The paths centre on the MPC's forecast (:class:`ModelForecaster`): the conditional mean, or
    with ``persistence_weight`` w (``evaluation.mpc_persistence_weight``) its blend with
    yesterday's same-hour prices.
    The scenarios of a session are drawn from a generator seeded by ``seed`` and the session,
    so a session's actions do not depend on the order sessions are played in.
    """

    name = "smpc"

    def __init__(self, config: Config, model: Any, num_scenarios: int = 20, seed: int = 0,
                 persistence_weight: float = 0.0) -> None:
        super().__init__(config)
        if num_scenarios < 1:
            raise ValueError(f"num_scenarios must be >= 1, got {num_scenarios}")
        self.model = model
        self.forecaster = ModelForecaster(model, persistence_weight)  # the paths' centre
        self.num_scenarios = int(num_scenarios)
        self.seed = int(seed)
        self.lp = SessionLP(config)
        self._rng = np.random.default_rng(self.seed)
        self.solves = 0
        self.solve_time_s = 0.0

    def begin(self, session: Session) -> None:
        key = [self.seed, session.arrival_h, session.departure_h, int(round(session.soc_arrival * 1e6))]
        self._rng = np.random.default_rng(key)

    def act(self, obs: np.ndarray, ctx: StepContext) -> float:
        s, k = ctx.session, ctx.k
        T, n = s.duration_h, s.history_h
        if not s.start_time:
            raise ValueError("the smpc controller needs sessions with a start_time")
        horizon = T - k - 1
        if horizon == 0:
            paths = np.full((1, 1), ctx.price_now)
        else:
            centre = self.forecaster(s, k)  # psi_{t+1} .. psi_{t_d - 1}, prices up to psi_t only
            idx = self.forecaster._hours(s)
            future = self.model.sample_paths(ctx.known_prices, idx[: n + k + 1], idx[n + k + 1 : n + T],
                                             self.num_scenarios, self._rng, centre=centre)
            paths = np.concatenate([np.full((future.shape[0], 1), ctx.price_now), future], axis=1)
        t0 = time.perf_counter()
        a0, _ = self.lp.solve_scenarios(s, k, ctx.soc, paths)
        self.solve_time_s += time.perf_counter() - t0
        self.solves += 1
        return a0


class OptimalController(_Base):
    """Perfect foresight: the session LP's plan (non-causal upper bound)."""

    name = "optimal"
    causal = False

    def __init__(self, config: Config) -> None:
        super().__init__(config)
        self.lp = SessionLP(config)
        self.plan: LPSolution | None = None
        self.solve_time_s = 0.0
        self.solves = 0

    def begin(self, session: Session) -> None:
        self.plan = self.lp.solve(session)
        self.solve_time_s += self.plan.solve_time_s
        self.solves += 1

    def act(self, obs: np.ndarray, ctx: StepContext) -> float:
        if self.plan is None:
            raise RuntimeError("call begin(session) before act()")
        return float(self.plan.actions[ctx.k])


class PolicyController:
    """A trained actor, deterministic mean action.

    Args:
        policy: an object with ``act(obs, deterministic=True)`` (e.g. SACAgent), or a
            mapping user type -> such an object (one policy per type: local-only runs).
        name: the controller's name in tables (default "policy").
    """

    causal = True

    def __init__(self, policy: Any | Mapping[str, Any], name: str = "policy") -> None:
        self.name = name
        self._policies = policy if isinstance(policy, Mapping) else None
        self._single = None if isinstance(policy, Mapping) else policy
        self._current: Any = self._single

    @property
    def per_type(self) -> bool:
        """Whether each user type has its own policy (local-only runs)."""
        return self._policies is not None

    def policy_for(self, user_type: str) -> Any:
        """The policy that plays ``user_type``'s sessions."""
        if self._policies is None:
            return self._single
        if user_type not in self._policies:
            raise KeyError(f"no policy for user type {user_type!r}; have {sorted(self._policies)}")
        return self._policies[user_type]

    def begin(self, session: Session) -> None:
        self._current = self.policy_for(session.user_type)

    def act(self, obs: np.ndarray, ctx: StepContext) -> float:
        a = np.asarray(self._current.act(obs, deterministic=True), dtype=np.float64)
        return float(a.reshape(-1)[0])


class HybridController(_Base):
    """``hybrid``: the MPC with a run's learned value of the SoC after the step (:mod:`fedcharge.planning.hybrid`).

    Args:
        config: the run's config; ``forecaster``: the MPC's (:class:`ModelForecaster`).
        soc_value: the trained correction network (a trained agent's ``soc_value``), or a mapping user type ->
            one (local-only runs: each type's own); kept as ``values``.
        price_mean_usd_per_mwh, price_std_usd_per_mwh: the features' price scaling (the run's envs').
    """

    name = "hybrid"

    def __init__(self, config: Config, forecaster: Callable[[Session, int], np.ndarray],
                 soc_value: SoCValueFn | Mapping[str, SoCValueFn], price_mean_usd_per_mwh: float,
                 price_std_usd_per_mwh: float) -> None:
        super().__init__(config)
        self.values = soc_value
        first = next(iter(soc_value.values())) if isinstance(soc_value, Mapping) else soc_value
        self.planner = HybridPlanner(config, forecaster, price_mean_usd_per_mwh, price_std_usd_per_mwh, first)

    @property
    def solves(self) -> int:
        """LPs solved so far (two a step where a later step follows)."""
        return self.planner.solves

    @property
    def solve_time_s(self) -> float:
        """Wall time in HiGHS so far."""
        return self.planner.solve_time_s

    def begin(self, session: Session) -> None:
        if isinstance(self.values, Mapping):
            if session.user_type not in self.values:
                raise KeyError(f"no hybrid for user type {session.user_type!r}; have {sorted(self.values)}")
            self.planner.soc_value = self.values[session.user_type]

    def act(self, obs: np.ndarray, ctx: StepContext) -> float:
        return self.planner.act(ctx.session, ctx.k, ctx.soc)


def make_reference_controller(name: str, config: Config, prices=None, forecast_model: Any = None):
    """One of :data:`REFERENCE_CONTROLLERS` or :data:`OPTIONAL_CONTROLLERS`. ``prices`` (PriceData)
    is needed by ``threshold`` (training quantiles), ``mpc`` and ``smpc`` (the price model fitted
    on the training hours, unless ``forecast_model`` is given)."""
    if name == "uncontrolled":
        return UncontrolledController(config)
    if name == "optimal":
        return OptimalController(config)
    if name == "threshold":
        if prices is None:
            raise ValueError("the threshold controller needs the price data (training quantiles)")
        return ThresholdController.from_prices(config, prices.prices_usd_per_mwh[prices.is_train])
    if name == "mpc_prices_only":
        if prices is None:
            raise ValueError("the mpc_prices_only controller needs the price data (forecast model)")
        plain = prices.prices_only().training_model()
        ctrl = MPCController(config, ModelForecaster(plain,
                                                     persistence_weight=config.evaluation.mpc_persistence_weight))
        ctrl.name = name
        return ctrl
    if name in ("mpc", "smpc"):
        if forecast_model is None:
            if prices is None:
                raise ValueError(f"the {name} controller needs the price data (forecast model)")
            forecast_model = prices.training_model()
        ev = config.evaluation
        if name == "mpc":
            return MPCController(config, ModelForecaster(forecast_model, persistence_weight=ev.mpc_persistence_weight))
        return StochasticMPCController(config, forecast_model, ev.smpc_scenarios, seed=ev.seed,
                                       persistence_weight=ev.mpc_persistence_weight)
    raise ValueError(
        f"unknown controller {name!r}; known: {', '.join(REFERENCE_CONTROLLERS + OPTIONAL_CONTROLLERS)}, policy"
    )

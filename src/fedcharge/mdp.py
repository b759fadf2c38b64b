"""The EV charging MDP in one place: battery step, reward parts, anxiety curve, observation layout.

Every form of the model takes its arithmetic from here (docs/model.md §2, §4):

* :class:`~fedcharge.env.EVChargingEnv` steps one EV with python floats,
* numpy arrays step many EVs at once (the same formulas; ``tests/test_mdp.py`` checks them against the
  float form),
* the session LP (:mod:`fedcharge.planning.lp`) takes its objective coefficients and replays
  its plans with it, the controllers their battery limits,
* the post-decision critic (:mod:`fedcharge.learner.post_decision`) computes the step's reward
  with jax arrays, inside the compiled update.

Each formula is written once; :func:`clip`, :func:`relu` and :func:`absolute` take a python float
or an array of any array-API namespace (numpy, ``jax.numpy``: ``x.__array_namespace__()``), so the
four forms give the same numbers in the same floating-point order. One step
of an EV at hour t, with a_t the requested action (fraction of capacity)::

    a_t       <- project(a_t, SoC_t): onto [a_min, a_max], then onto what the battery can take
    r_price    = -sigma_p * (psi_t * price_scale) * a_t      psi_t in $/MWh, psi_t * price_scale in ¢/kWh
    r_anxiety  = -sigma_x * max(SoC_x(t) - SoC_t, 0)         from the anxious time t_x on, else 0
    SoC_{t+1}  = clip(SoC_t + eta * a_t, 0, 1)                (physical round trip: eta * a_t charging,
                                                             a_t / eta_d discharging)
    r_depart   = -sigma_d * max(SoC_d - SoC_{t_d}, 0)        on the step that ends at departure, else 0
    r_wear     = -sigma_p * (w * price_scale) * |a_t|        w: wear, $/MWh moved (0: the paper's, no wear)
    r_t        = r_price + r_anxiety + r_depart + r_wear

This module imports only numpy and the config (a jax array brings its own namespace).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from fedcharge.config import Config

#: a python float, a numpy array or a jax array: every formula below takes any of them
X = Any


# --------------------------------------------------------------------------- elementwise ops
def _xp(x: X) -> Any:
    """The array namespace of ``x`` (numpy for a numpy array or scalar, ``jax.numpy`` for a jax
    array): the array API standard's ``x.__array_namespace__()``."""
    return x.__array_namespace__()


def clip(x: X, low: Any, high: Any) -> X:
    """min(max(x, low), high) for a float or an array (bounds scalars or alike)."""
    if isinstance(x, float):
        return min(max(x, low), high)
    xp = _xp(x)
    return xp.minimum(xp.maximum(x, low), high)


def absolute(x: X) -> X:
    """|x| for a float or an array."""
    if isinstance(x, float):
        return abs(x)
    return _xp(x).abs(x)


def relu(x: X) -> X:
    """max(x, 0) for a float or an array."""
    if isinstance(x, float):
        return max(x, 0.0)
    return _xp(x).maximum(x, 0.0)


# --------------------------------------------------------------------------- anxiety curve
def anxiety_rate_scale(soc_departure: Any, d2: Any, duration_h: Any) -> tuple[Any, Any]:
    """(rate, scale) = (-d_2 / T, d_1 / expm1(-d_2)) of a session (floats) or of many (arrays):
    SoC_x at step k is ``scale * expm1(rate * k)`` (:func:`anxiety_soc`), d_1 = SoC_d, T = t_d - t_a."""
    expm1 = np.expm1 if isinstance(d2, np.ndarray) else math.expm1
    return -d2 / duration_h, soc_departure / expm1(-d2)


def anxiety_soc(k: Any, rate: Any, scale: Any) -> Any:
    """SoC_x(t_a + k) = d_1 (exp(-d_2 k / T) - 1) / (exp(-d_2) - 1) (paper eq. 3), in the factored
    form ``scale * expm1(rate * k)`` of :func:`anxiety_rate_scale`. 0 at k = 0, d_1 at k = T.
    ``k`` an int (float result) or arrays (elementwise). The anxious time is not applied here."""
    if isinstance(k, (int, np.integer)) and not isinstance(rate, np.ndarray):
        return scale * math.expm1(rate * k)
    return np.expm1(np.multiply(rate, k)) * scale


def cost_usd(price_usd_per_mwh: X, energy_kwh: Any) -> X:
    """What an hour's energy costs (USD; < 0: earned by discharging): psi_t * E / 1000."""
    return price_usd_per_mwh * energy_kwh / 1000.0


def _gate(mask: Any, x: Any) -> Any:
    """x where ``mask`` else 0: a python conditional for a bool, ``where`` of the mask's array
    namespace for an array mask (boolean, or 0/1)."""
    if isinstance(mask, (bool, np.bool_)):
        return x if mask else 0.0
    return _xp(mask).where(mask, x, 0.0)


# --------------------------------------------------------------------------- the step
class RewardParts(NamedTuple):
    """The reward of one step in its parts (floats, or arrays / tensors of one value per EV).

    A new reward term is a field here and its formula in :meth:`ChargingMDP.step`: every form of
    the model (both envs, the post-decision critic, the LP's replay, the recorded metrics) picks it up.
    """

    price: Any
    anxiety: Any
    departure: Any
    degradation: Any

    @property
    def total(self) -> Any:
        """r_t, the sum of the parts."""
        total = self[0]
        for part in self[1:]:
            total = total + part
        return total

    def named(self) -> dict[str, Any]:
        """The parts under their metric names (:data:`REWARD_PARTS`): ``{"reward_price": ..., ...}``."""
        return {f"reward_{k}": v for k, v in zip(self._fields, self)}


#: metric names of the reward's parts, as in the env's ``info`` and the run's metrics
REWARD_PARTS: tuple[str, ...] = tuple(f"reward_{k}" for k in RewardParts._fields)


class Step(NamedTuple):
    """One step of the MDP: the applied action, SoC_{t+1} and the reward's parts."""

    action: Any
    soc_next: Any
    reward: RewardParts


@dataclass(frozen=True)
class ChargingMDP:
    """Battery and reward of one EV (docs/model.md §2, §4), built once from the config.

    Attributes:
        a_min, a_max: largest discharge (< 0) / charge (> 0) per hour, fraction of capacity.
        efficiency: eta in SoC' = SoC + eta * a.
        capacity_kwh: battery capacity (reporting: energy in kWh = a * capacity_kwh).
        sigma_p, sigma_x, sigma_d: sensitivities to price, range anxiety and unmet SoC at departure.
        price_scale: $/MWh -> the reward's price unit (0.1: ¢/kWh).
        discharge_efficiency: eta_d of a physical round trip (SoC' = SoC + a / eta_d when discharging);
            None: the paper's eta both ways.
        degradation_usd_per_mwh: battery wear per MWh moved either way ($/MWh; 0: none).
    """

    a_min: float
    a_max: float
    efficiency: float
    capacity_kwh: float
    sigma_p: float
    sigma_x: float
    sigma_d: float
    price_scale: float
    discharge_efficiency: float | None = None
    degradation_usd_per_mwh: float = 0.0

    @classmethod
    def from_config(cls, cfg: Config) -> "ChargingMDP":
        """The MDP of ``cfg.battery`` and ``cfg.reward``."""
        b, r = cfg.battery, cfg.reward
        return cls(
            a_min=float(b.a_min), a_max=float(b.a_max), efficiency=float(b.efficiency),
            capacity_kwh=float(b.capacity_kwh), sigma_p=float(r.sigma_p), sigma_x=float(r.sigma_x),
            sigma_d=float(r.sigma_d), price_scale=float(r.price_scale),
            discharge_efficiency=None if b.discharge_efficiency is None else float(b.discharge_efficiency),
            degradation_usd_per_mwh=float(r.degradation_usd_per_mwh),
        )

    # ------------------------------------------------------------------ battery
    @property
    def physical(self) -> bool:
        """Whether charging and discharging have their own efficiency (a cycle loses energy)."""
        return self.discharge_efficiency is not None

    @property
    def inverse_efficiency(self) -> float:
        """1 / eta."""
        return 1.0 / self.efficiency

    @property
    def soc_per_discharge(self) -> float:
        """SoC lost per unit of discharge |a|: 1 / eta_d with a physical round trip, else eta (the
        discharging side of :meth:`next_soc`, as a linear coefficient: the LP's dynamics)."""
        return 1.0 / self.discharge_efficiency if self.discharge_efficiency is not None else self.efficiency

    def battery_bounds(self, soc: X) -> tuple[X, X]:
        """(least, largest) action the battery can take at SoC ``soc``: SoC' stays in [0, 1]."""
        inv = self.inverse_efficiency
        if self.discharge_efficiency is not None:  # discharging a lowers SoC by |a| / eta_d
            return -soc * self.discharge_efficiency, (1.0 - soc) * inv
        return -soc * inv, (1.0 - soc) * inv

    def project(self, action: X, soc: Any, bounds: tuple[Any, Any] | None = None) -> X:
        """The applied action: ``action`` onto [a_min, a_max], then onto what the battery can take
        (:meth:`battery_bounds` of ``soc``, or the precomputed ``bounds``)."""
        low, high = self.battery_bounds(soc) if bounds is None else bounds
        return clip(clip(action, self.a_min, self.a_max), low, high)

    def next_soc(self, soc: Any, action: X) -> X:
        """SoC_{t+1} = clip(SoC_t + eta * a_t, 0, 1) for an applied (projected) action (physical round
        trip: SoC_t + eta * max(a_t, 0) - max(-a_t, 0) / eta_d)."""
        if self.discharge_efficiency is not None:  # times 1 / eta_d, the LP's coefficient (a division by a
            # constant is a multiplication by its reciprocal in XLA: so every form rounds alike)
            return clip(soc + relu(action) * self.efficiency - relu(-action) * self.soc_per_discharge, 0.0, 1.0)
        return clip(action * self.efficiency + soc, 0.0, 1.0)

    def full_power_hours(self, soc: X, soc_departure: Any) -> X:
        """Hours of charging at a_max still needed to bring SoC_t up to SoC_d: max(SoC_d - SoC_t, 0) /
        (eta * a_max) (0 once there). Against the hours until departure it is the session's slack (its
        laxity) in the EV's own terms, whatever its battery and charger."""
        return relu(soc_departure - soc) * (1.0 / (self.efficiency * self.a_max))

    def energy_kwh(self, action: X) -> X:
        """Energy into the battery in one hour (kWh; < 0: discharged) of an applied action."""
        return action * self.capacity_kwh

    # ------------------------------------------------------------------ reward
    def price_coefficient(self, price_usd_per_mwh: X) -> X:
        """-sigma_p * psi_t * price_scale: the price part of the reward per unit of action
        (the price reward is linear in the action; the LP minimises minus this)."""
        return -self.sigma_p * (price_usd_per_mwh * self.price_scale)

    def reward_price(self, price_usd_per_mwh: Any, action: X) -> X:
        """r_price = -sigma_p * (psi_t * price_scale) * a_t."""
        return self.price_coefficient(price_usd_per_mwh) * action

    def reward_anxiety(self, soc_anxiety: Any, soc: Any, inside: Any = None) -> Any:
        """r_anxiety = -sigma_x * max(SoC_x(t) - SoC_t, 0) where ``inside`` (t >= t_x), else 0.

        ``inside`` None: no gate (the caller's SoC_x is already 0 before t_x, as in the state)."""
        penalty = -self.sigma_x * relu(soc_anxiety - soc)
        return penalty if inside is None else _gate(inside, penalty)

    def reward_departure(self, soc_departure: Any, soc_final: Any) -> Any:
        """r_depart = -sigma_d * max(SoC_d - SoC_{t_d}, 0) (only the step that ends at t_d has it)."""
        return -self.sigma_d * relu(soc_departure - soc_final)

    @property
    def wear_coefficient(self) -> float:
        """-sigma_p * (w * price_scale) <= 0: the wear part of the reward per unit of |a| (priced like energy)."""
        return -self.sigma_p * (self.degradation_usd_per_mwh * self.price_scale)

    def reward_degradation(self, action: X) -> X:
        """r_wear = -sigma_p * (w * price_scale) * |a_t| (-0.0 without wear: the total is unchanged)."""
        return self.wear_coefficient * absolute(action)

    # ------------------------------------------------------------------ the whole step
    def step(self, action: X, soc: X, price_usd_per_mwh: X, soc_anxiety: X, soc_departure: X, *,
             inside: Any = None, last: Any = False, bounds: tuple[Any, Any] | None = None) -> Step:
        """One step at hour t, in the order of the MDP's equations.

        Args:
            action: a_t as requested (projected here).
            soc: SoC_t; price_usd_per_mwh: psi_t; soc_anxiety: SoC_x(t); soc_departure: SoC_d.
            inside: t >= t_x (None: no gate, SoC_x is already 0 before t_x).
            last: the step ends at departure (t + 1 = t_d): the departure part applies.
            bounds: :meth:`battery_bounds` of ``soc`` if already computed.
        """
        a = self.project(action, soc, bounds)
        soc_next = self.next_soc(soc, a)
        reward = RewardParts(
            price=self.reward_price(price_usd_per_mwh, a),
            anxiety=self.reward_anxiety(soc_anxiety, soc, inside),
            departure=_gate(last, self.reward_departure(soc_departure, soc_next)),
            degradation=self.reward_degradation(a),
        )
        return Step(a, soc_next, reward)


# --------------------------------------------------------------------------- observation
@dataclass(frozen=True)
class ObservationLayout:
    """Where each feature sits in the observation vector (float32, docs/model.md §4).

    ``[0 .. n]`` prices psi_{t-n} .. psi_t normalised (p - mean) / std; then hours until
    departure / 24, hours until the anxious time / 24 (0 once inside it), SoC_t, SoC_x(t) (0 before
    t_x), SoC_d; then sin, cos of the local hour of day (``hour_of_day``); then K price-forecast
    values (``forecast_h = K``); then a_max (``charge_rate``); then the hours of full-power charging
    still needed to reach SoC_d / time_scale_h (``full_power_hours``).
    """

    history_h: int  # n: the state holds psi_{t-n} .. psi_t
    hour_of_day: bool = False
    forecast_h: int = 0
    charge_rate: bool = False  # a_max, after the forecast
    full_power_hours: bool = False  # hours at a_max still needed to reach SoC_d, after a_max
    time_scale_h: float = 24.0  # hours are observed as h / time_scale_h

    #: offsets from psi_t (index n) of the features after the price window
    HOURS_LEFT = 1
    HOURS_TO_ANXIOUS = 2
    SOC = 3
    SOC_ANXIETY = 4
    SOC_DEPARTURE = 5
    HOUR_SIN = 6
    HOUR_COS = 7

    @classmethod
    def from_config(cls, cfg: Config) -> "ObservationLayout":
        """The layout of the state ``cfg`` configures (window ``cfg.state_history_h``)."""
        o = cfg.observation
        return cls(history_h=int(cfg.state_history_h), hour_of_day=bool(o.hour_of_day),
                   forecast_h=int(o.price_forecast_h), charge_rate=bool(o.charge_rate),
                   full_power_hours=bool(o.full_power_hours))

    @property
    def price_now(self) -> int:
        """Index of psi_t."""
        return self.history_h

    @property
    def hours_left(self) -> int:
        """Index of (t_d - t) / time_scale_h."""
        return self.history_h + self.HOURS_LEFT

    @property
    def hours_to_anxious(self) -> int:
        """Index of max(t_x - t, 0) / time_scale_h."""
        return self.history_h + self.HOURS_TO_ANXIOUS

    @property
    def soc(self) -> int:
        """Index of SoC_t."""
        return self.history_h + self.SOC

    @property
    def soc_anxiety(self) -> int:
        """Index of SoC_x(t) (0 before t_x)."""
        return self.history_h + self.SOC_ANXIETY

    @property
    def soc_departure(self) -> int:
        """Index of SoC_d."""
        return self.history_h + self.SOC_DEPARTURE

    @property
    def forecast_start(self) -> int:
        """Index of the first forecast value (= the dimension without a forecast)."""
        return self.history_h + (self.HOUR_COS + 1 if self.hour_of_day else self.HOUR_SIN)

    @property
    def forecast_end(self) -> int:
        """Index after the last forecast value."""
        return self.forecast_start + self.forecast_h

    @property
    def charge_rate_index(self) -> int:
        """Index of a_max (``charge_rate``)."""
        return self.forecast_end

    @property
    def full_power_hours_index(self) -> int:
        """Index of the hours at full power still needed to reach SoC_d (``full_power_hours``)."""
        return self.forecast_end + int(self.charge_rate)

    @property
    def dim(self) -> int:
        """Length of the observation vector."""
        return self.forecast_end + int(self.charge_rate) + int(self.full_power_hours)

    def soc_columns(self, mdp: ChargingMDP, soc: X, soc_departure: Any) -> dict[int, X]:
        """The observed features that are functions of SoC_t, by index: SoC_t itself and, with
        ``full_power_hours``, the hours at full power it leaves to reach SoC_d. The env writes them;
        the post-decision critic rewrites them from SoC_{t+1}."""
        cols = {self.soc: soc}
        if self.full_power_hours:
            cols[self.full_power_hours_index] = self.hours_feature(mdp.full_power_hours(soc, soc_departure))
        return cols

    def hours_feature(self, hours: X) -> X:
        """An hour count as observed: hours / time_scale_h."""
        return hours / self.time_scale_h

"""A fleet of EVs: N federated clients, each a user type with its own habits and battery (docs/model.md §3).

EV i has the user type ``federation.agents[i % len(agents)]`` and a personal variation drawn from
``numpy.random.default_rng([fleet.seed, i])``, always in the same order, so an EV is the same in every
process and every run with the same seed:

* a shift of its user type's arrival means and one of its departure means (hours, the same at every
  place: a user who is late is late everywhere), each ~ N(0, std²);
* a shift of its SoC_d range (both ends, kept in [0, 1]) ~ N(0, std²);
* its battery capacity ~ U[``fleet.capacity_kwh``] and charger power ~ U[``fleet.charger_kw``]:
  a_max = charger kW / capacity kWh per hour, a_min = a_max · battery.a_min / battery.a_max.

Each EV is a :class:`~fedcharge.config.Config` of its own (:func:`ev_config`): its user type's entry and
the battery section replaced. Everything built from a config (the env, the MDP, the LP, the
post-decision critic, the agent's action box) is therefore the EV's own, and no arithmetic of the model
is written here. Without variation :func:`ev_config` returns the run's config itself: the paper's set-up
is unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fedcharge.config import Config


@dataclass(frozen=True)
class EV:
    """One EV of the fleet: its user type and how it differs from it."""

    index: int
    user_type: str
    arrival_shift_h: float = 0.0
    departure_shift_h: float = 0.0
    soc_departure_shift: float = 0.0
    capacity_kwh: float | None = None  # None: battery.capacity_kwh
    charger_kw: float | None = None  # None: battery.a_max * capacity

    def as_dict(self) -> dict[str, object]:
        """The EV as a plain dict (run.json, evaluation tables)."""
        return {"ev": self.index, "user_type": self.user_type, "arrival_shift_h": self.arrival_shift_h,
                "departure_shift_h": self.departure_shift_h, "soc_departure_shift": self.soc_departure_shift,
                "capacity_kwh": self.capacity_kwh, "charger_kw": self.charger_kw}


def ev_user_type(cfg: Config, index: int) -> str:
    """User type of EV ``index``: ``federation.agents[index % len(agents)]``."""
    n = cfg.fleet_size
    if not 0 <= index < n:
        raise ValueError(f"EV index {index} out of range: the fleet has {n} EVs")
    agents = cfg.federation.agents
    return agents[index % len(agents)]


def draw_ev(cfg: Config, index: int) -> EV:
    """EV ``index`` of the fleet (its personal variation drawn from ``[fleet.seed, index]``)."""
    user_type = ev_user_type(cfg, index)
    f = cfg.fleet
    if not f.varies:
        return EV(index, user_type)
    rng = np.random.default_rng([int(f.seed), int(index)])
    z = rng.standard_normal(3)  # always drawn, in this order: an EV does not change when a std is 0
    u = rng.random(2)
    capacity = (None if f.capacity_kwh is None
                else float(f.capacity_kwh[0] + u[0] * (f.capacity_kwh[1] - f.capacity_kwh[0])))
    charger = None if f.charger_kw is None else float(f.charger_kw[0] + u[1] * (f.charger_kw[1] - f.charger_kw[0]))
    return EV(index, user_type, arrival_shift_h=float(z[0] * f.arrival_shift_std_h),
              departure_shift_h=float(z[1] * f.departure_shift_std_h),
              soc_departure_shift=float(z[2] * f.soc_departure_shift_std), capacity_kwh=capacity, charger_kw=charger)


def fleet(cfg: Config) -> list[EV]:
    """Every EV of the fleet, in index order."""
    return [draw_ev(cfg, i) for i in range(cfg.fleet_size)]


def _clip(x: float, lo: float, hi: float) -> float:
    return float(min(max(x, lo), hi))


def ev_config(cfg: Config, index: int) -> Config:
    """The config EV ``index`` is simulated, planned and trained with: ``cfg`` with its user type's
    arrival / departure means and SoC_d range shifted and its battery; ``cfg`` itself without variation."""
    if not cfg.fleet.varies:
        ev_user_type(cfg, index)  # the range check
        return cfg
    ev = draw_ev(cfg, index)
    data = cfg.model_dump()
    for t in data["users"]["types"]:
        if t["name"] != ev.user_type:
            continue
        for place in ("home", "office", "public"):
            p = t[place]
            p["arrival_mean_h"] = _clip(p["arrival_mean_h"] + ev.arrival_shift_h, 0.0, 47.99)
            p["departure_mean_h"] = _clip(p["departure_mean_h"] + ev.departure_shift_h, 0.0, 47.99)
        lo, hi = t["soc_departure"]
        t["soc_departure"] = (_clip(lo + ev.soc_departure_shift, 0.0, 1.0),
                              _clip(hi + ev.soc_departure_shift, 0.0, 1.0))
    battery = data["battery"]
    capacity = ev.capacity_kwh if ev.capacity_kwh is not None else battery["capacity_kwh"]
    if ev.charger_kw is not None:
        a_max = ev.charger_kw / capacity
        battery["a_min"] = a_max * battery["a_min"] / battery["a_max"]
        battery["a_max"] = a_max
    battery["capacity_kwh"] = capacity
    return Config.model_validate(data)

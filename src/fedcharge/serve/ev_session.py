"""One plugged-in EV as the CSMS sees it: its charger's messages turned into the MDP's session and state.

A transaction starts (TransactionEvent Started) with the plug-in time and, where the charger sends it, the
battery's SoC (measurand ``SoC``); NotifyEVChargingNeeds adds the departure time and the energy wanted (and in
OCPP 2.1 the EV's V2X limits). What a charger does not send comes from its line in the charge-point file, else
from the EV's user type (:meth:`ServedSession.fill_defaults`, which records which values are defaults). Once the
SoC and the departure are known the session is a :class:`~fedcharge.session.Session` on the hours of the
price series, played through :class:`~fedcharge.env.EVChargingEnv` exactly as ``simulate-week`` plays it: the
state, the projection of the action onto the battery's limits, the cost and the reward are the environment's.
A measured SoC replaces the model's at the start of the hour it was read in, where it differs from it by more
than the readings' rounding (:meth:`ServedSession.measure`).
"""

from __future__ import annotations

import dataclasses
import datetime
import math
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from fedcharge.config import Config
from fedcharge.env.ev_env import EVChargingEnv
from fedcharge.evaluation.controllers import StepContext
from fedcharge.mdp import ChargingMDP
from fedcharge.session import Session

if TYPE_CHECKING:
    from fedcharge.serve.price_feed import PriceFeed

#: the OCPP ``customData`` vendor id under which fedcharge's charge-point simulator sends what no OCPP message
#: carries: the SoC beyond a percent's digits (``chargeFraction``), the user's SoC_d (``departureFraction``), the
#: anxious time (``anxiousTime``) and the anxiety curve's d_2 (``d2``). (Keys without "soc": the ``ocpp`` package
#: turns ``soc`` into ``SoC`` in camelCase and back into ``so_c``.)
VENDOR_ID = "org.fedcharge"


#: a SoC reading this close to the model's (fraction of capacity) is the model's: what a charger sends is rounded
#: (a percent with a few decimals), and the state must not move by its rounding
SOC_RESOLUTION = 1e-6


class SessionInputError(ValueError):
    """A charger's value the session cannot use (a SoC of 140 %, a departure before the plug-in ...): one line."""


def parse_time(timestamp: str | datetime.datetime | pd.Timestamp) -> pd.Timestamp:
    """An OCPP time (ISO 8601, with its zone); :class:`SessionInputError` for one that is not, or has no zone."""
    try:
        t = pd.Timestamp(timestamp)
    except (TypeError, ValueError):
        raise SessionInputError(f"timestamp {timestamp!r} is not an ISO 8601 time") from None
    if t.tzinfo is None:
        raise SessionInputError(f"timestamp {timestamp!r} has no time zone (OCPP times are UTC: ...Z)")
    return t


def hour_index(index: pd.DatetimeIndex, timestamp: str | datetime.datetime) -> int:
    """The position in the price series ``index`` of the hour ``timestamp`` (an OCPP ISO 8601 time) falls in."""
    t = parse_time(timestamp).tz_convert(index.tz).floor("h")
    i = int(index.get_indexer([t])[0])
    if i < 0:
        raise SessionInputError(f"timestamp {timestamp} is outside the price series ({index[0]} .. {index[-1]})")
    return i


def soc_fraction(percent: Any) -> float:
    """An OCPP SoC reading (percent) as a fraction of capacity; :class:`SessionInputError` outside 0..100 %."""
    try:
        v = float(percent)
    except (TypeError, ValueError):
        raise SessionInputError(f"SoC {percent!r} is not a number") from None
    if not (math.isfinite(v) and 0.0 <= v <= 100.0):
        raise SessionInputError(f"SoC {v:g} % is outside 0 .. 100 %")
    return v / 100.0


@dataclass
class EVProfile:
    """What the CSMS holds about the EV that charges at a charge point: the config it is planned with (its
    battery and user type; a fleet EV's own config), its user type's name and its index (the fleet EV, or the
    agent whose policy drives it)."""

    cfg: Config
    user_type: str
    index: int = 0
    defaults: dict[str, str] = field(default_factory=dict)

    @property
    def capacity_kwh(self) -> float:
        return float(self.cfg.battery.capacity_kwh)


@dataclass
class ServedSession:
    """One transaction: what its charger said, the session and environment built from it, and its steps."""

    transaction_id: str
    cp_id: str
    ev: EVProfile
    arrival_h: int
    evse_id: int = 1  # the EVSE of the charge point it is plugged in at
    soc: float | None = None  # the latest measured SoC (fraction)
    soc_hour: int | None = None  # the hour it was measured in
    departure_h: int | None = None
    soc_departure: float | None = None
    anxious_h: int | None = None
    d2: float | None = None
    defaults_used: list[str] = field(default_factory=list)
    flags: list[str] = field(default_factory=list)
    env: EVChargingEnv | None = None
    session: Session | None = None
    controller: Any = None
    obs: np.ndarray | None = None
    k: int = 0  # hours stepped: the next step is hour arrival_h + k
    setpoint_kw: float = 0.0
    cost_usd: float = 0.0  # the session's bill so far
    shadow: tuple[EVChargingEnv, Any] | None = None  # uncontrolled charging of the same session, for comparison
    uncontrolled_cost_usd: float = 0.0  # what it would have cost so far
    last: dict[str, Any] = field(default_factory=dict)  # the last step's info (the environment's)
    ended: bool = False
    heard_h: int = -1  # the newest hour a message of the session's charger named
    heard_at: float = 0.0  # when (time.perf_counter) the first message naming that hour came
    opened_at: float = field(default_factory=time.monotonic)  # when the transaction started, or was resumed

    def heard(self, hour: int, latest: bool = False) -> None:
        """A message of the session's charger that names ``hour`` (a reading, the plug-in, its charging needs);
        ``latest``: the hour's step waits for this one (the plug-in's charging needs), so it counts from now."""
        if hour > self.heard_h or (latest and hour == self.heard_h):
            self.heard_h, self.heard_at = hour, time.perf_counter()

    # ------------------------------------------------------------------ inputs
    def measure(self, soc: float, hour: int) -> None:
        """A SoC read in ``hour``: the state of that hour's step where it is not taken yet; else a check that the
        charger followed its profile (a flag where it differs from the model's SoC by more than 0.02)."""
        if self.soc_hour is not None and hour < self.soc_hour:
            return  # an older reading than the one held
        self.soc, self.soc_hour = soc, hour
        if self.env is None or self.ended:
            return
        if hour == self.arrival_h + self.k:  # the step of this hour is still to come: it starts from the reading
            if abs(soc - self.env.soc) > SOC_RESOLUTION:  # within it, the model's SoC is the reading's
                self.obs = self.env.set_soc(soc)
        elif hour == self.arrival_h + self.k - 1 and self.last:
            # read during the hour just stepped: between the SoC it started from and the one the profile leads to
            lo, hi = sorted((float(self.last["soc_before"]), float(self.last["soc"])))
            if not lo - 0.02 <= soc <= hi + 0.02:
                self.flag(f"hour {hour}: SoC {100 * soc:.1f} % is off the profile's path "
                          f"({100 * lo:.1f} .. {100 * hi:.1f} %)")

    def needs(self, departure_h: int | None = None, soc_departure: float | None = None,
              anxious_h: int | None = None, d2: float | None = None) -> None:
        """What NotifyEVChargingNeeds says (None: not said); a departure not after the plug-in is refused."""
        if departure_h is not None:
            if departure_h <= self.arrival_h:
                raise SessionInputError(f"departure hour {departure_h} is not after the plug-in hour "
                                        f"{self.arrival_h}")
            if self.env is not None and departure_h != self.departure_h:
                raise SessionInputError("the departure changed after control started (the session keeps "
                                        f"hour {self.departure_h})")
            self.departure_h = departure_h
        if soc_departure is not None:
            if not 0.0 <= soc_departure <= 1.0:
                raise SessionInputError(f"SoC at departure {100 * soc_departure:g} % is outside 0 .. 100 %")
            self.soc_departure = soc_departure
        if anxious_h is not None:
            self.anxious_h = anxious_h
        if d2 is not None:
            self.d2 = d2

    def fill_defaults(self, feed: PriceFeed) -> None:
        """The values the charger did not send: the charge point's line in the charge-point file, else the EV's
        user type (SoC_d: the middle of its range; the anxious time: the middle of its anxious durations before
        departure; d_2: the fleet's mean). Each default used is named in :attr:`defaults_used`."""
        line, cfg = self.ev.defaults, self.ev.cfg
        ut = cfg.users.type_named(self.ev.user_type)
        if self.soc is None and "soc" in line:
            self.soc, self.soc_hour = float(line["soc"]), self.arrival_h
            self.defaults_used.append(f"soc={line['soc']} (the charge-point file)")
        if self.departure_h is None and "departure" in line:
            hh, mm = (int(x) for x in line["departure"].split(":"))
            t = feed.time(self.arrival_h).replace(hour=hh, minute=mm)
            while feed.hour(t) <= self.arrival_h:
                t += pd.Timedelta(days=1)
            self.departure_h = feed.hour(t)
            self.defaults_used.append(f"departure={line['departure']} (the charge-point file)")
        if self.soc_departure is None:
            if "soc_departure" in line:
                self.soc_departure = float(line["soc_departure"])
                self.defaults_used.append(f"soc_departure={line['soc_departure']} (the charge-point file)")
            else:
                self.soc_departure = float(np.mean(ut.soc_departure))
                self.defaults_used.append(f"soc_departure={self.soc_departure:.3g} (user type {ut.name})")
        if self.anxious_h is None and self.departure_h is not None:
            anx = int(math.floor(float(np.mean(ut.anxious_duration_h)) + 0.5))
            self.anxious_h = max(self.departure_h - anx, self.arrival_h)
            self.defaults_used.append(f"anxious time {anx} h before departure (user type {ut.name})")
        if self.d2 is None:
            self.d2 = float(cfg.users.d2_mean)
            self.defaults_used.append(f"d2={self.d2:g} (users.d2_mean)")

    @property
    def ready(self) -> bool:
        """Whether the charger said all the session needs to be controlled: its SoC and its departure."""
        return self.soc is not None and self.departure_h is not None

    @property
    def can_start(self) -> bool:
        """Whether the SoC and the departure are known, said by the charger or given by its line's defaults."""
        line = self.ev.defaults
        return (self.soc is not None or "soc" in line) and (self.departure_h is not None or "departure" in line)

    def flag(self, why: str) -> None:
        self.flags.append(why)

    # ------------------------------------------------------------------ control
    def start(self, env: EVChargingEnv, controller: Any, feed: PriceFeed,
              shadow: tuple[EVChargingEnv, Any] | None = None) -> None:
        """Build the session (the feed's hours, the history the state needs) and reset ``env`` with it;
        ``shadow``: an environment and the uncontrolled controller that play the same session beside it (what
        charging at full power would have cost)."""
        assert self.ready and self.soc is not None and self.departure_h is not None
        n = self.ev.cfg.prices.history_h
        if self.arrival_h < n:
            raise SessionInputError(f"plug-in at {feed.time(self.arrival_h)}: the state needs {n} h of prices "
                                    "before it")
        assert self.soc_departure is not None and self.anxious_h is not None and self.d2 is not None
        self.session = Session(
            arrival_h=self.arrival_h, departure_h=self.departure_h,
            anxious_h=min(max(self.anxious_h, self.arrival_h), self.departure_h),
            soc_arrival=self.soc, soc_departure=self.soc_departure, d2=self.d2,
            prices_usd_per_mwh=feed.window(self.arrival_h - n, self.departure_h), user_type=self.ev.user_type,
            place="", start_time=feed.time(self.arrival_h).isoformat())
        self.env, self.controller = env, controller
        self.obs, _ = env.reset(options={"session": self.session})
        controller.begin(self.session)
        self.shadow = shadow
        if shadow is not None:
            self._shadow_obs, _ = shadow[0].reset(options={"session": self.session})
            shadow[1].begin(self.session)

    def reprice(self, feed: PriceFeed) -> None:
        """The feed's prices changed: the session's hours take them (those played included: the state's window of
        past prices is what is known now), and its environments' forecasts follow."""
        assert self.session is not None and self.env is not None
        n = self.ev.cfg.prices.history_h
        self.session = dataclasses.replace(
            self.session, prices_usd_per_mwh=feed.window(self.arrival_h - n, self.session.departure_h))
        self.obs = self.env.reprice(self.session)
        if self.shadow is not None:
            self._shadow_obs = self.shadow[0].reprice(self.session)

    @property
    def hour(self) -> int:
        """The hour of the next step."""
        return self.arrival_h + self.k

    @property
    def done(self) -> bool:
        return self.session is not None and self.k >= self.session.duration_h

    def request(self) -> float:
        """The controller's action for this hour (fraction of capacity; > 0 charges), from the current state."""
        assert self.session is not None and self.obs is not None and self.env is not None
        return float(self.controller.act(self.obs, StepContext(self.session, self.k, self.state_soc)))

    @property
    def state_soc(self) -> float:
        """The SoC this hour's step starts from (the measured one where it was read this hour)."""
        assert self.env is not None
        return float(self.env.soc)

    def slack_h(self, mdp: ChargingMDP) -> float:
        """Hours to departure left over once the energy still needed is charged at full power (laxity)."""
        assert self.session is not None and self.soc_departure is not None
        need = float(mdp.full_power_hours(self.state_soc, self.soc_departure))
        return float(self.session.departure_h - self.hour) - need

    def step(self, action: float) -> dict[str, Any]:
        """Play this hour with ``action`` (the environment projects it); the setpoint is the applied action times
        the capacity (kW over the hour)."""
        assert self.env is not None
        self.obs, reward, _, _, info = self.env.step(np.array([action], dtype=np.float64))
        info = dict(info, reward=float(reward))
        self.cost_usd += float(info["cost_usd"])
        if self.shadow is not None:
            env, ctrl = self.shadow
            assert self.session is not None
            a = ctrl.act(self._shadow_obs, StepContext(self.session, self.k, env.soc))
            self._shadow_obs, _, _, _, shadow_info = env.step(np.array([a], dtype=np.float64))
            self.uncontrolled_cost_usd += float(shadow_info["cost_usd"])
            info["uncontrolled_cost_usd"] = float(shadow_info["cost_usd"])
        self.k += 1
        self.last = info
        self.setpoint_kw = float(info["action_applied"]) * self.ev.capacity_kwh
        return info

"""One plug-in session: the episode of the MDP (docs/model.md §3–§4)."""

from __future__ import annotations

import datetime
from dataclasses import dataclass, field

import numpy as np

from fedcharge.mdp import anxiety_rate_scale, anxiety_soc


@dataclass(frozen=True)
class Session:
    """An EV plug-in session, arrival to departure, in whole hours.

    Times are integer hours on any common clock (hours since the start of the
    price series, or of a week): only differences matter to the MDP.

    Attributes:
        arrival_h: t_a, the hour the EV plugs in (first action at t_a).
        departure_h: t_d > t_a; the last action is taken at t_d - 1.
        anxious_h: t_x in [t_a, t_d]: from this hour the anxiety penalty applies.
        soc_arrival: SoC at t_a, fraction of capacity in [0, 1].
        soc_departure: d_1 = SoC_d, the SoC the user expects at t_d, in [0, 1].
        d2: shape of the anxiety curve (> 0 by default config).
        prices_usd_per_mwh: shape (n + T,): prices of hours t_a - n .. t_d - 1,
            where T = t_d - t_a and n = history_h. Index n is the price at t_a.
        user_type: name of the user type that produced it ("" if hand-made).
        place: "home", "office", "public" or "".
        start_time: ISO timestamp of t_a in local time, or "" if not tied to a date.
    """

    arrival_h: int
    departure_h: int
    anxious_h: int
    soc_arrival: float
    soc_departure: float
    d2: float
    prices_usd_per_mwh: np.ndarray = field(repr=False)
    user_type: str = ""
    place: str = ""
    start_time: str = ""

    def __post_init__(self) -> None:
        prices = np.asarray(self.prices_usd_per_mwh, dtype=np.float64)
        object.__setattr__(self, "prices_usd_per_mwh", prices)
        for name in ("arrival_h", "departure_h", "anxious_h"):
            v = getattr(self, name)
            if int(v) != v:
                raise ValueError(f"Session.{name} must be a whole hour, got {v!r}")
            object.__setattr__(self, name, int(v))
        if self.departure_h <= self.arrival_h:
            raise ValueError(
                f"Session departure_h={self.departure_h} must be after arrival_h={self.arrival_h}"
            )
        if not (self.arrival_h <= self.anxious_h <= self.departure_h):
            raise ValueError(
                f"Session anxious_h={self.anxious_h} must lie in [arrival_h, departure_h] = "
                f"[{self.arrival_h}, {self.departure_h}]"
            )
        for name in ("soc_arrival", "soc_departure"):
            v = float(getattr(self, name))
            if not (0.0 <= v <= 1.0):
                raise ValueError(f"Session.{name}={v} must lie in [0, 1]")
        if not np.isfinite(self.d2) or self.d2 == 0:
            raise ValueError(f"Session.d2={self.d2} must be finite and non-zero")
        if prices.ndim != 1 or prices.size < self.duration_h:
            raise ValueError(
                f"Session.prices_usd_per_mwh must be 1-D with at least duration_h={self.duration_h} "
                f"values (history + session), got shape {prices.shape}"
            )
        if not np.all(np.isfinite(prices)):
            raise ValueError("Session.prices_usd_per_mwh contains NaN or inf")
        prices.setflags(write=False)

    @property
    def duration_h(self) -> int:
        """T = t_d - t_a, the number of actions in the episode."""
        return self.departure_h - self.arrival_h

    @property
    def anxiety_rate_scale(self) -> tuple[float, float]:
        """(-d_2 / T, d_1 / expm1(-d_2)): SoC_x at step k is ``scale * expm1(rate * k)``
        (:func:`fedcharge.mdp.anxiety_rate_scale`)."""
        return anxiety_rate_scale(self.soc_departure, self.d2, self.duration_h)

    def anxiety_soc_at(self, k: int) -> float:
        """SoC_x(t_a + k) of paper eq. 3 (:func:`fedcharge.mdp.anxiety_soc`; ignores the anxious
        time: callers gate on t >= t_x)."""
        rate, scale = self.anxiety_rate_scale
        return float(anxiety_soc(int(k), rate, scale))

    def anxiety_targets(self, steps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(inside, SoC_x) at arrival-relative steps ``k`` (int array): whether t = t_a + k is at or
        after the anxious time, and SoC_x there (0 before t_x), as the environments compute them."""
        k = np.asarray(steps, dtype=np.int64)
        inside = self.arrival_h + k >= self.anxious_h
        socx = np.array([self.anxiety_soc_at(int(kk)) for kk in k], dtype=np.float64)
        return inside, np.where(inside, socx, 0.0)

    @property
    def arrival_hour_of_day(self) -> int:
        """Local clock hour (0..23) of t_a, from ``start_time``; ValueError if it has none."""
        if not self.start_time:
            raise ValueError("this session has no start_time, so no hour of day (observation.hour_of_day)")
        return int(self.start_time[11:13]) if len(self.start_time) >= 13 else 0

    @property
    def arrival_weekday(self) -> int:
        """Local weekday (Mon = 0) of t_a, from ``start_time``; ValueError if it has none."""
        if not self.start_time:
            raise ValueError("this session has no start_time, so no weekday (observation.price_forecast_h)")
        return datetime.datetime.fromisoformat(self.start_time).weekday()

    def forecast_profile(self, profile: np.ndarray, steps: int) -> np.ndarray:
        """``profile[weekend, hour]`` of the hours t_a, t_a + 1, ..., t_a + steps - 1, shape (steps,).

        Hours are counted on the session's local clock from ``start_time`` (24 per day).
        """
        h = self.arrival_hour_of_day + np.arange(steps)
        weekday = (self.arrival_weekday + h // 24) % 7
        return profile[(weekday >= 5).astype(int), h % 24]

    @property
    def history_h(self) -> int:
        """n, the past hours of price carried before t_a."""
        return int(self.prices_usd_per_mwh.size - self.duration_h)

    @property
    def session_prices_usd_per_mwh(self) -> np.ndarray:
        """Prices of the hours t_a .. t_d - 1, shape (T,)."""
        return self.prices_usd_per_mwh[self.history_h :]

    def to_dict(self) -> dict:
        return {
            "arrival_h": self.arrival_h,
            "departure_h": self.departure_h,
            "anxious_h": self.anxious_h,
            "soc_arrival": float(self.soc_arrival),
            "soc_departure": float(self.soc_departure),
            "d2": float(self.d2),
            "prices_usd_per_mwh": [float(p) for p in self.prices_usd_per_mwh],
            "user_type": self.user_type,
            "place": self.place,
            "start_time": self.start_time,
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Session":
        return cls(**{**d, "prices_usd_per_mwh": np.asarray(d["prices_usd_per_mwh"], dtype=np.float64)})


"""EV users and their trips (docs/model.md §3): plug-in session sampler and week itineraries.

Times of the user-type table (:class:`fedcharge.config.PlaceTimes`) are *wall-clock*
hours after a day's local midnight; a value past 24 h is the next day. Sessions
live on *real* hours: integer positions in :attr:`PriceData.series`, which is
continuous in real time (the DST spring-forward day has 23 entries). The mapping
wall clock -> position is a precomputed table (:class:`WallClock`):

* a wall-clock hour that does not exist (02:00 on the spring-forward day) maps to
  the next existing hour (03:00), like ``tz_localize(nonexistent="shift_forward")``;
* a repeated wall-clock hour (01:00 on the fall-back day) maps to its first
  occurrence (daylight time).

Design decisions (all documented in the report and tested):

* **Place.** A session's day is a uniformly chosen local calendar day of the split.
  On a weekday the place is home or office, on a weekend home or public, with equal
  probability by default (``weekday_weights`` / ``weekend_weights`` change it).
* **Rounding.** Arrival and departure draws are rounded to the nearest whole hour
  (half up): plug-in at HH:00. The anxious duration is rounded the same way.
* **Next day.** With ``next_day="place"`` (default) a place whose departure mean
  is below its arrival mean (home: 18.8 -> 9.1) is an overnight place: every
  departure there is the next day (+24 h). Elsewhere departures are on the arrival
  day. With ``next_day="draw"`` the rule is applied per draw: a departure at or
  before the arrival is the next day. The two agree except in tails, where the
  per-draw rule turns e.g. a public departure drawn before its arrival (about 4 %
  of draws) into a ~20-h overnight public session; the default rejects it instead.
* **Rejection.** A draw is redrawn as a whole (day, place and times) when the
  session lasts fewer than ``users.min_session_h`` real hours, when it or its
  ``n`` hours of history fall outside the series, or when it breaks the split:
  a train session's hours *and history* are all training hours; an eval session's
  hours are all evaluation hours (its history may be training days, the past).
  The accepted times are therefore the table's normals conditioned on these
  events; for home and office the conditioning is negligible, for public
  (arrival 11.6, departure 15.6) the 2-h minimum rejects ~19 % of draws, which
  moves the accepted means to 11.30 / 15.94 h.
* **Week itinerary** (:func:`week_itinerary`): Monday 00:00 at home, then per day
  home -> office -> home (Mon–Fri) or home -> public -> home (Sat, Sun); the last
  home session departs the next Monday morning. Every gap between two plugged
  sessions is driving at ``battery.driving_consumption_per_h``. Overlapping draws
  are resolved by moving the later event later (arrival >= previous departure +
  1 h, departure >= arrival + min_session_h); see the function's docstring.
"""

from __future__ import annotations

import dataclasses
import datetime
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import pandas as pd

from fedcharge.config import BatteryConfig, PlaceTimes, UsersConfig, UserTypeConfig
from fedcharge.prices.data import PriceData
from fedcharge.session import Session

PLACES: tuple[str, str, str] = ("home", "office", "public")
_HOME, _OFFICE, _PUBLIC = 0, 1, 2
Split = Literal["train", "eval", "all"]

__all__ = [
    "PLACES",
    "WallClock",
    "is_overnight",
    "draw_trip_times",
    "SessionSampler",
    "MixtureSampler",
    "Segment",
    "WeekItinerary",
    "week_itinerary",
    "week_start_days",
    "with_arrival_soc",
]


def _round_h(x: np.ndarray | float) -> np.ndarray:
    """Nearest whole hour, halves up (9.5 -> 10), as int64."""
    return np.floor(np.asarray(x, dtype=np.float64) + 0.5).astype(np.int64)


def is_overnight(pt: PlaceTimes) -> bool:
    """True where departures at this place are the next day (departure mean < arrival mean)."""
    return pt.departure_mean_h < pt.arrival_mean_h


def draw_trip_times(
    pt: PlaceTimes,
    n: int,
    rng: np.random.Generator,
    min_session_h: int = 2,
    next_day: Literal["place", "draw"] = "place",
) -> tuple[np.ndarray, np.ndarray]:
    """Draw ``n`` (arrival, departure) pairs at one place, whole wall-clock hours.

    Both are hours after the arrival day's local midnight (departure > 24: next day),
    rounded, with the next-day rule of the module docstring, redrawn until each pair
    lasts at least ``min_session_h`` wall-clock hours. No calendar, no prices: this
    is what :func:`fedcharge.plots.trips.plot_trip_distributions` histograms.
    """
    arr_out = np.empty(0, dtype=np.int64)
    dep_out = np.empty(0, dtype=np.int64)
    shift = 24 if (next_day == "place" and is_overnight(pt)) else 0
    while arr_out.size < n:
        m = int((n - arr_out.size) * 1.3) + 16
        a = _round_h(pt.arrival_mean_h + pt.arrival_std_h * rng.standard_normal(m))
        d = _round_h(pt.departure_mean_h + pt.departure_std_h * rng.standard_normal(m)) + shift
        if next_day == "draw":
            d = _next_day_per_draw(a, d)
        ok = d - a >= min_session_h
        arr_out = np.concatenate([arr_out, a[ok]])
        dep_out = np.concatenate([dep_out, d[ok]])
    return arr_out[:n], dep_out[:n]


def _next_day_per_draw(a: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Shift each departure by whole days until it is after its arrival."""
    k = np.where(d <= a, (a - d) // 24 + 1, 0)
    return d + 24 * k


# --------------------------------------------------------------------------- wall clock
class WallClock:
    """Local wall-clock hour -> position in a price series, DST-aware.

    ``wall = day_row * 24 + hour`` where ``day_row`` counts local calendar days from
    the series' first local day; :meth:`lookup` gives the position of that hour in
    the series, or -1 outside it. See the module docstring for DST gaps and repeats.
    """

    def __init__(self, index: pd.DatetimeIndex) -> None:
        if index.tz is None:
            raise ValueError("WallClock needs a timezone-aware index")
        naive = index.tz_localize(None)
        self.first_day: pd.Timestamp = naive[0].normalize()
        self.tz = index.tz
        wall = ((naive - self.first_day) // pd.Timedelta(hours=1)).to_numpy(dtype=np.int64)
        uniq, first_pos = np.unique(wall, return_index=True)
        self.n_days = int(uniq[-1] // 24 + 1)
        table = np.full(self.n_days * 24, -1, dtype=np.int64)
        # every wall hour in [first, last] -> first existing wall hour >= it (gap: shift forward)
        span = np.arange(uniq[0], uniq[-1] + 1)
        table[span] = first_pos[np.searchsorted(uniq, span, side="left")]
        self.table = table

    def day_row(self, day: pd.Timestamp) -> int:
        """Row of a local calendar day (tz-aware or naive local)."""
        d = pd.Timestamp(day)
        if d.tzinfo is not None:
            d = d.tz_convert(self.tz).tz_localize(None)
        return int((d.normalize() - self.first_day) // pd.Timedelta(days=1))

    def lookup(self, wall: np.ndarray | int) -> np.ndarray:
        """Series positions of wall-clock hours (-1 where outside the series)."""
        w = np.asarray(wall, dtype=np.int64)
        inside = (w >= 0) & (w < self.table.size)
        return np.where(inside, self.table[np.clip(w, 0, self.table.size - 1)], -1)


# --------------------------------------------------------------------------- sampler
class SessionSampler:
    """Draws plug-in sessions of one user type on one split of a price series.

    Args:
        user_type: the type's trip-time table, SoC_d and anxious-duration ranges.
        users: shared distribution (initial SoC, d_2, minimum session length).
        prices: the hourly series and its train/eval split.
        split: "train", "eval" or "all" (see the module docstring for the rules).
        history_h: n, past hours of prices carried in each session (state window).
        weekday_weights / weekend_weights: place probabilities (normalised);
            default equal home/office on weekdays, equal home/public on weekends.
        next_day: "place" (default) or "draw", see the module docstring.

    ``sample(rng)`` returns one :class:`Session`; ``sample_many(n, rng)`` a list.
    Both are deterministic given the generator's state. Session times are
    positions in ``prices.series``; ``start_time`` is the ISO local time of t_a.
    """

    def __init__(
        self,
        user_type: UserTypeConfig,
        users: UsersConfig,
        prices: PriceData,
        split: Split = "train",
        history_h: int = 23,
        weekday_weights: Mapping[str, float] | None = None,
        weekend_weights: Mapping[str, float] | None = None,
        next_day: Literal["place", "draw"] = "place",
    ) -> None:
        if split not in ("train", "eval", "all"):
            raise ValueError(f"split must be 'train', 'eval' or 'all', got {split!r}")
        if history_h < 0:
            raise ValueError(f"history_h must be >= 0, got {history_h}")
        if next_day not in ("place", "draw"):
            raise ValueError(f"next_day must be 'place' or 'draw', got {next_day!r}")
        self.user_type = user_type
        self.users = users
        self.prices = prices
        self.split = split
        self.history_h = int(history_h)
        self.next_day = next_day
        self._index = prices.series.index
        self._p = prices.prices_usd_per_mwh
        self._clock = WallClock(self._index)

        days = prices.days(split)
        if not days:
            raise ValueError(f"the price series has no {split} days")
        self._day_rows = np.array([self._clock.day_row(d) for d in days], dtype=np.int64)
        self._weekend = np.array([d.day_of_week >= 5 for d in days], dtype=bool)

        self._cum_weekday = self._place_cdf(weekday_weights or {"home": 0.5, "office": 0.5}, "weekday")
        self._cum_weekend = self._place_cdf(weekend_weights or {"home": 0.5, "public": 0.5}, "weekend")

        pts = [user_type.place(p) for p in PLACES]
        self._am = np.array([p.arrival_mean_h for p in pts])
        self._as = np.array([p.arrival_std_h for p in pts])
        self._dm = np.array([p.departure_mean_h for p in pts])
        self._ds = np.array([p.departure_std_h for p in pts])
        self._shift = np.array([24 if (next_day == "place" and is_overnight(p)) else 0 for p in pts])

        mask = prices.split_mask(split)
        self._cum = np.concatenate([[0], np.cumsum(mask, dtype=np.int64)])

    @staticmethod
    def _place_cdf(weights: Mapping[str, float], label: str) -> np.ndarray:
        w = np.zeros(3)
        for name, v in weights.items():
            if name not in PLACES:
                raise ValueError(f"{label}_weights: unknown place {name!r}; known: {list(PLACES)}")
            if not (v >= 0 and np.isfinite(v)):
                raise ValueError(f"{label}_weights[{name!r}] = {v} must be finite and >= 0")
            w[PLACES.index(name)] = v
        if w.sum() <= 0:
            raise ValueError(f"{label}_weights {dict(weights)} must have a positive sum")
        c = np.cumsum(w / w.sum())
        c[-1] = 1.0
        return c

    # -- core: vectorised candidate draws ------------------------------------------
    def _draw(self, rng: np.random.Generator, m: int) -> dict[str, np.ndarray]:
        """m candidate sessions as arrays, with a validity mask ``ok``."""
        ut, us = self.user_type, self.users
        k = rng.integers(0, self._day_rows.size, m)
        u = rng.random(m)
        weekend = self._weekend[k]
        place = np.where(
            weekend,
            np.searchsorted(self._cum_weekend, u, side="right"),
            np.searchsorted(self._cum_weekday, u, side="right"),
        ).clip(0, 2)
        a_clock = _round_h(self._am[place] + self._as[place] * rng.standard_normal(m))
        d_clock = _round_h(self._dm[place] + self._ds[place] * rng.standard_normal(m)) + self._shift[place]
        if self.next_day == "draw":
            d_clock = _next_day_per_draw(a_clock, d_clock)
        anx = _round_h(rng.uniform(ut.anxious_duration_h[0], ut.anxious_duration_h[1], m))
        soc0 = rng.uniform(us.initial_soc[0], us.initial_soc[1], m)
        socd = rng.uniform(ut.soc_departure[0], ut.soc_departure[1], m)
        d2 = np.clip(rng.normal(us.d2_mean, us.d2_std, m), us.d2_bounds[0], us.d2_bounds[1])

        base = self._day_rows[k] * 24
        t_a = self._clock.lookup(base + a_clock)
        t_d = self._clock.lookup(base + d_clock)
        n = self.history_h
        ok = (t_a >= n) & (t_d >= 0) & (t_d - t_a >= us.min_session_h)
        lo = np.where(ok, t_a - n if self.split == "train" else t_a, 0)
        hi = np.where(ok, t_d, 0)
        ok &= (self._cum[hi] - self._cum[lo]) == (hi - lo)
        t_x = np.maximum(t_d - anx, t_a)
        return dict(ok=ok, place=place, t_a=t_a, t_d=t_d, t_x=t_x, soc0=soc0, socd=socd, d2=d2)

    def _session(self, i: int, c: dict[str, np.ndarray]) -> Session:
        t_a, t_d = int(c["t_a"][i]), int(c["t_d"][i])
        return Session(
            arrival_h=t_a,
            departure_h=t_d,
            anxious_h=int(c["t_x"][i]),
            soc_arrival=float(c["soc0"][i]),
            soc_departure=float(c["socd"][i]),
            d2=float(c["d2"][i]),
            prices_usd_per_mwh=self._p[t_a - self.history_h : t_d].copy(),
            user_type=self.user_type.name,
            place=PLACES[int(c["place"][i])],
            start_time=self._index[t_a].isoformat(),
        )

    def sample_many(self, n: int, rng: np.random.Generator) -> list[Session]:
        """``n`` sessions (see the class docstring); deterministic given ``rng``'s state."""
        out: list[Session] = []
        tried = 0
        while len(out) < n:
            m = int((n - len(out)) * 1.5) + 8
            c = self._draw(rng, m)
            tried += m
            for i in np.flatnonzero(c["ok"])[: n - len(out)]:
                out.append(self._session(int(i), c))
            if not out and tried >= 20_000:
                raise ValueError(
                    f"no valid {self.split} session of user type {self.user_type.name!r} in "
                    f"{tried} draws: is the price series long enough for {self.history_h} h of history?"
                )
        return out

    def sample(self, rng: np.random.Generator) -> Session:
        """One session."""
        return self.sample_many(1, rng)[0]

    def __repr__(self) -> str:
        return (
            f"SessionSampler(user_type={self.user_type.name!r}, split={self.split!r}, "
            f"history_h={self.history_h}, days={self._day_rows.size})"
        )


class MixtureSampler:
    """Pooled data (centralised mode): each session comes from a uniformly chosen sampler."""

    def __init__(self, samplers: Sequence[SessionSampler]) -> None:
        if not samplers:
            raise ValueError("MixtureSampler needs at least one sampler")
        self.samplers = list(samplers)

    @property
    def prices(self) -> PriceData:
        """The price data of the first sampler (the factory gives them all the same)."""
        return self.samplers[0].prices

    def sample(self, rng: np.random.Generator) -> Session:
        return self.samplers[int(rng.integers(len(self.samplers)))].sample(rng)

    def sample_many(self, n: int, rng: np.random.Generator) -> list[Session]:
        return [self.sample(rng) for _ in range(n)]


def with_arrival_soc(session: Session, soc: float) -> Session:
    """A copy of ``session`` whose SoC at arrival is ``soc`` (clipped to [0, 1])."""
    return dataclasses.replace(session, soc_arrival=float(min(max(soc, 0.0), 1.0)))


# --------------------------------------------------------------------------- week itinerary
@dataclass(frozen=True)
class Segment:
    """One stretch of a week: plugged in at a place, or driving, over [start_h, end_h).

    ``start_h``/``end_h`` are positions in the price series (real hours).
    ``session_index`` is the index into :attr:`WeekItinerary.sessions` of a plugged
    segment (-1 for driving). ``soc_used`` is the SoC a driving segment consumes
    (hours x consumption per hour; 0 when plugged).
    """

    kind: Literal["plugged", "driving"]
    place: str
    start_h: int
    end_h: int
    session_index: int = -1
    soc_used: float = 0.0

    @property
    def duration_h(self) -> int:
        return self.end_h - self.start_h


@dataclass(frozen=True)
class WeekItinerary:
    """A user's week: alternating plugged and driving segments, Monday 00:00 onwards.

    Each day is home -> office -> home (Mon–Fri) or home -> public -> home (Sat, Sun).
    The first home session starts at Monday 00:00 (``start_h``) — the EV is at home
    overnight — and the last home session (Sunday evening) runs to its departure on
    the next Monday morning, ``end_h``. Every gap between two sessions is driving.

    ``sessions[k]`` is the :class:`Session` of the k-th plugged segment. Their
    ``soc_arrival`` is a placeholder equal to ``initial_soc`` (meaningful only for
    ``sessions[0]``): a week simulation sets it from the previous state with
    :meth:`arrival_soc` and :func:`with_arrival_soc`.
    """

    user_type: str
    start_h: int
    end_h: int
    start_time: str
    initial_soc: float
    driving_consumption_per_h: float
    segments: tuple[Segment, ...]
    sessions: tuple[Session, ...]

    @property
    def plugged(self) -> list[Segment]:
        return [s for s in self.segments if s.kind == "plugged"]

    @property
    def driving(self) -> list[Segment]:
        return [s for s in self.segments if s.kind == "driving"]

    @property
    def hours(self) -> int:
        return self.end_h - self.start_h

    def drive_after(self, k: int) -> Segment | None:
        """The driving segment that follows session ``k`` (None after the last)."""
        pos = [i for i, s in enumerate(self.segments) if s.session_index == k]
        if not pos:
            raise IndexError(f"no session {k} in this itinerary ({len(self.sessions)} sessions)")
        i = pos[0] + 1
        return self.segments[i] if i < len(self.segments) else None

    def arrival_soc(self, k: int, soc_at_previous_departure: float) -> float:
        """SoC on arrival at session ``k`` given the SoC when session ``k-1`` ended.

        Driving consumes ``soc_used`` of the segment in between; the battery cannot
        go below 0 (a simulator may count the shortfall as unmet driving energy).
        """
        if k <= 0:
            return self.initial_soc
        drive = self.drive_after(k - 1)
        used = drive.soc_used if drive is not None else 0.0
        return max(float(soc_at_previous_departure) - used, 0.0)

    def session_with_soc(self, k: int, soc: float) -> Session:
        """``sessions[k]`` with its arrival SoC set to ``soc``."""
        return with_arrival_soc(self.sessions[k], soc)


def _monday_row(clock: WallClock, prices: PriceData, start: int | str | pd.Timestamp) -> int:
    if isinstance(start, (int, np.integer)):
        days = prices.days("all")
        if not (0 <= int(start) < len(days)):
            raise ValueError(f"start day index {start} outside 0..{len(days) - 1}")
        day = days[int(start)]
    else:
        day = pd.Timestamp(start)
        if day.tzinfo is None:
            day = day.tz_localize(prices.series.index.tz)
        else:
            day = day.tz_convert(prices.series.index.tz)
        day = day.normalize()
    if day.day_of_week != 0:
        raise ValueError(f"a week itinerary starts on a Monday; {day.date()} is a {day.day_name()}")
    return clock.day_row(day)


def week_itinerary(
    user_type: UserTypeConfig,
    users: UsersConfig,
    battery: BatteryConfig,
    start: int | str | pd.Timestamp,
    prices: PriceData,
    rng: np.random.Generator,
    history_h: int = 23,
    min_drive_h: int = 1,
) -> WeekItinerary:
    """One week of trips of a user type, from the Monday ``start`` (day index into
    ``prices.days("all")``, or a date / timestamp) for 7 days.

    Every arrival and departure is drawn from the type's table (place by the day:
    office Mon–Fri, public Sat/Sun), rounded to whole hours and mapped to series
    positions (DST-aware). The table's marginals overlap (standard user: leave
    home 9.1, reach the office 9.8), so overlaps are resolved in sequence by
    *moving later*, the least that makes the week feasible: each arrival to at
    least the previous departure + ``min_drive_h`` (driving), each departure to at
    least its arrival + ``users.min_session_h``. Departures keep the table's
    distribution (the user leaves when they want); arrivals that would come too
    early become a ``min_drive_h`` drive (standard user: about half of the office
    arrivals, mean 9.8 -> ~10.9 h). All draws are made before any push (a fixed count
    per week), so the random stream does not depend on the pushes.
    Anxious duration, SoC_d and d_2 are drawn per session as in
    :class:`SessionSampler`; the initial SoC once, U[users.initial_soc].

    Raises ValueError if ``start`` is not a Monday, or the week (with ``history_h``
    hours of price history before Monday 00:00) does not fit in the series.
    """
    clock = WallClock(prices.series.index)
    row = _monday_row(clock, prices, start)
    index = prices.series.index
    p = prices.prices_usd_per_mwh
    H = p.size
    t0 = int(clock.lookup(row * 24))
    if t0 < history_h:
        raise ValueError(
            f"week starting {clock.first_day + pd.Timedelta(days=row):%Y-%m-%d} needs "
            f"{history_h} h of price history before it; the series starts too late"
        )
    home = user_type.home
    home_shift = 24 if is_overnight(home) else 0
    min_s = users.min_session_h

    def draw(mean: float, std: float) -> int:
        return int(_round_h(mean + std * rng.standard_normal()))

    def pos(wall: int) -> int:
        t = int(clock.lookup(wall))
        if t < 0:
            raise ValueError(f"the week does not fit in the price series (last hour {index[-1]})")
        return t

    initial_soc = float(rng.uniform(users.initial_soc[0], users.initial_soc[1]))
    # wall-clock draws (hours since the series' first local midnight), all of them
    # before any push, so that a push never changes which random numbers are used
    w0 = row * 24
    hd_shift = home_shift - 24  # a home departure on the morning of the day it is counted from
    first_dep = w0 + draw(home.departure_mean_h + hd_shift, home.departure_std_h)
    walls: list[tuple[str, int, int]] = [("home", w0, first_dep)]
    for d in range(7):
        base = (row + d) * 24
        place = "office" if d < 5 else "public"
        pt = user_type.place(place)
        shift = 24 if is_overnight(pt) else 0
        pa = base + draw(pt.arrival_mean_h, pt.arrival_std_h)
        pdp = base + draw(pt.departure_mean_h + shift, pt.departure_std_h)
        ha = base + draw(home.arrival_mean_h, home.arrival_std_h)
        hd = base + 24 + draw(home.departure_mean_h + hd_shift, home.departure_std_h)
        walls.append((place, pa, pdp))
        walls.append(("home", ha, hd))
    # real hours, then resolve overlaps in sequence by moving later (minimal displacement)
    stays: list[tuple[str, int, int]] = []
    prev_dep = t0
    for k, (place, wa, wd) in enumerate(walls):
        a = t0 if k == 0 else max(pos(wa), prev_dep + min_drive_h)
        dep = max(pos(wd), a + min_s)
        stays.append((place, a, dep))
        prev_dep = dep
    if stays[-1][2] > H:
        raise ValueError(f"the week does not fit in the price series (last hour {index[-1]})")

    segments: list[Segment] = []
    sessions: list[Session] = []
    cons = battery.driving_consumption_per_h
    for k, (place, a, dep) in enumerate(stays):
        if k > 0:
            prev = stays[k - 1][2]
            segments.append(Segment("driving", "", prev, a, -1, (a - prev) * cons))
        segments.append(Segment("plugged", place, a, dep, k, 0.0))
        anx = int(_round_h(rng.uniform(user_type.anxious_duration_h[0], user_type.anxious_duration_h[1])))
        socd = float(rng.uniform(user_type.soc_departure[0], user_type.soc_departure[1]))
        d2 = float(np.clip(rng.normal(users.d2_mean, users.d2_std), users.d2_bounds[0], users.d2_bounds[1]))
        sessions.append(
            Session(
                arrival_h=a,
                departure_h=dep,
                anxious_h=max(dep - anx, a),
                soc_arrival=initial_soc,
                soc_departure=socd,
                d2=d2,
                prices_usd_per_mwh=p[a - history_h : dep].copy(),
                user_type=user_type.name,
                place=place,
                start_time=index[a].isoformat(),
            )
        )
    return WeekItinerary(
        user_type=user_type.name,
        start_h=t0,
        end_h=stays[-1][2],
        start_time=index[t0].isoformat(),
        initial_soc=initial_soc,
        driving_consumption_per_h=cons,
        segments=tuple(segments),
        sessions=tuple(sessions),
    )


def week_start_days(prices: PriceData, split: Split = "eval", history_h: int = 23) -> list[pd.Timestamp]:
    """Mondays (local midnight) from which a week itinerary fits entirely in ``split``.

    The 8 local days Monday .. next Monday (the last home session departs on the next
    Monday morning) must all be ``split`` days, with ``history_h`` hours of series
    before Monday 00:00. On CAISO 2017 with the paper's split, eval gives
    2017-01-23 and 2017-05-22.
    """
    split_days = {d.date() for d in prices.days(split)}
    t_first = prices.series.index[0]
    out = []
    for d in prices.days("all"):
        if d.day_of_week != 0:
            continue
        if not all(d.date() + datetime.timedelta(days=i) in split_days for i in range(8)):
            continue
        t0 = prices.series.index.get_indexer([d])[0]
        if t0 < 0 or t0 < history_h or d < t_first:
            continue
        out.append(d)
    return out

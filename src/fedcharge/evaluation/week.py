"""One-week trip simulation on evaluation prices (paper Fig. 6).

One EV per user type of the run (``cfg.federation.agents``, duplicates once), each
with a seeded week itinerary (:func:`fedcharge.users.week_itinerary`, generator
``default_rng([cfg.evaluation.week_seed, i])`` for EV i): Monday 00:00 at home,
home -> office -> home on weekdays, home -> public -> home at the weekend, until the
last home session departs on the next Monday morning. Every controller plays the
*same* itineraries:

* plugged in: the controller acts each hour through :class:`EVChargingEnv` (one env
  episode per plug-in session, the session's SoC at arrival being what the EV brought);
* driving: no grid energy; SoC falls by ``battery.driving_consumption_per_h`` per hour,
  floored at 0 (a shortfall is reported as ``driving_shortfall_soc``).

The energy balance therefore holds exactly (while SoC never hits 0 while driving):
``SoC_end - SoC_start = eta * sum(a_t, plugged hours) - consumption * driving hours``.

``optimal`` here is the per-session perfect-foresight LP chained over the week (each
session optimised from the SoC the EV arrives with), not a week-long LP: the MDP
rewards each session separately, so that is the optimum of each episode as played.

The week: the first Monday from which the 8 local days Monday .. next Monday are all
evaluation days (:func:`fedcharge.users.week_start_days`; CAISO 2017 with the paper's
split: 2017-01-23, then 2017-05-22). If a series has no such week, the Monday whose
week holds the most evaluation days is used and the training days in it are listed in
:attr:`WeekResult.notes`.
"""

from __future__ import annotations

import datetime
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import pandas as pd
from rich.console import Console
from rich.table import Table

from fedcharge.config import Config
from fedcharge.evaluation.play import evaluation_env, play_session
from fedcharge.plots.week import plot_week, plot_week_ev
from fedcharge.rundir import atomic_write, write_json
from fedcharge.users import week_itinerary, week_start_days, with_arrival_soc

TRACE_COLUMNS = [
    "controller", "ev", "user_type", "hour", "timestamp", "place", "plugged", "soc", "soc_end",
    "action", "power_kw", "energy_kwh", "price", "cost_usd", "reward",
]


@dataclass
class WeekResult:
    """Hourly trace (all controllers) and the week's totals per EV and controller."""

    trace: pd.DataFrame
    costs: pd.DataFrame
    start: pd.Timestamp
    controllers: list[str]
    notes: list[str] = field(default_factory=list)


def week_evs(cfg: Config) -> list[str]:
    """User types of the run's EVs: one per distinct agent type, in agent order."""
    return list(dict.fromkeys(cfg.federation.agents))


def choose_week_start(prices, history_h: int) -> tuple[pd.Timestamp, list[str]]:
    """(Monday, notes): the first all-evaluation week, else the Monday with most eval days."""

    full = week_start_days(prices, "eval", history_h)
    if full:
        return full[0], []
    eval_days = {d.date() for d in prices.days("eval")}
    all_days = prices.days("all")
    last = all_days[-1].date()
    best, best_n = None, -1
    for d in all_days:
        if d.day_of_week != 0 or d.date() + datetime.timedelta(days=8) > last:
            continue
        t0 = prices.series.index.get_indexer([d])[0]
        if t0 < history_h:
            continue
        n = sum(d.date() + datetime.timedelta(days=i) in eval_days for i in range(8))
        if n > best_n:
            best, best_n = d, n
    if best is None:
        raise ValueError("the price series holds no Monday-to-Monday week to simulate")
    train = [str(best.date() + datetime.timedelta(days=i)) for i in range(8)
             if best.date() + datetime.timedelta(days=i) not in eval_days]
    return best, [f"no full evaluation week in the series: week of {best.date()} used; "
                  f"training days in it: {', '.join(train)}"]


def driving_soc_per_h(segment: Any) -> float:
    """The SoC a driving segment of an itinerary uses per hour (its ``soc_used`` over its hours)."""
    return float(segment.soc_used) / max(segment.duration_h, 1)


def driving_soc(soc: float, per_h: float) -> tuple[float, float]:
    """(SoC after an hour of driving that uses ``per_h``, floored at 0; the shortfall below 0)."""
    after = soc - per_h
    return (0.0, -after) if after < 0 else (after, 0.0)


def simulate_itinerary(controller, itinerary, env, ev: int, capacity_kwh: float) -> tuple[list[dict], dict]:
    """Play one controller over one itinerary; (hourly rows, totals)."""

    rows: list[dict] = []
    soc = itinerary.initial_soc
    t0 = itinerary.start_h
    tot = {"cost_usd": 0.0, "reward": 0.0, "energy_charged_kwh": 0.0, "energy_discharged_kwh": 0.0,
           "unmet_departure_soc": 0.0, "driving_shortfall_soc": 0.0, "sessions": 0,
           "soc_start": soc, "plugged_hours": 0, "driving_hours": 0}
    for seg in itinerary.segments:
        if seg.kind == "plugged":
            s = with_arrival_soc(itinerary.sessions[seg.session_index], soc)
            m = play_session(controller, env, s, trace=True)
            for st in m["trace"]:
                rows.append({
                    "controller": controller.name, "ev": ev, "user_type": itinerary.user_type,
                    "hour": st["hour"] - t0, "timestamp": "",
                    "place": s.place, "plugged": True, "soc": st["soc"], "soc_end": st["soc_end"],
                    "action": st["action"], "power_kw": st["action"] * capacity_kwh,
                    "energy_kwh": st["energy_kwh"], "price": st["price_usd_per_mwh"],
                    "cost_usd": st["cost_usd"], "reward": st["reward"],
                })
            soc = m["soc_final"]
            tot["cost_usd"] += m["cost_usd"]
            tot["reward"] += m["reward"]
            tot["energy_charged_kwh"] += m["energy_charged_kwh"]
            tot["energy_discharged_kwh"] += m["energy_discharged_kwh"]
            tot["unmet_departure_soc"] += m["unmet_soc"]
            tot["sessions"] += 1
            tot["plugged_hours"] += s.duration_h
        else:
            per_h = driving_soc_per_h(seg)
            for h in range(seg.start_h, seg.end_h):
                after, short = driving_soc(soc, per_h)
                tot["driving_shortfall_soc"] += short
                rows.append({
                    "controller": controller.name, "ev": ev, "user_type": itinerary.user_type,
                    "hour": h - t0, "timestamp": "", "place": "driving", "plugged": False,
                    "soc": soc, "soc_end": after, "action": 0.0, "power_kw": 0.0, "energy_kwh": 0.0,
                    "price": np.nan, "cost_usd": 0.0, "reward": 0.0,
                })
                soc = after
            tot["driving_hours"] += seg.duration_h
    tot["soc_end"] = soc
    return rows, tot


def simulate_week(
    cfg: Config,
    prices,
    controllers: Sequence[Any],
    start: pd.Timestamp | str | None = None,
    user_types: Sequence[str] | None = None,
) -> WeekResult:
    """Simulate the week for every EV under every controller (see the module docstring)."""

    n = cfg.prices.history_h
    notes: list[str] = []
    if start is None:
        start, notes = choose_week_start(prices, n)
    first = pd.Timestamp(start)
    if first.tzinfo is None:
        first = first.tz_localize(prices.series.index.tz)
    types = list(user_types) if user_types is not None else week_evs(cfg)
    env = evaluation_env(cfg, prices)
    index = prices.series.index
    all_rows, totals = [], []
    for i, name in enumerate(types):
        ut = cfg.users.type_named(name)
        itin = week_itinerary(ut, cfg.users, cfg.battery, first, prices,
                              np.random.default_rng([cfg.evaluation.week_seed, i]), history_h=n)
        for c in controllers:
            rows, tot = simulate_itinerary(c, itin, env, i, cfg.battery.capacity_kwh)
            for r in rows:  # real timestamps from series positions (DST-aware)
                r["timestamp"] = index[itin.start_h + r["hour"]].isoformat()
                if not r["plugged"]:
                    r["price"] = float(prices.prices_usd_per_mwh[itin.start_h + r["hour"]])
            all_rows += rows
            totals.append({"ev": i, "user_type": name, "controller": c.name, **tot})
    trace = pd.DataFrame(all_rows, columns=TRACE_COLUMNS)
    costs = pd.DataFrame(totals)
    return WeekResult(trace, costs, first, [c.name for c in controllers], notes)


def write_week(result: WeekResult, out_dir: Path, capacity_kwh: float = 60.0,
               main_controller: str | None = None, source: dict[str, Any] | None = None) -> list[Path]:
    """trace.csv, costs.csv and the figures (one PNG per EV and ``week.png`` with all EVs), each
    written atomically into ``out_dir`` (``RunDir.week`` of a run); ``source`` (the checkpoints the
    week was simulated with, :meth:`RunDir.policy_source`) goes to ``source.json``, last."""

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "source.json").unlink(missing_ok=True)  # until the new week is complete
    main = main_controller or result.controllers[0]
    paths = [atomic_write(out_dir / "trace.csv", lambda p: result.trace.to_csv(p, index=False, float_format="%.6g")),
             atomic_write(out_dir / "costs.csv", lambda p: result.costs.to_csv(p, index=False, float_format="%.6g"))]
    compare = [c for c in ("uncontrolled", "optimal") if c != main and c in result.controllers]
    paths.append(atomic_write(out_dir / "week.png",
                              lambda p: plot_week(result.trace, p, main, compare, start=result.start)))
    for ev in sorted(result.trace["ev"].unique()):
        ut = result.trace.loc[result.trace.ev == ev, "user_type"].iloc[0]

        def plot_ev(p: Path, ev: int = int(ev)) -> Path:
            return plot_week_ev(result.trace, ev, p, main, compare, start=result.start)

        paths.append(atomic_write(out_dir / f"ev{ev}_{ut}.png", plot_ev))
    if source is not None:
        write_json(out_dir / "source.json", source)
    return paths


def cost_table(result: WeekResult) -> pd.DataFrame:
    """Week cost ($) per EV (rows) and controller (columns)."""
    t = result.costs.pivot_table(index=["ev", "user_type"], columns="controller", values="cost_usd", sort=False)
    return t[[c for c in result.controllers if c in t.columns]]


def print_week(result: WeekResult, console=None) -> None:

    console = console or Console()
    if not console.is_terminal and console.width < 120:  # pipes/CI: do not squeeze the table
        console = Console(width=120)
    t = Table(title=f"One week from {result.start.date()} (Mon): cost per EV, $ (negative = net revenue)")
    t.add_column("EV")
    t.add_column("user type")
    for c in result.controllers:
        t.add_column(f"{c} $", justify="right")
    for c in result.controllers:
        t.add_column(f"{c} reward", justify="right")
    costs = result.costs.set_index(["ev", "controller"])
    for ev, ut in result.costs[["ev", "user_type"]].drop_duplicates().itertuples(index=False):
        cells = [str(ev), ut]
        cells += [f"{costs.loc[(ev, c), 'cost_usd']:.2f}" for c in result.controllers]
        cells += [f"{costs.loc[(ev, c), 'reward']:.1f}" for c in result.controllers]
        t.add_row(*cells)
    console.print(t)
    for n in result.notes:
        console.print(f"[yellow]{n}[/]")

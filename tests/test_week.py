"""One-week simulation (paper Fig. 6): trace, energy balance, costs and figures."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from fedcharge.config import Config
from fedcharge.evaluation import make_reference_controller
from fedcharge.evaluation.week import choose_week_start, cost_table, simulate_week, write_week
from fedcharge.prices.data import PriceData
from helpers import CallableController, paper_config

TZ = "America/Los_Angeles"


def synthetic_prices(days: int = 170, seed: int = 0, train_last: int = 20) -> PriceData:
    start = pd.Timestamp("2017-01-01", tz=TZ)
    idx = pd.date_range(start, start + pd.Timedelta(days=days), freq="h", inclusive="left")
    rng = np.random.default_rng(seed)
    h = np.asarray(idx.hour)
    x = 35 + 14 * np.sin((h - 10) / 24 * 2 * np.pi) + rng.normal(0, 9, len(idx))
    x[rng.random(len(idx)) < 0.02] += 150
    return PriceData(pd.Series(x, index=idx), region="synthetic", train_last_day_of_month=train_last)


@pytest.fixture(scope="module")
def cfg() -> Config:
    return paper_config()


@pytest.fixture(scope="module")
def prices() -> PriceData:
    return synthetic_prices()


@pytest.fixture(scope="module")
def week(cfg, prices):
    rng = np.random.default_rng(3)
    ctrls = [
        CallableController(cfg, lambda obs, ctx: rng.uniform(-0.2, 0.2), "random"),
        make_reference_controller("threshold", cfg, prices),
        make_reference_controller("uncontrolled", cfg, prices),
        make_reference_controller("optimal", cfg, prices),
    ]
    return simulate_week(cfg, prices, ctrls)


def test_week_starts_on_the_first_full_evaluation_monday(week, prices):
    assert week.start == pd.Timestamp("2017-01-23", tz=TZ)
    assert week.notes == []
    tr = week.trace
    assert set(tr["ev"]) == {0, 1, 2}
    assert list(dict.fromkeys(tr["user_type"])) == ["standard", "early", "overtime"]
    first = pd.Timestamp(tr.iloc[0]["timestamp"])
    assert first == week.start and first.day_name() == "Monday"
    # every simulated hour is an evaluation hour
    pos = prices.series.index.get_indexer(pd.DatetimeIndex(pd.to_datetime(tr["timestamp"], utc=True)).tz_convert(TZ))
    assert (pos >= 0).all() and not prices.is_train[pos].any()


def test_trace_is_continuous_and_priced(week, prices):
    p = prices.prices_usd_per_mwh
    start = prices.series.index.get_loc(week.start)
    for (ev, c), d in week.trace.groupby(["ev", "controller"]):
        d = d.sort_values("hour")
        assert d["hour"].tolist() == list(range(len(d)))
        np.testing.assert_allclose(d["soc"].to_numpy()[1:], d["soc_end"].to_numpy()[:-1], atol=1e-12)
        np.testing.assert_allclose(d["price"].to_numpy(), p[start + d["hour"].to_numpy()])
        drive = d[~d["plugged"]]
        assert (drive["action"] == 0).all() and (drive["power_kw"] == 0).all()
        assert (d["power_kw"] == d["action"] * 60.0).all()
        assert d["soc"].between(0, 1).all() and d["soc_end"].between(0, 1).all()


def test_week_energy_balance(week, cfg):
    """SoC change = eta * sum(energy in while plugged) - driving consumption (fractions and kWh)."""
    eta, cons, cap = cfg.battery.efficiency, cfg.battery.driving_consumption_per_h, cfg.battery.capacity_kwh
    for (ev, c), d in week.trace.groupby(["ev", "controller"]):
        d = d.sort_values("hour")
        tot = week.costs[(week.costs.ev == ev) & (week.costs.controller == c)].iloc[0]
        plugged = d[d["plugged"]]
        driving_h = int((~d["plugged"]).sum())
        assert driving_h == tot["driving_hours"] > 0
        dsoc = d["soc_end"].iloc[-1] - d["soc"].iloc[0]
        shortfall = tot["driving_shortfall_soc"]
        assert dsoc == pytest.approx(eta * plugged["action"].sum() - cons * driving_h + shortfall, abs=1e-9)
        assert cap * dsoc == pytest.approx(
            eta * plugged["energy_kwh"].sum() - cons * cap * driving_h + cap * shortfall, abs=1e-6
        )
        # week totals are the sums of the hourly trace
        assert tot["cost_usd"] == pytest.approx(d["cost_usd"].sum(), abs=1e-9)
        assert tot["energy_charged_kwh"] == pytest.approx(plugged["energy_kwh"].clip(lower=0).sum(), abs=1e-9)
        assert tot["soc_end"] == pytest.approx(d["soc_end"].iloc[-1], abs=1e-12)


def test_same_itineraries_for_every_controller_and_optimal_wins(week):
    tr = week.trace
    shape = {c: d[["ev", "hour", "place", "plugged"]].reset_index(drop=True) for c, d in tr.groupby("controller")}
    ref = shape["optimal"]
    for c, s in shape.items():
        pd.testing.assert_frame_equal(s, ref)
    rewards = week.costs.pivot_table(index="ev", columns="controller", values="reward")
    # the first session starts from the same SoC for everyone: there optimal >= all; over the
    # week every session is optimised from its arrival SoC, which still beats the others in sum here
    assert (rewards["optimal"] >= rewards["uncontrolled"]).all()
    assert (rewards["optimal"] >= rewards["random"]).all()
    table = cost_table(week)
    assert list(table.columns) == week.controllers and len(table) == 3


def test_uncontrolled_week_charges_to_target_only(week):
    u = week.trace[(week.trace.controller == "uncontrolled") & week.trace.plugged]
    assert (u["action"] >= 0).all()
    assert u["soc_end"].max() <= 0.95 + 1e-12  # never above the largest SoC_d


def test_fallback_week_when_no_full_evaluation_week(cfg):
    p = synthetic_prices(days=120, train_last=26)  # eval days: 27..end of month, never 8 in a row
    start, notes = choose_week_start(p, cfg.prices.history_h)
    assert start.day_of_week == 0
    assert notes and "training days" in notes[0]


def test_write_week_outputs(week, tmp_path):
    paths = write_week(week, tmp_path, main_controller="random")
    names = {p.name for p in paths}
    assert {"trace.csv", "costs.csv", "week.png", "ev0_standard.png", "ev1_early.png", "ev2_overtime.png"} <= names
    tr = pd.read_csv(tmp_path / "trace.csv")
    for col in ("ev", "hour", "timestamp", "place", "plugged", "soc", "action", "power_kw", "price"):
        assert col in tr.columns
    assert (tmp_path / "week.png").stat().st_size > 20_000

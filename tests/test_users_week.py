"""Week itineraries (docs/model.md §3, paper Fig. 6 set-up): Monday start, place order, driving."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from fedcharge.config import BatteryConfig
from fedcharge.prices.data import PriceData
from fedcharge.users import WeekItinerary, week_itinerary, week_start_days
from helpers import paper_config
from synthetic import TZ
from synthetic import synthetic_prices as _synthetic_prices

CFG = paper_config()
USERS = CFG.users
TYPES = {t.name: t for t in USERS.types}


def synthetic_prices(start="2017-01-01", end="2017-06-20") -> PriceData:
    return _synthetic_prices(start, end, trend=0.0)


PRICES = synthetic_prices()
IDX = PRICES.series.index
EXPECTED_PLACES = ["home"] + ["office", "home"] * 5 + ["public", "home"] * 2


def week(name="standard", start="2017-01-23", seed=0, battery=None, **kw) -> WeekItinerary:
    return week_itinerary(
        TYPES[name], USERS, battery or CFG.battery, start, PRICES, np.random.default_rng(seed), **kw
    )


@pytest.mark.parametrize("name", ["standard", "early", "overtime"])
def test_week_structure(name):
    for seed in range(20):
        w = week(name, seed=seed)
        assert w.start_h == IDX.get_loc(pd.Timestamp("2017-01-23 00:00", tz=TZ))
        assert pd.Timestamp(w.start_time).day_name() == "Monday"
        assert [s.place for s in w.plugged] == EXPECTED_PLACES
        assert len(w.sessions) == 15 and len(w.driving) == 14
        kinds = [s.kind for s in w.segments]
        assert kinds == ["plugged", "driving"] * 14 + ["plugged"]
        # contiguous, non-overlapping, in order
        for a, b in zip(w.segments, w.segments[1:]):
            assert a.end_h == b.start_h
        assert w.segments[0].start_h == w.start_h and w.segments[-1].end_h == w.end_h
        assert all(s.duration_h >= USERS.min_session_h for s in w.plugged)
        assert all(s.duration_h >= 1 for s in w.driving)
        # office on day d of Mon..Fri, public on Sat/Sun; last home departure on the next Monday
        away = [s for s in w.plugged if s.place != "home"]
        for d, seg in enumerate(away):
            day = IDX[seg.start_h].normalize()
            assert (day - pd.Timestamp("2017-01-23", tz=TZ)).days == d
        last = IDX[w.end_h]
        assert last.day_name() == "Monday" and last.day == 30 and 3 <= last.hour <= 16


def test_week_sessions_match_segments_and_prices():
    w = week("early", seed=5)
    p = PRICES.prices_usd_per_mwh
    for k, seg in enumerate(w.plugged):
        s = w.sessions[k]
        assert seg.session_index == k
        assert (s.arrival_h, s.departure_h, s.place) == (seg.start_h, seg.end_h, seg.place)
        assert s.arrival_h <= s.anxious_h <= s.departure_h
        assert 1 <= s.departure_h - s.anxious_h <= 2 or s.anxious_h == s.arrival_h
        assert 0.85 <= s.soc_departure <= 0.90 and 6 <= s.d2 <= 12
        assert s.history_h == 23
        np.testing.assert_array_equal(s.prices_usd_per_mwh, p[s.arrival_h - 23 : s.departure_h])
        assert s.soc_arrival == w.initial_soc
        assert pd.Timestamp(s.start_time) == IDX[s.arrival_h]
    assert 0.0 <= w.initial_soc <= 0.95


def test_driving_consumption():
    w = week("overtime", seed=1)
    for seg in w.driving:
        assert seg.soc_used == pytest.approx(0.05 * seg.duration_h)
        assert seg.place == "" and seg.session_index == -1
    assert all(seg.soc_used == 0.0 for seg in w.plugged)
    w2 = week("overtime", seed=1, battery=BatteryConfig(driving_consumption_per_h=0.1))
    assert [s.soc_used for s in w2.driving] == pytest.approx([0.1 * s.duration_h for s in w2.driving])
    # a week simulation: SoC at arrival of session k = SoC at departure of k-1 minus the drive
    assert w.arrival_soc(0, 0.123) == w.initial_soc
    d0 = w.drive_after(0)
    assert w.arrival_soc(1, 0.8) == pytest.approx(0.8 - d0.soc_used)
    assert w.arrival_soc(1, 0.01) == 0.0
    assert w.drive_after(14) is None
    s1 = w.session_with_soc(1, 0.42)
    assert s1.soc_arrival == 0.42 and s1.departure_h == w.sessions[1].departure_h
    with pytest.raises(IndexError):
        w.drive_after(99)


def test_week_is_seeded():
    a, b, c = week(seed=3), week(seed=3), week(seed=4)
    assert a.segments == b.segments
    assert [s.to_dict() for s in a.sessions] == [s.to_dict() for s in b.sessions]
    assert a.segments != c.segments


def test_week_start_forms_and_errors():
    days = PRICES.days("all")
    k = [d.date() for d in days].index(pd.Timestamp("2017-01-23").date())
    assert week(start=k, seed=2).segments == week(start="2017-01-23", seed=2).segments
    assert week(start=pd.Timestamp("2017-01-23 15:00", tz=TZ), seed=2).start_h == week(seed=2).start_h
    with pytest.raises(ValueError, match="Monday"):
        week(start="2017-01-24")
    with pytest.raises(ValueError, match="does not fit"):
        week(start="2017-06-19")
    with pytest.raises(ValueError, match="history"):
        week(start="2017-01-02", history_h=48)
    with pytest.raises(ValueError, match="outside"):
        week(start=10_000)


def test_week_across_dst():
    """The week of 2017-03-06 .. 03-13 spans the 23-hour day; sessions stay consistent."""
    w = week("standard", start="2017-03-06", seed=0)
    sunday_evening = [s for s in w.plugged if IDX[s.start_h].day == 11 and s.place == "home"][0]
    wall = (IDX[sunday_evening.end_h].tz_localize(None) - IDX[sunday_evening.start_h].tz_localize(None))
    assert sunday_evening.duration_h == wall / pd.Timedelta(hours=1) - 1


def test_week_time_statistics():
    """Departures keep the table; arrivals pushed to >= previous departure + 1 h come later."""
    home_dep, office_dep, office_arr, drives = [], [], [], []
    for seed in range(150):
        w = week("standard", start="2017-05-22", seed=seed)
        for s in w.plugged[1:-1]:
            if s.place == "home":
                home_dep.append(IDX[s.end_h].hour)
            elif s.place == "office":
                office_arr.append(IDX[s.start_h].hour)
                office_dep.append(IDX[s.end_h].hour)
        drives += [d.duration_h for d in w.driving]
    assert np.mean(home_dep) == pytest.approx(9.1, abs=0.15)
    assert np.std(home_dep) == pytest.approx(np.hypot(1.3, np.sqrt(1 / 12)), abs=0.15)
    assert np.mean(office_dep) == pytest.approx(18.4, abs=0.15)
    # table: leave home 9.1 (1.3), reach the office 9.8 (1.9): about half the commutes are pushed
    assert np.mean(office_arr) == pytest.approx(10.9, abs=0.25)
    assert min(drives) == 1
    assert 0.45 < np.mean(np.array(drives) == 1) < 0.65


def test_week_start_days():
    eval_weeks = week_start_days(PRICES, "eval")
    assert [d.date().isoformat() for d in eval_weeks] == ["2017-01-23", "2017-05-22"]
    train_weeks = week_start_days(PRICES, "train")
    assert [d.date().isoformat() for d in train_weeks][:2] == ["2017-01-02", "2017-01-09"]
    assert all(d.day_name() == "Monday" for d in week_start_days(PRICES, "all"))

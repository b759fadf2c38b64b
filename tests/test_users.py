"""Session sampler (docs/model.md §3): trip-time statistics, place rule, split rule, DST, ranges."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy.stats import norm

from fedcharge.config import PlaceTimes, UsersConfig
from fedcharge.users import (
    PLACES,
    MixtureSampler,
    SessionSampler,
    WallClock,
    draw_trip_times,
    is_overnight,
    with_arrival_soc,
)
from helpers import paper_config
from synthetic import TZ, synthetic_prices  # noqa: E402

CFG = paper_config()
USERS = CFG.users
TYPES = {t.name: t for t in USERS.types}




PRICES = synthetic_prices()
NAIVE = PRICES.series.index.tz_localize(None)


def _clock_times(sessions, pt: PlaceTimes) -> tuple[np.ndarray, np.ndarray]:
    """Arrival / departure as wall-clock hours after the arrival day's midnight.

    The arrival day is the one that puts the arrival closest to the table mean (an
    overtime home arrival at 00:30 belongs to the previous evening).
    """
    ta = NAIVE[[s.arrival_h for s in sessions]]
    td = NAIVE[[s.departure_h for s in sessions]]
    ref = ta.normalize()
    hours = np.asarray(ta.hour)
    prev = hours < pt.arrival_mean_h - 12.0
    ref = ref - pd.to_timedelta(prev.astype(int), unit="D")
    a = np.asarray((ta - ref) / pd.Timedelta(hours=1), dtype=float)
    d = np.asarray((td - ref) / pd.Timedelta(hours=1), dtype=float)
    return a, d


def _expected_rounded(pt: PlaceTimes, min_s: int = 2) -> tuple[float, float, float, float]:
    """Exact mean/std of round(arrival), round(departure) given duration >= min_s (1-h grid)."""
    i = np.arange(-48, 96)
    pa = norm.cdf((i + 0.5 - pt.arrival_mean_h) / pt.arrival_std_h) - norm.cdf(
        (i - 0.5 - pt.arrival_mean_h) / pt.arrival_std_h
    )
    pdp = norm.cdf((i + 0.5 - pt.departure_mean_h) / pt.departure_std_h) - norm.cdf(
        (i - 0.5 - pt.departure_mean_h) / pt.departure_std_h
    )
    shift = 24 if is_overnight(pt) else 0
    joint = pa[:, None] * pdp[None, :] * ((i[None, :] + shift - i[:, None]) >= min_s)
    joint /= joint.sum()
    ma, md = (joint.sum(1) * i).sum(), (joint.sum(0) * i).sum()
    sa = np.sqrt((joint.sum(1) * (i - ma) ** 2).sum())
    sd = np.sqrt((joint.sum(0) * (i - md) ** 2).sum())
    return ma, sa, md + shift, sd


@pytest.fixture(scope="module")
def train_sessions():
    out = {}
    for name, t in TYPES.items():
        out[name] = SessionSampler(t, USERS, PRICES, "train").sample_many(20_000, np.random.default_rng(11))
    return out


@pytest.fixture(scope="module")
def eval_sessions():
    out = {}
    for name, t in TYPES.items():
        out[name] = SessionSampler(t, USERS, PRICES, "eval").sample_many(4_000, np.random.default_rng(12))
    return out


def test_synthetic_series_has_the_paper_split():
    assert len(PRICES.series) == 4079  # 170 days * 24 - 1 (DST)
    assert len(PRICES.days("train")) == 119 and len(PRICES.days("eval")) == 51


def test_seeded_determinism():
    s = SessionSampler(TYPES["standard"], USERS, PRICES, "train")
    a = [x.to_dict() for x in s.sample_many(50, np.random.default_rng(3))]
    b = [x.to_dict() for x in s.sample_many(50, np.random.default_rng(3))]
    c = [x.to_dict() for x in s.sample_many(50, np.random.default_rng(4))]
    assert a == b
    assert a != c
    one = s.sample(np.random.default_rng(3))
    assert one.to_dict() == s.sample(np.random.default_rng(3)).to_dict()


@pytest.mark.parametrize("name", ["standard", "early", "overtime"])
def test_trip_time_statistics_match_the_table(train_sessions, name):
    """Means and stds per place, after rounding and the >= 2 h rule, match the table exactly computed."""
    t = TYPES[name]
    for place in PLACES:
        pt = t.place(place)
        ss = [s for s in train_sessions[name] if s.place == place]
        assert len(ss) > 2_000
        a, d = _clock_times(ss, pt)
        ma, sa, md, sd = _expected_rounded(pt, USERS.min_session_h)
        n = len(ss)
        tol_a = 4 * sa / np.sqrt(n) + 0.02
        tol_d = 4 * sd / np.sqrt(n) + 0.02
        assert abs(a.mean() - ma) < tol_a, (place, a.mean(), ma)
        assert abs(d.mean() - md) < tol_d, (place, d.mean(), md)
        assert abs(a.std() - sa) < 3 * tol_a, (place, a.std(), sa)
        assert abs(d.std() - sd) < 3 * tol_d, (place, d.std(), sd)
        if place != "public":  # the 2-h rule is small here: the raw table nearly holds
            assert abs(a.mean() - pt.arrival_mean_h) < 0.1
            assert abs(d.mean() - pt.departure_mean_h - (24 if place == "home" else 0)) < 0.1
            assert abs(a.std() - np.hypot(pt.arrival_std_h, np.sqrt(1 / 12))) < 0.1
    # home departures are the next morning
    home = [s for s in train_sessions[name] if s.place == "home"]
    dep_hours = NAIVE[[s.departure_h for s in home]].hour
    assert np.mean(np.abs(dep_hours - t.home.departure_mean_h) < 5) > 0.99


def test_public_rejection_shifts_times_as_computed():
    """The 2-h minimum conditions public times: arrival 11.6 -> 11.30, departure 15.6 -> 15.94."""
    ma, sa, md, sd = _expected_rounded(TYPES["standard"].public)
    assert ma == pytest.approx(11.30, abs=0.01)
    assert md == pytest.approx(15.94, abs=0.01)


def test_sessions_last_at_least_min_hours(train_sessions, eval_sessions):
    for group in (train_sessions, eval_sessions):
        for ss in group.values():
            dur = np.array([s.duration_h for s in ss])
            assert dur.min() >= 2
            assert dur.max() <= 36


def test_weekday_weekend_place_rule(train_sessions):
    for ss in train_sessions.values():
        for place in ("office", "public"):
            dows = NAIVE[[s.arrival_h for s in ss if s.place == place]].day_of_week
            if place == "office":
                assert dows.max() <= 4
            else:
                assert dows.min() >= 5
        places = [s.place for s in ss]
        share_home = places.count("home") / len(places)
        assert 0.42 < share_home < 0.58
        assert places.count("office") > places.count("public") > 0
        # an arrival on a weekday evening at home, or a weekend home day, both happen
        home_dows = NAIVE[[s.arrival_h for s in ss if s.place == "home"]].day_of_week
        assert set(home_dows) == set(range(7))


def test_train_sessions_never_touch_eval_hours(train_sessions):
    is_train = PRICES.is_train
    for ss in train_sessions.values():
        for s in ss:
            lo = s.arrival_h - s.history_h
            assert lo >= 0
            assert is_train[lo : s.departure_h].all()


def test_eval_sessions_in_eval_hours_history_may_be_train(eval_sessions):
    is_train = PRICES.is_train
    history_in_train = 0
    for ss in eval_sessions.values():
        for s in ss:
            assert s.arrival_h >= s.history_h
            assert not is_train[s.arrival_h : s.departure_h].any()
            history_in_train += bool(is_train[s.arrival_h - s.history_h : s.arrival_h].any())
            assert PRICES.series.index[s.arrival_h].day >= 21
    assert history_in_train > 100  # eval sessions on day 21 look back into day 20


def test_all_split_and_history_exists():
    s = SessionSampler(TYPES["early"], USERS, PRICES, "all", history_h=47)
    ss = s.sample_many(3_000, np.random.default_rng(0))
    assert min(x.arrival_h for x in ss) >= 47
    assert all(x.history_h == 47 for x in ss)
    assert any(PRICES.is_train[x.arrival_h] for x in ss) and any(not PRICES.is_train[x.arrival_h] for x in ss)


def test_anxious_time_soc_and_d2_ranges(train_sessions):
    for name, ss in train_sessions.items():
        t = TYPES[name]
        ta = np.array([s.arrival_h for s in ss])
        td = np.array([s.departure_h for s in ss])
        tx = np.array([s.anxious_h for s in ss])
        assert (tx >= ta).all() and (tx <= td).all()
        lead = td - tx
        unclipped = tx > ta
        lo, hi = t.anxious_duration_h
        assert set(lead[unclipped]) <= set(range(int(lo), int(hi) + 1))
        assert set(lead[unclipped]) == set(range(int(lo), int(hi) + 1))
        assert ((lead[~unclipped] == td[~unclipped] - ta[~unclipped])).all()
        d2 = np.array([s.d2 for s in ss])
        assert d2.min() >= 6.0 and d2.max() <= 12.0
        assert d2.mean() == pytest.approx(9.0, abs=0.03)
        assert d2.std() == pytest.approx(1.0, abs=0.03)
        soc0 = np.array([s.soc_arrival for s in ss])
        assert soc0.min() >= 0.0 and soc0.max() <= 0.95
        assert soc0.mean() == pytest.approx(0.475, abs=0.01)
        socd = np.array([s.soc_departure for s in ss])
        assert socd.min() >= t.soc_departure[0] and socd.max() <= t.soc_departure[1]
        assert socd.mean() == pytest.approx(np.mean(t.soc_departure), abs=0.005)


def test_session_price_window_and_start_time(train_sessions):
    p = PRICES.prices_usd_per_mwh
    for s in train_sessions["standard"][:500]:
        assert s.history_h == 23
        np.testing.assert_array_equal(s.prices_usd_per_mwh, p[s.arrival_h - 23 : s.departure_h])
        np.testing.assert_array_equal(s.session_prices_usd_per_mwh, p[s.arrival_h : s.departure_h])
        ts = pd.Timestamp(s.start_time)
        assert ts == PRICES.series.index[s.arrival_h]
        assert s.user_type == "standard"


def test_wall_clock_dst():
    idx = PRICES.series.index
    clock = WallClock(idx)
    row = clock.day_row(pd.Timestamp("2017-03-12"))
    pos = clock.lookup(row * 24 + np.arange(24))
    hours = idx[pos].hour
    assert list(hours[:4]) == [0, 1, 3, 3]  # 02:00 does not exist: shift forward to 03:00
    assert list(hours[4:]) == list(range(4, 24))
    # fall back: 01:00 twice; the first (daylight time) is taken
    fall = pd.date_range("2017-11-04", "2017-11-07", freq="h", tz=TZ, inclusive="left")
    c2 = WallClock(fall)
    r = c2.day_row(pd.Timestamp("2017-11-05", tz=TZ))
    p = c2.lookup(r * 24 + np.arange(4))
    assert list(fall[p].hour) == [0, 1, 2, 3]
    assert fall[p[1]].utcoffset() == pd.Timedelta(hours=-7)
    assert p[2] - p[1] == 2  # real hours: 01:00 PDT -> 01:00 PST -> 02:00 PST
    assert clock.lookup(-1) == -1 and clock.lookup(10**6) == -1


def test_sessions_across_dst_night_are_one_real_hour_shorter():
    s = SessionSampler(TYPES["standard"], USERS, PRICES, "train")
    ss = s.sample_many(20_000, np.random.default_rng(8))
    dst_start = PRICES.series.index.get_loc(pd.Timestamp("2017-03-12 03:00", tz=TZ))
    crossing = [x for x in ss if x.arrival_h < dst_start <= x.departure_h - 1]
    assert len(crossing) > 20
    for x in crossing:
        wall = (NAIVE[x.departure_h] - NAIVE[x.arrival_h]) / pd.Timedelta(hours=1)
        assert x.duration_h == wall - 1


def test_place_weights_and_next_day_option():
    t = TYPES["standard"]
    only_office = SessionSampler(t, USERS, PRICES, "train", weekday_weights={"office": 1.0})
    ss = only_office.sample_many(2_000, np.random.default_rng(0))
    wd = [x for x in ss if NAIVE[x.arrival_h].day_of_week < 5]
    assert wd and all(x.place == "office" for x in wd)
    pub = {"public": 1.0}
    per_draw = SessionSampler(t, USERS, PRICES, "train", weekday_weights=pub, weekend_weights=pub, next_day="draw")
    ss = per_draw.sample_many(3_000, np.random.default_rng(0))
    assert all(x.place == "public" for x in ss)
    overnight = [x for x in ss if x.duration_h > 12]
    assert 0.02 < len(overnight) / len(ss) < 0.08  # ~4 % of public draws leave "before" arriving
    default = SessionSampler(t, USERS, PRICES, "train", weekday_weights=pub, weekend_weights=pub)
    assert max(x.duration_h for x in default.sample_many(3_000, np.random.default_rng(0))) <= 12


def test_bad_arguments():
    t = TYPES["standard"]
    with pytest.raises(ValueError, match="split"):
        SessionSampler(t, USERS, PRICES, "test")
    with pytest.raises(ValueError, match="unknown place"):
        SessionSampler(t, USERS, PRICES, weekday_weights={"gym": 1.0})
    with pytest.raises(ValueError, match="positive sum"):
        SessionSampler(t, USERS, PRICES, weekend_weights={"home": 0.0})
    short = synthetic_prices("2017-01-01", "2017-01-02")  # one day: no room for 23 h of history + session
    with pytest.raises(ValueError, match="no valid"):
        SessionSampler(t, USERS, short, "train").sample(np.random.default_rng(0))
    only_train = synthetic_prices("2017-01-01", "2017-01-10")
    with pytest.raises(ValueError, match="no eval days"):
        SessionSampler(t, USERS, only_train, "eval")


def test_min_session_config_is_honoured():
    users = UsersConfig(min_session_h=6)
    s = SessionSampler(users.types[0], users, PRICES, "train")
    assert min(x.duration_h for x in s.sample_many(2_000, np.random.default_rng(1))) >= 6


def test_mixture_sampler_pools_types_uniformly():
    samplers = [SessionSampler(t, USERS, PRICES, "train") for t in USERS.types]
    mix = MixtureSampler(samplers)
    assert mix.prices is PRICES
    ss = mix.sample_many(3_000, np.random.default_rng(2))
    counts = {n: sum(x.user_type == n for x in ss) for n in TYPES}
    assert all(900 < c < 1100 for c in counts.values()), counts
    assert [x.to_dict() for x in mix.sample_many(20, np.random.default_rng(5))] == [
        x.to_dict() for x in mix.sample_many(20, np.random.default_rng(5))
    ]
    with pytest.raises(ValueError):
        MixtureSampler([])


def test_with_arrival_soc():
    s = SessionSampler(TYPES["early"], USERS, PRICES).sample(np.random.default_rng(0))
    s2 = with_arrival_soc(s, 0.3)
    assert s2.soc_arrival == 0.3 and s.soc_arrival != 0.3
    assert s2.departure_h == s.departure_h and s2.d2 == s.d2
    assert with_arrival_soc(s, -0.1).soc_arrival == 0.0


def test_draw_trip_times():
    pt = TYPES["overtime"].home
    a, d = draw_trip_times(pt, 10_000, np.random.default_rng(0))
    assert a.dtype == np.int64 and a.size == d.size == 10_000
    assert (d - a >= 2).all()
    assert d.mean() == pytest.approx(24 + 10.8, abs=0.05)
    assert a.mean() == pytest.approx(22.5, abs=0.05)

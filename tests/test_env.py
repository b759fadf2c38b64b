"""EVChargingEnv: the MDP worked out by hand, projection, checks, the state's features."""

from __future__ import annotations

import math
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fedcharge.config import Config
from fedcharge.env import ENV_ID, EVChargingEnv, Session
from helpers import paper_config, paper_config_from
from synthetic import ListSampler
from synthetic import paper_anxiety_soc as anxiety_soc

ETA = 0.98


def small_cfg(history_h: int = 2) -> Config:
    cfg = paper_config()
    cfg.prices.history_h = history_h
    return cfg


def random_session(rng: np.random.Generator, n: int) -> Session:
    T = int(rng.integers(2, 16))
    return Session(
        arrival_h=0,
        departure_h=T,
        anxious_h=int(rng.integers(0, T + 1)),
        soc_arrival=float(rng.uniform(0, 0.95)),
        soc_departure=float(rng.uniform(0.85, 0.95)),
        d2=float(np.clip(rng.normal(9, 1), 6, 12)),
        prices_usd_per_mwh=rng.normal(25, 40, n + T),
    )


HAND = Session(
    arrival_h=100,
    departure_h=104,
    anxious_h=102,
    soc_arrival=0.5,
    soc_departure=0.9,
    d2=9.0,
    prices_usd_per_mwh=np.array([10.0, 20.0, 30.0, 40.0, 50.0, 60.0]),
)


def make_hand_env() -> EVChargingEnv:
    return EVChargingEnv(small_cfg(2), ListSampler([HAND]), price_mean_usd_per_mwh=25.0, price_std_usd_per_mwh=10.0)


def test_session_worked_by_hand():
    env = make_hand_env()
    obs, _ = env.reset(seed=0, options={"session": HAND})
    # prices psi_{t-2..t} = 10, 20, 30 normalised with mean 25, std 10
    np.testing.assert_allclose(obs[:3], [-1.5, -0.5, 0.5], rtol=0, atol=1e-7)
    np.testing.assert_allclose(obs[3:], [4 / 24, 2 / 24, 0.5, 0.0, 0.9], rtol=0, atol=1e-7)

    actions = [0.2, -0.1, 0.2, 0.2]
    socx2 = 0.9 * (math.exp(-9 * 2 / 4) - 1) / (math.exp(-9) - 1)  # 0.890112...
    socx3 = 0.9 * (math.exp(-9 * 3 / 4) - 1) / (math.exp(-9) - 1)  # 0.899056...
    expected_soc = [0.5 + 0.98 * 0.2, 0.696 - 0.098, 0.598 + 0.196, 0.794 + 0.196]
    expected_price = [-8 * 3.0 * 0.2, -8 * 4.0 * -0.1, -8 * 5.0 * 0.2, -8 * 6.0 * 0.2]
    expected_anx = [0.0, 0.0, -15 * (socx2 - 0.598), -15 * (socx3 - 0.794)]
    assert socx2 == pytest.approx(0.8901118, abs=1e-6)
    total = 0.0
    for i, a in enumerate(actions):
        obs, r, term, trunc, info = env.step(np.array([a], dtype=np.float64))
        assert info["soc"] == pytest.approx(expected_soc[i], abs=1e-12)
        assert info["reward_price"] == pytest.approx(expected_price[i], abs=1e-12)
        assert info["reward_anxiety"] == pytest.approx(expected_anx[i], abs=1e-12)
        assert info["reward_departure"] == 0.0  # final SoC 0.99 > SoC_d 0.9
        assert r == info["reward_price"] + info["reward_anxiety"] + info["reward_departure"]
        assert info["price_usd_per_mwh"] == [30.0, 40.0, 50.0, 60.0][i]
        assert info["energy_kwh"] == pytest.approx(a * 60.0)
        assert info["cost_usd"] == pytest.approx([30.0, 40.0, 50.0, 60.0][i] * a * 60.0 / 1000)
        assert term == (i == 3) and not trunc
        total += r
    assert total == pytest.approx(sum(expected_price) + sum(expected_anx), abs=1e-12)
    # terminal observation: no time left, SoC_x(t_d) = d_1, last price window repeated
    np.testing.assert_allclose(obs[:3], [1.5, 2.5, 3.5], atol=1e-6)
    np.testing.assert_allclose(obs[3:], [0.0, 0.0, 0.99, 0.9, 0.9], atol=1e-6)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.array([0.0]))


def test_departure_penalty_on_last_step():
    env = make_hand_env()
    env.reset(options={"session": HAND})
    parts = [env.step(np.array([0.0]))[4] for _ in range(4)]
    # SoC stays 0.5: departure penalty 35 * (0.9 - 0.5) on the last step only
    assert [p["reward_departure"] for p in parts[:3]] == [0.0, 0.0, 0.0]
    assert parts[3]["reward_departure"] == pytest.approx(-35 * 0.4, abs=1e-12)
    assert parts[2]["reward_anxiety"] == pytest.approx(-15 * (anxiety_soc(2, 0, 4, 0.9, 9.0) - 0.5))


def test_anxiety_curve_endpoints_and_monotone():
    t = np.linspace(3, 11, 401)
    for d2 in (6.0, 9.0, 12.0):
        curve = anxiety_soc(t, 3, 11, 0.9, d2)
        assert curve[0] == pytest.approx(0.0, abs=1e-15)
        assert curve[-1] == pytest.approx(0.9, abs=1e-12)
        assert np.all(np.diff(curve) > 0)
    # larger d2 -> higher expected SoC mid-session (paper)
    assert anxiety_soc(7, 3, 11, 0.9, 12.0) > anxiety_soc(7, 3, 11, 0.9, 6.0)


@pytest.mark.parametrize(
    "soc0, action, applied, soc1",
    [
        (0.95, 0.2, 0.05 / ETA, 1.0),  # full: only what fits
        (1.0, 0.2, 0.0, 1.0),
        (0.05, -0.2, -0.05 / ETA, 0.0),  # empty: only what is there
        (0.0, -0.2, 0.0, 0.0),
        (0.5, 0.7, 0.2, 0.5 + ETA * 0.2),  # action box
        (0.5, -3.0, -0.2, 0.5 - ETA * 0.2),
    ],
)
def test_projection(soc0, action, applied, soc1):
    s = Session(0, 3, 3, soc0, 0.9, 9.0, np.full(5, 20.0))
    env = EVChargingEnv(small_cfg(2), ListSampler([s]), 20.0, 5.0)
    env.reset(options={"session": s})
    _, r, _, _, info = env.step(np.array([action]))
    assert info["action_applied"] == pytest.approx(applied, abs=1e-15)
    assert info["soc"] == pytest.approx(soc1, abs=1e-15)
    assert info["action_projected"] == (not math.isclose(action, applied, abs_tol=0))
    assert info["reward_price"] == pytest.approx(-8 * 2.0 * applied, abs=1e-12)
    assert 0.0 <= info["soc"] <= 1.0


@pytest.mark.parametrize("bad", [np.array([np.nan]), np.array([np.inf]), np.array([0.1, 0.1]), np.zeros((1, 1))])
def test_bad_actions_raise(bad):
    env = make_hand_env()
    env.reset(options={"session": HAND})
    with pytest.raises(ValueError, match="action"):
        env.step(bad)


def test_session_validation():
    p = np.zeros(10)
    with pytest.raises(ValueError, match="departure_h"):
        Session(5, 5, 5, 0.5, 0.9, 9.0, p)
    with pytest.raises(ValueError, match="anxious_h"):
        Session(0, 4, 5, 0.5, 0.9, 9.0, p)
    with pytest.raises(ValueError, match="soc_arrival"):
        Session(0, 4, 2, 1.5, 0.9, 9.0, p)
    with pytest.raises(ValueError, match="NaN"):
        Session(0, 4, 2, 0.5, 0.9, 9.0, np.array([np.nan] * 10))
    env = EVChargingEnv(small_cfg(5), ListSampler([HAND]), 0.0, 1.0)
    with pytest.raises(ValueError, match="history"):
        env.reset(options={"session": HAND})  # HAND carries 2 h, the state needs 5


def test_session_roundtrip_dict():
    assert Session.from_dict(HAND.to_dict()).to_dict() == HAND.to_dict()


def test_env_checker():
    from gymnasium.utils.env_checker import check_env as gym_check

    rng = np.random.default_rng(1)
    gym_check(EVChargingEnv(paper_config(), ListSampler([random_session(rng, 23) for _ in range(20)]), 25.0, 40.0),
              skip_render_check=True)


def test_stable_baselines3_env_checker():
    """Stable-Baselines3's checker, where the ``bench`` extra installed it."""
    sb3 = pytest.importorskip("stable_baselines3.common.env_checker", reason="SB3 is in the bench extra")
    rng = np.random.default_rng(1)
    sessions = [random_session(rng, 23) for _ in range(20)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # SB3 advises a symmetric [-1, 1] box; ours is the paper's
        sb3.check_env(EVChargingEnv(paper_config(), ListSampler(sessions), 25.0, 40.0), warn=True)


def test_import_fedcharge_registers_the_env_and_gym_make_plays_it():
    """A fresh interpreter: ``import fedcharge`` alone registers the id; gym.make builds the default
    config's env and a seeded reset is reproducible."""
    code = (
        "import gymnasium as gym, fedcharge, numpy as np\n"
        "assert 'fedcharge/EVCharging-v0' in gym.registry\n"
        "e = gym.make('fedcharge/EVCharging-v0')\n"
        "o1, _ = e.reset(seed=3); o2, _ = e.reset(seed=3)\n"
        "assert np.array_equal(o1, o2) and o1.shape == (20,)\n"
        "o, r, term, trunc, info = e.step(np.array([0.1], dtype=np.float32))\n"
        "print(type(e.unwrapped).__name__, e.unwrapped.session.user_type in ('standard', 'early', 'overtime'), "
        "np.isfinite(r))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["EVChargingEnv", "True", "True"]
    assert gym.spec(ENV_ID).entry_point == "fedcharge.env.factory:make_env"


def test_observation_and_action_spaces():
    env = EVChargingEnv(paper_config(), ListSampler([random_session(np.random.default_rng(0), 23)]), 0.0, 1.0)
    assert env.observation_space.shape == (29,)  # n + 6 with n = 23
    assert env.action_space.low[0] == np.float32(-0.2) and env.action_space.high[0] == np.float32(0.2)


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    actions=st.lists(st.floats(-5, 5, allow_nan=False, allow_infinity=False), min_size=20, max_size=20),
)
def test_property_soc_bounded_and_parts_sum(seed, actions):
    rng = np.random.default_rng(seed)
    s = random_session(rng, 2)
    env = EVChargingEnv(small_cfg(2), ListSampler([s]), 25.0, 40.0)
    env.reset(options={"session": s})
    for a in actions:
        _, r, term, _, info = env.step(np.array([a]))
        assert 0.0 <= info["soc"] <= 1.0
        assert -0.2 <= info["action_applied"] <= 0.2
        assert r == info["reward_price"] + info["reward_anxiety"] + info["reward_departure"]
        assert info["reward_anxiety"] <= 0 and info["reward_departure"] <= 0
        if term:
            break


def test_hour_of_day_features_optional():
    cfg = small_cfg(2)
    cfg.observation.hour_of_day = True
    s = Session(0, 8, 8, 0.5, 0.9, 9.0, np.full(10, 20.0), start_time="2017-01-02T18:00:00-08:00")
    env = EVChargingEnv(cfg, ListSampler([s]), 20.0, 5.0)
    assert env.observation_space.shape == (2 + 8,)  # n + 6 + sin/cos
    obs, _ = env.reset(options={"session": s})
    np.testing.assert_allclose(obs[-2:], [-1.0, 0.0], atol=1e-6)  # 18:00
    for _ in range(6):
        obs, *_ = env.step(np.array([0.0]))
    np.testing.assert_allclose(obs[-2:], [0.0, 1.0], atol=1e-6)  # midnight
    obs, *_ = env.step(np.array([0.0]))
    np.testing.assert_allclose(obs[-2:], [np.sin(np.pi / 12), np.cos(np.pi / 12)], atol=1e-6)  # 01:00
    # off by default: the paper's n + 6
    assert EVChargingEnv(small_cfg(2), ListSampler([s]), 20.0, 5.0).observation_space.shape == (8,)
    no_time = Session(0, 8, 8, 0.5, 0.9, 9.0, np.full(10, 20.0))
    with pytest.raises(ValueError, match="start_time"):
        env.reset(options={"session": no_time})


@pytest.mark.parametrize("charge_rate", [False, True])
def test_hour_features_charge_rate_and_wear(charge_rate):
    """The state's layout with the hour of day (and the charge rate: an EV of a fleet with its own charger),
    a physical round trip and battery wear: the charge rate is a_max at every step, the wear part is
    negative exactly where the battery moves."""
    rng = np.random.default_rng(5)
    cfg = paper_config()
    cfg.observation.hour_of_day = True
    cfg.observation.charge_rate = charge_rate
    cfg.battery.a_max, cfg.battery.a_min = 0.15, -0.12  # an EV of a fleet: its own charger
    if charge_rate:
        cfg.battery.efficiency, cfg.battery.discharge_efficiency = 0.95, 0.9
        cfg.reward.degradation_usd_per_mwh = 25.0
    for i in range(20):
        s = random_session(rng, 23)
        s = Session(**{**s.to_dict(), "prices_usd_per_mwh": s.prices_usd_per_mwh,
                       "start_time": f"2017-01-05T{i % 24:02d}:00:00-08:00"})
        env = EVChargingEnv(cfg, ListSampler([s]), 25.0, 40.0)
        lay = env.layout
        o, _ = env.reset(options={"session": s})
        assert o.shape == (lay.dim,) and lay.dim == 23 + 8 + int(charge_rate)
        hour, k = i % 24, lay.price_now + lay.HOUR_SIN
        np.testing.assert_allclose(o[k: k + 2],
                                   [np.sin(2 * np.pi * hour / 24), np.cos(2 * np.pi * hour / 24)], atol=1e-6)
        for _ in range(min(3, s.duration_h)):
            if charge_rate:
                assert o[lay.charge_rate_index] == np.float32(0.15)
            o, r, _, _, info = env.step(rng.uniform(-0.2, 0.2, size=1))
            assert (info["reward_degradation"] < 0) == (charge_rate and info["action_applied"] != 0)


def test_full_power_hours_feature():
    """observation.full_power_hours: the hours of charging at a_max still needed to reach SoC_d, / 24, after
    a_max; 0 once SoC_d is reached. An EV with a 7.2 kW charger on a 90 kWh battery (a_max 0.08 an hour)."""
    cfg = paper_config()
    cfg.observation.hour_of_day = False
    cfg.observation.charge_rate = True
    cfg.observation.full_power_hours = True
    cfg.battery.a_max, cfg.battery.a_min = 0.08, -0.08
    s = Session(0, 10, 5, 0.3, 0.9, 9.0, np.full(23 + 10, 30.0))
    env = EVChargingEnv(cfg, ListSampler([s]), 25.0, 40.0)
    lay = env.layout
    assert lay.dim == 23 + 6 + 2 and lay.full_power_hours_index == lay.charge_rate_index + 1 == lay.dim - 1
    o, _ = env.reset(options={"session": s})
    assert o[lay.full_power_hours_index] == pytest.approx((0.9 - 0.3) / (0.98 * 0.08) / 24, rel=1e-6)  # 7.65 h
    o, *_ = env.step(np.array([0.08], dtype=np.float32))  # an hour at full power: 1 h less
    assert o[lay.full_power_hours_index] == pytest.approx((0.9 - 0.3 - 0.98 * 0.08) / (0.98 * 0.08) / 24, rel=1e-5)
    for _ in range(8):  # at full power SoC passes 0.9 after 8 h: nothing left to charge
        o, *_ = env.step(np.array([0.08], dtype=np.float32))
    assert o[lay.soc] > 0.9 and o[lay.full_power_hours_index] == 0.0


def test_price_forecast_features():
    cfg = small_cfg(2)
    cfg.observation.price_forecast_h = 3
    profile = np.zeros((2, 24))
    profile[0] = np.arange(24) * 10.0  # weekday: 10 $/MWh per hour of day
    profile[1] = 500.0  # weekend
    # Friday 22:00, 4 hours: forecasts run into Saturday (weekend) after midnight
    s = Session(0, 4, 4, 0.5, 0.9, 9.0, np.full(6, 20.0), start_time="2017-01-06T22:00:00-08:00")
    env = EVChargingEnv(cfg, ListSampler([s]), 0.0, 10.0, price_profile_usd_per_mwh=profile)
    assert env.observation_space.shape == (2 + 6 + 3,)
    obs, _ = env.reset(options={"session": s})
    np.testing.assert_allclose(obs[-3:], [23.0, 50.0, 50.0])  # 23:00 Fri, 00:00 and 01:00 Sat; /10
    obs, *_ = env.step(np.array([0.0]))
    np.testing.assert_allclose(obs[-3:], [50.0, 50.0, 50.0])
    with pytest.raises(ValueError, match="price_forecast_h"):
        EVChargingEnv(cfg, ListSampler([s]), 0.0, 10.0)  # no profile and no prices to build one
    # a profile of the wrong shape or with NaN is refused by both envs, before any session is read
    for bad, msg in [(np.zeros(24), r"shape \(2, 24\)"), (np.full((2, 24), np.nan), "NaN")]:
        with pytest.raises(ValueError, match=msg):
            EVChargingEnv(cfg, ListSampler([s]), 0.0, 10.0, price_profile_usd_per_mwh=bad)

def test_train_profile_from_price_data():
    import pandas as pd

    from fedcharge.prices import PriceData

    idx = pd.date_range("2017-01-01", periods=24 * 31, freq="h", tz="America/Los_Angeles")
    values = idx.hour.to_numpy() + 100.0 * (idx.day_of_week.to_numpy() >= 5) + 1000.0 * (idx.day.to_numpy() > 20)
    prof = PriceData(pd.Series(values.astype(float), index=idx)).train_profile_usd_per_mwh()
    np.testing.assert_allclose(prof[0], np.arange(24))  # weekdays of days 1..20 only (eval days excluded)
    np.testing.assert_allclose(prof[1], np.arange(24) + 100.0)


def test_state_price_window_shorter_than_session_history():
    """observation.price_history_h = m < n: the state holds psi_{t-m} .. psi_t of sessions that carry n hours."""
    cfg = paper_config()
    cfg.prices.history_h = 4
    cfg.observation.price_history_h = 1
    assert cfg.state_history_h == 1
    prices = np.array([10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0])  # n = 4 history, T = 3: psi_{t_a} = 50
    s = Session(0, 3, 3, 0.5, 0.9, 9.0, prices)
    env = EVChargingEnv(cfg, ListSampler([s]), 0.0, 10.0)
    assert env.observation_space.shape == (1 + 1 + 5,)
    obs, _ = env.reset(options={"session": s})
    np.testing.assert_allclose(obs[:2], [4.0, 5.0])  # psi_{t-1}, psi_t normalised by (0, 10)
    assert env.unwrapped.session is s  # the session as given (its full history read at an offset), not a copy
    np.testing.assert_allclose(obs[2:], [3 / 24, 3 / 24, 0.5, 0.0, 0.9], atol=1e-7)
    obs, r, *_ , info = env.step(np.array([0.1]))
    assert r == pytest.approx(-8.0 * 5.0 * 0.1)  # the price part bills psi_t = 50 $/MWh = 5 ¢/kWh
    np.testing.assert_allclose(obs[:2], [5.0, 6.0])
    obs, *_ = env.step(np.array([0.0]))
    np.testing.assert_allclose(obs[:2], [6.0, 7.0])
    obs, _, term, *_ = env.step(np.array([0.0]))
    assert term
    np.testing.assert_allclose(obs[:2], [6.0, 7.0])  # the terminal obs repeats the last window

def test_state_price_window_longer_than_history_is_a_config_error():

    with pytest.raises(ValueError, match="observation.price_history_h=5 must be <= prices.history_h=3"):
        paper_config_from({"prices": {"history_h": 3}, "observation": {"price_history_h": 5}})


def test_model_price_forecast_features():
    """price_forecast_source 'model': row k is the price model's conditional mean of hours t+1..t+K
    given the session's prices up to psi_t (history included), normalised like the prices."""
    from fedcharge.prices import default_price_model

    model = default_price_model()
    cfg = small_cfg(2)
    cfg.observation.price_forecast_h = 3
    cfg.observation.price_forecast_source = "model"
    series = model.generate("2017-04-03", 2, seed=1)  # a Monday, 48 hours
    n, T = 2, 4
    prices = series.to_numpy()[10 : 10 + n + T]  # t_a = 12:00 Monday
    idx = series.index[10 : 10 + n + T + 3]
    s = Session(0, T, T, 0.5, 0.9, 9.0, prices, start_time=series.index[12].isoformat())
    env = EVChargingEnv(cfg, ListSampler([s]), 20.0, 10.0, price_model=model)
    assert env.observation_space.shape == (n + 1 + 5 + 3,)
    obs, _ = env.reset(options={"session": s})
    for k in range(T):
        mean = model.conditional_mean(prices[: n + k + 1], idx[: n + k + 1], idx[n + k + 1 : n + k + 4])
        expected = (mean - 20.0) / 10.0
        np.testing.assert_allclose(obs[-3:], expected, rtol=1e-6, atol=1e-6)
        last = obs[-3:].copy()
        obs, _, term, *_ = env.step(np.array([0.1]))
    assert term
    np.testing.assert_array_equal(obs[-3:], last)  # the terminal observation repeats the last forecast

    # a session without a date has no forecast
    with pytest.raises(ValueError, match="start_time"):
        env.reset(options={"session": Session(0, T, T, 0.5, 0.9, 9.0, prices)})
    with pytest.raises(ValueError, match="needs price_model or a sampler with prices"):
        EVChargingEnv(cfg, ListSampler([s]), 20.0, 10.0)


def test_synthetic_training_days():
    """prices.train_synthetic_days: training sessions come from days generated by the model fitted on
    the training hours; the observation scale and evaluation days stay those of the real series."""
    from fedcharge.env import make_env
    from fedcharge.prices import load_prices

    cfg = paper_config()
    cfg.prices.model_days = 40
    cfg.prices.train_synthetic_days = 30
    real = load_prices(cfg.prices)
    env = make_env(cfg, "standard", "train", prices=real)
    syn = env.sampler.prices
    assert syn.region.startswith("synthetic")
    assert len(syn.series) == 30 * 24 and syn.is_train.all()
    assert syn.series.index[0] == real.series.index[0]
    assert not np.allclose(syn.series.to_numpy()[:48], real.series.to_numpy()[:48])
    assert real.synthetic_training_prices(30, seed=cfg.prices.model_seed + 1) is syn  # memoised, seeded
    assert env.price_mean_usd_per_mwh == real.train_mean_usd_per_mwh
    assert env.price_std_usd_per_mwh == real.train_std_usd_per_mwh
    obs, info = env.reset(seed=3)
    start = pd.Timestamp(info["session"].start_time)
    assert syn.series.index[0] <= start <= syn.series.index[-1]
    assert make_env(cfg, "standard", "eval", prices=real).sampler.prices is real  # evaluation days are the real ones
    other = make_env(cfg, "standard", "eval").sampler.prices  # loaded anew from the config: the same series
    pd.testing.assert_series_equal(other.series, real.series)
    with pytest.raises(ValueError, match=">= 1"):
        real.synthetic_training_prices(0, seed=1)

"""Evaluation: the session LP, reference controllers, metrics and the evaluate command."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest

from fedcharge.config import Config
from fedcharge.evaluation import (
    OptimalController,
    PolicyController,
    SessionLP,
    StepContext,
    ThresholdController,
    UncontrolledController,
    evaluate_run,
    make_reference_controller,
    play_controllers,
    play_session,
    share_of_savings,
    summarize,
)
from fedcharge.evaluation.play import evaluation_env
from fedcharge.evaluation.sessions import (
    SESSIONS_FILE,
    EvaluationSessionsError,
    draw_evaluation_sessions,
    evaluation_sessions,
)
from fedcharge.planning.forecast import ModelForecaster
from fedcharge.prices.data import PriceData
from fedcharge.session import Session
from helpers import CallableController, paper_config

N_HIST = 23


def synthetic_prices(days: int = 120, seed: int = 0) -> PriceData:
    """A DST-aware hourly series with a daily shape, noise, spikes and negative hours."""
    tz = "America/Los_Angeles"
    start = pd.Timestamp("2017-01-01", tz=tz)
    idx = pd.date_range(start, start + pd.Timedelta(days=days), freq="h", inclusive="left")
    rng = np.random.default_rng(seed)
    h = np.asarray(idx.hour)
    x = 35 + 14 * np.sin((h - 10) / 24 * 2 * np.pi) + rng.normal(0, 9, len(idx))
    x[rng.random(len(idx)) < 0.02] += rng.uniform(50, 300)
    x[(h >= 11) & (h <= 14) & (rng.random(len(idx)) < 0.2)] -= 40  # some negative midday hours
    return PriceData(pd.Series(x, index=idx), region="synthetic")


@pytest.fixture(scope="module")
def cfg() -> Config:
    c = paper_config()
    c.evaluation.sessions_per_type = 20
    return c


@pytest.fixture(scope="module")
def prices() -> PriceData:
    return synthetic_prices()


@pytest.fixture(scope="module")
def sessions(cfg, prices) -> dict[str, list[Session]]:
    return draw_evaluation_sessions(cfg, prices)


def random_sessions(n: int, seed: int = 1) -> list[Session]:
    """Hand-made sessions over the corner cases: short/long, full/empty, negative prices."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        T = int(rng.integers(2, 20))
        anx = int(rng.integers(0, T + 1))
        prices = rng.normal(30, 40, N_HIST + T)
        out.append(
            Session(
                arrival_h=100,
                departure_h=100 + T,
                anxious_h=100 + T - anx,
                soc_arrival=float(rng.choice([0.0, 1.0, rng.uniform(0, 1)], p=[0.1, 0.1, 0.8])),
                soc_departure=float(rng.uniform(0.5, 1.0)),
                d2=float(rng.uniform(6, 12)),
                prices_usd_per_mwh=prices,
                user_type="random",
            )
        )
    return out


def replay(env, session, actions) -> tuple[float, bool]:
    env.reset(options={"session": session})
    total, projected = 0.0, False
    for a in actions:
        _, r, _, _, info = env.step(np.array([a]))
        total += r
        projected |= bool(info["action_projected"]) and abs(info["action_applied"] - a) > 1e-12
    return total, projected


# --------------------------------------------------------------------------- LP
def test_lp_replay_reproduces_objective(cfg, prices, sessions):
    env = evaluation_env(cfg, prices)
    lp = SessionLP(cfg)
    checked = 0
    for s in [x for ss in sessions.values() for x in ss] + random_sessions(60):
        sol = lp.solve(s)
        total, projected = replay(env, s, sol.actions)
        assert not projected
        assert abs(total - sol.objective) < 1e-6, (s, total, sol.objective)
        assert abs(sol.reward.price + sol.reward.anxiety + sol.reward.departure - sol.objective) < 1e-6
        assert sol.reward.total == pytest.approx(sol.objective, abs=1e-6)
        assert np.all(sol.soc >= -1e-12) and np.all(sol.soc <= 1 + 1e-12)
        checked += 1
    assert checked >= 50


def test_lp_backends_agree(cfg):
    hs, sp = SessionLP(cfg, backend="highspy"), SessionLP(cfg, backend="scipy")
    for s in random_sessions(10, seed=3):
        assert hs.solve(s).objective == pytest.approx(sp.solve(s).objective, abs=1e-7)


def test_lp_beats_brute_force_on_a_tiny_session(cfg):
    """Two steps on a grid of actions: the LP optimum is at least the best grid point."""
    s = Session(0, 2, 1, 0.5, 0.9, 9.0, np.array([20.0] * N_HIST + [10.0, 60.0]))
    env = evaluation_env(cfg, synthetic_prices(10))
    best = -math.inf
    grid = np.linspace(-0.2, 0.2, 21)
    for a0 in grid:
        for a1 in grid:
            best = max(best, replay(env, s, [a0, a1])[0])
    opt = SessionLP(cfg).solve(s).objective
    assert opt >= best - 1e-9
    assert opt - best < 0.5  # the grid is fine enough to come close


def test_lp_mid_session_start(cfg):
    """Solving from step k0 with the SoC reached there equals the tail of a replay."""
    env = evaluation_env(cfg, synthetic_prices(10))
    lp = SessionLP(cfg)
    p = np.random.default_rng(9).normal(30, 40, N_HIST + 12)
    s = Session(100, 112, 109, 0.3, 0.9, 8.0, p)
    full = lp.solve(s)
    k0 = 5
    tail = lp.solve(s, k0=k0, soc=float(full.soc[k0]))
    # Bellman: the optimal tail from the optimal state is worth what the full plan earns after k0
    env.reset(options={"session": s})
    after = 0.0
    for k, a in enumerate(full.actions):
        _, r, _, _, _ = env.step(np.array([a]))
        if k >= k0:
            after += r
    assert tail.objective == pytest.approx(after, abs=1e-6)


# --------------------------------------------------------------------------- controllers
def test_uncontrolled_trajectory_by_hand(cfg, prices):
    """SoC 0.5 -> 0.9 with eta 0.98, a_max 0.2: 0.696, 0.892, then a partial 0.008/0.98 step."""
    p = np.array([30.0] * N_HIST + [40.0, 50.0, 60.0, 70.0, 80.0])
    s = Session(10, 15, 13, 0.5, 0.9, 9.0, p)
    env = evaluation_env(cfg, prices)
    m = play_session(UncontrolledController(cfg), env, s, trace=True)
    acts = [st["action"] for st in m["trace"]]
    socs = [st["soc_end"] for st in m["trace"]]
    a2 = (0.9 - 0.892) / 0.98
    assert acts == pytest.approx([0.2, 0.2, a2, 0.0, 0.0], abs=1e-12)
    assert socs == pytest.approx([0.696, 0.892, 0.9, 0.9, 0.9], abs=1e-12)
    # reward: price part -8 * psi * 0.1 * a; anxiety from t_x = 13 (k = 3, 4): SoC 0.9 is above SoC_x
    price_part = -8 * 0.1 * (40 * 0.2 + 50 * 0.2 + 60 * a2)
    assert m["reward_price"] == pytest.approx(price_part, abs=1e-12)
    assert m["reward_anxiety"] == 0.0 and m["reward_departure"] == 0.0
    assert m["reward"] == pytest.approx(price_part, abs=1e-12)
    assert m["cost_usd"] == pytest.approx((40 * 0.2 + 50 * 0.2 + 60 * a2) * 60 / 1000, abs=1e-12)
    assert m["energy_charged_kwh"] == pytest.approx(0.4 / 0.98 * 60, abs=1e-9)
    assert m["energy_discharged_kwh"] == 0.0 and m["unmet_soc"] == 0.0
    # already above target: does nothing
    m2 = play_session(UncontrolledController(cfg), env, Session(10, 15, 13, 0.95, 0.9, 9.0, p))
    assert m2["energy_charged_kwh"] == 0.0 and m2["reward_price"] == 0.0


def test_threshold_never_misses_a_reachable_target(cfg, prices, sessions):
    ctrl = make_reference_controller("threshold", cfg, prices)
    env = evaluation_env(cfg, prices)
    eta, a_max = cfg.battery.efficiency, cfg.battery.a_max
    # extreme thresholds too: always discharge / always idle unless forced
    always_sell = ThresholdController(cfg, -1e9, -1e9)
    idle = ThresholdController(cfg, -1e9, 1e9, respect_anxiety=False)
    pool = [x for ss in sessions.values() for x in ss] + random_sessions(150, seed=5)
    reachable = 0
    for s in pool:
        ok = s.soc_arrival + eta * a_max * s.duration_h >= s.soc_departure
        for c in (ctrl, always_sell, idle):
            m = play_session(c, env, s)
            if ok:
                assert m["unmet_soc"] <= 1e-9, (c.name, s)
            else:  # unreachable: it charges flat out, and ends as close as possible
                best = s.soc_arrival + eta * a_max * s.duration_h
                assert m["soc_final"] == pytest.approx(best, abs=1e-9)
        reachable += ok
    assert reachable >= 100


def test_threshold_quantiles_come_from_training_prices(cfg, prices):
    ctrl = make_reference_controller("threshold", cfg, prices)
    train = prices.prices_usd_per_mwh[prices.is_train]
    assert ctrl.low == pytest.approx(np.quantile(train, 0.3))
    assert ctrl.high == pytest.approx(np.quantile(train, 0.7))


def test_no_causal_controller_beats_the_optimum(cfg, prices, sessions):
    rng = np.random.default_rng(0)

    def random_policy(obs, ctx):
        return rng.uniform(-0.2, 0.2)

    ctrls = [
        make_reference_controller("uncontrolled", cfg, prices),
        make_reference_controller("threshold", cfg, prices),
        make_reference_controller("mpc", cfg, prices),
        CallableController(cfg, random_policy, "random"),
    ]
    sub = {k: v[:12] for k, v in sessions.items()}
    sub["random"] = random_sessions(20, seed=11)
    res = play_controllers(cfg, prices, sub, ctrls)
    ps = res.per_session.pivot_table(index=["user_type", "session"], columns="controller", values="reward")
    for name in ("uncontrolled", "threshold", "mpc", "random"):
        margin = ps["optimal"] - ps[name]
        assert (margin >= -1e-7).all(), (name, margin.min())
    # MPC with a sensible forecast is much better than uncontrolled on average
    assert ps["mpc"].mean() > ps["uncontrolled"].mean()


def with_future_moved(s: Session, k: int, by_usd_per_mwh: float) -> Session:
    """``s`` with every price after step k's psi_t raised by ``by_usd_per_mwh`` (what a causal
    controller at step k must not react to)."""
    p = s.prices_usd_per_mwh.copy()
    p[s.history_h + k + 1 :] += by_usd_per_mwh
    return Session(**{**s.to_dict(), "prices_usd_per_mwh": p})


def test_mpc_is_causal(cfg, prices, sessions):
    """Changing prices after hour t leaves MPC's action at t unchanged."""
    mpc = make_reference_controller("mpc", cfg, prices)
    s = next(x for x in sessions["standard"] if x.duration_h >= 8)
    k = 3
    s2 = with_future_moved(s, k, 500.0)
    ctx = StepContext(s, k, 0.4)
    ctx2 = StepContext(s2, k, 0.4)
    obs = np.zeros(N_HIST + 6, dtype=np.float32)
    mpc.begin(s)
    a1 = mpc.act(obs, ctx)
    mpc.begin(s2)
    assert mpc.act(obs, ctx2) == a1
    # whereas the optimum does look ahead
    opt = OptimalController(cfg)
    opt.begin(s)
    o1 = opt.plan.objective
    opt.begin(s2)
    assert opt.plan.objective != o1


def test_policy_controller_uses_deterministic_actions(cfg, prices, sessions):
    class Fixed:
        def __init__(self, a):
            self.a, self.calls = a, []

        def act(self, obs, deterministic=False):
            self.calls.append(deterministic)
            return np.array([self.a], dtype=np.float32)

    env = evaluation_env(cfg, prices)
    single = Fixed(0.1)
    s = sessions["early"][0]
    play_session(PolicyController(single), env, s)
    assert single.calls and all(single.calls)
    per_type = {"standard": Fixed(0.0), "early": Fixed(0.2), "overtime": Fixed(-0.2)}
    ctrl = PolicyController(per_type)
    m = play_session(ctrl, env, s)
    assert per_type["early"].calls and not per_type["standard"].calls
    assert m["energy_discharged_kwh"] == 0.0
    with pytest.raises(KeyError):
        play_session(ctrl, env, random_sessions(1)[0])


# --------------------------------------------------------------------------- metrics
def test_share_of_savings_arithmetic():
    assert share_of_savings(-5.0, -10.0, 0.0) == pytest.approx(0.5)
    assert share_of_savings(0.0, -10.0, 0.0) == pytest.approx(1.0)
    assert share_of_savings(-10.0, -10.0, 0.0) == 0.0
    assert share_of_savings(-12.0, -10.0, -8.0) == pytest.approx(-1.0)
    assert math.isnan(share_of_savings(-3.0, -3.0, -3.0))
    assert math.isnan(share_of_savings(-3.0, -3.0, -3.0 + 1e-12))


def test_summarize_means_and_zero_gap_sessions():
    rows = []

    def add(ctrl, ut, i, r):
        rows.append({"controller": ctrl, "user_type": ut, "session": i, "duration_h": 3, "reward": r,
                     "reward_price": r, "reward_anxiety": 0.0, "reward_departure": 0.0, "reward_degradation": 0.0,
                     "cost_usd": -r / 10, "energy_charged_kwh": 1.0, "energy_discharged_kwh": 0.0, "unmet_soc": 0.0,
                     "soc_final": 0.9})

    # type A: unc -10, -20 ; opt 0, -10 ; ctrl -5, -15  -> share (-10 - -15) / (-5 - -15) = 0.5
    for i, (u, o, c) in enumerate([(-10, 0, -5), (-20, -10, -15)]):
        add("uncontrolled", "A", i, u), add("optimal", "A", i, o), add("x", "A", i, c)
    # type B: optimum == uncontrolled in every session -> share NaN, 2 zero-gap sessions
    for i in range(2):
        add("uncontrolled", "B", i, -4.0), add("optimal", "B", i, -4.0), add("x", "B", i, -6.0)
    sm = summarize(pd.DataFrame(rows)).set_index(["controller", "user_type"])
    assert sm.loc[("x", "A"), "share_of_optimal_savings"] == pytest.approx(0.5)
    assert sm.loc[("optimal", "A"), "share_of_optimal_savings"] == pytest.approx(1.0)
    assert sm.loc[("uncontrolled", "A"), "share_of_optimal_savings"] == 0.0
    assert math.isnan(sm.loc[("x", "B"), "share_of_optimal_savings"])
    assert sm.loc[("x", "B"), "zero_gap_sessions"] == 2 and sm.loc[("x", "A"), "zero_gap_sessions"] == 0
    # pooled: unc mean -9.5, opt mean -4.5, x mean -8 -> 1.5 / 5
    assert sm.loc[("x", "all"), "share_of_optimal_savings"] == pytest.approx(0.3)
    assert sm.loc[("x", "all"), "zero_gap_sessions"] == 2
    assert sm.loc[("x", "A"), "reward"] == pytest.approx(-10.0)
    assert sm.loc[("x", "all"), "sessions"] == 4


def _result(controllers, sessions):
    """An EvaluationResult of user type "A": session i's reward of ``controllers[j]`` is ``sessions[i][j]``."""
    from fedcharge.evaluation.scoring import EvaluationResult

    rows = [{"controller": ctrl, "user_type": "A", "session": i, "duration_h": 3, "reward": r, "reward_price": r,
             "reward_anxiety": 0.0, "reward_departure": 0.0, "reward_degradation": 0.0, "cost_usd": 0.0,
             "energy_charged_kwh": 0.0, "energy_discharged_kwh": 0.0, "unmet_soc": 0.0, "soc_final": 0.9}
            for i, rewards in enumerate(sessions) for ctrl, r in zip(controllers, rewards)]
    df = pd.DataFrame(rows)
    return EvaluationResult(summarize(df), df)


def test_share_interval_is_a_session_bootstrap():
    """Two sessions: a resample is {0,0}, {0,1}/{1,0} or {1,1}, whose shares are 0.5, 0.7 and 0.9 (each
    worked by hand below); {0,0} and {1,1} each have probability 1/4 > 2.5 %, so the 95 % interval
    is exactly [0.5, 0.9]. Identical sessions give a zero-width interval at the point share."""
    frame = lambda sessions: _result(("uncontrolled", "optimal", "x"), sessions)  # noqa: E731

    # the first row: (0 - -10) / (10 - -10) = 0.5; the second: (8 + 10) / 20 = 0.9; both: (4 + 10) / 20 = 0.7
    res = frame([(-10.0, 10.0, 0.0), (-10.0, 10.0, 8.0)])
    assert res.share("x", "A") == pytest.approx(0.7)
    lo, hi = res.share_interval("x", "A", resamples=4000, seed=1)
    assert (lo, hi) == (pytest.approx(0.5), pytest.approx(0.9))
    assert res.share_interval("x", "all", resamples=4000, seed=1) == (lo, hi)  # one type: pooled = A
    assert res.share_interval("x", "A", level=0.4, resamples=4000, seed=1) == (pytest.approx(0.7), pytest.approx(0.7))
    same = frame([(-10.0, 10.0, 0.0)] * 5)
    assert same.share_interval("x", "A") == (pytest.approx(0.5), pytest.approx(0.5))
    flat = frame([(-4.0, -4.0, -6.0)] * 3)  # the optimum never beats uncontrolled
    assert all(math.isnan(v) for v in flat.share_interval("x", "A"))
    with pytest.raises(ValueError, match="level"):
        res.share_interval("x", "A", level=1.0)
    with pytest.raises(ValueError, match="no results of controller 'mpc'"):
        res.share_interval("mpc", "A")


def test_share_difference_interval_is_paired():
    """x beats y by exactly 0.1 of the gap on each session: the difference is 0.1 and, paired (both on
    the same resampled sessions), its interval has zero width although each share varies with the
    draw; a y that is x on one session and worse on the other gives an interval that reaches 0."""
    frame = lambda sessions: _result(("uncontrolled", "optimal", "x", "y"), sessions)  # noqa: E731

    res = frame([(-10.0, 10.0, 0.0, -2.0), (-10.0, 10.0, 8.0, 6.0), (-10.0, 10.0, 4.0, 2.0)])
    d, lo, hi = res.share_difference_interval("x", "y", "A", resamples=3000, seed=2)
    assert d == pytest.approx(0.1) and lo == pytest.approx(0.1) and hi == pytest.approx(0.1)
    assert res.share_interval("x", "A", seed=2)[1] - res.share_interval("x", "A", seed=2)[0] > 0.2  # unpaired: wide
    mixed = frame([(-10.0, 10.0, 0.0, 0.0), (-10.0, 10.0, 8.0, 4.0)])
    d, lo, hi = mixed.share_difference_interval("x", "y", "A", resamples=4000, seed=1)
    assert d == pytest.approx(0.1) and lo == pytest.approx(0.0) and hi == pytest.approx(0.2)
    with pytest.raises(ValueError, match="no results of controller 'z'"):
        res.share_difference_interval("x", "z", "A")


# --------------------------------------------------------------------------- sessions + run
def test_evaluation_sessions_saved_and_reused(cfg, prices, tmp_path):
    first = evaluation_sessions(cfg, prices, tmp_path)
    assert (tmp_path / SESSIONS_FILE).is_file()
    assert set(first) == {"standard", "early", "overtime"}
    assert all(len(v) == 20 for v in first.values())
    for ss in first.values():  # evaluation days only
        for s in ss:
            hours = np.arange(s.arrival_h, s.departure_h)
            assert not prices.is_train[hours].any()
    again = evaluation_sessions(cfg, synthetic_prices(seed=99), tmp_path)  # other prices: file wins
    for k in first:
        assert [s.to_dict() for s in again[k]] == [s.to_dict() for s in first[k]]
    assert draw_evaluation_sessions(cfg, prices)["early"][0].to_dict() == first["early"][0].to_dict()
    other = cfg.model_copy(deep=True)
    other.evaluation.sessions_per_type = 5
    with pytest.raises(EvaluationSessionsError, match="sessions per type"):
        evaluation_sessions(other, prices, tmp_path)
    reseeded = cfg.model_copy(deep=True)
    reseeded.evaluation.seed = cfg.evaluation.seed + 1  # another seed is another draw: never the saved one
    with pytest.raises(EvaluationSessionsError, match=f"evaluation.seed {cfg.evaluation.seed} != config"):
        evaluation_sessions(reseeded, prices, tmp_path)


def test_evaluate_run_without_training_writes_outputs(cfg, prices, tmp_path):
    c = cfg.model_copy(deep=True)
    c.evaluation.sessions_per_type = 6
    res = evaluate_run(tmp_path, c, ["uncontrolled", "threshold", "optimal"], prices=prices)
    summary = pd.read_csv(tmp_path / "evaluation.csv")
    assert set(summary["controller"]) == {"uncontrolled", "threshold", "optimal"}
    assert set(summary["user_type"]) == {"standard", "early", "overtime", "all"}
    data = json.loads((tmp_path / "evaluation.json").read_text())
    assert data["user_types"] == ["standard", "early", "overtime"]
    lo, hi = data["share_interval95"]["threshold"]["standard"]  # the session bootstrap brackets the share
    assert lo <= res.share("threshold", "standard") <= hi
    assert data["share_interval95"]["optimal"]["all"] == [pytest.approx(1.0), pytest.approx(1.0)]
    opt = summary[(summary.controller == "optimal")]
    assert np.allclose(opt["share_of_optimal_savings"].dropna(), 1.0)
    assert (tmp_path / "evaluation_sessions.csv").is_file()
    assert res.share("uncontrolled", "all") == 0.0
    with pytest.raises(FileNotFoundError, match="trained run"):
        evaluate_run(tmp_path, c, ["policy"], prices=prices)


def test_sessions_cover_the_runs_agent_types_only(cfg, prices):
    c = cfg.model_copy(deep=True)
    c.federation.agents = ["overtime", "early", "overtime"]
    got = draw_evaluation_sessions(c, prices)
    assert list(got) == ["overtime", "early"]
    # a type's sessions do not depend on which other types are drawn
    full = draw_evaluation_sessions(cfg, prices)
    assert [s.to_dict() for s in got["early"]] == [s.to_dict() for s in full["early"]]


def test_persistence_forecast_by_hand():
    from fedcharge.planning.forecast import persistence_forecast

    known = np.arange(30, dtype=np.float64)  # psi_t = 29, so psi_{t+j-24} = 5 + j
    fb = np.full(30, -1.0)
    f = persistence_forecast(known, 30, fb)
    np.testing.assert_array_equal(f[:24], 5.0 + np.arange(1, 25))  # j = 1 .. 24: a day earlier
    np.testing.assert_array_equal(f[24:], np.arange(25, 31) - 19.0)  # j = 25 .. 30: two days earlier
    short = persistence_forecast(np.array([1.0, 2.0, 3.0]), 3, np.array([7.0, 8.0, 9.0]))
    np.testing.assert_array_equal(short, [7.0, 8.0, 9.0])  # a day earlier is not known: the fallback


class _ConstantModel:
    timezone = "America/Los_Angeles"

    def conditional_mean(self, known, known_index, future_index):
        return np.full(len(future_index), 100.0)

    def rolling_conditional_mean(self, prices, index, first, steps, horizon):
        return np.full((steps, horizon), 100.0)


def test_mpc_persistence_blend_and_causality():
    n, T = 23, 6
    prices = np.arange(n + T, dtype=np.float64) * 2.0  # psi at session step k: 2 (n + k)
    s = Session(0, T, T, 0.4, 0.9, 9.0, prices, start_time="2017-03-06T18:00:00-08:00")
    f = ModelForecaster(_ConstantModel(), persistence_weight=0.25)(s, 1)  # at t = t_a + 1: psi_{t+1..t_d-1}
    t = n + 1
    expected = 0.75 * 100.0 + 0.25 * prices[t + np.arange(1, T - 1) - 24]
    np.testing.assert_allclose(f, expected)
    s2 = with_future_moved(s, 1, 1e3)  # the future moves; the forecast does not
    np.testing.assert_allclose(ModelForecaster(_ConstantModel(), persistence_weight=0.25)(s2, 1), expected)
    with pytest.raises(ValueError, match="persistence_weight"):
        ModelForecaster(_ConstantModel(), persistence_weight=1.5)


# --------------------------------------------------------------------------- scenario MPC
def test_scenario_lp_reduces_to_the_session_lp_and_is_bounded_by_clairvoyance(cfg):
    lp = SessionLP(cfg)
    rng = np.random.default_rng(4)
    s = Session(0, 8, 5, 0.3, 0.9, 9.0, rng.normal(30, 20, N_HIST + 8), start_time="2017-03-06T18:00:00-08:00")
    k0, soc = 2, 0.45
    path = rng.normal(30, 25, 6)
    det = lp.solve(s, k0=k0, soc=soc, prices_usd_per_mwh=path)
    # one scenario, or the same scenario three times: the deterministic LP
    for S in (1, 3):
        a0, obj = lp.solve_scenarios(s, k0, soc, np.tile(path, (S, 1)))
        assert obj == pytest.approx(det.objective, abs=1e-7)
        assert a0 == pytest.approx(det.actions[0], abs=1e-7)
    # different scenarios: sharing the first action costs against knowing the scenario
    paths = rng.normal(30, 40, (5, 6))
    paths[:, 0] = path[0]
    a0, obj = lp.solve_scenarios(s, k0, soc, paths)
    clairvoyant = np.mean([lp.solve(s, k0=k0, soc=soc, prices_usd_per_mwh=p).objective for p in paths])
    assert obj <= clairvoyant + 1e-7
    assert cfg.battery.a_min <= a0 <= cfg.battery.a_max
    with pytest.raises(ValueError, match=r"shape \(S, 6\)"):
        lp.solve_scenarios(s, k0, soc, paths[:, :5])


def test_price_model_paths_scatter_around_the_conditional_mean():
    from fedcharge.prices import default_price_model

    model = default_price_model()
    series = model.generate("2017-04-03", 3, seed=2)
    x, idx = series.to_numpy(), series.index
    hist, past, ahead = x[:30], idx[:30], idx[30:42]
    paths = model.sample_paths(hist, past, ahead, 20000, np.random.default_rng(0))
    assert paths.shape == (20000, 12)
    assert paths.min() >= model.floor and paths.max() <= model.cap
    mean = model.conditional_mean(hist, past, ahead)
    # the mean of the paths is the conditional mean up to Monte-Carlo error and the floor/cap clip
    assert np.abs(paths.mean(axis=0) - mean).max() < 2.0
    assert (paths.std(axis=0) > 5.0).all()  # and they do scatter
    # causal and seeded: later prices change nothing; same generator state, same paths
    y = x.copy()
    y[30:] += 500.0
    again = model.sample_paths(y[:30], past, ahead, 20000, np.random.default_rng(0))
    np.testing.assert_array_equal(again, paths)
    # an explicit centre replaces the mean; the deviations are the same draws
    shifted = model.sample_paths(hist, past, ahead, 20000, np.random.default_rng(0), centre=mean + 7.0)
    inside = (paths > model.floor + 7.0) & (paths < model.cap - 7.0)
    np.testing.assert_allclose(shifted[inside], paths[inside] + 7.0)
    with pytest.raises(ValueError, match=r"centre must have shape \(12,\)"):
        model.sample_paths(hist, past, ahead, 3, np.random.default_rng(0), centre=mean[:5])
    with pytest.raises(ValueError, match="num_paths"):
        model.sample_paths(hist, past, ahead, 0, np.random.default_rng(0))


def test_scenario_mpc_is_causal_order_free_and_below_the_optimum(cfg, prices, sessions):
    c = cfg.model_copy(deep=True)
    c.evaluation.smpc_scenarios = 5
    smpc = make_reference_controller("smpc", c, prices)
    s = next(x for x in sessions["overtime"] if x.duration_h >= 8)
    k = 3
    s2 = with_future_moved(s, k, 500.0)
    obs = np.zeros(N_HIST + 6, dtype=np.float32)
    smpc.begin(s)
    a1 = smpc.act(obs, StepContext(s, k, 0.4))
    smpc.begin(s2)
    assert smpc.act(obs, StepContext(s2, k, 0.4)) == a1  # the future moved; the action did not
    # a session's actions do not depend on what was played before
    other = next(x for x in sessions["standard"] if x.duration_h >= 4)
    smpc.begin(other)
    smpc.act(obs, StepContext(other, 0, 0.5))
    smpc.begin(s)
    assert smpc.act(obs, StepContext(s, k, 0.4)) == a1
    few = {"overtime": sessions["overtime"][:6]}
    res = play_controllers(c, prices, few, [smpc])
    assert not any("WARNING" in n for n in res.notes)  # never beats the optimum on any session
    assert res.share("smpc", "overtime") <= 1.0
    with pytest.raises(ValueError, match="smpc"):
        make_reference_controller("smpc", c, None)


def physical_cfg() -> Config:
    c = paper_config()
    c.battery.efficiency, c.battery.discharge_efficiency = 0.95, 0.9
    c.reward.degradation_usd_per_mwh = 20.0
    return c


@pytest.mark.parametrize("physical, wear", [(True, 20.0), (True, 0.0), (False, 20.0)])
def test_the_lp_follows_a_physical_round_trip_and_wear_exactly(prices, physical, wear):
    """With a physical round trip (a mixed-integer program: charge or discharge in a step) and / or wear,
    the plan replayed through the env gives the optimum to solver precision, unprojected, on sessions
    with negative prices too; the optimum beats a grid of every action pair on a two-step session."""
    c = physical_cfg()
    c.battery.discharge_efficiency = 0.9 if physical else None
    c.reward.degradation_usd_per_mwh = wear
    env, lp = evaluation_env(c, prices), SessionLP(c)
    for s in random_sessions(40, seed=7):
        sol = lp.solve(s)
        total, projected = replay(env, s, sol.actions)
        assert not projected and abs(total - sol.objective) < 1e-6, (total, sol.objective)
        assert sol.reward.total == pytest.approx(sol.objective, abs=1e-6)
        assert (sol.reward.degradation < 0) == (wear > 0 and bool(np.any(np.abs(sol.actions) > 1e-9)))
    s = Session(0, 2, 1, 0.5, 0.9, 9.0, np.array([20.0] * N_HIST + [-30.0, 90.0]))
    best = max(replay(env, s, [a0, a1])[0] for a0 in np.linspace(-0.2, 0.2, 41) for a1 in np.linspace(-0.2, 0.2, 41))
    assert lp.solve(s).objective >= best - 1e-9


def test_mpc_and_the_optimum_with_a_physical_round_trip(prices):
    """The causal MPC plans with the same physics and never beats the optimum; a cycle's loss and the wear
    make the optimum move less energy than the paper's free cycle."""
    c = physical_cfg()
    c.evaluation.sessions_per_type = 15
    sessions = draw_evaluation_sessions(c, prices)
    ctrls = [make_reference_controller(n, c, prices) for n in ("uncontrolled", "mpc", "optimal")]
    res = play_controllers(c, prices, sessions, ctrls)
    per = res.per_session.pivot_table(index=["user_type", "session"], columns="controller", values="reward")
    assert (per["optimal"] - per["mpc"] >= -1e-6).all() and (per["optimal"] - per["uncontrolled"] >= -1e-6).all()
    paper = play_controllers(paper_config(), prices, sessions,
                             [make_reference_controller("optimal", paper_config(), prices)])
    moved = lambda r: r.per_session[r.per_session.controller == "optimal"].energy_discharged_kwh.sum()  # noqa: E731
    assert moved(res) < moved(paper)

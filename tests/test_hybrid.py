"""The hybrid controller: the MPC's LP with a learned value of the SoC after the step, its samples, its network,
its federated training and its commands."""

from __future__ import annotations

import io
import json
import shutil

import numpy as np
import pytest

from fedcharge.config import Config, HybridConfig
from fedcharge.evaluation.controllers import HybridController, StepContext, make_reference_controller
from fedcharge.evaluation.play import play_controllers
from fedcharge.learner.sac import SACAgent
from fedcharge.learner.soc_value import SoCValue
from fedcharge.planning.hybrid import FEATURES, HybridPlanner, post_features
from fedcharge.planning.lp import SessionLP
from fedcharge.prices import load_prices
from fedcharge.session import Session
from helpers import tiny_cfg
from test_evaluation import with_future_moved

SCALE = (40.0, 15.0)  # the features' price mean and std, $/MWh


@pytest.fixture(scope="module")
def cfg() -> Config:
    return Config()


@pytest.fixture(scope="module")
def session() -> Session:
    rng = np.random.default_rng(3)
    n, T = 24, 10
    prices = 35 + 12 * np.sin(np.arange(n + T) / 3.0) + rng.normal(0, 4, n + T)
    return Session(arrival_h=n, departure_h=n + T, anxious_h=n + 6, soc_arrival=0.3, soc_departure=0.85, d2=5.0,
                   prices_usd_per_mwh=prices, user_type="standard", place="home", start_time="2017-03-06T18:00:00")


def truth(session: Session, k: int) -> np.ndarray:
    """A forecaster that knows the session's real prices (what no causal one does)."""
    return session.session_prices_usd_per_mwh[k + 1 :].copy()


def raised(session: Session, k: int) -> np.ndarray:
    """A forecaster that is wrong: the real prices after t, 30 $/MWh higher."""
    return truth(session, k) + 30.0


def test_next_soc_value_is_a_linear_term_the_lp_takes_exactly(cfg, session):
    lp = SessionLP(cfg)
    plain = lp.solve(session, k0=2, soc=0.4)
    same = lp.solve(session, k0=2, soc=0.4, next_soc_value=0.0)
    np.testing.assert_array_equal(plain.actions, same.actions)
    # a unit of SoC after the step worth far more than any price: charge at a_max now; far less: discharge
    up, down = lp.solve(session, k0=2, soc=0.4, next_soc_value=1e4), lp.solve(session, k0=2, soc=0.4,
                                                                              next_soc_value=-1e4)
    assert up.actions[0] == pytest.approx(lp.mdp.a_max)
    assert down.actions[0] == pytest.approx(lp.mdp.a_min)
    # the reported objective is the plan's reward, without the added term
    for sol in (plain, up, down):
        assert sol.objective == pytest.approx(sum(sol.reward), abs=1e-7)
    with pytest.raises(ValueError, match="finite"):
        lp.solve(session, k0=2, soc=0.4, next_soc_value=float("nan"))


def test_without_a_network_the_hybrid_is_the_mpc(cfg, session):
    mpc_lp = SessionLP(cfg)
    planner = HybridPlanner(cfg, raised, *SCALE)
    soc = session.soc_arrival
    for k in range(session.duration_h):
        prices = np.concatenate([[session.session_prices_usd_per_mwh[k]], raised(session, k)])
        a = mpc_lp.solve(session, k0=k, soc=soc, prices_usd_per_mwh=prices).actions[0]
        assert planner.act(session, k, soc) == a
        soc = min(max(soc + 0.9 * a, 0.0), 1.0)


def test_with_a_perfect_forecast_every_sample_is_zero(cfg, session):
    """The MPC on the real prices realises its own plan: what a unit of SoC is worth equals what the plan says."""
    X, y = HybridPlanner(cfg, truth, *SCALE).soc_value_samples(session)
    assert X.shape == (session.duration_h - 1, len(FEATURES)) and y.shape == (session.duration_h - 1,)
    np.testing.assert_allclose(y, 0.0, atol=1e-5)
    # a wrong forecast makes the plan misjudge the SoC somewhere
    _, y_wrong = HybridPlanner(cfg, raised, *SCALE).soc_value_samples(session)
    assert np.abs(y_wrong).max() > 0.1


def test_the_side_by_side_replay_is_the_two_replays_and_stops_where_they_meet(cfg, session):
    planner = HybridPlanner(cfg, raised, *SCALE, soc_value=lambda X: 3.0 - 8.0 * X[:, 3])
    met = 0
    for k, soc in [(1, 0.3), (3, 0.5), (5, 0.2), (7, 0.9)]:
        lo, hi = soc - 0.05, soc + 0.05
        planner.solves = 0
        gain = planner.rollout_gain(session, k, lo, hi)
        side_by_side = planner.solves
        planner.solves = 0
        assert gain == pytest.approx(planner.rollout(session, k, hi) - planner.rollout(session, k, lo), abs=1e-9)
        met += side_by_side < planner.solves  # the two paths met before the session's end
    assert met >= 2
    assert planner.rollout_gain(session, 4, 0.5, 0.5) == 0.0


def test_post_features_by_hand(session):
    prices = np.array([50.0, 40.0, 70.0, 55.0, 25.0, 40.0, 40.0, 40.0])  # psi_t at k = 2, then the forecast
    x = post_features(session, 2, 0.55, prices, *SCALE)
    f = dict(zip(FEATURES, x))
    assert f["hours_left"] == pytest.approx(7 / 24)
    assert (f["hour_sin"], f["hour_cos"]) == pytest.approx((np.sin(2 * np.pi * 21 / 24), np.cos(2 * np.pi * 21 / 24)))
    assert f["soc"] == pytest.approx(0.55) and f["soc_departure"] == pytest.approx(0.85)
    assert f["soc_anxiety"] == 0.0 and f["hours_to_anxious"] == pytest.approx(3 / 24)
    assert f["price_now"] == pytest.approx((50 - 40) / 15)
    assert (f["forecast_min"], f["forecast_max"], f["forecast_next"]) == pytest.approx(((25 - 40) / 15, 2.0, 0.0))
    with pytest.raises(ValueError, match="later one"):
        post_features(session, session.duration_h - 1, 0.5, prices[:1], *SCALE)


def test_soc_value_fits_its_samples_and_round_trips():
    value = SoCValue(HybridConfig(batch_size=64, hidden=[32, 32]), seed=1)
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (4000, len(FEATURES))).astype(np.float32)
    y = 6.0 * X[:, 3] - 2.0 * X[:, 7]
    assert value.fit(10) is None  # an empty buffer: nothing to fit
    value.add(X, y)
    first = value.fit(50)
    last = value.fit(1500)
    assert first is not None and last is not None and last < 0.1 * first
    assert np.abs(value(X[:200]) - y[:200]).mean() < 0.3
    copy = SoCValue(HybridConfig(batch_size=64, hidden=[32, 32]), seed=2)
    copy.set_weights(value.get_weights())
    np.testing.assert_allclose(copy(X[:50]), value(X[:50]), rtol=1e-6)
    resumed = SoCValue(HybridConfig(batch_size=64, hidden=[32, 32]), seed=2)
    resumed.load_state_dict(value.state_dict())
    assert resumed.fit(5) == value.fit(5)  # the same batches from the same state


def test_an_agent_carries_the_network_in_its_weights_and_state():
    cfg = HybridConfig(hidden=[16])
    agent = SACAgent(8, -0.2, 0.2, Config().sac.model_copy(update={"critic": "q"}), seed=0,
                     soc_value=SoCValue(cfg, seed=0))
    agent.soc_value.add(np.ones((300, len(FEATURES)), np.float32), np.full(300, 2.0, np.float32))
    agent.soc_value.fit(20)
    w = agent.get_weights()
    assert {k for k in w if k.startswith("soc_value.")} == {"soc_value.net.0.weight", "soc_value.net.0.bias",
                                                             "soc_value.net.2.weight", "soc_value.net.2.bias"}
    rebuilt = SACAgent.from_dims(json.loads(json.dumps(agent.dims())))
    rebuilt.set_weights(w)
    x = np.ones((1, len(FEATURES)), np.float32)
    assert rebuilt.soc_value(x) == pytest.approx(agent.soc_value(x))
    buf = io.BytesIO()
    agent.save(buf)
    buf.seek(0)
    loaded = SACAgent.load(buf, agent.cfg)
    assert loaded.soc_value.size == 300 and loaded.soc_value(x) == pytest.approx(agent.soc_value(x))
    plain = SACAgent(8, -0.2, 0.2, agent.cfg, seed=0)
    with pytest.raises(ValueError, match="unexpected keys"):
        plain.set_weights(w)


def test_hybrid_is_causal_and_never_beats_the_optimum(cfg, session):
    prices = load_prices(cfg.prices)
    mpc = make_reference_controller("mpc", cfg, prices)
    value = SoCValue(HybridConfig(), seed=4)  # an untrained network: a correction of some size
    value.add(np.zeros((300, len(FEATURES)), np.float32), np.full(300, 25.0, np.float32))
    value.fit(200)
    hybrid = HybridController(cfg, mpc.forecaster, value, *SCALE)
    moved = with_future_moved(session, 3, 500.0)
    a = [hybrid.act(None, StepContext(s, 3, 0.4)) for s in (session, moved)]
    assert a[0] == a[1]
    res = play_controllers(cfg, prices, {"standard": [session, moved]}, [mpc, hybrid])
    ps = res.per_session.pivot_table(index=["user_type", "session"], columns="controller", values="reward")
    assert (ps["optimal"] - ps["hybrid"] >= -1e-7).all()
    assert (ps["hybrid"] != ps["mpc"]).any()  # the correction changed what was played


@pytest.fixture(scope="module")
def hybrid_run(tmp_path_factory):
    """A 2-round federated run with the hybrid's network (tiny settings)."""
    from fedcharge.launch.training import train

    cfg = tiny_cfg(num_rounds=2, eval_every=0)
    cfg.hybrid = HybridConfig(enabled=True, sessions_per_round=2, batch_size=8, updates_per_round=5)
    cfg.evaluation.sessions_per_type = 4
    out = tmp_path_factory.mktemp("hybrid") / "run"
    train(cfg, out, progress=False)
    return out


def test_a_federated_run_learns_the_hybrid_and_evaluate_plays_it(hybrid_run, tmp_path):
    from typer.testing import CliRunner

    from fedcharge.cli.main import app

    dims = json.loads((hybrid_run / "checkpoints" / "policy.json").read_text())
    assert dims["soc_value"]["hybrid"]["enabled"] is True
    g1 = np.load(hybrid_run / "checkpoints" / "global_round_0001.npz")
    g2 = np.load(hybrid_run / "checkpoints" / "global_round_0002.npz")
    assert not np.array_equal(g1["soc_value.net.4.bias"], g2["soc_value.net.4.bias"])  # averaged, and learning
    run = tmp_path / "run"
    shutil.copytree(hybrid_run, run)
    res = CliRunner().invoke(app, ["evaluate", str(run)])
    assert res.exit_code == 0, res.output
    assert "hybrid - mpc" in res.output
    ev = json.loads((run / "evaluation.json").read_text())
    assert "hybrid" in ev["controllers"] and set(ev["hybrid_minus_reference"]["mpc"]) >= {"standard", "all"}


def test_hybrid_needs_a_run_trained_with_it(tiny_run, tmp_path):
    from typer.testing import CliRunner

    from fedcharge.cli.main import app

    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    res = CliRunner().invoke(app, ["evaluate", str(run), "--controllers", "mpc,hybrid"])
    assert res.exit_code == 2
    assert "controller 'hybrid' needs a run trained with hybrid.enabled: true" in res.output
    assert "Traceback" not in res.output
    # a corrupt checkpoints/policy.json is named as such, not taken for a run without the hybrid
    (run / "checkpoints" / "policy.json").write_text('{"obs_dim": 3, ')
    res = CliRunner().invoke(app, ["evaluate", str(run), "--controllers", "mpc,hybrid"])
    assert res.exit_code != 0 and "policy.json" in res.output and "not valid JSON" in res.output, res.output
    assert "needs a run trained with" not in res.output and "Traceback" not in res.output


def test_serve_runs_the_hybrid_as_simulate_week_does(hybrid_run, tmp_path):
    """`fedcharge serve --controller hybrid`: three simulated OCPP 2.1 EVs live the week; each EV's week cost
    equals simulate-week's with the hybrid to 1e-9. A run trained without the hybrid is refused in one line."""
    import subprocess

    import pandas as pd

    from fedcharge.cli.common import run_config
    from fedcharge.evaluation.runs import build_controllers, load_run_prices
    from fedcharge.evaluation.week import simulate_week
    from test_serve import BIN, Serve

    run = tmp_path / "run"
    shutil.copytree(hybrid_run, run)
    cps = tmp_path / "cps.txt"
    cps.write_text("ev-0\nev-1\nev-2\n")
    srv = Serve(tmp_path, run, cps, "--controller", "hybrid")
    try:
        sim = subprocess.run([str(BIN / "fedcharge"), "charge-point", str(run), "--charge-points", str(cps),
                              "--url", srv.url, "--ocpp", "2.1", "--out", str(tmp_path / "sim")],
                             capture_output=True, text=True, timeout=600)
        assert sim.returncode == 0, sim.stdout[-3000:] + sim.stderr[-3000:]
        srv.stop()
    finally:
        srv.kill()
    cfg = run_config(run, None)
    prices = load_run_prices(cfg)
    week = simulate_week(cfg, prices, build_controllers(["hybrid"], cfg, prices, run))
    ref = week.trace[week.trace.controller == "hybrid"].reset_index(drop=True)
    got = pd.read_csv(tmp_path / "sim" / "charge_point_trace.csv")
    assert len(got) == len(ref)
    np.testing.assert_allclose(got["soc_end"], ref["soc_end"], rtol=0, atol=1e-9)
    plain = tmp_path / "plain"
    shutil.copytree(hybrid_run, plain)
    dims = json.loads((plain / "checkpoints" / "policy.json").read_text())
    (plain / "checkpoints" / "policy.json").write_text(json.dumps(dims | {"soc_value": None}))
    res = subprocess.run([str(BIN / "fedcharge"), "serve", str(plain), "--charge-points", str(cps), "--controller",
                          "hybrid"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "needs a run trained with hybrid.enabled" in res.stdout + res.stderr
    assert "Traceback" not in res.stdout + res.stderr


def test_a_hybrid_per_user_type_plays_each_type_with_its_own_network(cfg, session):
    """A local-only run's hybrid: one network per user type, chosen at each session's start."""
    prices = load_prices(cfg.prices)
    mpc = make_reference_controller("mpc", cfg, prices)
    value = SoCValue(HybridConfig(), seed=4)
    value.add(np.zeros((300, len(FEATURES)), np.float32), np.full(300, 25.0, np.float32))
    value.fit(200)
    own = HybridController(cfg, mpc.forecaster, {"standard": value}, *SCALE)
    single = HybridController(cfg, mpc.forecaster, value, *SCALE)
    own.begin(session)
    assert own.act(None, StepContext(session, 2, 0.4)) == single.act(None, StepContext(session, 2, 0.4))
    with pytest.raises(KeyError, match="no hybrid for user type 'early'"):
        own.begin(Session(**{**session.to_dict(), "user_type": "early"}))


def test_a_concave_curve_of_soc_the_lp_takes_exactly(cfg, session):
    """A SoCValueCurve is exact in the LP: a kink at SoC 0.5 (worth much below it, little above) stops the first
    step there; a single segment of slope w is the linear term w; the objective is the plan's reward without it;
    a curve that is not concave is refused."""
    from fedcharge.planning.lp import SoCValueCurve

    lp = SessionLP(cfg)
    kink = SoCValueCurve(np.array([0.0, 0.5, 1.0]), np.array([1e4, -1e4]))
    sol = lp.solve(session, k0=2, soc=0.4, next_soc_value=kink)
    assert sol.soc[1] == pytest.approx(0.5, abs=1e-9)
    assert sol.objective == pytest.approx(sum(sol.reward), abs=1e-7)
    for w in (37.0, -12.0):
        one = lp.solve(session, k0=2, soc=0.4, next_soc_value=SoCValueCurve(np.array([0.0, 1.0]), np.array([w])))
        np.testing.assert_allclose(one.actions, lp.solve(session, k0=2, soc=0.4, next_soc_value=w).actions,
                                   atol=1e-9)
    with pytest.raises(ValueError, match="non-increasing"):
        lp.solve(session, k0=2, soc=0.4, next_soc_value=SoCValueCurve(np.array([0.0, 0.5, 1.0]),
                                                                      np.array([-1.0, 1.0])))


def test_the_segmented_hybrid_plays_a_constant_w_as_the_one_slope_hybrid_and_its_curve_is_concave(session):
    """With w the same at every SoC the hybrid over N segments (one LP a step) plays what the one-slope hybrid
    (w at the MPC's SoC, two LPs) plays; with a w that rises in SoC its curve's slopes are pooled to be
    non-increasing, and span the SoCs the step can reach."""
    one = Config()
    seg = Config.model_validate(one.model_dump() | {"hybrid": one.hybrid.model_dump() | {"soc_segments": 4}})
    flat = lambda X: np.full(len(X), 23.0)  # noqa: E731
    a = HybridPlanner(one, raised, *SCALE, soc_value=flat)
    b = HybridPlanner(seg, raised, *SCALE, soc_value=flat)
    soc = session.soc_arrival
    for k in range(session.duration_h):
        before = b.solves
        assert b.act(session, k, soc) == pytest.approx(a.act(session, k, soc), abs=1e-9)
        assert b.solves - before == 1
        soc = min(max(soc + 0.9 * a.act(session, k, soc), 0.0), 1.0)
    rising = HybridPlanner(seg, raised, *SCALE, soc_value=lambda X: 100.0 * X[:, FEATURES.index("soc")])
    curve = rising.value_curve(session, 0, 0.3, rising.prices(session, 0))
    assert curve.breaks[0] == 0.0 and curve.breaks[-1] == 1.0 and np.all(np.diff(curve.slopes) <= 0)
    zigzag = HybridPlanner(seg, raised, *SCALE, soc_value=lambda X: np.array([3.0, 1.0, 2.0, 0.0]))  # by segment
    np.testing.assert_allclose(zigzag.value_curve(session, 0, 0.3, zigzag.prices(session, 0)).slopes,
                               [3.0, 1.5, 1.5, 0.0])

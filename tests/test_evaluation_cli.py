"""`fedcharge evaluate` / `simulate-week` on folders without training and on (stand-in) trained runs."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import yaml
from typer.testing import CliRunner

from fedcharge.cli import app
from fedcharge.config import Config
from helpers import paper_config

runner = CliRunner()


def small_config(sessions: int = 4, mode: str = "federated") -> Config:
    cfg = paper_config()
    cfg.evaluation.sessions_per_type = sessions
    cfg.federation.mode = mode
    cfg.sac.actor_hidden = [16, 16]
    cfg.sac.critic_hidden = [16, 16]
    return cfg


def fake_run(tmp_path, mode: str = "federated", sessions: int = 4):
    """A run directory as `fedcharge train` leaves it, with randomly initialised weights."""
    from fedcharge.agent_setup import RunResources
    from fedcharge.rundir import RunDir

    run = tmp_path / f"run_{mode}"
    run.mkdir()
    cfg = small_config(sessions, mode)
    rd, res = RunDir(run), RunResources(cfg)
    rd.write_config(cfg)
    agents = cfg.federation.agents
    rd.write_info({"mode": mode, "agents": agents, "status": "completed", "num_rounds": 1, "rounds_completed": 1})
    for i in range(len(agents)):
        rd.save_agent(i, res.new_agent(seed=i).get_weights())
    glob = res.new_agent(seed=99)
    rd.save_global(1, glob.get_weights(), glob.dims())
    return run, cfg


def test_evaluate_without_training_with_config(tmp_path):
    cfg_path = tmp_path / "c.yaml"
    cfg_path.write_text(yaml.safe_dump({"evaluation": {"sessions_per_type": 3}}))
    out = tmp_path / "ref"
    out.mkdir()
    r = runner.invoke(app, ["evaluate", str(out), "--config", str(cfg_path),
                            "--controllers", "uncontrolled,threshold,optimal"])
    assert r.exit_code == 0, r.output
    assert "share of opt. savings" in r.output
    s = pd.read_csv(out / "evaluation.csv")
    assert set(s.controller) == {"uncontrolled", "threshold", "optimal"}
    assert (s.sessions[s.user_type != "all"] == 3).all()
    assert (out / "eval_sessions.json").is_file()


def test_evaluate_errors_exit_2(tmp_path):
    r = runner.invoke(app, ["evaluate", str(tmp_path), "--controllers", "policy"])
    assert r.exit_code == 2 and "trained run" in r.output
    r = runner.invoke(app, ["evaluate", str(tmp_path), "--controllers", "nonsense"])
    assert r.exit_code == 2 and "unknown controller" in r.output


@pytest.mark.parametrize("command", ["evaluate", "simulate-week", "report"])
def test_a_mistyped_run_directory_is_refused_not_created(tmp_path, command):
    missing = tmp_path / "rnus" / "paper"
    r = runner.invoke(app, [command, str(missing)])
    assert r.exit_code == 2 and f"no run directory {missing}" in " ".join(r.output.split())
    assert not missing.exists() and not missing.parent.exists()


@pytest.mark.parametrize("controllers", [",", "", " , ,"])
def test_evaluate_refuses_an_empty_controller_list(tmp_path, controllers):
    r = runner.invoke(app, ["evaluate", str(tmp_path), "--controllers", controllers])
    assert r.exit_code == 2 and "names no controller" in r.output
    assert not (tmp_path / "evaluation.csv").exists()


@pytest.mark.parametrize("mode", ["federated", "local"])
def test_evaluate_trained_run_includes_policy(tmp_path, mode):
    run, cfg = fake_run(tmp_path, mode)
    r = runner.invoke(app, ["evaluate", str(run), "--controllers", "uncontrolled,optimal,policy"])
    assert r.exit_code == 0, r.output
    per = pd.read_csv(run / "evaluation_sessions.csv")
    ps = per.pivot_table(index=["user_type", "session"], columns="controller", values="reward")
    assert (ps["optimal"] - ps["policy"] >= -1e-7).all()
    data = json.loads((run / "evaluation.json").read_text())
    assert "policy" in data["controllers"]


def test_evaluate_and_report_show_policy_minus_mpc_with_its_paired_interval(tmp_path):
    """evaluate prints and saves share(policy) - share(mpc) per user type with its paired interval
    (the difference is exactly that of the two shares, inside its interval); the report shows it."""
    from fedcharge.report import build_report

    run, cfg = fake_run(tmp_path, "federated")
    r = runner.invoke(app, ["evaluate", str(run), "--controllers", "uncontrolled,optimal,mpc,policy"])
    assert r.exit_code == 0, r.output
    assert "policy - mpc, share of optimal savings (paired 95 % interval" in " ".join(r.output.split())
    data = json.loads((run / "evaluation.json").read_text())
    shares = {(row["controller"], row["user_type"]): row["share_of_optimal_savings"] for row in data["summary"]}
    diffs = data["policy_minus_reference"]["mpc"]
    assert set(diffs) == {"standard", "early", "overtime", "all"}
    for ut, (d, lo, hi) in diffs.items():
        assert d == pytest.approx(shares[("policy", ut)] - shares[("mpc", ut)], abs=1e-12)
        assert lo <= d + 1e-12 and d <= hi + 1e-12
    page = build_report(run, cfg, compute=False).read_text()
    assert "policy − mpc</b>: standard " in page and f"{diffs['standard'][0]:+.3f}" in page


def test_local_run_uses_each_agents_own_policy(tmp_path):
    from fedcharge.evaluation.runs import load_run_policy

    run, cfg = fake_run(tmp_path, "local")
    ctrl = load_run_policy(run, cfg)
    w0 = ctrl.policy_for("standard").get_weights()["actor.mu.bias"]
    w2 = ctrl.policy_for("overtime").get_weights()["actor.mu.bias"]
    assert not np.array_equal(w0, w2)
    run_f, cfg_f = fake_run(tmp_path, "federated")
    g = load_run_policy(run_f, cfg_f)
    assert g.policy_for("standard") is g.policy_for("early")


def test_simulate_week_cli_on_trained_run(tmp_path):
    run, _ = fake_run(tmp_path, "federated")
    r = runner.invoke(app, ["simulate-week", str(run)])
    assert r.exit_code == 0, r.output
    costs = pd.read_csv(run / "week" / "costs.csv")
    assert set(costs.controller) == {"policy", "uncontrolled", "optimal"}
    assert (run / "week" / "week.png").is_file() and (run / "week" / "trace.csv").is_file()
    assert "2017-01-23" in r.output


def test_evaluate_writes_the_global_models_learning_curve_and_the_report_shows_it(tmp_path):
    """The curve scores the global checkpoint of every eval_every-th round and the last on the
    evaluation's own sessions: its last round is the evaluated policy (the same share to the last
    digit), an earlier round's other weights give another share; the report embeds the figure; an
    evaluation without the policy removes the old curve; a local-only run has none."""
    from fedcharge.agent_setup import RunResources
    from fedcharge.report import build_report
    from fedcharge.rundir import RunDir

    run, cfg = fake_run(tmp_path, "federated")
    rd, res = RunDir(run), RunResources(cfg)
    for r, seed in ((10, 5), (15, 6), (20, 7)):
        agent = res.new_agent(seed=seed)
        rd.save_global(r, agent.get_weights(), agent.dims())
    assert rd.global_rounds() == [1, 10, 15, 20]
    rd.write_info(rd.read_info() | {"num_rounds": 20, "rounds_completed": 20})
    r = runner.invoke(app, ["evaluate", str(run), "--controllers", "uncontrolled,optimal,mpc,policy"])
    assert r.exit_code == 0, r.output
    curve = pd.read_csv(run / "learning_curve.csv")
    assert sorted(set(curve["round"])) == [10, 20]  # eval_every = 10, and the last round
    assert set(curve.user_type) == {"standard", "early", "overtime", "all"}
    assert (curve.sessions[curve.user_type != "all"] == 4).all()
    summary = pd.read_csv(run / "evaluation.csv")
    final = summary[summary.controller == "policy"].set_index("user_type")["share_of_optimal_savings"]
    last = curve[curve["round"] == 20].set_index("user_type")["share_of_optimal_savings"]
    first = curve[curve["round"] == 10].set_index("user_type")["share_of_optimal_savings"]
    assert np.allclose(last[final.index], final, rtol=1e-5, atol=1e-6)
    assert not np.allclose(first[final.index], final, rtol=1e-3, atol=1e-3)
    page = build_report(run, cfg, compute=False).read_text()
    assert "<h3>Learning curve</h3>" in page
    assert page.count('src="data:image/png;base64,') == 2  # the trips figure and the curve

    r = runner.invoke(app, ["evaluate", str(run), "--controllers", "uncontrolled,optimal"])
    assert r.exit_code == 0, r.output
    assert not (run / "learning_curve.csv").exists()

    run_l, _ = fake_run(tmp_path, "local")
    r = runner.invoke(app, ["evaluate", str(run_l), "--controllers", "uncontrolled,optimal,policy"])
    assert r.exit_code == 0, r.output
    assert not (run_l / "learning_curve.csv").exists()

"""``fedcharge demo``: the week under a simple controller, from the command line."""

from __future__ import annotations

from typer.testing import CliRunner

from fedcharge.cli import app
from fedcharge.demo import run_demo
from helpers import paper_config


def test_demo_week_costs():
    result = run_demo(paper_config(), controller="threshold", seed=3)
    costs = result.costs.pivot_table(index="user_type", columns="controller", values="cost_usd")
    assert list(costs.index) == sorted(["standard", "early", "overtime"])
    assert set(costs.columns) == {"threshold", "uncontrolled", "optimal"}
    # uncontrolled only ever buys; the optimum arbitrages and earns more than it pays over the week
    assert (costs["uncontrolled"] > 0).all()
    assert (costs["optimal"] < costs["uncontrolled"]).all()


def test_demo_cli_and_bad_controller():
    runner = CliRunner()
    ok = runner.invoke(app, ["demo", "--controller", "uncontrolled"])
    assert ok.exit_code == 0, ok.output
    assert "cost per EV" in ok.output and "overtime" in ok.output
    bad = runner.invoke(app, ["demo", "--controller", "genius"])
    assert bad.exit_code == 2
    assert "demo controller must be one of" in bad.output

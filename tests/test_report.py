"""`fedcharge report`: one self-contained HTML page."""

from __future__ import annotations

import json
import re

import pytest
from typer.testing import CliRunner

from fedcharge.cli import app
from fedcharge.report import build_report
from helpers import paper_config

runner = CliRunner()


def _run_dir(tmp_path, with_metrics: bool):
    run = tmp_path / "run"
    run.mkdir()
    cfg = paper_config()
    cfg.evaluation.sessions_per_type = 3
    (run / "config.yaml").write_text(cfg.to_yaml())
    if with_metrics:
        lines = ["round,agent,user_type,status,reward,reward_price,reward_anxiety,reward_departure"]
        for r in range(1, 6):
            for a, ut in enumerate(cfg.federation.agents):
                lines.append(f"{r},{a},{ut},ok,{-10 + r},{-5 + r},-3,-2")
        (run / "metrics.csv").write_text("\n".join(lines) + "\n")
        (run / "run.json").write_text(json.dumps({"mode": "federated", "agents": cfg.federation.agents,
                                                  "rounds_completed": 5, "status": "completed"}))
    return run, cfg


@pytest.mark.slow
def test_report_computes_missing_parts_and_embeds_images(tmp_path):
    run, cfg = _run_dir(tmp_path, with_metrics=True)
    path = build_report(run, cfg)
    page = path.read_text()
    assert path == run / "report.html"
    for h in ("Run", "Configuration", "Training (Fig. 5)", "Trip distributions (Fig. 3)",
              "Evaluation (evaluation days, fixed sessions)", "One week on evaluation prices (Fig. 6)"):
        assert f"<h2>{h}</h2>" in page
    # training, trips, week, 3 EVs: all embedded, no external references
    assert len(re.findall(r'src="data:image/png;base64,', page)) == 6
    assert not re.search(r'src="(?!data:)', page) and "<link" not in page
    assert "share of optimal savings" in page and "threshold" in page and "mpc" in page
    assert (run / "evaluation.csv").is_file() and (run / "week" / "week.png").is_file()
    assert "sigma_d: 35.0" in page  # the config


def test_report_cli_without_compute(tmp_path):
    run, _ = _run_dir(tmp_path, with_metrics=False)
    r = runner.invoke(app, ["report", str(run), "--no-compute", "--out", str(tmp_path / "r.html")])
    assert r.exit_code == 0, r.output
    page = (tmp_path / "r.html").read_text()
    assert "fedcharge evaluate DIR" in page and "fedcharge simulate-week DIR" in page
    assert "No metrics.csv" in page
    assert len(re.findall(r"data:image/png;base64,", page)) == 1  # the trips figure only

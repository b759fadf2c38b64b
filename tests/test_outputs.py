"""Outputs never clobber: every command's output option against its inputs, a run directory's records, a
file of the user's and a folder; refused with one line naming the path, the file left as it was. A file of
the command's own kind, and --overwrite, are replaced."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest
from typer.testing import CliRunner

from fedcharge.cli import app
from fedcharge.rundir import RunDir
from helpers import PAPER_YAML

runner = CliRunner()

RECORDS = ["run.json", "config.yaml", "metrics.csv", "rounds.csv", "eval_metrics.csv", "eval_sessions.json",
           "evaluation.csv", "evaluation.json", "evaluation_sessions.csv", "learning_curve.csv",
           "fleet_evaluation.csv", "checkpoints/global_latest.npz", "checkpoints/policy.json",
           "state/agent_0_r0001.npz", "week/trace.csv", "tb/events.out", "training.png", "report.html",
           "run.lock"]


@pytest.fixture()
def world(tmp_path: Path) -> dict[str, Path]:
    """A run directory holding every record (stand-in bytes), a price series file, a file of the user's."""
    import numpy as np
    import pandas as pd

    from fedcharge.prices.fetch import write_series_csv

    run = tmp_path / "run"
    for rel in RECORDS:
        (run / rel).parent.mkdir(parents=True, exist_ok=True)
        (run / rel).write_bytes(f"record {rel}\n".encode())
    (run / "run.lock").write_text('{"pid": 999999999, "proc_start": "0"}')  # a stale lock (no live process)
    idx = pd.date_range("2017-01-01", periods=24 * 40, freq="h", tz="America/Los_Angeles")
    prices = tmp_path / "prices.csv"
    write_series_csv(pd.Series(30 + 10 * np.sin(np.arange(idx.size) / 3.8), index=idx), prices)
    user = tmp_path / "notes.csv"
    user.write_text("my,own\n1,2\n")
    folder = tmp_path / "folder"
    folder.mkdir()
    return {"run": run, "prices": prices, "user": user, "folder": folder}


def _commands(w: dict[str, Path]) -> dict[str, tuple[list[str], list[Path], str | None]]:
    """command -> (its arguments before --out, its inputs, the run record it owns)."""
    run = w["run"]
    return {
        "report": (["report", str(run), "--no-compute", "-c", str(PAPER_YAML)], [PAPER_YAML], "report.html"),
        "plot training": (["plot", "training", str(run)], [], "training.png"),
        "plot trips": (["plot", "trips", "-c", str(PAPER_YAML)], [PAPER_YAML], None),
        "prices fit": (["prices", "fit", str(w["prices"])], [w["prices"]], None),
        "prices fetch": (["prices", "fetch", "--start", "2017-01-01", "--end", "2017-01-02",
                          "--base-url", "http://127.0.0.1:9/none", "--pause-s", "0"], [], None),
    }


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "folder"


COMMANDS = ["report", "plot training", "plot trips", "prices fit", "prices fetch"]


@pytest.mark.parametrize("command", COMMANDS)
def test_no_command_writes_over_its_inputs_a_runs_records_a_users_file_or_a_folder(world, command):
    args, inputs, owned = _commands(world)[command]
    targets = [*inputs, *(world["run"] / r for r in RECORDS if r != owned), world["user"], world["folder"]]
    for target in targets:
        before = _sha(target)
        for extra in ([], ["--overwrite"]):
            if extra and target == world["user"]:
                continue  # --overwrite is what lets a user's own file go
            r = runner.invoke(app, [*args, "--out", str(target), *extra])
            line = " ".join(r.output.split())
            assert r.exit_code == 2, (command, target, extra, r.output)
            assert line.startswith("error: ") and str(target) in line, (command, target, line)
            assert "Traceback" not in r.output
            assert _sha(target) == before, (command, target, "changed")


def test_a_file_of_the_commands_own_kind_and_overwrite_are_replaced(world, tmp_path):
    png = tmp_path / "trips.png"
    for _ in range(2):  # the second run replaces the figure the first wrote
        r = runner.invoke(app, ["plot", "trips", "-c", str(PAPER_YAML), "--out", str(png)])
        assert r.exit_code == 0, r.output
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and b"fedcharge plot" in png.read_bytes()[:4096]
    model = tmp_path / "model.json"
    for _ in range(2):
        r = runner.invoke(app, ["prices", "fit", str(world["prices"]), "--out", str(model)])
        assert r.exit_code == 0, r.output
    from fedcharge.prices.model import PriceModel

    assert PriceModel.from_json(model).ar_lags
    r = runner.invoke(app, ["prices", "fit", str(world["prices"]), "--out", str(world["user"]), "--overwrite"])
    assert r.exit_code == 0, r.output
    assert PriceModel.from_json(world["user"]).ar_lags  # the user asked for it by name


def test_report_writes_its_own_page_in_the_run_and_replaces_only_that(tmp_path):
    run = tmp_path / "reference"  # a folder of reference controllers only: nothing to compute
    run.mkdir()
    for _ in range(2):
        r = runner.invoke(app, ["report", str(run), "--no-compute", "-c", str(PAPER_YAML)])
        assert r.exit_code == 0, r.output
    assert b'<meta name="generator" content="fedcharge report">' in (run / "report.html").read_bytes()[:2048]
    assert RunDir(run).report == run / "report.html"

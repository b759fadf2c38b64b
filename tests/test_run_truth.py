"""A run directory that tells the truth: --resume refuses an edited config and does nothing where nothing is
asked; evaluate / report refuse a run that is being trained and score the round run.json names; plausible
prices and trainable configs, refused before anything starts; the environment's API; user text printed
literally."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from fedcharge.cli import app
from fedcharge.config import ConfigError, config_digest
from fedcharge.rundir import RunDir
from helpers import paper_config, paper_config_from

runner = CliRunner()


def _digests(run: Path) -> dict[str, str]:
    return {str(p.relative_to(run)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(run.rglob("*")) if p.is_file()}


def _stand_in_run(tmp_path: Path, rounds: int = 3, saved: tuple[int, ...] = (0, 1, 2, 3)) -> tuple[Path, object]:
    """A run directory as `fedcharge train` leaves it after ``rounds`` rounds (random weights), its run.json
    recording the config as the recorder does."""
    from fedcharge.agent_setup import RunResources

    cfg = paper_config_from({"evaluation": {"sessions_per_type": 3},
                             "sac": {"actor_hidden": [16, 16], "critic_hidden": [16, 16]},
                             "federation": {"num_rounds": rounds}})
    run = tmp_path / "run"
    run.mkdir()
    rd, res = RunDir(run), RunResources(cfg)
    rd.write_config(cfg)
    rd.write_info({"mode": "federated", "agents": cfg.federation.agents, "num_rounds": rounds,
                   "rounds_completed": rounds, "status": "completed", "config_sha256": config_digest(cfg),
                   "config": cfg.model_dump(mode="json")})
    for i in range(3):
        rd.save_agent(i, res.new_agent(seed=i).get_weights())
    for r in saved:
        glob = res.new_agent(seed=100 + r)
        rd.save_global(r, glob.get_weights(), glob.dims())
    return run, cfg


# ----------------------------------------------------------------------------- --resume
def test_resume_refuses_an_edited_config_naming_what_changed(tmp_path):
    run, cfg = _stand_in_run(tmp_path)
    edited = (run / "config.yaml").read_text().replace("name: overtime", "name: night_owl").replace(
        "- overtime", "- night_owl")
    (run / "config.yaml").write_text(edited.replace("lr_actor: 0.001", "lr_actor: 0.0003"))
    before = _digests(run)
    r = runner.invoke(app, ["train", "--resume", str(run), "--rounds", "5"])
    out = " ".join(r.output.split())
    assert r.exit_code == 2, r.output
    assert "differs from the config the run in" in out and "sac.lr_actor: 0.001 -> 0.0003" in out
    assert "federation.agents: ['standard', 'early', 'overtime'] -> ['standard', 'early', 'night_owl']" in out
    assert "Traceback" not in r.output and _digests(run) == before  # nothing written


def test_resume_with_no_more_rounds_asked_changes_nothing(tmp_path):
    run, cfg = _stand_in_run(tmp_path)
    before = _digests(run)
    for args in (["--rounds", "1"], ["--rounds", "3"], []):
        r = runner.invoke(app, ["train", "--resume", str(run), *args])
        assert r.exit_code == 0, r.output
        assert "nothing to do: the run in" in " ".join(r.output.split()) and "has completed 3 rounds" in r.output
        assert _digests(run) == before  # config.yaml and run.json still say 3 rounds
    assert json.loads((run / "run.json").read_text())["num_rounds"] == 3


def test_resume_refuses_a_run_json_whose_config_was_edited_by_hand(tmp_path):
    from fedcharge.launch.training import train
    from fedcharge.rundir import CorruptFileError

    run, cfg = _stand_in_run(tmp_path)
    info = json.loads((run / "run.json").read_text())
    info["config"]["reward"]["sigma_p"] = 1.0
    (run / "run.json").write_text(json.dumps(info))
    with pytest.raises(CorruptFileError, match="does not match its config_sha256"):
        train(cfg, run, resume=True, progress=False)


def test_a_run_recorded_before_a_setting_existed_stays_readable_and_resumable(tmp_path):
    """run.json of an older fedcharge records no federation.ray_address, client_num_gpus or sampling (settings
    added since, with defaults): its digest is of the record as written, so the run is still read (the new
    settings at their defaults) and --resume goes on; a hand edit of the record is still caught."""
    from fedcharge.config import settings_digest
    from fedcharge.rundir import CorruptFileError

    run, cfg = _stand_in_run(tmp_path)
    info = json.loads((run / "run.json").read_text())
    for key in ("ray_address", "client_num_gpus", "sampling"):
        del info["config"]["federation"][key]
    info["config_sha256"] = settings_digest(info["config"])
    (run / "run.json").write_text(json.dumps(info))
    trained = RunDir(run).trained_config()
    assert trained is not None and trained.federation.sampling == "fixed" and trained.federation.ray_address is None
    r = runner.invoke(app, ["train", "--resume", str(run), "--rounds", "3"])
    assert r.exit_code == 0 and "nothing to do" in r.output, r.output
    info["config"]["federation"]["num_rounds"] = 7
    (run / "run.json").write_text(json.dumps(info))
    with pytest.raises(CorruptFileError, match="does not match its config_sha256"):
        RunDir(run).trained_config()


# ----------------------------------------------------------------------------- evaluate / report
def test_evaluate_scores_the_round_run_json_names_and_refuses_where_it_is_missing(tmp_path):
    run, _ = _stand_in_run(tmp_path, rounds=3, saved=(0, 1, 2))  # the final round's checkpoint is gone
    (run / "checkpoints" / "global_latest.npz").unlink()
    r = runner.invoke(app, ["evaluate", str(run), "--controllers", "uncontrolled,optimal,policy"])
    out = " ".join(r.output.split())
    assert r.exit_code == 2 and "global_round_0003.npz: run.json says 3 rounds completed" in out, r.output
    assert "rounds saved: 0-2" in out and "--round R" in out and not (run / "evaluation.csv").exists()
    r = runner.invoke(app, ["evaluate", str(run), "--controllers", "uncontrolled,optimal,policy", "--round", "2"])
    assert r.exit_code == 0, r.output
    assert "the global model of round 2" in " ".join(r.output.split())
    source = json.loads((run / "evaluation.json").read_text())["policy_source"]
    assert source["round"] == 2 and source["rounds_completed"] == 3
    r = runner.invoke(app, ["evaluate", str(run), "--round", "7"])
    assert r.exit_code == 2 and "round 7 has no global checkpoint" in " ".join(r.output.split())


def test_evaluate_uses_the_final_rounds_checkpoint_not_an_older_latest(tmp_path):
    from fedcharge.evaluation.runs import load_run_policy

    run, cfg = _stand_in_run(tmp_path, rounds=3)
    rd = RunDir(run)
    (run / "checkpoints" / "global_latest.npz").unlink()
    np.savez(run / "checkpoints" / "global_latest.npz", **rd.load_weights("global", round=1))  # a stale latest
    policy = load_run_policy(run, cfg)
    final = rd.load_weights("global", round=3)
    got = policy.policy_for("standard").get_weights()
    assert all(np.array_equal(got[k], final[k]) for k in final)


def test_evaluate_and_report_refuse_a_run_that_is_being_trained(tmp_path):
    from fedcharge.rundir import lock

    run, _ = _stand_in_run(tmp_path)
    (run / "run.lock").write_text(json.dumps({"pid": os.getpid(), "proc_start": lock._proc_start(os.getpid()),
                                              "started": "2026-12-20T10:00:00"}))
    for cmd in (["evaluate", str(run)], ["report", str(run)], ["simulate-week", str(run)]):
        r = runner.invoke(app, cmd)
        out = " ".join(r.output.split())
        assert r.exit_code == 2, (cmd, r.output)
        assert f"is being trained right now (pid {os.getpid()}, started 2026-12-20T10:00:00)" in out, out
    r = runner.invoke(app, ["evaluate", str(run), "--controllers", "uncontrolled,optimal,policy", "--round", "2"])
    assert r.exit_code == 0, r.output  # a round it has completed, named explicitly


# ----------------------------------------------------------------------------- plausible, trainable
def test_an_implausible_price_is_refused_by_hour_with_its_value_and_file(tmp_path, caiso_xlsx):
    import openpyxl

    from fedcharge.config import PricesConfig
    from fedcharge.prices import load_prices
    from fedcharge.prices.errors import PriceDataError

    bad = tmp_path / "bad.xlsx"
    wb = openpyxl.load_workbook(caiso_xlsx)
    ws = wb.worksheets[0]
    cell = next(c for row in ws.iter_rows() for c in row if isinstance(c.value, (int, float)) and c.column > 3
                and c.row > 12)
    cell.value = 1e12
    wb.save(bad)
    with pytest.raises(PriceDataError, match=r"bad.xlsx \[DLAP_PGAE-APND\]: 1 hour\(s\) outside the plausible "
                                             r"range \[-10000, 20000\] \$/MWh .*: 1e\+12"):
        load_prices(PricesConfig(source="caiso", path=bad))


def test_a_config_that_allows_no_session_is_refused_before_anything_starts(tmp_path):
    from fedcharge.launch.training import train

    cfg = paper_config_from({"users": {"min_session_h": 40}})
    out = tmp_path / "run"
    with pytest.raises(ConfigError, match=r"no valid train session of user type 'standard' can be drawn .* "
                                          r"users.min_session_h = 40 h"):
        train(cfg, out, progress=False)
    assert not out.exists()  # no directory, no lock, no process
    cfg = paper_config_from({"prices": {"model_days": 20}})  # days 1..20 of January: no evaluation day
    with pytest.raises(ConfigError, match=r"no valid eval session .*no eval days.*\(20 days of the price model, "
                                          r"days 1..20"):
        train(cfg, out, progress=False)


# ----------------------------------------------------------------------------- the environment's API
def test_the_env_refuses_a_render_mode_and_a_none_action_by_name():
    import gymnasium as gym

    import fedcharge  # noqa: F401

    with pytest.raises(ValueError, match="render_mode 'human': EVChargingEnv renders nothing"):
        gym.make("fedcharge/EVCharging-v0", config=paper_config(), render_mode="human")
    env = gym.make("fedcharge/EVCharging-v0", config=paper_config())
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action is None"):
        env.unwrapped.step(None)
    with pytest.raises(ValueError, match="action must be a number array of shape \\(1,\\), got 'x'"):
        env.unwrapped.step("x")


# ----------------------------------------------------------------------------- literal text
def test_an_error_line_prints_the_users_text_literally(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("federation:\n  agents: ['[bold]x[/bold]']\n")
    r = runner.invoke(app, ["train", "-c", str(cfg), "--out", str(tmp_path / "run")])
    assert r.exit_code == 2
    assert "unknown user type '[bold]x[/bold]'" in " ".join(r.output.split()), r.output

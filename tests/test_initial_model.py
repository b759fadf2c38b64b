"""federation.initial_model: a run that starts from another run's global model (fedcharge.rundir.initial_model)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fedcharge.agent_setup import RunResources
from fedcharge.config import ConfigError
from fedcharge.launch.training import train
from fedcharge.rundir import RunDir, save_weights
from fedcharge.rundir.initial_model import load_initial_model
from helpers import tiny_cfg


def test_a_run_starts_from_another_runs_global_model_and_a_model_that_does_not_fit_is_one_line(tmp_path):
    first = tmp_path / "pretrained"
    cfg = tiny_cfg(num_rounds=1, eval_every=0)
    assert train(cfg, first, progress=False)["status"] == "completed"
    pretrained = RunDir(first).load_weights("global", round=1)

    # the next run's round 0 is that model; its agents train from it
    cfg2 = tiny_cfg(num_rounds=1, eval_every=0, initial_model=first, seed=7)
    second = tmp_path / "fine-tuned"
    assert train(cfg2, second, progress=False)["status"] == "completed"
    start, after = RunDir(second).load_weights("global", round=0), RunDir(second).load_weights("global", round=1)
    assert start.keys() == pretrained.keys()
    assert all(np.array_equal(start[k], pretrained[k]) for k in pretrained)
    assert any(not np.array_equal(after[k], start[k]) for k in start)
    # a checkpoint file works as well as its run directory
    shapes = RunResources(cfg).new_agent(seed=0).weight_shapes()
    ck = load_initial_model(RunDir(first).weights_path("global", 1), shapes)
    assert all(np.array_equal(ck[k], pretrained[k]) for k in pretrained)

    # other widths: refused before anything starts, naming the weight and the settings that differ
    wide = tiny_cfg(num_rounds=1, initial_model=first)
    wide.sac.actor_hidden = [64, 64]
    with pytest.raises(ConfigError) as exc:
        train(wide, tmp_path / "wide", progress=False)
    msg = str(exc.value)
    assert "do not fit" in msg and "of another shape: actor.trunk.0.weight (128, " in msg, msg
    assert "(this run's (64, " in msg, msg
    assert "sac.actor_hidden" in msg and not (tmp_path / "wide" / "run.json").exists()

    # no such path; a run directory with no completed round; a damaged weight
    with pytest.raises(ConfigError, match="no such run directory or checkpoint"):
        load_initial_model(tmp_path / "nowhere", shapes)
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "run.json").write_text(json.dumps({"status": "failed"}))
    with pytest.raises(ConfigError, match="no completed global model"):
        load_initial_model(empty, shapes)
    bad = dict(pretrained)
    bad[next(iter(bad))] = np.full_like(bad[next(iter(bad))], np.nan)
    save_weights(tmp_path / "nan.npz", bad)
    with pytest.raises(ConfigError, match="not finite"):
        load_initial_model(tmp_path / "nan.npz", shapes)


def test_a_run_that_pretrains_starts_from_its_pretraining_and_reuses_it(tmp_path):
    """pretrain.rounds > 0: RUN_DIR/pretrain is a run of its own on pretrain.evs simulated EVs (another seed than
    the fleet's), every EV every round, no DP; the run's round 0 is its last global model; run again into the
    same directory (the run itself cut short), the completed pretraining is reused, not retrained."""
    from fedcharge.config import pretrain_config

    cfg = tiny_cfg(num_rounds=1, eval_every=0)
    cfg.pretrain.rounds, cfg.pretrain.evs, cfg.pretrain.episodes_per_round = 2, 4, 2
    pre = pretrain_config(cfg)
    assert (pre.fleet_size, pre.fleet.seed, pre.federation.num_rounds, pre.federation.episodes_per_round) == (
        4, cfg.pretrain.fleet_seed, 2, 2)
    assert pre.federation.fraction_train == 1.0 and not pre.federation.dp.enabled and pre.pretrain.rounds == 0
    out = tmp_path / "run"
    info = train(cfg, out, progress=False)
    assert info["status"] == "completed" and info["rounds_completed"] == 1
    pre_info = json.loads((out / "pretrain" / "run.json").read_text())
    assert pre_info["rounds_completed"] == 2 and pre_info["fleet_size"] == 4
    rounds = [r.split(",")[-1] for r in (out / "pretrain" / "rounds.csv").read_text().splitlines()[1:]]
    assert rounds == ["0 1 2 3", "0 1 2 3"]  # every simulated EV, every round
    pretrained = RunDir(out / "pretrain").load_weights("global", round=2)
    start = RunDir(out).load_weights("global", round=0)
    assert all(np.array_equal(start[k], pretrained[k]) for k in pretrained)

    # the run's own files gone (cut short before it started): the same command reuses the pretraining
    before = (out / "pretrain" / "checkpoints" / "global_round_0002.npz").stat().st_mtime_ns
    import shutil

    for f in RunDir(out).run_files():
        if f != out / "pretrain" and f.is_dir():
            shutil.rmtree(f)
        elif f != out / "pretrain":
            f.unlink(missing_ok=True)
    assert train(cfg, out, progress=False)["status"] == "completed"
    assert (out / "pretrain" / "checkpoints" / "global_round_0002.npz").stat().st_mtime_ns == before


@pytest.mark.parametrize("data, fragment", [
    ({"pretrain": {"rounds": 2}, "federation": {"initial_model": "x"}}, "both set"),
    ({"pretrain": {"rounds": 2, "fleet_seed": 0}}, "the fleet's own"),
    ({"pretrain": {"rounds": 2}, "federation": {"mode": "local"}}, "pretrain needs mode 'federated'"),
])
def test_pretraining_settings_that_cannot_work_are_refused(data, fragment):
    from helpers import paper_config_from

    with pytest.raises(ConfigError) as exc:
        paper_config_from(data)
    assert fragment in str(exc.value), str(exc.value)


def test_a_fresh_agent_starts_at_the_temperature_its_starting_model_was_trained_at(tmp_path):
    """An EV that fine-tunes another run's model starts its SAC temperature at the mean alpha of that run's last
    round (start_temperature), not at sac.initial_alpha = 1, whose entropy bonus would pull the pretrained actor
    towards random actions; with alpha's step size ~0 it stays there, also across the state restored in round 2.
    A checkpoint file carries no temperature: sac.initial_alpha."""
    import csv

    from fedcharge.rundir.initial_model import start_temperature

    first, pre = tmp_path / "pretrained", tiny_cfg(num_rounds=1, eval_every=0)
    pre.sac.lr_alpha = 0.3  # its temperature comes down within the round
    assert train(pre, first, progress=False)["status"] == "completed"
    with (first / "metrics.csv").open() as f:
        trained = [float(r["alpha"]) for r in csv.DictReader(f) if r["round"] == "1" and r["status"] == "ok"]
    start = start_temperature(first)
    assert start == pytest.approx(float(np.mean(trained))) and start < 0.9  # it came down
    assert start_temperature(RunDir(first).weights_path("global", 1)) is None

    cfg = tiny_cfg(num_rounds=2, eval_every=0, initial_model=first, seed=7)
    cfg.sac.lr_alpha = 1e-9
    out = tmp_path / "fine-tuned"
    assert train(cfg, out, progress=False)["status"] == "completed"
    with (out / "metrics.csv").open() as f:
        alphas = [float(r["alpha"]) for r in csv.DictReader(f) if r["status"] == "ok"]
    assert len(alphas) == 6 and all(a == pytest.approx(start, rel=1e-4) for a in alphas)


def test_a_fleet_round_whose_pretraining_is_not_there_says_the_command_that_trains_it(tmp_path):
    """A deployment run (flwr run) of a config that pretrains, in a run directory without its pretraining: one
    line naming RUN_DIR/pretrain and `fedcharge train ... --pretrain-only`, not a missing initial_model; and
    --pretrain-only refuses a config without a pretraining and --resume."""
    from fedcharge.rundir.initial_model import start_model
    from helpers import paper_config_from

    cfg = paper_config_from({"pretrain": {"rounds": 3}})
    with pytest.raises(ConfigError) as exc:
        start_model(cfg, tmp_path / "run")
    msg = str(exc.value)
    assert str(tmp_path / "run" / "pretrain") in msg and "pretrain.rounds = 3" in msg, msg
    assert f"--out {tmp_path / 'run'} --pretrain-only" in msg, msg
    done = RunDir(tmp_path / "run" / "pretrain")
    done.path.mkdir(parents=True)
    done.info.write_text(json.dumps({"status": "completed", "rounds_completed": 3}))
    assert start_model(cfg, tmp_path / "run") == done.path
    assert start_model(tiny_cfg(), tmp_path / "run") is None
    with pytest.raises(ValueError, match=r"no pretraining \(pretrain.rounds = 0\)"):
        train(tiny_cfg(), tmp_path / "x", progress=False, pretrain_only=True)
    with pytest.raises(ValueError, match="not --resume"):
        train(cfg, tmp_path / "x", progress=False, pretrain_only=True, resume=True)
    assert not (tmp_path / "x").exists()

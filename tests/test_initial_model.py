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

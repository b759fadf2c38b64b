"""The run directory (fedcharge.run): atomic writes, checkpoints and policies, the recorder, the metric schema."""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import numpy as np
import pytest

from fedcharge import metrics as M
from fedcharge.agent_setup import RunResources
from fedcharge.config import Config
from fedcharge.rundir import CorruptFileError, RunDir, atomic_write, save_weights, write_text
from fedcharge.rundir import files as rundir
from fedcharge.rundir.recorder import ClientFailure, ClientResult, RunRecorder
from helpers import paper_config


def small_cfg() -> Config:
    cfg = paper_config()
    cfg.prices.model_days = 45
    cfg.sac.actor_hidden = [16, 16]
    cfg.sac.critic_hidden = [16, 16]
    return cfg


def _no_temp_files(d) -> bool:
    return not [p.name for p in d.iterdir() if ".tmp" in p.name]


# ----------------------------------------------------------------------------- atomic writes
def test_a_failure_mid_write_leaves_the_old_file(tmp_path):
    path = tmp_path / "run.json"
    write_text(path, '{"rounds_completed": 3}')

    def half_then_crash(tmp):
        tmp.write_text('{"rounds_comp')
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_write(path, half_then_crash)
    assert json.loads(path.read_text()) == {"rounds_completed": 3}
    assert _no_temp_files(tmp_path)
    run = RunDir(tmp_path)
    with pytest.raises(TypeError):  # not JSON-serialisable: run.json stays as it was
        run.write_info({"rounds_completed": 4, "bad": object()})
    assert run.read_info() == {"rounds_completed": 3} and _no_temp_files(tmp_path)


def test_a_checkpoint_interrupted_mid_save_keeps_the_previous_weights(tmp_path, monkeypatch):
    run = RunDir(tmp_path)
    old = {"actor.w": np.arange(6, dtype=np.float32).reshape(2, 3)}
    save_weights(run.weights_path("global"), old)

    def crash(path, **arrays):
        with open(path, "wb") as f:
            f.write(b"PK\x03\x04 half an npz")
        raise KeyboardInterrupt

    monkeypatch.setattr(np, "savez", crash)
    with pytest.raises(KeyboardInterrupt):
        save_weights(run.weights_path("global"), {"actor.w": np.zeros((2, 3), np.float32)})
    monkeypatch.undo()
    np.testing.assert_array_equal(run.load_weights("global")["actor.w"], old["actor.w"])
    assert _no_temp_files(run.checkpoints)


def test_csv_tables_append_and_truncate_like_csv_writer(tmp_path):
    run = RunDir(tmp_path)
    run.start_csv(run.rounds, M.ROUND_COLUMNS)
    run.append_csv(run.rounds, [[1, 0.5, 0.1, 0.1, 0.0, 3, 0, -1.5, 1, "", "0 1 2"]])
    run.append_csv(run.rounds, [[2, 0.25, 0.1, 0.1, 0.0, 2, 1, float("nan"), 1, "", "0 1 2"],
                                [3, 0.2, 0.1, 0.1, 0.0, 3, 0, -2.0, 1, "", "0 1 2"]])
    assert run.rounds.read_bytes() == (",".join(M.ROUND_COLUMNS) + "\r\n1,0.5,0.1,0.1,0.0,3,0,-1.5,1,,0 1 2\r\n"
                                       "2,0.25,0.1,0.1,0.0,2,1,nan,1,,0 1 2\r\n3,0.2,0.1,0.1,0.0,3,0,-2.0,1,,0 1 2\r\n"
                                       ).encode()
    run.start_csv(run.rounds, M.ROUND_COLUMNS, keep_rounds=2)  # a run resumed after round 2
    assert [r["round"] for r in run.read_csv(run.rounds)] == ["1", "2"]
    run.append_csv(run.rounds, [[3, 0.2, 0.1]])  # a row cut short: refused naming the file and line, not dropped
    with pytest.raises(CorruptFileError, match=r"rounds\.csv: line 4 has 3 of the header's 11 fields"):
        run.read_csv(run.rounds)
    with pytest.raises(CorruptFileError, match=r"rounds\.csv: line 4"):
        run.start_csv(run.rounds, M.ROUND_COLUMNS, keep_rounds=2)
    run.rounds.write_bytes(bytes(b ^ 0x5A for b in run.rounds.read_bytes()))  # garbled
    with pytest.raises(CorruptFileError, match=r"rounds\.csv: not UTF-8 text|its header lacks"):
        run.read_csv(run.rounds, ("round",))
    assert _no_temp_files(tmp_path)


# ----------------------------------------------------------------------------- policies
def test_a_policy_loads_from_its_checkpoint_without_price_data(tmp_path, monkeypatch):
    cfg = small_cfg()
    cfg.sac.critic = "post_decision"
    agent = RunResources(cfg).new_agent(seed=3)  # training builds the env (and loads prices) once
    run = RunDir(tmp_path)
    run.write_config(cfg)
    run.write_info({"mode": "federated", "agents": cfg.federation.agents, "rounds_completed": 1})
    run.save_global(1, agent.get_weights(), agent.dims())

    from fedcharge.prices.data import PriceData

    def no_prices(*args, **kwargs):
        raise AssertionError("price data loaded to build a policy")

    monkeypatch.setattr(PriceData, "__post_init__", no_prices)  # no price series can be made
    with pytest.raises(AssertionError):  # the guard works: building an env now fails
        RunResources(cfg).env("standard")
    policy = run.load_policy("global")
    assert policy.post_decision == agent.post_decision and policy.obs_dim == agent.obs_dim
    obs = np.random.default_rng(0).normal(size=(5, agent.obs_dim)).astype(np.float32)
    np.testing.assert_array_equal(policy.act(obs, deterministic=True), agent.act(obs, deterministic=True))

    from fedcharge.evaluation.runs import load_run_policy

    ctrl = load_run_policy(tmp_path, cfg)
    np.testing.assert_array_equal(ctrl.policy_for("early").act(obs, True), agent.act(obs, True))


def test_a_checkpoint_without_dimensions_is_a_clear_error(tmp_path):
    run = RunDir(tmp_path)
    save_weights(run.weights_path("global"), {"actor.w": np.zeros(2, np.float32)})
    assert run.has_policy()
    with pytest.raises(FileNotFoundError, match="policy.json"):
        run.load_policy()


# ----------------------------------------------------------------------------- recorder and schema
def _result(node: int, agent: int, reward_parts: tuple[float, float, float]) -> ClientResult:
    values = {m.key: float(k + 1) for k, m in enumerate(M.CLIENT_METRICS)}
    values |= {m.key: v for m, v in zip(M.REWARD_PARTS, reward_parts)} | {M.REWARD.key: sum(reward_parts)}
    values |= {M.AGENT_INDEX: agent, M.ROUND: 1, M.NUM_EXAMPLES: 10.0, M.WEIGHT: 1.0}
    return ClientResult(node, values, {"actor.w": np.full(2, agent, np.float32)})


def test_recorder_writes_the_schema_and_the_plots_read_it(tmp_path):
    from fedcharge.plots.training import read_training_metrics

    cfg = small_cfg()
    run = RunDir(tmp_path)
    rec = RunRecorder(run, cfg, resume=False, warn=lambda s: None)
    rec.record_round(1, [_result(12, 2, (-1.0, -2.0, 0.0)), _result(10, 0, (3.0, -1.0, -1.0))], [], 0.5)
    rec.record_round(2, [_result(10, 0, (1.0, 0.0, 0.0))], [ClientFailure(12, "boom")], 0.25)
    rec.round_done(2)
    with run.metrics.open(newline="") as f:
        rows = list(csv.reader(f))
    assert tuple(rows[0]) == M.METRIC_COLUMNS
    assert [r[:4] for r in rows[1:]] == [["1", "0", "standard", "ok"], ["1", "2", "overtime", "ok"],
                                         ["2", "0", "standard", "ok"], ["2", "2", "overtime", "failed"]]
    by_col = dict(zip(M.METRIC_COLUMNS, rows[1]))
    assert float(by_col[M.REWARD.column]) == 1.0 and float(by_col[M.REWARD_PRICE.column]) == 3.0
    assert float(by_col[M.TRAIN_TIME.column]) == M.CLIENT_METRICS.index(M.TRAIN_TIME) + 1
    assert rows[4][4:] == [""] * len(M.CLIENT_METRICS)
    np.testing.assert_array_equal(run.load_weights(2)["actor.w"], [2, 2])
    rounds = run.read_csv(run.rounds)
    assert [float(r["mean_reward"]) for r in rounds] == [-1.0, 1.0] and rounds[1]["failed"] == "1"
    info = run.read_info()
    assert info["rounds_completed"] == 2 and info["failures"][0]["agent"] == 2
    data = read_training_metrics(tmp_path)
    assert list(data) == ["agent 0 (standard)", "agent 2 (overtime)", "global average"]
    np.testing.assert_array_equal(data["global average"][M.REWARD.column], [-1.0, 1.0])
    np.testing.assert_array_equal(data["agent 0 (standard)"][M.REWARD_PRICE.column], [3.0, 1.0])
    rec.close("completed")
    # resume after round 1: round 2's rows go, round 1's stay
    RunRecorder(run, cfg, resume=True, warn=lambda s: None)
    assert {r["round"] for r in run.read_csv(run.metrics)} == {"1", "2"}  # run.json says 2 completed
    run.write_info(info | {"rounds_completed": 1})
    RunRecorder(run, cfg, resume=True, warn=lambda s: None).close("completed")
    assert {r["round"] for r in run.read_csv(run.metrics)} == {"1"}
    assert _no_temp_files(tmp_path)


def test_client_metrics_are_what_the_learner_reports():
    from fedcharge.learner.rollout import EpisodeStats
    from fedcharge.mdp import REWARD_PARTS

    assert REWARD_PARTS == tuple(m.key for m in M.REWARD_PARTS)  # the schema follows the MDP's reward parts
    stats = EpisodeStats(reward=-3.0, steps=4, terminated=True)
    assert [m.key for m in M.EVAL_METRICS] == [k for k in stats.as_dict() if k != "terminated"]
    assert stats.reward_price == 0.0 and stats.as_dict()["steps"] == 4
    assert set(M.ALLOWED_METRICS) >= {m.key for m in M.CLIENT_METRICS}
    assert len(set(M.METRIC_COLUMNS)) == len(M.METRIC_COLUMNS)


def test_evaluation_and_the_cli_load_without_federation_flower_or_jax():
    import subprocess
    import sys

    code = ("import sys, fedcharge.cli, fedcharge.evaluation, fedcharge.evaluation.week, fedcharge.report, "
            "fedcharge.rundir, fedcharge.plots.training; "
            "print(sorted(m for m in sys.modules\n"
            "             if m.startswith(('fedcharge.federation', 'flwr', 'jax', 'torch', 'ray'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_recorder_and_plots_cope_with_metrics_a_client_did_not_share(tmp_path):
    """By default a reply holds no steps, num-examples, anxiety/departure parts or timings
    (docs/model.md §6): empty cells, empty rounds.csv timings, no TensorBoard scalar, no curve."""
    from fedcharge.plots.training import plot_training_curves, read_training_metrics

    cfg = small_cfg()
    run = RunDir(tmp_path)
    rec = RunRecorder(run, cfg, resume=False, warn=lambda s: None)
    for r in (1, 2):
        rec.record_round(r, [ClientResult(n, M.select_shared(_result(n, a, (-1.0, -2.0, -0.5)).metrics),
                                          {"actor.w": np.zeros(2, np.float32)}) for n, a in ((10, 0), (12, 1))],
                         [], 0.5)
        rec.round_done(r)
    rows = run.read_csv(run.metrics)
    assert len(rows) == 4 and all(r["status"] == "ok" for r in rows)
    for m in M.CLIENT_METRICS:
        shared = m.key in M.DEFAULT_SHARED
        assert all((r[m.column] != "") == shared for r in rows), m.column
    assert float(rows[0][M.REWARD.column]) == -3.5 and float(rows[0][M.REWARD_PRICE.column]) == -1.0
    rounds = run.read_csv(run.rounds)
    assert [r["train_time_max"] for r in rounds] == ["", ""] and float(rounds[0]["mean_reward"]) == -3.5
    assert run.read_info()["shared_metrics"] == list(M.DEFAULT_SHARED)
    rec.close("completed")
    data = read_training_metrics(tmp_path)
    assert set(data["global average"]) == {"round", M.REWARD.column, M.REWARD_PRICE.column}
    assert plot_training_curves(tmp_path).is_file()
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    (events,) = run.tb.glob("events.out.tfevents.*")
    tags = set(EventAccumulator(str(events)).Reload().Tags()["scalars"])
    assert not any(t.endswith(("/reward_anxiety", "/reward_departure")) for t in tags)
    assert M.global_mean_tag(M.REWARD) in tags and M.agent_tag(0, "standard", M.CRITIC_LOSS) in tags


def test_agent_states_are_flushed_every_sync_every_rounds_and_the_newest_flushed_one_is_kept(tmp_path, monkeypatch):
    """A state file is always complete (atomic), flushed to disk every sync_every-th round only; the
    newest flushed state stays besides the newest three, so a power cut costs at most sync_every - 1 rounds
    (three: the server may have recorded only the round before the one just trained, rundir.background)."""
    from fedcharge.rundir import AgentStates
    from helpers import tiny_cfg

    agent = RunResources(tiny_cfg()).new_agent(1, 0)
    synced: list[str] = []
    real_fsync = rundir._fsync
    monkeypatch.setattr(rundir, "_fsync",
                        lambda p, directory=False: (synced.append(Path(p).name), real_fsync(p, directory))[1])
    states = AgentStates(tmp_path, sync_every=5)
    for r in range(1, 9):
        states.save(agent, 0, r)
    assert [n for n in synced if n.endswith(".npz")] == [f".agent_0_r0005.{os.getpid()}.tmp.npz"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["agent_0_r0005.npz", "agent_0_r0006.npz", "agent_0_r0007.npz",
                                                          "agent_0_r0008.npz"]
    assert states.latest(0, 9)[1] == 8
    assert AgentStates(tmp_path / "default").sync_every == 10


def test_a_rounds_directory_flushes_happen_once_at_the_end_of_the_block(tmp_path, monkeypatch):
    calls: list[tuple[str, bool]] = []
    real_fsync = rundir._fsync
    monkeypatch.setattr(rundir, "_fsync", lambda p, directory=False: (calls.append((Path(p).name, directory)),
                                                                      real_fsync(p, directory))[1])
    with rundir.sync_dirs_at_end():
        rundir.write_text(tmp_path / "a.txt", "a")
        rundir.write_text(tmp_path / "b.txt", "b")
        assert [c for c in calls if c[1]] == [], "no directory flush inside the block"
        assert (tmp_path / "a.txt").read_text() == "a"
    assert [c for c in calls if c[1]] == [(tmp_path.name, True)]
    assert [c[0] for c in calls if not c[1]] == [f".a.{os.getpid()}.tmp.txt", f".b.{os.getpid()}.tmp.txt"]
    calls.clear()
    rundir.write_text(tmp_path / "c.txt", "c")
    assert calls == [(f".c.{os.getpid()}.tmp.txt", False), (tmp_path.name, True)]


def test_resuming_a_run_of_the_pytorch_learner_is_one_clear_error(tmp_path):
    """fedcharge 0.1 kept its agents' states as torch.save files (agent_<i>_rXXXX.pt): --resume and a node
    that finds them say which fedcharge wrote them and what to do, never start the agents afresh."""
    from fedcharge.config import ConfigError
    from fedcharge.rundir.layout import LegacyStatesError
    from fedcharge.rundir.resume import check_resumable

    out = RunDir(tmp_path / "run")
    out.state.path.mkdir(parents=True)
    for r in (9, 10):
        (out.state.path / f"agent_0_r{r:04d}.pt").write_bytes(b"PK\x03\x04 a torch.save zip")
    with pytest.raises(ConfigError, match=r"--resume: .*state holds agent states of fedcharge 0\.1's PyTorch learner "
                                          r"\(agent_0_r0010\.pt, 2 file\(s\)\).*train the run again \(--overwrite"):
        check_resumable(out, {}, paper_config(), warn=lambda s: None)
    with pytest.raises(LegacyStatesError, match="cannot continue them"):
        out.state.check_not_legacy()
    assert out.state.latest(0, 11) is None  # the .pt files are not states of this learner
    (out.state.path / "agent_0_r0009.pt").unlink()
    (out.state.path / "agent_0_r0010.pt").unlink()
    out.state.check_not_legacy()  # nothing left: no error


def test_background_jobs_run_in_order_and_a_failure_reaches_the_caller():
    """The recorder's thread runs jobs one after the other in submission order; a job that raises stops the
    queue (later jobs do not run) and its exception is raised by the caller's next wait or submit."""
    import threading

    from fedcharge.rundir.background import Background

    bg, ran, gate = Background(), [], threading.Event()
    bg.submit(gate.wait)  # holds the queue until released: the caller goes on meanwhile
    for i in range(5):
        bg.submit(ran.append, i)
    assert ran == []
    gate.set()
    bg.wait()
    assert ran == [0, 1, 2, 3, 4]
    bg.submit(lambda: 1 / 0)
    bg.submit(ran.append, 99)
    with pytest.raises(ZeroDivisionError):
        bg.wait()
    with pytest.raises(ZeroDivisionError):
        bg.submit(ran.append, 100)
    assert ran == [0, 1, 2, 3, 4] and isinstance(bg.close(), ZeroDivisionError)
    with pytest.raises(ZeroDivisionError):
        bg.submit(ran.append, 101)
    ok = Background()
    ok.close()
    with pytest.raises(RuntimeError, match="closed"):
        ok.submit(ran.append, 102)


def test_a_recorders_submitted_rounds_are_written_by_close(tmp_path):
    """finish_round handed to the recorder's thread: close() waits for it, so run.json and the tables hold
    every submitted round."""
    cfg = paper_config()
    rec = RunRecorder(RunDir(tmp_path / "run"), cfg, resume=False)
    w = {"actor.x": np.zeros(2, np.float32)}
    for r in (1, 2, 3):
        res = [ClientResult(node=10 + i, metrics={M.AGENT_INDEX: i, M.REWARD.key: -1.0 * r}, weights=w)
               for i in range(3)]
        rec.submit(rec.finish_round, r, res, [], 0.1, None, w, w, {"obs_dim": 2})
    rec.close("completed")
    info = json.loads((tmp_path / "run" / "run.json").read_text())
    assert info["rounds_completed"] == 3 and info["status"] == "completed"
    assert [r["round"] for r in RunDir(tmp_path / "run").read_csv(RunDir(tmp_path / "run").rounds)] == ["1", "2", "3"]

"""Federation on Flower: ClientApp/ServerApp glue, modes, faults, privacy, run dir.

Flower runs here use the embedded simulation runtime with tiny budgets (2–3 rounds, batch 8).
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from fedcharge.config import Config
from fedcharge.federation import task
from fedcharge.federation.checkpoint import load_policy, load_weights, save_weights

WEIGHT_PREFIXES = ("actor.", "critic1.", "critic2.")


def tiny_cfg(**fed) -> Config:
    cfg = Config()
    cfg.prices.model_days = 45  # Jan 1 – Feb 14: training days 1..20 of each month, evaluation the rest
    cfg.sac.learning_starts = 8
    cfg.sac.batch_size = 8
    cfg.sac.buffer_size = 2000
    cfg.federation.num_rounds = 2
    cfg.federation.eval_every = 1
    cfg.federation.eval_sessions = 2
    for k, v in fed.items():
        setattr(cfg.federation, k, v)
    return cfg


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


# ----------------------------------------------------------------------------- units
def test_fail_spec_parsing():
    assert task.parse_fail_spec("1@2, 0@*") == {(1, 2), (0, None)}
    assert task.should_fail("1@2", 1, 2) and not task.should_fail("1@2", 1, 3)
    assert task.should_fail("0@*", 0, 7) and not task.should_fail("0@*", 1, 7)
    assert task.parse_fail_spec("") == set()
    with pytest.raises(ValueError, match="AGENT@ROUND"):
        task.parse_fail_spec("one@two")


def test_state_files_rotate_and_pick_latest_before_round(tmp_path):
    cfg = tiny_cfg()
    agent = task.new_agent(cfg, 1, "standard")
    for r in (1, 2, 3):
        task.save_state_file(agent, tmp_path, 0, r)
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["agent_0_r0002.pt", "agent_0_r0003.pt"]
    assert task.latest_state(tmp_path, 0, 4)[1] == 3
    assert task.latest_state(tmp_path, 0, 3)[1] == 2  # a resumed round 3 restarts from round 2's state
    assert task.latest_state(tmp_path, 1, 4) is None


def test_context_state_bytes_roundtrip():
    cfg = tiny_cfg()
    agent = task.new_agent(cfg, 3, "early")
    back = task.agent_from_bytes(task.agent_to_bytes(agent))
    for k, v in agent.get_weights().items():
        np.testing.assert_array_equal(v, back.get_weights()[k])


def test_checkpoint_contract(tmp_path):
    cfg = tiny_cfg()
    (tmp_path / "config.yaml").write_text(cfg.to_yaml())
    w = task.new_agent(cfg, 5).get_weights()
    save_weights(tmp_path / "checkpoints" / "global_latest.npz", w)
    save_weights(tmp_path / "checkpoints" / "agent_2_latest.npz", {k: v + 1 for k, v in w.items()})
    got = load_weights(tmp_path, "global")
    assert set(got) == set(w) and all(np.array_equal(got[k], w[k]) for k in w)
    assert np.array_equal(load_weights(tmp_path, 2)["actor.mu.bias"], w["actor.mu.bias"] + 1)
    pol = load_policy(tmp_path, "global")
    assert all(np.array_equal(pol.get_weights()[k], w[k]) for k in w)
    with pytest.raises(FileNotFoundError):
        load_weights(tmp_path, 7)


# ----------------------------------------------------------------------------- the ClientApp directly
def _train_message(cfg: Config, weights: dict[str, np.ndarray], server_round: int, state_dir: Path):
    import time

    from flwr.app import ConfigRecord, Message, Metadata, RecordDict

    conf = ConfigRecord({"cfg-yaml": cfg.to_yaml(), "round": server_round, "state-dir": str(state_dir),
                         "state-store": "file", "fail-agent": ""})
    content = RecordDict({"arrays": task.weights_to_arrayrecord(weights), "config": conf})
    meta = Metadata(run_id=1, message_id=f"m{server_round}", src_node_id=1, dst_node_id=101,
                    reply_to_message_id="", group_id="1", created_at=time.time(), ttl=3600.0,
                    message_type="train")
    return Message(content=content, metadata=meta)


def _context(index: int):
    from flwr.app import Context, RecordDict

    return Context(run_id=1, node_id=100 + index, node_config={"agent-index": index}, state=RecordDict(),
                   run_config={})


def test_privacy_reply_holds_only_model_arrays_and_allowed_scalars(tmp_path):
    """docs/model.md §6: what a client sends is the weights and the allowed scalar metrics — nothing else."""
    from flwr.app import ArrayRecord, MetricRecord

    from fedcharge.federation.client_app import train

    cfg = tiny_cfg()
    glob = task.new_agent(cfg, 0).get_weights()
    for r in (1, 2, 3):  # after round 3 the buffer holds transitions: they must not leak
        reply = train(_train_message(cfg, glob, r, tmp_path), _context(1))
    content = reply.content
    assert set(content.keys()) == {"arrays", "metrics"}
    assert not content.config_records
    arrays = content["arrays"]
    assert isinstance(arrays, ArrayRecord)
    assert set(arrays.keys()) == set(glob), "exactly the exchanged weights: actor + both critics"
    assert all(k.startswith(WEIGHT_PREFIXES) for k in arrays.keys())
    for k, a in arrays.items():
        assert a.numpy().shape == glob[k].shape
    metrics = content["metrics"]
    assert isinstance(metrics, MetricRecord)
    assert set(metrics.keys()) <= set(task.ALLOWED_METRICS)
    assert all(isinstance(v, (int, float)) for v in metrics.values()), "scalars only: no traces or lists"
    n_params = sum(int(np.prod(v.shape)) for v in glob.values())
    assert sum(a.numpy().size for a in arrays.values()) == n_params
    # and the agent did learn locally (its buffer stayed on the node, in its state file)
    st = task.latest_state(tmp_path, 1, 99)
    assert st is not None and st[1] == 3


def test_local_mode_ignores_global_weights_federated_loads_them(tmp_path):
    from fedcharge.federation.client_app import train

    cfg = tiny_cfg(mode="local")
    zeros = {k: np.zeros_like(v) for k, v in task.new_agent(cfg, 0).get_weights().items()}
    reply = train(_train_message(cfg, zeros, 1, tmp_path / "local"), _context(0))
    up = task.arrayrecord_to_weights(reply.content["arrays"])
    own = task.new_agent(cfg, task.agent_seed(cfg, 0), "standard").get_weights()
    # local: starts from its own initialisation, never from the (zero) global model
    assert any(np.abs(up[k]).sum() > 0 for k in up)
    assert np.allclose(up["actor.log_std.bias"], own["actor.log_std.bias"], atol=1.0)
    cfg_f = tiny_cfg(mode="federated", episodes_per_round=1)
    cfg_f.sac.learning_starts = 10_000  # no update: the upload equals what was loaded
    reply = train(_train_message(cfg_f, zeros, 1, tmp_path / "fed"), _context(0))
    up = task.arrayrecord_to_weights(reply.content["arrays"])
    assert all(np.array_equal(up[k], zeros[k]) for k in up)


# ----------------------------------------------------------------------------- end to end (simulation)
@pytest.mark.slow
def test_federated_run_with_a_failing_client_then_resume(tmp_path, monkeypatch):
    from fedcharge.federation.runtime import train

    out = tmp_path / "run"
    cfg = tiny_cfg(num_rounds=2)
    info = train(cfg, out, progress=False, fail_spec="1@2")
    assert info["status"] == "completed" and info["rounds_completed"] == 2
    assert info["failures_count"] == 1 and info["failures"][0]["round"] == 2
    assert info["failures"][0]["agent"] == 1 and "injected failure" in info["failures"][0]["reason"]
    rows = _rows(out / "metrics.csv")
    assert [(r["round"], r["agent"], r["status"]) for r in rows] == [
        ("1", "0", "ok"), ("1", "1", "ok"), ("1", "2", "ok"), ("2", "0", "ok"), ("2", "1", "failed"), ("2", "2", "ok")]
    assert {r["user_type"] for r in rows} == {"standard", "early", "overtime"}
    for col in ("reward", "reward_price", "reward_anxiety", "reward_departure", "steps", "critic_loss",
                "actor_loss", "alpha"):
        assert all(np.isfinite(float(r[col])) for r in rows if r["status"] == "ok"), col
    ok = [r for r in rows if r["status"] == "ok"]
    for r in ok:  # the reward is the sum of its parts
        parts = float(r["reward_price"]) + float(r["reward_anxiety"]) + float(r["reward_departure"])
        assert float(r["reward"]) == pytest.approx(parts, abs=1e-6)
    ev = _rows(out / "eval_metrics.csv")
    assert {(e["round"], e["user_type"]) for e in ev} == {(str(r), t) for r in (1, 2)
                                                         for t in ("standard", "early", "overtime")}
    ck = out / "checkpoints"
    for name in ("global_round_0000.npz", "global_round_0001.npz", "global_round_0002.npz", "global_latest.npz",
                 "agent_0_latest.npz", "agent_1_latest.npz", "agent_2_latest.npz"):
        assert (ck / name).is_file(), name
    # round 2's global model is the equal-weight mean of the two agents that completed it
    g2 = load_weights(out, "global", round=2)
    a0, a2 = load_weights(out, 0), load_weights(out, 2)
    for k in g2:
        np.testing.assert_allclose(g2[k], (a0[k] + a2[k]) / 2, rtol=1e-5, atol=1e-6)
    assert list((out / "tb").glob("events.out.tfevents.*"))
    assert (out / "config.yaml").read_text().startswith("battery:")
    run = json.loads((out / "run.json").read_text())
    assert run["mode"] == "federated" and run["agents"] == ["standard", "early", "overtime"]

    # --resume: continue to 3 rounds from the last completed one
    cfg3 = tiny_cfg(num_rounds=3)
    info = train(cfg3, out, progress=False, resume=True)
    assert info["rounds_completed"] == 3 and info["failures_count"] == 1
    rows = _rows(out / "metrics.csv")
    assert [(r["round"], r["agent"]) for r in rows if r["round"] == "3"] == [("3", "0"), ("3", "1"), ("3", "2")]
    assert len(rows) == 9
    assert (ck / "global_round_0003.npz").is_file()
    assert task.latest_state(out / "state", 1, 99)[1] == 3


@pytest.mark.slow
def test_all_clients_failing_stops_with_a_clear_error(tmp_path):
    """Centralised mode (one agent on pooled data): its only client fails in round 2."""
    from fedcharge.federation.runtime import train

    out = tmp_path / "central"
    cfg = tiny_cfg(mode="centralized", num_rounds=3, eval_every=0)
    with pytest.raises(task.FederationError, match="round 2: all 1 clients failed"):
        train(cfg, out, progress=False, fail_spec="0@2")
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "failed" and run["rounds_completed"] == 1 and run["agents"] == ["pooled"]
    assert (out / "checkpoints" / "global_round_0001.npz").is_file()
    assert not (out / "checkpoints" / "global_round_0002.npz").exists()
    rows = _rows(out / "metrics.csv")
    assert rows[0]["user_type"] == "pooled"
    # the pooled agent played all three agents' share of episodes
    assert float(rows[0]["steps"]) > 0

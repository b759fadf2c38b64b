"""Federation on Flower: ClientApp/ServerApp glue, modes, faults, privacy, run dir.

Flower runs here use the embedded simulation runtime with tiny budgets (2–3 rounds, batch 8).
Client failures are real exceptions in a ClientApp (:mod:`faults`, a Flower mod around the
production train function).
"""

from __future__ import annotations

import csv
import io
import json
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from faults import failing_client_app
from fedcharge import metrics as M
from fedcharge.agent_setup import RunResources, agent_seed
from fedcharge.config import Config
from fedcharge.federation import run_settings
from fedcharge.federation.arrays import arrayrecord_to_weights, weights_to_arrayrecord
from fedcharge.learner import ConfigMismatchError, SACAgent
from fedcharge.rundir import AgentStates, RunDir
from helpers import tiny_cfg

WEIGHT_PREFIXES = ("actor.", "critic1.", "critic2.")


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


# ----------------------------------------------------------------------------- units
def test_state_files_rotate_and_pick_latest_before_round(tmp_path):
    cfg = tiny_cfg()
    agent = RunResources(cfg).new_agent(1, 0)
    states = AgentStates(tmp_path)
    for r in (1, 2, 3, 4):
        states.save(agent, 0, r)
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["agent_0_r0002.npz", "agent_0_r0003.npz", "agent_0_r0004.npz"]
    assert states.latest(0, 5)[1] == 4
    assert states.latest(0, 3)[1] == 2  # run.json one round behind: a resumed round 3 restarts from round 2's
    assert states.latest(1, 4) is None


def test_context_state_bytes_roundtrip():
    cfg = tiny_cfg()
    agent = RunResources(cfg).new_agent(3, 1)
    buf = io.BytesIO()
    agent.save(buf)
    back = SACAgent.load(io.BytesIO(buf.getvalue()), config=cfg.sac)
    assert back.cfg is cfg.sac
    for k, v in agent.get_weights().items():
        np.testing.assert_array_equal(v, back.get_weights()[k])


def test_arrayrecord_to_weights_equals_flowers_own_decoding():
    """The weights read from an ArrayRecord equal Array.numpy() exactly, as writable copies, for C- and
    Fortran-ordered, 0-d, empty, float64 and big-endian arrays (the last three through Flower's path)."""
    from flwr.app import Array, ArrayRecord

    rng = np.random.default_rng(3)
    arrays = {
        "w": rng.normal(size=(128, 29)).astype(np.float32),
        "fortran": np.asfortranarray(rng.normal(size=(4, 3)).astype(np.float32)),
        "scalar": np.array(2.5, dtype=np.float32),
        "empty": np.zeros((0, 3), dtype=np.float32),
        "f8": rng.normal(size=7),
        "big_endian": rng.normal(size=5).astype(">f4"),
    }
    record = ArrayRecord({k: Array(v) for k, v in arrays.items()})
    out = arrayrecord_to_weights(record)
    assert list(out) == list(arrays)
    for k, v in arrays.items():
        want = record[k].numpy()
        assert out[k].dtype == want.dtype and out[k].shape == want.shape, k
        np.testing.assert_array_equal(out[k], want, err_msg=k)
        np.testing.assert_array_equal(out[k], v, err_msg=k)
        assert out[k].flags.writeable, k
    out["w"][0, 0] += 1.0  # a copy: the record is untouched
    assert record["w"].numpy()[0, 0] == arrays["w"][0, 0]


def test_checkpoint_contract(tmp_path):
    cfg = tiny_cfg()
    run = RunDir(tmp_path)
    agent = RunResources(cfg).new_agent(5)
    w = agent.get_weights()
    run.save_global(0, w, agent.dims())
    run.save_agent(2, {k: v + 1 for k, v in w.items()})
    got = run.load_weights("global")
    assert set(got) == set(w) and all(np.array_equal(got[k], w[k]) for k in w)
    assert all(np.array_equal(run.load_weights("global", round=0)[k], w[k]) for k in w)
    assert np.array_equal(run.load_weights(2)["actor.mu.bias"], w["actor.mu.bias"] + 1)
    pol = run.load_policy("global")
    assert all(np.array_equal(pol.get_weights()[k], w[k]) for k in w)
    assert np.array_equal(run.load_policy(2).get_weights()["actor.mu.bias"], w["actor.mu.bias"] + 1)
    with pytest.raises(FileNotFoundError):
        run.load_weights(7)


def test_config_text_is_parsed_once_per_process():
    from fedcharge.agent_setup import ConfigTextCache

    cache = ConfigTextCache()
    cfg = tiny_cfg()
    text = cfg.to_yaml()
    first = cache.get(text)
    assert first.cfg == cfg and cache.get(str(text)) is first  # the same text: the same parsed config and envs
    assert first.env("standard") is first.env("standard")
    other = cache.get(tiny_cfg(num_rounds=5).to_yaml())
    assert other is not first and other.cfg.federation.num_rounds == 5


# ----------------------------------------------------------------------------- the ClientApp directly
def _train_message(cfg: Config, weights: dict[str, np.ndarray], server_round: int, state_dir: Path,
                   store: str = "file"):
    import time

    from flwr.app import ConfigRecord, Message, Metadata, RecordDict

    conf = ConfigRecord({"cfg-yaml": cfg.to_yaml(), "round": server_round, "state-dir": str(state_dir),
                         "state-store": store})
    content = RecordDict({"arrays": weights_to_arrayrecord(weights), "config": conf})
    meta = Metadata(run_id=1, message_id=f"m{server_round}", src_node_id=1, dst_node_id=101,
                    reply_to_message_id="", group_id="1", created_at=time.time(), ttl=3600.0,
                    message_type="train")
    return Message(content=content, metadata=meta)


def _context(index: int):
    from flwr.app import Context, RecordDict

    return Context(run_id=1, node_id=100 + index, node_config={"agent-index": index}, state=RecordDict(),
                   run_config={})


#: what a reply holds by default: no steps, session length, departure shortfall or timings
DEFAULT_REPLY = {"reward", "reward_price", "reward_degradation", "critic_loss", "actor_loss", "alpha", "weight",
                 "agent-index", "round"}


@pytest.mark.parametrize("share, want", [
    ([], DEFAULT_REPLY),
    (["steps", "reward_departure", "reward_anxiety"], DEFAULT_REPLY | {"steps", "reward_departure", "reward_anxiety"}),
    (["num-examples"], DEFAULT_REPLY | {"num-examples"}),
    (list(M.OPT_IN_METRICS), set(M.ALLOWED_METRICS)),
])
def test_privacy_reply_holds_only_model_arrays_and_allowed_scalars(tmp_path, share, want):
    """docs/model.md §6: what a client sends is the weights and the scalar metrics the run shares —
    nothing else: by default no trip attribute (steps, num-examples, the departure shortfall, the
    anxiety part that would give it, the timings)."""
    from flwr.app import ArrayRecord, MetricRecord

    from fedcharge.federation.client_app import train

    cfg = tiny_cfg(share_metrics=share)
    glob = RunResources(cfg).new_agent(0).get_weights()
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
    assert set(metrics.keys()) == want
    assert set(metrics.keys()) == set(M.shared_keys(share)) <= set(M.ALLOWED_METRICS)
    assert all(isinstance(v, (int, float)) for v in metrics.values()), "scalars only: no traces or lists"
    n_params = sum(int(np.prod(v.shape)) for v in glob.values())
    assert sum(a.numpy().size for a in arrays.values()) == n_params
    # and the agent did learn locally (its buffer stayed on the node, in its state file)
    st = AgentStates(tmp_path).latest(1, 99)
    assert st is not None and st[1] == 3


def test_context_state_store_keeps_the_agent_between_rounds(tmp_path):
    from fedcharge.federation.client_app import train

    cfg = tiny_cfg()
    glob = RunResources(cfg).new_agent(0).get_weights()
    ctx = _context(2)
    sizes = []
    for r in (1, 2):
        train(_train_message(cfg, glob, r, tmp_path, store="context"), ctx)
        rec = ctx.state.config_records["fedcharge-agent"]
        assert int(rec["round"]) == r
        sizes.append(len(SACAgent.load(io.BytesIO(rec["agent"]), config=cfg.sac).buffer))
    assert 0 < sizes[0] < sizes[1], "round 2 continued round 1's agent (its buffer)"
    assert not list(tmp_path.iterdir()), "no state files with state-store=context"


def test_restoring_a_state_saved_with_another_sac_config_is_refused(tmp_path):
    from fedcharge.federation.client_app import train

    cfg = tiny_cfg()
    glob = RunResources(cfg).new_agent(0).get_weights()
    train(_train_message(cfg, glob, 1, tmp_path), _context(0))  # leaves agent_0_r0001.npz
    changed = tiny_cfg()
    changed.sac.lr_actor = 3e-4
    changed.sac.tau = 0.01
    with pytest.raises(ConfigMismatchError,
                       match=r"sac\.lr_actor: saved 0\.001, run 0\.0003; sac\.tau: saved 0\.005, run 0\.01\)"):
        train(_train_message(changed, glob, 2, tmp_path), _context(0))
    reply = train(_train_message(cfg, glob, 2, tmp_path), _context(0))  # the run's own config restores
    assert int(reply.content["metrics"][M.ROUND]) == 2


def test_local_mode_ignores_global_weights_federated_loads_them(tmp_path):
    from fedcharge.federation.client_app import train

    cfg = tiny_cfg(mode="local")
    zeros = {k: np.zeros_like(v) for k, v in RunResources(cfg).new_agent(0).get_weights().items()}
    reply = train(_train_message(cfg, zeros, 1, tmp_path / "local"), _context(0))
    up = arrayrecord_to_weights(reply.content["arrays"])
    own = RunResources(cfg).new_agent(agent_seed(cfg, 0), 0).get_weights()
    # local: starts from its own initialisation, never from the (zero) global model
    assert any(np.abs(up[k]).sum() > 0 for k in up)
    assert np.allclose(up["actor.log_std.bias"], own["actor.log_std.bias"], atol=1.0)
    cfg_f = tiny_cfg(mode="federated", episodes_per_round=1)
    cfg_f.sac.buffer_size = cfg_f.sac.learning_starts = 10_000  # no update: the upload equals what was loaded
    reply = train(_train_message(cfg_f, zeros, 1, tmp_path / "fed"), _context(0))
    up = arrayrecord_to_weights(reply.content["arrays"])
    assert all(np.array_equal(up[k], zeros[k]) for k in up)


# ----------------------------------------------------------------------------- end to end (simulation)
@pytest.mark.slow
def test_federated_run_with_a_failing_client_then_resume(tmp_path, monkeypatch):
    from fedcharge.launch.training import train

    out = tmp_path / "run"
    cfg = tiny_cfg(num_rounds=2, share_metrics=list(M.OPT_IN_METRICS))  # every column filled
    info = train(cfg, out, progress=False, client_app=failing_client_app([(1, 2)]))
    assert info["status"] == "completed" and info["rounds_completed"] == 2
    assert info["failures_count"] == 1 and info["failures"][0]["round"] == 2
    assert info["failures"][0]["agent"] == 1 and "injected failure" in info["failures"][0]["reason"]
    rows = _rows(out / "metrics.csv")
    assert tuple(rows[0]) == M.METRIC_COLUMNS
    assert [(r["round"], r["agent"], r["status"]) for r in rows] == [
        ("1", "0", "ok"), ("1", "1", "ok"), ("1", "2", "ok"), ("2", "0", "ok"), ("2", "1", "failed"), ("2", "2", "ok")]
    assert {r["user_type"] for r in rows} == {"standard", "early", "overtime"}
    for m in M.CLIENT_METRICS:
        assert all(np.isfinite(float(r[m.column])) for r in rows if r["status"] == "ok"), m.column
    assert all(r[m.column] == "" for r in rows if r["status"] == "failed" for m in M.CLIENT_METRICS)
    assert any(float(r[M.CRITIC_LOSS.column]) > 0 for r in rows if r["status"] == "ok"), "the agents did update"
    ok = [r for r in rows if r["status"] == "ok"]
    for r in ok:  # the reward is the sum of its parts
        parts = float(r["reward_price"]) + float(r["reward_anxiety"]) + float(r["reward_departure"])
        assert float(r["reward"]) == pytest.approx(parts, abs=1e-6)
    ev = _rows(out / "eval_metrics.csv")
    assert tuple(ev[0]) == M.EVAL_COLUMNS
    assert tuple(_rows(out / "rounds.csv")[0]) == M.ROUND_COLUMNS
    assert {(e["round"], e["user_type"]) for e in ev} == {(str(r), t) for r in (1, 2)
                                                         for t in ("standard", "early", "overtime")}
    ck = out / "checkpoints"
    for name in ("global_round_0000.npz", "global_round_0001.npz", "global_round_0002.npz", "global_latest.npz",
                 "agent_0_latest.npz", "agent_1_latest.npz", "agent_2_latest.npz"):
        assert (ck / name).is_file(), name
    # round 2's global model is the equal-weight mean of the two agents that completed it
    run_dir = RunDir(out)
    g2 = run_dir.load_weights("global", round=2)
    a0, a2 = run_dir.load_weights(0), run_dir.load_weights(2)
    for k in g2:
        np.testing.assert_allclose(g2[k], (a0[k] + a2[k]) / 2, rtol=1e-5, atol=1e-6)
    # TensorBoard: exactly the schema's tags
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    (events,) = (out / "tb").glob("events.out.tfevents.*")
    tags = set(EventAccumulator(str(events)).Reload().Tags()["scalars"])
    want = {M.agent_tag(i, t, m) for i, t in enumerate(("standard", "early", "overtime"))
            for m in M.CLIENT_METRICS if m.tag} | {M.global_mean_tag(m) for m in M.REWARDS}
    want |= {M.eval_tag("global", t) for t in ("standard", "early", "overtime")}
    assert tags == want | {"eval/mean_reward", "time/round_s", "faults/failed_clients"}
    assert (out / "config.yaml").read_text().startswith("battery:")
    run = json.loads((out / "run.json").read_text())
    assert run["mode"] == "federated" and run["agents"] == ["standard", "early", "overtime"]

    # --resume: continue to 3 rounds from the last completed one
    cfg3 = tiny_cfg(num_rounds=3, share_metrics=list(M.OPT_IN_METRICS))
    info = train(cfg3, out, progress=False, resume=True)
    assert info["rounds_completed"] == 3 and info["failures_count"] == 1
    rows = _rows(out / "metrics.csv")
    assert [(r["round"], r["agent"]) for r in rows if r["round"] == "3"] == [("3", "0"), ("3", "1"), ("3", "2")]
    assert len(rows) == 9
    assert (ck / "global_round_0003.npz").is_file()
    assert AgentStates(out / "state").latest(1, 99)[1] == 3


@pytest.mark.slow
def test_a_seeded_federated_run_is_bit_reproducible(tmp_path):
    """Two runs of the same config give the same global models bit for bit, whatever order the
    clients' replies arrive in (the server averages them in agent order); so does a run stopped after
    its first round and resumed."""
    from fedcharge.launch.training import train

    cfg = tiny_cfg(num_rounds=2)
    for name in ("a", "b"):
        train(cfg, tmp_path / name, progress=False)
    rows = _rows(tmp_path / "a" / "metrics.csv")
    assert any(float(r[M.CRITIC_LOSS.column]) > 0 for r in rows), "the agents did update"
    # the default shares no trip attribute: those cells stay empty, the shared ones are filled
    private = [m.column for m in M.CLIENT_METRICS if m.key in M.OPT_IN_METRICS]
    assert private == ["reward_anxiety", "reward_departure", "steps", "train_time", "state_time"]
    assert all(r[c] == "" for r in rows for c in private)
    assert all(np.isfinite(float(r[m.column])) for r in rows for m in M.CLIENT_METRICS if m.column not in private)
    assert all(r["train_time_max"] == r["state_time_mean"] == "" for r in _rows(tmp_path / "a" / "rounds.csv"))
    from fedcharge.plots.training import plot_training_curves

    assert plot_training_curves(tmp_path / "a").is_file()  # the figure copes with the absent anxiety part
    # a run stopped after round 1 and resumed continues exactly as the uninterrupted one: the agents' whole
    # states (networks, Adam, PRNG keys, replay buffer) come back from their files
    train(tiny_cfg(num_rounds=1), tmp_path / "c", progress=False)
    train(cfg, tmp_path / "c", progress=False, resume=True)
    for r in (1, 2):
        ga = RunDir(tmp_path / "a").load_weights("global", round=r)
        for other in ("b", "c"):
            gb = RunDir(tmp_path / other).load_weights("global", round=r)
            assert ga.keys() == gb.keys()
            for k in ga:
                np.testing.assert_array_equal(ga[k], gb[k], err_msg=f"run {other}, round {r} {k}")


@pytest.mark.slow
def test_all_clients_failing_stops_with_a_clear_error(tmp_path):
    """Centralised mode (one agent on pooled data): its only client fails in round 2."""
    from fedcharge.launch.training import train

    out = tmp_path / "central"
    cfg = tiny_cfg(mode="centralized", num_rounds=3, eval_every=0, share_metrics=["steps"])
    with pytest.raises(run_settings.FederationError, match="round 2: all 1 clients failed"):
        train(cfg, out, progress=False, client_app=failing_client_app([(0, 2)]))
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "failed" and run["rounds_completed"] == 1 and run["agents"] == ["pooled"]
    assert (out / "checkpoints" / "global_round_0001.npz").is_file()
    assert not (out / "checkpoints" / "global_round_0002.npz").exists()
    rows = _rows(out / "metrics.csv")
    assert rows[0]["user_type"] == "pooled"
    # the pooled agent played all three agents' share of episodes
    assert float(rows[0]["steps"]) > 0


# ----------------------------------------------------------------------------- an unreadable agent state
def test_a_corrupt_state_file_is_an_error_reply_naming_the_agent_and_the_file(tmp_path):
    """The production ClientApp: a truncated state file is an error reply (``agent-index=1: ...`` and the
    file's path), not a fresh agent; the server records it for agent 1 even with no earlier reply."""
    from fedcharge.federation.client_app import app, train
    from fedcharge.federation.node_store import agent_of_reason

    cfg = tiny_cfg()
    glob = RunResources(cfg).new_agent(0).get_weights()
    train(_train_message(cfg, glob, 1, tmp_path), _context(1))
    path = tmp_path / "agent_1_r0001.npz"
    path.write_bytes(path.read_bytes()[:100])  # truncated
    reply = app(_train_message(cfg, glob, 2, tmp_path), _context(1))
    assert reply.has_error()
    reason = reply.error.reason
    assert reason.startswith("agent-index=1: StateFileError: agent 1: cannot restore its state file")
    assert str(path) in reason
    assert agent_of_reason(reason) == 1
    assert not (tmp_path / "agent_1_r0002.npz").exists(), "no fresh agent was trained over the corrupt state"


def test_failures_are_recorded_for_their_agent_and_the_status_says_so(tmp_path):
    """A failure names its agent from the reply (never seen before), from the node's earlier reply, or
    as an agent whose node was not asked; run.json's status says the run completed with failures."""
    from fedcharge.rundir.recorder import ClientFailure, ClientResult, RunRecorder

    cfg = tiny_cfg(num_rounds=3)
    rec = RunRecorder(RunDir(tmp_path), cfg, resume=False, warn=lambda s: None)
    w = RunResources(cfg).new_agent(0).get_weights()
    ok = lambda node, i, r: ClientResult(node, {m.key: 1.0 for m in M.CLIENT_METRICS} | {M.AGENT_INDEX: i}, w)  # noqa: E731
    rec.record_round(1, [ok(10, 0, 1), ok(11, 1, 1)], [ClientFailure(12, "agent-index=2: boom", 2)], 1.0)
    rec.record_round(2, [ok(10, 0, 2)], [ClientFailure(11, "no reply within federation.round_timeout_s = 8 s")], 1.0)
    rec.record_round(3, [ok(10, 0, 3)], [], 1.0)  # nodes 11 and 12 no longer asked
    rec.close("completed")
    info = RunDir(tmp_path).read_info()
    got = [(f["round"], f["agent"]) for f in info["failures"]]
    assert got == [(1, 2), (2, 1), (2, 2), (3, 1), (3, 2)], info["failures"]
    assert info["status"] == "completed"
    assert info["status_detail"] == ("completed with failures: 5 failed client replies: agent 1 in 2 round(s) (2-3), "
                                     "agent 2 in 3 round(s) (1-3)")
    rows = _rows(RunDir(tmp_path).metrics)
    assert [(r["round"], r["agent"], r["status"]) for r in rows if r["status"] == "failed"] == [
        ("1", "2", "failed"), ("2", "1", "failed"), ("2", "2", "failed"), ("3", "1", "failed"), ("3", "2", "failed")]


@pytest.mark.slow
def test_resuming_over_a_corrupt_state_file_falls_back_to_the_intact_round(tmp_path, caplog, tiny_run):
    """Simulation runtime: agent 1's newest state file is corrupted between a run and its resume.
    ``--resume`` says it cannot resume from that round and continues after the newest round whose
    files are intact (the documented fallback); the rounds after it are re-done once, nothing is lost
    or duplicated, and no agent is silently started afresh."""
    from fedcharge.launch.training import train

    out = tmp_path / "run"
    shutil.copytree(tiny_run, out)  # train(tiny_cfg(num_rounds=2, eval_every=0), out)
    bad = AgentStates(out / "state").latest(1, 99)[0]
    assert bad.name == "agent_1_r0002.npz"
    bad.write_bytes(b"not an agent state")
    with caplog.at_level("WARNING"):
        info = train(tiny_cfg(num_rounds=3, eval_every=0), out, progress=False, resume=True)
    said = " ".join(r.getMessage() for r in caplog.records)
    assert "round 2 cannot be resumed from" in said and str(bad) in said
    assert "continuing after round 1 from" in said and "agent_1_r0001.npz" in said
    assert info["status"] == "completed" and info["rounds_completed"] == 3 and info["failures_count"] == 0
    rows = [(r["round"], r["agent"], r["status"]) for r in _rows(out / "metrics.csv")]
    assert rows == [(str(r), str(a), "ok") for r in (1, 2, 3) for a in (0, 1, 2)]
    assert [int(r["round"]) for r in _rows(out / "rounds.csv")] == [1, 2, 3]


def test_a_round_waits_for_its_nodes_at_most_the_round_timeout():
    """Flower's FedAvg waits for ``min_available_nodes`` forever; the server gives up after
    ``federation.round_timeout_s`` with an error that says what to do (a dead SuperNode ends the run
    clearly and resumably instead of hanging it), and goes on as soon as the nodes are there."""
    from fedcharge.federation.strategy import wait_for_nodes

    class Grid:  # the one Grid call the wait makes: the connected node ids
        def __init__(self, counts):
            self.counts = list(counts)

        def get_node_ids(self):
            return list(range(self.counts.pop(0) if len(self.counts) > 1 else self.counts[0]))

    t0 = time.monotonic()
    with pytest.raises(run_settings.FederationError) as exc:
        wait_for_nodes(Grid([2]), needed=3, timeout_s=0.3, server_round=4, poll_s=0.05)
    assert 0.3 <= time.monotonic() - t0 < 5
    msg = str(exc.value)
    assert msg.startswith("round 4: only 2 of the 3 nodes needed are connected after 0.3 s")
    assert "--resume" in msg and "federation.min_available_nodes" in msg
    grid = Grid([1, 2, 3])  # a node reconnects: the round starts
    wait_for_nodes(grid, needed=3, timeout_s=5, server_round=5, poll_s=0.01)
    assert grid.counts == [3]


# ----------------------------------------------------------------------------- Flower's polling intervals
def test_flower_internals_are_what_the_polling_adjustment_expects():
    """launch/patches.py shortens two polling intervals of Flower's simulation runtime; a Flower
    whose internals changed shape fails here (and the runtime then leaves the intervals alone)."""
    from fedcharge.launch.patches import check_flower_internals

    check_flower_internals()


def test_the_simulation_extractor_polls_every_few_ms_inside_fast_message_polling():
    """Flower's own add_messages_to_queue, run as run_api runs it (by its module-level name): inside
    the context it picks up a new request within milliseconds, not Flower's 0.1 s; outside it is
    Flower's function again."""
    import queue
    import threading

    from flwr.server.superlink.fleet.vce import vce_api

    from fedcharge.launch.patches import POLL_S, fast_message_polling

    orig = vce_api.add_messages_to_queue

    class State:  # the one LinkState call the extractor makes
        def __init__(self):
            self.pending: list[str] = []
            self.polls = 0

        def get_message_ins(self, node_id, limit):
            self.polls += 1
            out, self.pending[:] = self.pending[:limit], self.pending[limit:]
            return out

    with fast_message_polling() as active:
        assert active and vce_api.add_messages_to_queue is not orig
        state, q, stop = State(), queue.Queue(), threading.Event()
        th = threading.Thread(target=vce_api.add_messages_to_queue, args=(state, q, {7: 0}, stop))
        th.start()
        time.sleep(0.05)
        t0 = time.perf_counter()
        state.pending.append("msg")
        assert q.get(timeout=2) == "msg"
        latency = time.perf_counter() - t0
        stop.set()
        th.join(timeout=2)
    assert not th.is_alive(), "the stop event still ends Flower's loop"
    assert latency < 0.05 and state.polls >= 5, (latency, state.polls)
    assert vce_api.add_messages_to_queue is orig
    assert POLL_S <= 0.01


def test_a_fleets_extractor_polls_less_often_the_more_nodes_it_scans():
    """Each of Flower's polls looks at every node: 5 ms for a few nodes, longer in proportion for a
    fleet (a scan budget per node), never longer than Flower's own 0.1 s; measured on Flower's own
    extractor with 3,000 nodes inside fast_message_polling."""
    import queue
    import threading

    from flwr.server.superlink.fleet.vce import vce_api

    from fedcharge.launch.patches import POLL_S, extractor_interval, fast_message_polling

    assert extractor_interval(3) == extractor_interval(100) == POLL_S
    assert extractor_interval(300) == pytest.approx(0.015) and extractor_interval(3000) == 0.1

    class State:
        def __init__(self):
            self.polls = 0

        def get_message_ins(self, node_id, limit):
            self.polls += 1
            return []

    with fast_message_polling():
        for n, most in ((3, 3 * (0.5 / POLL_S + 2)), (3000, 3000 * (0.5 / 0.1 + 2))):
            state, stop = State(), threading.Event()
            th = threading.Thread(target=vce_api.add_messages_to_queue,
                                  args=(state, queue.Queue(), dict.fromkeys(range(n), 0), stop))
            th.start()
            time.sleep(0.5)
            stop.set()
            th.join(timeout=2)
            assert state.polls <= most, (n, state.polls)  # node looks in 0.5 s: at most this many scans
            assert state.polls >= n  # and it did look


def test_tune_grid_shortens_the_in_memory_grids_pull_interval_only():
    from flwr.superlink.grid import InMemoryGrid

    from fedcharge.launch.patches import POLL_S, tune_grid

    class Factory:
        def state(self):
            return object()

    grid = InMemoryGrid(state_factory=Factory())
    assert grid.pull_interval == 0.1  # Flower's default
    assert tune_grid(grid) and grid.pull_interval == POLL_S
    other = type("GrpcLike", (), {"pull_interval": 3.0})()
    assert not tune_grid(other) and other.pull_interval == 3.0


# ----------------------------------------------------------------------------- the agent kept in memory
def test_the_next_round_in_the_same_process_continues_the_agent_in_memory(tmp_path, monkeypatch):
    """A process that trained agent 1 in round 2 continues that very agent in round 3 without reading
    its state file back; the file is written all the same (--resume), and the result is the one a
    process restoring from the file gets."""
    from fedcharge.federation import node_store
    from fedcharge.federation.client_app import train

    cfg = tiny_cfg()
    glob = RunResources(cfg).new_agent(0).get_weights()
    node_store.memory.clear()
    train(_train_message(cfg, glob, 1, tmp_path / "a"), _context(1))
    train(_train_message(cfg, glob, 1, tmp_path / "b"), _context(1))
    loads: list[object] = []
    real_load = SACAgent.load.__func__
    monkeypatch.setattr(SACAgent, "load", classmethod(lambda cls, src, config=None: (loads.append(src),
                                                                                       real_load(cls, src, config))[1]))
    reply_a = train(_train_message(cfg, glob, 2, tmp_path / "a"), _context(1))  # both agents are kept
    reply_a3 = train(_train_message(cfg, glob, 3, tmp_path / "a"), _context(1))
    assert loads == [], "rounds 2 and 3 continued the agent kept in memory"
    train(_train_message(tiny_cfg(num_rounds=9), glob, 4, tmp_path / "a"), _context(1))
    assert loads == [tmp_path / "a" / "agent_1_r0003.npz"], "another run config: from the file"
    assert (tmp_path / "a" / "agent_1_r0003.npz").is_file()
    node_store.memory.clear()  # another process: restores round 2 from its file
    reply_b2 = train(_train_message(cfg, glob, 2, tmp_path / "b"), _context(1))
    reply_b3 = train(_train_message(cfg, glob, 3, tmp_path / "b"), _context(1))
    for ra, rb in ((reply_a, reply_b2), (reply_a3, reply_b3)):
        wa, wb = (arrayrecord_to_weights(r.content["arrays"]) for r in (ra, rb))
        assert all(np.array_equal(wa[k], wb[k]) for k in wa), "memory and file give the same agent"


def test_the_agent_in_memory_is_not_used_when_its_file_changed_or_a_round_was_skipped(tmp_path, caplog):
    """Kept only for round server_round - 1 of the same run config, and only while its state file is the
    one it wrote: a file rewritten (here: truncated) since is read (and skipped for the intact older
    one, as without the memory)."""
    from fedcharge.federation import node_store
    from fedcharge.federation.client_app import app, train

    cfg = tiny_cfg()
    glob = RunResources(cfg).new_agent(0).get_weights()
    node_store.memory.clear()
    train(_train_message(cfg, glob, 1, tmp_path), _context(1))
    key = (str(tmp_path.resolve()), 1)
    assert [k[:2] for k in node_store.memory._kept] == [key]
    store = node_store.NodeStore(_context(1), _train_message(cfg, glob, 3, tmp_path).content["config"])
    assert node_store.memory.take(store._key(1), 3, tmp_path / "agent_1_r0002.npz") is None  # round 2 skipped
    assert not node_store.memory._kept, "taken or not, it leaves the memory"
    train(_train_message(cfg, glob, 2, tmp_path), _context(1))
    path = tmp_path / "agent_1_r0002.npz"
    path.write_bytes(path.read_bytes()[:100])
    reply = app(_train_message(cfg, glob, 3, tmp_path), _context(1))
    assert not reply.has_error()
    assert f"agent 1: state {path} is corrupt or truncated; trying an older one" in caplog.text

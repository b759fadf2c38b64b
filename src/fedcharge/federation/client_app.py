"""Flower ClientApp: one EV agent (paper Algorithm 1, the local part).

Each round the node: restores its agent (replay buffer, optimisers, targets, alpha — node-local
state of the previous round), loads the global actor + critics (not in ``local`` mode), plays
its episode(s) in its own environment and updates (:func:`fedcharge.learner.train_round`), saves
its state, and replies with exactly one ArrayRecord (the flat weights) and one MetricRecord
(:data:`~fedcharge.federation.task.ALLOWED_METRICS`).

Which agent a node is: ``node_config["agent-index"]`` (deployment: ``flower-supernode
--node-config 'agent-index=1'``), else the simulation's ``partition-id``. Where its state lives:
``node_config["state-dir"]``, else the ``state-dir`` the server sends (simulation, one machine).
"""

from __future__ import annotations

import os
import time
from pathlib import Path

from flwr.app import ConfigRecord, Context, Message, MetricRecord, RecordDict
from flwr.clientapp import ClientApp

from fedcharge.federation.task import (
    FAIL_ENV,
    InjectedFailure,
    agent_from_bytes,
    agent_seed,
    agent_to_bytes,
    agent_user_type,
    arrayrecord_to_weights,
    cfg_from_text,
    episodes_per_round,
    get_env,
    latest_state,
    new_agent,
    round_rng,
    save_state_file,
    should_fail,
    weights_to_arrayrecord,
)

app = ClientApp()

_STATE_KEY = "fedcharge-agent"


def agent_index(context: Context) -> int:
    nc = context.node_config
    if "agent-index" in nc:
        return int(nc["agent-index"])
    if "partition-id" in nc:
        return int(nc["partition-id"])
    raise ValueError("node_config has neither 'agent-index' nor 'partition-id': start the SuperNode with "
                     "--node-config 'agent-index=<i>'")


def _restore(context: Context, cfg, index: int, server_round: int, store: str, state_dir: Path | None):
    """(agent, fresh?) — the agent as it was after its last completed round, or a new one."""
    if store == "context":
        rec = context.state.config_records.get(_STATE_KEY)
        if rec is not None and int(rec["round"]) < server_round:
            return agent_from_bytes(bytes(rec["agent"])), False
    elif state_dir is not None:
        found = latest_state(state_dir, index, server_round)
        if found is not None:
            from fedcharge.learner import SACAgent

            return SACAgent.load(found[0]), False
    return new_agent(cfg, agent_seed(cfg, index), agent_user_type(cfg, index)), True


def _persist(agent, context: Context, index: int, server_round: int, store: str, state_dir: Path | None) -> None:
    if store == "context":
        context.state.config_records[_STATE_KEY] = ConfigRecord({"agent": agent_to_bytes(agent), "round": server_round})
    elif state_dir is not None:
        save_state_file(agent, state_dir, index, server_round)


@app.train()
def train(msg: Message, context: Context) -> Message:
    from fedcharge.learner import set_num_threads, train_round

    conf = msg.content["config"]
    cfg = cfg_from_text(str(conf["cfg-yaml"]))
    set_num_threads(cfg.sac.num_threads)  # small networks, several agents per machine
    server_round = int(conf["round"])
    index = 0 if cfg.federation.mode == "centralized" else agent_index(context)
    user_type = agent_user_type(cfg, index)

    fail_spec = ",".join(s for s in (str(conf.get("fail-agent", "")), os.environ.get(FAIL_ENV, "")) if s)
    if should_fail(fail_spec, index, server_round):
        raise InjectedFailure(f"injected failure of agent {index} in round {server_round} ({FAIL_ENV})")

    store = str(conf.get("state-store", "file"))
    sd = context.node_config.get("state-dir", conf.get("state-dir", ""))
    state_dir = Path(str(sd)) if sd else None

    t0 = time.perf_counter()
    agent, fresh = _restore(context, cfg, index, server_round, store, state_dir)
    t_restore = time.perf_counter() - t0
    if cfg.federation.mode != "local":
        agent.set_weights(arrayrecord_to_weights(msg.content["arrays"]))
        if fresh:
            agent.sync_targets()

    t1 = time.perf_counter()
    env = get_env(cfg, user_type, "train")
    stats = train_round(agent, env, episodes_per_round(cfg), round_rng(cfg, index, server_round))
    train_time = time.perf_counter() - t1

    t2 = time.perf_counter()
    _persist(agent, context, index, server_round, store, state_dir)
    state_time = t_restore + (time.perf_counter() - t2)

    metrics = MetricRecord(
        {
            "reward": float(stats["reward"]),
            "reward_price": float(stats["reward_price"]),
            "reward_anxiety": float(stats["reward_anxiety"]),
            "reward_departure": float(stats["reward_departure"]),
            "steps": float(stats["steps"]),
            "critic_loss": float(stats["critic_loss"]),
            "actor_loss": float(stats["actor_loss"]),
            "alpha": float(stats["alpha"]),
            "num-examples": float(max(stats["num_examples"], 1.0)),
            "weight": 1.0,
            "agent-index": index,
            "round": server_round,
            "train-time": train_time,
            "state-time": state_time,
        }
    )
    content = RecordDict({"arrays": weights_to_arrayrecord(agent.get_weights()), "metrics": metrics})
    return Message(content=content, reply_to=msg)

"""Flower ClientApp: one EV agent (paper Algorithm 1, the local part).

Each round: restore the agent (its node-local state of the previous round, checked against
the run's config), load the global weights (not in ``local`` mode), play the round's
episodes and update (:func:`fedcharge.learner.train_round`), save the state, reply with one
ArrayRecord (the weights) and one MetricRecord: of :data:`fedcharge.metrics.ALLOWED_METRICS` only
those the run shares (:func:`fedcharge.metrics.select_shared`; ``federation.share_metrics``). Under
``federation.dp`` Flower's ``fixedclipping_mod`` clips the update in the reply (:func:`dp_clipping_mod`); under
``federation.secagg`` Flower's ``secaggplus_mod`` masks it (:mod:`fedcharge.federation.secagg`).

Which agent a node is and where it keeps its state: :mod:`fedcharge.federation.node_store`.
"""

from __future__ import annotations

import time
from typing import Any, cast

from flwr.app import Context, Message, MetricRecord, RecordDict
from flwr.clientapp import ClientApp

from fedcharge import metrics as M
from fedcharge.agent_setup import ConfigTextCache, agent_seed, episodes_per_round, round_rng
from fedcharge.federation.arrays import arrayrecord_to_weights, weights_to_arrayrecord
from fedcharge.federation.node_store import NodeStore, agent_error_mod, agent_index, dp_clipping_mod
from fedcharge.federation.secagg import legacy_fit_mod, secagg_mod
from fedcharge.rundir.initial_model import INITIAL_ALPHA

#: an error reply names the node's agent; under federation.secagg the legacy FitIns / FitRes of Flower's
#: SecAgg+ are translated around train (secagg.py); under federation.dp the reply is clipped first
app = ClientApp(mods=[agent_error_mod, secagg_mod, legacy_fit_mod, dp_clipping_mod])
#: this process's parsed run config and the environments built for it
resources = ConfigTextCache()


@app.train()
def train(msg: Message, context: Context) -> Message:
    """One round of local training of this node's agent; replies with its weights and metrics."""
    # jax: only training needs it; a SecAgg+ protocol message (three of its four a round) starts without it
    from fedcharge.learner import train_round
    from fedcharge.learner.runtime import configure

    conf = msg.content.config_records["config"]
    run = resources.get(str(conf["cfg-yaml"]))
    cfg = run.cfg
    store = NodeStore(context, conf)
    # before the process's first JAX computation: XLA's threads (several agents per machine), the compile cache
    configure(cfg.sac.num_threads, cfg.sac.compile_cache, store.run_dir)
    server_round = int(cast(int, conf["round"]))
    index = 0 if cfg.federation.mode == "centralized" else agent_index(context)

    t0 = time.perf_counter()
    agent = store.restore(index, server_round, cfg.sac)
    fresh = agent is None
    if agent is None:  # at the temperature the model it starts from was trained at, where the server sends one
        alpha = conf.get(INITIAL_ALPHA)
        agent = run.new_agent(agent_seed(cfg, index), index,
                              initial_alpha=None if alpha is None else float(cast(float, alpha)))
    t_restore = time.perf_counter() - t0
    if cfg.federation.mode != "local":  # the global actor + critics
        agent.set_weights(arrayrecord_to_weights(msg.content.array_records["arrays"]))
        if fresh:
            agent.sync_targets()

    t1 = time.perf_counter()
    stats = train_round(agent, run.agent_env(index, "train"), episodes_per_round(cfg),
                        round_rng(cfg, index, server_round))
    train_time = time.perf_counter() - t1
    t2 = time.perf_counter()
    store.save(agent, index, server_round)
    state_time = t_restore + (time.perf_counter() - t2)

    metrics: dict[str, Any] = {m.key: float(stats[m.key]) for m in M.LEARNER_METRICS} | {
        M.NUM_EXAMPLES: float(max(stats["num_examples"], 1.0)), M.WEIGHT: 1.0, M.AGENT_INDEX: index,
        M.ROUND: server_round, M.TRAIN_TIME.key: train_time, M.STATE_TIME.key: state_time}
    shared = M.select_shared(metrics, cfg.federation.share_metrics)  # trip attributes stay on the node
    content = RecordDict({"arrays": weights_to_arrayrecord(agent.get_weights()), "metrics": MetricRecord(shared)})
    return Message(content=content, reply_to=msg)

"""What a node keeps between rounds and which agent it is (the ClientApp's bookkeeping).

Which agent a node is: ``node_config["agent-index"]`` (deployment: ``flower-supernode
--node-config 'agent-index=1'``), else the simulation's ``partition-id``. Its agent's state (replay
buffer, optimisers, targets, alpha) lives in files in ``node_config["state-dir"]``, else in the
``state-dir`` the server sends (one machine), or in Flower's ``context.state``
(``state-store = "context"``; pickled with every message). It never leaves the node.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import cast

from flwr.app import ConfigRecord, Context

from fedcharge.config import SACConfig
from fedcharge.learner import SACAgent
from fedcharge.run import AgentStates

_STATE_KEY = "fedcharge-agent"


def agent_index(context: Context) -> int:
    """The agent this node plays: ``agent-index`` of its node config, else ``partition-id``."""
    nc = context.node_config
    for key in ("agent-index", "partition-id"):
        if key in nc:
            return int(nc[key])
    raise ValueError("node_config has neither 'agent-index' nor 'partition-id': start the SuperNode with "
                     "--node-config 'agent-index=<i>'")


class NodeStore:
    """Where this node keeps its agent between rounds: files in ``state-dir`` (node config, else the
    server's), or Flower's ``context.state`` (``state-store = "context"``)."""

    def __init__(self, context: Context, conf: ConfigRecord) -> None:
        self.context = context
        self.in_context = str(conf.get("state-store", "file")) == "context"
        sd = context.node_config.get("state-dir", conf.get("state-dir", ""))
        self.files = AgentStates(Path(str(sd))) if sd and not self.in_context else None

    def restore(self, index: int, server_round: int, sac: SACConfig) -> SACAgent | None:
        """The agent as saved after its last round before ``server_round`` (checked against ``sac``)."""
        if self.in_context:
            rec = self.context.state.config_records.get(_STATE_KEY)
            if rec is not None and int(cast(int, rec["round"])) < server_round:
                return SACAgent.load(io.BytesIO(cast(bytes, rec["agent"])), config=sac)
        elif self.files is not None and (found := self.files.latest(index, server_round)) is not None:
            return SACAgent.load(found[0], config=sac)
        return None

    def save(self, agent: SACAgent, index: int, server_round: int) -> None:
        """Keep the agent's full state after ``server_round``."""
        if self.in_context:
            buf = io.BytesIO()
            agent.save(buf)
            self.context.state.config_records[_STATE_KEY] = ConfigRecord({"agent": buf.getvalue(),
                                                                         "round": server_round})
        elif self.files is not None:
            self.files.save(agent, index, server_round)

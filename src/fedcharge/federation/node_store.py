"""What a node keeps between rounds and which agent it is (the ClientApp's bookkeeping).

Which agent a node is: ``node_config["agent-index"]`` (deployment: ``flower-supernode
--node-config 'agent-index=1'``), else the simulation's ``partition-id``. Its agent's state (replay
buffer, optimisers, targets, alpha) lives in files in ``node_config["state-dir"]``, else in the
``state-dir`` the server sends (one machine), or in Flower's ``context.state``
(``state-store = "context"``; pickled with every message). It never leaves the node.

A process keeps the agent it trained last in memory (:data:`memory`, an
:class:`~fedcharge.federation.agent_memory.AgentMemory`) and uses it instead of reading the file back when
the next round of that agent comes to the same process: only where the kept agent is of round
``server_round - 1`` (the round just before: no other process can have trained that agent since), of
the same run config, and its file on disk is still the one it wrote. Anything else (Flower's
simulation moving a node to another of its Ray actors, which ``fedcharge train`` avoids where it can:
:func:`fedcharge.launch.patches.node_affine_actors`) restores from the file. The file is written every
round all the same: it is what ``--resume`` continues from.

A state that cannot be read (a truncated or corrupt file) is an error of that node's round
(:class:`StateFileError`, naming the agent and the file), never a silent fresh start: the server
records it as the agent's failure. Every error reply of a node names its agent
(:func:`agent_error_mod`, ``agent-index=<i>: ...``), so the server can tell whose it is even
for a node that never replied before.
"""

from __future__ import annotations

import hashlib
import io
import re
from logging import ERROR
from pathlib import Path
from typing import TYPE_CHECKING, cast

import numpy as np
from flwr.app import ConfigRecord, Context, Error, Message
from flwr.clientapp.mod import fixedclipping_mod
from flwr.clientapp.typing import ClientAppCallable
from flwr.common.constant import ErrorCode
from flwr.common.logger import log
from flwr.supercore.differential_privacy import KEY_CLIPPING_NORM

from fedcharge.config import SACConfig
from fedcharge.federation.agent_memory import AgentMemory
from fedcharge.rundir import AgentStates
from fedcharge.rundir.layout import LegacyStatesError

if TYPE_CHECKING:
    from fedcharge.learner import SACAgent

_STATE_KEY = "fedcharge-agent"
_AGENT_TAG = re.compile(r"agent-index=(\d+):")


class StateFileError(RuntimeError):
    """The agent's saved state could not be read (its file is named in the message)."""


def agent_error_mod(msg: Message, context: Context, call_next: ClientAppCallable) -> Message:
    """A ClientApp mod: an exception of the round becomes an error reply that starts with
    ``agent-index=<i>:`` (the node's agent), so that the server records it for that agent."""
    try:
        return call_next(msg, context)
    except Exception as exc:
        try:
            tag = f"agent-index={agent_index(context)}: "
        except Exception:  # the node config itself is wrong: the reason says so
            tag = ""
        log(ERROR, "fedcharge: the round failed on this node", exc_info=exc)
        return Message(Error(code=ErrorCode.CLIENT_APP_RAISED_EXCEPTION, reason=f"{tag}{type(exc).__name__}: {exc}"),
                       reply_to=msg)


def dp_clipping_mod(msg: Message, context: Context, call_next: ClientAppCallable) -> Message:
    """A ClientApp mod: Flower's ``fixedclipping_mod`` where the server's DP wrapper sent a clipping norm
    (``federation.dp``), else the reply as it is (``fixedclipping_mod`` alone refuses a message without one).

    A reply whose weights are exactly the global ones it started from (no gradient step yet: the agent's
    buffer is below ``sac.learning_starts``) goes as it is: a zero update is within any norm, and Flower
    1.42's clipping divides by the update's norm (ZeroDivisionError)."""
    config = next(iter(msg.content.config_records.values()), None)
    if config is None or KEY_CLIPPING_NORM not in config:
        return call_next(msg, context)
    reply = call_next(msg, context)
    if reply.has_error() or len(reply.content.array_records) != 1 or len(msg.content.array_records) != 1:
        return fixedclipping_mod(msg, context, lambda _m, _c: reply)  # Flower's own checks and errors
    sent = next(iter(msg.content.array_records.values()))
    back = next(iter(reply.content.array_records.values()))
    if list(sent.keys()) == list(back.keys()) and all(
            np.array_equal(a.numpy(), b.numpy()) for a, b in zip(sent.values(), back.values())):
        return reply
    return fixedclipping_mod(msg, context, lambda _m, _c: reply)


def agent_of_reason(reason: str) -> int | None:
    """The agent index an error reply of :func:`agent_error_mod` names (``None``: none)."""
    m = _AGENT_TAG.search(reason)
    return int(m.group(1)) if m else None


def agent_index(context: Context) -> int:
    """The agent this node plays: ``agent-index`` of its node config, else ``partition-id``."""
    nc = context.node_config
    for key in ("agent-index", "partition-id"):
        if key in nc:
            return int(nc[key])
    raise ValueError("node_config has neither 'agent-index' nor 'partition-id': start the SuperNode with "
                     "--node-config 'agent-index=<i>'")


#: this process's agents of the round before (see the module docstring)
memory = AgentMemory()


class NodeStore:
    """Where this node keeps its agent between rounds: files in ``state-dir`` (node config, else the
    server's), or Flower's ``context.state`` (``state-store = "context"``)."""

    def __init__(self, context: Context, conf: ConfigRecord) -> None:
        self.context = context
        self.in_context = str(conf.get("state-store", "file")) == "context"
        sd = context.node_config.get("state-dir", conf.get("state-dir", ""))
        self.files = AgentStates(Path(str(sd))) if sd and not self.in_context else None
        #: the run directory of the state folder (``sac.compile_cache: run`` keeps the compiled update there)
        self.run_dir = Path(str(sd)).parent if sd else None
        text = str(conf.get("cfg-yaml", ""))
        self._run_key = (str(Path(str(sd)).resolve()) if sd else "", hashlib.sha256(text.encode()).hexdigest())

    def restore(self, index: int, server_round: int, sac: SACConfig) -> SACAgent | None:
        """The agent as saved after its last round before ``server_round`` (checked against ``sac``)."""
        if self.in_context:
            rec = self.context.state.config_records.get(_STATE_KEY)
            if rec is not None and int(cast(int, rec["round"])) < server_round:
                return _load(io.BytesIO(cast(bytes, rec["agent"])), sac, index, "its state in context.state")
        elif self.files is not None:
            try:
                self.files.check_not_legacy()
            except LegacyStatesError as exc:
                raise StateFileError(f"agent {index}: {exc}") from None
            kept = memory.take(self._key(index), server_round, self.files.file(index, server_round - 1))
            if kept is not None:
                return kept
            found = self.files.latest(index, server_round)  # the newest intact file (older ones if it is not)
            if found is not None:
                return _load(found[0], sac, index, f"its state file {found[0]}")
            saved = self.files.saved(index, server_round)
            if saved:  # files exist but none reads back: never a silent fresh start
                raise StateFileError(f"agent {index}: cannot restore its state file {saved[-1]} (corrupt or "
                                     "truncated, and no intact older one); the run does not start this agent "
                                     "afresh: restore or remove the file")
        return None

    def save(self, agent: SACAgent, index: int, server_round: int) -> None:
        """Keep the agent's full state after ``server_round``."""
        if self.in_context:
            buf = io.BytesIO()
            agent.save(buf)
            self.context.state.config_records[_STATE_KEY] = ConfigRecord({"agent": buf.getvalue(),
                                                                         "round": server_round})
        elif self.files is not None:
            path = self.files.save(agent, index, server_round)
            memory.keep(self._key(index), server_round, agent, path)

    def _key(self, index: int) -> tuple[str, int, str]:
        return self._run_key[0], index, self._run_key[1]


def _load(src: Path | io.BytesIO, sac: SACConfig, index: int, what: str) -> SACAgent:
    """:meth:`SACAgent.load`; an unreadable state is a :class:`StateFileError` naming agent and file."""
    # jax: a SecAgg+ protocol message starts the ClientApp's process without training (and without jax)
    from fedcharge.learner import ConfigMismatchError, SACAgent

    try:
        return SACAgent.load(src, config=sac)
    except ConfigMismatchError:
        raise  # readable, but saved with another SAC config: already a clear error
    except Exception as exc:
        detail = " ".join(str(exc).split())[:240]  # a zip or JSON error can run to pages
        raise StateFileError(f"agent {index}: cannot restore {what} ({type(exc).__name__}: {detail}); "
                             "the run does not start this agent afresh: restore or remove the file") from exc

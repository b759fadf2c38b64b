"""Fault injection for the federation tests: a ClientApp whose chosen agents fail in chosen rounds.

It is the production ClientApp's train function (:func:`fedcharge.federation.client_app.train`)
behind a Flower mod that raises for the given (agent index, round) pairs, so the failure is
a real exception inside a ClientApp that Flower reports to the server as an error reply.
"""

from __future__ import annotations

from collections.abc import Iterable

from flwr.app import Context, Message
from flwr.clientapp import ClientApp
from flwr.clientapp.typing import ClientAppCallable

from fedcharge.federation import client_app
from fedcharge.federation.node_store import agent_error_mod, dp_clipping_mod
from fedcharge.federation.secagg import legacy_fit_mod, secagg_mod


class InjectedFailure(RuntimeError):
    """Raised on purpose by :func:`failing_client_app`."""


def failing_client_app(failures: Iterable[tuple[int, int | None]]) -> ClientApp:
    """A ClientApp that fails agent ``a`` in round ``r`` for each ``(a, r)`` (``r=None``: every round)."""
    fail = set(failures)

    def fail_mod(msg: Message, context: Context, call_next: ClientAppCallable) -> Message:
        conf = msg.content["config"]
        server_round = int(conf["round"])
        cfg = client_app.resources.get(str(conf["cfg-yaml"])).cfg
        agent = 0 if cfg.federation.mode == "centralized" else client_app.agent_index(context)
        if (agent, server_round) in fail or (agent, None) in fail:
            raise InjectedFailure(f"injected failure of agent {agent} in round {server_round}")
        return call_next(msg, context)

    # as the production app (errors name the agent; SecAgg+ and DP as there), the failure just before train
    app = ClientApp(mods=[agent_error_mod, secagg_mod, legacy_fit_mod, fail_mod, dp_clipping_mod])
    app.train()(client_app.train)
    return app

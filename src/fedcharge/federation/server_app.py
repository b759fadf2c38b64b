"""Flower ServerApp: FedAvg over the EV agents (paper Algorithm 1, the server part).

Flower's :class:`flwr.serverapp.strategy.FedAvg` does the averaging: equal weights (the
paper) weight by the constant MetricRecord key ``weight``, ``weighting: samples`` by
``num-examples``. :class:`FedChargeAvg` only numbers the rounds globally (``--resume``),
hands each round's replies to the :class:`~fedcharge.run.recorder.RunRecorder` and stops the
run with a clear error when every client failed. The server evaluates the global model on
evaluation days every ``eval_every`` rounds (``evaluate_fn``).

Missing nodes are what Flower's FedAvg tolerates: a round starts once
``federation.min_available_nodes`` nodes are connected and asks every connected node (at least
``min_train_nodes``); it waits ``round_timeout_s`` for replies (default: all agents, 3600 s).
Each failure is recorded for its agent: the node a reply answers is the one its request went to
(the SuperLink's own "node unavailable" replies carry no node), a node that never answered is a
failure of its round, and an agent whose node is no longer connected fails each round it misses.

Run configuration (``[tool.flwr.app.config]`` / ``flwr run --run-config``; empty under
``run_simulation``): see :class:`~fedcharge.federation.task.RunSettings`.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterable
from logging import ERROR, INFO, WARNING
from pathlib import Path
from typing import Any

from flwr.app import ArrayRecord, ConfigRecord, Context, Message, MetricRecord
from flwr.common.logger import log
from flwr.serverapp import Grid, ServerApp
from flwr.serverapp.strategy import FedAvg

from fedcharge import metrics as M
from fedcharge.config import Config
from fedcharge.federation.latency import tune_grid
from fedcharge.federation.node_store import agent_of_reason
from fedcharge.federation.task import FederationError, RunSettings, arrayrecord_to_weights, weights_to_arrayrecord
from fedcharge.learner import set_num_threads
from fedcharge.run import RunDir, interrupt
from fedcharge.run.agents import RunResources, num_agents
from fedcharge.run.evaluation import RoundEvaluator
from fedcharge.run.recorder import ClientFailure, ClientResult, RunRecorder
from fedcharge.run.rundir import sync_dirs_at_end


class FedChargeAvg(FedAvg):
    """Flower's FedAvg, recording every round (global round numbers: ``offset`` + Flower's)."""

    def __init__(self, cfg: Config, recorder: RunRecorder, dims: dict[str, Any]) -> None:
        n, fed = num_agents(cfg), cfg.federation
        min_train = min(fed.min_train_nodes or n, n)
        super().__init__(fraction_train=1.0, fraction_evaluate=0.0, min_train_nodes=min_train,
                         min_available_nodes=min(fed.min_available_nodes or min_train, n),
                         min_evaluate_nodes=0,  # evaluation runs on the server (evaluate_fn)
                         weighted_by_key=M.NUM_EXAMPLES if cfg.federation.weighting == "samples" else M.WEIGHT)
        self.rec, self.dims, self.offset = recorder, dims, recorder.start_round
        self.timeout = fed.round_timeout_s
        self._t_round = time.perf_counter()
        self._sent: list[Message] = []

    def configure_train(self, server_round: int, arrays: ArrayRecord, config: ConfigRecord, grid: Grid
                        ) -> Iterable[Message]:
        """FedAvg's train messages, with the global round number (``round``) in their config."""
        self._t_round = time.perf_counter()
        config[M.ROUND] = self.offset + server_round
        wait_for_nodes(grid, self.min_available_nodes, self.timeout, self.offset + server_round)
        self._sent = list(super().configure_train(server_round, arrays, config, grid))  # ids: set when sent
        return self._sent

    def aggregate_train(self, server_round: int, replies: Iterable[Message]
                        ) -> tuple[ArrayRecord | None, MetricRecord | None]:
        """FedAvg's average of the replies (taken in agent order, so that a seeded run does not depend
        on the order they arrived in); records the round and checkpoints the global model."""
        replies = sorted(replies, key=_agent_order)
        r = self.offset + server_round
        valid = [m for m in replies if not m.has_error()]
        errors = [m for m in replies if m.has_error()]
        arrays, metrics = super().aggregate_train(server_round, replies) if valid else (None, None)
        asked = {m.metadata.message_id: m.metadata.dst_node_id for m in self._sent}
        node = lambda m: asked.get(m.metadata.reply_to_message_id, m.metadata.src_node_id)  # noqa: E731
        results = [ClientResult(node(m), dict(m.content.metric_records["metrics"]),  # type: ignore[arg-type]
                                arrayrecord_to_weights(m.content.array_records["arrays"])) for m in valid]
        failures = [ClientFailure(node(m), m.error.reason or "", agent_of_reason(m.error.reason or ""))
                    for m in errors]
        answered = {node(m) for m in replies}
        failures += [ClientFailure(n, f"no reply within federation.round_timeout_s = {self.timeout:g} s")
                     for n in dict.fromkeys(asked.values()) if n not in answered]
        with sync_dirs_at_end():  # the round's files: one flush of their directories, not one per file
            self.rec.record_round(r, results, failures, time.perf_counter() - self._t_round)
            if arrays is None or len(arrays) == 0:
                reasons = "; ".join(f.reason[-200:] for f in failures) or "no replies (timeout?)"
                raise FederationError(f"round {r}: all {len(asked) or len(replies)} clients failed, stopping the "
                                      f"run: {reasons}")
            self.rec.save_global(r, arrayrecord_to_weights(arrays), self.dims)
            self.rec.round_done(r)
        return arrays, metrics


def wait_for_nodes(grid: Grid, needed: int, timeout_s: float, server_round: int, poll_s: float = 1.0) -> None:
    """Wait until ``needed`` nodes are connected, at most ``timeout_s``: Flower's FedAvg would wait
    for them forever (and silently, below its INFO log level). A run whose nodes do not come back
    stops with a clear error (``--resume`` continues it) instead of hanging."""
    deadline = time.monotonic() + timeout_s
    while (have := len(list(grid.get_node_ids()))) < needed:
        if time.monotonic() >= deadline:
            raise FederationError(
                f"round {server_round}: only {have} of the {needed} nodes needed are connected after "
                f"{timeout_s:g} s (federation.min_available_nodes; federation.round_timeout_s): start the "
                "missing SuperNode(s) and --resume, or lower federation.min_available_nodes to go on without them")
        time.sleep(poll_s)


def _agent_order(msg: Message) -> tuple[int, int]:
    """Sort key of a reply: valid replies by agent index, then the failed ones."""
    if msg.has_error():
        return (1, 0)
    return (0, int(msg.content.metric_records["metrics"][M.AGENT_INDEX]))  # type: ignore[arg-type]


def evaluate_fn(evaluator: RoundEvaluator) -> Callable[[int, ArrayRecord], MetricRecord | None]:
    """FedAvg's server-side ``evaluate_fn``: the global model after each round, on evaluation days."""
    offset = evaluator.recorder.start_round

    def evaluate(server_round: int, arrays: ArrayRecord) -> MetricRecord | None:
        mean = evaluator(offset + server_round, lambda: arrayrecord_to_weights(arrays)) if server_round else None
        return None if mean is None else MetricRecord({"eval-mean-reward": mean})

    return evaluate


def run_server(grid: Grid, settings: RunSettings, cfg: Config | None = None) -> None:
    """The whole server side of a run: ``cfg`` (default: resolved from ``settings``) into ``settings.out_dir``."""
    cfg = cfg if cfg is not None else settings.resolve_config()
    set_num_threads(cfg.sac.num_threads)
    run, out = RunResources(cfg), RunDir(Path(settings.out_dir))
    out.path.mkdir(parents=True, exist_ok=True)
    recorder = RunRecorder(out, cfg, resume=settings.resume, warn=lambda s: log(WARNING, "%s", s))
    try:
        remaining = cfg.federation.num_rounds - recorder.start_round
        if remaining <= 0:
            log(INFO, "fedcharge: %d rounds already completed, nothing to do", recorder.start_round)
            recorder.close("completed")
            return
        agent = run.new_agent(seed=cfg.federation.seed)
        if recorder.start_round > 0:
            initial = out.load_weights("global", recorder.start_round)
            log(INFO, "fedcharge: resuming after round %d", recorder.start_round)
        else:
            initial = agent.get_weights()
            recorder.save_global(0, initial, agent.dims())
        train_config = ConfigRecord({"cfg-yaml": cfg.to_yaml(), "state-dir": str(out.state.path.resolve()),
                                     "state-store": settings.state_store})
        FedChargeAvg(cfg, recorder, agent.dims()).start(
            grid=grid, initial_arrays=weights_to_arrayrecord(initial), num_rounds=remaining,
            timeout=cfg.federation.round_timeout_s,
            train_config=train_config, evaluate_fn=evaluate_fn(RoundEvaluator(run, recorder)))
        recorder.close("completed")
    except BaseException as exc:
        stopped = isinstance(exc, (KeyboardInterrupt, interrupt.ServerStopped))
        msg = "interrupted" if stopped else f"{type(exc).__name__}: {exc}"
        log(INFO if stopped else ERROR, "fedcharge: run %s", msg if stopped else f"failed: {msg}")
        with contextlib.suppress(OSError):  # a full disk: the runtime marks run.json where it can
            recorder.close("interrupted" if stopped else "failed", msg)
        raise


def make_server_app(settings: RunSettings, cfg: Config | None = None) -> ServerApp:
    """A ServerApp bound to ``settings`` and an already parsed ``cfg`` (``run_simulation`` passes
    no run_config; a non-empty run_config takes precedence)."""
    bound = ServerApp()

    @bound.main()
    def _main(grid: Grid, context: Context) -> None:
        rc = dict(context.run_config or {})
        tune_grid(grid)  # the simulation's in-memory grid polls for replies every 5 ms (latency.py)
        with interrupt.server_thread():  # SIGINT / SIGTERM stop this thread (fedcharge.run.interrupt)
            run_server(grid, RunSettings.from_run_config(rc)) if rc else run_server(grid, settings, cfg)

    return bound


app = make_server_app(RunSettings())

"""The server's strategy: Flower's FedAvg over the EV agents, DP-wrapped where configured, every round recorded.

Flower's :class:`flwr.serverapp.strategy.FedAvg` does the sampling and the averaging (:func:`fedavg`):
``fraction_train`` of the connected nodes each round (``federation.sampling: poisson``: each node with
probability ``fraction_train``, :mod:`~fedcharge.federation.sampling`); equal weights (the paper) weight by the
constant MetricRecord key ``weight``, ``weighting: samples`` by ``num-examples``. With
``federation.dp`` Flower's ``DifferentialPrivacyClientSideFixedClipping`` wraps it, with Flower's RDP
accountant (:func:`with_privacy`, :mod:`~fedcharge.federation.privacy`). :class:`RecordedStrategy` wraps
the result: it only numbers the rounds globally (``--resume``), hands each round's replies and (epsilon, delta) to the
:class:`~fedcharge.rundir.recorder.RunRecorder` and stops the run with a clear error when every client
failed. The server evaluates the global model on evaluation days every ``eval_every`` rounds
(:func:`evaluate_fn`).

Missing nodes are what Flower's FedAvg tolerates: a round starts once
``federation.min_available_nodes`` nodes are connected (:func:`wait_for_nodes` bounds the wait) and
asks ``fraction_train`` of the connected nodes (at least ``min_train_nodes``); it waits
``round_timeout_s`` for replies (default: all agents, 3600 s). A failed client is left out of its
round's average; under DP, Flower's wrapper skips the round's aggregation instead (the global model
stays). Each failure is recorded for its agent: the node a reply answers is the one its request went
to (the SuperLink's own "node unavailable" replies carry no node), a node that never answered is a
failure of its round, and an agent whose node is no longer connected fails each round it misses.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Iterable
from typing import Any

from flwr.app import ArrayRecord, ConfigRecord, Message, MetricRecord
from flwr.serverapp import Grid
from flwr.serverapp.strategy import DifferentialPrivacyClientSideFixedClipping, FedAvg, Strategy

from fedcharge import metrics as M
from fedcharge.config import Config
from fedcharge.federation.arrays import arrayrecord_to_weights
from fedcharge.federation.node_store import agent_of_reason
from fedcharge.federation.privacy import check_budget, privacy_event, spent_record
from fedcharge.federation.round_evaluation import RoundEvaluator
from fedcharge.federation.run_settings import FederationError, all_failed
from fedcharge.federation.sampling import PoissonFedAvg
from fedcharge.rundir.recorder import ClientFailure, ClientResult, RunRecorder


def fedavg(cfg: Config, round_offset: int = 0) -> FedAvg:
    """Flower's FedAvg as the config sets it: ``fraction_train`` of the connected nodes each round (at
    least ``min_train_nodes``; ``federation.sampling: poisson``: each node with probability ``fraction_train``,
    :class:`~fedcharge.federation.sampling.PoissonFedAvg`, drawn by the global round ``round_offset`` + Flower's),
    a round starting once ``min_available_nodes`` are connected, equal weights (``weight``) or by
    ``num-examples``; evaluation on the server only."""
    fed = cfg.federation
    common: dict[str, Any] = dict(
        fraction_evaluate=0.0, min_train_nodes=cfg.min_train_nodes, min_available_nodes=cfg.min_available_nodes,
        min_evaluate_nodes=0,  # evaluation runs on the server (evaluate_fn)
        weighted_by_key=M.NUM_EXAMPLES if fed.weighting == "samples" else M.WEIGHT)
    if fed.sampling == "poisson":
        return PoissonFedAvg(q=fed.fraction_train, seed=fed.seed, round_offset=round_offset, minimum=1,
                             expected=cfg.clients_per_round if fed.dp.enabled else None, **common)
    return FedAvg(fraction_train=fed.fraction_train, **common)


def with_privacy(cfg: Config, strategy: FedAvg, accountant: Any) -> Strategy:
    """``strategy`` wrapped in Flower's client-side fixed-clipping DP (``federation.dp``; noise sized for
    :attr:`~fedcharge.config.Config.clients_per_round`), with ``accountant``
    (:func:`~fedcharge.federation.privacy.accountant`) where Flower's wrapper can keep it: a fixed cohort.
    Under Poisson sampling the cohort varies, which Flower's accounted wrapper refuses: :class:`RecordedStrategy`
    keeps the accountant instead.
    ``strategy`` itself where DP is off."""
    dp = cfg.federation.dp
    if not dp.enabled:
        return strategy
    return DifferentialPrivacyClientSideFixedClipping(
        strategy, dp.noise_multiplier, dp.clipping_norm, cfg.clients_per_round,
        accountant=None if cfg.federation.sampling == "poisson" else accountant)


class RecordedStrategy(Strategy):
    """Flower's strategy (:func:`fedavg`, DP-wrapped by :func:`with_privacy`), every round recorded: the
    global round number (``offset`` + Flower's) in the train config, the replies in agent order (a seeded
    run does not depend on the order they arrived in), each round's results, failures and (epsilon, delta)
    to the :class:`~fedcharge.rundir.recorder.RunRecorder`, and the global model Flower released (after the DP
    noise) checkpointed. A round Flower does not aggregate (DP with fixed-size sampling skips a round with a failed
    client; under Poisson sampling a failed EV counts as one not sampled) keeps the global model; a round where
    every client failed stops the run with a clear error."""

    def __init__(self, strategy: Strategy, cfg: Config, recorder: RunRecorder, dims: dict[str, Any],
                 min_available_nodes: int, accountant: Any = None) -> None:
        super().__init__()
        self.strategy, self.rec, self.dims, self.offset = strategy, recorder, dims, recorder.start_round
        self.cfg, self.accountant = cfg, accountant  # accountant: kept here under Poisson sampling (with_privacy)
        self.min_available_nodes = min_available_nodes
        self.poisson = cfg.federation.sampling == "poisson"
        self.timeout = cfg.federation.round_timeout_s
        self._t_round = time.perf_counter()
        self._sent: list[Message] = []
        self._connected: set[int] = set()
        self._arrays = ArrayRecord()

    def configure_train(self, server_round: int, arrays: ArrayRecord, config: ConfigRecord, grid: Grid
                        ) -> Iterable[Message]:
        """The wrapped strategy's train messages, with the global round number (``round``) in their config."""
        self._t_round = time.perf_counter()
        config[M.ROUND] = self.offset + server_round
        wait_for_nodes(grid, self.min_available_nodes, self.timeout, self.offset + server_round)
        self._connected = set(grid.get_node_ids())
        self._arrays = arrays
        check_budget(self.accountant, self.cfg)
        self._sent = list(self.strategy.configure_train(server_round, arrays, config, grid))  # ids: set when sent
        return self._sent

    def aggregate_train(self, server_round: int, replies: Iterable[Message]
                        ) -> tuple[ArrayRecord | None, MetricRecord | None]:
        """The wrapped strategy's aggregate of the replies; the round's recording and checkpoint go to the
        recorder's thread (:meth:`RunRecorder.submit`), once the round before's are written."""
        self.rec.flush()  # the run directory is at most one round behind Flower
        replies = sorted(replies, key=_agent_order)
        r = self.offset + server_round
        valid = [m for m in replies if not m.has_error()]
        errors = [m for m in replies if m.has_error()]
        # Poisson sampling: a sampled EV that failed counts as one not sampled (the fixed-denominator mean and its
        # noise do not depend on who answered); Flower's DP wrapper would skip a round with an error reply
        arrays, metrics = (self.strategy.aggregate_train(server_round, valid if self.poisson else replies) if valid
                           else (None, None))
        asked = {m.metadata.message_id: m.metadata.dst_node_id for m in self._sent}
        node = lambda m: asked.get(m.metadata.reply_to_message_id, m.metadata.src_node_id)  # noqa: E731
        results = [ClientResult(node(m), dict(m.content.metric_records["metrics"]),  # type: ignore[arg-type]
                                arrayrecord_to_weights(m.content.array_records["arrays"])) for m in valid]
        failures = [ClientFailure(node(m), m.error.reason or "", agent_of_reason(m.error.reason or ""))
                    for m in errors]
        answered = {node(m) for m in replies}
        failures += [ClientFailure(n, f"no reply within federation.round_timeout_s = {self.timeout:g} s")
                     for n in dict.fromkeys(asked.values()) if n not in answered]
        released = arrays if arrays is not None and len(arrays) > 0 else None
        if self.accountant is not None and (released is not None or not asked):  # a round that asks none counts
            self.accountant.compose(privacy_event(self.cfg))
        record = (r, results, failures, time.perf_counter() - self._t_round, self._connected,
                  None if released is None else arrayrecord_to_weights(released),
                  arrayrecord_to_weights(self._arrays), self.dims, self.privacy_spent())
        if not asked:  # a Poisson sample too small to train with: the global model stays
            self.rec.submit(functools.partial(self.rec.finish_round, skipped=True), *record)
            return None, None
        if not results:  # recorded at once: the run stops here
            self.rec.finish_round(*record)
            raise all_failed(r, len(asked) or len(replies), failures)
        self.rec.submit(self.rec.finish_round, *record)
        return arrays, metrics

    def privacy_spent(self) -> dict[str, float] | None:
        """(epsilon, delta) spent so far and the releases counted, where the run is DP-accounted."""
        if self.accountant is not None:
            return spent_record(self.accountant.get_privacy_spent())
        return spent_record(getattr(self.strategy, "privacy_spent", lambda: None)())

    def configure_evaluate(self, server_round: int, arrays: ArrayRecord, config: ConfigRecord, grid: Grid
                           ) -> Iterable[Message]:
        """No client-side evaluation (``fraction_evaluate`` 0): the server evaluates (``evaluate_fn``)."""
        return self.strategy.configure_evaluate(server_round, arrays, config, grid)

    def aggregate_evaluate(self, server_round: int, replies: Iterable[Message]) -> MetricRecord | None:
        """The wrapped strategy's (none are asked)."""
        return self.strategy.aggregate_evaluate(server_round, replies)

    def summary(self) -> None:
        """The wrapped strategy's summary (Flower logs it at the start)."""
        self.strategy.summary()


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
    """FedAvg's server-side ``evaluate_fn``: the global model after each round, on evaluation days, on the
    recorder's thread after the round's recording (:meth:`RunRecorder.submit`; eval_metrics.csv, run.json's
    ``last_eval``); Flower's own log of it stays empty."""
    offset = evaluator.recorder.start_round

    def evaluate(server_round: int, arrays: ArrayRecord) -> MetricRecord | None:
        if server_round and evaluator.due(offset + server_round):
            weights = arrayrecord_to_weights(arrays)  # now: Flower owns the record
            evaluator.recorder.submit(evaluator, offset + server_round, lambda: weights)
        return None

    return evaluate

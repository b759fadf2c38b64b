"""Secure aggregation (``federation.secagg``): Flower's SecAgg+, the server unmasks only the sum.

Flower 1.42 runs SecAgg+ on its legacy API only: the ServerApp drives
``DefaultWorkflow(fit_workflow=SecAggPlusWorkflow(...))`` over a legacy
``flwr.server.strategy.FedAvg`` in a ``LegacyContext``, and the client's ``secaggplus_mod`` masks a
legacy ``FitRes``. This module is the bridge to fedcharge's apps, nothing more:

* client: :func:`secagg_mod` hands the protocol's messages to Flower's ``secaggplus_mod``;
  :func:`legacy_fit_mod` turns the legacy ``FitIns`` into the ClientApp's own train message and its
  reply into a ``FitRes`` of weight 1 (equal weights), which ``secaggplus_mod`` quantises, masks and
  empties: only the masked vector and the MetricRecord's allowed scalars leave the node.
* server: :func:`run_secagg` runs Flower's workflow; :class:`SecAggRecorded` (a legacy strategy
  around Flower's legacy FedAvg, and its client-side-clipping DP wrapper under ``federation.dp``)
  records each round as :class:`~fedcharge.federation.strategy.RecordedStrategy` does: the
  clients' metrics and the aggregate Flower hands it (a client's own weights never reach it), and
  each DP release composed into Flower's RDP accountant.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, cast

import numpy as np
from flwr.app import ConfigRecord, Context, Message, RecordDict
from flwr.clientapp.typing import ClientAppCallable
from flwr.common import Code, FitIns, FitRes, Parameters, Scalar, Status, ndarrays_to_parameters, parameters_to_ndarrays
from flwr.common.secure_aggregation.secaggplus_constants import RECORD_KEY_CONFIGS
from flwr.compat.common import recorddict_compat as compat
from flwr.server import LegacyContext, ServerConfig
from flwr.server.client_manager import ClientManager
from flwr.server.client_proxy import ClientProxy
from flwr.server.strategy import DifferentialPrivacyClientSideFixedClipping, FedAvg, Strategy
from flwr.server.workflow import DefaultWorkflow, SecAggPlusWorkflow
from flwr.serverapp import Grid

from fedcharge.federation.arrays import weights_to_arrayrecord
from fedcharge.federation.node_store import agent_of_reason
from fedcharge.federation.privacy import check_budget, privacy_event, spent_record
from fedcharge.federation.run_settings import all_failed
from fedcharge.federation.sampling import LegacyPoissonFedAvg
from fedcharge.federation.strategy import wait_for_nodes
from fedcharge.rundir.recorder import ClientFailure, ClientResult

if TYPE_CHECKING:
    from fedcharge.config import Config
    from fedcharge.federation.round_evaluation import RoundEvaluator
    from fedcharge.rundir.recorder import RunRecorder

WEIGHT_KEYS = "weight-keys"  # FitIns config: the names of the legacy Parameters' arrays, in order, comma-joined


# ----------------------------------------------------------------------------- client
def secagg_mod(msg: Message, context: Context, call_next: ClientAppCallable) -> Message:
    """A ClientApp mod: Flower's ``secaggplus_mod`` for a message of the SecAgg+ protocol, else the
    message as it is (``secaggplus_mod`` alone refuses every train message without the protocol's record)."""
    from flwr.client.mod import secaggplus_mod  # flwr's legacy client API: only secure aggregation needs it

    if RECORD_KEY_CONFIGS in msg.content.config_records:
        return secaggplus_mod(msg, context, call_next)
    return call_next(msg, context)


def legacy_fit_mod(msg: Message, context: Context, call_next: ClientAppCallable) -> Message:
    """A ClientApp mod: a legacy ``FitIns`` (the SecAgg+ workflow's) becomes the ClientApp's train message
    (``arrays``: the global weights by name, ``config``: the round's config) and the reply a legacy
    ``FitRes`` of weight 1. A weight outside ``federation.secagg.clipping_range`` fails the round on this
    node (Flower would clip it silently)."""
    if "fitins.config" not in msg.content.config_records:
        return call_next(msg, context)
    fitins = compat.recorddict_to_fitins(msg.content, keep_input=True)
    keys = str(fitins.config[WEIGHT_KEYS]).split(",")
    arrays = parameters_to_ndarrays(fitins.parameters)
    msg.content = RecordDict({"arrays": weights_to_arrayrecord(dict(zip(keys, arrays, strict=True))),
                              "config": ConfigRecord(cast(dict[str, Any], fitins.config))})
    reply = call_next(msg, context)
    if reply.has_error():
        return reply
    weights = [a.numpy() for a in reply.content.array_records["arrays"].values()]
    limit = float(cast(float, fitins.config["secagg-clipping-range"]))
    peak = max(float(np.max(np.abs(w))) for w in weights)
    if peak > limit:
        raise ValueError(f"a weight reaches |w| = {peak:.3g}, beyond federation.secagg.clipping_range = {limit:g} "
                         "(SecAgg+ would clip it): raise clipping_range")
    metrics = cast(dict[str, Scalar], dict(reply.content.metric_records["metrics"]))
    res = FitRes(Status(Code.OK, ""), ndarrays_to_parameters(weights), num_examples=1, metrics=metrics)
    return Message(compat.fitres_to_recorddict(res, keep_input=False), reply_to=msg)


# ----------------------------------------------------------------------------- server
class SecAggRecorded(Strategy):
    """Flower's legacy FedAvg (DP-wrapped under ``federation.dp``) under SecAgg+, every round recorded:
    the global round number and the run's config in each FitIns, the clients' metrics (never their
    weights: SecAgg+ hands every result the unmasked aggregate), the released global model checkpointed,
    the DP release composed into Flower's accountant, the global model evaluated every ``eval_every``."""

    def __init__(self, cfg: Config, recorder: RunRecorder, grid: Grid, initial: dict[str, np.ndarray],
                 dims: dict[str, Any], train_config: dict[str, Any], evaluator: RoundEvaluator,
                 accountant: Any = None) -> None:
        fed = cfg.federation
        common: dict[str, Any] = dict(fraction_evaluate=0.0, min_fit_clients=cfg.min_train_nodes,
                                      min_available_clients=cfg.min_available_nodes, min_evaluate_clients=0,
                                      initial_parameters=ndarrays_to_parameters(list(initial.values())))
        self.poisson = fed.sampling == "poisson"
        self.base = (LegacyPoissonFedAvg(q=fed.fraction_train, seed=fed.seed, round_offset=recorder.start_round,
                                         minimum=3, expected=cfg.clients_per_round if fed.dp.enabled else None,
                                         **common)
                     if self.poisson else FedAvg(fraction_fit=fed.fraction_train, **common))
        self.strategy: Strategy = self.base if not fed.dp.enabled else DifferentialPrivacyClientSideFixedClipping(
            self.base, fed.dp.noise_multiplier, fed.dp.clipping_norm, cfg.clients_per_round)
        self.cfg, self.rec, self.grid, self.dims, self.evaluator = cfg, recorder, grid, dims, evaluator
        self.keys, self.dtypes = list(initial), [a.dtype for a in initial.values()]
        self.global_weights = dict(initial)
        self.offset, self.timeout, self.accountant = recorder.start_round, fed.round_timeout_s, accountant
        self.dp, self.sampled = fed.dp, cfg.clients_per_round
        self.event = privacy_event(cfg)  # one round's DP release (federation.dp)
        self.wait = lambda r: wait_for_nodes(grid, self.base.min_available_clients, self.timeout, r)
        self.train_config: dict[str, Scalar] = train_config | {WEIGHT_KEYS: ",".join(initial), "secagg-clipping-range":
                                            float(fed.secagg.clipping_range)}
        self._asked: list[int] = []
        self._connected: set[int] = set()
        self._t_round = time.perf_counter()
        self._recorded = 0
        self.on_sample: Callable[[int], None] = lambda clients: None  # run_secagg: the round's SecAgg+ neighbourhood

    def initialize_parameters(self, client_manager: ClientManager) -> Parameters | None:
        return self.strategy.initialize_parameters(client_manager)

    def configure_fit(self, server_round: int, parameters: Parameters, client_manager: ClientManager
                      ) -> list[tuple[ClientProxy, FitIns]]:
        """The wrapped strategy's sample, each FitIns carrying the run's config and the global round."""
        r = self.offset + server_round
        self._t_round = time.perf_counter()
        self.wait(r)
        check_budget(self.accountant, self.cfg)
        self._connected = set(self.grid.get_node_ids())
        pairs = self.strategy.configure_fit(server_round, parameters, client_manager)
        if self.accountant is not None and not self.poisson and len(pairs) != self.sampled:  # as Flower's accounted
            # DP wrapper refuses
            raise ValueError(f"round {r}: Flower sampled {len(pairs)} clients, not the {self.sampled} the DP noise "
                             "and accountant are sized for (is the whole fleet connected?)")
        for _, fitins in pairs:
            fitins.config.update(self.train_config | {"round": r})
        self._asked = [proxy.node_id for proxy, _ in pairs]
        self.on_sample(len(pairs))
        return pairs

    def aggregate_fit(self, server_round: int, results: list[tuple[ClientProxy, FitRes]],
                      failures: list[Any]) -> tuple[Parameters | None, dict[str, Scalar]]:
        """The wrapped strategy's aggregate (results all carry SecAgg+'s unmasked mean); records the round."""
        r = self.offset + server_round
        results = sorted(results, key=lambda p: int(cast(int, p[1].metrics["agent-index"])))
        if self.dp.enabled and len(results) < len(self._asked):  # Flower's DP noise is sized for all it asked
            failures = failures or [f"{len(self._asked) - len(results)} of the clients asked dropped out"]
        # Poisson sampling: an EV that dropped out counts as one not sampled (the fixed-denominator mean and its
        # noise do not depend on who answered); with fixed-size sampling Flower's DP wrapper skips the round
        params, metrics = (self.strategy.aggregate_fit(server_round, results, [] if self.poisson else failures)
                           if results else (None, {}))
        released = None if params is None else {k: a.astype(d) for k, a, d in
                                                zip(self.keys, parameters_to_ndarrays(params), self.dtypes)}
        if released is not None and self.accountant is not None:
            self.accountant.compose(self.event)
        self._record(r, [ClientResult(p.node_id, cast(dict[str, float], dict(res.metrics)), None)
                         for p, res in results], failures, released)
        if released is None:
            return None, metrics
        self.global_weights = released
        return ndarrays_to_parameters(list(released.values())), metrics

    def _record(self, r: int, results: list[ClientResult], errors: list[Any],
                released: dict[str, np.ndarray] | None, why: str = "") -> None:
        answered = {res.node for res in results}
        tagged = {agent_of_reason(t): t for t in map(_reason, errors)}  # agent: its error reply's reason
        why = why or (f"dropped out of the round's SecAgg+ (an error or no reply within federation.round_timeout_s"
                      f" = {self.timeout:g} s)")
        agents = {n: self.rec.node_agent.get(n) for n in self._asked if n not in answered}  # known from earlier rounds
        failures = [ClientFailure(n, tagged.get(a, why) if a is not None else why, a) for n, a in agents.items()]
        self._recorded = r
        if not self.rec.finish_round(r, results, failures, time.perf_counter() - self._t_round, self._connected,
                                     released, self.global_weights, self.dims, self.privacy_spent()):
            raise all_failed(r, len(self._asked), failures)

    def privacy_spent(self) -> dict[str, float] | None:
        """(epsilon, delta) spent so far and the releases counted (``federation.dp``)."""
        return None if self.accountant is None else spent_record(self.accountant.get_privacy_spent())

    def evaluate(self, server_round: int, parameters: Parameters) -> tuple[float, dict[str, Scalar]] | None:
        """After each round: a round SecAgg+ halted (too few clients left to unmask) stops the run; every
        ``eval_every``-th round the global model on evaluation days."""
        if server_round == 0:
            return None
        r = self.offset + server_round
        if self._recorded != r and not self._asked:  # a Poisson sample too small for SecAgg+: none asked
            if self.accountant is not None:  # the round counts as a release
                self.accountant.compose(self.event)
            self._recorded = r
            self.rec.finish_round(r, [], [], time.perf_counter() - self._t_round, self._connected, None,
                                  self.global_weights, self.dims, self.privacy_spent(), skipped=True)
        if self._recorded != r:  # the workflow never reached aggregate_fit
            self._record(r, [], [], None, f"SecAgg+ halted the round: too few of the {len(self._asked)} clients "
                                          "asked took part to unmask the sum (see the nodes' logs)")
        mean = self.evaluator(r, lambda: dict(self.global_weights))
        return None if mean is None else (0.0, {"eval-mean-reward": mean})

    def configure_evaluate(self, server_round: int, parameters: Parameters, client_manager: ClientManager
                           ) -> list[Any]:
        return []  # the server evaluates (``evaluate``)

    def aggregate_evaluate(self, server_round: int, results: list[Any], failures: list[Any]
                           ) -> tuple[float | None, dict[str, Scalar]]:
        return None, {}


def _reason(error: Any) -> str:
    """The reason of a failure SecAgg+ hands ``aggregate_fit`` (an exception around Flower's ``Error``)."""
    inner = error.args[0] if isinstance(error, BaseException) and error.args else error
    return str(getattr(inner, "reason", inner))


def run_secagg(grid: Grid, context: Context, cfg: Config, rounds: int, strategy: SecAggRecorded) -> None:
    """``rounds`` rounds of Flower's DefaultWorkflow with the SecAgg+ fit workflow over ``strategy``."""
    sa = cfg.federation.secagg
    fit = SecAggPlusWorkflow(
        num_shares=sa.flower_num_shares(cfg.clients_per_round), reconstruction_threshold=sa.reconstruction_threshold,
        max_weight=1.0, clipping_range=sa.clipping_range, quantization_range=sa.quantization_range,
        timeout=cfg.federation.round_timeout_s)
    # the workflow reads num_shares after the strategy's sample: a neighbourhood count fits each round's cohort
    strategy.on_sample = lambda clients: setattr(fit, "num_shares", sa.flower_num_shares(clients))
    workflow = DefaultWorkflow(fit_workflow=fit)
    workflow(grid, LegacyContext(context, config=ServerConfig(num_rounds=rounds), strategy=strategy))


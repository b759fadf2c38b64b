"""Poisson client sampling (``federation.sampling: poisson``): each connected EV joins a round on its own,
with probability q = ``federation.fraction_train``, as the privacy accountant assumes (docs/model.md §6).

Flower's FedAvg asks a fixed number of nodes, drawn without replacement; its accountant can credit the
sampling only where it is Poisson sampling. These two subclasses of Flower's FedAvg (the Message API's and,
for SecAgg+, the legacy one) change which nodes are asked and nothing else; the average is Flower's.
Under DP one more step follows Flower's mean of the m replies: McMahan et al.'s fixed-denominator
estimator (ICLR 2018), the global model plus the sum of the m updates over the expected cohort qN, not
over m (:func:`fixed_denominator`). One EV more or less then moves the aggregate by at most C / (qN),
and Flower's noise of std sigma C / (qN) (``num_sampled_clients`` = qN) is the sampled Gaussian mechanism
the accountant composes. A round that samples fewer EVs than it can train with (none; under SecAgg+
fewer than 3) asks none and keeps the global model (:func:`too_few`); the accountant still counts it.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np
from flwr.app import ArrayRecord, ConfigRecord, Message, MetricRecord, RecordDict
from flwr.common import FitIns, FitRes, MessageType, Parameters, Scalar, ndarrays_to_parameters, parameters_to_ndarrays
from flwr.server.client_manager import ClientManager
from flwr.server.client_proxy import ClientProxy
from flwr.server.strategy import FedAvg as LegacyFedAvg
from flwr.serverapp import Grid
from flwr.serverapp.strategy import FedAvg

from fedcharge.federation.arrays import arrayrecord_to_weights, weights_to_arrayrecord


def poisson_sample(node_ids: Iterable[int], q: float, seed: int, server_round: int) -> list[int]:
    """The nodes a round asks: each of ``node_ids`` independently with probability ``q``, drawn from
    ``seed`` and the (global) round number, so a resumed run draws what it would have drawn."""
    nodes = sorted(node_ids)
    draws = np.random.default_rng([seed, server_round]).random(len(nodes))
    return [n for n, u in zip(nodes, draws) if u < q]


def too_few(sampled: Sequence[int], minimum: int) -> bool:
    """Whether a round's Poisson sample is too small to train with (``minimum``: 1; 3 under SecAgg+)."""
    return len(sampled) < minimum


def fixed_denominator(mean: Sequence[np.ndarray], start: Sequence[np.ndarray], replies: int,
                      expected: float) -> list[np.ndarray]:
    """Flower's mean of ``replies`` clients' weights as the fixed-denominator estimator: ``start`` (the global
    weights the round sent) plus the sum of the updates over the ``expected`` cohort qN instead of over
    ``replies``: start + (replies / expected) * (mean - start), each array in its own dtype."""
    scale = replies / expected
    return [(s + scale * (m - s)).astype(m.dtype) for m, s in zip(mean, start)]


class PoissonFedAvg(FedAvg):
    """Flower's FedAvg asking a Poisson sample of the connected nodes (:func:`poisson_sample`); under DP its
    mean is the fixed-denominator estimator over ``expected`` = qN (``expected`` None: Flower's mean)."""

    def __init__(self, *, q: float, seed: int, round_offset: int, minimum: int, expected: float | None,
                 **fedavg: object) -> None:
        super().__init__(fraction_train=q, **fedavg)  # type: ignore[arg-type]
        self.q, self.seed, self.offset, self.minimum, self.expected = q, seed, round_offset, minimum, expected
        self._start: dict[str, np.ndarray] = {}

    def configure_train(self, server_round: int, arrays: ArrayRecord, config: ConfigRecord, grid: Grid
                        ) -> Iterable[Message]:
        """Train messages to a Poisson sample of the connected nodes (none where it is :func:`too_few`)."""
        sampled = poisson_sample(grid.get_node_ids(), self.q, self.seed, self.offset + server_round)
        if too_few(sampled, self.minimum):
            return []
        self._start = arrayrecord_to_weights(arrays)
        config["server-round"] = server_round
        record = RecordDict({self.arrayrecord_key: arrays, self.configrecord_key: config})
        return self._construct_messages(record, sampled, MessageType.TRAIN)

    def aggregate_train(self, server_round: int, replies: Iterable[Message]
                        ) -> tuple[ArrayRecord | None, MetricRecord | None]:
        """Flower's FedAvg of the replies; under DP rescaled to the fixed denominator (:func:`fixed_denominator`)."""
        replies = list(replies)
        arrays, metrics = super().aggregate_train(server_round, replies)
        if arrays is None or self.expected is None:
            return arrays, metrics
        mean = arrayrecord_to_weights(arrays)
        valid = sum(not m.has_error() for m in replies)
        scaled = fixed_denominator(list(mean.values()), [self._start[k] for k in mean], valid, self.expected)
        return weights_to_arrayrecord(dict(zip(mean, scaled))), metrics


class LegacyPoissonFedAvg(LegacyFedAvg):
    """Flower's legacy FedAvg (SecAgg+'s workflow) asking a Poisson sample of the available clients; under DP
    its mean (SecAgg+'s unmasked one) is the fixed-denominator estimator over ``expected`` = qN."""

    def __init__(self, *, q: float, seed: int, round_offset: int, minimum: int, expected: float | None,
                 **fedavg: object) -> None:
        super().__init__(fraction_fit=q, **fedavg)  # type: ignore[arg-type]
        self.q, self.seed, self.offset, self.minimum, self.expected = q, seed, round_offset, minimum, expected
        self._start: list[np.ndarray] = []

    def configure_fit(self, server_round: int, parameters: Parameters, client_manager: ClientManager
                      ) -> list[tuple[ClientProxy, FitIns]]:
        """(client, FitIns) for a Poisson sample of the available clients (none where it is :func:`too_few`)."""
        clients = {c.node_id: c for c in client_manager.all().values()}
        sampled = poisson_sample(clients, self.q, self.seed, self.offset + server_round)
        if too_few(sampled, self.minimum):
            return []
        self._start = parameters_to_ndarrays(parameters)
        return [(clients[n], FitIns(parameters, {})) for n in sampled]

    def aggregate_fit(self, server_round: int, results: list[tuple[ClientProxy, FitRes]],
                      failures: list[tuple[ClientProxy, FitRes] | BaseException]
                      ) -> tuple[Parameters | None, dict[str, Scalar]]:
        """Flower's legacy FedAvg of the results; under DP rescaled to the fixed denominator."""
        params, metrics = super().aggregate_fit(server_round, results, failures)
        if params is None or self.expected is None:
            return params, metrics
        mean = parameters_to_ndarrays(params)
        return ndarrays_to_parameters(fixed_denominator(mean, self._start, len(results), self.expected)), metrics

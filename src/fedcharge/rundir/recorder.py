"""What a training run leaves in its directory, round by round (no Flower here: plain values in).

:class:`RunRecorder` writes run.json, metrics.csv, eval_metrics.csv, rounds.csv, the
checkpoints and TensorBoard events of :class:`~fedcharge.rundir.RunDir`; the ServerApp hands it
each round's client results (:class:`ClientResult`) and failures (:class:`ClientFailure`).
Column names and TensorBoard tags come from :mod:`fedcharge.metrics`. A metric the clients do
not share (``federation.share_metrics``, docs/model.md §6) is an empty cell in the tables and no
TensorBoard scalar.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from fedcharge import metrics as M
from fedcharge.agent_setup import num_agents, user_type_label
from fedcharge.config import Config, config_digest
from fedcharge.rundir import RunDir, sync_dirs_at_end
from fedcharge.rundir.background import Background
from fedcharge.rundir.layout import round_span


@dataclass
class ClientResult:
    """One client's reply of a round: its node, its MetricRecord as a dict, its uploaded weights
    (``None`` under secure aggregation: the server never sees one client's weights)."""

    node: int
    metrics: dict[str, float]
    weights: dict[str, np.ndarray] | None


@dataclass
class ClientFailure:
    """One client's failed round: its node, the reason Flower reported, its agent where the reply
    names it (else the agent that node played in an earlier reply of this run)."""

    node: int
    reason: str
    agent: int | None = None


class RunRecorder:
    """Everything a training run leaves in its :class:`RunDir`, updated after every round.

    ``resume``: continue the tables of an earlier run (rows of rounds after its last completed
    round are dropped: the resumed run re-does them). ``warn`` receives warnings (failed
    clients, TensorBoard unavailable).
    """

    def __init__(self, run_dir: RunDir, cfg: Config, resume: bool,
                 warn: Callable[[str], None] = logging.getLogger(__name__).warning) -> None:
        self.dir = run_dir
        self.cfg = cfg
        self.warn = warn
        run_dir.checkpoints.mkdir(parents=True, exist_ok=True)
        run_dir.state.path.mkdir(exist_ok=True)
        prev = run_dir.read_info() if resume else {}
        self.start_round = int(prev.get("rounds_completed", 0))
        self.prev_wall = float(prev.get("wall_time_s", 0.0))
        self.failures: list[dict[str, Any]] = list(prev.get("failures", []))
        self.t0 = time.time()
        self.node_agent: dict[int, int] = {}
        run_dir.write_config(cfg)
        keep = self.start_round if resume else None
        run_dir.start_csv(run_dir.metrics, M.METRIC_COLUMNS, keep)
        run_dir.start_csv(run_dir.eval_metrics, M.EVAL_COLUMNS, keep)
        run_dir.start_csv(run_dir.rounds, M.ROUND_COLUMNS, keep)
        self.last_eval: dict[str, Any] = dict(prev.get("last_eval", {}))
        self.privacy: dict[str, float] = dict((prev.get("privacy") or {}).get("spent") or {})
        self.rounds_completed = self.start_round
        self.status = "running"
        self.error = ""
        self._tb: Any = None
        self._background: Background | None = None
        self.write_info()

    # ------------------------------------------------------------------ off the critical path
    def submit(self, fn: Callable[..., Any], *args: Any) -> None:
        """Run ``fn(*args)`` (a round's :meth:`finish_round`, its evaluation) on the recorder's thread, after
        the jobs submitted before (:mod:`fedcharge.rundir.background`); raises a failed job's exception."""
        if self._background is None:
            self._background = Background()
        self._background.submit(fn, *args)

    def flush(self) -> None:
        """Wait until every submitted job has run (the run directory is up to date); raise a failed one's
        exception."""
        if self._background is not None:
            self._background.wait()

    @property
    def tb(self) -> Any:
        """The TensorBoard writer of the run (:class:`~fedcharge.rundir.tensorboard.ScalarWriter`; ``None``
        where TensorBoard is unavailable)."""
        if self._tb is None:
            try:
                from fedcharge.rundir.tensorboard import ScalarWriter  # tensorboard: keeps the CLI's start-up fast

                self._tb = ScalarWriter(self.dir.tb, purge_step=self.start_round + 1)
            except Exception as exc:  # pragma: no cover - tensorboard missing
                self.warn(f"TensorBoard disabled: {exc}")
                self._tb = False
        return self._tb or None

    def write_info(self) -> None:
        """(Re)write run.json: mode, agents, rounds completed, wall time (s), status, failures, the config."""
        cfg = self.cfg
        self.dir.write_info({
            "mode": cfg.federation.mode,
            "agents": [user_type_label(cfg, i) for i in range(num_agents(cfg))],
            "num_rounds": cfg.federation.num_rounds,
            "rounds_completed": self.rounds_completed,
            "wall_time_s": round(self.prev_wall + time.time() - self.t0, 3),
            "status": self.status,
            "status_detail": self.status_detail(),
            "error": self.error,
            "failures_count": len(self.failures),
            "failures": self.failures,
            "last_eval": self.last_eval,
            "weighting": cfg.federation.weighting,
            "shared_metrics": list(M.shared_keys(cfg.federation.share_metrics)),
            "fleet_size": cfg.fleet_size,
            "fraction_train": cfg.federation.fraction_train,
            "privacy": self.privacy_info(),
            "secure_aggregation": self.secagg_info(),
            # the resolved config the run trains (config.yaml's settings): --resume refuses an edited one
            "config_sha256": config_digest(cfg),
            "config": cfg.model_dump(mode="json"),
            "updated": time.strftime("%Y-%m-%dT%H:%M:%S"),
        })

    def privacy_info(self) -> dict[str, Any] | None:
        """run.json's ``privacy``: the DP settings and the (epsilon, delta) spent so far (None: no DP)."""
        dp = self.cfg.federation.dp
        if not dp.enabled:
            return None
        poisson = self.cfg.federation.sampling == "poisson"
        return {"mechanism": "client-side fixed clipping + Gaussian noise (Flower)"
                             + (", fixed-denominator mean" if poisson else ""),
                "accountant": "RDP (Flower's RdpAccountant over dp-accounting), client-level, add-or-remove-one",
                "sampling": "poisson" if poisson else "fixed (no credit for the sampling)",
                "sampling_probability": self.cfg.clients_per_round / self.cfg.num_nodes,
                "expected_clients_per_round": self.cfg.clients_per_round, "fleet_size": self.cfg.num_nodes,
                "noise_multiplier": dp.noise_multiplier, "clipping_norm": dp.clipping_norm,
                "rounds": self.cfg.federation.num_rounds,
                "target_delta": dp.delta, "max_epsilon": dp.max_epsilon, "spent": self.privacy or None}

    def secagg_info(self) -> dict[str, Any] | None:
        """run.json's ``secure_aggregation``: the SecAgg+ settings (None: the server saw each client's weights)."""
        sa = self.cfg.federation.secagg
        if not sa.enabled:
            return None
        return {"protocol": "SecAgg+ (Flower)", "num_shares": sa.num_shares,
                "reconstruction_threshold": sa.reconstruction_threshold, "clipping_range": sa.clipping_range,
                "quantization_range": sa.quantization_range,
                "max_error_per_weight": 2 * sa.clipping_range / sa.quantization_range}

    def status_detail(self) -> str:
        """The status in words: ``completed``, or ``completed with failures: ...`` naming the agents whose
        replies failed (run.json ``failures``, a resumed run's earlier ones included), or the status."""
        if self.status != "completed" or not self.failures:
            return self.status
        per: dict[str, list[int]] = {}
        for f in self.failures:
            per.setdefault("unknown agent" if f.get("agent") is None else f"agent {f['agent']}", []).append(f["round"])
        parts = [f"{who} in {len(rs)} round(s) ({round_span(rs)})" for who, rs in sorted(per.items())]
        return f"completed with failures: {len(self.failures)} failed client replies: " + ", ".join(parts)

    def save_global(self, server_round: int, weights: dict[str, np.ndarray], dims: dict[str, Any]) -> None:
        """Checkpoint the global model after ``server_round`` (0: the initial model)."""
        self.dir.save_global(server_round, weights, dims)

    def record_round(self, server_round: int, results: Sequence[ClientResult], failures: Sequence[ClientFailure],
                     wall_s: float, connected: set[int] | None = None, aggregated: bool = True,
                     privacy: dict[str, float] | None = None) -> None:
        """One round: a metrics.csv row per client, each upload, a rounds.csv row, TensorBoard.

        ``connected``: the nodes connected when the round was sampled; an agent neither asked nor
        connected (its node is gone) fails the round, one not sampled does not (None: every connected
        node was asked). ``aggregated``: whether Flower released a new global model; ``privacy``:
        (epsilon, delta, releases) spent so far (``federation.dp``)."""
        label = lambda i: user_type_label(self.cfg, i)  # noqa: E731
        rows: list[list[Any]] = []
        infos: list[dict[str, float]] = []
        for res in results:
            i = int(res.metrics[M.AGENT_INDEX])
            self.node_agent[res.node] = i
            if res.weights is not None:
                self.dir.save_agent(i, res.weights)
            info = {m.key: float(res.metrics[m.key]) for m in M.CLIENT_METRICS if m.key in res.metrics}
            infos.append(info | {"agent": i})
            rows.append([server_round, i, label(i), "ok"] + [info.get(m.key, "") for m in M.CLIENT_METRICS])
        failures = list(failures)
        for fail in failures:
            if fail.agent is not None:
                self.node_agent[fail.node] = fail.agent
        seen = {res.metrics[M.AGENT_INDEX] for res in results} | {self.node_agent.get(f.node) for f in failures}
        gone = {a: n for n, a in self.node_agent.items()  # its node was not asked: not connected
                if a not in seen and (connected is None or n not in connected)}
        failures += [ClientFailure(n, "its node is not connected to the SuperLink (not asked this round)", a)
                     for a, n in sorted(gone.items())]
        for fail in failures:
            agent = fail.agent if fail.agent is not None else self.node_agent.get(fail.node)
            self.failures.append({"round": server_round, "node_id": int(fail.node), "agent": agent,
                                  "reason": fail.reason[-500:]})
            self.warn(f"round {server_round}: agent {agent} (node {fail.node}) failed: {fail.reason[-300:]}")
            rows.append([server_round, "" if agent is None else agent, "" if agent is None else label(agent),
                         "failed"] + [""] * len(M.CLIENT_METRICS))
        rows.sort(key=lambda r: (r[1] == "", r[1]))
        self.dir.append_csv(self.dir.metrics, rows)
        mean_reward = _mean(infos, M.REWARD.key)
        tt = [x[M.TRAIN_TIME.key] for x in infos if M.TRAIN_TIME.key in x]
        st = [x[M.STATE_TIME.key] for x in infos if M.STATE_TIME.key in x]
        self.dir.append_csv(self.dir.rounds, [[server_round, round(wall_s, 5),
                                               round(max(tt), 5) if tt else "",
                                               round(float(np.mean(tt)), 5) if tt else "",
                                               round(float(np.mean(st)), 5) if st else "",
                                               len(results), len(failures), mean_reward, int(aggregated),
                                               "" if privacy is None else round(privacy["epsilon"], 6),
                                               " ".join(str(x["agent"]) for x in infos)]])
        if privacy is not None:
            self.privacy = dict(privacy)
        tb = self.tb
        if tb is not None:
            for x in infos:
                for m in M.CLIENT_METRICS:
                    if m.tag is not None and m.key in x:
                        tb.add_scalar(M.agent_tag(int(x["agent"]), label(int(x["agent"])), m), x[m.key], server_round)
            if infos:
                for m in M.REWARDS:
                    if all(m.key in x for x in infos):
                        tb.add_scalar(M.global_mean_tag(m), _mean(infos, m.key), server_round)
            tb.add_scalar("time/round_s", wall_s, server_round)
            tb.add_scalar("faults/failed_clients", len(failures), server_round)
            tb.flush()

    def record_eval(self, server_round: int, rows: list[dict[str, Any]]) -> None:
        """One server-side evaluation: a row per policy and user type (keys :data:`EVAL_COLUMNS`)."""
        self.dir.append_csv(self.dir.eval_metrics, [[server_round] + [r[c] for c in M.EVAL_COLUMNS[1:]] for r in rows])
        mean = float(np.mean([r[M.REWARD.column] for r in rows]))
        self.last_eval = {"round": server_round, "mean_reward": mean}
        tb = self.tb
        if tb is not None:
            for r in rows:
                tb.add_scalar(M.eval_tag(r["policy"], r["user_type"]), r[M.REWARD.column], server_round)
            tb.add_scalar("eval/mean_reward", mean, server_round)
            tb.flush()
        self.write_info()

    def finish_round(self, server_round: int, results: Sequence[ClientResult], failures: Sequence[ClientFailure],
                     wall_s: float, connected: set[int] | None, released: dict[str, np.ndarray] | None,
                     previous: dict[str, np.ndarray], dims: dict[str, Any],
                     privacy: dict[str, float] | None = None, skipped: bool = False) -> bool:
        """A round as the ServerApp ends it: :meth:`record_round`, the global model checkpointed (the one
        Flower ``released``, else the ``previous`` one stays) and the round marked done, with one flush of
        the files' directories. Returns False (and marks nothing done) where no client replied, unless the
        round was ``skipped``: it asked none (a Poisson sample too small to train with, ``federation.sampling``)."""
        with sync_dirs_at_end():
            if not results and not skipped:
                self.record_round(server_round, results, failures, wall_s, connected)
                return False
            self.record_round(server_round, results, failures, wall_s, connected, aggregated=released is not None,
                              privacy=privacy)
            self.save_global(server_round, released if released is not None else previous, dims)
            self.round_done(server_round)
        return True

    def round_done(self, server_round: int) -> None:
        """Mark ``server_round`` completed in run.json."""
        self.rounds_completed = server_round
        self.write_info()

    def close(self, status: str, error: str = "") -> None:
        """Final run.json (``completed`` | ``failed`` | ``interrupted``) and close TensorBoard, once the
        submitted jobs have run (a failed one's exception: :meth:`flush` raises it, this does not)."""
        if self._background is not None:
            self._background.close()
        self.status, self.error = status, error
        self.write_info()
        if status == "completed" and self.failures:
            self.warn(f"run {self.status_detail()} (run.json: failures)")
        if self._tb:
            self._tb.close()


def _mean(infos: Sequence[dict[str, float]], key: str) -> float:
    """The mean of ``key`` over the clients' metrics (NaN where none shared it)."""
    vals = [x[key] for x in infos if key in x]
    return float(np.mean(vals)) if vals else float("nan")

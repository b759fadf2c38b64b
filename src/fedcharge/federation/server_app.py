"""Flower ServerApp: FedAvg over the EV agents (paper Algorithm 1, the server part).

Flower's own :class:`flwr.serverapp.strategy.FedAvg` does the averaging. Equal weights (the paper)
are FedAvg weighting by the constant MetricRecord key ``weight``; ``weighting: samples`` weights by
``num-examples`` (the transitions an agent collected in the round). The subclass only adds
bookkeeping around FedAvg's hooks: the global round number (``--resume``), the per-client records
(metrics.csv, each agent's upload), failure counting, and a clear error when every client failed.

Run configuration (``[tool.flwr.app.config]`` / ``flwr run --run-config``; empty under
``run_simulation``, hence the defaults of :class:`~fedcharge.federation.task.RunSettings`):
``config-path``, ``out-dir``, ``num-server-rounds`` (0: the config's), ``mode`` ("": the config's),
``resume``, ``state-store`` (file | context), ``fail-agent``.
"""

from __future__ import annotations

import csv
import json
import os
import time
from collections.abc import Iterable
from logging import ERROR, INFO, WARNING
from pathlib import Path
from typing import Any

import numpy as np
from flwr.app import ArrayRecord, ConfigRecord, Context, Message, MetricRecord
from flwr.serverapp import Grid, ServerApp
from flwr.serverapp.strategy import FedAvg

from fedcharge.config import Config
from fedcharge.federation.checkpoint import load_weights, read_run_info, save_weights
from fedcharge.federation.task import (
    FAIL_ENV,
    FederationError,
    RunSettings,
    agent_user_type,
    arrayrecord_to_weights,
    cfg_to_text,
    new_agent,
    num_agents,
    resolve_config,
    user_type_label,
    weights_to_arrayrecord,
)

try:  # Flower's logger (falls back to logging)
    from flwr.common.logger import log
except ImportError:  # pragma: no cover
    import logging

    def log(level: int, msg: str, *args: Any) -> None:
        logging.getLogger("fedcharge").log(level, msg, *args)


METRIC_COLUMNS = [
    "round", "agent", "user_type", "status", "reward", "reward_price", "reward_anxiety",
    "reward_departure", "steps", "critic_loss", "actor_loss", "alpha", "train_time", "state_time",
]
EVAL_COLUMNS = ["round", "policy", "agent", "user_type", "reward", "reward_price", "reward_anxiety",
                "reward_departure", "steps", "sessions"]
ROUND_COLUMNS = ["round", "wall_s", "train_time_max", "train_time_mean", "state_time_mean", "ok", "failed",
                 "mean_reward"]


def _write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2))
    os.replace(tmp, path)


def _truncate_csv(path: Path, max_round: int) -> None:
    """Drop rows of rounds > max_round (a resumed run re-does them)."""
    if not path.is_file():
        return
    with path.open(newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        return
    head, body = rows[0], rows[1:]
    keep = [r for r in body if r and int(r[0]) <= max_round]
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(head)
        w.writerows(keep)


class RunRecorder:
    """Everything a run leaves in its directory (see :mod:`fedcharge.federation.checkpoint`)."""

    def __init__(self, out_dir: Path, cfg: Config, resume: bool) -> None:
        self.dir = Path(out_dir)
        self.cfg = cfg
        self.ckpt = self.dir / "checkpoints"
        self.ckpt.mkdir(parents=True, exist_ok=True)
        (self.dir / "state").mkdir(exist_ok=True)
        prev = read_run_info(self.dir) if resume else {}
        self.start_round = int(prev.get("rounds_completed", 0))
        self.prev_wall = float(prev.get("wall_time_s", 0.0))
        self.failures: list[dict[str, Any]] = list(prev.get("failures", []))
        self.t0 = time.time()
        self.node_agent: dict[int, int] = {}
        (self.dir / "config.yaml").write_text(cfg.to_yaml())
        for name, cols in (("metrics.csv", METRIC_COLUMNS), ("eval_metrics.csv", EVAL_COLUMNS),
                           ("rounds.csv", ROUND_COLUMNS)):
            p = self.dir / name
            if resume and p.is_file():
                _truncate_csv(p, self.start_round)
            else:
                with p.open("w", newline="") as f:
                    csv.writer(f).writerow(cols)
        self.last_eval: dict[str, Any] = dict(prev.get("last_eval", {}))
        self.rounds_completed = self.start_round
        self.status = "running"
        self.error = ""
        self._tb = None
        self.write_info()

    # ------------------------------------------------------------------ tensorboard
    @property
    def tb(self):
        if self._tb is None:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self._tb = SummaryWriter(str(self.dir / "tb"), purge_step=self.start_round + 1)
            except Exception as exc:  # pragma: no cover - tensorboard missing
                log(WARNING, "TensorBoard disabled: %s", exc)
                self._tb = False
        return self._tb or None

    # ------------------------------------------------------------------ files
    def write_info(self) -> None:
        cfg = self.cfg
        _write_json_atomic(
            self.dir / "run.json",
            {
                "mode": cfg.federation.mode,
                "agents": [user_type_label(cfg, i) for i in range(num_agents(cfg))],
                "num_rounds": cfg.federation.num_rounds,
                "rounds_completed": self.rounds_completed,
                "wall_time_s": round(self.prev_wall + time.time() - self.t0, 3),
                "status": self.status,
                "error": self.error,
                "failures_count": len(self.failures),
                "failures": self.failures,
                "last_eval": self.last_eval,
                "weighting": cfg.federation.weighting,
                "updated": time.strftime("%Y-%m-%dT%H:%M:%S"),
            },
        )

    def _append(self, name: str, rows: list[list[Any]]) -> None:
        with (self.dir / name).open("a", newline="") as f:
            csv.writer(f).writerows(rows)

    def save_global(self, server_round: int, weights: dict[str, np.ndarray]) -> None:
        save_weights(self.ckpt / f"global_round_{server_round:04d}.npz", weights)
        save_weights(self.ckpt / "global_latest.npz", weights)

    def record_round(self, server_round: int, valid: list[Message], errors: list[Message], wall_s: float) -> list[dict]:
        rows, infos = [], []
        for msg in valid:
            m = next(iter(msg.content.metric_records.values()))
            i = int(m["agent-index"])
            self.node_agent[msg.metadata.src_node_id] = i
            arrays = next(iter(msg.content.array_records.values()))
            save_weights(self.ckpt / f"agent_{i}_latest.npz", arrayrecord_to_weights(arrays))
            info = {k: float(m[k]) for k in ("reward", "reward_price", "reward_anxiety", "reward_departure", "steps",
                                             "critic_loss", "actor_loss", "alpha", "train-time", "state-time")}
            info["agent"] = i
            infos.append(info)
            rows.append([server_round, i, user_type_label(self.cfg, i), "ok"] + [
                info[k] for k in ("reward", "reward_price", "reward_anxiety", "reward_departure", "steps",
                                  "critic_loss", "actor_loss", "alpha", "train-time", "state-time")])
        for msg in errors:
            node = msg.metadata.src_node_id
            agent = self.node_agent.get(node)
            reason = msg.error.reason if msg.has_error() else "unknown"
            self.failures.append({"round": server_round, "node_id": int(node), "agent": agent, "reason": reason[-500:]})
            log(WARNING, "round %d: agent %s (node %d) failed: %s", server_round, agent, node, reason[-300:])
            rows.append([server_round, "" if agent is None else agent,
                         "" if agent is None else user_type_label(self.cfg, agent), "failed"] + [""] * 10)
        rows.sort(key=lambda r: (r[1] == "", r[1]))
        self._append("metrics.csv", rows)
        mean_reward = float(np.mean([x["reward"] for x in infos])) if infos else float("nan")
        tt = [x["train-time"] for x in infos] or [0.0]
        st = [x["state-time"] for x in infos] or [0.0]
        self._append("rounds.csv", [[server_round, round(wall_s, 5), round(max(tt), 5), round(float(np.mean(tt)), 5),
                                     round(float(np.mean(st)), 5), len(valid), len(errors), mean_reward]])
        tb = self.tb
        if tb is not None:
            for x in infos:
                tag = f"train/agent_{x['agent']}_{user_type_label(self.cfg, x['agent'])}"
                for k in ("reward", "reward_price", "reward_anxiety", "reward_departure", "critic_loss", "actor_loss",
                          "alpha"):
                    tb.add_scalar(f"{tag}/{k}", x[k], server_round)
            if infos:
                for k in ("reward", "reward_price", "reward_anxiety", "reward_departure"):
                    tb.add_scalar(f"train/global_mean/{k}", float(np.mean([x[k] for x in infos])), server_round)
            tb.add_scalar("time/round_s", wall_s, server_round)
            tb.add_scalar("faults/failed_clients", len(errors), server_round)
            tb.flush()
        return infos

    def record_eval(self, server_round: int, rows: list[dict[str, Any]]) -> None:
        self._append("eval_metrics.csv", [[server_round] + [r[c] for c in EVAL_COLUMNS[1:]] for r in rows])
        mean = float(np.mean([r["reward"] for r in rows]))
        self.last_eval = {"round": server_round, "mean_reward": mean}
        tb = self.tb
        if tb is not None:
            for r in rows:
                tb.add_scalar(f"eval/{r['policy']}_{r['user_type']}/reward", r["reward"], server_round)
            tb.add_scalar("eval/mean_reward", mean, server_round)
            tb.flush()

    def close(self, status: str, error: str = "") -> None:
        self.status, self.error = status, error
        self.write_info()
        if self._tb:
            self._tb.close()


class FedChargeAvg(FedAvg):
    """FedAvg plus the run's bookkeeping (global round numbers, per-client records, faults)."""

    def __init__(self, cfg: Config, recorder: RunRecorder, extra_config: dict[str, Any]) -> None:
        n = num_agents(cfg)
        super().__init__(
            fraction_train=1.0,
            fraction_evaluate=0.0,  # evaluation runs on the server (evaluate_fn), on evaluation days
            min_train_nodes=n,
            min_available_nodes=n,
            min_evaluate_nodes=0,
            weighted_by_key="num-examples" if cfg.federation.weighting == "samples" else "weight",
        )
        self.cfg = cfg
        self.rec = recorder
        self.offset = recorder.start_round
        self.extra = extra_config
        self._t_round = time.perf_counter()

    def configure_train(self, server_round: int, arrays: ArrayRecord, config: ConfigRecord, grid: Grid
                        ) -> Iterable[Message]:
        self._t_round = time.perf_counter()
        for k, v in self.extra.items():
            config[k] = v
        config["round"] = self.offset + server_round
        return super().configure_train(server_round, arrays, config, grid)

    def aggregate_train(self, server_round: int, replies: Iterable[Message]
                        ) -> tuple[ArrayRecord | None, MetricRecord | None]:
        replies = list(replies)
        r = self.offset + server_round
        valid = [m for m in replies if not m.has_error()]
        errors = [m for m in replies if m.has_error()]
        arrays, metrics = (super().aggregate_train(server_round, replies) if valid else (None, None))
        wall = time.perf_counter() - self._t_round
        self.rec.record_round(r, valid, errors, wall)
        if arrays is None or len(arrays) == 0:
            reasons = "; ".join(m.error.reason[-200:] for m in errors) or "no replies (timeout?)"
            raise FederationError(f"round {r}: all {len(replies)} clients failed, stopping the run: {reasons}")
        self.rec.save_global(r, arrayrecord_to_weights(arrays))
        self.rec.rounds_completed = r
        self.rec.write_info()
        return arrays, metrics


def make_evaluate_fn(cfg: Config, recorder: RunRecorder, offset: int):
    """Server-side evaluation every ``eval_every`` rounds: deterministic policy, evaluation days."""
    from fedcharge.federation.task import get_env
    from fedcharge.learner import run_episodes

    K = cfg.federation.eval_every
    total = cfg.federation.num_rounds
    n_sessions = cfg.federation.eval_sessions
    types = list(dict.fromkeys(cfg.federation.agents))
    policy_agent = None

    def evaluate(server_round: int, arrays: ArrayRecord) -> MetricRecord | None:
        nonlocal policy_agent
        r = offset + server_round
        if server_round == 0 or K <= 0 or not (r % K == 0 or r == total):
            return None
        if policy_agent is None:
            policy_agent = new_agent(cfg, seed=cfg.federation.seed)
        jobs: list[tuple[str, Any, str]] = []  # (policy, agent index, user type)
        if cfg.federation.mode == "local":
            for i in range(num_agents(cfg)):
                jobs.append((f"agent_{i}", i, agent_user_type(cfg, i)))
        else:
            jobs = [("global", "", t) for t in types]
        rows = []
        global_w = arrayrecord_to_weights(arrays) if cfg.federation.mode != "local" else None
        for policy, idx, utype in jobs:
            try:
                w = global_w if global_w is not None else load_weights(recorder.dir, int(idx))
            except FileNotFoundError:
                continue  # that agent has not completed a round yet
            policy_agent.set_weights(w)
            env = get_env(cfg, utype, "eval")
            rng = np.random.default_rng([cfg.evaluation.seed, types.index(utype)])
            stats = run_episodes(policy_agent, env, n_sessions, rng, deterministic=True, store=False)
            rows.append({
                "policy": policy, "agent": idx, "user_type": utype,
                "reward": float(np.mean([s.reward for s in stats])),
                "reward_price": float(np.mean([s.reward_price for s in stats])),
                "reward_anxiety": float(np.mean([s.reward_anxiety for s in stats])),
                "reward_departure": float(np.mean([s.reward_departure for s in stats])),
                "steps": float(np.mean([s.steps for s in stats])),
                "sessions": n_sessions,
            })
        if not rows:
            return None
        recorder.record_eval(r, rows)
        recorder.write_info()
        return MetricRecord({"eval-mean-reward": float(np.mean([x["reward"] for x in rows]))})

    return evaluate


def run_server(grid: Grid, settings: RunSettings) -> None:
    """The whole server side of a run (also used directly by the embedded runtime)."""
    from fedcharge.learner import set_num_threads

    out = Path(settings.out_dir)
    cfg = resolve_config(settings)
    set_num_threads(cfg.sac.num_threads)
    out.mkdir(parents=True, exist_ok=True)
    recorder = RunRecorder(out, cfg, resume=settings.resume)
    try:
        remaining = cfg.federation.num_rounds - recorder.start_round
        if remaining <= 0:
            log(INFO, "fedcharge: %d rounds already completed, nothing to do", recorder.start_round)
            recorder.close("completed")
            return
        if recorder.start_round > 0:
            initial = load_weights(out, "global")
            log(INFO, "fedcharge: resuming after round %d", recorder.start_round)
        else:
            initial = new_agent(cfg, seed=cfg.federation.seed).get_weights()
            recorder.save_global(0, initial)
        fail_spec = ",".join(s for s in (settings.fail_spec, os.environ.get(FAIL_ENV, "")) if s)
        extra = {
            "cfg-yaml": cfg_to_text(cfg),
            "state-dir": str((out / "state").resolve()),
            "state-store": settings.state_store,
            "fail-agent": fail_spec,
        }
        strategy = FedChargeAvg(cfg, recorder, extra)
        strategy.start(
            grid=grid,
            initial_arrays=weights_to_arrayrecord(initial),
            num_rounds=remaining,
            timeout=3600,
            evaluate_fn=make_evaluate_fn(cfg, recorder, recorder.start_round),
        )
        recorder.close("completed")
    except BaseException as exc:
        msg = f"{type(exc).__name__}: {exc}"
        log(ERROR, "fedcharge: run failed: %s", msg)
        recorder.close("interrupted" if isinstance(exc, KeyboardInterrupt) else "failed", msg)
        raise


app = ServerApp()


@app.main()
def main(grid: Grid, context: Context) -> None:
    run_server(grid, RunSettings.from_run_config(context.run_config))


def make_server_app(settings: RunSettings) -> ServerApp:
    """A ServerApp bound to given settings (``run_simulation`` passes no run_config)."""
    bound = ServerApp()

    @bound.main()
    def _main(grid: Grid, context: Context) -> None:
        rc = dict(context.run_config or {})
        run_server(grid, RunSettings.from_run_config(rc) if rc else settings)

    return bound

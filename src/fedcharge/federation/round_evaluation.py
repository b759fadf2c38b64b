"""Evaluation during training: the policies of a run on evaluation days, every ``eval_every`` rounds.

Deterministic actions, ``federation.eval_sessions`` episodes per user type of the run's agents
(seeded ``[evaluation.seed, type index]``, so every evaluation sees the same sessions); one
row per policy and user type goes to eval_metrics.csv through the :class:`RunRecorder`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from fedcharge import metrics as M
from fedcharge.agent_setup import RunResources, num_agents, user_type_label
from fedcharge.rundir.recorder import RunRecorder

if TYPE_CHECKING:  # jax-backed; imported where used
    from fedcharge.learner.sac import SACAgent


class RoundEvaluator:
    """Evaluates the global model (``local`` mode: each agent's own upload) after a round."""

    def __init__(self, run: RunResources, recorder: RunRecorder) -> None:
        self.run, self.recorder = run, recorder
        self._policy: SACAgent | None = None

    def due(self, server_round: int) -> bool:
        """Whether ``server_round`` is an evaluation round (every ``eval_every``, and the last)."""
        fed = self.run.cfg.federation
        return fed.eval_every > 0 and (server_round % fed.eval_every == 0 or server_round == fed.num_rounds)

    def __call__(self, server_round: int, global_weights: Callable[[], dict[str, np.ndarray]]) -> float | None:
        """Evaluate after ``server_round`` if due; record the rows and return the mean reward
        over them (``None``: not due, or no policy to evaluate yet)."""
        if not self.due(server_round):
            return None
        from fedcharge.learner import run_episodes  # jax: keeps the CLI's start-up fast

        cfg = self.run.cfg
        types = list(dict.fromkeys(cfg.federation.agents))
        self._policy = self._policy or self.run.new_agent(seed=cfg.federation.seed)
        if cfg.federation.mode == "local":
            jobs: list[tuple[str, Any, str]] = [(f"agent_{i}", i, user_type_label(cfg, i))
                                                for i in range(num_agents(cfg))]
        else:
            jobs = [("global", "", t) for t in types]
        rows = []
        for name, idx, utype in jobs:
            try:
                self._policy.set_weights(self.recorder.dir.load_weights(int(idx)) if name != "global"
                                         else global_weights())
            except FileNotFoundError:
                continue  # that agent has not completed a round yet
            rng = np.random.default_rng([cfg.evaluation.seed, types.index(utype)])
            n = cfg.federation.eval_sessions
            stats = run_episodes(self._policy, self.run.env(utype, "eval"), n, rng, deterministic=True, store=False)
            rows.append({"policy": name, "agent": idx, "user_type": utype, "sessions": n}
                        | {m.column: float(np.mean([getattr(s, m.key) for s in stats])) for m in M.EVAL_METRICS})
        if not rows:
            return None
        self.recorder.record_eval(server_round, rows)
        return float(np.mean([x[M.REWARD.column] for x in rows]))

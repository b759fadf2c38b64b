"""Flower ServerApp: FedAvg over the EV agents (paper Algorithm 1, the server part).

:func:`run_server` is the whole server side of a run: the run directory and its recorder, the initial
(or, with ``--resume``, the last) global model, then Flower's FedAvg with the run's recording
(:mod:`fedcharge.federation.strategy`) or, under ``federation.secagg``, Flower's SecAgg+ workflow
(:mod:`fedcharge.federation.secagg`), until the last round, a failure, an interrupt or the privacy
budget's end.

Run configuration (``[tool.flwr.app.config]`` / ``flwr run --run-config``; empty under
``run_simulation``): see :class:`~fedcharge.federation.run_settings.RunSettings`.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from logging import ERROR, INFO, WARNING
from pathlib import Path
from typing import Any

from flwr.app import ConfigRecord, Context
from flwr.common.logger import log
from flwr.serverapp import Grid, ServerApp
from flwr.serverapp.exception import PrivacyBudgetExhausted

from fedcharge.agent_setup import RunResources
from fedcharge.config import Config
from fedcharge.federation import secagg, server_thread
from fedcharge.federation.arrays import weights_to_arrayrecord
from fedcharge.federation.privacy import accountant
from fedcharge.federation.round_evaluation import RoundEvaluator
from fedcharge.federation.run_settings import RunSettings
from fedcharge.federation.strategy import RecordedStrategy, evaluate_fn, fedavg, with_privacy
from fedcharge.learner.runtime import configure
from fedcharge.rundir import RunDir
from fedcharge.rundir.initial_model import INITIAL_ALPHA, load_initial_model, start_model, start_temperature
from fedcharge.rundir.recorder import RunRecorder


def run_server(grid: Grid, context: Context, settings: RunSettings, cfg: Config | None = None) -> None:
    """The whole server side of a run: ``cfg`` (default: resolved from ``settings``) into ``settings.out_dir``."""
    cfg = cfg if cfg is not None else settings.resolve_config()
    run, out = RunResources(cfg), RunDir(Path(settings.out_dir))
    configure(cfg.sac.num_threads, cfg.sac.compile_cache, out.path)
    out.path.mkdir(parents=True, exist_ok=True)
    recorder = RunRecorder(out, cfg, resume=settings.resume, warn=lambda s: log(WARNING, "%s", s))
    try:
        remaining = cfg.federation.num_rounds - recorder.start_round
        if remaining <= 0:
            log(INFO, "fedcharge: %d rounds already completed, nothing to do", recorder.start_round)
            recorder.close("completed")
            return
        agent = run.new_agent(seed=cfg.federation.seed)
        start = start_model(cfg, out.path)  # fresh networks, or the model the run starts from (its pretraining, ...)
        if recorder.start_round > 0:
            initial = out.load_weights("global", recorder.start_round)
            log(INFO, "fedcharge: resuming after round %d", recorder.start_round)
        else:
            initial = agent.get_weights() if start is None else load_initial_model(start, agent.weight_shapes())
            recorder.save_global(0, initial, agent.dims())
        train_config = ConfigRecord({"cfg-yaml": cfg.to_yaml(), "state-dir": str(out.state.path.resolve()),
                                     "state-store": settings.state_store})
        if start is not None and (alpha := start_temperature(start)) is not None:
            train_config[INITIAL_ALPHA] = alpha  # a fresh agent starts at the temperature its model was trained at
        evaluator = RoundEvaluator(run, recorder)
        ledger = accountant(cfg, releases=int(recorder.privacy.get("releases", 0)))  # --resume: the rounds before
        try:
            if cfg.federation.secagg.enabled:
                secagg.run_secagg(grid, context, cfg, remaining, secagg.SecAggRecorded(
                    cfg, recorder, grid, initial, agent.dims(), dict(train_config), evaluator, ledger))
            else:
                base = fedavg(cfg, recorder.start_round)
                strategy = with_privacy(cfg, base, ledger)
                poisson = cfg.federation.sampling == "poisson"  # Flower's wrapper cannot account a varying cohort
                RecordedStrategy(strategy, cfg, recorder, agent.dims(), base.min_available_nodes,
                                 ledger if poisson else None).start(
                    grid=grid, initial_arrays=weights_to_arrayrecord(initial), num_rounds=remaining,
                    timeout=cfg.federation.round_timeout_s, train_config=train_config,
                    evaluate_fn=evaluate_fn(evaluator))
        except PrivacyBudgetExhausted as exc:  # a planned end: the next round would spend too much
            recorder.flush()
            log(WARNING, "fedcharge: stopped after round %d: %s", recorder.rounds_completed, exc)
            recorder.close("completed", f"stopped after round {recorder.rounds_completed}: the next round would "
                                        f"exceed federation.dp.max_epsilon ({exc})")
            return
        recorder.flush()  # the last round's files (a failure to write them fails the run)
        recorder.close("completed")
    except BaseException as exc:
        stopped = isinstance(exc, (KeyboardInterrupt, server_thread.ServerStopped))
        msg = "interrupted" if stopped else f"{type(exc).__name__}: {exc}"
        log(INFO if stopped else ERROR, "fedcharge: run %s", msg if stopped else f"failed: {msg}")
        with contextlib.suppress(OSError):  # a full disk: the runtime marks run.json where it can
            recorder.close("interrupted" if stopped else "failed", msg)
        raise


def make_server_app(settings: RunSettings, cfg: Config | None = None,
                    on_grid: Callable[[Grid], Any] | None = None) -> ServerApp:
    """A ServerApp bound to ``settings`` and an already parsed ``cfg`` (``run_simulation`` passes
    no run_config; a non-empty run_config takes precedence); ``on_grid`` is called with the grid first."""
    bound = ServerApp()

    @bound.main()
    def _main(grid: Grid, context: Context) -> None:
        rc = dict(context.run_config or {})
        if on_grid is not None:  # the embedded runtime's tuning of Flower's in-memory grid (launch/patches.py)
            on_grid(grid)
        with server_thread.server_thread():  # SIGINT / SIGTERM stop this thread (fedcharge.launch.training)
            if rc:
                run_server(grid, context, RunSettings.from_run_config(rc))
            else:
                run_server(grid, context, settings, cfg)

    return bound


app = make_server_app(RunSettings())

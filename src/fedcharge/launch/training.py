"""``fedcharge train``'s :func:`train`: a run directory trained with one of the runtimes of
:mod:`fedcharge.launch.runtime`, and what happens around it.

On SIGINT / SIGTERM (:meth:`~fedcharge.launch.supervisor.ProcessSupervisor.signals`) the ServerApp's
thread is stopped (it records the run as ``interrupted`` with its last completed round), Ray and any
SuperLink are shut down, every child process ended (the run's
:class:`~fedcharge.launch.supervisor.ProcessSupervisor`), and
:class:`~fedcharge.launch.supervisor.RunInterrupted` raised: within seconds. The run directory is
locked (:class:`~fedcharge.rundir.RunLock`) for the run's duration; ``--resume`` starts from the
newest round whose global checkpoint and agent states read back intact
(:func:`fedcharge.rundir.resume.resume_round`).

Progress: :class:`fedcharge.launch.progress.TrainingProgress` polls ``DIR/rounds.csv``.
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fedcharge import metrics as M
from fedcharge.agent_setup import RunResources, num_agents
from fedcharge.config import Config, pretrain_config
from fedcharge.federation.run_settings import FederationError, RunSettings
from fedcharge.launch.patches import ray_keeps_our_sigterm
from fedcharge.launch.progress import TrainingProgress
from fedcharge.launch.runtime import apply_quiet_env, preload, quiet_flower, run_simulation, run_superlink
from fedcharge.launch.supervisor import ProcessSupervisor, RunInterrupted, cancel_abort_timer, from_ray_sigterm
from fedcharge.rundir import RunDir, RunDirBusyError
from fedcharge.rundir.resume import check_resumable, resume_round

if TYPE_CHECKING:  # flwr: imported where used (keeps the CLI's start-up fast)
    from flwr.clientapp import ClientApp


def train(
    cfg: Config,
    out_dir: str | os.PathLike[str],
    *,
    resume: bool = False,
    runtime: str = "simulation",
    progress: bool = True,
    console: Any = None,
    state_store: str = "file",
    app_dir: str | os.PathLike[str] | None = None,
    client_app: "ClientApp | None" = None,
    overwrite: bool = False,
    pretrain_only: bool = False,
) -> dict[str, Any]:
    """Train ``cfg`` (mode, agents, rounds from ``cfg.federation``) into ``out_dir``; returns run.json.

    ``resume``: continue the run in ``out_dir`` from its last completed round (its config.yaml is
    used; ``cfg.federation.num_rounds`` may extend it). ``client_app``: the ClientApp the
    simulation runs (default :data:`fedcharge.federation.client_app.app`; ``runtime="superlink"``
    runs the Flower app of ``app_dir``, default the installed package's own,
    :func:`~fedcharge.launch.runtime.flower_app_dir`). A directory that already holds a run is refused
    (:class:`~fedcharge.rundir.RunDirBusyError`) unless ``resume`` or ``overwrite`` (which
    removes every file of the old run first); so is one locked by a live run. ``pretrain_only``: train the
    run's pretraining (``out_dir``/pretrain) and stop, returning its run.json: the fleet rounds then run
    elsewhere (``flwr run`` on the deployment runtime, with ``out-dir`` = ``out_dir``). Raises
    :class:`FederationError` if the run failed (e.g. every client failed in a round) and
    :class:`~fedcharge.launch.supervisor.RunInterrupted` on SIGINT / SIGTERM.
    """
    apply_quiet_env()
    if pretrain_only and (cfg.pretrain.rounds == 0 or resume):
        raise ValueError("--pretrain-only: " + ("the config has no pretraining (pretrain.rounds = 0)" if not resume
                                                 else "give a new run's --out, not --resume"))
    run = RunResources(cfg)
    run.check_sessions()  # a config or price file that cannot train: refused before anything starts
    if cfg.sac.device != "cpu":
        # jax only to check a device other than the CPU, before any process starts (the CPU needs no check)
        from fedcharge.learner.runtime import check_device

        check_device(cfg.sac.device)
    out = RunDir(Path(out_dir).resolve())
    out.path.mkdir(parents=True, exist_ok=True)
    warn = _warner(console)
    lock = out.lock(warn)
    lock.acquire()
    tmp: Path | None = None
    try:
        if resume:
            info = out.read_info()
            if not info or not out.config.is_file():
                if out.pretrain.is_dir():
                    raise FederationError(f"--resume: {out.path} holds only the pretraining of a run ({out.pretrain}): "
                                          "the same command without --resume continues it")
                raise FederationError(f"--resume: {out.path} has no run.json/config.yaml of an earlier run")
            check_resumable(out, info, cfg, warn)
            tables = ((out.metrics, M.METRIC_COLUMNS), (out.rounds, M.ROUND_COLUMNS),
                      (out.eval_metrics, M.EVAL_COLUMNS))
            for table, columns in tables:  # a damaged table is refused before any file is written
                if table.is_file():
                    out.read_csv(table, columns)
                elif table != out.eval_metrics:  # eval_metrics.csv: only where federation.eval_every > 0
                    warn(f"--resume: {table} is missing: the rows of the rounds before are gone; the resumed "
                         "rounds start a new one")
            done = int(info.get("rounds_completed", 0))
            if cfg.federation.num_rounds <= done:  # nothing to train: the run and its files stay as they are
                return info | {"nothing_to_do": True, "runtime_wall_s": 0.0}
            start = resume_round(out, num_agents(cfg), warn, states_on_disk=state_store == "file")
        elif out.holds_run():
            if not overwrite:
                prev = out.read_info() if out.info.is_file() else {}
                what = (f"a run ({prev.get('rounds_completed', '?')} rounds, {prev.get('status', '?')})" if prev
                        else "files of a run")
                raise RunDirBusyError(f"{out.path} already holds {what}: give --resume to continue it or "
                                      "--overwrite to replace it (removes all of its files)")
            out.clear_run()
            start = 0
        else:
            start = 0
        if cfg.federation.initial_model is not None and not resume:  # a model that does not fit: refused here
            _check_initial_model(cfg, run, out)
        if cfg.pretrain.rounds > 0 and not resume:  # first the policy on simulated EVs (RUN_DIR/pretrain)
            pre = train(pretrain_config(cfg), out.pretrain, resume=RunDir(out.pretrain).info.is_file(),
                        runtime=runtime, progress=progress, console=console, state_store=state_store,
                        app_dir=app_dir, client_app=client_app)
            if pretrain_only:
                return pre
        out.write_config(cfg)
        settings = RunSettings(config_path=str(out.config), out_dir=str(out.path),
                               num_rounds=cfg.federation.num_rounds, mode=cfg.federation.mode, resume=resume,
                               state_store=state_store)
        if not resume:
            out.clear_training()
        n_nodes = num_agents(cfg)
        tmp = Path(tempfile.mkdtemp(prefix="fcray-"))  # short: Ray's socket paths must stay < 108 chars
        t0 = time.time()
        if runtime == "simulation":
            preload()
        supervisor = ProcessSupervisor()
        try:
            with (supervisor.signals(on_signal=quiet_flower), ray_keeps_our_sigterm(),
                  TrainingProgress(out, start, cfg.federation.num_rounds, progress, console)):
                if runtime == "simulation":
                    run_simulation(settings, n_nodes, cfg, tmp, client_app, supervisor)
                elif runtime == "superlink":
                    run_superlink(settings, n_nodes, cfg, tmp, supervisor, Path(app_dir) if app_dir else None)
                else:
                    raise ValueError(f"runtime must be 'simulation' or 'superlink', got {runtime!r}")
        except BaseException as exc:
            stop = _as_interrupt(exc)
            if stop is None:
                supervisor.end_all()
                _settle(out, "failed", f"{type(exc).__name__}: {exc}", warn)
                raise
            signame, error = stop
            if signame == "SIGTERM" or isinstance(exc, RunInterrupted):
                cancel_abort_timer()
            quiet_flower()
            supervisor.end_all(exc.children if isinstance(exc, RunInterrupted) else ())
            _settle(out, "interrupted", error, warn)
            if isinstance(exc, RunInterrupted):
                raise
            raise RunInterrupted(signame) from None
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
        lock.release()
    info = out.read_info()
    info["runtime_wall_s"] = time.time() - t0
    status = info.get("status")
    if status != "completed":
        err = info.get("error") or f"the run ended with status {status!r} (see the log above)"
        raise FederationError(err)
    return info


def _check_initial_model(cfg: Config, run: RunResources, out: RunDir) -> None:
    """Refuse (:class:`~fedcharge.config.ConfigError`, one line) a ``federation.initial_model`` whose networks
    do not fit the run's, before any process starts (JAX set up as the run's server sets it up)."""
    from fedcharge.learner.runtime import configure  # jax: loaded only where a run starts from a model
    from fedcharge.rundir.initial_model import load_initial_model  # likewise

    assert cfg.federation.initial_model is not None
    configure(cfg.sac.num_threads, cfg.sac.compile_cache, out.path)
    load_initial_model(cfg.federation.initial_model, run.new_agent(seed=0).weight_shapes())


def _warner(console: Any) -> Any:
    def warn(msg: str) -> None:
        if console is not None:
            from rich.markup import escape  # rich: only a run with a console prints

            console.print(f"[yellow]warning:[/] {escape(msg)}", soft_wrap=True)
        else:
            logging.getLogger(__name__).warning("%s", msg)
    return warn


def _as_interrupt(exc: BaseException) -> tuple[str, str] | None:
    """(signal name, run.json's error) where ``exc`` ends the run as interrupted: our handler's
    :class:`~fedcharge.launch.supervisor.RunInterrupted`, a plain KeyboardInterrupt, or Ray's SystemExit
    on SIGTERM; ``None``: a failure."""
    if isinstance(exc, RunInterrupted):
        return exc.signame, f"interrupted by {exc.signame}"
    if isinstance(exc, KeyboardInterrupt):
        return "SIGINT", "interrupted"
    if from_ray_sigterm(exc):
        return "SIGTERM", "interrupted by SIGTERM"
    return None


def _settle(out: RunDir, status: str, error: str, warn: Any) -> None:
    """Where run.json still says ``running`` (the ServerApp could not close it), set ``status``."""
    try:
        info = out.read_info()
        if info and (info.get("status") == "running" or status == info.get("status") == "interrupted"):
            info.update(status=status, error=error if status == "interrupted" else info.get("error") or error)
            out.write_info(info)
    except (OSError, ValueError) as exc:
        warn(f"could not mark {out.info} {status}: {exc}")

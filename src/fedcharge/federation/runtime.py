"""Embedded runtime of ``fedcharge train``: Flower's simulation runtime on this machine.

Nothing to start by hand, offline, no packages installed at run time, no telemetry, and every
process it starts ended when it returns (also on Ctrl-C or an error):

* ``runtime="simulation"`` (default): :func:`flwr.simulation.run_simulation` in this process; the
  ServerApp runs in a thread of this process, the ClientApps in Ray actors of a private Ray
  instance (temp dir under a fresh ``/tmp/fcray-*``, removed afterwards) that ``run_simulation``
  shuts down itself; a ``finally`` calls ``ray.shutdown()`` again in case it was interrupted.
* ``runtime="superlink"``: Flower's supported CLI path — a private ``flower-superlink --simulation``
  on free loopback ports with ``FLWR_HOME`` inside the run's temp dir, then ``flwr run . <fed>
  --stream``; the SuperLink (and the SuperExec / simulation / Ray processes under it) run in their
  own process group, which is killed at exit.

On SIGINT / SIGTERM (:mod:`fedcharge.run.interrupt`) the ServerApp's thread is stopped (it records
the run as ``interrupted`` with its last completed round), Ray and any SuperLink are shut down,
every child process ended, and :class:`~fedcharge.run.interrupt.RunInterrupted` raised: within
seconds. The run directory is locked (:class:`~fedcharge.run.rundir.RunLock`) for the run's
duration; ``--resume`` starts from the newest round whose global checkpoint and agent states read
back intact.

Progress: :class:`fedcharge.run.progress.TrainingProgress` polls ``DIR/rounds.csv``.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fedcharge.config import Config
from fedcharge.federation.task import FederationError, RunSettings
from fedcharge.run import RunDir, interrupt
from fedcharge.run.agents import num_agents
from fedcharge.run.processes import alive, descendants, free_port, kill_tree
from fedcharge.run.rundir import CorruptFileError, RunDirBusyError, is_intact
from fedcharge.run.progress import TrainingProgress

if TYPE_CHECKING:  # flwr: imported where used (keeps the CLI's start-up fast)
    from flwr.clientapp import ClientApp

QUIET_ENV = {
    "FLWR_TELEMETRY_ENABLED": "0",
    "FLWR_DISABLE_UPDATE_CHECK": "1",
    "FLWR_DISABLE_RUNTIME_DEPENDENCY_INSTALLATION": "1",
    "RAY_DEDUP_LOGS": "0",
    "RAY_USAGE_STATS_ENABLED": "0",
    "RAY_ENABLE_UV_RUN_RUNTIME_ENV": "0",
    "TOKENIZERS_PARALLELISM": "false",
    "RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO": "0",
}

PROJECT_ROOT = Path(__file__).resolve().parents[3]


def apply_quiet_env() -> None:
    """Set :data:`QUIET_ENV` in this process's environment (values already set are kept)."""
    for k, v in QUIET_ENV.items():
        os.environ.setdefault(k, v)


# ----------------------------------------------------------------------------- runtimes
def _run_simulation(settings: RunSettings, n_nodes: int, cfg: Config, tmp: Path, client_app: "ClientApp | None"
                    ) -> None:
    from flwr.simulation import run_simulation  # flwr: keeps the CLI's start-up fast

    from fedcharge.federation import client_app as default_client  # flwr and torch, as above
    from fedcharge.federation.latency import fast_message_polling  # flwr, as above
    from fedcharge.federation.server_app import make_server_app  # flwr and torch, as above

    ray_tmp = tmp / "ray"
    ray_tmp.mkdir()
    backend_config: dict[str, dict[str, Any]] = {
        "client_resources": {"num_cpus": cfg.federation.client_num_cpus, "num_gpus": 0.0},
        "init_args": {
            "_temp_dir": str(ray_tmp),
            "num_cpus": os.cpu_count() or 1,
            "num_gpus": 0,
            "include_dashboard": False,
            "logging_level": logging.ERROR,
            "log_to_driver": True,
        },
    }
    try:
        with fast_message_polling():  # Flower polls its LinkState every 5 ms, not 0.1 s (latency.py)
            run_simulation(
                server_app=make_server_app(settings, cfg),  # the config object: parsed once, in the CLI
                client_app=client_app if client_app is not None else default_client.app,
                num_supernodes=n_nodes,
                backend_name="ray",
                backend_config=backend_config,
            )
    except BaseException as exc:
        if interrupt.from_ray_sigterm(exc):
            interrupt.cancel_abort_timer()
        if isinstance(exc, KeyboardInterrupt) or interrupt.from_ray_sigterm(exc):
            _quiet_flower()
        _CHILDREN.update(descendants(os.getpid()))  # before ray.shutdown reparents Ray's workers
        interrupt.stop_server_threads()  # the ServerApp thread would wait in send_and_receive for an hour
        if interrupt.from_ray_sigterm(exc):
            raise interrupt.RunInterrupted("SIGTERM") from None
        raise
    finally:
        try:
            import ray  # installed with flwr[simulation]; only this runtime needs it

            if ray.is_initialized():
                ray.shutdown()
        except Exception:  # pragma: no cover
            pass


def _preload() -> None:
    """Import Flower, Ray and torch before the signal handlers are installed: an interrupt raised
    inside an import that runs through C++ (torch's pybind11) aborts the process."""
    # flwr, ray and torch: imported only for training (keeps the CLI's start-up fast)
    import flwr.simulation  # noqa: F401
    import ray  # noqa: F401

    from fedcharge.federation import client_app, server_app  # noqa: F401


@contextlib.contextmanager
def _ray_keeps_our_sigterm() -> Any:
    """``ray.init`` replaces the SIGTERM handler with one raising ``SystemExit`` (and Ray's C-level
    handler aborts the process 3 s after a SIGTERM); while training, keep ours
    (:func:`fedcharge.run.interrupt.signals_interrupt`), which cancels that abort and stops the run."""
    # ray: installed with flwr[simulation]; only training needs it
    import ray._private.utils as ray_utils

    orig = ray_utils.set_sigterm_handler
    ray_utils.set_sigterm_handler = lambda handler: None
    try:
        yield
    finally:
        ray_utils.set_sigterm_handler = orig


def _wait_port(port: int, proc: subprocess.Popen, timeout: float, log: Path) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise FederationError(f"flower-superlink exited with code {proc.returncode}; see {log}")
        with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return
        time.sleep(0.1)
    raise FederationError(f"flower-superlink did not open port {port} within {timeout:.0f}s; see {log}")


def _bin(name: str) -> str:
    cand = Path(sys.executable).with_name(name)
    return str(cand) if cand.exists() else name


def _run_superlink(settings: RunSettings, n_nodes: int, cfg: Config, tmp: Path, app_dir: Path) -> None:
    """``flwr run`` against a private local SuperLink (simulation mode) that we start and stop."""
    home = tmp / "flwr-home"
    home.mkdir()
    env = dict(os.environ)
    env.update(QUIET_ENV)
    env["FLWR_HOME"] = str(home)
    env["TMPDIR"] = str(tmp)
    # the SuperLink spawns flower-superexec / flwr-simulation by name
    env["PATH"] = str(Path(sys.executable).parent) + os.pathsep + env.get("PATH", "")
    http = free_port()  # Flower 1.42: Control, Fleet and Runtime APIs share this HTTP port
    run_dir = RunDir(Path(settings.out_dir))
    log_path = run_dir.superlink_log
    link_log = log_path.open("w")
    link = subprocess.Popen(
        [_bin("flower-superlink"), "--insecure", "--simulation", "--isolation", "subprocess",
         "--host", "127.0.0.1", "--port", str(http),
         "--disable-runtime-dependency-installation",
         "--database", str(tmp / "state.db")],
        env=env, stdout=link_log, stderr=subprocess.STDOUT, start_new_session=True, cwd=tmp,
    )
    try:
        _wait_port(http, link, 60.0, log_path)
        (home / "config.toml").write_text(
            "[superlink]\ndefault = \"fedcharge\"\n\n[superlink.fedcharge]\n"
            f"address = \"127.0.0.1:{http}\"\ninsecure = true\n"
        )
        # the simulation config's CPU counts are integers: one logical CPU per ClientApp and as
        # many logical CPUs as nodes, so all agents train concurrently (as with 0.6 in-process)
        fed_conf = f"num-supernodes={n_nodes} client-resources-num-cpus=1 init-args-num-cpus={n_nodes}"
        rc = settings.to_run_config()
        rc_args = " ".join(f"{k}={_toml(v)}" for k, v in rc.items())
        cmd = [_bin("flwr"), "run", str(app_dir), "fedcharge", "--stream", "--run-config", rc_args,
               "--federation-config", fed_conf]
        with run_dir.flwr_log.open("w") as f:
            res = subprocess.run(cmd, env=env, stdout=f, stderr=subprocess.STDOUT, cwd=app_dir)
        if res.returncode != 0:
            raise FederationError(f"`flwr run` exited with code {res.returncode}; see {run_dir.flwr_log}")
    finally:
        kill_tree(link)
        link_log.close()


def _toml(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    return '"' + str(v).replace("\\", "\\\\").replace('"', '\\"') + '"'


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
) -> dict[str, Any]:
    """Train ``cfg`` (mode, agents, rounds from ``cfg.federation``) into ``out_dir``; returns run.json.

    ``resume``: continue the run in ``out_dir`` from its last completed round (its config.yaml is
    used; ``cfg.federation.num_rounds`` may extend it). ``client_app``: the ClientApp the
    simulation runs (default :data:`fedcharge.federation.client_app.app`; ``runtime="superlink"``
    runs the app of ``app_dir``). A directory that already holds a run is refused
    (:class:`~fedcharge.run.rundir.RunDirBusyError`) unless ``resume`` or ``overwrite`` (which
    removes every file of the old run first); so is one locked by a live run. Raises
    :class:`FederationError` if the run failed (e.g. every client failed in a round) and
    :class:`~fedcharge.run.interrupt.RunInterrupted` on SIGINT / SIGTERM.
    """
    apply_quiet_env()
    out = RunDir(Path(out_dir).resolve())
    out.path.mkdir(parents=True, exist_ok=True)
    warn = _warner(console)
    lock = out.lock(warn)
    lock.acquire()
    tmp: Path | None = None
    try:
        if resume:
            if not out.read_info() or not out.config.is_file():
                raise FederationError(f"--resume: {out.path} has no run.json/config.yaml of an earlier run")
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
            _preload()
        try:
            with interrupt.signals_interrupt(on_signal=_quiet_flower), _ray_keeps_our_sigterm(), TrainingProgress(out, start, cfg.federation.num_rounds, progress,
                                                                 console):
                if runtime == "simulation":
                    _run_simulation(settings, n_nodes, cfg, tmp, client_app)
                elif runtime == "superlink":
                    _run_superlink(settings, n_nodes, cfg, tmp, Path(app_dir) if app_dir else PROJECT_ROOT)
                else:
                    raise ValueError(f"runtime must be 'simulation' or 'superlink', got {runtime!r}")
        except BaseException as exc:
            stop = _as_interrupt(exc)
            if stop is None:
                _end_children()
                _settle(out, "failed", f"{type(exc).__name__}: {exc}", warn)
                raise
            signame, error = stop
            if signame == "SIGTERM" or isinstance(exc, interrupt.RunInterrupted):
                interrupt.cancel_abort_timer()
            _quiet_flower()
            _end_children(exc.children if isinstance(exc, interrupt.RunInterrupted) else None)
            _settle(out, "interrupted", error, warn)
            if isinstance(exc, interrupt.RunInterrupted):
                raise
            raise interrupt.RunInterrupted(signame) from None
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


def _warner(console: Any) -> Any:
    def warn(msg: str) -> None:
        if console is not None:
            console.print(f"[yellow]warning:[/] {msg}")
        else:
            logging.getLogger(__name__).warning("%s", msg)
    return warn


def resume_round(out: RunDir, n_agents: int, warn: Any, states_on_disk: bool = True) -> int:
    """The round ``--resume`` continues after: run.json's last completed round, or the newest round
    before it whose global checkpoint and the state file of every agent that trained in it
    (``states_on_disk``: the run keeps them in DIR/state; every agent where metrics.csv does not say, a
    sampled fleet's agents of that round where it does) read back intact; run.json is set back to it
    (with a warning naming the files used). A missing state file counts as a damaged one: no agent
    silently restarts with an empty replay buffer. An agent not sampled in a round continues from its
    newest state of an earlier round, as it would have."""
    info = out.read_info()
    done = int(info.get("rounds_completed", 0))
    states = out.state
    trained = _agents_by_round(out) if states_on_disk else {}

    def with_states(r: int) -> list[int]:
        return [] if not states_on_disk else sorted(trained.get(r, range(n_agents)))

    for r in range(done, -1, -1):
        bad = [p for p in [out.weights_path("global", r)] + ([states.file(i, r) for i in with_states(r)] if r else [])
               if not is_intact(p)]
        if not bad:
            break
        warn(f"--resume: round {r} cannot be resumed from ({', '.join(str(p) for p in bad)} missing, truncated "
             "or corrupt); trying the round before")
    else:
        raise CorruptFileError(out.checkpoints, "--resume: no intact global checkpoint to resume from")
    if r != done:
        used = [str(out.weights_path("global", r))] + ([str(states.file(i, r)) for i in with_states(r)] if r else [])
        warn(f"--resume: continuing after round {r} from {', '.join(used)}")
        info["rounds_completed"] = r
        out.write_info(info)
    return r


def _agents_by_round(out: RunDir) -> dict[int, set[int]]:
    """{round: the agents whose reply metrics.csv records as ok}: who trained (and saved a state) when."""
    if not out.metrics.is_file():
        return {}
    per: dict[int, set[int]] = {}
    for row in out.read_csv(out.metrics):
        if row.get("status") == "ok" and str(row.get("agent", "")).isdigit():
            per.setdefault(int(row["round"]), set()).add(int(row["agent"]))
    return per


def _as_interrupt(exc: BaseException) -> tuple[str, str] | None:
    """(signal name, run.json's error) where ``exc`` ends the run as interrupted: our handler's
    :class:`~fedcharge.run.interrupt.RunInterrupted`, a plain KeyboardInterrupt, or Ray's SystemExit
    on SIGTERM; ``None``: a failure."""
    if isinstance(exc, interrupt.RunInterrupted):
        return exc.signame, f"interrupted by {exc.signame}"
    if isinstance(exc, KeyboardInterrupt):
        return "SIGINT", "interrupted"
    if interrupt.from_ray_sigterm(exc):
        return "SIGTERM", "interrupted by SIGTERM"
    return None


_CHILDREN: set[int] = set()


def _quiet_flower() -> None:
    """After an interrupt: Flower's worker threads would log the actors' deaths as errors."""
    logging.getLogger("flwr").setLevel(logging.CRITICAL + 1)


def _end_children(extra: list[int] | None = None, timeout: float = 3.0) -> None:
    """SIGTERM, then SIGKILL, every process this one started that is still there (Ray's), also
    those seen earlier (``extra``, :data:`_CHILDREN`) that a shutdown has since reparented."""
    pids = sorted(set(descendants(os.getpid())) | set(extra or []) | _CHILDREN)
    _CHILDREN.clear()
    pids = [p for p in pids if alive(p)]
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for p in pids:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(p, sig)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and any(alive(p) for p in pids):
            time.sleep(0.1)
        pids = [p for p in pids if alive(p)]
        if not pids:
            return


def _settle(out: RunDir, status: str, error: str, warn: Any) -> None:
    """Where run.json still says ``running`` (the ServerApp could not close it), set ``status``."""
    try:
        info = out.read_info()
        if info and (info.get("status") == "running" or status == info.get("status") == "interrupted"):
            info.update(status=status, error=error if status == "interrupted" else info.get("error") or error)
            out.write_info(info)
    except (OSError, ValueError) as exc:
        warn(f"could not mark {out.info} {status}: {exc}")

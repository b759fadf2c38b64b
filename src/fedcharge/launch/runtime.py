"""The two runtimes of ``fedcharge train``: Flower's simulation runtime on this machine, or a private
local SuperLink.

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

What runs them (the run directory's lock, ``--resume``, signals, run.json's final status):
:func:`fedcharge.launch.training.train`.
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fedcharge.config import Config
from fedcharge.federation.task import FederationError, RunSettings
from fedcharge.run import RunDir, interrupt
from fedcharge.run.processes import descendants, free_port, kill_tree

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
    from fedcharge.launch.latency import fast_message_polling, tune_grid  # flwr, as above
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
                # the config object (parsed once, in the CLI); the in-memory grid polls every 5 ms (latency.py)
                server_app=make_server_app(settings, cfg, on_grid=tune_grid),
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


# ----------------------------------------------------------------------------- after an interrupt
#: processes seen before a shutdown reparented them (Ray's workers), for ``training._end_children``
_CHILDREN: set[int] = set()


def _quiet_flower() -> None:
    """After an interrupt: Flower's worker threads would log the actors' deaths as errors."""
    logging.getLogger("flwr").setLevel(logging.CRITICAL + 1)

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
:func:`fedcharge.launch.training.train`; the processes they start belong to its
:class:`~fedcharge.launch.supervisor.ProcessSupervisor`.
"""

from __future__ import annotations

import logging
import os
import sys
import warnings
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fedcharge.config import Config
from fedcharge.federation import server_thread
from fedcharge.federation.run_settings import FederationError, RunSettings
from fedcharge.launch.supervisor import (
    ProcessStartError,
    ProcessSupervisor,
    RunInterrupted,
    cancel_abort_timer,
    free_port,
    from_ray_sigterm,
    wait_port,
)
from fedcharge.rundir import RunDir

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

#: the Flower app ``flwr run`` starts (``runtime="superlink"``): its pyproject.toml, shipped with the package
FLOWER_APP = "flower_app.toml"


def apply_quiet_env() -> None:
    """Set :data:`QUIET_ENV` in this process's environment (values already set are kept)."""
    for k, v in QUIET_ENV.items():
        os.environ.setdefault(k, v)


# ----------------------------------------------------------------------------- runtimes
def ray_cluster(cfg: Config) -> str | None:
    """The Ray cluster a simulation joins: ``federation.ray_address``, else ``RAY_ADDRESS``; None: a private one."""
    return cfg.federation.ray_address or os.environ.get("RAY_ADDRESS") or None


def ray_init_args(address: str | None, tmp: Path) -> dict[str, Any]:
    """Flower's Ray backend ``init_args``: join the cluster at ``address`` (its resources are the cluster's), or
    start a private instance with this machine's CPUs and no GPU under ``tmp``."""
    quiet = {"include_dashboard": False, "logging_level": logging.ERROR, "log_to_driver": True}
    if address is not None:
        return {"address": address} | quiet
    ray_tmp = tmp / "ray"
    ray_tmp.mkdir()
    return {"address": "local", "_temp_dir": str(ray_tmp), "num_cpus": os.cpu_count() or 1, "num_gpus": 0} | quiet


def run_simulation(settings: RunSettings, n_nodes: int, cfg: Config, tmp: Path, client_app: "ClientApp | None",
                   supervisor: ProcessSupervisor) -> None:
    """Flower's simulation runtime in this process: the ServerApp in a thread, ``n_nodes`` ClientApps in
    the Ray actors of a private Ray instance under ``tmp``."""
    from flwr.simulation import run_simulation as flower_run_simulation  # flwr: keeps the CLI's start-up fast

    from fedcharge.federation import client_app as default_client  # flwr and jax, as above
    from fedcharge.federation.server_app import make_server_app  # flwr and jax, as above
    from fedcharge.launch.patches import (  # flwr, as above
        fast_message_polling,
        node_affine_actors,
        ray_outlives_its_callers,
        tune_grid,
    )

    fed = cfg.federation
    backend_config: dict[str, dict[str, Any]] = {
        "client_resources": {"num_cpus": fed.client_num_cpus, "num_gpus": fed.client_num_gpus},
        "init_args": ray_init_args(ray_cluster(cfg), tmp)}
    try:
        # Flower polls its LinkState every 5 ms, not 0.1 s; a node runs on the actor that ran it last; Ray shuts
        # down only after the ClientApp calls under way have ended (patches.py)
        with fast_message_polling(), node_affine_actors(), ray_outlives_its_callers():
            flower_run_simulation(
                # the config object (parsed once, in the CLI); the in-memory grid polls every 5 ms (patches.py)
                server_app=make_server_app(settings, cfg, on_grid=tune_grid),
                client_app=client_app if client_app is not None else default_client.app,
                num_supernodes=n_nodes,
                backend_name="ray",
                backend_config=backend_config,
            )
    except BaseException as exc:
        if from_ray_sigterm(exc):
            cancel_abort_timer()
        if isinstance(exc, KeyboardInterrupt) or from_ray_sigterm(exc):
            quiet_flower()
        supervisor.note_children()  # before ray.shutdown reparents Ray's workers
        server_thread.stop_server_threads()  # the ServerApp thread would wait in send_and_receive for an hour
        if from_ray_sigterm(exc):
            raise RunInterrupted("SIGTERM") from None
        raise
    finally:
        try:
            import ray  # installed with flwr[simulation]; only this runtime needs it

            if ray.is_initialized():
                ray.shutdown()
        except Exception:  # pragma: no cover
            pass


def preload() -> None:
    """Import Flower, Ray and JAX before the signal handlers are installed: an interrupt raised
    inside an import that runs through C++ (jaxlib's and grpc's extension modules) aborts the process."""
    # JAX warns at every fork once its backend runs; the run's forks (Ray's workers, `flwr`, the SuperLink)
    # exec a new program at once, which is safe
    warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning)
    # flwr, ray and jax: imported only for training (keeps the CLI's start-up fast)
    import flwr.simulation  # noqa: F401
    import ray  # noqa: F401

    from fedcharge.federation import client_app, server_app  # noqa: F401
    from fedcharge.learner import sac  # noqa: F401


def _bin(name: str) -> str:
    cand = Path(sys.executable).with_name(name)
    return str(cand) if cand.exists() else name


def flower_app_dir(tmp: Path) -> Path:
    """A Flower app folder for ``flwr run`` under ``tmp``: the app's pyproject.toml, shipped with the
    installed package (its components are the installed ``fedcharge.federation`` apps)."""
    app_dir = tmp / "flower-app"
    app_dir.mkdir()
    (app_dir / "pyproject.toml").write_bytes(resources.files("fedcharge").joinpath("data", FLOWER_APP).read_bytes())
    return app_dir


def run_superlink(settings: RunSettings, n_nodes: int, cfg: Config, tmp: Path, supervisor: ProcessSupervisor,
                  app_dir: Path | None = None) -> None:
    """``flwr run`` against a private local SuperLink (simulation mode) that ``supervisor`` starts and
    stops; the app is ``app_dir`` (default: the installed package's, :func:`flower_app_dir`)."""
    app_dir = app_dir if app_dir is not None else flower_app_dir(tmp)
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
    link = supervisor.start(
        [_bin("flower-superlink"), "--insecure", "--simulation", "--isolation", "subprocess",
         "--host", "127.0.0.1", "--port", str(http),
         "--disable-runtime-dependency-installation",
         "--database", str(tmp / "state.db")],
        env=env, log=link_log, cwd=tmp,
    )
    try:
        try:
            wait_port(http, link, 60.0, "flower-superlink", log_path)
        except ProcessStartError as exc:
            raise FederationError(str(exc)) from None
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
            returncode = supervisor.run(cmd, env=env, log=f, cwd=app_dir)
        if returncode != 0:
            raise FederationError(f"`flwr run` exited with code {returncode}; see {run_dir.flwr_log}")
    finally:
        supervisor.stop(link)
        link_log.close()


def _toml(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    return '"' + str(v).replace("\\", "\\\\").replace('"', '\\"') + '"'


# ----------------------------------------------------------------------------- after an interrupt
def quiet_flower() -> None:
    """After an interrupt: Flower's worker threads would log the actors' deaths as errors."""
    logging.getLogger("flwr").setLevel(logging.CRITICAL + 1)

"""How JAX runs in a process of fedcharge: the device, XLA's CPU threads, the persistent compilation cache.

* **Threads** (``sac.num_threads``): XLA's CPU client sizes its compute thread pool when JAX
  starts its backend, from the CPUs the process may run on (its affinity mask); the
  ``intra_op_parallelism_threads`` of ``XLA_FLAGS`` no longer reaches that pool (measured with
  jaxlib 0.10: two busy ``tf_XLAEigen`` threads on a 2-core machine with it set to 1).
  :func:`start` therefore starts the backend with the process restricted to ``N`` of its CPUs, then
  gives every thread the whole mask back: the pool has ``N`` threads (``N = 1``: one compute
  thread per agent, so N training clients on N cores do not oversubscribe them), free to run on
  any core. It must run before the process's first JAX computation (every training client, the
  server and ``fedcharge evaluate`` call it first thing); later calls change nothing. JAX's own
  compilation uses other threads, once per process at most (below). CPU computations run in the
  calling thread's turn (``jax_cpu_enable_async_dispatch`` off): the learner waits for each result
  anyway (an action, an update's losses), and a small computation handed to the pool and back
  cost more than the computation (an action: 0.08-0.15 ms against 0.14-0.57 ms, measured on a
  shared 2-core machine).
* **Compilation** (``sac.compile_cache``): the update, acting and initialisation are each compiled
  once per process (per set of networks and settings); with the persistent compilation cache
  (JAX's ``jax_compilation_cache_dir``) a second process (the next round's clients, a resumed run,
  ``fedcharge evaluate``) loads the compiled programs instead of compiling them. The cache is
  bounded (:data:`CACHE_MAX_BYTES`, least recently used entries evicted), which makes JAX take a
  file lock (``filelock``) around every read and write of it: several Flower client processes may
  compile, read and write at once. ``user`` (default): ``$XDG_CACHE_HOME/fedcharge/jax`` (else
  ``~/.cache/fedcharge/jax``); ``run``: ``DIR/jax-cache`` of the run; ``off``; or a folder.
* **Device** (``sac.device``): ``cpu``, or ``cuda`` / ``cuda:N`` where the installed jaxlib has a
  CUDA backend (``pip install "jax[cuda12]"``).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from fedcharge.config import ConfigError

_threads: int | None = None
CACHE_MAX_BYTES = 2 * 1024**3  #: the persistent compilation cache's bound (a set of networks: ~1 MB)


def _backend_started() -> bool:
    try:
        from jax._src import xla_bridge  # jax: only to ask whether the backend exists yet

        return bool(xla_bridge.backends_are_initialized())
    except (ImportError, AttributeError):  # pragma: no cover - another jax layout
        return False


def compute_threads() -> int | None:
    """XLA's CPU compute threads in this process (``tf_XLAEigen`` threads; None off Linux)."""
    tasks = Path("/proc/self/task")
    if not tasks.is_dir():  # pragma: no cover - not Linux
        return None
    names = []
    for t in tasks.iterdir():
        try:
            names.append((t / "comm").read_text().strip())
        except OSError:  # the thread ended meanwhile
            pass
    return sum(n.startswith("tf_XLAEigen") for n in names)


def start(num_threads: int | None) -> int | None:
    """Start JAX's backend with ``num_threads`` CPU compute threads (None: one per CPU of the process),
    computations in the caller's turn; a no-op once the backend runs. Returns the thread count in force
    before the call (None: not set by this module)."""
    global _threads
    prev = _threads
    if _backend_started():
        return prev
    import jax  # jax: started here, imported where the learner is

    jax.config.update("jax_cpu_enable_async_dispatch", False)
    mask = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    if num_threads is None or mask is None or int(num_threads) >= len(mask):
        jax.devices("cpu")
        _threads = None if num_threads is None else int(num_threads)
        return prev
    os.sched_setaffinity(0, set(sorted(mask)[: int(num_threads)]))
    try:
        jax.devices("cpu")  # the pool's threads are made now, as many as the CPUs allowed
    finally:
        for t in Path("/proc/self/task").iterdir():  # every thread, the pool's included, gets the mask back
            try:
                os.sched_setaffinity(int(t.name), mask)
            except OSError:  # the thread ended meanwhile
                pass
    _threads = int(num_threads)
    return prev


def cache_dir(setting: str, run_dir: Path | None = None) -> Path | None:
    """The folder of the persistent compilation cache that ``sac.compile_cache`` names (None: off)."""
    if setting == "off":
        return None
    if setting == "user":
        base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
        return Path(base) / "fedcharge" / "jax"
    if setting == "run":
        return None if run_dir is None else Path(run_dir) / "jax-cache"
    return Path(setting).expanduser()


def enable_compile_cache(folder: Path | None) -> None:
    """Use JAX's persistent compilation cache in ``folder`` (created; None: leave the cache as it is).
    Every program is cached, however fast it compiled (the acting programs compile in ~0.1 s, but a
    process compiles several)."""
    if folder is None:
        return
    import jax  # jax: configured here, imported where the learner is

    folder.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    jax.config.update("jax_compilation_cache_max_size", CACHE_MAX_BYTES)  # bounded: reads and writes locked


def configure(num_threads: int | None, compile_cache: str, run_dir: Path | None = None) -> None:
    """:func:`enable_compile_cache`, then :func:`start`, of a process's SAC settings: the first thing a
    process that learns or acts does."""
    try:
        enable_compile_cache(cache_dir(compile_cache, run_dir))
    except OSError as exc:
        raise ConfigError(f"sac.compile_cache = {compile_cache!r}: cannot use the folder "
                          f"({exc.strerror or exc})") from exc
    start(num_threads)


def check_device(name: str) -> Any:
    """The JAX device ``name`` (``sac.device``: cpu, cuda, cuda:N), refused (:class:`ConfigError`)
    where this jaxlib cannot use it: a CUDA device without a CUDA build or GPU, an index past the GPUs."""
    import jax  # jax: only where a device is asked for

    kind, _, index = name.partition(":")
    if kind == "cpu":
        return jax.devices("cpu")[0]
    try:
        gpus = jax.devices("gpu")
    except RuntimeError:
        gpus = []
    if not gpus:
        raise ConfigError(f"sac.device = {name!r}, but this jaxlib has no usable CUDA device "
                          f"(jax {jax.__version__}): use sac.device: cpu, or install jax[cuda12]")
    i = int(index) if index else 0
    if i >= len(gpus):
        raise ConfigError(f"sac.device = {name!r}, but this machine has {len(gpus)} CUDA device(s) "
                          f"(cuda:0..cuda:{len(gpus) - 1})")
    return gpus[i]

"""How JAX runs in a process of fedcharge: the device, XLA's CPU threads, the persistent compilation cache.

* **Threads** (``sac.num_threads``): XLA's CPU client sizes its thread pools when JAX first
  initialises its backend, from the ``XLA_FLAGS`` environment variable. :func:`set_num_threads`
  writes ``--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=N`` there (``N = 1``:
  one compute thread per agent, so N training clients on N cores do not oversubscribe them); it
  must run before the first JAX computation of the process (every training client and the server
  call it first thing), and later calls cannot change the count (they return it). JAX's own
  compilation uses other threads, once per process at most (below). CPU computations run in the
  calling thread (``jax_cpu_enable_async_dispatch`` off): the learner waits for each result anyway
  (an action, an update's losses), and handing a small computation to a pool thread and back cost
  more than the computation (an action: 0.08-0.15 ms in the caller against 0.14-0.57 ms handed over,
  measured on a shared 2-core machine).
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
import re
from pathlib import Path
from typing import Any

from fedcharge.config import ConfigError

_THREAD_FLAGS = re.compile(r"--xla_cpu_multi_thread_eigen=\S+|intra_op_parallelism_threads=\S+")
_threads: int | None = None
CACHE_MAX_BYTES = 2 * 1024**3  #: the persistent compilation cache's bound (a set of networks: ~1 MB)


def _backend_started() -> bool:
    try:
        from jax._src import xla_bridge  # jax: only to ask whether the backend exists yet

        return bool(xla_bridge.backends_are_initialized())
    except (ImportError, AttributeError):  # pragma: no cover - another jax layout
        return False


def set_num_threads(n: int | None) -> int | None:
    """Limit XLA's CPU compute threads of this process to ``n`` (``None``: leave XLA's default, one
    per core). Returns the count in force before the call (``None``: XLA's default).

    Effective only before JAX's backend starts (the first JAX computation of the process); after
    it, the count stays what it was and the call changes nothing.
    """
    global _threads
    prev = _threads
    if n is None or _backend_started():
        return prev
    flags = _THREAD_FLAGS.sub("", os.environ.get("XLA_FLAGS", "")).split()
    multi = "true" if int(n) > 1 else "false"
    os.environ["XLA_FLAGS"] = " ".join([*flags, f"--xla_cpu_multi_thread_eigen={multi}",
                                        f"intra_op_parallelism_threads={int(n)}"])
    _threads = int(n)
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


def run_in_caller_thread() -> None:
    """Run CPU computations in the calling thread (no asynchronous dispatch; before JAX's backend starts)."""
    if _backend_started():
        return
    import jax  # jax: configured here, imported where the learner is

    jax.config.update("jax_cpu_enable_async_dispatch", False)


def configure(num_threads: int | None, compile_cache: str, run_dir: Path | None = None) -> None:
    """:func:`set_num_threads`, :func:`run_in_caller_thread` and :func:`enable_compile_cache` of a
    process's SAC settings: the first thing a process that learns does."""
    set_num_threads(num_threads)
    run_in_caller_thread()
    try:
        enable_compile_cache(cache_dir(compile_cache, run_dir))
    except OSError as exc:
        raise ConfigError(f"sac.compile_cache = {compile_cache!r}: cannot use the folder "
                          f"({exc.strerror or exc})") from exc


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

"""Ending a training run on SIGINT / SIGTERM within seconds (no Flower here).

The main thread gets :class:`RunInterrupted` from the signal handler (:func:`signals_interrupt`).
The ServerApp runs in a thread of its own, blocked in the grid's ``send_and_receive`` loop;
:func:`stop_server_threads` raises :class:`ServerStopped` in each thread registered with
:func:`server_thread`, so the server stops asking, records the run as ``interrupted`` and returns.
"""

from __future__ import annotations

import ctypes
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from types import FrameType

from fedcharge.run.processes import descendants


class RunInterrupted(KeyboardInterrupt):
    """The run was ended by a signal (``signame``: SIGINT or SIGTERM); ``children``: the process ids
    below this one when it arrived (before any clean-up reparents them)."""

    def __init__(self, signame: str = "SIGINT", children: list[int] | None = None) -> None:
        super().__init__(signame)
        self.signame = signame
        self.children = list(children or [])

    @property
    def exit_code(self) -> int:
        return 128 + int(getattr(signal, self.signame, signal.SIGINT))


class ServerStopped(Exception):
    """Raised inside the ServerApp's thread to stop it (the run was interrupted)."""


_server_threads: set[int] = set()
_lock = threading.Lock()


@contextmanager
def server_thread() -> Iterator[None]:
    """Register the calling thread (the ServerApp's) as one :func:`stop_server_threads` stops."""
    ident = threading.get_ident()
    with _lock:
        _server_threads.add(ident)
    try:
        yield
    finally:
        with _lock:
            _server_threads.discard(ident)


def stop_server_threads(timeout: float = 10.0) -> None:
    """Raise :class:`ServerStopped` in every registered server thread and wait up to ``timeout`` s
    for them to finish (they record the run as interrupted on the way out)."""
    with _lock:
        idents = set(_server_threads)
    for ident in idents:
        ctypes.pythonapi.PyThreadState_SetAsyncExc(ctypes.c_ulong(ident), ctypes.py_object(ServerStopped))
    threads = [t for t in threading.enumerate() if t.ident in idents]
    deadline = time.monotonic() + timeout
    for t in threads:
        t.join(max(0.0, deadline - time.monotonic()))


def from_ray_sigterm(exc: BaseException) -> bool:
    """Whether ``exc`` is Ray's answer to SIGTERM: ``ray.init`` replaces the SIGTERM handler with one
    raising ``SystemExit(15)``, behind a C-level handler that aborts the process 3 s later unless
    the alarm is cancelled (:func:`cancel_abort_timer`)."""
    return isinstance(exc, SystemExit) and exc.code == signal.SIGTERM


def cancel_abort_timer() -> None:
    """Cancel the SIGALRM abort timer Ray's failure-signal handler arms on SIGTERM (main thread only)."""
    if threading.current_thread() is threading.main_thread():
        signal.alarm(0)
        signal.signal(signal.SIGALRM, signal.SIG_IGN)


@contextmanager
def signals_interrupt(on_signal: Callable[[], None] | None = None) -> Iterator[None]:
    """While inside: SIGINT and SIGTERM raise :class:`RunInterrupted` in the main thread (once; a
    second signal during the clean-up is ignored). ``on_signal`` runs first, inside the handler:
    before any ``finally`` on the way out (e.g. a runtime's clean-up, whose worker threads would
    report the ended actors as errors). Outside the main thread: does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    fired: list[int] = []

    def handler(signum: int, frame: FrameType | None) -> None:
        if fired:
            return
        fired.append(signum)
        if signum == signal.SIGTERM:
            cancel_abort_timer()
        if on_signal is not None:
            on_signal()
        raise RunInterrupted(signal.Signals(signum).name, descendants(os.getpid()))

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)

"""Stopping the ServerApp's thread when a run is interrupted (no Flower here).

The ServerApp runs in a thread of its own, blocked in the grid's ``send_and_receive`` loop;
:func:`stop_server_threads` raises :class:`ServerStopped` in each thread registered with
:func:`server_thread`, so the server stops asking, records the run as ``interrupted`` and returns.
"""

from __future__ import annotations

import ctypes
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager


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

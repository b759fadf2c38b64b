"""A run's bookkeeping off its rounds' critical path: one thread that runs jobs in the order given.

The ServerApp hands each round's recording (:meth:`RunRecorder.finish_round
<fedcharge.rundir.recorder.RunRecorder.finish_round>`) and evaluation to a :class:`Background` and
starts the next round at once: the files of round r are written while the agents train round r + 1.
Before it hands over round r + 1's, it waits for round r's (:meth:`Background.wait`), so the run
directory is at most one round behind the rounds Flower has aggregated. A job that raises stops the
queue (no later job runs) and its exception is raised in the caller's thread by the next
:meth:`~Background.wait`, :meth:`~Background.submit` or :meth:`~Background.close`. Pure Python: no
Flower, no jax.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable
from typing import Any


class Background:
    """One daemon thread running submitted jobs one after the other, in submission order."""

    def __init__(self, name: str = "fedcharge-recorder") -> None:
        self._jobs: queue.Queue[tuple[Callable[..., Any], tuple[Any, ...]] | None] = queue.Queue()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            job = self._jobs.get()
            try:
                if job is None:
                    return
                if self._error is None:  # after a failed job nothing else runs
                    fn, args = job
                    fn(*args)
            except BaseException as exc:  # handed to the caller's thread
                self._error = exc
            finally:
                self._jobs.task_done()

    def submit(self, fn: Callable[..., Any], *args: Any) -> None:
        """Queue ``fn(*args)`` (raises the exception of a job that failed before, instead)."""
        self._raise()
        if not self._thread.is_alive():
            raise RuntimeError(f"{self._thread.name}: closed, it runs no more jobs")
        self._jobs.put((fn, args))

    def wait(self) -> None:
        """Wait until every job submitted so far has run; raise the exception of one that failed."""
        self._jobs.join()
        self._raise()

    def close(self) -> BaseException | None:
        """Wait for the jobs submitted so far, end the thread, and return (not raise) a failed job's exception."""
        if self._thread.is_alive():
            self._jobs.put(None)
            self._jobs.join()
            self._thread.join()
        return self._error

    def _raise(self) -> None:
        if self._error is not None:
            raise self._error

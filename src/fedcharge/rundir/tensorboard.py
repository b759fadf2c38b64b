"""TensorBoard scalars of a run (``DIR/tb``), written with the ``tensorboard`` package's own event writer.

:class:`ScalarWriter` is the part of a ``SummaryWriter`` the recorder uses: ``add_scalar``, ``flush``,
``close``. A resumed run opens its writer with ``purge_step`` = the first round it trains again:
TensorBoard then drops the events of the old run's later rounds (a session log START at that step).
"""

from __future__ import annotations

import time
from pathlib import Path

from tensorboard.compat.proto.event_pb2 import Event, SessionLog
from tensorboard.compat.proto.summary_pb2 import Summary
from tensorboard.summary.writer.event_file_writer import EventFileWriter


class ScalarWriter:
    """Scalars into a TensorBoard event file under ``logdir`` (created)."""

    def __init__(self, logdir: str | Path, purge_step: int | None = None) -> None:
        Path(logdir).mkdir(parents=True, exist_ok=True)
        self._writer = EventFileWriter(str(logdir))
        if purge_step is not None:
            self._writer.add_event(Event(step=int(purge_step), wall_time=time.time(),
                                         session_log=SessionLog(status=SessionLog.START)))

    def add_scalar(self, tag: str, value: float, step: int) -> None:
        """One value of the series ``tag`` at ``step`` (a round)."""
        summary = Summary(value=[Summary.Value(tag=tag, simple_value=float(value))])
        self._writer.add_event(Event(summary=summary, step=int(step), wall_time=time.time()))

    def flush(self) -> None:
        """Write what is queued to disk."""
        self._writer.flush()

    def close(self) -> None:
        """Flush and close the event file."""
        self._writer.close()

"""``DIR/run.lock``: the one training run that owns a run directory.

It holds the owner's pid and start time; a lock left by a dead process (or by a pid that now belongs
to another process) is taken over with a warning."""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any


class RunDirBusyError(RuntimeError):
    """The run directory is owned by another live run, or holds a run and no --overwrite/--resume."""



def _proc_start(pid: int) -> str | None:
    """The start time of process ``pid`` (clock ticks since boot, /proc), ``None`` if it is gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat.rsplit(")", 1)[1].split()
    return None if fields[0] == "Z" else fields[19]


class RunLock:
    """``DIR/run.lock``: the one training run that owns a run directory (its pid and start time).

    :meth:`acquire` creates it exclusively; a lock whose process is gone (or whose pid now belongs
    to another process: the start times differ) is stale and taken over, ``warn`` says so; a lock
    of a live process raises :class:`RunDirBusyError`. :meth:`release` removes it if it is ours.
    """

    def __init__(self, path: Path, warn: Callable[[str], None] | None = None) -> None:
        self.path = Path(path)
        self.warn = warn or logging.getLogger(__name__).warning
        self.held = False

    def owner(self) -> dict[str, Any] | None:
        """The lock's content (``None`` where there is no lock; ``{}`` where it does not parse)."""
        try:
            return dict(json.loads(self.path.read_text()))
        except FileNotFoundError:
            return None
        except (ValueError, UnicodeDecodeError, TypeError):
            return {}

    def owner_alive(self) -> bool:
        """Whether the lock is held by a live process."""
        own = self.owner()
        if not own or "pid" not in own:
            return False
        start = _proc_start(int(own["pid"]))
        return start is not None and str(own.get("proc_start")) == start

    def acquire(self) -> None:
        me = {"pid": os.getpid(), "proc_start": _proc_start(os.getpid()),
              "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        for _ in range(3):
            try:
                fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
            except FileExistsError:
                own = self.owner()
                if own is None:
                    continue  # released meanwhile
                if self.owner_alive():
                    raise RunDirBusyError(
                        f"{self.path.parent} is in use by another fedcharge run (pid {own['pid']}, started "
                        f"{own.get('started', '?')}); wait for it to end or choose another --out") from None
                self.warn(f"{self.path.parent}: taking over the stale lock of a run that is gone "
                          f"(pid {own.get('pid', '?')}, started {own.get('started', '?')})")
                self.path.unlink(missing_ok=True)
                continue
            try:
                os.write(fd, json.dumps(me).encode())
                os.fsync(fd)
            finally:
                os.close(fd)
            self.held = True
            return
        raise RunDirBusyError(f"{self.path}: could not take the lock")  # pragma: no cover - a race

    def release(self) -> None:
        if self.held:
            own = self.owner()
            if own is not None and own.get("pid") == os.getpid():
                self.path.unlink(missing_ok=True)
            self.held = False

    def __enter__(self) -> "RunLock":
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()



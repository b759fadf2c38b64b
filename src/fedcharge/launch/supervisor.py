"""The processes of a training run: starting, watching and stopping them, and ending the run on a signal.

:class:`ProcessSupervisor` is the one owner of what ``fedcharge train`` starts on this machine (Ray's
workers under Flower's simulation runtime; a private ``flower-superlink`` and the SuperExec,
simulation and Ray processes under it). While :meth:`ProcessSupervisor.signals` is active, SIGINT
and SIGTERM raise :class:`RunInterrupted` in the main thread; :meth:`ProcessSupervisor.end_all`
then ends every process the run started, also those a shutdown has reparented (seen earlier with
:meth:`ProcessSupervisor.note_children`). No Flower here; the one Ray detail (its SIGTERM handler's
abort timer) is :func:`from_ray_sigterm` / :func:`cancel_abort_timer`.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from types import FrameType
from typing import IO


class RunInterrupted(KeyboardInterrupt):
    """The run was ended by a signal (``signame``: SIGINT or SIGTERM); ``children``: the process ids
    below this one when it arrived (before any clean-up reparents them)."""

    def __init__(self, signame: str = "SIGINT", children: list[int] | None = None) -> None:
        super().__init__(signame)
        self.signame = signame
        self.children = list(children or [])

    @property
    def exit_code(self) -> int:
        """128 + the signal's number, the shell's convention (130 for SIGINT, 143 for SIGTERM)."""
        return 128 + int(getattr(signal, self.signame, signal.SIGINT))


class ProcessStartError(RuntimeError):
    """A process the run needs exited or never opened its port."""


# ----------------------------------------------------------------------------- process facts
def free_port() -> int:
    """A free TCP port on 127.0.0.1."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def descendants(pid: int) -> list[int]:
    """All descendant process ids of ``pid`` (from /proc; children first-level first)."""
    children: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        children.setdefault(ppid, []).append(int(d.name))
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        for c in children.get(p, []):
            out.append(c)
            todo.append(c)
    return out


def alive(pid: int) -> bool:
    """Whether process ``pid`` exists and is not a zombie."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # pragma: no cover
        return True
    try:  # a zombie is dead for our purposes
        return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def kill_tree(proc: subprocess.Popen, timeout: float = 10.0) -> None:
    """End ``proc``, its process group and every descendant (SuperExec, simulation, Ray detach
    into their own sessions): SIGTERM, wait up to ``timeout``, then SIGKILL what is left."""
    pids = [proc.pid] + descendants(proc.pid)
    for sig in (signal.SIGTERM, signal.SIGKILL):
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, sig)
        for p in pids:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(p, sig)
        deadline = time.monotonic() + (timeout if sig == signal.SIGTERM else 5.0)
        while time.monotonic() < deadline:
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=0.1)
            if not any(alive(p) for p in pids):
                return
            pids += [c for p in list(pids) for c in descendants(p) if c not in pids]


def wait_port(port: int, proc: subprocess.Popen, timeout: float, what: str, log: Path) -> None:
    """Wait until ``proc`` listens on 127.0.0.1:``port``; :class:`ProcessStartError` naming ``what`` and
    its ``log`` where it exits first or does not listen within ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise ProcessStartError(f"{what} exited with code {proc.returncode}; see {log}")
        with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return
        time.sleep(0.1)
    raise ProcessStartError(f"{what} did not open port {port} within {timeout:.0f}s; see {log}")


# ----------------------------------------------------------------------------- Ray's SIGTERM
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


# ----------------------------------------------------------------------------- the supervisor
class ProcessSupervisor:
    """Starts, watches and stops the processes of one training run in this process.

    One per run (``fedcharge train`` makes it); nothing of it is shared across runs or modules.
    """

    def __init__(self) -> None:
        self._seen: set[int] = set()
        self._started: list[subprocess.Popen] = []

    @contextlib.contextmanager
    def signals(self, on_signal: Callable[[], None] | None = None) -> Iterator[None]:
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

    def note_children(self) -> None:
        """Remember the processes below this one now (before a shutdown reparents Ray's workers), so
        that :meth:`end_all` still finds them."""
        self._seen.update(descendants(os.getpid()))

    def start(self, cmd: Sequence[str], *, env: dict[str, str], log: IO[str], cwd: Path) -> subprocess.Popen:
        """Start ``cmd`` in a session of its own (its children go with it in :meth:`stop`), output to ``log``."""
        proc = subprocess.Popen(list(cmd), env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                                cwd=cwd)
        self._started.append(proc)
        return proc

    def run(self, cmd: Sequence[str], *, env: dict[str, str], log: IO[str], cwd: Path) -> int:
        """Run ``cmd`` to its end (output to ``log``) and return its exit code; on an interrupt it is
        ended with everything below it."""
        proc = self.start(cmd, env=env, log=log, cwd=cwd)
        try:
            return proc.wait()
        finally:
            self.stop(proc)

    def stop(self, proc: subprocess.Popen, timeout: float = 10.0) -> None:
        """End ``proc`` and everything below it (:func:`kill_tree`)."""
        kill_tree(proc, timeout)
        if proc in self._started:
            self._started.remove(proc)

    def end_all(self, extra: Sequence[int] = (), timeout: float = 3.0) -> None:
        """SIGTERM, then SIGKILL, every process this one started that is still there: those started with
        :meth:`start`, every descendant, and those seen earlier (``extra``, :meth:`note_children`)."""
        for proc in list(self._started):
            self.stop(proc, timeout)
        pids = sorted(set(descendants(os.getpid())) | set(extra) | self._seen)
        self._seen.clear()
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

"""Atomic writes and read-back checks of a run directory's files.

Every write goes to a temporary file in the same directory, is flushed to disk (``fsync``) and is
then ``os.replace``-d onto its name: a reader (the progress bar, a concurrent ``evaluate``), a
crash or a power cut mid-write never sees a half-written file; the old file stays until the new
one is complete, and a failed write (a full disk) leaves no temporary file behind. A writer of
many files may flush their directory entries once at the end (:func:`sync_dirs_at_end`). A
checkpoint or state file that does not read back (truncated, bit-flipped) raises
:class:`CorruptFileError`.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import json
import os
import shutil
import threading
import zipfile
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

_DEFERRED = threading.local()  # .dirs: the directories whose entries a sync_dirs_at_end block flushes


def atomic_write(path: str | os.PathLike[str], write: Callable[[Path], Any], sync: bool = True) -> Path:
    """Call ``write(tmp)`` on a temporary path next to ``path`` (same suffix), then replace ``path``.

    If ``write`` raises, the temporary file is removed and ``path`` is left as it was. ``sync``: the
    new file is flushed to disk (``fsync``) before the rename and the directory after it (inside
    :func:`sync_dirs_at_end`: once, at the end of the block); ``sync=False``: neither (atomic for
    readers and against a crash of the process, not against a power cut).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    try:
        write(tmp)
        if sync:
            _fsync(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    if sync:
        deferred = getattr(_DEFERRED, "dirs", None)
        if deferred is not None:
            deferred.add(path.parent)
        else:
            _fsync(path.parent, directory=True)
    return path


@contextlib.contextmanager
def sync_dirs_at_end() -> Iterator[None]:
    """Within the block (this thread), :func:`atomic_write` flushes each file before its rename as
    always, but the directories' entries (the renames) once at the end of the block, not after each
    file: a round's files cost one directory flush instead of one each. A power cut inside the block
    can lose some of its renames (those files then read as they were before the block)."""
    outer = getattr(_DEFERRED, "dirs", None)
    if outer is not None:  # nested: the outer block flushes
        yield
        return
    _DEFERRED.dirs = set()
    try:
        yield
    finally:
        dirs, _DEFERRED.dirs = _DEFERRED.dirs, None
        for d in sorted(dirs):
            _fsync(d, directory=True)


def _fsync(path: Path, directory: bool = False) -> None:
    """Flush ``path`` (a file, or a directory's entries) to disk."""
    if directory:
        try:
            fd = os.open(path, os.O_RDONLY)
        except OSError:  # pragma: no cover - a platform without directory fds
            return
        try:
            os.fsync(fd)
        except OSError:  # pragma: no cover - some file systems refuse fsync on a directory
            pass
        finally:
            os.close(fd)
        return
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class CorruptFileError(ValueError):
    """A run file that does not read back (truncated, bit-flipped, not what it should be)."""

    def __init__(self, path: str | os.PathLike[str], what: str) -> None:
        self.path = Path(path)
        super().__init__(f"{self.path}: {what}")


def check_zip(path: str | os.PathLike[str]) -> None:
    """Raise :class:`CorruptFileError` unless ``path`` is a complete zip archive whose every member
    passes its CRC check (``.npz`` checkpoints and agent states are zip archives)."""
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as z:
            bad = z.testzip()
    except FileNotFoundError:
        raise
    except (zipfile.BadZipFile, EOFError, ValueError, zipfile.LargeZipFile) as exc:
        raise CorruptFileError(path, f"unreadable, truncated or corrupt ({exc})") from None
    except OSError as exc:
        raise CorruptFileError(path, f"unreadable ({exc.strerror or exc})") from None
    except Exception as exc:  # zlib.error and the like on a flipped byte
        raise CorruptFileError(path, f"corrupt ({type(exc).__name__}: {exc})") from None
    if bad is not None:
        raise CorruptFileError(path, f"corrupt: member {bad} fails its CRC check")


def is_intact(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` passes :func:`check_zip`."""
    try:
        check_zip(path)
    except (CorruptFileError, OSError):
        return False
    return True


def file_digest(paths: Iterable[Path]) -> str:
    """SHA-256 over the names and bytes of ``paths`` (what an evaluation was computed from)."""
    h = hashlib.sha256()
    for p in sorted(paths):
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return h.hexdigest()


def write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Atomically write ``text`` (UTF-8, line endings as given) to ``path``."""
    return atomic_write(path, lambda tmp: tmp.write_bytes(text.encode("utf-8")))


def write_json(path: str | os.PathLike[str], data: Any, indent: int | None = 2) -> Path:
    """Atomically write ``data`` as JSON."""
    return write_text(path, json.dumps(data, indent=indent))


def save_weights(path: str | os.PathLike[str], weights: dict[str, np.ndarray]) -> Path:
    """Atomically ``np.savez`` a flat weights dict."""
    return atomic_write(path, lambda tmp: np.savez(tmp, **weights))  # type: ignore[arg-type]  # numpy's stub


def link_or_copy(src: Path, dst: Path) -> Path:
    """Atomically make ``dst`` a second name of the file ``src`` (a hard link: the same bytes, not
    written twice), or a copy of it where the file system has no hard links. ``src`` must not be
    rewritten in place afterwards (:func:`atomic_write` never does: it replaces the file)."""
    def put(tmp: Path) -> None:
        try:
            os.link(src, tmp)
        except OSError:
            shutil.copyfile(src, tmp)
    return atomic_write(dst, put)  # its data are flushed already: the fsync costs nothing more


def csv_text(rows: Iterable[Sequence[Any]]) -> str:
    buf = io.StringIO()
    csv.writer(buf).writerows(rows)
    return buf.getvalue()


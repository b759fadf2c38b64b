"""Where a command may write its output file: never over what a user owns.

Every command that takes an output path (``--out``) checks it here before it computes anything, then
writes through :func:`fedcharge.rundir.atomic_write` (temporary file, fsync, rename). :func:`check_output`
refuses, with one line naming the path (:class:`OutputRefused`):

* one of the command's own inputs (the same file after resolving links, or the same inode): it would be
  destroyed by the output made from it;
* a record of a run directory (run.json, config.yaml, the tables, checkpoints, states, evaluation files,
  the week, the report, ...) other than the ones the command owns (``report`` owns report.html,
  ``plot training`` training.png);
* an existing file that is not this command's kind of output (``is_own``: an HTML report, a PNG figure,
  price-model JSON, a price CSV), unless ``--overwrite``;
* a folder.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from pathlib import Path

from fedcharge.rundir.layout import RunDir


class OutputRefused(ValueError):
    """A command would write over a file it must not (see the module docstring)."""


def same_file(a: Path, b: Path) -> bool:
    """Whether ``a`` and ``b`` name one file: the same path after resolving links, or the same inode."""
    try:
        if a.resolve() == b.resolve():
            return True
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def _records(run: RunDir) -> list[Path]:
    return [*run.run_files(), run.lock_file]


def _inside(path: Path, folder: Path) -> bool:
    try:
        path.resolve().relative_to(folder.resolve())
        return True
    except ValueError:
        return False


def check_output(path: str | os.PathLike[str], *, what: str, inputs: Iterable[Path] = (),
                 owned: Iterable[Path] = (), is_own: Callable[[Path], bool] | None = None,
                 overwrite: bool = False) -> Path:
    """``path`` where a command may write its ``what`` (e.g. "HTML report"), else :class:`OutputRefused`
    (see the module docstring). ``inputs``: the files (and run directories) the command reads; ``owned``: the
    run-directory files it writes itself; ``is_own(path)``: whether an existing file is of its kind."""
    p = Path(path)
    owned = [Path(o) for o in owned]
    mine = any(same_file(p, o) for o in owned)
    for inp in (Path(i) for i in inputs):
        if inp.is_dir():
            if not mine and any(same_file(p, r) or (r.is_dir() and _inside(p, r)) for r in _records(RunDir(inp))):
                raise OutputRefused(f"{p} is a record of the run in {inp}, which this command does not write: "
                                    "choose another output path")
        elif same_file(p, inp):
            raise OutputRefused(f"{p} is this command's input: writing the {what} there would destroy it; choose "
                                "another output path")
    for folder in list(p.absolute().parents)[:3]:  # a run's records lie at most two folders below it
        run = RunDir(folder)
        if not mine and run.holds_run() and any(same_file(p, r) or (r.is_dir() and _inside(p, r))
                                                for r in _records(run)):
            raise OutputRefused(f"{p} is a record of the run in {folder}: choose another output path")
    if p.is_dir():
        raise OutputRefused(f"{p} is a folder: give the {what} a file name")
    if p.exists() and not mine and not overwrite and not (is_own is not None and _safely(is_own, p)):
        raise OutputRefused(f"{p} exists and is not a {what} fedcharge wrote: give --overwrite to replace it, or "
                            "another output path")
    return p


def _safely(is_own: Callable[[Path], bool], p: Path) -> bool:
    try:
        return bool(is_own(p))
    except (OSError, ValueError, UnicodeError):
        return False


def starts_with(marker: bytes, limit: int = 1 << 16) -> Callable[[Path], bool]:
    """``is_own`` for a file kind that carries ``marker`` in its first ``limit`` bytes."""
    def check(p: Path) -> bool:
        with p.open("rb") as f:
            return marker in f.read(limit)
    return check

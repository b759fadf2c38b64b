"""What every ``fedcharge`` command shares: the console, one red line and exit code 2 for a bad input or
a failed file (``--debug``: the traceback), loading the config."""

from __future__ import annotations

import zipfile
from pathlib import Path
from typing import Any, NoReturn, Optional

import click
import typer
from rich.console import Console
from rich.markup import escape
from typer.core import TyperGroup

from fedcharge.config import Config, ConfigError, changed_settings, load_config
from fedcharge.rundir import CorruptFileError, RunDir, RunDirBusyError
from fedcharge.rundir.outputs import OutputRefused, check_output

#: ``fedcharge --debug``: show tracebacks instead of one line
DEBUG = False
FILE_ERRORS = (OSError, UnicodeError, CorruptFileError, RunDirBusyError, zipfile.BadZipFile, EOFError)


def describe_error(exc: BaseException) -> str:
    """One line for a file or I/O error: the file and what is wrong with it."""
    if isinstance(exc, OSError) and exc.filename is not None:
        where = str(exc.filename) + (f" -> {exc.filename2}" if exc.filename2 is not None else "")
        return f"{where}: {exc.strerror or exc}"
    if isinstance(exc, (CorruptFileError, RunDirBusyError)):
        return str(exc)
    return f"{type(exc).__name__}: {exc}"


class Commands(TyperGroup):
    """Every command: a file or I/O error is one red line and exit code 2 (``--debug``: the traceback)."""

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except FILE_ERRORS as exc:
            if DEBUG:
                raise
            console.print(f"[bold red]error:[/] {escape(describe_error(exc))}", soft_wrap=True)
            raise typer.Exit(code=2) from None


console = Console()

OverwriteOpt = typer.Option(False, "--overwrite", help="replace an existing file at --out that fedcharge did not "
                            "write (never an input of the command or a record of a run)")

ConfigOpt = typer.Option(None, "--config", "-c",
                         help="YAML config: the settings it changes from the default set-up (default: none)")


def output(path: Path, what: str, inputs: list[Path], owned: list[Path] | None = None,
           is_own: Any = None, overwrite: bool = False) -> Path:
    """``path`` where the command may write (:func:`fedcharge.rundir.outputs.check_output`), else one red line."""
    try:
        return check_output(path, what=what, inputs=inputs, owned=owned or [], is_own=is_own, overwrite=overwrite)
    except OutputRefused as exc:
        fail(str(exc))


def fail(msg: str) -> NoReturn:
    """One red line (the message printed literally: a ``[...]`` of the user's text stays as it is), exit 2."""
    console.print(f"[bold red]error:[/] {escape(msg)}", soft_wrap=True)
    raise typer.Exit(code=2)


def load(config: Optional[Path]) -> Config:
    try:
        return load_config(config)
    except ConfigError as exc:
        fail(str(exc))
    except UnicodeDecodeError as exc:
        if DEBUG:
            raise
        fail(f"{config}: not UTF-8 text (byte {exc.start}: {exc.reason})")


def run_config(run_dir: Path, config: Optional[Path]) -> Config:
    """--config if given, else RUN_DIR/config.yaml, else the default set-up; RUN_DIR must exist
    (a mistyped name is refused, not created)."""
    if not run_dir.is_dir():
        fail(f"no run directory {run_dir}" + (" (a file)" if run_dir.exists() else "")
              + "; for reference controllers only, create the folder first")
    if config is not None:
        return load(config)
    run_cfg = RunDir(run_dir).config
    if run_cfg.is_file():
        cfg = load(run_cfg)
        try:
            trained = RunDir(run_dir).trained_config()
        except ValueError as exc:  # run.json unreadable, or its config edited
            fail(str(exc))
        changed = {} if trained is None else changed_settings(cfg, trained)
        if changed:  # a damaged or edited config.yaml: the run's policy and sessions belong to the recorded one
            fail(f"{run_cfg} differs from the config the run was trained with (run.json) in {len(changed)} "
                 "setting(s): " + "; ".join(f"{k}: {old!r} -> {new!r}" for k, (old, new) in list(changed.items())[:6])
                 + ("; ..." if len(changed) > 6 else "") + ". Restore it, or give --config to use another")
        return cfg
    if RunDir(run_dir).holds_run():  # its policy and sessions belong to its own config, not the defaults
        fail(f"{run_dir} holds a training run but no config.yaml ({run_cfg} is missing): give --config, "
              "the config the run was trained with")
    console.print(f"[dim]{run_cfg} not found: using the default set-up (give --config to choose)[/]")
    return load(None)



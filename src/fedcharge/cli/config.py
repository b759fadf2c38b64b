"""``fedcharge config show``: the full resolved config, or what a config file changes."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.markup import escape

from fedcharge.cli.common import ConfigOpt, console, load
from fedcharge.config import Config, changed_settings

app = typer.Typer(help="The resolved configuration.", no_args_is_help=True)


@app.command()
def show(
    config: Optional[Path] = ConfigOpt,
    diff: bool = typer.Option(False, "--diff", help="only the settings the config changes from the default set-up"),
) -> None:
    """Print the full resolved config as YAML (every setting, the default's where the file is silent)."""
    cfg = load(config)
    if not diff:
        console.print(escape(cfg.to_yaml()), end="", soft_wrap=True, highlight=False)
        return
    changes = changed_settings(cfg, Config())
    source = "the default set-up" if config is None else escape(str(config))
    if not changes:
        console.print(f"# {source}: no setting differs from the default set-up", highlight=False)
        return
    console.print(f"# {source}: {len(changes)} settings differ from the default set-up (default -> this)",
                  highlight=False)
    for key, (default, value) in changes.items():
        console.print(escape(f"{key}: {value!r}   # default {default!r}"), soft_wrap=True, highlight=False)

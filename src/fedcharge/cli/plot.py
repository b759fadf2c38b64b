"""``fedcharge plot ...``: the paper's figures (PNG)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from fedcharge.cli.common import ConfigOpt, OverwriteOpt, console, fail, load, output
from fedcharge.plots import PNG_MARKER
from fedcharge.rundir import RunDir
from fedcharge.rundir.outputs import starts_with

app = typer.Typer(help="Figures of the paper (PNG).", no_args_is_help=True)


@app.command("trips")
def plot_trips(
    config: Optional[Path] = ConfigOpt,
    out: Path = typer.Option(Path("trips.png"), "--out", "-o", help="PNG to write"),
    overwrite: bool = OverwriteOpt,
) -> None:
    """Paper Fig. 3: arrival and departure distributions per place and user type."""
    # matplotlib loads only for the commands that draw
    from fedcharge.plots.trips import plot_trip_distributions

    cfg = load(config)
    out = output(out, "PNG figure", [config] if config else [], is_own=starts_with(PNG_MARKER), overwrite=overwrite)
    path = plot_trip_distributions(cfg, out)
    console.print(f"wrote {path}")



@app.command("training")
def plot_training(
    run_dir: Path = typer.Argument(..., help="run directory of `fedcharge train`"),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="PNG to write (default: RUN_DIR/training.png)"),
    overwrite: bool = OverwriteOpt,
) -> None:
    """Paper Fig. 5: training reward of each agent and the global average, with price and anxiety parts."""
    # matplotlib loads only for the commands that draw
    from fedcharge.plots.training import plot_training_curves

    own = RunDir(run_dir).training_png
    out = output(out if out is not None else own, "PNG figure", [run_dir], owned=[own],
                 is_own=starts_with(PNG_MARKER), overwrite=overwrite)
    try:
        path = plot_training_curves(run_dir, out)
    except (FileNotFoundError, ValueError) as exc:
        fail(str(exc))
    console.print(f"wrote {path}")

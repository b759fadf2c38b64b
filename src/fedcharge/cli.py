"""The ``fedcharge`` command line (typer + rich).

Each command is thin: it loads the validated config and calls the library.
Heavy imports (torch, flwr) happen inside the commands that need them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.console import Console

from fedcharge.config import ConfigError, load_config
from fedcharge.prices.cli import app as prices_app

app = typer.Typer(
    name="fedcharge",
    help="Federated SAC for real-time EV charging / V2G control (Flower + PyTorch).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
plot_app = typer.Typer(help="Figures of the paper (PNG).", no_args_is_help=True)
app.add_typer(prices_app, name="prices")
app.add_typer(plot_app, name="plot")

console = Console()

ConfigOpt = typer.Option(None, "--config", "-c", help="YAML config (default: built-in paper defaults)")


def _fail(msg: str) -> None:
    console.print(f"[bold red]error:[/] {msg}")
    raise typer.Exit(code=2)


def _load(config: Optional[Path]):
    try:
        return load_config(config)
    except ConfigError as exc:
        _fail(str(exc))


@app.command()
def demo(
    config: Optional[Path] = ConfigOpt,
    controller: str = typer.Option("uncontrolled", help="uncontrolled | threshold"),
    seed: int = typer.Option(0, help="seed of the week's itineraries"),
) -> None:
    """Play one week of sessions for each user type with a simple controller and print costs."""
    from fedcharge.demo import run_demo

    cfg = _load(config)
    try:
        run_demo(cfg, controller=controller, seed=seed, console=console)
    except (ValueError, ConfigError) as exc:
        _fail(str(exc))


@plot_app.command("trips")
def plot_trips(
    config: Optional[Path] = ConfigOpt,
    out: Path = typer.Option(Path("trips.png"), "--out", "-o", help="PNG to write"),
) -> None:
    """Paper Fig. 3: arrival and departure distributions per place and user type."""
    from fedcharge.plots.trips import plot_trip_distributions

    cfg = _load(config)
    path = plot_trip_distributions(cfg, out)
    console.print(f"wrote {path}")


def main() -> None:
    app()


if __name__ == "__main__":
    main()

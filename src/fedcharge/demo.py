"""``fedcharge demo``: the environment at work, no training needed.

Plays one evaluation week (Monday to Monday) for one EV of each user type, under a simple
controller, the uncontrolled baseline and the perfect-foresight optimum, and prints the week's
cost per EV. Everything runs on the configured prices (offline price model by default).
"""

from __future__ import annotations

from rich.console import Console

from fedcharge.config import Config
from fedcharge.evaluation.controllers import make_reference_controller
from fedcharge.evaluation.week import print_week, simulate_week
from fedcharge.prices import load_prices

DEMO_CONTROLLERS = ("uncontrolled", "threshold", "mpc")


def run_demo(cfg: Config, controller: str = "threshold", seed: int = 0, console: Console | None = None):
    """Simulate the week with ``controller`` (+ uncontrolled and optimal); print and return the result."""
    if controller not in DEMO_CONTROLLERS:
        raise ValueError(f"demo controller must be one of {', '.join(DEMO_CONTROLLERS)}, got {controller!r}")
    console = console or Console()
    cfg = cfg.model_copy(deep=True)
    cfg.evaluation.week_seed = seed
    prices = load_prices(cfg.prices)
    names = list(dict.fromkeys([controller, "uncontrolled", "optimal"]))
    controllers = [make_reference_controller(n, cfg, prices) for n in names]
    console.print(
        f"[bold]fedcharge demo[/]: {len(cfg.users.types)} EVs ({', '.join(t.name for t in cfg.users.types)}), "
        f"prices: {cfg.prices.source} ({prices.region or 'generated'}), controller: {controller}"
    )
    result = simulate_week(cfg, prices, controllers, user_types=[t.name for t in cfg.users.types])
    print_week(result, console)
    return result

"""The ``fedcharge`` command line (typer + rich): one module per command group.

``main.py`` the app and the run commands (train, evaluate, simulate-week, report, demo);
``config.py`` ``fedcharge config``; ``plot.py`` ``fedcharge plot``; ``prices.py`` ``fedcharge prices``;
``common.py`` what they share (one red line for a bad input, loading the config).
"""

from fedcharge.cli.main import app, main

__all__ = ["app", "main"]

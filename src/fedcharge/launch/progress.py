"""The progress bar of ``fedcharge train``: polls the run's rounds.csv (rich bar, ETA, mean reward)."""

from __future__ import annotations

import math
import threading
from typing import Any

from fedcharge.rundir import RunDir


class TrainingProgress:
    """Context manager: while open (and ``enabled``), a thread polls the run's rounds.csv and shows
    a rich bar over rounds ``start``..``total`` with ETA, the latest mean reward and failures."""

    def __init__(self, out_dir: RunDir, start: int, total: int, enabled: bool, console: Any = None) -> None:
        self.out_dir, self.start, self.total = out_dir, start, total
        self.enabled = enabled
        self.console = console
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def __enter__(self) -> "TrainingProgress":
        if self.enabled:
            self._thread = threading.Thread(target=self._run, daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)

    def _run(self) -> None:
        from rich.progress import (  # only a run with a progress bar needs it
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        cols = [TextColumn("[bold]training"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                TextColumn("ETA"), TimeRemainingColumn(), TextColumn("{task.fields[info]}")]
        with Progress(*cols, console=self.console, transient=False, refresh_per_second=4) as prog:
            task = prog.add_task("rounds", total=self.total, completed=self.start, info="starting Flower...")
            while True:
                stop = self._stop.wait(0.3)
                try:
                    rows = [r for r in self.out_dir.read_csv(self.out_dir.rounds) if r.get("round")]
                    if rows:
                        last = rows[-1]
                        done = int(last["round"])
                        mr = float(last["mean_reward"]) if last["mean_reward"] not in ("", "nan") else math.nan
                        info = f"mean reward {mr:8.2f}"
                        if int(last["failed"] or 0):
                            info += f"  [yellow]{last['failed']} failed[/]"
                        prog.update(task, completed=done, info=info)
                except (OSError, ValueError, KeyError):  # the bar only: the run's own checks name a damaged file
                    pass
                if stop:
                    break

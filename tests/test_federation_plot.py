"""`fedcharge plot training` (paper Fig. 5) on a synthetic metrics.csv (no Flower run needed)."""

from __future__ import annotations

import csv

from fedcharge.metrics import METRIC_COLUMNS
from fedcharge.plots.training import plot_training_curves, read_training_metrics


def test_plot_training_writes_png_with_agents_and_global(tmp_path):
    with (tmp_path / "metrics.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(METRIC_COLUMNS)
        for r in range(1, 31):
            for a, t in enumerate(("standard", "early", "overtime")):
                row = [r, a, t, "ok", -10 + r * 0.1 - a, -3, -4, -3 + r * 0.1 - a, 10, 1, 1, 0.5, 0.1, 0.01]
                w.writerow(row + [""] * (len(METRIC_COLUMNS) - len(row)))  # every column, as the recorder writes
        w.writerow([31, 1, "early", "failed"] + [""] * (len(METRIC_COLUMNS) - 4))
    data = read_training_metrics(tmp_path)
    assert list(data) == ["agent 0 (standard)", "agent 1 (early)", "agent 2 (overtime)", "global average"]
    assert len(data["global average"]["round"]) == 30
    assert abs(data["global average"]["reward"][0] - (-10 + 0.1 - 1)) < 1e-9
    path = plot_training_curves(tmp_path)
    assert path.is_file() and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

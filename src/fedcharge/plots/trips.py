"""Paper Fig. 3: arrival and departure time distributions per place and user type."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from fedcharge.config import Config  # noqa: E402
from fedcharge.plots import PNG_METADATA  # noqa: E402
from fedcharge.rundir import atomic_write  # noqa: E402
from fedcharge.users import PLACES, draw_trip_times, is_overnight  # noqa: E402

HOURS_MAX = 36.0
FIGSIZE_IN = (13.0, 7.0)
DPI = 100


def _normal_pdf(x: np.ndarray, mean: float, std: float) -> np.ndarray:
    if std <= 0:
        return np.where(np.isclose(x, mean), np.inf, 0.0)
    z = (x - mean) / std
    return np.exp(-0.5 * z * z) / (std * np.sqrt(2.0 * np.pi))


def plot_trip_distributions(cfg: Config, out: Path, samples: int = 20_000, seed: int = 0) -> Path:
    """Write Fig. 3 as a PNG: 2 x 3 panels (arrival / departure x home / office / public).

    Each panel has one curve per user type of ``cfg.users``: the normal pdf of the
    table's time, on hours 0..36 of the (arrival) day, hours past 24 being the next
    day. With ``samples > 0`` each curve is overlaid with a step histogram (1-h bins)
    of ``samples`` draws of :func:`fedcharge.users.draw_trip_times`: rounded to whole
    hours and with sessions shorter than ``users.min_session_h`` redrawn, as the
    session sampler does (this visibly narrows the public distributions). Overnight
    departures (home) are shown as clock hours of the next morning, as in the table.

    Returns ``out``. The figure is 1300 x 700 px.
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    x = np.linspace(0.0, HOURS_MAX, 721)
    bins = np.arange(-0.5, HOURS_MAX + 1.0, 1.0)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]

    fig, axes = plt.subplots(2, 3, figsize=FIGSIZE_IN, dpi=DPI, sharex=True)
    letters = "abcdef"
    for col, place in enumerate(PLACES):
        for row, what in enumerate(("arrival", "departure")):
            ax = axes[row, col]
            for k, ut in enumerate(cfg.users.types):
                pt = ut.place(place)
                c = colors[k % len(colors)]
                mean = pt.arrival_mean_h if what == "arrival" else pt.departure_mean_h
                std = pt.arrival_std_h if what == "arrival" else pt.departure_std_h
                label = f"{ut.name}: N({mean:g}, {std:g}²)"
                ls = ("-", "--", ":")[k % 3]  # identical curves (public) stay visible
                ax.plot(x, _normal_pdf(x, mean, std), color=c, ls=ls, lw=2, label=label)
                if samples > 0:
                    a, d = draw_trip_times(pt, samples, rng, cfg.users.min_session_h)
                    v = a if what == "arrival" else d - (24 if is_overnight(pt) else 0)
                    ax.hist(v, bins=bins, density=True, histtype="step", color=c, alpha=0.6, lw=1)
            when = " (next morning)" if what == "departure" and place == "home" else ""
            ax.set_title(f"({letters[row * 3 + col]}) {place.capitalize()} {what}{when}")
            ax.set_xlim(0, HOURS_MAX)
            ax.set_xticks(np.arange(0, HOURS_MAX + 1, 6))
            ax.axvline(24, color="0.6", ls=":", lw=1)
            ax.grid(alpha=0.3)
            if row == 1:
                ax.set_xlabel("time of day (h; > 24 = next day)")
            if col == 0:
                ax.set_ylabel("probability density (1/h)")
            ax.legend(fontsize=8, loc="best")
    note = "curves: normal pdf of the user-type table"
    if samples > 0:
        note += f"; steps: {samples} sampled sessions per type (rounded to 1 h, ≥ {cfg.users.min_session_h} h)"
    fig.suptitle("Distributions of EV trips (arrival and departure times per place)\n" + note, fontsize=11)
    fig.tight_layout()
    atomic_write(out, lambda p: fig.savefig(p, dpi=DPI, format="png", metadata=PNG_METADATA))
    plt.close(fig)
    return out

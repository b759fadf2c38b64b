"""Paper Fig. 6: one week of each EV — SoC and charge/discharge power, with the price.

Input is the hourly trace of :func:`fedcharge.evaluation.week.simulate_week`
(columns ``controller, ev, user_type, hour, place, plugged, soc, soc_end, power_kw,
price``). Per EV two panels share the week's hour axis (Monday 00:00 = 0):

* SoC (%) of the controller in control (solid) and of the comparison controllers
  (dashed), driving hours shaded grey, home / office / public stays labelled;
* charging (+, green) / discharging (−, red) power in kW of the controller in control as
  bars, with the hourly price ($/MWh) on a second axis.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

DPI = 100
DAY_NAMES = ["Mon", "Tue", "Wed", "Thu", "Fri", "Sat", "Sun", "Mon"]
COMPARE_STYLE = {"uncontrolled": dict(color="tab:orange", ls="--"), "optimal": dict(color="tab:purple", ls=":")}


def _ev_rows(trace: pd.DataFrame, ev: int, controller: str) -> pd.DataFrame:
    d = trace[(trace.ev == ev) & (trace.controller == controller)].sort_values("hour")
    if d.empty:
        raise ValueError(f"no trace rows for EV {ev} under controller {controller!r}")
    return d


def _soc_line(d: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """SoC at every hour boundary 0 .. H (start of each hour, then the end of the last)."""
    h = d["hour"].to_numpy()
    x = np.concatenate([h, [h[-1] + 1]])
    y = np.concatenate([d["soc"].to_numpy(), [d["soc_end"].to_numpy()[-1]]])
    return x, 100 * y


def _draw_ev(ax_soc, ax_pow, trace, ev, controller, compare, start=None, legend=True):
    d = _ev_rows(trace, ev, controller)
    ut = d["user_type"].iloc[0]
    hours = d["hour"].to_numpy()
    # driving shading + place labels
    drive = ~d["plugged"].to_numpy(dtype=bool)
    for ax in (ax_soc, ax_pow):
        for h in hours[drive]:
            ax.axvspan(h, h + 1, color="0.85", lw=0, zorder=0)
    x, y = _soc_line(d)
    ax_soc.plot(x, y, color="tab:blue", lw=1.8, label=f"{controller}")
    for c in compare:
        dc = trace[(trace.ev == ev) & (trace.controller == c)].sort_values("hour")
        if not dc.empty:
            xc, yc = _soc_line(dc)
            ax_soc.plot(xc, yc, lw=1.1, label=c, **COMPARE_STYLE.get(c, dict(ls="--")))
    places = d["place"].to_numpy()
    i = 0
    while i < len(places):
        j = i
        while j < len(places) and places[j] == places[i]:
            j += 1
        if places[i] != "driving" and j - i >= 3:
            ax_soc.text((hours[i] + hours[j - 1] + 1) / 2, 103, places[i][0].upper(), ha="center",
                        va="bottom", fontsize=7, color="0.3")
        i = j
    ax_soc.set_ylim(-3, 112)
    ax_soc.set_ylabel("SoC (%)")
    ax_soc.set_title(f"EV {ev + 1} ({ut})", fontsize=10, loc="left")
    p = d["power_kw"].to_numpy()
    ax_pow.bar(hours + 0.5, np.where(p > 0, p, 0), width=0.9, color="tab:green", label="charge")
    ax_pow.bar(hours + 0.5, np.where(p < 0, p, 0), width=0.9, color="tab:red", label="discharge")
    ax_pow.axhline(0, color="k", lw=0.5)
    ax_pow.set_ylabel("power (kW)")
    lim = max(1.0, float(np.abs(p).max()) * 1.1)
    ax_pow.set_ylim(-lim, lim)
    ax_pr = ax_pow.twinx()
    ax_pr.step(np.concatenate([hours, [hours[-1] + 1]]),
               np.concatenate([d["price"].to_numpy(), [d["price"].to_numpy()[-1]]]),
               where="post", color="0.2", lw=0.9, label="price")
    ax_pr.set_ylabel("price ($/MWh)")
    H = int(hours[-1] + 1)
    for ax in (ax_soc, ax_pow):
        ax.set_xlim(0, H)
        ax.set_xticks(np.arange(0, H + 1, 24))
        ax.grid(axis="x", color="0.7", lw=0.5)
    labels = []
    for k in range(0, H + 1, 24):
        name = DAY_NAMES[min(k // 24, 7)]
        if start is not None:
            name += f"\n{(pd.Timestamp(start) + pd.Timedelta(days=k // 24)):%m-%d}"
        labels.append(name)
    ax_pow.set_xticklabels(labels, fontsize=8)
    ax_soc.set_xticklabels([])
    if legend:
        ax_soc.legend(loc="lower left", fontsize=7, ncol=3, framealpha=0.8)
        h1, l1 = ax_pow.get_legend_handles_labels()
        h2, l2 = ax_pr.get_legend_handles_labels()
        ax_pow.legend(h1 + h2, l1 + l2, loc="lower left", fontsize=7, ncol=3, framealpha=0.8)


def plot_week_ev(trace: pd.DataFrame, ev: int, out: Path, controller: str,
                 compare: Sequence[str] = ("uncontrolled",), start=None) -> Path:
    """One EV's week (1400 x 600 px)."""
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(14, 6), sharex=False, gridspec_kw={"hspace": 0.12})
    _draw_ev(a1, a2, trace, ev, controller, compare, start)
    fig.suptitle(f"One week on evaluation prices: {controller} in control (grey: driving)", fontsize=11)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=DPI, bbox_inches="tight")
    plt.close(fig)
    return out


def plot_week(trace: pd.DataFrame, out: Path, controller: str,
              compare: Sequence[str] = ("uncontrolled",), start=None) -> Path:
    """All EVs of the trace, stacked (paper Fig. 6)."""
    evs = sorted(trace["ev"].unique())
    fig = plt.figure(figsize=(14, 4.6 * len(evs)))
    ratios = []
    for i in range(len(evs)):
        ratios += [1, 1] + ([0.45] if i < len(evs) - 1 else [])
    gs = fig.add_gridspec(len(ratios), 1, height_ratios=ratios, hspace=0.12, top=0.95, bottom=0.04)
    for i, ev in enumerate(evs):
        a1, a2 = fig.add_subplot(gs[3 * i, 0]), fig.add_subplot(gs[3 * i + 1, 0])
        _draw_ev(a1, a2, trace, int(ev), controller, compare, start, legend=(i == 0))
    fig.suptitle(f"One week on evaluation prices: SoC and charge/discharge power, {controller} in control "
                 "(grey: driving; H/O/P: home/office/public)", fontsize=11, y=0.985)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=DPI, bbox_inches="tight")
    plt.close(fig)
    return out

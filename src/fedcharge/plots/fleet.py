"""A fleet's evaluation EV by EV: each EV's share of optimal savings against its battery, and the spread.

Reads ``DIR/fleet_evaluation.csv`` of ``fedcharge evaluate`` (one row per EV per controller, with the EV's
battery: capacity_kwh, charger_kw, a_max). Left: each EV's share against a_max (the fraction of its battery
one hour at full power charges), the policy coloured by user type, the MPC as grey rings, uncontrolled
charging at 0. Right: the EVs' shares sorted, one line per controller: where the policy's line lies below
the MPC's, and how far its worst EVs fall.
"""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no screen
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from fedcharge.plots import PNG_METADATA
from fedcharge.rundir import RunDir, atomic_write

#: controllers drawn on the right (those the evaluation scored), and how
LINES = (("policy", "tab:blue", "-"), ("mpc", "0.35", "--"), ("threshold", "tab:orange", ":"))


def plot_fleet_shares(run_dir: str | os.PathLike[str], out: str | os.PathLike[str]) -> Path:
    """The figure of the module docstring for the fleet run in ``run_dir``; writes ``out``, returns its path."""
    run = RunDir(Path(run_dir))
    if not run.fleet_evaluation.is_file():
        raise FileNotFoundError(f"{run.fleet_evaluation} not found: `fedcharge evaluate DIR` scores a fleet EV by EV")
    df = pd.read_csv(run.fleet_evaluation)
    if "a_max" not in df.columns:
        raise ValueError(f"{run.fleet_evaluation} has no battery columns: evaluate the run again")
    share = df.pivot_table(index="ev", columns="controller", values="share_of_optimal_savings", aggfunc="first")
    info = df.drop_duplicates("ev").set_index("ev")
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4.3), gridspec_kw={"width_ratios": [1.25, 1]})
    if "mpc" in share:
        ax.scatter(info["a_max"], share["mpc"], s=26, facecolors="none", edgecolors="0.55", label="MPC", zorder=2)
    if "policy" in share:
        for i, ut in enumerate(dict.fromkeys(info["user_type"])):
            evs = info.index[info["user_type"] == ut]
            ax.scatter(info.loc[evs, "a_max"], share.loc[evs, "policy"], s=18, color=f"C{i}",
                       label=f"policy, {ut}", zorder=3)
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xlabel("a_max: fraction of the battery one hour at full power charges")
    ax.set_ylabel("share of optimal savings (the EV's own sessions)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    ax.set_title(f"{len(info)} EVs: share against the charger / battery ratio", fontsize=10)
    for name, color, ls in LINES:
        if name in share:
            v = np.sort(share[name].dropna().to_numpy())
            bx.plot(np.arange(1, v.size + 1), v, ls, color=color, lw=1.6,
                    label=f"{name}: median {np.median(v):.2f}, worst {v[0]:.2f}")
    bx.axhline(0.0, color="k", lw=0.8)
    bx.set_xlabel("EVs, worst to best")
    bx.set_ylabel("share of optimal savings")
    bx.grid(alpha=0.3)
    bx.legend(fontsize=8, loc="lower right")
    bx.set_title("The spread over the fleet", fontsize=10)
    fig.tight_layout()
    path = Path(out)
    atomic_write(path, lambda p: fig.savefig(p, dpi=110, format="png", metadata=PNG_METADATA))
    plt.close(fig)
    return path

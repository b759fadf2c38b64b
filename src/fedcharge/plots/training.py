"""Paper Fig. 5: training reward of each agent and the global average, with price and anxiety parts.

Reads ``DIR/metrics.csv`` of a ``fedcharge train`` run (one row per agent per round). One panel
per agent (up to three in the paper's 2×2 grid; more agents make the grid larger) and one for the
global average over agents; each shows the episode reward, its price part and its anxiety part
(thin: per round; thick: moving average). A part the clients did not share (its metrics.csv cells
empty: ``federation.share_metrics``, docs/model.md §6) is left out of the figure.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no screen
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from fedcharge import metrics as M
from fedcharge.plots import PNG_METADATA
from fedcharge.rundir import CorruptFileError, RunDir, atomic_write

#: (metrics.csv column, label, colour) of each curve
PARTS = ((M.REWARD.column, M.REWARD.label, "tab:blue"), (M.REWARD_PRICE.column, M.REWARD_PRICE.label, "tab:green"),
         (M.REWARD_ANXIETY.column, M.REWARD_ANXIETY.label, "tab:red"))


def read_training_metrics(run_dir: str | os.PathLike[str]) -> dict[str, dict[str, np.ndarray]]:
    """{panel label: {"round": (R,), "reward": (R,), ...}} — per agent, plus "global average"; only the
    curves of :data:`PARTS` that every completed row has (the others were not shared)."""
    run = RunDir(Path(run_dir))
    path = run.metrics
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: not a `fedcharge train` run directory")
    rows = [r for r in run.read_csv(path, ("round", "agent", "user_type"))
            if r.get("status", "ok") == "ok" and r.get(M.REWARD.column) not in (None, "")]
    if not rows:
        raise ValueError(f"{path} has no completed rounds yet")
    keys = [k for k, _, _ in PARTS if all(r.get(k) not in (None, "") for r in rows)]
    try:  # a damaged row is refused, naming the file; never skipped
        last = max(int(r["round"]) for r in rows)
        for r in rows:
            int(r["agent"])
            for k in keys:
                float(r[k])
    except ValueError as exc:
        raise CorruptFileError(path, f"a row does not parse ({exc}): damaged?") from None
    try:
        info = run.read_info()
    except CorruptFileError:  # the curves need metrics.csv alone; only the check below needs run.json
        info = {}
    done = info.get("rounds_completed")
    if info.get("status") != "running" and isinstance(done, int) and last < done:
        raise CorruptFileError(path, f"holds rounds up to {last}, but run.json says {done} rounds completed (cut "
                                     "short?)")
    per: dict[str, dict[int, dict[str, float]]] = {}
    for r in rows:
        label = f"agent {r['agent']} ({r['user_type']})"
        per.setdefault(label, {})[int(r["round"])] = {k: float(r[k]) for k in keys}
    out: dict[str, dict[str, np.ndarray]] = {}
    for label in sorted(per, key=lambda s: int(s.split()[1])):
        rounds = sorted(per[label])
        out[label] = {"round": np.array(rounds)} | {
            k: np.array([per[label][i][k] for i in rounds]) for k in keys
        }
    all_rounds = sorted({int(r["round"]) for r in rows})
    glob = {"round": np.array(all_rounds)}
    for k in keys:
        glob[k] = np.array([np.mean([float(r[k]) for r in rows if int(r["round"]) == i]) for i in all_rounds])
    out["global average"] = glob
    return out


def _smooth(y: np.ndarray, w: int) -> np.ndarray:
    if w <= 1 or len(y) < 2:
        return y
    w = min(w, len(y))
    c = np.cumsum(np.insert(y, 0, 0.0))
    head = c[1:w] / np.arange(1, w)
    return np.concatenate([head, (c[w:] - c[:-w]) / w])


def plot_training_curves(run_dir: str | os.PathLike[str], out: str | os.PathLike[str] | None = None,
                         window: int | None = None) -> Path:
    """Write the Fig. 5 PNG (default ``run_dir/training.png``) and return its path."""
    data = read_training_metrics(run_dir)
    n = len(data)
    ncols = 2
    nrows = max(2, math.ceil(n / ncols))
    fig, axes = plt.subplots(nrows, ncols, figsize=(11, 3.6 * nrows), sharex=True, squeeze=False)
    n_rounds = max(len(d["round"]) for d in data.values())
    w = window if window is not None else max(1, n_rounds // 25)
    for ax, (label, d) in zip(axes.flat, data.items()):
        for key, name, color in (p for p in PARTS if p[0] in d):
            ax.plot(d["round"], d[key], color=color, alpha=0.25, lw=0.8)
            ax.plot(d["round"], _smooth(d[key], w), color=color, lw=1.8, label=name)
        ax.axhline(0.0, color="0.6", lw=0.6)
        ax.set_title(label)
        ax.set_ylabel("episode reward (round mean)")
        ax.grid(alpha=0.3)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    for ax in axes[-1]:
        ax.set_xlabel("federated round")
    axes.flat[0].legend(loc="lower right", fontsize=8)
    fig.suptitle(f"Training reward per agent and global average ({Path(run_dir).name}; "
                 f"thick: moving average over {w})", fontsize=11)
    fig.tight_layout()
    path = Path(out) if out is not None else RunDir(Path(run_dir)).training_png
    atomic_write(path, lambda p: fig.savefig(p, dpi=110, format="png", metadata=PNG_METADATA))
    plt.close(fig)
    return path


def plot_learning_curve(run_dir: str | os.PathLike[str], out: str | os.PathLike[str]) -> Path:
    """The global model's share of optimal savings against the round, one line per user type, from
    ``DIR/learning_curve.csv`` (``fedcharge evaluate``); each type's MPC share (``DIR/evaluation.csv``,
    where it was evaluated) as a dashed line of the same colour. Writes ``out`` and returns its path."""
    run = RunDir(Path(run_dir))
    if not run.learning_curve.is_file():
        raise FileNotFoundError(f"{run.learning_curve} not found: `fedcharge evaluate DIR` computes it")
    rows = run.read_csv(run.learning_curve)
    if not rows:
        raise ValueError(f"{run.learning_curve} has no rows")
    mpc = {}
    if run.evaluation_csv.is_file():
        mpc = {r["user_type"]: float(r["share_of_optimal_savings"]) for r in run.read_csv(run.evaluation_csv)
               if r["controller"] == "mpc" and r["user_type"] != "all" and r["share_of_optimal_savings"] != ""}
    types = list(dict.fromkeys(r["user_type"] for r in rows if r["user_type"] != "all"))
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    for i, ut in enumerate(types):
        pts = sorted((int(r["round"]), float(r["share_of_optimal_savings"])) for r in rows if r["user_type"] == ut)
        color = f"C{i}"
        ax.plot([p[0] for p in pts], [p[1] for p in pts], "o-", color=color, lw=1.6, ms=4, label=f"policy, {ut}")
        if ut in mpc:
            ax.axhline(mpc[ut], color=color, ls="--", lw=1.0, label=f"MPC, {ut}")
    ax.set_xlabel("federated round")
    ax.set_ylabel("share of optimal savings")
    ax.grid(alpha=0.3)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.legend(fontsize=8, ncol=2, loc="lower right")
    n = rows[0]["sessions"]
    ax.set_title(f"Learning curve of the global model ({n} evaluation sessions per type)", fontsize=10)
    fig.tight_layout()
    path = Path(out)
    atomic_write(path, lambda p: fig.savefig(p, dpi=110, format="png", metadata=PNG_METADATA))
    plt.close(fig)
    return path

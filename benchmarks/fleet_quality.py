"""A fleet end to end, as a user runs it: ``fedcharge train`` + ``fedcharge evaluate``, timed, on real CAISO days.

    python benchmarks/fleet_quality.py                                  # configs/fleet.yaml as shipped
    python benchmarks/fleet_quality.py --config configs/fleet-private.yaml
    python benchmarks/fleet_quality.py --set '{"federation": {"num_rounds": 40}}' --name short

Writes OUT/NAME/config.yaml (``--config`` with the real CAISO 2017 file as its prices and the ``--set``
overrides, nested JSON), runs ``fedcharge train --config OUT/NAME/config.yaml --out OUT/NAME/run`` and
``fedcharge evaluate OUT/NAME/run`` in subprocesses (what a user types), and prints: the wall-clock time of
each, epsilon where the run is private (run.json), and the fleet's scores: the share of optimal savings pooled
and per user type (policy, MPC, threshold; evaluation.json), the median and worst EV and the EVs below 0 or
below the threshold rule (fleet_evaluation.csv: every EV on ``evaluation.sessions_per_client`` sessions of its
own habits on the real evaluation days, with its own battery), and the targets of a fleet that learns
uniformly well (pooled and median EV >= 0.9x the MPC's, every EV >= 0). Writes OUT/NAME/summary.json and,
with ``--figure PNG``, the per-EV figure (fedcharge.plots.fleet).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import yaml

REPO = Path(__file__).resolve().parents[1]
CAISO = REPO.parent / "shared" / "data" / "CAISO_LoadSettlementPriceReport_2017_Jan01-Jun19.xlsx"


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", type=Path, default=REPO / "configs" / "fleet.yaml")
    ap.add_argument("--caiso", type=Path, default=CAISO)
    ap.add_argument("--set", default="{}", help="nested JSON of settings over the config")
    ap.add_argument("--name", default=None, help="run name (default: the config's stem)")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "out" / "fleet_quality")
    ap.add_argument("--figure", type=Path, default=None, help="write the per-EV figure here")
    ap.add_argument("--skip-train", action="store_true", help="evaluate the run already in OUT/NAME/run")
    args = ap.parse_args(argv)
    if not args.caiso.is_file():
        raise SystemExit(f"CAISO file not found: {args.caiso}")
    if args.figure is not None and (args.figure.suffix.lower() != ".png"
                                    or args.figure.resolve() in (args.config.resolve(), args.caiso.resolve())):
        raise SystemExit(f"--figure {args.figure}: give a new .png path (not one of the inputs)")
    try:
        over = json.loads(args.set)
    except json.JSONDecodeError as exc:
        raise SystemExit(f"--set: not JSON: {exc}") from None
    base = yaml.safe_load(args.config.read_text()) or {}
    cfg = _merge(_merge(base, {"prices": {"source": "caiso", "path": str(args.caiso.resolve())}}), over)
    d = args.out / (args.name or args.config.stem)
    d.mkdir(parents=True, exist_ok=True)
    (d / "config.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    exe = [sys.executable, "-m", "fedcharge.cli"]
    t0 = time.perf_counter()
    if not args.skip_train:
        _run(exe + ["train", "--config", str(d / "config.yaml"), "--out", str(d / "run"), "--overwrite"])
    t1 = time.perf_counter()
    _run(exe + ["evaluate", str(d / "run")])
    t2 = time.perf_counter()

    summary = {"name": d.name, "config": str(args.config), "set": over, "train_s": round(t1 - t0, 1),
               "evaluate_s": round(t2 - t1, 1)} | scores(d / "run")
    p, m = summary["pooled"]["policy"]["all"], summary["pooled"]["mpc"]["all"]
    summary["targets"] = {"pooled_vs_mpc": p / m,
                          "median_vs_mpc_median": summary["median_ev"] / summary["mpc_median_ev"],
                          "every_ev_at_least_0": summary["evs_below_0"] == 0}
    (d / "summary.json").write_text(json.dumps(summary, indent=2))
    pooled, spent = summary["pooled"], summary["epsilon"] is not None
    print(f"\n== {d.name}: train {summary['train_s']:.0f} s + evaluate {summary['evaluate_s']:.0f} s"
          + (f", epsilon {summary['epsilon']:.2f} at delta {summary['delta']:g}" if spent else "")
          + f"; {summary['evs']} EVs x {summary['sessions_per_ev']} sessions (real CAISO evaluation days)")
    print("| controller | standard | early | overtime | all |\n|---|---|---|---|---|")
    for c in ("policy", "mpc", "threshold"):
        s = pooled[c]
        print(f"| {c} | {s['standard']:.3f} | {s['early']:.3f} | {s['overtime']:.3f} | {s['all']:.3f} |")
    t = summary["targets"]
    print(f"pooled {p:.3f} = {t['pooled_vs_mpc']:.3f}x MPC; median EV {summary['median_ev']:.3f} = "
          f"{t['median_vs_mpc_median']:.3f}x MPC's median {summary['mpc_median_ev']:.3f}; worst EV "
          f"{summary['worst_ev']:.3f} (EV {summary['worst_ev_id']}); {summary['evs_below_0']} EVs below 0, "
          f"{summary['evs_below_threshold']} below the threshold rule")
    if args.figure:
        from fedcharge.plots.fleet import plot_fleet_shares

        print(f"wrote {plot_fleet_shares(d / 'run', args.figure)}")
    return 0


def scores(run_dir: Path, controllers: tuple[str, ...] = ("policy", "mpc", "threshold")) -> dict:
    """A fleet run's scores after ``fedcharge evaluate``: the pooled share per controller and user type
    (evaluation.json), the policy's (and the MPC's) median EV, its worst EV and the EVs below 0 or below the
    threshold rule (fleet_evaluation.csv), the rounds and epsilon (run.json)."""
    ev = json.loads((run_dir / "evaluation.json").read_text())
    info = json.loads((run_dir / "run.json").read_text())
    fleet = pd.read_csv(run_dir / "fleet_evaluation.csv")
    share = fleet.pivot_table(index="ev", columns="controller", values="share_of_optimal_savings", aggfunc="first")
    pol = share["policy"].dropna()
    spent = (info.get("privacy") or {}).get("spent") or {}
    out = {"rounds": info.get("rounds_completed"), "epsilon": spent.get("epsilon"), "delta": spent.get("delta"),
           "pooled": {c: {ut: _share(ev, c, ut) for ut in ("standard", "early", "overtime", "all")}
                      for c in controllers},
           "median_ev": float(np.median(pol)), "worst_ev": float(pol.min()), "worst_ev_id": int(pol.idxmin()),
           "evs_below_0": int((pol < 0).sum()), "evs": int(pol.size), "sessions_per_ev": int(fleet["sessions"].max())}
    if "mpc" in controllers:
        out["mpc_median_ev"] = float(np.median(share["mpc"].dropna()))
    if "threshold" in controllers:
        out["evs_below_threshold"] = int((share["policy"] < share["threshold"]).sum())
    return out


def _share(ev: dict, controller: str, user_type: str) -> float:
    """evaluation.json's pooled share of ``controller`` for ``user_type`` ('all': every session)."""
    row = next(r for r in ev["summary"] if r["controller"] == controller and r["user_type"] == user_type)
    return float(row["share_of_optimal_savings"])


def _run(cmd: list[str]) -> None:
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode:
        raise SystemExit(f"{' '.join(cmd)} failed ({r.returncode}):\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}")


if __name__ == "__main__":
    raise SystemExit(main())

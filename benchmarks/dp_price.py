"""The price of differential privacy: a fleet's share of optimal savings against epsilon.

    python benchmarks/dp_price.py                              # 100 EVs, 10 a round, sigma 0 (no DP), 1, 4, 16
    python benchmarks/dp_price.py --noise 0 4 --rounds 10      # shorter
    python benchmarks/dp_price.py --skip-train --out DIR       # re-evaluate the runs in DIR

Trains ``--config`` (default configs/fleet.yaml: 100 EVs with personal variation, Flower sampling 10
a round) on the real CAISO 2017 file once per noise multiplier of ``--noise`` (0: DP off; else
``federation.dp`` with that sigma and the config's clipping norm, or ``--clip``), through
``fedcharge.launch.training.train`` (what ``fedcharge train`` runs), then scores each run's
global model EV by EV (``fedcharge evaluate``'s fleet evaluation: each EV on
``evaluation.sessions_per_client`` evaluation-day sessions of its own, with its own battery) with
the MPC reference beside it. Prints, per sigma: epsilon at the config's delta after the run (Flower's
RDP accountant, as recorded in run.json), the share per user type and pooled, and the fleet's
median and worst EV; for the run without DP, the median L2 norm of the EVs' raw updates (what
the clipping norm clips). Writes OUT/dp_price.json.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
CAISO = REPO.parent / "shared" / "data" / "CAISO_LoadSettlementPriceReport_2017_Jan01-Jun19.xlsx"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", type=Path, default=REPO / "configs" / "fleet.yaml")
    ap.add_argument("--caiso", type=Path, default=CAISO)
    ap.add_argument("--noise", type=float, nargs="+", default=[0.0, 1.0, 4.0, 16.0],
                    help="noise multipliers sigma (0: no DP)")
    ap.add_argument("--clip", type=float, default=None, help="clipping norm (default: the config's)")
    ap.add_argument("--rounds", type=int, default=30, help="federated rounds per run")
    ap.add_argument("--episodes", type=int, default=20, help="sessions per sampled EV per round")
    ap.add_argument("--sessions", type=int, default=10, help="evaluation sessions per EV")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "out" / "dp_price")
    ap.add_argument("--skip-train", action="store_true")
    args = ap.parse_args(argv)

    import logging

    from fedcharge.config import load_config
    from fedcharge.evaluation.runs import evaluate_run
    from fedcharge.launch.training import train
    from fedcharge.prices import load_prices
    from fedcharge.rundir import RunDir

    logging.getLogger("flwr").setLevel(logging.WARNING)
    if not args.caiso.is_file():
        raise SystemExit(f"CAISO file not found: {args.caiso}")
    results = []
    prices = None
    for sigma in args.noise:
        dp = {"enabled": sigma > 0}
        if sigma > 0:
            dp |= {"noise_multiplier": sigma, "max_epsilon": None} | ({"clipping_norm": args.clip} if args.clip else {})
        cfg = load_config(args.config, overrides={
            "prices": {"source": "caiso", "path": str(args.caiso)},
            "federation": {"num_rounds": args.rounds, "episodes_per_round": args.episodes, "eval_every": 0, "dp": dp},
            "evaluation": {"sessions_per_client": args.sessions},
        })
        prices = prices or load_prices(cfg.prices)
        out = args.out / (f"sigma_{sigma:g}" if sigma > 0 else "no_dp")
        t0 = time.perf_counter()
        if not args.skip_train:
            train(cfg, out, progress=False, overwrite=True)
        t_train = time.perf_counter() - t0
        res = evaluate_run(out, cfg, ["uncontrolled", "optimal", "mpc", "policy"], prices=prices)
        info = json.loads((out / "run.json").read_text())
        spent = (info.get("privacy") or {}).get("spent") or {}
        shares = res.fleet[res.fleet.controller == "policy"]["share_of_optimal_savings"].dropna()
        row = {"sigma": sigma, "clipping_norm": cfg.federation.dp.clipping_norm if sigma > 0 else None,
               "epsilon": spent.get("epsilon"), "delta": spent.get("delta"), "rounds": info.get("rounds_completed"),
               "train_s": round(t_train, 1),
               "share": {ut: res.share("policy", ut) for ut in ("standard", "early", "overtime", "all")},
               "mpc_share": {ut: res.share("mpc", ut) for ut in ("standard", "early", "overtime", "all")},
               "ev_median": float(np.median(shares)), "ev_worst": float(shares.min()),
               "ev_best": float(shares.max())}
        if sigma == 0:
            row["update_norm_median"] = _update_norm_median(RunDir(out))
        results.append(row)
        print(json.dumps(row), flush=True)
    print("\n== share of optimal savings of the global model, EV by EV "
          f"({args.sessions} evaluation sessions per EV, real CAISO evaluation days)")
    print("| sigma | epsilon (delta) | standard | early | overtime | all | median EV | worst EV |")
    print("|---|---|---|---|---|---|---|---|")
    for r in results:
        eps = "no DP" if r["epsilon"] is None else f"{r['epsilon']:.2f} ({r['delta']:g})"
        s = r["share"]
        print(f"| {r['sigma']:g} | {eps} | {s['standard']:.3f} | {s['early']:.3f} | {s['overtime']:.3f} | "
              f"{s['all']:.3f} | {r['ev_median']:.3f} | {r['ev_worst']:.3f} |")
    m = results[0]["mpc_share"]
    print(f"| MPC | | {m['standard']:.3f} | {m['early']:.3f} | {m['overtime']:.3f} | {m['all']:.3f} | | |")
    for r in results:
        if "update_norm_median" in r:
            print(f"median L2 norm of an EV's raw update (no DP): {r['update_norm_median']:.3f}")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "dp_price.json").write_text(json.dumps(results, indent=2))
    print(f"wrote {args.out / 'dp_price.json'}")
    return 0


def _update_norm_median(run) -> float:
    """Median over the EVs of the L2 norm of their last upload minus the global model they started from."""
    rows = run.read_csv(run.metrics)
    last: dict[int, int] = {}
    for r in rows:
        if r["status"] == "ok":
            last[int(r["agent"])] = max(last.get(int(r["agent"]), 0), int(r["round"]))
    norms = []
    for agent, rnd in last.items():
        up, start = run.load_weights(agent), run.load_weights("global", round=rnd - 1)
        norms.append(float(np.sqrt(sum(float(np.sum((up[k] - start[k]) ** 2)) for k in up))))
    return float(np.median(norms))


if __name__ == "__main__":
    raise SystemExit(main())

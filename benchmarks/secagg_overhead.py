"""SecAgg+'s price: a round's wall time against the clients a round, with and without secure aggregation.
Prints figures; not a test.

    python benchmarks/secagg_overhead.py                       # 10, 30, 100, 300 clients a round
    python benchmarks/secagg_overhead.py --clients 3 10 --rounds 4 --shares 1.0

For each number of clients per round, fedcharge's default set-up (the embedded price model) trains a
fleet of that many EVs, all sampled every round, on Flower's simulation runtime (what ``fedcharge
train`` runs), side by side in this one run, each set-up in its own process: ``federation.secagg`` off,
on with each ``--shares`` value of ``federation.secagg.num_shares`` (a proportion <= 1 of the round's
clients, or an odd count: the neighbourhood each client's secret is split among), and the proportion 1.0
(every client shares with every other) only up to ``--all-shares-up-to`` clients (its cost grows with the
square of the clients). Printed per set-up: the median wall time of the rounds after the first (the first
carries Ray's start-up and the ClientApps' imports), the same per client, the overhead against the plain
round, and the largest difference between the SecAgg+ global model and the plain mean of its clients'
own weights (their node-side state files of the last round), against the bound 2 * clipping_range /
quantization_range.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _child(n: int, shares: float | None, args: argparse.Namespace, out: Path) -> None:
    """One set-up: train; JSON on the last stdout line."""
    import logging

    import numpy as np

    from fedcharge.config import load_config
    from fedcharge.launch.training import train
    from fedcharge.learner import SACAgent
    from fedcharge.rundir import RunDir

    logging.getLogger("flwr").setLevel(logging.WARNING)
    cfg = load_config(None, overrides={
        "fleet": {"size": n},
        "federation": {"num_rounds": args.rounds, "episodes_per_round": args.episodes, "eval_every": 0,
                       "secagg": {"enabled": shares is not None, "num_shares": shares or 1.0}},
        "hybrid": {"enabled": False},  # the policy's federation is what SecAgg+ is timed on
    })
    secagg = shares is not None
    t0 = time.perf_counter()
    train(cfg, out, progress=False, overwrite=True)
    total = time.perf_counter() - t0
    run = RunDir(out)
    walls = [float(r["wall_s"]) for r in run.read_csv(run.rounds)]
    err = None
    if secagg:
        g = run.load_weights("global", round=args.rounds)
        own = [SACAgent.load(run.state.file(i, args.rounds)).get_weights() for i in range(n)]
        err = max(float(np.max(np.abs(g[k] - np.mean([w[k] for w in own], axis=0)))) for k in g)
    print(json.dumps({"n": n, "shares": shares, "round_s": statistics.median(walls[1:]), "first_s": walls[0],
                      "total_s": total, "max_error": err,
                      "bound": 2 * cfg.federation.secagg.clipping_range / cfg.federation.secagg.quantization_range}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--clients", type=int, nargs="+", default=[10, 30, 100, 300], help="clients a round (the fleet)")
    ap.add_argument("--shares", type=float, nargs="+", default=[11.0],
                    help="federation.secagg.num_shares values to run at every size")
    ap.add_argument("--all-shares-up-to", type=int, default=30,
                    help="also run num_shares 1.0 (all) up to this many clients")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--episodes", type=int, default=1, help="sessions per client per round")
    ap.add_argument("--out", default="/tmp/fedcharge-secagg-overhead")
    ap.add_argument("--child", nargs=2, metavar=("N", "SHARES"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        _child(int(args.child[0]), None if args.child[1] == "plain" else float(args.child[1]), args, Path(args.out))
        return
    rows = []
    for n in args.clients:
        setups = ["plain"] + [f"{s:g}" for s in args.shares] + (
            ["1"] if n <= args.all_shares_up_to and 1.0 not in args.shares else [])
        for setup in setups:
            out = Path(args.out) / f"n{n}_{setup}"
            cmd = [sys.executable, __file__, "--child", str(n), setup, "--rounds", str(args.rounds),
                   "--episodes", str(args.episodes), "--out", str(out)]
            res = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
            if res.returncode != 0:
                sys.exit(f"n={n} {setup} failed:\n{res.stderr[-3000:]}")
            rows.append(json.loads(res.stdout.strip().splitlines()[-1]))
            print(f"  n={n} {'plain' if setup == 'plain' else 'SecAgg+ num_shares ' + setup}: "
                  f"{rows[-1]['round_s']:.2f} s/round", flush=True)
    print(f"\n{args.rounds} rounds, {args.episodes} session(s) per client per round; median of rounds 2..{args.rounds}")
    print("| clients | set-up | s/round | ms/round per client | overhead s | max abs(global - mean) (bound) |")
    print("|---|---|---|---|---|---|")
    for n in args.clients:
        mine = [r for r in rows if r["n"] == n]
        plain = next(r for r in mine if r["shares"] is None)
        for r in mine:
            name = "plain" if r["shares"] is None else f"SecAgg+, num_shares {r['shares']:g}"
            over = "" if r["shares"] is None else f"{r['round_s'] - plain['round_s']:.2f}"
            err = "" if r["max_error"] is None else f"{r['max_error']:.1e} ({r['bound']:.1e})"
            print(f"| {n} | {name} | {r['round_s']:.2f} | {1000 * r['round_s'] / n:.0f} | {over} | {err} |")


if __name__ == "__main__":
    main()

"""SecAgg+'s price: a round's wall time with and without secure aggregation. Prints figures; not a test.

    python benchmarks/secagg_overhead.py                    # 3 and 10 clients a round, 6 rounds each
    python benchmarks/secagg_overhead.py --clients 3 --rounds 4

For each number of clients per round, fedcharge's default set-up (the embedded price model) trains a
fleet of that many EVs, all sampled every round, on Flower's simulation runtime (what ``fedcharge
train`` runs), once with ``federation.secagg`` off and once on, side by side in this one run, each in
its own process. Printed per set-up: the median wall time of the rounds after the first (the first
carries Ray's start-up and the ClientApps' imports), the overhead in seconds and as a ratio, and the
largest difference between the SecAgg+ global model and the plain mean of its clients' own weights
(their node-side state files of the last round), against the bound 2 * clipping_range /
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


def _child(n: int, secagg: bool, args: argparse.Namespace, out: Path) -> None:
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
                       "secagg": {"enabled": secagg}},
    })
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
    print(json.dumps({"n": n, "secagg": secagg, "round_s": statistics.median(walls[1:]), "first_s": walls[0],
                      "total_s": total, "max_error": err,
                      "bound": 2 * cfg.federation.secagg.clipping_range / cfg.federation.secagg.quantization_range}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--clients", type=int, nargs="+", default=[3, 10], help="clients a round (the whole fleet)")
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--episodes", type=int, default=1, help="sessions per client per round")
    ap.add_argument("--out", default="/tmp/fedcharge-secagg-overhead")
    ap.add_argument("--child", nargs=2, metavar=("N", "SECAGG"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        _child(int(args.child[0]), args.child[1] == "1", args, Path(args.out))
        return
    rows = []
    for n in args.clients:
        for secagg in (False, True):
            out = Path(args.out) / f"n{n}_{'secagg' if secagg else 'plain'}"
            cmd = [sys.executable, __file__, "--child", str(n), "1" if secagg else "0", "--rounds", str(args.rounds),
                   "--episodes", str(args.episodes), "--out", str(out)]
            res = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
            if res.returncode != 0:
                sys.exit(f"n={n} secagg={secagg} failed:\n{res.stderr[-3000:]}")
            rows.append(json.loads(res.stdout.strip().splitlines()[-1]))
            print(f"  n={n} secagg={secagg}: {rows[-1]['round_s']:.2f} s/round", flush=True)
    print(f"\n{args.rounds} rounds, {args.episodes} session(s) per client per round; median of rounds 2..{args.rounds}")
    print(f"{'clients':>8} {'plain s/round':>14} {'SecAgg+ s/round':>16} {'overhead s':>11} {'ratio':>6} "
          f"{'max |global - mean|':>20} {'bound':>9}")
    for n in args.clients:
        p, s = [r for r in rows if r["n"] == n]
        print(f"{n:>8} {p['round_s']:>14.2f} {s['round_s']:>16.2f} {s['round_s'] - p['round_s']:>11.2f} "
              f"{s['round_s'] / p['round_s']:>6.2f} {s['max_error']:>20.2e} {s['bound']:>9.2e}")


if __name__ == "__main__":
    main()

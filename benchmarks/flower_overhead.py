"""Flower overhead per round and end-to-end wall time of the paper run (figures, not a test).

    python benchmarks/flower_overhead.py                      # paper run: 3 agents x 250 rounds
    python benchmarks/flower_overhead.py --rounds 20          # shorter
    python benchmarks/flower_overhead.py --rounds 20 --compare-state   # file vs context.state
    python benchmarks/flower_overhead.py --runtime superlink  # `flwr run` + private local SuperLink
    python benchmarks/flower_overhead.py --rounds 40 --client-num-cpus 0.6 1.0   # Ray actors: 3, then 2

Per round (from DIR/rounds.csv written by the ServerApp): wall time of the round (configure ->
aggregate) minus the longest local training time measured inside the clients (train_round only,
the agents train in parallel); the agents' state save+load time is reported separately. Round 1
carries the runtime start-up (Ray, actors, imports) and is reported on its own.
"""

from __future__ import annotations

import argparse
import csv
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _summary(out: Path, total_wall: float, label: str) -> dict[str, float]:
    with (out / "rounds.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    wall = np.array([float(r["wall_s"]) for r in rows])
    tmax = np.array([float(r["train_time_max"]) for r in rows])
    st = np.array([float(r["state_time_mean"]) for r in rows])
    later = slice(1, None)
    over = wall[later] - tmax[later]
    res = {
        "rounds": len(rows),
        "end_to_end_s": total_wall,
        "first_round_s": float(wall[0]),
        "round_wall_mean_s": float(wall[later].mean()) if len(rows) > 1 else float("nan"),
        "train_time_max_mean_s": float(tmax[later].mean()) if len(rows) > 1 else float("nan"),
        "overhead_mean_s": float(over.mean()) if len(rows) > 1 else float("nan"),
        "overhead_median_s": float(np.median(over)) if len(rows) > 1 else float("nan"),
        "state_time_mean_s": float(st[later].mean()) if len(rows) > 1 else float("nan"),
        "startup_s": float(total_wall - wall.sum()),
    }
    print(f"\n== {label}")
    print(f"  rounds                          {res['rounds']}")
    print(f"  end-to-end wall time            {res['end_to_end_s']:8.2f} s")
    print(f"  outside rounds (start/stop)     {res['startup_s']:8.2f} s")
    print(f"  round 1 (incl. actor start-up)  {res['first_round_s']:8.2f} s")
    print(f"  later rounds: wall              {res['round_wall_mean_s']:8.3f} s/round")
    print(f"  later rounds: local training    {res['train_time_max_mean_s']:8.3f} s/round (slowest client)")
    print(f"  Flower overhead per round       {res['overhead_mean_s']:8.3f} s mean, "
          f"{res['overhead_median_s']:.3f} s median")
    print(f"  agent state save+load / client  {res['state_time_mean_s']:8.3f} s/round")
    return res


def run_once(rounds: int, runtime: str, state_store: str, config: str | None, label: str,
             client_num_cpus: float | None = None) -> dict[str, float]:
    import logging

    from fedcharge.config import load_config
    from fedcharge.launch.training import train

    logging.getLogger("flwr").setLevel(logging.WARNING)
    cfg = load_config(config)
    cfg.federation.num_rounds = rounds
    if client_num_cpus is not None:  # Ray actors = floor(CPUs / client_num_cpus)
        cfg.federation.client_num_cpus = client_num_cpus
    # the clients' timings are opt-in round metrics (they grow with the session length)
    cfg.federation.share_metrics = sorted(set(cfg.federation.share_metrics) | {"train-time", "state-time"})
    with tempfile.TemporaryDirectory(prefix="fcbench-") as d:
        out = Path(d) / "run"
        t0 = time.perf_counter()
        train(cfg, out, runtime=runtime, state_store=state_store, progress=False)
        wall = time.perf_counter() - t0
        return _summary(out, wall, label)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=250, help="federated rounds (paper: 250)")
    ap.add_argument("--config", default="configs/paper.yaml" if Path("configs/paper.yaml").is_file() else None)
    ap.add_argument("--runtime", default="simulation", choices=["simulation", "superlink"])
    ap.add_argument("--state-store", default="file", choices=["file", "context"])
    ap.add_argument("--compare-state", action="store_true", help="run with both state stores")
    ap.add_argument("--compare-runtime", action="store_true", help="run on both runtimes")
    ap.add_argument("--client-num-cpus", type=float, nargs="+", default=[None],
                    help="federation.client_num_cpus, one run each (default: the config's)")
    args = ap.parse_args(argv)
    runs = [(args.runtime, args.state_store)]
    if args.compare_state:
        runs = [(args.runtime, "file"), (args.runtime, "context")]
    if args.compare_runtime:
        runs = [("simulation", args.state_store), ("superlink", args.state_store)]
    for runtime, store in runs:
        for cpus in args.client_num_cpus:
            run_once(args.rounds, runtime, store, args.config,
                     f"{runtime} runtime, state in {store}, 3 agents x {args.rounds} rounds"
                     + (f", client_num_cpus {cpus:g}" if cpus is not None else ""), client_num_cpus=cpus)
    return 0


if __name__ == "__main__":
    sys.exit(main())

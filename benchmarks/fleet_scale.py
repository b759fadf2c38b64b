"""Scale: a round's cost and memory for fleets of 3 to 3,000 simulated EV clients. Prints figures; not a test.

    python benchmarks/fleet_scale.py                          # N = 3, 30, 300, 3000; 10 sampled where N >= 30
    python benchmarks/fleet_scale.py --sizes 3 30 --rounds 4  # shorter

Each fleet size trains in its own process (``fedcharge.launch.training.train`` on Flower's
simulation runtime, what ``fedcharge train`` runs): fedcharge's default set-up (the embedded price
model, no files needed) with ``fleet.size`` = N, ``--episodes`` sessions per sampled EV per round
(``sac.learning_starts`` and ``sac.batch_size`` below one round's transitions, so that every sampled
EV does its gradient steps in its first round) and, where N >= 30, Flower sampling ``--sampled`` EVs a
round (``federation.fraction_train`` = sampled / N).
The parent samples the resident memory of that process and all its children (Ray's workers
included) every 0.2 s from /proc. After training, the global model of every round is scored on
``--sessions`` evaluation sessions per user type (the MPC-free share of optimal savings: uncontrolled
and optimal references only), and the time to the first round at ``--target`` share is the sum of the
rounds' wall times up to it. Printed per N: clients per round, the median wall time of the rounds
after the first (the first carries Ray's start-up), the start-up, the peak memory, the time to the
target share. The claim to check: cost grows with the clients sampled per round, not with N.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _rss_kib(pid: int) -> int:
    try:
        for line in (Path("/proc") / str(pid) / "status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def _child(n: int, args: argparse.Namespace, out: Path) -> None:
    """One fleet size: train, then score every round's global model; JSON on the last stdout line."""
    import logging

    from fedcharge.config import load_config
    from fedcharge.evaluation.controllers import PolicyController
    from fedcharge.evaluation.play import play_controllers
    from fedcharge.evaluation.sessions import draw_evaluation_sessions
    from fedcharge.launch.training import train
    from fedcharge.prices import load_prices
    from fedcharge.rundir import RunDir

    logging.getLogger("flwr").setLevel(logging.WARNING)
    sampled = n if n < 30 else args.sampled
    cfg = load_config(None, overrides={
        "fleet": {"size": n},
        "federation": {"num_rounds": args.rounds, "episodes_per_round": args.episodes, "eval_every": 0,
                       "fraction_train": sampled / n, "min_train_nodes": sampled,
                       "min_available_nodes": n},
        "sac": {"learning_starts": args.learning_starts, "batch_size": args.batch},
        "evaluation": {"sessions_per_type": args.sessions},
        "hybrid": {"enabled": False},  # the policy's federation is what scales here
    })
    t0 = time.perf_counter()
    train(cfg, out, progress=False, overwrite=True)
    total = time.perf_counter() - t0
    run = RunDir(out)
    walls = [float(r["wall_s"]) for r in run.read_csv(run.rounds)]
    counts = [int(r["ok"]) for r in run.read_csv(run.rounds)]
    prices = load_prices(cfg.prices)
    sessions = draw_evaluation_sessions(cfg, prices)
    shares = {}
    for r in range(1, args.rounds + 1):
        res = play_controllers(cfg, prices, sessions, [PolicyController(run.load_policy("global", round=r))])
        shares[r] = res.share("policy", "all")
    reach = next((r for r in range(1, args.rounds + 1) if shares[r] >= args.target), None)
    print(json.dumps({"n": n, "sampled": sampled, "clients_per_round": statistics.median(counts),
                      "round_s": statistics.median(walls[1:]) if len(walls) > 1 else walls[0],
                      "first_round_s": walls[0], "outside_rounds_s": total - sum(walls),
                      "shares": shares, "rounds_to_target": reach,
                      "time_to_target_s": None if reach is None else sum(walls[:reach])}))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[3, 30, 300, 3000])
    ap.add_argument("--sampled", type=int, default=10, help="EVs Flower samples a round where N >= 30")
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--episodes", type=int, default=20, help="sessions per sampled EV per round")
    ap.add_argument("--sessions", type=int, default=50, help="evaluation sessions per user type")
    ap.add_argument("--target", type=float, default=0.5, help="share of optimal savings to time")
    ap.add_argument("--batch", type=int, default=64, help="sac.batch_size: below one round's transitions")
    ap.add_argument("--learning-starts", type=int, default=64,
                    help="sac.learning_starts: below one round's transitions, so that every sampled EV updates "
                    "in its first round (a fleet of 3,000 samples each EV about once in 8 rounds)")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "out" / "fleet_scale")
    ap.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child is not None:
        _child(args.child, args, args.out / f"n{args.child}")
        return 0

    rows = []
    for n in args.sizes:
        cmd = [sys.executable, __file__, "--child", str(n), "--sampled", str(args.sampled),
               "--rounds", str(args.rounds), "--episodes", str(args.episodes), "--sessions", str(args.sessions),
               "--target", str(args.target),
               "--learning-starts", str(args.learning_starts), "--batch", str(args.batch),
               "--out", str(args.out)]
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        peak, stop = [0], threading.Event()

        def sample(p: subprocess.Popen = proc) -> None:
            from fedcharge.launch.supervisor import descendants

            while not stop.is_set():
                peak[0] = max(peak[0], sum(_rss_kib(q) for q in [p.pid, *descendants(p.pid)]))
                time.sleep(0.2)

        th = threading.Thread(target=sample, daemon=True)
        th.start()
        out, _ = proc.communicate()
        stop.set()
        th.join()
        if proc.returncode != 0:
            print(f"N = {n}: the run failed (exit {proc.returncode})", flush=True)
            continue
        row = json.loads(out.strip().splitlines()[-1]) | {"peak_rss_mib": peak[0] / 1024}
        rows.append(row)
        print(json.dumps(row), flush=True)
    print(f"\n== fleets on Flower's simulation runtime, {args.episodes} sessions per sampled EV per round, "
          f"{args.rounds} rounds (this machine: {_cores()} cores)")
    print("| EVs (N) | sampled per round | s per round (median, rounds 2..) | first round s | peak memory MiB | "
          f"rounds to share {args.target:g} | s to share {args.target:g} |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        t = "not reached" if r["time_to_target_s"] is None else f"{r['time_to_target_s']:.0f}"
        k = "not reached" if r["rounds_to_target"] is None else str(r["rounds_to_target"])
        print(f"| {r['n']} | {r['clients_per_round']:g} | {r['round_s']:.2f} | {r['first_round_s']:.1f} | "
              f"{r['peak_rss_mib']:.0f} | {k} | {t} |")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "fleet_scale.json").write_text(json.dumps(rows, indent=2))
    print(f"wrote {args.out / 'fleet_scale.json'}")
    return 0


def _cores() -> int:
    import os

    return len(os.sched_getaffinity(0))


if __name__ == "__main__":
    raise SystemExit(main())

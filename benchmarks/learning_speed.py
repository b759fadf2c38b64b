"""Does federation help the agents learn quickly? Share of optimal savings against training round.

    python benchmarks/learning_speed.py                                   # 3 modes x 3 seeds, quality set-up
    python benchmarks/learning_speed.py --modes federated,local --seeds 0 --every 20   # shorter
    python benchmarks/learning_speed.py --skip-train --out DIR            # re-score the runs in DIR
    python benchmarks/learning_speed.py --reuse --out DIR                 # train only what DIR lacks

Trains ``--config`` (default configs/quality.yaml) on the real CAISO 2017 file in each of the
``--modes`` (federated, local-only, centralized) with each ``federation.seed`` of ``--seeds``,
through ``fedcharge.launch.training.train`` (what ``fedcharge train`` runs). Every ``--every``
rounds its policy is scored on the same ``--sessions`` evaluation sessions per user type (the
config's evaluation seed): the global model's checkpoint of that round (federated, centralized),
or, local-only, each agent's own upload after that round (the run is trained in segments of
``--every`` rounds with ``--resume``, which continues it exactly, and the uploads are copied after
each). Prints the mean share over the user types per round and mode (mean and range over the
seeds) and the first scored round at which each run reaches 0.9 x its final share; writes
OUT/learning_speed.json and OUT/learning_speed.png.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CAISO = REPO.parent / "shared" / "data" / "CAISO_LoadSettlementPriceReport_2017_Jan01-Jun19.xlsx"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", type=Path, default=REPO / "configs" / "quality.yaml")
    ap.add_argument("--caiso", type=Path, default=CAISO)
    ap.add_argument("--modes", default="federated,local,centralized")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="federation.seed of each run")
    ap.add_argument("--every", type=int, default=10, help="score the policy every N rounds")
    ap.add_argument("--sessions", type=int, default=200, help="evaluation sessions per user type")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "out" / "learning_speed")
    ap.add_argument("--rounds", type=int, default=None, help="federated rounds (default: the config's; a dry run)")
    ap.add_argument("--skip-train", action="store_true")
    ap.add_argument("--reuse", action="store_true", help="keep the runs in --out that completed their rounds")
    args = ap.parse_args(argv)

    import logging

    from fedcharge.config import load_config
    from fedcharge.evaluation.controllers import PolicyController
    from fedcharge.evaluation.play import play_controllers
    from fedcharge.evaluation.sessions import draw_evaluation_sessions
    from fedcharge.launch.training import train
    from fedcharge.prices import load_prices
    from fedcharge.rundir import RunDir

    logging.getLogger("flwr").setLevel(logging.WARNING)
    if not args.caiso.is_file():
        raise SystemExit(f"CAISO file not found: {args.caiso}")
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    base = {"prices": {"source": "caiso", "path": str(args.caiso)}, "federation": {"eval_every": 0},
            "evaluation": {"sessions_per_type": args.sessions}, "hybrid": {"enabled": False}}  # the policy's speed
    if args.rounds is not None:
        base["federation"]["num_rounds"] = args.rounds
    cfg0 = load_config(args.config, base)
    prices = load_prices(cfg0.prices)
    sessions = draw_evaluation_sessions(cfg0, prices)
    types = list(sessions)
    rounds_total = cfg0.federation.num_rounds
    marks = list(range(args.every, rounds_total + 1, args.every))
    if not marks or marks[-1] != rounds_total:
        marks.append(rounds_total)
    args.out.mkdir(parents=True, exist_ok=True)
    curves: dict[str, dict[str, dict[int, dict[str, float]]]] = {}
    for mode in modes:
        curves[mode] = {}
        for seed in args.seeds:
            over = json.loads(json.dumps(base))
            over["federation"] |= {"mode": mode, "seed": seed}
            cfg = load_config(args.config, over)
            run_dir = args.out / f"{mode}_seed{seed}"
            snaps = run_dir / "agent_uploads"
            t0 = time.perf_counter()
            if not args.skip_train and not (args.reuse and _complete(run_dir, mode, marks, snaps)):
                if run_dir.exists():
                    shutil.rmtree(run_dir)
                if mode == "local":  # each agent's upload is kept for its last round only: train in segments
                    for i, r in enumerate(marks):
                        cfg.federation.num_rounds = r
                        train(cfg, run_dir, resume=i > 0, progress=False)
                        dest = snaps / f"round_{r:04d}"
                        dest.mkdir(parents=True)
                        for p in (run_dir / "checkpoints").glob("agent_*_latest.npz"):
                            shutil.copy2(p, dest / p.name)
                else:
                    train(cfg, run_dir, progress=False)
            t_train = time.perf_counter() - t0
            run = RunDir(run_dir)
            curve: dict[int, dict[str, float]] = {}
            for r in marks:
                if mode == "local":
                    policy = PolicyController(_local_policies(run, cfg, snaps / f"round_{r:04d}"))
                else:
                    policy = PolicyController(run.load_policy("global", round=r))
                res = play_controllers(cfg, prices, sessions, [policy])
                curve[r] = {ut: res.share("policy", ut) for ut in types}
                curve[r]["mean"] = res.mean_share_over_types("policy")
            curves[mode][str(seed)] = curve
            print(f"{mode} seed {seed}: trained in {t_train:.0f} s; mean share by round: "
                  + ", ".join(f"{r}: {c['mean']:.3f}" for r, c in curve.items()), flush=True)

    # ---------------------------------------------------------------- table, rounds to 0.9 x final, figure
    print(f"\n== share of optimal savings (mean over {', '.join(types)}), {args.sessions} evaluation sessions per "
          f"type, seeds {args.seeds}: mean [min, max] over the seeds")
    print(f"{'round':>6} " + " ".join(f"{m:>24}" for m in modes))
    for r in marks:
        cells = []
        for m in modes:
            v = [curves[m][str(s)][r]["mean"] for s in args.seeds]
            cells.append(f"{statistics.mean(v):.3f} [{min(v):.3f}, {max(v):.3f}]")
        print(f"{r:>6} " + " ".join(f"{c:>24}" for c in cells))
    reach: dict[str, list[int]] = {}
    for m in modes:
        reach[m] = []
        for s in args.seeds:
            c = curves[m][str(s)]
            final = c[marks[-1]]["mean"]  # a run that ends below zero has no "0.9 x final" to reach
            reach[m].append(next((r for r in marks if c[r]["mean"] >= 0.9 * final), None) if final > 0 else None)
        print(f"{m}: first scored round at 0.9 x its final share, per seed: {reach[m]}")
    (args.out / "learning_speed.json").write_text(json.dumps(
        {"config": str(args.config), "sessions_per_type": args.sessions, "seeds": args.seeds, "rounds": marks,
         "curves": curves, "rounds_to_0.9_final": reach}, indent=2))
    _figure(curves, marks, modes, args.seeds, args.out / "learning_speed.png")
    print(f"wrote {args.out / 'learning_speed.json'} and {args.out / 'learning_speed.png'}")
    return 0


def _complete(run_dir: Path, mode: str, marks: list[int], snaps: Path) -> bool:
    """Whether ``run_dir`` holds a completed run of ``marks[-1]`` rounds (local-only: with every snapshot)."""
    try:
        info = json.loads((run_dir / "run.json").read_text())
    except (OSError, ValueError):
        return False
    done = info.get("status") == "completed" and int(info.get("rounds_completed", 0)) == marks[-1]
    return done and (mode != "local" or all((snaps / f"round_{r:04d}").is_dir() for r in marks))


def _local_policies(run, cfg, folder: Path) -> dict:
    """One policy per user type from the agent uploads copied into ``folder`` (local-only runs),
    with the networks' dimensions of the run's checkpoints/policy.json."""
    import numpy as np

    from fedcharge.learner import SACAgent

    dims = json.loads(run.policy_dims.read_text(encoding="utf-8"))
    out = {}
    for i, ut in enumerate(cfg.federation.agents):
        if ut not in out:
            agent = SACAgent.from_dims(dims)
            with np.load(folder / f"agent_{i}_latest.npz") as z:
                agent.set_weights({k: z[k].copy() for k in z.files})
            out[ut] = agent
    return out


def _figure(curves, marks, modes, seeds, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for m in modes:
        means = [statistics.mean(curves[m][str(s)][r]["mean"] for s in seeds) for r in marks]
        lo = [min(curves[m][str(s)][r]["mean"] for s in seeds) for r in marks]
        hi = [max(curves[m][str(s)][r]["mean"] for s in seeds) for r in marks]
        ax.plot(marks, means, marker="o", label=m)
        ax.fill_between(marks, lo, hi, alpha=0.2)
    ax.set_xlabel("training round")
    ax.set_ylabel("share of optimal savings (mean over user types)")
    ax.set_title(f"real CAISO evaluation days, {len(seeds)} seeds (range shaded)", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())

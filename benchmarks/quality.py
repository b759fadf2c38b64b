"""Quality benchmark: train on the real CAISO 2017 file, federated and local-only,
evaluate both on the fixed evaluation sessions, print the share of optimal savings per user type.

    python benchmarks/quality.py                       # paper AND quality configs
    python benchmarks/quality.py --config configs/paper.yaml     # paper only, 250 rounds
    python benchmarks/quality.py --config configs/quality.yaml   # the tuned set-up only (~27 min, 2 cores)
    python benchmarks/quality.py --config configs/paper.yaml --rounds 20   # a dry run
    python benchmarks/quality.py --set sac.updates_per_step=4 --set federation.episodes_per_round=2
    python benchmarks/quality.py --skip-train --out DIR   # re-evaluate existing runs
    python benchmarks/quality.py --skip-train --out DIR --config configs/quality.yaml --train-days 200
                                                # + the policy on training-day sessions (memorisation check)
    python benchmarks/quality.py --main-job         # the README's main job, timed, its policy against MPC
    python benchmarks/quality.py --skip-train --out DIR --config configs/quality.yaml --eval-seed 777
                                                # + every controller on a second, untouched draw of sessions
    python benchmarks/quality.py --config configs/quality.yaml --modes federated --controllers uncontrolled,mpc,optimal
                                                # the hybrid controller (the default learns it) against the MPC

Targets: share >= 0.80 for every user type (goal 0.90), and federated >= local-only on
the user-type average; the quality set-up's federated training within 4 minutes on 2 cores for the
policy alone (``--set hybrid.enabled=false``; the default also learns the hybrid controller, which is
scored against the MPC: hybrid - MPC >= 0 on every type and the pooled paired interval above 0).
``--main-job`` runs the README's first command after the install (``fedcharge train``, ``evaluate``,
``report`` on the embedded default, through the CLI as a user runs it) and prints its wall time
(target: 6 minutes on 2 cores) and its policy's share against the MPC's on every user type
(target: >= 0.9 x), and the hybrid's beside them. Training uses ``fedcharge.launch.training.train`` (what
``fedcharge train`` runs); evaluation uses ``fedcharge.evaluation.evaluate_run``. Both runs
get the same evaluation sessions (same config seed; each run directory saves its copy).
Results: OUT/quality.json and the rich tables on stdout.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
CAISO = REPO.parent / "shared" / "data" / "CAISO_LoadSettlementPriceReport_2017_Jan01-Jun19.xlsx"
DEMAND_FORECAST = REPO.parent / "shared" / "data" / "EIA930_CISO_hourly_demand_and_DA_forecast_2015-2019_UTC.csv"
PRICE_PROXY = REPO.parent / "shared" / "data" / "StorageVET_hourly_timeseries_2017_DA_price_proxy.csv"
TARGET, GOAL = 0.80, 0.90
TRAIN_TARGET_S = 240.0  # the quality set-up's federated training, 2 cores
MAIN_JOB_TARGET_S = 360.0  # README command 1 after the install, 2 cores
MPC_RATIO_TARGET = 0.9  # the main job's policy share / the MPC's, every user type


def _set(overrides: dict, dotted: str) -> None:
    key, _, raw = dotted.partition("=")
    if not key or not _:
        raise SystemExit(f"--set needs key=value, got {dotted!r}")
    parts = key.split(".")
    d = overrides
    for p in parts[:-1]:
        d = d.setdefault(p, {})
    d[parts[-1]] = yaml.safe_load(raw)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", type=Path, action="append", default=None,
                    help="config YAML (repeatable: each is trained and reported, under OUT/<config name>/ when "
                         "several; default: configs/paper.yaml and configs/quality.yaml)")
    ap.add_argument("--caiso", type=Path, default=CAISO, help="the CAISO 2017 workbook")
    ap.add_argument("--day-ahead", choices=["none", "demand", "proxy", "both"], default="none",
                    help="day-ahead inputs from ../shared/data (prices.day_ahead): CAISO's day-ahead demand forecast, "
                         "the day-ahead price proxy, or both; the MPC without them is shown beside (mpc_prices_only)")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "out" / "quality")
    ap.add_argument("--rounds", type=int, default=None, help="federated rounds (default: the config's)")
    ap.add_argument("--modes", default="federated,local", help="comma-separated: federated,local,centralized")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="config override, e.g. sac.updates_per_step=4 (repeatable)")
    ap.add_argument("--controllers", default="uncontrolled,threshold,mpc,smpc,optimal,policy",
                    help="controllers to evaluate besides what the run learns (policy, and hybrid where it learns "
                    "it; mpc: ~20 s per 200 sessions per type; smpc, the scenario MPC: ~45 s)")
    ap.add_argument("--main-job", action="store_true",
                    help="run the README's main job instead (embedded default, no CAISO file needed)")
    ap.add_argument("--skip-train", action="store_true", help="evaluate the runs already in --out")
    ap.add_argument("--eval-seed", type=int, default=None, metavar="SEED",
                    help="also score every controller on a second, fresh draw of evaluation sessions with this "
                         "seed (not saved in the run): whether a result holds beyond one draw")
    ap.add_argument("--train-days", type=int, default=0, metavar="N",
                    help="also score the policy on N fresh sessions per user type drawn on *training* days "
                         "(against evaluation days: how much of the policy is memorised price days)")
    args = ap.parse_args(argv)

    import logging

    from rich.console import Console

    from fedcharge.config import load_config
    from fedcharge.evaluation.runs import evaluate_run
    from fedcharge.evaluation.tables import print_table

    logging.getLogger("flwr").setLevel(logging.WARNING)
    console = Console()
    if args.main_job:
        return _main_job(args.out / "main", console)
    if not args.caiso.is_file():
        console.print(f"[red]CAISO file not found: {args.caiso}[/]")
        return 2
    overrides: dict = {"prices": {"source": "caiso", "path": str(args.caiso)}}
    if args.day_ahead != "none":
        da = {}
        if args.day_ahead in ("demand", "both"):
            da["demand_forecast_path"] = str(DEMAND_FORECAST)
        if args.day_ahead in ("proxy", "both"):
            da["price_proxy_path"] = str(PRICE_PROXY)
        missing = [p for p in da.values() if not Path(p).is_file()]
        if missing:
            console.print(f"[red]day-ahead file not found: {missing[0]}[/]")
            return 2
        overrides["prices"]["day_ahead"] = da
    for s in args.set:
        _set(overrides, s)
    if args.rounds is not None:
        overrides.setdefault("federation", {})["num_rounds"] = args.rounds
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    controllers = [c.strip() for c in args.controllers.split(",") if c.strip()]
    if args.day_ahead != "none" and "mpc" in controllers and "mpc_prices_only" not in controllers:
        controllers.insert(controllers.index("mpc") + 1, "mpc_prices_only")
    args.out.mkdir(parents=True, exist_ok=True)
    configs = args.config or [REPO / "configs" / "paper.yaml", REPO / "configs" / "quality.yaml"]
    multi = len(configs) > 1
    everything: dict[str, dict] = {}
    for config in configs:
        out_dir = args.out / Path(config).stem if multi else args.out
        out_dir.mkdir(parents=True, exist_ok=True)
        if multi:
            console.rule(f"[bold]config {config}")
        everything[str(config)] = _run_config(
            Path(config), out_dir, args, overrides, modes, controllers, console, evaluate_run, print_table, load_config
        )
    if multi:
        from rich.table import Table

        t = Table(title="share of optimal savings captured (policy), all configs")
        t.add_column("config")
        t.add_column("mode")
        types = list(next(iter(next(iter(everything.values()))["results"].values()))["share_policy"])
        for ut in types + ["mean"]:
            t.add_column(ut, justify="right")
        t.add_column("train s", justify="right")
        for c, o in everything.items():
            for m, r in o["results"].items():
                vals = [r["share_policy"][ut] for ut in types] + [r["share_policy_mean_over_types"]]
                tw = r["train_wall_s"]
                t.add_row(Path(c).stem, m, *(f"{v:.3f}" for v in vals), "-" if tw is None else f"{tw:.0f}")
        console.print(t)
        (args.out / "quality.json").write_text(json.dumps(everything, indent=2, default=str))
        console.print(f"wrote {args.out / 'quality.json'}")
    return 0


def _train_day_shares(cfg, run_dir: Path, n: int) -> dict[str, float]:
    """Share of optimal savings of the run's policy on ``n`` sessions per user type drawn on
    training days (seeded, fresh sessions: the price days are the ones trained on)."""
    from fedcharge.evaluation.play import play_controllers
    from fedcharge.evaluation.runs import load_run_policy, load_run_prices
    from fedcharge.evaluation.sessions import draw_sessions

    prices = load_run_prices(cfg)
    sessions = draw_sessions(cfg, prices, "train", n, cfg.evaluation.seed, stream=1000)
    res = play_controllers(cfg, prices, sessions, [load_run_policy(run_dir, cfg)])
    return {ut: res.share("policy", ut) for ut in sessions}


def _second_draw(cfg, run_dir: Path, controllers, seed: int, console, print_table, mode: str) -> dict:
    """Every controller on a fresh draw of the evaluation sessions with ``seed`` (not saved in the run)."""
    from fedcharge.evaluation.play import play_controllers
    from fedcharge.evaluation.runs import build_controllers, load_run_prices
    from fedcharge.evaluation.sessions import draw_evaluation_sessions

    second = cfg.model_copy(deep=True)
    second.evaluation.seed = seed
    prices = load_run_prices(second)
    res = play_controllers(second, prices, draw_evaluation_sessions(second, prices),
                               build_controllers(controllers, second, prices, run_dir))
    print_table(res, console, title=f"{mode}: a second draw of evaluation sessions (evaluation.seed {seed})")
    types = [t.name for t in cfg.users.types]
    return {"seed": seed,
            "shares": {c: {ut: res.share(c, ut) for ut in types} for c in controllers},
            **{f"{c}_minus_reference": {ref: {ut: list(v) for ut, v in by.items()}
                                        for ref, by in res.policy_differences(c).items()}
               for c in ("policy", "hybrid")}}


def _hybrid_verdict(differences: dict, types: list[str], console, mode: str, draw: str) -> None:
    """The hybrid's target against the MPC with the same information (the run's ``mpc``): hybrid - MPC >= 0 on
    every user type and the pooled paired 95 % interval above 0."""
    by = differences.get("mpc")
    if not by:
        return
    every = all(by[ut][0] >= 0 for ut in types)
    pooled = by["all"]
    met = every and pooled[1] > 0
    console.print(f"{mode} ({draw}): hybrid - MPC " + ", ".join(f"{ut} {by[ut][0]:+.3f}" for ut in types)
                  + f"; pooled {pooled[0]:+.4f} [{pooled[1]:+.4f}, {pooled[2]:+.4f}]: target (>= 0 on every type, "
                  f"the pooled interval above 0) {'met' if met else 'NOT met'}")


def _run_config(config, out_dir, args, overrides, modes, controllers, console, evaluate_run, print_table, load_config):
    """Train (unless --skip-train) and evaluate every mode of one config; print and save its verdict."""
    results: dict[str, dict] = {}
    for mode in modes:
        over = json.loads(json.dumps(overrides))
        over.setdefault("federation", {})["mode"] = mode
        cfg = load_config(config, over)
        learned = ["policy", "hybrid"] if cfg.hybrid.enabled else ["policy"]  # what the run learns is scored
        controllers = [*controllers, *(c for c in learned if c not in controllers)]
        run_dir = out_dir / mode
        t_train = None
        if not args.skip_train:
            from fedcharge.launch.training import train

            console.rule(f"train {mode}: {cfg.federation.num_rounds} rounds, agents {cfg.federation.agents}")
            t0 = time.perf_counter()
            train(cfg, run_dir, progress=True, console=console)
            t_train = time.perf_counter() - t0
        else:
            cfg = load_config(run_dir / "config.yaml")
        t0 = time.perf_counter()
        res = evaluate_run(run_dir, cfg, controllers)
        t_eval = time.perf_counter() - t0
        print_table(res, console, title=f"{mode}: evaluation on CAISO 2017 evaluation days")
        types = [t.name for t in cfg.users.types]
        shares = {ut: res.share("policy", ut) for ut in types}
        if t_train is not None:
            also = "with the hybrid's correction; " if cfg.hybrid.enabled else ""
            console.print(f"{mode}: training {t_train:.0f} s end to end ({cfg.federation.num_rounds} rounds; {also}"
                          f"target for the quality set-up's policy alone: <= {TRAIN_TARGET_S:.0f} s on 2 cores)")
        if "mpc" in controllers:
            console.print(f"{mode}: policy / MPC share: " + ", ".join(
                f"{ut} {shares[ut]:.3f} / {res.share('mpc', ut):.3f} = {shares[ut] / res.share('mpc', ut):.2f}"
                for ut in types))
        differences = res.policy_differences()  # print_table has printed them
        hybrid = res.policy_differences("hybrid")
        if hybrid:
            _hybrid_verdict(hybrid, types, console, mode, f"evaluation.seed {cfg.evaluation.seed}")
        if args.eval_seed is not None:
            results_second = _second_draw(cfg, run_dir, controllers, args.eval_seed, console, print_table, mode)
            if results_second.get("hybrid_minus_reference"):
                _hybrid_verdict(results_second["hybrid_minus_reference"], types, console, mode,
                                f"evaluation.seed {args.eval_seed}")
        intervals = {ut: res.share_interval("policy", ut) for ut in types}
        results[mode] = {
            "run_dir": str(run_dir),
            "rounds": cfg.federation.num_rounds,
            "train_wall_s": t_train,
            "eval_wall_s": t_eval,
            "share_policy": shares,
            "share_policy_interval95": intervals,  # bootstrap over the evaluation sessions
            "policy_minus_reference": differences,  # (difference, low, high): paired bootstrap
            "hybrid_minus_reference": hybrid,
            "share_hybrid": {ut: res.share("hybrid", ut) for ut in types} if "hybrid" in controllers else None,
            "second_draw": results_second if args.eval_seed is not None else None,
            "share_policy_mean_over_types": res.mean_share_over_types("policy"),
            "share_policy_pooled": res.share("policy", "all"),
            "share_threshold": {ut: res.share("threshold", ut) for ut in types} if "threshold" in controllers else None,
            "share_mpc": {ut: res.share("mpc", ut) for ut in types} if "mpc" in controllers else None,
            "share_mpc_prices_only": ({ut: res.share("mpc_prices_only", ut) for ut in types}
                                      if "mpc_prices_only" in controllers else None),
            "overrides": over,
        }
        if args.train_days:
            on_train = _train_day_shares(cfg, run_dir, args.train_days)
            results[mode]["share_policy_train_days"] = on_train
            console.print(f"{mode}: share on {args.train_days} training-day sessions per type: "
                          + ", ".join(f"{ut} {v:.3f}" for ut, v in on_train.items())
                          + "   (evaluation days: " + ", ".join(f"{ut} {v:.3f}" for ut, v in shares.items()) + ")")

    # ---------------------------------------------------------------- verdict
    from rich.table import Table

    types = list(next(iter(results.values()))["share_policy"])
    t = Table(title="share of optimal savings captured (policy)")
    t.add_column("user type")
    for m in results:
        t.add_column(m, justify="right")
    for ut in types + ["mean"]:
        row = [ut]
        for m, r in results.items():
            v = r["share_policy_mean_over_types"] if ut == "mean" else r["share_policy"][ut]
            cell = "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.3f}"
            lo_hi = r.get("share_policy_interval95", {}).get(ut)
            if lo_hi and not any(math.isnan(x) for x in lo_hi):
                cell += f" [{lo_hi[0]:.3f}, {lo_hi[1]:.3f}]"
            row.append(cell)
        t.add_row(*row)
    console.print(t)
    console.print("In brackets: the 95% bootstrap interval over the evaluation sessions (which sessions were drawn).")
    verdict = {}
    for m, r in results.items():
        vals = list(r["share_policy"].values())
        verdict[f"{m}_all_types_ge_{TARGET}"] = all(v >= TARGET for v in vals)
        verdict[f"{m}_all_types_ge_{GOAL}"] = all(v >= GOAL for v in vals)
    if "federated" in results and "local" in results:
        verdict["federated_ge_local_mean"] = (
            results["federated"]["share_policy_mean_over_types"] >= results["local"]["share_policy_mean_over_types"]
        )
    for k, v in verdict.items():
        console.print(f"{k}: {'[green]yes[/]' if v else '[red]no[/]'}")
    out = {"results": results, "verdict": verdict, "config": str(config), "caiso": str(args.caiso)}
    (out_dir / "quality.json").write_text(json.dumps(out, indent=2, default=str))
    console.print(f"wrote {out_dir / 'quality.json'}")
    return out


def _main_job(out: Path, console) -> int:
    """README command 1 after the install, as a user runs it (the CLI, embedded default), timed;
    then its policy's share against the MPC's per user type from DIR/evaluation.json."""
    import shutil
    import subprocess

    if out.exists():
        shutil.rmtree(out)
    steps = [["train", "--out", str(out)], ["evaluate", str(out)], ["report", str(out)]]
    walls = {}
    t_all = time.perf_counter()
    for step in steps:
        t0 = time.perf_counter()
        exe = Path(sys.executable).parent / "fedcharge"  # the console script the install made
        cmd = [str(exe)] if exe.is_file() else [sys.executable, "-m", "fedcharge.cli"]
        res = subprocess.run([*cmd, *step], cwd=REPO, check=False)
        walls[step[0]] = time.perf_counter() - t0
        if res.returncode != 0:
            console.print(f"[red]fedcharge {' '.join(step)} failed (exit {res.returncode})[/]")
            return 1
    total = time.perf_counter() - t_all
    ev = json.loads((out / "evaluation.json").read_text())
    share = {(r["controller"], r["user_type"]): r["share_of_optimal_savings"] for r in ev["summary"]}
    types = [ut for (c, ut) in share if c == "policy" and ut != "all"]
    console.print(f"main job: {total:.0f} s in all (" + ", ".join(f"{k} {v:.0f} s" for k, v in walls.items())
                  + f"); target <= {MAIN_JOB_TARGET_S:.0f} s on 2 cores: "
                  + ("[green]met[/]" if total <= MAIN_JOB_TARGET_S else "[red]not met[/]"))
    ratios = {ut: share[("policy", ut)] / share[("mpc", ut)] for ut in types}
    for ut in types:
        console.print(f"  {ut:<9} policy {share[('policy', ut)]:.3f}  MPC {share[('mpc', ut)]:.3f}  "
                      f"ratio {ratios[ut]:.3f}")
    ok = all(r >= MPC_RATIO_TARGET for r in ratios.values())
    console.print(f"policy >= {MPC_RATIO_TARGET} x MPC on every user type: "
                  + ("[green]yes[/]" if ok else "[red]no[/]"))
    hybrid = (ev.get("hybrid_minus_reference") or {}).get("mpc") or {}  # user type -> [diff, low, high]
    for ut, (d, lo, hi) in hybrid.items():
        console.print(f"  {ut:<9} hybrid {share[('hybrid', ut)]:.3f}  hybrid - MPC {d:+.3f} [{lo:+.3f}, {hi:+.3f}]")
    (out / "main_job.json").write_text(json.dumps({"wall_s": total, "steps_s": walls, "policy_over_mpc": ratios,
                                                   "hybrid_minus_mpc": hybrid}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

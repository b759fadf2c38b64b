"""The fleet's table: what public pretraining, federation and differential privacy each buy, on real CAISO days.

    python benchmarks/dp_price.py                        # every row below (~20 min on a 2-core machine)
    python benchmarks/dp_price.py --sigmas 1 --no-local   # fewer rows

Rows, each a run of ``fedcharge train`` then ``fedcharge evaluate`` (subprocesses, what a user types) with the
real CAISO 2017 file as its prices:

* **public pretraining alone**: configs/fleet.yaml's pretraining (``fedcharge train --pretrain-only``: 10
  simulated EVs from the fleet's public distributions, no one's data), scored on the fleet's EVs (round 0 of
  the next row: ``fedcharge evaluate --round 0``);
* **federated, no DP**: configs/fleet.yaml's fleet rounds from that pretraining;
* **federated, DP at sigma** (each of ``--sigmas``): configs/fleet-private.yaml's private rounds (Poisson
  sampling, clipping, SecAgg+) from that pretraining with ``federation.dp.noise_multiplier`` sigma;
* **local-only**: configs/fleet.yaml without pretraining in ``mode: local``, each EV alone on its own sessions
  from fresh networks, every EV every round for ``--local-rounds`` rounds: the sessions an EV trains on in the
  federated run on average (20 rounds x 0.1 x 20 sessions = 2 rounds x 20);
* **MPC** and the **threshold rule** on the same sessions.

Every row starts from the one pretraining (configs/fleet.yaml's and configs/fleet-private.yaml's pretraining
configs are the same, checked here), given as ``federation.initial_model``. Each run is scored EV by EV:
every EV on ``evaluation.sessions_per_client`` (20) sessions of its own habits on the real evaluation days,
with its own battery. Printed: pooled share (and x the MPC's), median EV, worst EV, EVs below 0, epsilon at
delta, train and evaluate seconds. Writes OUT/table.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fleet_quality import CAISO, REPO, _merge, _run, scores  # noqa: E402

EXE = [sys.executable, "-m", "fedcharge.cli"]
REFS = "uncontrolled,optimal"


def _config(path: Path, over: dict, out: Path, caiso: Path) -> Path:
    """``path`` with the real CAISO prices and ``over`` merged in, written to ``out``."""
    base = yaml.safe_load(path.read_text()) or {}
    cfg = _merge(_merge(base, {"prices": {"source": "caiso", "path": str(caiso.resolve())}}), over)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(yaml.safe_dump(cfg, sort_keys=False))
    return out


def _timed(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    _run(cmd)
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--caiso", type=Path, default=CAISO)
    ap.add_argument("--sigmas", type=float, nargs="+", default=[2.0, 1.0, 0.8],
                    help="noise multipliers of the private rows")
    ap.add_argument("--local-rounds", type=int, default=2, help="rounds of the local-only row (every EV each round)")
    ap.add_argument("--no-local", action="store_true", help="leave out the local-only row")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "out" / "dp_price")
    args = ap.parse_args(argv)
    if not args.caiso.is_file():
        raise SystemExit(f"CAISO file not found: {args.caiso}")
    from fedcharge.config import load_config, pretrain_config

    fleet, private = REPO / "configs" / "fleet.yaml", REPO / "configs" / "fleet-private.yaml"
    if pretrain_config(load_config(fleet)) != pretrain_config(load_config(private)):
        raise SystemExit("configs/fleet.yaml and configs/fleet-private.yaml pretrain differently: one pretraining "
                         "cannot start both")
    out = args.out
    pre_dir = out / "pretrained"
    t_pre = _timed(EXE + ["train", "--config", str(_config(fleet, {}, out / "pretrained.yaml", args.caiso)),
                          "--out", str(pre_dir), "--overwrite", "--pretrain-only"])
    start = {"pretrain": {"rounds": 0}, "federation": {"initial_model": str((pre_dir / "pretrain").resolve())}}
    rows: list[dict] = []

    def run(name: str, cfg_path: Path, over: dict, controllers: str | None, round0: bool = False) -> dict:
        d = out / name
        cfg = _config(cfg_path, over, d / "config.yaml", args.caiso)
        t_train = _timed(EXE + ["train", "--config", str(cfg), "--out", str(d / "run"), "--overwrite"])
        refs = () if controllers is None else ("policy",)
        row0 = None
        if round0:  # the pretraining alone: the fleet's EVs under the model the run started from
            t0 = _timed(EXE + ["evaluate", str(d / "run"), "--round", "0"] + (
                ["--controllers", f"{REFS},policy"] if controllers else []))
            row0 = {"row": "public pretraining alone", "train_s": round(t_pre, 1), "evaluate_s": round(t0, 1)} | (
                scores(d / "run", refs or ("policy", "mpc", "threshold")))
        ctl = [] if controllers is None else ["--controllers", controllers]
        t_eval = _timed(EXE + ["evaluate", str(d / "run")] + ctl)
        row = {"row": name, "train_s": round(t_train, 1), "evaluate_s": round(t_eval, 1)} | scores(
            d / "run", refs or ("policy", "mpc", "threshold"))
        for r in (row0, row):
            if r is not None:
                rows.append(r)
                print(json.dumps(r), flush=True)
        return row

    base = run("federated, no DP", fleet, start, None, round0=True)
    for sigma in args.sigmas:
        run(f"federated, DP sigma {sigma:g}", private, _merge(start, {"federation": {"dp": {
            "noise_multiplier": sigma, "max_epsilon": None}}}), f"{REFS},policy")
    if not args.no_local:
        run("local-only", fleet, {"pretrain": {"rounds": 0}, "federation": {
            "mode": "local", "num_rounds": args.local_rounds, "fraction_train": 1.0, "min_available_nodes": None}},
            f"{REFS},policy")
    mpc = base["pooled"]["mpc"]["all"]
    print(f"\n== the fleet's table: {base['evs']} EVs x {base['sessions_per_ev']} sessions of their own, real CAISO "
          "evaluation days")
    print("| run | pooled (x MPC) | median EV | worst EV | EVs < 0 | epsilon (delta) | train + evaluate, s |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        p = r["pooled"]["policy"]["all"]
        eps = "" if r["epsilon"] is None else f"{r['epsilon']:.2f} ({r['delta']:g})"
        print(f"| {r['row']} | {p:.3f} ({p / mpc:.2f}) | {r['median_ev']:.3f} | {r['worst_ev']:.3f} | "
              f"{r['evs_below_0']} | {eps} | {r['train_s']:.0f} + {r['evaluate_s']:.0f} |")
    thr = base["pooled"]["threshold"]["all"]
    print(f"| MPC | {mpc:.3f} (1.00) | {base['mpc_median_ev']:.3f} | | | | |")
    print(f"| threshold rule | {thr:.3f} ({thr / mpc:.2f}) | | | | | |")
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.json").write_text(json.dumps(rows, indent=2))
    print(f"wrote {out / 'table.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""EV-steps per second of EVChargingEnv (gymnasium), one EV, one core.

    taskset -c 0 python benchmarks/env_throughput.py [--seconds 2] [--config configs/paper.yaml]

Sessions come from the config's sampler (offline price model, all user types); the default set-up's
state has a 12-h price-model forecast, computed once per session at reset.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from fedcharge.config import Config, load_config  # noqa: E402
from fedcharge.env import EVChargingEnv, make_sampler  # noqa: E402
from fedcharge.env.factory import state_price_inputs  # noqa: E402
from fedcharge.prices import load_prices  # noqa: E402


def bench_single(cfg, sampler, price_inputs: dict, seconds: float) -> float:
    env = EVChargingEnv(cfg, sampler, **price_inputs)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    acts = rng.uniform(-0.2, 0.2, size=(4096, 1)).astype(np.float32)
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for i in range(512):
            _, _, term, _, _ = env.step(acts[(steps + i) % 4096])
            if term:
                env.reset()
        steps += 512
    return steps / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--config", default=None, help="config YAML (default: fedcharge's default set-up)")
    args = ap.parse_args()

    cfg = load_config(args.config) if args.config else Config()
    sampler = make_sampler(cfg, None, "train")
    price_inputs = state_price_inputs(cfg, load_prices(cfg.prices))  # what make_env gives the env
    single = bench_single(cfg, sampler, price_inputs, args.seconds)
    print(f"cpu affinity: {sorted(os.sched_getaffinity(0))}")
    print(f"{'environment':<28}{'EV-steps/s':>16}")
    print(f"{'EVChargingEnv (gymnasium)':<28}{single:>16,.0f}")


if __name__ == "__main__":
    main()

"""EV-steps per second: EVChargingEnv vs VecEVChargingEnv at 1, 1,000 and 100,000 EVs.

    python benchmarks/env_throughput.py [--seconds 2] [--sizes 1 1000 100000]

Prints EV-steps/s for each and the ratio to the single env measured in the same run.
Run pinned to one core for the target (>= 1e7 EV-steps/s at 100,000 EVs):
    taskset -c 0 python benchmarks/env_throughput.py
Sessions come from the config's sampler (offline price model by default, all user types);
``--config configs/quality.yaml`` measures that state (a 12-h model forecast, computed once per
session: at reset in the single env, when the bank is built in the vectorised one).
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from fedcharge.config import Config, load_config  # noqa: E402
from fedcharge.env import EVChargingEnv, SessionBank, VecEVChargingEnv, make_sampler  # noqa: E402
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


def bench_vector(cfg, bank, price_inputs: dict, num_envs: int, seconds: float) -> float:
    venv = VecEVChargingEnv(num_envs, bank, cfg, copy_obs=False, **price_inputs)
    venv.reset(seed=0)
    rng = np.random.default_rng(0)
    acts = [rng.uniform(-0.2, 0.2, size=(num_envs, 1)) for _ in range(4)]
    for i in range(3):  # warm-up
        venv.step(acts[i % 4])
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        venv.step(acts[steps % 4])
        steps += 1
    return steps * num_envs / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 1000, 100_000])
    ap.add_argument("--bank", type=int, default=20_000, help="sessions in the vector env's bank")
    ap.add_argument("--config", default=None, help="config YAML (default: the built-in defaults = the paper)")
    args = ap.parse_args()

    cfg = load_config(args.config) if args.config else Config()
    sampler = make_sampler(cfg, None, "train")
    rng = np.random.default_rng(1)
    bank = SessionBank([sampler.sample(rng) for _ in range(args.bank)], cfg.state_history_h)
    price_inputs = state_price_inputs(cfg, load_prices(cfg.prices))  # what make_env gives the env
    single = bench_single(cfg, sampler, price_inputs, args.seconds)
    print(f"cpu affinity: {sorted(os.sched_getaffinity(0))}")
    print(f"{'environment':<28}{'EV-steps/s':>16}{'x single':>12}")
    print(f"{'EVChargingEnv (gymnasium)':<28}{single:>16,.0f}{1.0:>12.1f}")
    for n in args.sizes:
        rate = bench_vector(cfg, bank, price_inputs, n, args.seconds)
        print(f"{'VecEVChargingEnv N=' + format(n, ','):<28}{rate:>16,.0f}{rate / single:>12.1f}")


if __name__ == "__main__":
    main()

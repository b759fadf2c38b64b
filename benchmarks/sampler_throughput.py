"""Sessions per second of the session sampler (docs/model.md §3). Prints figures; not a test.

    python benchmarks/sampler_throughput.py [--config C] [--user-type standard] [--batch 5000] [--single 1000]

Two figures for one user type on the training split of the config's price series (the offline
price model by default): sessions/s of one ``sample_many(batch)`` call (the vectorised draw), and
sessions/s of ``single`` successive ``sample()`` calls (one session at a time, as an environment's
``reset`` draws them). A warm-up draw of 100 sessions comes first. Measured figures:
docs/results.md §11.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from fedcharge.config import Config, load_config
from fedcharge.prices import load_prices
from fedcharge.users import SessionSampler


def measure(cfg: Config, user_type: str, batch: int, single: int) -> tuple[float, float]:
    """(batched sessions/s, one-at-a-time sessions/s) of one user type's training-split sampler."""
    prices = load_prices(cfg.prices)
    s = SessionSampler(cfg.users.type_named(user_type), cfg.users, prices, "train", history_h=cfg.prices.history_h)
    s.sample_many(100, np.random.default_rng(0))  # warm-up
    t0 = time.perf_counter()
    s.sample_many(batch, np.random.default_rng(1))
    batched = batch / (time.perf_counter() - t0)
    rng = np.random.default_rng(2)
    t0 = time.perf_counter()
    for _ in range(single):
        s.sample(rng)
    one = single / (time.perf_counter() - t0)
    return batched, one


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, default=None, help="YAML config (default: the built-in defaults)")
    ap.add_argument("--user-type", default="standard")
    ap.add_argument("--batch", type=int, default=5_000, help="sessions drawn in one sample_many call")
    ap.add_argument("--single", type=int, default=1_000, help="sessions drawn one sample() call at a time")
    args = ap.parse_args()
    cfg = load_config(args.config)
    batched, one = measure(cfg, args.user_type, args.batch, args.single)
    print(f"session sampler, user type {args.user_type!r}, training split, {cfg.prices.source} prices")
    print(f"  {f'sample_many({args.batch})':<22}{batched:12,.0f} sessions/s")
    print(f"  {f'sample() x {args.single}':<22}{one:12,.0f} sessions/s")


if __name__ == "__main__":
    main()
